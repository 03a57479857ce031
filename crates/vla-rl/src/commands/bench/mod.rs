//! `vla-rl bench ...`: the benchmarks behind docs/BENCHMARKS.md (`make bench`), and what they
//! share: the case arguments, medians of timed runs, the Python baselines' JSON and paths.

pub mod actor;
pub mod allreduce;
pub mod decode;
pub mod rollout;
pub mod serve;
pub mod sft;
pub mod update;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::Value;
use tch::{Device, Kind};
use trainer::config::DeviceChoice;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// OpenVLA action decoding (vision + projector + prefill + 6 cached steps), Rust vs Python.
    Decode(decode::DecodeBenchArgs),
    /// Seconds per SFT step of the OpenVLA actor through the trainer's loop, and AdamW's share
    /// of it (row-sparse, as the trainer runs it, against a dense sweep).
    Sft(sft::SftBenchArgs),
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
    /// Where the model runs: cpu, cuda or cuda:N (as `model.device`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: DeviceChoice,
    /// The model's dtype (weights and activations).
    #[arg(long, value_enum, default_value_t = BenchDtype::F32)]
    pub dtype: BenchDtype,
    /// Also write the results as one JSON object here.
    #[arg(long, value_name = "FILE.json")]
    pub json: Option<PathBuf>,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
}

/// `--dtype` of the model benchmarks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BenchDtype {
    F32,
    Bf16,
}

impl BenchDtype {
    pub fn kind(self) -> Kind {
        match self {
            BenchDtype::F32 => Kind::Float,
            BenchDtype::Bf16 => Kind::BFloat16,
        }
    }

    /// The name the Python baselines take (`--dtype`).
    pub fn name(self) -> &'static str {
        match self {
            BenchDtype::F32 => "f32",
            BenchDtype::Bf16 => "bf16",
        }
    }
}

/// "CPU f32", "cuda:0 bf16": the reports' first words.
pub fn setting(device: DeviceChoice, dtype: BenchDtype) -> String {
    match device {
        DeviceChoice::Cpu => format!("CPU {}", dtype.name()),
        DeviceChoice::Cuda(n) => format!("cuda:{n} {}", dtype.name()),
    }
}

/// `--device`: the typed `model.device` choice (checked against the machine at run time).
pub fn parse_device(s: &str) -> std::result::Result<DeviceChoice, String> {
    DeviceChoice::try_from(s.to_string())
}

/// Waits for the device's queued kernels (CUDA runs them asynchronously), so a timed closure
/// measures its work and not only the launches.
pub fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// The process's peak resident memory so far (Linux `VmHWM`), in MiB.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Writes `value` to `path` as one line of JSON (the `--json` of the benchmarks).
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    std::fs::write(path, format!("{value}\n")).with_context(|| format!("writing {}", path.display()))
}

pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Decode(args) => decode::run(args),
        BenchCommand::Sft(args) => sft::run(args),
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

pub use trainer::run::machine::cpu_line;
