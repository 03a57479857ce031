//! The actors: the policies SFT and RL train, behind the one interface the rollout, the PPO
//! update and evaluation use (`model.actor`, `--actor openvla|hypervla`). A policy is a folder
//! here, as in LeRobot's `policies/<name>/`: its actor and its SFT.
//! - `openvla/`: 7 action tokens from the VLA (LoRA adapters in RL, sampling on merged weights);
//! - `hypervla/`: a per-episode policy generated from the instruction and first image, with
//!   continuous Gaussian actions.

pub mod hypervla;
pub mod openvla;

use std::path::Path;

use anyhow::{bail, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{nn, Device, Tensor};

use crate::config::{ActorKind, PpoSection, SftConfig, TrainConfig};
use crate::demos::DemoSet;

/// What one batched forward pass of an actor in a rollout gives, B = the batch.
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
    /// What the update's scoring pass starts from.
    pub observation: Observation,
}

/// The update's scoring of stored actions, with gradients.
pub struct Scored {
    /// log π(a|s) [B].
    pub logp: Tensor,
    /// H[π(·|s)] [B].
    pub entropy: Tensor,
    /// V(s) [B], from features detached from the actor.
    pub values: Tensor,
}

/// What the PPO update's scoring pass starts from, row b for sample b. The rollout keeps it so
/// the update runs no vision forward when vision is frozen.
pub struct Observation {
    pub vision: VisionInput,
    /// HyperVLA's per-episode context; `None` for OpenVLA.
    pub episode: Option<EpisodeContext>,
}

/// The vision input of a stored sample.
pub enum VisionInput {
    /// Frozen vision: the rollout's patch embeddings [B, P, D] (OpenVLA: projected into the
    /// LLM's width; HyperVLA: the shared ViT's patch features).
    Patches(Tensor),
    /// Vision trains: the uint8 frames [B, H, W, 3], encoded again with gradients.
    Images(Tensor),
}

/// HyperVLA: what the update regenerates a sample's episode policy from, and the noise state
/// its action was drawn with.
pub struct EpisodeContext {
    /// The episode's first-image token [B, D].
    pub image_tokens: Tensor,
    /// The exploration noise state n_{t-1} [B, A-1] (zeros for white noise).
    pub noise: Tensor,
}

impl Observation {
    fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> Observation {
        Observation {
            vision: match &self.vision {
                VisionInput::Patches(t) => VisionInput::Patches(f(t)),
                VisionInput::Images(t) => VisionInput::Images(f(t)),
            },
            episode: self
                .episode
                .as_ref()
                .map(|c| EpisodeContext { image_tokens: f(&c.image_tokens), noise: f(&c.noise) }),
        }
    }

    /// The rows `rows` (an int64 index tensor), e.g. one minibatch.
    pub fn select(&self, rows: &Tensor) -> Observation {
        self.map(|t| t.index_select(0, rows))
    }

    /// Batches of one rollout, concatenated row after row, on `device`.
    pub fn cat(batches: &[Observation], device: Device) -> Result<Observation> {
        let Some(first) = batches.first() else { bail!("no observations to concatenate") };
        let cat = |pick: &dyn Fn(&Observation) -> Option<&Tensor>| -> Result<Tensor> {
            let parts: Vec<&Tensor> = batches.iter().filter_map(pick).collect();
            anyhow::ensure!(parts.len() == batches.len(), "the rollout's observations mix kinds");
            Ok(Tensor::cat(&parts, 0).to_device(device))
        };
        let vision = match first.vision {
            VisionInput::Patches(_) => VisionInput::Patches(cat(&|o| match &o.vision {
                VisionInput::Patches(t) => Some(t),
                VisionInput::Images(_) => None,
            })?),
            VisionInput::Images(_) => VisionInput::Images(cat(&|o| match &o.vision {
                VisionInput::Images(t) => Some(t),
                VisionInput::Patches(_) => None,
            })?),
        };
        let episode = match first.episode {
            None => None,
            Some(_) => Some(EpisodeContext {
                image_tokens: cat(&|o| o.episode.as_ref().map(|c| &c.image_tokens))?,
                noise: cat(&|o| o.episode.as_ref().map(|c| &c.noise))?,
            }),
        };
        Ok(Observation { vision, episode })
    }
}

/// Where a sampled action's randomness comes from.
pub enum Draws<'a> {
    /// libtorch's generator: an RL rollout's, whose state the RL checkpoint keeps, so that a
    /// resumed run draws as the uninterrupted one.
    Global,
    /// Row b draws from `streams[b]`: an evaluation keeps one per env, seeded anew by each
    /// episode, so that an episode's actions are a function of the policy and the episode
    /// alone, not of the envs, workers or ranks that run beside it.
    PerRow(&'a mut [ChaCha8Rng]),
}

