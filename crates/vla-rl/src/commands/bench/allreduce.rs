//! `vla-rl bench allreduce`: what one optimiser step's gradient all-reduce costs on Gloo, for the
//! tiny policy's LoRA + critic gradients and for a buffer the size of OpenVLA-7B's at LoRA rank
//! 32, through the trainer's route (`dist::ProcessGroup`: the embedded torch.distributed on the
//! tensors in place) against the same all-reduces from plain Python
//! (`benches/baseline/allreduce_torch.py`), both under torchrun on this machine.
//!
//! Two timings per case and side, the median seconds per call after a warm-up:
//! - `flat`: one contiguous float32 buffer of the case's size (the route's own overhead: a
//!   pyo3 call and a zero-copy view against a plain Python call);
//! - `bucketed`: the case's tensors one by one (454 for 7B), packed into buckets of
//!   `--bucket-mb`, reduced, averaged and copied back (what the PPO update does).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use anyhow::{ensure, Context, Result};
use clap::Args;
use dist::{Options, ProcessGroup, World};
use serde_json::{json, Value};
use tch::{Device, Kind, Tensor};
use trainer::actors;
use trainer::config::TrainConfig;

use super::{baseline_json, default_python, median, time_median, workspace_path};

#[derive(Args)]
pub struct AllreduceBenchArgs {
    /// Processes on this machine (Gloo over loopback).
    #[arg(long, default_value_t = 2)]
    pub ranks: usize,
    /// Timed calls per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 10)]
    pub reps: usize,
    /// Launches of each side, alternated (vla-rl, Python, vla-rl, ...) so a shared machine's
    /// load drifts over both alike; the median over rounds is reported.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Cases: `one` (a single float: the per-call cost), `tiny` (the tiny OpenVLA policy's
    /// trained variables with the default LoRA), `7b` (OpenVLA-7B's LoRA adapters at rank 32 on
    /// every LLM linear and the LM head, and the critic).
    #[arg(long, default_value = "one,tiny,7b", value_delimiter = ',')]
    pub cases: Vec<String>,
    /// The flat buckets' size (as `dist.bucket_mb`).
    #[arg(long, default_value_t = 25.0)]
    pub bucket_mb: f64,
    /// Skip the Python baseline.
    #[arg(long)]
    pub no_baseline: bool,
    /// Python with torch (default: $VLA_RL_VENV/bin/python, else the workspace .venv).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
    /// Internal: the cases file of a worker rank (the launcher passes it).
    #[arg(long, hide = true)]
    pub spec: Option<PathBuf>,
}

/// Gradient sizes of OpenVLA-7B's trained variables in RL at LoRA rank `r`: A [r, in] and
/// B [out, r] for q, k, v, o, gate, up, down of every layer and for the LM head, then the
/// critic's MLP (hidden -> value_mlp_dim -> 1, with biases).
pub fn lora_gradient_sizes(config: &openvla::OpenVlaConfig, r: usize, value_mlp_dim: usize) -> Vec<usize> {
    let t = &config.text_config;
    let (h, i, v) = (t.hidden_size as usize, t.intermediate_size as usize, t.vocab_size as usize);
    let kv = (t.kv_heads() * t.head_dim()) as usize;
    let mut sizes = Vec::new();
    for _ in 0..t.num_hidden_layers {
        for (inp, out) in [(h, h), (h, kv), (h, kv), (h, h), (h, i), (h, i), (i, h)] {
            sizes.extend([r * inp, out * r]);
        }
    }
    sizes.extend([r * h, v * r]);
    sizes.extend([value_mlp_dim * h, value_mlp_dim, value_mlp_dim, 1]);
    sizes
}

