//! RPRM, the robotic process reward model (VLA-RL): pseudo-labels of task progress from
//! milestone segmentation (`labels`), a VLM of the policy's family that predicts progress from
//! (image, instruction) (`model`, `train`), and the reward shaping that turns its score into a
//! dense reward (`shaping`). See reward_model/README.md.

pub mod labels;
pub mod metrics;
pub mod model;
pub mod shaping;
pub mod train;

use serde::{Deserialize, Serialize};

pub use labels::{label_episode, EpisodeLabels, LabelConfig, LabelKind};
pub use model::Rprm;
pub use shaping::RewardConfig;
pub use train::RprmTrainConfig;

/// The `[rprm]` section of a run config.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RprmConfig {
    /// Pseudo-labels from demonstrations (`[rprm.labels]`).
    pub labels: LabelConfig,
    /// The model and its training (`[rprm.train]`).
    pub train: RprmTrainConfig,
}
