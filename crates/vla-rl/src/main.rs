//! `vla-rl`: online RL of vision-language-action policies.

mod commands;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use commands::train::TrainArgs;
use commands::{
    bench, curves, demos, dist_check, envs, export, init_model, predict, rprm, serve, sweep, train,
};
use trainer::run::Until;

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

#[derive(Subcommand)]
enum Command {
    /// The main job: demos -> SFT -> eval -> PPO -> eval (the default).
    Train(TrainArgs),
    /// Stage 1 alone: record the expert demonstrations into the run folder (cached); or
    /// `demos import-libero`: LIBERO's demonstration files into a demonstrations folder.
    Demos(demos::DemosArgs),
    /// Stages 1-2: demonstrations, then SFT into <run>/sft (each cached).
    Sft(TrainArgs),
    /// Evaluate one policy of the run folder on held-out init states (the config's `eval`).
    Eval {
        #[command(flatten)]
        args: TrainArgs,
        /// latest (newest RL checkpoint, else SFT), sft, an iteration number, an RL checkpoint or a
        /// HF checkpoint folder.
        #[arg(long, default_value = "latest")]
        policy: String,
        /// Also write every evaluated episode here, in the demonstrations' format (e.g. failed
        /// rollouts as the RPRM's negative examples).
        #[arg(long, value_name = "DIR")]
        save_episodes: Option<PathBuf>,
    },
    /// Print the resolved configuration (defaults + file + overrides) as TOML.
    Config(TrainArgs),
    /// Environments: list, benchmark, record demonstrations.
    #[command(subcommand)]
    Envs(envs::EnvsCommand),
    /// Write a randomly initialised OpenVLA checkpoint (any built-in config or a config.json).
    InitModel(init_model::InitModelArgs),
    /// Predict one action from an image and an instruction (greedy, as upstream predict_action).
    Predict(predict::PredictArgs),
    /// Export one policy of a run folder: a merged HF model folder (`hf`) or its LoRA adapters
    /// for transformers + peft (`peft`); docs/EXPORT.md.
    Export(export::ExportArgs),
    /// An action server speaking OpenVLA's deploy REST protocol (POST /act), batching
    /// concurrent requests; docs/EXPORT.md.
    Serve(serve::ServeArgs),
    /// Learning curves of run folders in one PNG: rollout success vs env steps (pooled, Wilson
    /// intervals) and held-out success before/after RL.
    Curves(curves::CurvesArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// The process reward model (RPRM): pseudo-labels from demonstrations.
    #[command(subcommand)]
    Rprm(rprm::RprmCommand),
    /// Sweeps: arms (config overrides) x seeds at one budget, each a normal run folder under
    /// <runs_dir>/sweeps/<name>/, and a report over the arms (docs/TRAINER.md, "Sweeps").
    /// `--set` and `--tasks` apply to every arm, after the sweep file's own.
    #[command(subcommand)]
    Sweep(sweep::SweepCommand),
    /// Checks of the data-parallel route (tests/distributed.rs runs them under torchrun).
    #[command(subcommand, hide = true)]
    DistCheck(dist_check::DistCheckCommand),
}

fn main() -> Result<()> {
    // A worker process started by the rollout engine runs the worker loop instead of the CLI.
    rollout::worker::run_if_worker();
    let cli = Cli::parse();
    let top = &cli.train;
    match cli.command {
        None => train::run(top, Until::All),
        Some(Command::Train(args)) => train::run(&top.then(&args), Until::All),
        Some(Command::Demos(demos::DemosArgs {
            command: Some(demos::DemosCommand::ImportLibero(a)),
            ..
        })) => demos::import_libero(a),
        Some(Command::Demos(demos::DemosArgs { train: args, .. })) => {
            train::run(&top.then(&args), Until::Demos)
        }
        Some(Command::Sft(args)) => train::run(&top.then(&args), Until::Sft),
        Some(Command::Eval { args, policy, save_episodes }) => {
            train::eval(&top.then(&args), &policy, save_episodes.as_deref())
        }
        Some(Command::Config(args)) => train::print_config(&top.then(&args)),
        Some(Command::Envs(command)) => envs::run(command),
        Some(Command::InitModel(a)) => init_model::init_model(a),
        Some(Command::Predict(a)) => predict::predict(a),
        Some(Command::Export(a)) => export::export(a),
        Some(Command::Serve(a)) => serve::serve(a),
        Some(Command::Curves(a)) => curves::run(a),
        Some(Command::Bench(command)) => bench::run(command),
        Some(Command::Rprm(command)) => rprm::run(command, top),
        Some(Command::Sweep(command)) => sweep::run(command, top),
        Some(Command::DistCheck(command)) => dist_check::run(command),
    }
}
