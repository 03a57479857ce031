//! `vla-rl`: online RL of vision-language-action policies.

mod actor_bench;
mod bench_cmd;
mod envs_cmd;
mod model_cmd;
mod rprm_cmd;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use trainer::config::TrainConfig;

#[derive(Parser)]
#[command(
    name = "vla-rl",
    version,
    about = "Online RL of vision-language-action robot policies (OpenVLA, HyperVLA) on MuJoCo tasks",
    long_about = "Without a subcommand: the main job (`train`) — expert demonstrations, SFT, evaluation, \
                  PPO, evaluation — on the built-in defaults (configs/default.toml) or the given config."
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    train: TrainArgs,
}

#[derive(Args, Clone, Default)]
struct TrainArgs {
    /// A run configuration (TOML); default: the built-in configs/default.toml.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Tasks: a suite, a set (tabletop_40, libero_40) or a comma-separated list (= --set tasks=...).
    #[arg(long, global = true)]
    tasks: Option<String>,
    /// The actor SFT and RL train: openvla or hypervla (= --set model.actor=...).
    #[arg(long, global = true, value_parser = ["openvla", "hypervla"])]
    actor: Option<String>,
    /// Override a config field, e.g. --set ppo.iterations=5 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", global = true)]
    overrides: Vec<String>,
    /// Continue the run folder's RL stage from its newest checkpoint (if it has one).
    #[arg(long, global = true)]
    resume: bool,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: demos -> SFT -> eval -> PPO -> eval (the default).
    Train,
    /// Stage 1 alone: record the expert demonstrations into the run folder (cached).
    Demos,
    /// Stages 1-2: demonstrations, then SFT into <run>/sft (each cached).
    Sft,
    /// Evaluate one policy of the run folder on held-out init states (the config's `eval`).
    Eval {
        /// latest (newest RL checkpoint, else SFT), sft, an RL checkpoint or a HF checkpoint folder.
        #[arg(long, default_value = "latest")]
        policy: String,
        /// Also write every evaluated episode here, in the demonstrations' format (e.g. failed
        /// rollouts as the RPRM's negative examples).
        #[arg(long, value_name = "DIR")]
        save_episodes: Option<PathBuf>,
    },
    /// Print the resolved configuration (defaults + file + overrides) as TOML.
    Config,
    /// Environments: list, benchmark, record demonstrations.
    #[command(subcommand)]
    Envs(envs_cmd::EnvsCommand),
    /// Write a randomly initialised OpenVLA checkpoint (any built-in config or a config.json).
    InitModel(model_cmd::InitModelArgs),
    /// Predict one action from an image and an instruction (greedy, as upstream predict_action).
    Predict(model_cmd::PredictArgs),
    /// Learning curves of run folders in one PNG: rollout success vs env steps (pooled, Wilson
    /// intervals) and held-out success before/after RL.
    Curves {
        /// LABEL=RUN_DIR (repeatable), e.g. --run sparse=runs/exp11.
        #[arg(long = "run", value_name = "LABEL=DIR", required = true)]
        runs: Vec<String>,
        #[arg(long)]
        out: PathBuf,
        /// Iterations pooled per point.
        #[arg(long, default_value_t = 10)]
        window: usize,
    },
    /// Benchmarks.
    #[command(subcommand)]
    Bench(model_cmd::BenchCommand),
    /// The process reward model (RPRM): pseudo-labels from demonstrations.
    #[command(subcommand)]
    Rprm(rprm_cmd::RprmCommand),
    /// Sweeps: arms (config overrides) x seeds at one budget, each a normal run folder under
    /// <runs_dir>/sweeps/<name>/, and a report over the arms (docs/TRAINER.md, "Sweeps").
    /// `--set` and `--tasks` apply to every arm, after the sweep file's own.
    #[command(subcommand)]
    Sweep(SweepCommand),
}

#[derive(Subcommand)]
enum SweepCommand {
    /// Run every (arm, seed) of the sweep file not finished yet (finished runs are skipped,
    /// interrupted ones resume), then write the report.
    Run {
        /// The sweep file (TOML, e.g. configs/sweeps/reward_curriculum.toml).
        file: PathBuf,
        /// Runs at once, each pinned to its share of the cores (default: the file's `parallel`).
        #[arg(long)]
        parallel: Option<usize>,
        /// Validate every arm's config and print the plan (stages, runs, commands); run nothing.
        #[arg(long)]
        dry_run: bool,
        #[command(flatten)]
        report: ReportArgs,
    },
    /// Write the report of the sweep's finished runs: summary.csv, summary.md and success.png
    /// in <runs_dir>/sweeps/<name>/ (give the same --set as the sweep had, if any).
    Report {
        file: PathBuf,
        #[command(flatten)]
        report: ReportArgs,
    },
}

#[derive(Args)]
struct ReportArgs {
    /// Rollout success the "env steps to" column waits for (pooled over seeds, per window).
    #[arg(long, default_value_t = 0.3)]
    threshold: f64,
    /// PPO iterations pooled per point of the curves and of the threshold.
    #[arg(long, default_value_t = 10)]
    window: usize,
}

