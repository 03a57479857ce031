//! The main job and its stages on one run folder: `vla-rl [train]`, `demos`, `sft`, `eval`,
//! `config`, and the arguments every run command shares (`--config`, `--tasks`, `--actor`,
//! `--set`, `--resume`).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use trainer::config::TrainConfig;
use trainer::run::Until;

#[derive(Args, Clone, Default)]
pub struct TrainArgs {
    /// A run configuration (TOML); default: the built-in configs/default.toml.
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    /// Tasks: a suite, a set (tabletop_40, libero_40) or a comma-separated list (= --set tasks=...).
    #[arg(long, global = true)]
    pub tasks: Option<String>,
    /// The actor SFT and RL train: openvla or hypervla (= --set model.actor=...).
    #[arg(long, global = true, value_parser = ["openvla", "hypervla"])]
    pub actor: Option<String>,
    /// Override a config field, e.g. --set ppo.iterations=5 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", global = true)]
    pub overrides: Vec<String>,
    /// Continue the run folder's RL stage from its newest checkpoint (if it has one).
    #[arg(long, global = true)]
    pub resume: bool,
}

/// The run configuration: defaults, `--config`, then `--set`, `--tasks` and `--actor`.
pub fn load_config(args: &TrainArgs) -> Result<TrainConfig> {
    let mut overrides = args.overrides.clone();
    if let Some(tasks) = &args.tasks {
        overrides.push(format!("tasks={tasks:?}"));
    }
    if let Some(actor) = &args.actor {
        overrides.push(format!("model.actor={actor:?}"));
    }
    TrainConfig::load(args.config.as_deref(), &overrides)
}

/// The main job (`until` All) or its first stages.
pub fn run(args: &TrainArgs, until: Until) -> Result<()> {
    let resume = until == Until::All && args.resume;
    trainer::run::run_until(&load_config(args)?, resume, until)
}

/// `vla-rl eval`: one policy of the run folder on the held-out episodes.
pub fn eval(args: &TrainArgs, policy: &str, save_episodes: Option<&std::path::Path>) -> Result<()> {
    trainer::run::evaluate_command(&load_config(args)?, policy, save_episodes)
}

/// `vla-rl config`: the resolved configuration, as TOML.
pub fn print_config(args: &TrainArgs) -> Result<()> {
    print!("{}", toml::to_string_pretty(&load_config(args)?)?);
    Ok(())
}
