//! `vla-rl bench rollout`: env-steps/s of the trainer's own PPO rollout (`PpoTrainer::rollout`,
//! the OpenVLA actor sampling at temperature 1 on N environments of the built-in suite, the
//! buffer filled as in training), with the time of an env step broken into its stages by the
//! rollout's timing hook, side by side with benches/baseline/rollout_torch.py (the same model
//! in PyTorch + HF transformers/timm, stepping the same tasks under gymnasium's
//! AsyncVectorEnv). Every env acts and steps at every step (`ppo.advantage = "gae"`: no env
//! idles). docs/BENCHMARKS.md has the method.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use clap::Args;
use rollout::tasks;
use tch::Device;
use trainer::actors::openvla::Policy;
use trainer::config::{Advantage, RolloutDtype, TrainConfig};
use trainer::rl::curriculum::Curriculum;
use trainer::rl::{PpoTrainer, RolloutTimings};

use super::{baseline_json, default_python, workspace_path};

#[derive(Args)]
pub struct RolloutBenchArgs {
    /// A built-in model config, written with random weights first (as `model.init`).
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// A checkpoint folder instead of --model (HF layout, one norm_stats entry); the baseline
    /// loads the same folder.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "tabletop_40")]
    pub tasks: String,
    /// Environments (env i runs task i mod the number of tasks).
    #[arg(long, default_value_t = 32)]
    pub envs: usize,
    /// Env worker processes of the engine (split between the groups when overlapped).
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Timed steps of every environment, after the warm-up.
    #[arg(long, default_value_t = 40)]
    pub steps: usize,
    /// Untimed steps first (first-call allocations, LoRA merge, env caches).
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f64,
    /// The critic's MLP width (as `model.value_mlp_dim`).
    #[arg(long, default_value_t = 128)]
    pub value_mlp_dim: i64,
    /// Intra-op threads, on both sides (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rust loops to run: `sequential` (`env.overlap = false`: infer all N, then step all N),
    /// `overlapped` (the trainer's default, `env.overlap = true`: two env groups, one steps
    /// while the other's actions are inferred), and either with `-bf16` (`ppo.rollout_dtype =
    /// "bf16"`: the sampler runs a bf16 copy of the weights) or `-mixed` (`"mixed"`: that copy
    /// for the towers and the prefill, the f32 weights for the decode steps and heads).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "sequential,overlapped,overlapped-bf16,overlapped-mixed"
    )]
    pub modes: Vec<String>,
    /// Also run the Python baseline (benches/baseline/rollout_torch.py) and report the ratio.
    #[arg(long)]
    pub baseline: bool,
    /// The baseline's arithmetic, one run each (`f32`: what the ratios compare with; `bf16`: the
    /// model cast to bf16).
    #[arg(long, value_delimiter = ',', default_value = "f32,bf16")]
    pub baseline_dtypes: Vec<String>,
    /// Python with torch/transformers/timm/gymnasium (default: $VLA_RL_VENV/bin/python, else the
    /// workspace .venv).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
}

/// The stages of one env step, in report order: (key, label). The baseline's JSON uses the same
/// keys, so both sides land in the same rows.
const STAGES: &[(&str, &str)] = &[
    ("reset", "episode draws + env resets (rollout start)"),
    ("env_step", "env step: physics + render + IPC (main process waiting)"),
    ("observe", "gather images + instructions"),
    ("preprocess", "preprocess: uint8 -> pixel values"),
    ("vision", "vision towers + projector"),
    ("prompts", "prompt ids + padding"),
    ("assemble", "prompt embeddings + patch insertion"),
    ("prefill", "LLM prefill (prompt + patches)"),
    ("decode", "LLM decode, 6 KV-cached steps"),
    ("sampling", "action head + sampling, 7 tokens"),
    ("value", "value head"),
    ("unnormalize", "tokens -> env actions"),
    ("actor_other", "actor: conversions between stages"),
    ("store", "buffer: tokens, logp, value, patches; actions sent"),
    ("bootstrap", "V(final obs) of truncated episodes, V(s_T)"),
];