impl ReportArgs {
    fn options(&self) -> Result<experiments::sweep::ReportOptions> {
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.threshold),
            "--threshold {}: a success rate in [0, 1]",
            self.threshold
        );
        anyhow::ensure!(self.window >= 1, "--window must be ≥ 1");
        Ok(experiments::sweep::ReportOptions { threshold: self.threshold, window: self.window })
    }
}

/// A sweep file's plan, with the command line's `--set` / `--tasks` over every arm.
fn sweep_plan(file: &std::path::Path, args: &TrainArgs) -> Result<experiments::sweep::Plan> {
    anyhow::ensure!(
        args.config.is_none(),
        "--config does not apply to a sweep: name the config as `base` in the sweep file"
    );
    let mut extra = args.overrides.clone();
    if let Some(tasks) = &args.tasks {
        extra.push(format!("tasks={tasks:?}"));
    }
    experiments::sweep::Plan::load(file, &extra)
}

fn sweep(command: SweepCommand, args: &TrainArgs) -> Result<()> {
    match command {
        SweepCommand::Run { file, parallel, dry_run, report } => {
            let plan = sweep_plan(&file, args)?;
            let report = report.options()?;
            experiments::sweep::check_tasks(&plan)?;
            if dry_run {
                print!("{}", plan.describe("vla-rl"));
                return Ok(());
            }
            let exe = std::env::current_exe().context("locating the vla-rl binary")?;
            let opts = experiments::sweep::RunOptions { parallel: parallel.unwrap_or(plan.parallel), report };
            experiments::sweep::run(&plan, &exe, &opts)
        }
        SweepCommand::Report { file, report } => {
            let plan = sweep_plan(&file, args)?;
            let report = report.options()?;
            let summaries = experiments::sweep::write_report(&plan, &report)?;
            println!("{}", experiments::sweep::summary_table(&summaries, &report));
            for f in ["summary.csv", "summary.md", "success.png"].map(|f| plan.dir.join(f)) {
                if f.is_file() {
                    println!("written: {}", f.display());
                }
            }
            Ok(())
        }
    }
}

fn load_config(args: &TrainArgs) -> Result<TrainConfig> {
    let mut overrides = args.overrides.clone();
    if let Some(tasks) = &args.tasks {
        overrides.push(format!("tasks={tasks:?}"));
    }
    if let Some(actor) = &args.actor {
        overrides.push(format!("model.actor={actor:?}"));
    }
    TrainConfig::load(args.config.as_deref(), &overrides)
}

fn main() -> Result<()> {
    // A worker process started by the rollout engine runs the worker loop instead of the CLI.
    rollout::worker::run_if_worker();
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Envs(command)) => envs_cmd::run(command),
        Some(Command::InitModel(args)) => model_cmd::init_model(args),
        Some(Command::Predict(args)) => model_cmd::predict(args),
        Some(Command::Bench(command)) => model_cmd::bench(command),
        Some(Command::Curves { runs, out, window }) => {
            let runs = runs
                .iter()
                .map(|r| {
                    // The last '=': labels may hold one ("lambda=0.5").
                    let (label, dir) = r
                        .rsplit_once('=')
                        .ok_or_else(|| anyhow::anyhow!("--run {r:?}: expected LABEL=RUN_DIR"))?;
                    Ok((label.to_string(), PathBuf::from(dir)))
                })
                .collect::<Result<Vec<_>>>()?;
            for c in experiments::curves::plot_runs(&runs, window, &out)? {
                let last = c.points.last().map_or(0.0, |p| p.1);
                let held: Vec<String> = c.held_out.iter().map(|h| format!("{:.1}%", 100.0 * h.1)).collect();
                println!("{:<16} last window {:.1}%  held-out {}", c.label, 100.0 * last, held.join(" -> "));
            }
            println!("written: {}", out.display());
            Ok(())
        }
        Some(Command::Rprm(command)) => rprm_cmd::run(command, &load_config(&cli.train)?),
        Some(Command::Sweep(command)) => sweep(command, &cli.train),
        Some(Command::Eval { policy, save_episodes }) => {
            trainer::pipeline::evaluate_command(&load_config(&cli.train)?, &policy, save_episodes.as_deref())
        }
        Some(Command::Config) => {
            print!("{}", toml::to_string_pretty(&load_config(&cli.train)?)?);
            Ok(())
        }
        Some(Command::Train) | None => trainer::pipeline::run(&load_config(&cli.train)?, cli.train.resume),
        Some(Command::Demos) => {
            trainer::pipeline::run_until(&load_config(&cli.train)?, false, trainer::pipeline::Until::Demos)
        }
        Some(Command::Sft) => {
            trainer::pipeline::run_until(&load_config(&cli.train)?, false, trainer::pipeline::Until::Sft)
        }
    }
}
