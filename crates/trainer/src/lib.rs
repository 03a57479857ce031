//! The trainer's building blocks that do not depend on a model: advantage estimation, the task
//! curriculum and evaluation statistics. The PPO update itself lives with the actor it trains.
pub mod curriculum;
pub mod gae;
pub mod ppo;
pub mod stats;
pub mod tensorboard;