impl Draws<'_> {
    /// [rows.len(), n] draws of `f` from the streams of `rows`, stream by stream; `None` for
    /// the global generator.
    fn draw_rows(
        &mut self,
        rows: &[usize],
        n: usize,
        device: Device,
        mut f: impl FnMut(&mut ChaCha8Rng) -> f32,
    ) -> Result<Option<Tensor>> {
        let Draws::PerRow(streams) = self else { return Ok(None) };
        let mut out = Vec::with_capacity(rows.len() * n);
        for &r in rows {
            let Some(stream) = streams.get_mut(r) else {
                bail!("row {r} has no random stream: {} streams for the batch", streams.len())
            };
            out.extend((0..n).map(|_| f(stream)));
        }
        Ok(Some(Tensor::from_slice(&out).view([rows.len() as i64, n as i64]).to_device(device)))
    }

    /// Uniforms in (0, 1], [rows, n] (`None`: the global generator's turn).
    pub fn uniforms(&mut self, rows: &[usize], n: usize, device: Device) -> Result<Option<Tensor>> {
        self.draw_rows(rows, n, device, |s| 1.0 - s.random::<f32>())
    }

    /// Standard normals, [rows, n].
    pub fn normals(&mut self, rows: &[usize], n: usize, device: Device) -> Result<Option<Tensor>> {
        self.draw_rows(rows, n, device, |s| s.sample(rand_distr::StandardNormal))
    }
}

/// One SFT step's scalars, handed to the caller's logger (`run/` writes them to TensorBoard).
pub type SftLog<'a> = &'a mut dyn FnMut(usize, &[(&str, f64)]) -> Result<()>;

pub trait Actor {
    fn kind(&self) -> ActorKind;

    fn device(&self) -> Device;

    /// Samples an action for each row (`temperature` 0: deterministic, drawing nothing) from
    /// `draws`. Row b is env `envs[b]`; `new_episode[b]`: its image is the first of an episode
    /// (HyperVLA generates that env's policy from it and keeps it for the episode's later rows).
    fn act(
        &mut self,
        images: &Tensor,
        instructions: &[&str],
        envs: &[usize],
        new_episode: &[bool],
        temperature: f64,
        draws: Draws<'_>,
    ) -> Result<Acted>;

    /// log-probs, entropy and values of stored actions, with gradients (the PPO update). The
    /// critic reads its features detached, so the value loss does not move the actor.
    fn score(
        &mut self,
        observation: &Observation,
        instructions: &[&str],
        actions: &Tensor,
        temperature: f64,
    ) -> Result<Scored>;

    /// V of the images of envs `envs` (final observations of their ending episodes).
    fn values(&mut self, images: &Tensor, instructions: &[&str], envs: &[usize]) -> Result<Tensor>;

    /// Actions in the actor's terms -> environment actions in [-1, 1]; row b is an env running
    /// task `tasks[b]` (OpenVLA un-normalises each task with its own statistics).
    fn decode_actions(&self, actions: &Tensor, tasks: &[&str]) -> Result<Vec<[f32; 7]>>;

    /// Freezes what RL does not train (vision, unless `ppo.train_vision`), adds adapters if
    /// any. Call before creating the optimisers and before loading an RL checkpoint.
    fn prepare_for_rl(&mut self, ppo: &PpoSection, seed: u64) -> Result<()>;

    /// The variables the actor's optimiser steps, and the critic's.
    fn actor_vs(&self) -> &nn::VarStore;
    fn critic_vs(&self) -> &nn::VarStore;

    /// The actor's and the critic's trained variables, to load an RL checkpoint into (after
    /// `prepare_for_rl`); what derives from them (merged LoRA weights, cached episode
    /// policies) is undone first.
    fn trained_mut(&mut self) -> (&mut nn::VarStore, &mut nn::VarStore);

    /// Writes the policy as the SFT stage's output folder.
    fn save(&self, dir: &Path) -> Result<()>;

    /// Supervised fine-tuning on demonstrations; returns the final loss. With several ranks
    /// (`group`) every rank holds the whole demo set and steps on its slice of each step's
    /// batch, the gradients averaged over the ranks (`dist::batch`): the steps, the logged
    /// scalars and the returned loss are one process's on the whole batch. It starts from
    /// `checkpoints`' newest checkpoint if there is one, and writes them as it goes.
    fn behaviour_cloning(
        &mut self,
        demos: &DemoSet,
        config: &SftConfig,
        seed: u64,
        log: SftLog<'_>,
        checkpoints: &crate::run::sft_checkpoint::SftCheckpoints,
        group: &dist::ProcessGroup,
    ) -> Result<f64>;

