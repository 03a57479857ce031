//! The trainer's building blocks that do not depend on a model: advantage estimation, the task
//! curriculum and evaluation statistics. The PPO update itself lives with the actor it trains.
pub mod actor;
pub mod checkpoint;
pub mod config;
pub mod curriculum;
pub mod curves;
pub mod demos;
pub mod eval;
pub mod gae;
pub mod hyper_policy;
/// AdamW lives with the model crate, so the reward model trains with the same optimiser.
pub use openvla::optim;
pub mod pipeline;
pub mod policy;
pub mod ppo;
pub mod record;
pub mod rl;
pub mod rprm;
pub mod sft;
pub mod stats;
pub mod sweep;
pub mod tensorboard;
