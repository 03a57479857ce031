//! `vla-rl bench rollout`: env-steps/s of a full PPO rollout (the OpenVLA actor sampling at
//! temperature 1 on N environments of the built-in suite, the buffer filled as the trainer fills
//! it), with the time of an env step broken into its stages, side by side with
//! benches/baseline/rollout_torch.py (the same model in PyTorch + HF transformers/timm, stepping
//! the same tasks under gymnasium's AsyncVectorEnv). docs/BENCHMARKS.md has the method.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use rollout::{tasks, EnvStep, OutOfRange, ResetSpec, VecEnv, VecEnvConfig};
use tch::{Device, Tensor};
use trainer::policy::{ActTimings, Policy};

use crate::model_cmd::{default_python, workspace_path};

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
    ("store", "buffer: tokens, logp, value, patches"),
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

/// Stage seconds of the Rust loops.
#[derive(Default)]
struct Stages {
    env_step: f64,
    env_hidden: f64,
    observe: f64,
    act: ActTimings,
    unnormalize: f64,
    store: f64,
    bootstrap: f64,
}

impl Stages {
    fn by_key(&self) -> BTreeMap<String, f64> {
        let a = &self.act;
        [
            ("env_step", self.env_step),
            ("observe", self.observe),
            ("preprocess", a.preprocess),
            ("vision", a.vision),
            ("prompts", a.prompts),
            ("assemble", a.sample.assemble),
            ("prefill", a.sample.prefill),
            ("decode", a.sample.decode),
            ("sampling", a.sample.sampling),
            ("value", a.value),
            ("unnormalize", self.unnormalize),
            ("store", self.store),
            ("bootstrap", self.bootstrap),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

/// What the trainer's rollout buffer keeps per step (`trainer::rl::Buffer`), here only so that
/// the bench pays for it as the trainer does.
#[derive(Default)]
struct Buffer {
    patches: Vec<Tensor>,
    instructions: Vec<String>,
    tokens: Vec<i64>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
}

/// `step` of one group in flight on its own thread: the engine, the outcome and its seconds.
/// A group's step in flight (`VecEnv::send_step`, as the trainer's overlapped rollout): when it
/// was sent.
type InFlight = Instant;

/// A block of environments with its own engine (and workers).
struct Group {
    env: VecEnv,
    images: Vec<u8>,
    side: i64,
    pending: Option<InFlight>,
    buffer: Buffer,
}

impl Group {
    /// The current images as a uint8 [B, H, W, 3] tensor and the instructions, as the trainer
    /// gathers them.
    fn observe(&mut self) -> Result<(Tensor, Vec<String>)> {
        let env = &self.env;
        let b = env.num_envs();
        env.copy_images(&mut self.images);
        let batch = Tensor::from_slice(&self.images).view([b as i64, self.side, self.side, 3]);
        Ok((batch, (0..b).map(|i| env.instruction(i).to_string()).collect()))
    }
}

pub fn rollout(args: RolloutBenchArgs) -> Result<()> {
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
    // As the trainer's RL stage at its defaults: vision frozen (patch embeddings stored), LoRA
    // adapters on the LLM, merged for sampling (the same matmuls as the base weights).
    let mut ppo = trainer::config::TrainConfig::load(None, &[])?.ppo;
    if args.modes.iter().any(|m| m.ends_with("-bf16") || m.ends_with("-mixed")) {
        ppo.rollout_dtype = "bf16".into();
    }
    policy.prepare_for_rl(&ppo, args.seed)?;
    let checkpoint_dir = match &args.checkpoint {
        Some(dir) => dir.clone(),
        None => scratch.path().join(format!("init-{}", args.model)),
    };
    let params = policy.checkpoint.model.config.num_parameters()?;
    let mut runs = Vec::new();
    for mode in &args.modes {
        eprintln!("bench rollout: vla-rl, {mode}");
        let &(_, column, overlapped, dtype) = MODES.iter().find(|(name, ..)| name == mode).expect("checked");
        // The sampler (bf16 or not) is what rollouts use; outside them the f32 policy acts.
        policy.set_decode_in_f32(dtype == "mixed");
        policy.set_in_rollout(dtype != "f32");
        let run = run_rust(&mut policy, &args, &names, overlapped, column, dtype);
        policy.set_in_rollout(false);
        runs.push(run?);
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

/// The bench's episode specs: random layouts, a fresh seed per episode, the env's own task.
struct Specs {
    seed: u64,
    episode: u64,
}

impl Specs {
    fn next(&mut self, task: &str) -> ResetSpec {
        self.episode += 1;
        ResetSpec {
            task: task.to_string(),
            init_state: None,
            seed: self.seed.wrapping_mul(1_000_000).wrapping_add(self.episode),
        }
    }
}

/// The Rust loops: (mode name, breakdown column, overlapped, `ppo.rollout_dtype`).
const MODES: [(&str, &str, bool, &str); 6] = [
    ("sequential", "vla-rl sequential", false, "f32"),
    ("overlapped", "vla-rl overlapped", true, "f32"),
    ("sequential-bf16", "vla-rl sequential bf16", false, "bf16"),
    ("overlapped-bf16", "vla-rl overlapped bf16", true, "bf16"),
    ("sequential-mixed", "vla-rl sequential mixed", false, "mixed"),
    ("overlapped-mixed", "vla-rl overlapped mixed", true, "mixed"),
];

fn run_rust(
    policy: &mut Policy,
    args: &RolloutBenchArgs,
    names: &[String],
    overlapped: bool,
    column: &'static str,
    dtype: &str,
) -> Result<Run> {
    let n = args.envs;
    let count = if overlapped { 2 } else { 1 };
    ensure!(n >= count, "the overlapped loop needs at least 2 environments");
    tch::manual_seed(args.seed as i64);
    let mut specs = Specs { seed: args.seed, episode: 0 };
    let started = Instant::now();
    let per = n.div_ceil(count);
    let mut groups = Vec::with_capacity(count);
    for g in 0..count {
        let envs: Vec<String> =
            (g * per..((g + 1) * per).min(n)).map(|i| names[i % names.len()].clone()).collect();
        let mut config = VecEnvConfig::new(envs.clone(), args.image_size, (args.workers / count).max(1));
        config.out_of_range = OutOfRange::Clip;
        let mut env = VecEnv::new(config)?;
        let first: Vec<ResetSpec> = envs.iter().map(|t| specs.next(t)).collect();
        env.reset(&first)?;
        let layout = env.layout();
        groups.push(Group {
            images: vec![0u8; env.num_envs() * layout.image_len()],
            side: layout.image_size as i64,
            env,
            pending: None,
            buffer: Buffer::default(),
        });
    }
    let setup = started.elapsed().as_secs_f64();
    let mut stages = Stages::default();
    let mut episodes = 0usize;
    let mut clock = Instant::now();
    for t in 0..args.warmup + args.steps {
        if t == args.warmup {
            stages = Stages::default();
            episodes = 0;
            for g in &mut groups {
                g.buffer = Buffer::default();
            }
            clock = Instant::now();
        }
        for g in &mut groups {
            if let Some(h) = g.pending.take() {
                episodes += join_step(g, h, policy, &mut stages)?;
            }
            let timer = Instant::now();
            let (batch, instructions) = g.observe()?;
            stages.observe += timer.elapsed().as_secs_f64();
            let acted = policy.act_timed(&batch, &instructions, args.temperature, Some(&mut stages.act))?;
            let timer = Instant::now();
            let actions = policy.decode_actions(&acted.out.tokens)?;
            stages.unnormalize += timer.elapsed().as_secs_f64();
            let timer = Instant::now();
            let buf = &mut g.buffer;
            buf.patches.push(acted.patches.shallow_clone());
            buf.tokens.extend(Vec::<i64>::try_from(acted.out.tokens.flatten(0, -1))?);
            buf.logp.extend(Vec::<f32>::try_from(&acted.logp)?);
            buf.values.extend(Vec::<f32>::try_from(&acted.values)?);
            buf.instructions.extend(instructions);
            stages.store += timer.elapsed().as_secs_f64();
            let next: Vec<ResetSpec> = {
                let env = &g.env;
                (0..env.num_envs()).map(|i| specs.next(env.task(i))).collect()
            };
            let env = &mut g.env;
            if overlapped {
                // The trainer's overlapped rollout: send, infer the other group, collect.
                env.send_step(0, &actions, &next)?;
                g.pending = Some(Instant::now());
            } else {
                let timer = Instant::now();
                let steps = env.step(&actions, &next);
                stages.env_step += timer.elapsed().as_secs_f64();
                episodes += finish_step(g, &steps?, policy, &mut stages)?;
            }
        }
    }
    for g in &mut groups {
        if let Some(h) = g.pending.take() {
            episodes += join_step(g, h, policy, &mut stages)?;
        }
        // V(s_T), which GAE bootstraps the rollout's last step from.
        let timer = Instant::now();
        let (batch, instructions) = g.observe()?;
        let v = Vec::<f32>::try_from(policy.values(&batch, &instructions)?)?;
        ensure!(v.len() == instructions.len(), "{} values for {} envs", v.len(), instructions.len());
        stages.bootstrap += timer.elapsed().as_secs_f64();
    }
    let wall = clock.elapsed().as_secs_f64();
    let stored: usize = groups.iter().map(|g| g.buffer.logp.len()).sum();
    ensure!(stored == n * args.steps, "the buffer holds {stored} steps, expected {}", n * args.steps);
    Ok(Run {
        column,
        label: {
            let schedule = if overlapped {
                format!(
                    "vla-rl, overlapped (the trainer's default; 2 env groups of {per}, {} worker(s) each",
                    (args.workers / 2).max(1)
                )
            } else {
                format!("vla-rl, sequential (env.overlap = false; {} workers", args.workers.min(n))
            };
            let sampler = match dtype {
                "bf16" => "; bf16 sampler",
                "mixed" => "; mixed sampler: bf16 towers and prefill, f32 decode",
                _ => "",
            };
            format!("{schedule}{sampler})")
        },
        env_steps: n * args.steps,
        wall,
        setup,
        stages: stages.by_key(),
        hidden_env: overlapped.then_some(stages.env_hidden - stages.env_step),
        episodes,
    })
}

/// Waits for a group's step in flight and takes its engine back.
fn join_step(g: &mut Group, sent: InFlight, policy: &mut Policy, stages: &mut Stages) -> Result<usize> {
    let timer = Instant::now();
    let steps = g.env.recv_step(0);
    stages.env_step += timer.elapsed().as_secs_f64();
    // Send to reply: the stepping plus whatever the worker idled before the collect (an upper
    // bound on the stepping that ran hidden).
    stages.env_hidden += sent.elapsed().as_secs_f64();
    finish_step(g, &steps?, policy, stages)
}

/// After a step: values of the truncated episodes' final observations (as the trainer
/// bootstraps them) and the rewards into the buffer; returns the episodes that ended.
fn finish_step(g: &mut Group, steps: &[EnvStep], policy: &mut Policy, stages: &mut Stages) -> Result<usize> {
    let timer = Instant::now();
    let env = &g.env;
    let truncated: Vec<usize> =
        (0..steps.len()).filter(|&i| steps[i].truncated && steps[i].fault.is_none()).collect();
    if !truncated.is_empty() {
        let finals: Vec<u8> = truncated.iter().flat_map(|&i| env.final_obs(i).image.to_vec()).collect();
        let finals = Tensor::from_slice(&finals).view([truncated.len() as i64, g.side, g.side, 3]);
        let instr: Vec<String> = truncated.iter().map(|&i| env.instruction(i).to_string()).collect();
        let v = Vec::<f32>::try_from(policy.values(&finals, &instr)?)?;
        ensure!(v.len() == truncated.len(), "{} values for {} truncated episodes", v.len(), truncated.len());
    }
    g.buffer.rewards.extend(steps.iter().map(|s| s.reward));
    stages.bootstrap += timer.elapsed().as_secs_f64();
    if let Some(fault) = steps.iter().find_map(|s| s.fault.as_ref()) {
        bail!("an environment failed during the benchmark: {fault}");
    }
    Ok(steps.iter().filter(|s| s.reset).count())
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
    let v = crate::model_cmd::baseline_json(&out, &script)?;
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
