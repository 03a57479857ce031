//! `vla-rl sweep run|report`: arms x seeds of a sweep file, each a normal run folder, and the
//! report over them (docs/TRAINER.md, "Sweeps").

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use super::train::TrainArgs;

#[derive(Subcommand)]
pub enum SweepCommand {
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
        #[command(flatten)]
        args: TrainArgs,
    },
    /// Write the report of the sweep's finished runs: summary.csv, summary.md and success.png
    /// in <runs_dir>/sweeps/<name>/ (give the same --set as the sweep had, if any).
    Report {
        file: PathBuf,
        #[command(flatten)]
        report: ReportArgs,
        #[command(flatten)]
        args: TrainArgs,
    },
}

#[derive(Args)]
pub struct ReportArgs {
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

/// `top`: the run arguments given before `sweep`.
pub fn run(command: SweepCommand, top: &TrainArgs) -> Result<()> {
    match command {
        SweepCommand::Run { file, parallel, dry_run, report, args } => {
            let plan = sweep_plan(&file, &top.then(&args))?;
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
        SweepCommand::Report { file, report, args } => {
            let plan = sweep_plan(&file, &top.then(&args))?;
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
