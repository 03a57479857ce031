//! `vla-rl bench ...`: the benchmarks behind docs/BENCHMARKS.md (`make bench`), and what they
//! share: the case arguments, medians of timed runs, the Python baselines' JSON and paths.

pub mod actor;
pub mod allreduce;
pub mod decode;
pub mod rollout;
pub mod serve;
pub mod update;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use clap::{Args, Subcommand};
use serde_json::Value;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// OpenVLA action decoding (vision + projector + prefill + 6 cached steps), Rust vs Python.
    Decode(decode::DecodeBenchArgs),
    /// The PPO update's scoring pass (teacher-forced log-probs + backward) per minibatch: from
    /// images with trainable vision, and from cached patch embeddings with frozen vision.
    Update(BenchCaseArgs),
    /// OpenVLA vs HyperVLA per env step (latency, activated parameters), equal vision backbones.
    Actor(actor::ActorBenchArgs),
    /// Env-steps/s of a full PPO rollout (actor + envs + buffer), per-stage breakdown, and with
    /// --baseline the PyTorch + HF + AsyncVectorEnv loop side by side.
    Rollout(rollout::RolloutBenchArgs),
    /// The gradient all-reduce per optimiser step on Gloo (tiny LoRA, OpenVLA-7B r32 LoRA),
    /// through the trainer's torch.distributed route and from plain Python, under torchrun.
    Allreduce(allreduce::AllreduceBenchArgs),
    /// `vla-rl serve` under HTTP clients sending back to back: requests/s at 1 and 16 clients,
    /// batching vs one request per forward.
    Serve(serve::ServeBenchArgs),
}

/// What to measure, for every model benchmark.
#[derive(Args)]
pub struct BenchCaseArgs {
    /// Model configs: built-in names (tiny, small, tiny-224, ...) or config.json paths.
    #[arg(long, default_value = "tiny,small", value_delimiter = ',')]
    pub configs: Vec<String>,
    #[arg(long, default_value = "1,16,64", value_delimiter = ',')]
    pub batches: Vec<i64>,
    /// Intra-op threads (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Timed runs per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
}

pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Decode(args) => decode::run(args),
        BenchCommand::Update(args) => update::run(args),
        BenchCommand::Actor(args) => actor::run(args),
        BenchCommand::Rollout(args) => rollout::run(args),
        BenchCommand::Allreduce(args) => allreduce::run(args),
        BenchCommand::Serve(args) => serve::run(args),
    }
}

/// The JSON object a baseline script prints as its last stdout line (after it succeeded).
pub fn baseline_json(out: &std::process::Output, script: &Path) -> Result<Value> {
    ensure!(out.status.success(), "{} failed ({})", script.display(), out.status);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or("");
    serde_json::from_str(line)
        .with_context(|| format!("parsing the JSON printed by {}: {line:?}", script.display()))
}

/// The median of `v` (the mean of the middle two for an even count).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Seconds of `f`: the median of `reps` timed runs after one untimed warm-up run.
pub fn time_median(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut secs = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        secs.push(t.elapsed().as_secs_f64());
    }
    Ok(median(secs))
}

pub fn workspace_path(rel: &str) -> PathBuf {
    // Relative to the current folder if run from the workspace root, else to the source tree.
    let local = PathBuf::from(rel);
    if local.exists() {
        local
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel)
    }
}

pub fn default_python() -> PathBuf {
    match std::env::var_os("VLA_RL_VENV") {
        Some(v) => PathBuf::from(v).join("bin/python"),
        None => workspace_path(".venv/bin/python"),
    }
}

/// The CPU's model name and the flags that matter for these kernels.
pub fn cpu_line() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_else(|| "?".into())
    };
    let flags = field("flags");
    let keep: Vec<&str> = flags
        .split_whitespace()
        .filter(|f| {
            ["sse4_2", "avx", "avx2", "fma", "f16c"].contains(f)
                || f.starts_with("avx512")
                || f.starts_with("amx")
        })
        .collect();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{} ({cores} cores available; flags: {})", field("model name"), keep.join(" "))
}
