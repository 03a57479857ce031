//! `vla-rl envs ...`: list the tasks, benchmark the engine, record expert demonstrations.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use rollout::{tasks, LiberoProtocol, OutOfRange, ResetSpec, VecEnv, VecEnvConfig};

#[derive(Subcommand)]
pub enum EnvsCommand {
    /// Suites, tasks and their instructions.
    List,
    /// Step N environments in K workers with random actions; print throughput and latency.
    Bench(BenchArgs),
    /// Record scripted-expert demonstrations (format: envs/README.md).
    Record(RecordArgs),
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "tabletop_40")]
    pub tasks: String,
    /// Worker processes; a list (e.g. 1,2) runs the benchmark once per value.
    #[arg(long, default_value = "2", value_delimiter = ',')]
    pub workers: Vec<usize>,
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
    #[arg(long, default_value_t = 128)]
    pub image_size: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// LIBERO tasks' image (config `env.libero_protocol`): openvla renders at 256 and
    /// preprocesses as OpenVLA's evaluation; native renders at --image-size.
    #[arg(long, default_value = "openvla", value_parser = ["openvla", "openvla_center_crop", "native"])]
    pub libero_protocol: String,
    /// Also write the results as a markdown table here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<std::path::PathBuf>,
}

#[derive(Args)]
pub struct RecordArgs {
    #[arg(long, default_value = "tabletop_40")]
    pub tasks: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    #[arg(long)]
    pub out: std::path::PathBuf,
    #[arg(long, default_value_t = 128)]
    pub image_size: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Std of Gaussian noise added to the executed actions (labels stay the expert's clean ones).
    #[arg(long, default_value_t = 0.0)]
    pub noise_std: f64,
    /// The motion dims --noise-std perturbs: all six, or the three translations.
    #[arg(long, default_value = "motion", value_parser = str::parse::<tasks::NoiseDims>)]
    pub noise_dims: tasks::NoiseDims,
    /// Per reaching step, the chance of a spurious close of 2-5 steps (the labels stay open).
    #[arg(long, default_value_t = 0.0)]
    pub gripper_noise: f64,
    /// Init states: `fixed` (episode e from fixed state e % 50) or `random` (seed * 1e6 + e).
    #[arg(long, default_value = "fixed", value_parser = str::parse::<tasks::InitStates>)]
    pub init_states: tasks::InitStates,
}

pub fn run(command: EnvsCommand) -> Result<()> {
    match command {
        EnvsCommand::List => list(),
        EnvsCommand::Bench(args) => bench(args),
        EnvsCommand::Record(args) => record(args),
    }
}

fn list() -> Result<()> {
    for (suite, names) in tasks::suites()? {
        println!("{suite} ({} tasks)", names.len());
        if suite.ends_with("_40") {
            continue; // a set of the suites above
        }
        for name in names {
            let info = tasks::task_info(&name)?;
            println!("  {name:<55} {:>4} steps  \"{}\"", info.max_steps, info.instruction);
        }
    }
    Ok(())
}

/// A small deterministic generator for benchmark actions (no model needed).
struct SplitMix(u64);
impl SplitMix {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn bench(args: BenchArgs) -> Result<()> {
    anyhow::ensure!(!args.workers.is_empty(), "--workers: give at least one count");
    let mut table = String::from(
        "| workers | envs | image | env-steps/s | batch step p50 / p99 | episodes ended | start + reset | memory per env | faults |\n\
         |---:|---:|---:|---:|---:|---:|---:|---:|---|\n",
    );
    for &workers in &args.workers {
        table.push_str(&bench_once(&args, workers)?);
    }
    if let Some(out) = &args.out {
        let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
        let text = format!(
            "Random actions in [-1, 1], `{}` ({} envs cycling its tasks), {} batched steps after the \
             reset; load average after: {}. CPU: {}. Memory: resident set of the workers (their \
             envs, renderers and Python) after the reset, per env.\n\n{table}",
            args.tasks,
            args.envs,
            args.steps,
            load.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
            super::bench::cpu_line()
        );
        std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

/// One run with `workers` processes: prints the result line, returns its markdown table row.
fn bench_once(args: &BenchArgs, workers: usize) -> Result<String> {
    let names = tasks::resolve(&args.tasks)?;
    let env_tasks: Vec<String> = (0..args.envs).map(|i| names[i % names.len()].clone()).collect();
    let mut config = VecEnvConfig::new(env_tasks.clone(), args.image_size, workers);
    config.out_of_range = OutOfRange::Clip;
    config.libero_protocol = match args.libero_protocol.as_str() {
        "openvla_center_crop" => LiberoProtocol::OpenvlaCenterCrop,
        "native" => LiberoProtocol::Native,
        _ => LiberoProtocol::Openvla,
    };
    // LIBERO: seconds per env and per reset; the worker's default allowance is for the built-in suite.
    config.step_timeout = Duration::from_secs(600);
    config.start_timeout = Duration::from_secs(1200);
    let started = Instant::now();
    let mut env = VecEnv::new(config)?;
    let mut episode = 0u64;
    let mut next_spec = |task: &str| {
        episode += 1;
        ResetSpec { task: task.to_string(), init_state: None, seed: args.seed.wrapping_add(episode) }
    };
    let specs: Vec<ResetSpec> = env_tasks.iter().map(|t| next_spec(t)).collect();
    env.reset(&specs)?;
    let ready_s = started.elapsed().as_secs_f64();
    let rss_mb: f64 = env.worker_pids().iter().map(|&pid| resident_mb(pid)).sum();
    let per_env_mb = rss_mb / args.envs as f64;
    eprintln!(
        "{} envs in {} workers ready in {ready_s:.1} s; workers' resident memory {rss_mb:.0} MB ({per_env_mb:.0} MB per env)",
        args.envs,
        env.worker_pids().len(),
    );
    let mut rng = SplitMix(args.seed);
    let mut latencies = Vec::with_capacity(args.steps);
    let mut episodes_done = 0usize;
    let t0 = Instant::now();
    for _ in 0..args.steps {
        let actions: Vec<[f32; 7]> =
            (0..args.envs).map(|_| std::array::from_fn(|_| 2.0 * rng.next_f32() - 1.0)).collect();
        let next: Vec<ResetSpec> = (0..args.envs).map(|i| next_spec(env.task(i))).collect();
        let t = Instant::now();
        let steps = env.step(&actions, &next)?;
        latencies.push(t.elapsed());
        episodes_done += steps.iter().filter(|s| s.reset).count();
    }
    let total = t0.elapsed().as_secs_f64();
    latencies.sort();
    let pct = |p: f64| latencies[((latencies.len() as f64 - 1.0) * p).round() as usize];
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let rate = (args.envs * args.steps) as f64 / total;
    println!(
        "{} envs, {} workers, {}x{} images: {:.2} env-steps/s; batch step p50 {:.2} ms, p99 {:.2} ms; {} episodes ended; faults {:?}",
        args.envs,
        env.worker_pids().len(),
        args.image_size,
        args.image_size,
        rate,
        ms(pct(0.5)),
        ms(pct(0.99)),
        episodes_done,
        env.stats()
    );
    let stats = env.stats();
    Ok(format!(
        "| {} | {} | {}x{} | {rate:.2} | {:.1} / {:.1} ms | {episodes_done} | {ready_s:.0} s | {per_env_mb:.0} MB | {} restarts, {} lost episodes |\n",
        env.worker_pids().len(),
        args.envs,
        args.image_size,
        args.image_size,
        ms(pct(0.5)),
        ms(pct(0.99)),
        stats.worker_restarts,
        stats.lost_episodes
    ))
}

/// A process's resident memory (VmRSS) in MB; 0 if it cannot be read.
fn resident_mb(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn record(args: RecordArgs) -> Result<()> {
    let names = tasks::resolve(&args.tasks)?;
    let how = tasks::Recording {
        episodes_per_task: args.episodes,
        image_size: args.image_size,
        seed: args.seed,
        noise_std: args.noise_std,
        noise_dims: args.noise_dims,
        gripper_noise: args.gripper_noise,
        init_states: args.init_states,
    };
    tasks::record_demos(&names, &how, &args.out)?;
    println!("demonstrations written to {} (index.json lists them)", args.out.display());
    Ok(())
}