/// The tiny policy's trained variables, as RL trains them (default config), measured.
fn tiny_sizes() -> Result<Vec<usize>> {
    let config = TrainConfig::load(None, &["model.init=\"tiny\"".to_string()])?;
    let scratch = tempfile::tempdir()?;
    let mut policy = actors::create(&config, "tiny", scratch.path(), Device::Cpu)?;
    policy.prepare_for_rl(&config.ppo, config.seed)?;
    let mut sizes = Vec::new();
    for vs in [policy.actor_vs(), policy.critic_vs()] {
        let mut vars: Vec<(String, Tensor)> =
            vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        sizes.extend(vars.iter().map(|(_, t)| t.numel()));
    }
    // The arithmetic the 7B case uses, checked on the model it can be checked on.
    let arithmetic = lora_gradient_sizes(
        &openvla::OpenVlaConfig::builtin("tiny")?,
        config.ppo.lora_rank as usize,
        config.model.value_mlp_dim as usize,
    );
    ensure!(
        arithmetic.iter().sum::<usize>() == sizes.iter().sum::<usize>(),
        "the LoRA gradient arithmetic ({}) disagrees with the tiny policy ({})",
        arithmetic.iter().sum::<usize>(),
        sizes.iter().sum::<usize>()
    );
    Ok(sizes)
}

fn cases(names: &[String]) -> Result<Vec<(String, Vec<usize>)>> {
    names
        .iter()
        .map(|name| {
            let sizes = match name.as_str() {
                "one" => vec![1],
                "tiny" => tiny_sizes()?,
                "7b" => {
                    let config = TrainConfig::load(None, &[])?;
                    lora_gradient_sizes(
                        &openvla::OpenVlaConfig::builtin("openvla-7b")?,
                        32,
                        config.model.value_mlp_dim as usize,
                    )
                }
                other => anyhow::bail!("unknown case {other:?} (known: one, tiny, 7b)"),
            };
            Ok((name.clone(), sizes))
        })
        .collect()
}

