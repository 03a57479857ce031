//! Sweeps: one budget, many arms (sets of config overrides), each run once per seed, every run a
//! normal run folder under `<runs_dir>/sweeps/<name>/`, then one report over the arms
//! (docs/TRAINER.md, "Sweeps").
//!
//! A sweep file (`configs/sweeps/*.toml`, [`SweepFile`]) names the arms either as a `[grid]`
//! (the cartesian product of field = [values]) or as a list of `[[arms]]`. Each run is a
//! subprocess of the same binary (`vla-rl train ... --resume`), so a killed sweep resumes every
//! unfinished run and skips the finished ones (`eval_after.json` present).
//!
//! Runs of one seed whose demos/SFT inputs are identical share them: the stage runs once into
//! `shared-s<seed>-sft-<hash>/` (`vla-rl sft`) and its `demos/` and `sft/` are hard-linked into
//! each run folder before the run starts, where the pipeline finds them cached. The RPRM of the
//! dense-reward arms is shared the same way (`vla-rl rprm collect` + `rprm train` into
//! `shared-s<seed>-rprm-<hash>/`, its `rprm/model/` linked). See [`stage_key`] for what
//! "identical" means.
//!
//! The modules follow a sweep's life: `file` reads the sweep file into arms, `plan`
//! resolves every run's config and the commands that run it, `stage` finds the stages runs
//! can share and links their output, `schedule` runs the jobs (a run waits for the stages it
//! takes output from) through `process`, which starts each one pinned to its cores, and
//! `report` compares the arms from what the runs left in their folders.

mod file;
mod plan;
mod process;
mod report;
mod schedule;
mod stage;

#[cfg(test)]
mod fixtures;

pub use file::{Arm, ArmSpec, Grid, SweepFile};
pub use plan::{check_tasks, Plan, Run};
pub use process::split_cpus;
pub use report::{
    summarize_arm, summary_csv, summary_table, write_report, ArmSummary, PooledRate, ReportOptions,
};
pub use schedule::{run, RunOptions};
pub use stage::{stage_key, Stage, StageKind};

/// Sweeps live in `<runs_dir>/sweeps/<name>/`.
pub const SWEEPS_DIR: &str = "sweeps";
