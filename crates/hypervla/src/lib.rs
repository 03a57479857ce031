//! HyperVLA (Xiong et al. 2025) in tch: a hypernetwork reads the instruction and the first image
//! once per episode and writes the weights of a small base policy that then acts on each frame.
//!
//! - `config`: `config.json` (built-ins `hypervla-tiny`, `hypervla-small`, `hypervla-paper`).
//! - `hypernet`: context encoder, context normalisation, one head per generated tensor.
//! - `base`: the generated tensors' specs and the base policy's batched forward.
//! - `model`: the shared ViT + hypernetwork, checkpoints, the instruction tokenizer.
//! - `distribution`: Gaussian continuous actions × Bernoulli gripper, for RL.
pub mod base;
pub mod config;
pub mod distribution;
pub mod hypernet;
pub mod model;

pub use config::HyperVlaConfig;
pub use distribution::ActionDistribution;
pub use model::{Checkpoint, HyperVla, TextBatch, TextTokenizer};
