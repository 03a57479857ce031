//! `vla-rl`: online RL of vision-language-action policies.

mod envs_cmd;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "vla-rl",
    version,
    about = "Online RL of vision-language-action robot policies (OpenVLA, HyperVLA) on MuJoCo tasks"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Tasks of the main job: a suite, a set (tabletop_40, libero_40) or a comma-separated list.
    #[arg(long, default_value = "tabletop_spatial")]
    tasks: String,
}

#[derive(Subcommand)]
enum Command {
    /// Environments: list, benchmark, record demonstrations.
    #[command(subcommand)]
    Envs(envs_cmd::EnvsCommand),
}

fn main() -> Result<()> {
    // A worker process started by the rollout engine runs the worker loop instead of the CLI.
    rollout::worker::run_if_worker();
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Envs(command)) => envs_cmd::run(command),
        None => {
            eprintln!(
                "the trainer is not built yet: running the environment benchmark on `{}` instead",
                cli.tasks
            );
            envs_cmd::run(envs_cmd::EnvsCommand::Bench(envs_cmd::BenchArgs {
                tasks: cli.tasks,
                workers: 2,
                envs: 8,
                steps: 100,
                image_size: 128,
                seed: 0,
            }))
        }
    }
}