    /// The vision stage (`vision`): the towers learn the demos' scene targets before SFT.
    fn pretrain_vision(
        &mut self,
        _demos: &DemoSet,
        _config: &crate::config::VisionStageConfig,
        _seed: u64,
        _log: SftLog<'_>,
        _group: &dist::ProcessGroup,
    ) -> Result<f64> {
        anyhow::bail!("the {} actor has no vision stage (set vision.steps = 0)", self.kind())
    }

    /// An RL rollout starts (`true`) or ends: an actor may act with a rollout-only sampler
    /// (`ppo.rollout_dtype`); evaluation acts outside rollouts.
    fn set_in_rollout(&mut self, _on: bool) {}

    /// The OpenVLA policy, for what only it has (the RPRM shares its patch embeddings).
    fn as_openvla(&self) -> Option<&openvla::Policy> {
        None
    }

    /// The same, writable (`vla-rl export` merges its adapters).
    fn as_openvla_mut(&mut self) -> Option<&mut openvla::Policy> {
        None
    }
}

/// The run's actor: from `init` (a checkpoint folder, e.g. the SFT stage's output, or a
/// built-in config name written with random weights into `scratch` first).
pub fn create(config: &TrainConfig, init: &str, scratch: &Path, device: Device) -> Result<Box<dyn Actor>> {
    let m = &config.model;
    Ok(match m.actor {
        ActorKind::Openvla => {
            let mut policy = openvla::Policy::create(init, scratch, m.value_mlp_dim, device, config.seed)?;
            policy.unnorm_key = m.unnorm_key().map(str::to_string);
            Box::new(policy)
        }
        ActorKind::Hypervla => {
            let mut policy =
                hypervla::HyperPolicy::create(init, scratch, m.value_mlp_dim, device, config.seed)?;
            policy.set_noise_correlation(config.ppo.hypervla_noise_correlation);
            Box::new(policy)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use tch::Kind;

    /// With per-row streams, each row's action is a function of its stream: the same in a
    /// batch of 4 as in a batch of 2 in another order, over two steps (HyperVLA's correlated
    /// noise state included); other streams draw other actions.
    #[test]
    fn per_row_draws_make_each_row_independent_of_its_batch() {
        let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
        let mut hyper =
            super::hypervla::HyperPolicy::create("hypervla-tiny", dirs[0].path(), 32, Device::Cpu, 1)
                .unwrap();
        hyper.set_noise_correlation(0.9);
        let actors: Vec<Box<dyn Actor>> = vec![
            Box::new(super::openvla::Policy::create("tiny", dirs[1].path(), 32, Device::Cpu, 3).unwrap()),
            Box::new(hyper),
        ];
        tch::manual_seed(5);
        let frames = [0, 1].map(|_| Tensor::randint(256, [4, 64, 64, 3], (Kind::Uint8, Device::Cpu)));
        let instr =
            ["pick up the blue can", "open the top drawer", "pick up the green block", "turn on the stove"];
        for mut actor in actors {
            let kind = actor.kind();
            let mut run = |rows: &[usize], seeds: &[u64]| -> Vec<Tensor> {
                let mut streams: Vec<ChaCha8Rng> =
                    seeds.iter().map(|&s| ChaCha8Rng::seed_from_u64(s)).collect();
                let at = Tensor::from_slice(&rows.iter().map(|&r| r as i64).collect::<Vec<_>>());
                let text: Vec<&str> = rows.iter().map(|&r| instr[r]).collect();
                (0..2)
                    .map(|step| {
                        let images = frames[step].index_select(0, &at);
                        let new_episode = vec![step == 0; rows.len()];
                        tch::manual_seed(100 + step as i64 + rows.len() as i64);
                        let acted = actor
                            .act(&images, &text, rows, &new_episode, 1.0, Draws::PerRow(&mut streams))
                            .unwrap();
                        acted.action
                    })
                    .collect()
            };
            let all = run(&[0, 1, 2, 3], &[10, 11, 12, 13]);
            let part = run(&[3, 1], &[13, 11]);
            for step in 0..2 {
                for (k, r) in [(0, 3), (1, 1)] {
                    let (a, b) = (part[step].get(k), all[step].get(r));
                    let diff =
                        (a.to_kind(Kind::Float) - b.to_kind(Kind::Float)).abs().max().double_value(&[]);
                    assert!(diff < 1e-5, "{kind}: row {r} at step {step} differs by {diff}");
                }
            }
            let other = run(&[0, 1, 2, 3], &[20, 21, 22, 23]);
            assert!(!other[0].equal(&all[0]), "{kind}: other streams drew the same actions");
        }
    }
}