/// One measured rollout.
struct Run {
    label: String,
    /// The breakdown table's column header.
    column: &'static str,
    env_steps: usize,
    wall: f64,
    setup: f64,
    /// Seconds per stage key (over all env steps of the timed window).
    stages: BTreeMap<String, f64>,
    /// Env stepping that ran while the main process computed (overlapped mode only).
    hidden_env: Option<f64>,
    episodes: usize,
}

impl Run {
    fn env_steps_per_s(&self) -> f64 {
        self.env_steps as f64 / self.wall
    }
}

/// The rollout's stage seconds by report key: the trainer's timing hook and the policy's own
/// stages within its act.
fn stage_seconds(t: &RolloutTimings, policy: &Policy) -> BTreeMap<String, f64> {
    let mut out: BTreeMap<String, f64> = [
        ("reset", t.reset),
        ("env_step", t.env_step),
        ("observe", t.observe),
        ("unnormalize", t.decode),
        ("store", t.store),
        ("bootstrap", t.bootstrap),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if let Some(a) = policy.stage_timings() {
        let inner = [
            ("preprocess", a.preprocess),
            ("vision", a.vision),
            ("prompts", a.prompts),
            ("assemble", a.sample.assemble),
            ("prefill", a.sample.prefill),
            ("decode", a.sample.decode),
            ("sampling", a.sample.sampling),
            ("value", a.value),
        ];
        let within: f64 = inner.iter().map(|(_, v)| v).sum();
        out.extend(inner.into_iter().map(|(k, v)| (k.to_string(), v)));
        out.insert("actor_other".into(), (t.act - within).max(0.0));
    }
    out
}

pub fn run(args: RolloutBenchArgs) -> Result<()> {
    ensure!(args.envs >= 1 && args.steps >= 1, "--envs and --steps must be >= 1");
    for m in &args.modes {
        ensure!(
            MODES.iter().any(|(name, ..)| name == m),
            "--modes {m:?}: expected some of {}",
            MODES.iter().map(|(name, ..)| *name).collect::<Vec<_>>().join(", ")
        );
    }
    for d in &args.baseline_dtypes {
        ensure!(d == "f32" || d == "bf16", "--baseline-dtypes {d:?}: expected f32 and/or bf16");
    }
    if let Some(n) = args.threads {
        tch::set_num_threads(n);
    }
    let threads = tch::get_num_threads();
    let load_before = load_average();
    let names = tasks::resolve(&args.tasks)?;
    let scratch = tempfile::tempdir().context("creating a temporary folder for the checkpoint")?;
    let init = match &args.checkpoint {
        Some(dir) => dir.to_string_lossy().into_owned(),
        None => args.model.clone(),
    };
    let mut policy = Policy::create(&init, scratch.path(), args.value_mlp_dim, Device::Cpu, args.seed)?;
    let checkpoint_dir = match &args.checkpoint {
        Some(dir) => dir.clone(),
        None => scratch.path().join(format!("init-{}", args.model)),
    };
    let params = policy.checkpoint.model.config.num_parameters()?;
    let mut runs = Vec::new();
    for mode in &args.modes {
        eprintln!("bench rollout: vla-rl, {mode}");
        let &(_, column, overlapped, dtype) = MODES.iter().find(|(name, ..)| name == mode).expect("checked");
        runs.push(run_trainer(&mut policy, &args, &names, overlapped, column, dtype)?);
    }
    let mut versions = None;
    if args.baseline {
        for dtype in &args.baseline_dtypes {
            let (run, v) = run_baseline(&args, &checkpoint_dir, threads, dtype)?;
            runs.push(run);
            versions = Some(v);
        }
    }
    let load_after = load_average();
    let report =
        rollout_report(&args, &runs, params, threads, versions.as_deref(), &load_before, &load_after);
    print!("{report}");
    if let Some(out) = &args.out {
        std::fs::write(out, &report).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

/// The 1-, 5- and 15-minute load averages, as /proc/loadavg has them.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// The Rust runs: (mode name, breakdown column, `env.overlap`, `ppo.rollout_dtype`).
const MODES: [(&str, &str, bool, RolloutDtype); 6] = [
    ("sequential", "vla-rl sequential", false, RolloutDtype::F32),
    ("overlapped", "vla-rl overlapped", true, RolloutDtype::F32),
    ("sequential-bf16", "vla-rl sequential bf16", false, RolloutDtype::Bf16),
    ("overlapped-bf16", "vla-rl overlapped bf16", true, RolloutDtype::Bf16),
    ("sequential-mixed", "vla-rl sequential mixed", false, RolloutDtype::Mixed),
    ("overlapped-mixed", "vla-rl overlapped mixed", true, RolloutDtype::Mixed),
];

/// One mode: the trainer's rollout at its defaults (LoRA adapters merged for sampling, vision
/// frozen, patch embeddings stored) but with `advantage = "gae"` and the bench's sizes; an
/// untimed warm-up rollout of `--warmup` steps, then the timed one of `--steps`.
fn run_trainer(
    policy: &mut Policy,
    args: &RolloutBenchArgs,
    names: &[String],
    overlapped: bool,
    column: &'static str,
    dtype: RolloutDtype,
) -> Result<Run> {
    ensure!(
        !overlapped || (args.envs >= 2 && args.workers >= 2),
        "the overlapped rollout needs at least 2 environments and 2 workers (--envs {}, --workers {})",
        args.envs,
        args.workers
    );
    let started = Instant::now();
    let mut config = TrainConfig::load(None, &[])?;
    config.seed = args.seed;
    config.env.num_envs = args.envs;
    config.env.workers = args.workers;
    config.env.image_size = args.image_size;
    config.env.overlap = overlapped;
    config.ppo.advantage = Advantage::Gae;
    config.ppo.temperature = args.temperature;
    config.ppo.rollout_dtype = dtype;
    config.ppo.rollout_steps = args.warmup.max(1);
    policy.prepare_for_rl(&config.ppo, config.seed)?;
    let mut env = trainer::run::make_env(&config, names)?;
    let mut trainer = PpoTrainer::new(
        &*policy,
        config.ppo.clone(),
        config.actor_lr(),
        Curriculum::new(config.curriculum),
        trainer::run::rl_candidates(&config, names),
        config.seed,
    )?;
    trainer.overlap = overlapped;
    let setup = started.elapsed().as_secs_f64();
    trainer.seed_iteration();
    trainer.rollout(policy, &mut env, None)?;
    trainer.config.rollout_steps = args.steps;
    trainer.seed_iteration();
    let before = trainer.env_steps;
    let mut timings = RolloutTimings::default();
    policy.time_stages(true);
    let clock = Instant::now();
    let rollout = trainer.rollout(policy, &mut env, Some(&mut timings))?;
    let wall = clock.elapsed().as_secs_f64();
    let stages = stage_seconds(&timings, policy);
    policy.time_stages(false);
    let env_steps = (trainer.env_steps - before) as usize;
    ensure!(
        env_steps == args.envs * args.steps,
        "{env_steps} env steps, expected {}",
        args.envs * args.steps
    );
    ensure!(
        rollout.lost_episodes == 0,
        "{} episodes lost to env faults during the benchmark",
        rollout.lost_episodes
    );
    let workers = env.groups().len();
    let schedule = if overlapped {
        format!(
            "vla-rl, overlapped (the trainer's default; {workers} worker blocks of {} env(s), each stepping while \
             the next block's actions are inferred",
            args.envs.div_ceil(workers)
        )
    } else {
        format!("vla-rl, sequential (env.overlap = false; {workers} workers")
    };
    let sampler = match dtype {
        RolloutDtype::Bf16 => "; bf16 sampler",
        RolloutDtype::Mixed => "; mixed sampler: bf16 towers and prefill, f32 decode",
        RolloutDtype::F32 => "",
    };
    Ok(Run {
        column,
        label: format!("{schedule}{sampler})"),
        env_steps,
        wall,
        setup,
        stages,
        hidden_env: overlapped.then_some(timings.env_in_flight - timings.env_step),
        episodes: rollout.episodes.len() + rollout.lost_episodes as usize,
    })
}

fn run_baseline(
    args: &RolloutBenchArgs,
    checkpoint: &std::path::Path,
    threads: i32,
    dtype: &str,
) -> Result<(Run, String)> {
    let python = args.python.clone().unwrap_or_else(default_python);
    let script = workspace_path("benches/baseline/rollout_torch.py");
    eprintln!("bench rollout: baseline ({})", script.display());
    let out = Command::new(&python)
        .arg(&script)
        .arg(checkpoint)
        .args(["--tasks", &args.tasks])
        .args(["--envs", &args.envs.to_string()])
        .args(["--steps", &args.steps.to_string()])
        .args(["--warmup", &args.warmup.to_string()])
        .args(["--image-size", &args.image_size.to_string()])
        .args(["--temperature", &args.temperature.to_string()])
        .args(["--value-mlp-dim", &args.value_mlp_dim.to_string()])
        .args(["--threads", &threads.to_string()])
        .args(["--seed", &args.seed.to_string()])
        .args(["--dtype", dtype])
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("running {} {}", python.display(), script.display()))?;
    let v = baseline_json(&out, &script)?;
    let line = v.to_string();
    let num =
        |key: &str| v[key].as_f64().with_context(|| format!("baseline JSON: no number `{key}` in {line}"));
    let stages = v["stages"]
        .as_object()
        .context("baseline JSON: no `stages` object")?
        .iter()
        .map(|(k, s)| {
            Ok((k.clone(), s.as_f64().with_context(|| format!("baseline stage {k}: not a number"))?))
        })
        .collect::<Result<BTreeMap<_, _>>>()?;
    let versions = format!(
        "torch {}, transformers {}, timm {}, gymnasium {}; threads {}",
        v["torch"].as_str().unwrap_or("?"),
        v["transformers"].as_str().unwrap_or("?"),
        v["timm"].as_str().unwrap_or("?"),
        v["gymnasium"].as_str().unwrap_or("?"),
        v["threads"]
    );
    let run = Run {
        column: if dtype == "bf16" { "baseline bf16" } else { "baseline" },
        label: format!(
            "baseline: PyTorch + HF transformers/timm, AsyncVectorEnv ({} processes){}",
            args.envs,
            if dtype == "bf16" { ", model in bf16" } else { "" }
        ),
        env_steps: num("env_steps")? as usize,
        wall: num("wall_s")?,
        setup: num("setup_s")?,
        stages,
        hidden_env: None,
        episodes: num("episodes")? as usize,
    };
    Ok((run, versions))
}

fn rollout_report(
    args: &RolloutBenchArgs,
    runs: &[Run],
    params: u64,
    threads: i32,
    versions: Option<&str>,
    load_before: &str,
    load_after: &str,
) -> String {
    let model = match &args.checkpoint {
        Some(dir) => format!("checkpoint {}", dir.display()),
        None => format!("`{}` (random weights)", args.model),
    };
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{model}, {:.1}M parameters; {} envs on `{}`, {}x{} images; temperature {}; {} timed steps per \
         env after {} warm-up steps; intra-op threads: {threads}; load average before {load_before}, \
         after {load_after}. Baseline: {}.\n",
        params as f64 / 1e6,
        args.envs,
        args.tasks,
        args.image_size,
        args.image_size,
        args.temperature,
        args.steps,
        args.warmup,
        versions.unwrap_or("not run")
    );
    let base = runs.iter().find(|r| r.column == "baseline").map(Run::env_steps_per_s);
    let _ = writeln!(s, "| runner | env-steps/s | vs baseline | timed wall s | set-up s | episodes ended |");
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|");
    for r in runs {
        let ratio = base.map_or("-".into(), |b| format!("{:.2}x", r.env_steps_per_s() / b));
        let _ = writeln!(
            s,
            "| {} | {:.1} | {ratio} | {:.2} | {:.1} | {} |",
            r.label,
            r.env_steps_per_s(),
            r.wall,
            r.setup,
            r.episodes
        );
    }
    let _ = writeln!(s, "\nPer env step, µs (share of the wall time):\n");
    let mut header = String::from("| stage |");
    let mut rule = String::from("|---|");
    for r in runs {
        let _ = write!(header, " {} |", r.column);
        rule.push_str("---:|");
    }
    let _ = writeln!(s, "{header}\n{rule}");
    let per = |r: &Run, secs: f64| {
        format!("{:.0} ({:.1}%)", secs / r.env_steps as f64 * 1e6, 100.0 * secs / r.wall)
    };
    for (key, label) in STAGES {
        let _ = write!(s, "| {label} |");
        for r in runs {
            let _ = write!(s, " {} |", r.stages.get(*key).map_or("-".into(), |&v| per(r, v)));
        }
        let _ = writeln!(s);
    }
    let _ = write!(s, "| other (loop, specs, unaccounted) |");
    for r in runs {
        let _ = write!(s, " {} |", per(r, r.wall - r.stages.values().sum::<f64>()));
    }
    let _ = write!(s, "\n| **wall** |");
    for r in runs {
        let _ = write!(s, " **{:.0}** |", r.wall / r.env_steps as f64 * 1e6);
    }
    let _ = writeln!(s);
    for r in runs.iter().filter(|r| r.hidden_env.is_some()) {
        let _ = writeln!(
            s,
            "\n{}: env stepping that ran while the main process computed (hidden): {:.0} µs per env step.",
            r.label,
            r.hidden_env.unwrap_or(0.0) / r.env_steps as f64 * 1e6
        );
    }
    let _ = writeln!(s, "\n{}", where_the_time_goes(runs));
    s
}

/// The profile in sentences: the largest stages of each runner, the model's share and what
/// overlapping bought.
fn where_the_time_goes(runs: &[Run]) -> String {
    let mut s = String::new();
    for r in runs {
        let mut top: Vec<(&str, f64)> =
            STAGES.iter().filter_map(|(k, label)| r.stages.get(*k).map(|&v| (*label, v))).collect();
        top.sort_by(|a, b| b.1.total_cmp(&a.1));
        let model: f64 =
            ["preprocess", "vision", "prompts", "assemble", "prefill", "decode", "sampling", "value"]
                .iter()
                .filter_map(|k| r.stages.get(*k))
                .sum();
        let _ = writeln!(
            s,
            "- {}: largest {}; the policy (preprocess to value head) {:.0}% of the wall time.",
            r.label,
            top.iter()
                .take(3)
                .map(|(l, v)| format!("{l} {:.0}%", 100.0 * v / r.wall))
                .collect::<Vec<_>>()
                .join(", "),
            100.0 * model / r.wall
        );
    }
    let rate = |column: &str| runs.iter().find(|r| r.column == column).map(Run::env_steps_per_s);
    if let (Some(seq), Some(ovl)) = (rate("vla-rl sequential"), rate("vla-rl overlapped")) {
        let _ = writeln!(
            s,
            "- Overlapping env stepping with inference: {seq:.1} -> {ovl:.1} env-steps/s ({:.2}x).",
            ovl / seq
        );
    }
    if let (Some(f32_), Some(bf16)) = (rate("vla-rl overlapped"), rate("vla-rl overlapped bf16")) {
        let _ = writeln!(
            s,
            "- The bf16 sampler, overlapped: {f32_:.1} -> {bf16:.1} env-steps/s ({:.2}x).",
            bf16 / f32_
        );
    }
    if let (Some(bf16), Some(mixed)) = (rate("vla-rl overlapped bf16"), rate("vla-rl overlapped mixed")) {
        let _ = writeln!(
            s,
            "- f32 decode steps beside the bf16 prefill (mixed), overlapped: {bf16:.1} -> {mixed:.1} env-steps/s ({:.2}x).",
            mixed / bf16
        );
    }
    if let (Some(ours), Some(theirs)) = (rate("vla-rl overlapped bf16"), rate("baseline bf16")) {
        let _ = writeln!(
            s,
            "- bf16 on both sides: vla-rl overlapped {ours:.1} vs baseline {theirs:.1} env-steps/s ({:.2}x).",
            ours / theirs
        );
    }
    s
}
