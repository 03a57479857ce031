//! The one interface the rollout, evaluation and PPO code use for either actor (`model.actor`,
//! `--actor openvla|hypervla`): the OpenVLA policy (`policy.rs`: 7 action tokens from an LLM) or
//! HyperVLA (`hyper_policy.rs`: a per-episode generated policy with continuous actions).

use std::path::Path;

use anyhow::{bail, Result};
use tch::{nn, Device, Tensor};

use crate::config::{PpoSection, TrainConfig};

/// What one batched forward pass of an actor gives, B = the batch.
pub struct Acted {
    /// log π(a|s) [B] of the whole action (sum over its tokens or dimensions).
    pub logp: Tensor,
    /// H[π(·|s)] [B] (sum over tokens or dimensions).
    pub entropy: Tensor,
    /// V(s) [B].
    pub values: Tensor,
    /// The sampled action in the actor's own terms, what `score` takes back: OpenVLA's tokens
    /// [B, 7] int64, HyperVLA's normalised continuous values and gripper bit [B, 7] f32.
    pub action: Tensor,
    /// What the update's scoring pass starts from, each part [B, ...] (row b is sample b):
    /// cached patch embeddings, or images when vision trains; HyperVLA adds the episode's
    /// first-image token, from which the update regenerates the policy with gradients, and the
    /// step's exploration noise state n_{t-1} (zeros for white noise).
    pub observation: Vec<Tensor>,
}

pub trait Actor {
    /// `openvla` or `hypervla`.
    fn kind(&self) -> &'static str;

    fn device(&self) -> Device;

    /// Samples an action for each row (`temperature` 0: deterministic). Row b is env
    /// `envs[b]`; `new_episode[b]`: its image is the first of an episode (HyperVLA generates
    /// that env's policy from it and keeps it for the episode's later rows).
    fn act(
        &mut self,
        images: &Tensor,
        instructions: &[&str],
        envs: &[usize],
        new_episode: &[bool],
        temperature: f64,
    ) -> Result<Acted>;

    /// log-probs, entropy and values of stored actions, with gradients (the PPO update). The
    /// critic reads its features detached, so the value loss does not move the actor.
    fn score(
        &mut self,
        observation: &[Tensor],
        instructions: &[&str],
        actions: &Tensor,
        temperature: f64,
    ) -> Result<Acted>;

    /// V of the images of envs `envs` (final observations of their ending episodes).
    fn values(&mut self, images: &Tensor, instructions: &[&str], envs: &[usize]) -> Result<Tensor>;

    /// Actions in the actor's terms -> environment actions in [-1, 1].
    fn decode_actions(&self, actions: &Tensor) -> Result<Vec<[f32; 7]>>;

    /// Freezes what RL does not train (vision, unless `ppo.train_vision`), adds adapters if
    /// any. Call before creating the optimisers and before loading an RL checkpoint.
    fn prepare_for_rl(&mut self, ppo: &PpoSection, seed: u64) -> Result<()>;

    /// The variables the actor's optimiser steps, and the critic's.
    fn actor_vs(&self) -> &nn::VarStore;
    fn critic_vs(&self) -> &nn::VarStore;

    /// Loads an RL checkpoint's actor and critic (after `prepare_for_rl`).
    fn load_rl_checkpoint(&mut self, dir: &Path) -> Result<crate::checkpoint::Loaded>;

    /// Writes the policy as the SFT stage's output folder.
    fn save(&self, dir: &Path) -> Result<()>;

    /// Supervised fine-tuning on demonstrations (`sft.rs`); returns the final loss.
    fn behaviour_cloning(
        &mut self,
        demos: &crate::demos::DemoSet,
        config: &crate::config::SftConfig,
        seed: u64,
        log: &mut crate::tensorboard::EventWriter,
    ) -> Result<f64>;

    /// An RL rollout starts (`true`) or ends: an actor may act with a rollout-only sampler
    /// (`ppo.rollout_dtype`); evaluation acts outside rollouts.
    fn set_in_rollout(&mut self, _on: bool) {}

    /// The OpenVLA policy, for what only it has (the RPRM shares its patch embeddings).
    fn openvla(&self) -> Option<&crate::policy::Policy> {
        None
    }
}

/// The run's actor: from `init` (a checkpoint folder, e.g. the SFT stage's output, or a
/// built-in config name written with random weights into `scratch` first).
pub fn create(config: &TrainConfig, init: &str, scratch: &Path, device: Device) -> Result<Box<dyn Actor>> {
    let m = &config.model;
    Ok(match m.actor.as_str() {
        "openvla" => {
            Box::new(crate::policy::Policy::create(init, scratch, m.value_mlp_dim, device, config.seed)?)
        }
        "hypervla" => {
            let mut policy = crate::hyper_policy::HyperPolicy::create(
                init,
                scratch,
                m.value_mlp_dim,
                device,
                config.seed,
            )?;
            policy.set_noise_correlation(config.ppo.hypervla_noise_correlation);
            Box::new(policy)
        }
        other => bail!("model.actor = {other:?}: expected openvla or hypervla"),
    })
}

/// The built-in or folder the run's actor starts from before SFT.
pub fn initial(config: &TrainConfig) -> &str {
    match config.model.actor.as_str() {
        "hypervla" => &config.model.hypervla,
        _ => &config.model.init,
    }
}
