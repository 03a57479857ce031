//! RPRM, the process reward model (issue 6): so far the pseudo-labels it will be trained on,
//! computed from demonstrations (`labels`). See reward_model/README.md.

pub mod labels;

use serde::{Deserialize, Serialize};

pub use labels::{label_episode, EpisodeLabels, LabelConfig, LabelKind};

/// The `[rprm]` section of a run config.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RprmConfig {
    /// Pseudo-labels from demonstrations (`[rprm.labels]`).
    pub labels: LabelConfig,
}
