//! The VLA-RL trainer, in layers that depend only downwards:
//!
//! - `config`: the one run configuration (`configs/*.toml`), typed, validated before anything
//!   runs; `demos` (the demonstration set SFT and the RPRM read), `stats`, `progress`.
//! - `actors/`: the policies, one folder each (the OpenVLA VLA, HyperVLA), behind the `Actor`
//!   trait the rollout, the update and evaluation use; each folder holds its actor and its SFT.
//! - `rl/`: PPO itself, readable top to bottom (`rl::PpoTrainer::iterate`: rollout, advantages,
//!   update, summary), with the algorithm's maths in small functions (`advantages`, `ppo`),
//!   the dense reward's shaping in one type and the curriculum. No file I/O, no logging.
//! - `run/`: the main job stage by stage (`run::run`), evaluation, RL checkpoints, TensorBoard
//!   and `metrics.jsonl`, the RPRM stage, the run folder's lock.
//!
//! Experiments over many runs (sweeps, learning curves) live in the `experiments` crate, the
//! command line in `vla-rl`.
pub mod actors;
pub mod augment;
pub mod config;
pub mod demos;
/// AdamW lives with the model crate, so the reward model trains with the same optimiser.
pub use openvla::optim;
pub mod progress;
pub mod rl;
pub mod run;
pub mod stats;
pub mod unnorm;
