//! Experiments over many runs, on top of the trainer:
//!
//! - `sweep`: a sweep file's arms × seeds, planned into run folders with their shared SFT and
//!   RPRM stages, run as subprocesses of `vla-rl` (a few at once, each pinned to its cores),
//!   and one report comparing the arms (`summary.csv`, `summary.md`, `success.png`).
//! - `curves`: learning curves read back from run folders (`metrics.jsonl`, the held-out
//!   evaluations), pooled over iterations and runs, plotted to PNG.
//!
//! The trainer trains one run, in one process, from one config; experiments compare many runs
//! and only read what the runs leave in their folders. Kept apart, the trainer knows nothing of
//! sweeps, and orchestration (processes, CPU pinning, reports) stays out of the training code.
//! This crate depends on `trainer` (for its config, statistics and progress bar), never the
//! reverse.
pub mod curves;
pub mod sweep;