/// `<python> -m torch.distributed.run --standalone --nproc-per-node N` (torchrun itself).
fn torchrun(python: &PathBuf, ranks: usize) -> Command {
    let mut c = Command::new(python);
    c.args(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node"]).arg(ranks.to_string());
    c
}

pub fn run(args: AllreduceBenchArgs) -> Result<()> {
    if let Some(spec) = &args.spec {
        return worker(spec);
    }
    ensure!(args.ranks >= 2, "--ranks must be ≥ 2");
    let cases = cases(&args.cases)?;
    let bucket_bytes = (args.bucket_mb * (1 << 20) as f64) as usize;
    let tmp = tempfile::tempdir()?;
    let spec_path = tmp.path().join("spec.json");
    let spec = json!({
        "reps": args.reps,
        "bucket_bytes": bucket_bytes,
        "cases": cases.iter().map(|(name, sizes)| json!({"name": name, "sizes": sizes})).collect::<Vec<_>>(),
    });
    std::fs::write(&spec_path, serde_json::to_string(&spec)?)?;
    let python = args.python.clone().unwrap_or_else(default_python);
    let exe = std::env::current_exe()?;
    let script = workspace_path("benches/baseline/allreduce_torch.py");
    let load_before = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    for round in 1..=args.rounds.max(1) {
        eprintln!("bench allreduce: round {round}: vla-rl route, {} ranks", args.ranks);
        let out = torchrun(&python, args.ranks)
            .arg("--no-python")
            .arg(&exe)
            .args(["bench", "allreduce", "--spec"])
            .arg(&spec_path)
            .output()
            .context("starting torchrun")?;
        ours.push(
            baseline_json(&out, &exe).with_context(|| String::from_utf8_lossy(&out.stderr).into_owned())?,
        );
        if !args.no_baseline {
            eprintln!("bench allreduce: round {round}: plain Python baseline");
            let out = torchrun(&python, args.ranks).arg(&script).arg("--spec").arg(&spec_path).output()?;
            theirs.push(
                baseline_json(&out, &script)
                    .with_context(|| String::from_utf8_lossy(&out.stderr).into_owned())?,
            );
        }
    }
    let load_after = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let torch_version = theirs.first().and_then(|t| t["torch"].as_str()).unwrap_or("?").to_string();
    // Milliseconds: the median over rounds of each launch's median per call.
    let ms = |runs: &[Value], case: usize, key: &str| -> Option<f64> {
        let v: Vec<f64> = runs.iter().filter_map(|r| r["results"][case][key].as_f64()).collect();
        (!v.is_empty()).then(|| 1e3 * median(v))
    };
    let mut report = format!(
        "CPU: {}\nload average (1, 5, 15 min): {} at the start, {} at the end\nGloo over loopback, {} ranks on this machine, buckets of {} MiB; per launch the median of {} calls, then the median over {} alternated launches of each side; torch {torch_version}\n\n",
        super::cpu_line(),
        load_before.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        load_after.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        args.ranks,
        args.bucket_mb,
        args.reps,
        args.rounds.max(1),
    );
    report.push_str(
        "| gradients | floats | MB | tensors | buckets | flat: vla-rl (ms) | flat: Python (ms) | overhead | bucketed: vla-rl (ms) | bucketed: Python (ms) | overhead |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (k, (name, sizes)) in cases.iter().enumerate() {
        let total: usize = sizes.iter().sum();
        let cell = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
        let overhead = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => format!("{:+.1}%", 100.0 * (a / b - 1.0)),
            _ => "-".into(),
        };
        let (rf, rb) = (ms(&ours, k, "flat_s"), ms(&ours, k, "bucketed_s"));
        let (pf, pb) = (ms(&theirs, k, "flat_s"), ms(&theirs, k, "bucketed_s"));
        writeln!(
            report,
            "| {name} | {total} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {} |",
            total as f64 * 4.0 / 1e6,
            sizes.len(),
            ours[0]["results"][k]["buckets"],
            cell(rf),
            cell(pf),
            overhead(rf, pf),
            cell(rb),
            cell(pb),
            overhead(rb, pb),
        )?;
    }
    println!("{report}");
    if let Some(path) = &args.out {
        std::fs::write(path, &report)?;
    }
    Ok(())
}

/// One rank of the measurement: rank 0 prints the JSON.
fn worker(spec_path: &PathBuf) -> Result<()> {
    let spec: Value = serde_json::from_str(&std::fs::read_to_string(spec_path)?)?;
    let reps = spec["reps"].as_u64().context("reps")? as usize;
    let bucket_bytes = spec["bucket_bytes"].as_u64().context("bucket_bytes")? as usize;
    let world = World::from_env()?;
    let group = ProcessGroup::new(
        &world,
        Options {
            timeout: Duration::from_secs(600),
            bucket_bytes,
            device: Device::Cpu,
            ..Options::default()
        },
    )?;
    let mut results = Vec::new();
    for case in spec["cases"].as_array().context("cases")? {
        let sizes: Vec<usize> = serde_json::from_value(case["sizes"].clone())?;
        let total: usize = sizes.iter().sum();
        let flat = Tensor::ones([total as i64], (Kind::Float, Device::Cpu));
        let flat_s = time_median(reps, || group.all_reduce_sum(std::slice::from_ref(&flat)))?;
        let grads: Vec<Tensor> =
            sizes.iter().map(|&n| Tensor::ones([n as i64], (Kind::Float, Device::Cpu))).collect();
        let before = group.collectives();
        group.all_reduce_mean(&grads)?;
        let buckets = group.collectives() - before;
        let bucketed_s = time_median(reps, || group.all_reduce_mean(&grads))?;
        results.push(
            json!({"name": case["name"], "flat_s": flat_s, "bucketed_s": bucketed_s, "buckets": buckets}),
        );
    }
    if world.is_main() {
        println!("{}", json!({"world_size": world.world_size, "results": results}));
    }
    Ok(())
}
