//! The one configuration schema of a run (`configs/*.toml`). Every field is documented here and in
//! `configs/default.toml`; any field can be overridden from the command line with
//! `--set section.field=value` (TOML syntax for the value).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

pub use rollout::tasks::{InitStates, NoiseDims};

use crate::rl::curriculum::CurriculumConfig;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// One seed gives one run: environment init states, sampling, minibatch order, weights.
    pub seed: u64,
    /// A suite, a set (`tabletop_40`, `libero_40`) or a comma-separated list of task names.
    pub tasks: String,
    /// Outputs go to `<runs_dir>/<run_name>/`.
    pub runs_dir: PathBuf,
    pub run_name: String,
    pub model: ModelConfig,
    pub env: EnvConfig,
    pub demos: DemosConfig,
    /// Left out of a written config while off, so run folders from before it compare equal.
    #[serde(default, skip_serializing_if = "VisionStageConfig::is_off")]
    pub vision: VisionStageConfig,
    pub sft: SftConfig,
    pub ppo: PpoSection,
    pub curriculum: CurriculumConfig,
    /// Sparse success, or success + λ · shaping from the RPRM (reward_model/README.md).
    pub reward: reward_model::RewardConfig,
    pub eval: EvalConfig,
    /// The process reward model: `[rprm.labels]` are its pseudo-labels, `[rprm.train]` its
    /// training (reward_model/README.md).
    pub rprm: reward_model::RprmConfig,
    /// Several processes (torchrun, srun): collectives' timeouts and buckets. Left out of a
    /// written config at its defaults, so run folders and sweeps from before it compare equal.
    #[serde(default, skip_serializing_if = "DistConfig::is_default")]
    pub dist: DistConfig,
}

/// `[dist]`: used only when a launcher started several processes (docs/DISTRIBUTED.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistConfig {
    /// Seconds a collective waits for the other ranks before it fails, naming itself and the
    /// rank (a dead or stalled rank never hangs the others).
    pub timeout_s: f64,
    /// Seconds the other ranks wait while rank 0 alone runs a stage: recording demonstrations or
    /// the RPRM's rollouts, writing the SFT policy or the RPRM.
    pub stage_timeout_s: f64,
    /// The largest flat bucket of the gradient all-reduce, in MiB.
    pub bucket_mb: f64,
}

impl Default for DistConfig {
    /// As `configs/default.toml` (a test keeps the two equal).
    fn default() -> Self {
        Self { timeout_s: 300.0, stage_timeout_s: 86400.0, bucket_mb: 25.0 }
    }
}

impl DistConfig {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The actor: `openvla` (action tokens from the VLA, `init`) or `hypervla` (a generated
    /// per-episode policy, `hypervla`); `--actor` on the command line.
    pub actor: ActorKind,
    /// A built-in config name (`tiny`, `tiny-224`, `openvla-7b`: random weights) or a HF
    /// checkpoint folder (`config.json` + safetensors + `tokenizer.json`).
    pub init: String,
    /// The HyperVLA actor's start: a built-in config (`hypervla-tiny`, `hypervla-small`:
    /// random weights) or a HyperVLA checkpoint folder.
    pub hypervla: String,
    /// Hidden width of the value head's MLP (0: a single linear layer).
    pub value_mlp_dim: i64,
    /// `cpu`, `cuda` (the first GPU) or `cuda:N`; a CUDA device that is not there is an error.
    pub device: DeviceChoice,
    /// The statistics key the OpenVLA actor un-normalises every task's actions with, when
    /// `init` is a checkpoint with several (e.g. `libero_spatial_no_noops`). Empty: a LIBERO
    /// task takes its suite's (`<suite>`, else `<suite>_no_noops`, as OpenVLA's LIBERO
    /// evaluation), any other task the only one (`trainer::unnorm`). Left out of a written
    /// config when empty, so run folders from before it compare equal.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub unnorm_key: String,
}

impl ModelConfig {
    /// `unnorm_key`, if set.
    pub fn unnorm_key(&self) -> Option<&str> {
        Some(self.unnorm_key.as_str()).filter(|k| !k.is_empty())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Environments stepped in parallel during RL and evaluation.
    pub num_envs: usize,
    /// Worker processes hosting them (≤ cores is best).
    pub workers: usize,
    /// Rendered image side; the model resizes to its own size if it differs.
    pub image_size: u32,
    /// Seconds a worker may take for one step before it is declared hung and restarted.
    pub step_timeout_s: f64,
    /// RL rollouts: each worker's block of envs steps while the policy infers the next block's
    /// actions, so env stepping hides behind inference (needs workers ≥ 2; the same data per
    /// env, sampled in one batch per block). false: all envs act, then all step.
    pub overlap: bool,
    /// LIBERO tasks (built-in ones ignore it): `openvla` (the default: OpenVLA's evaluation
    /// protocol; the image rendered at 256, turned 180°, JPEG round trip, lanczos3 to
    /// `image_size`, in RL rollouts and evaluation alike, and evaluation on the benchmark's init
    /// states), `openvla_center_crop` (the same plus OpenVLA's 0.9-area center crop, for
    /// checkpoints fine-tuned with image augmentation) or `native` (rendered at `image_size`,
    /// turned only; evaluated on random init states like the built-in suite). envs/README.md,
    /// "Evaluation protocol".
    #[serde(default)]
    pub libero_protocol: rollout::LiberoProtocol,
    /// 0 (the default): every task's own step limit. Otherwise episodes end as truncated after
    /// at most this many steps, in RL and evaluation: smoke runs on LIBERO's 220-520-step
    /// episodes. Left out of a written config at 0, so run folders from before it compare equal.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub max_episode_steps: u32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

fn is_zero_f64(x: &f64) -> bool {
    *x == 0.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosConfig {
    /// A folder of recorded demonstrations to use instead of recording (empty: record).
    pub dir: String,
    pub episodes_per_task: usize,
    /// Gaussian noise std on the executed motion actions (diverse states; the labels stay the
    /// expert's noise-free actions).
    pub noise_std: f64,
    /// The motion dims `noise_std` perturbs (`NoiseDims`).
    #[serde(default)]
    pub noise_dims: NoiseDims,
    /// Per step of reaching for an object, the chance that the executed gripper closes for 2-5
    /// steps while the labels stay open: the demos then show how to recover from a close on
    /// nothing (envs/README.md, "Scripted experts"). 0: none.
    #[serde(default)]
    pub gripper_noise: f64,
    /// "random": every demo from its own random init state (seed * 1e6 + e), for layouts the
    /// fixed states do not cover; "fixed": episode e from fixed init state e % 50.
    pub init_states: InitStates,
    /// Fixed init states 0..train_init_states are the ones demos and RL use (evaluation draws
    /// random init states instead, so none of these is ever evaluated on).
    pub train_init_states: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SftConfig {
    /// Optimiser steps of behaviour cloning (0: skip SFT, start RL from `model.init`).
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// How the learning rate moves over the steps (`LrSchedule`).
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Each training image shifted by a random offset of up to this many pixels in x and y,
    /// edges replicated (DrQ's augmentation); 0: the images as recorded.
    #[serde(default)]
    pub random_shift_px: u32,
    /// Every this many steps `<run>/sft-checkpoint` holds what a killed SFT needs to continue
    /// exactly (weights, AdamW moments, the batch generator); 0: none.
    #[serde(default = "default_sft_checkpoint_every")]
    pub checkpoint_every: usize,
    /// Above 0: an auxiliary loss, weighted by this, on top of the action tokens' cross-entropy: the
    /// LLM's hidden state at the first action position (the critic's input) regresses, through
    /// a linear head, the positions of the scene objects the instruction names (the object,
    /// then the destination; `DemoSet::goal_targets`). It trains what a multi-task policy
    /// must learn, which object the words name. OpenVLA actor only; 0: off.
    #[serde(default)]
    pub goal_position_coef: f64,
    /// Whether SFT trains the vision towers and the projector (`SftVision`).
    #[serde(default)]
    pub vision: SftVision,
}

fn default_sft_checkpoint_every() -> usize {
    500
}

impl SftConfig {
    /// The learning rate of optimiser step `step` (0-based) of `steps`.
    pub fn lr_at(&self, step: usize) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let t = step as f64 / self.steps.max(1) as f64;
                0.5 * self.lr * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

/// `sft.vision`: what SFT does with the OpenVLA actor's vision towers and projector.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SftVision {
    /// Trained with the LLM: every step encodes its batch's images.
    #[default]
    Train,
    /// Frozen, as RL leaves them (after the vision stage, if `vision.steps` > 0): each demo
    /// frame is encoded once before the first step, and the steps train the LLM on the kept
    /// patch embeddings, with no vision forward or backward.
    Frozen,
}

/// `sft.lr_schedule`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// `lr` at every step.
    #[default]
    Constant,
    /// From `lr` at the first step down to 0 at the last, along half a cosine.
    Cosine,
}

/// The vision stage before SFT (docs/TRAINER.md, "The vision stage"): the OpenVLA actor's
/// towers and projector learn to read the scene's state (object and fixture positions, the
/// gripper's pose and opening; the demos' `scene_state` and `proprio`) from the image, through
/// a small regression head that is discarded afterwards. Cached in `<run>/vision`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionStageConfig {
    /// Optimiser steps (0: no vision stage; SFT starts from `model.init`).
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
}

impl Default for VisionStageConfig {
    fn default() -> Self {
        Self { steps: 0, batch_size: 64, lr: 1e-3 }
    }
}

impl VisionStageConfig {
    /// The defaults (no vision stage).
    pub fn is_off(&self) -> bool {
        *self == Self::default()
    }
}

/// PPO hyperparameters (names as in the paper; defaults for the tiny CPU model).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoSection {
    /// PPO iterations (0: no RL).
    pub iterations: usize,
    /// Environment steps per env per iteration (the rollout length T). With group advantages,
    /// at most: an env idles once its first episode ends.
    pub rollout_steps: usize,
    /// Sampling temperature of the rollout policy (VLA-RL uses 1.5-1.6 on LIBERO).
    pub temperature: f64,
    pub gamma: f64,
    /// GAE λ.
    pub lambda: f64,
    pub clip_low: f64,
    pub clip_high: f64,
    /// Value clipping around the rollout value (negative: off).
    pub value_clip: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    pub actor_lr: f64,
    /// The actor's learning rate instead of `actor_lr` when `model.actor = "hypervla"`: the
    /// whole hypernetwork trains (no adapters), and 3e-4 moved its policy by KL ~7 in one update.
    pub hypervla_actor_lr: f64,
    /// HyperVLA: log σ of the Gaussian over the normalised continuous actions when RL starts
    /// (SFT does not train σ; a resumed run loads the trained one from its checkpoint).
    pub hypervla_log_std: f64,
    /// What RL trains of the HyperVLA actor: `"all"` (the hypernetwork but its frozen text
    /// table, and log σ) or `"head_biases"` (the heads' biases and log σ: one episode-independent
    /// offset per generated weight, 76k numbers for `hypervla-tiny` against 10M).
    pub hypervla_train: HyperVlaTrain,
    /// HyperVLA: correlation ρ in [0, 1) of the exploration noise from one step to the next (an
    /// AR(1) process with the Gaussian's σ as its marginal; `hypervla::distribution`), in
    /// rollouts and in evaluation at temperature > 0. 0: white noise.
    pub hypervla_noise_correlation: f64,
    pub critic_lr: f64,
    pub epochs: usize,
    pub minibatch_size: usize,
    /// Minibatches whose gradients are summed before one optimiser step.
    pub grad_accum: usize,
    pub max_grad_norm: f64,
    /// The first K iterations train only the critic.
    pub critic_warmup_iterations: usize,
    /// Stop an iteration's epochs early when approx KL exceeds this (≤ 0: never).
    pub target_kl: f64,
    /// Divide advantages by their std (after removing the mean) over each rollout (`gae` only).
    pub normalize_advantages: bool,
    /// `gae`: GAE(γ, λ) with the critic as baseline. `group`: every `group_size` envs run the
    /// same layout each iteration and each first episode's return is compared with its group's
    /// (GRPO-style, `gae::group_advantages`); the critic still trains, as a diagnostic.
    pub advantage: Advantage,
    /// Envs per layout with `advantage = "group"` (must divide `env.num_envs`).
    pub group_size: usize,
    /// `group`: leave out of the update the episodes whose advantage is 0 (their group all
    /// succeeded or all failed), as DAPO's dynamic sampling: they carry no policy gradient, yet
    /// they dilute each minibatch's mean and cost scoring time.
    pub skip_zero_advantage: bool,
    /// `group`: A = (R − mean) / max(std, this). 0 (the default): the group's std, as GRPO,
    /// so any group that does not agree exactly gets advantages of size ~1. A group of 8 with
    /// one success has std 0.33 under the sparse reward, so a floor below that leaves sparse
    /// advantages as they are, while a group of failures that a dense reward tells apart by a
    /// few hundredths keeps advantages of a few hundredths instead of ±1. Left out of a written
    /// config at 0, so run folders from before it compare equal.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub group_std_floor: f64,
    /// `group`: how the policy loss weighs samples. `step`: every step the same (a failed
    /// episode that runs to the time limit outweighs a short success). `episode`: every episode
    /// the same (each step's advantage x mean length / its episode's length; GRPO's 1/|o|).
    pub episode_weighting: EpisodeWeighting,
    /// 0: RL episodes start from the fixed init states 0..demos.train_init_states. N > 0: from
    /// N random layouts instead, those of seeds `seed * 1e6 + k` (k < N), the same seeds the
    /// random-layout demos use, so RL sees the demos' layouts and more, never the evaluation's.
    pub random_init_states: u32,
    /// Train the vision towers and the projector too. Off (the default, as LoRA on the LLM
    /// only): they stay as SFT left them, and the update starts from the patch embeddings the
    /// rollout computed, with no vision forward or backward.
    pub train_vision: bool,
    /// Arithmetic of the OpenVLA actor's rollout sampler: `f32`, `bf16` (a bf16 copy of the
    /// merged weights, filled at each rollout's start; it pays only on CPUs with bf16 matrix
    /// units, docs/BENCHMARKS.md) or `mixed` (that copy for the towers and the prefill, the f32
    /// weights for the decode steps and heads). The stored log-probs are the sampler's, the
    /// behaviour policy's; the update and the evaluation stay f32.
    pub rollout_dtype: RolloutDtype,
    /// LoRA rank of the actor in RL (0: the LLM's weights themselves are trained). With LoRA,
    /// adapters on every LLM linear and the LM head train, the base stays as SFT left it, and
    /// rollouts sample on the LoRA-merged weights.
    pub lora_rank: i64,
    /// LoRA scaling numerator: the update is B A * lora_alpha / lora_rank.
    pub lora_alpha: f64,
    /// Write a checkpoint every this many iterations (and after the last one).
    pub checkpoint_every: usize,
    /// Checkpoints kept in runs/<run>/checkpoints (the oldest are removed).
    pub keep_checkpoints: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// Episodes per task, each from its own random init state (held out: training uses the
    /// fixed init states only). LIBERO tasks under an `openvla` protocol: the benchmark's init
    /// states 0..min(this, 50), in order, one episode each (OpenVLA's 50 trials per task).
    pub episodes_per_task: usize,
    /// Episode e of every task starts from the random init state of seed `seed + e`.
    pub seed: u64,
    /// 0: greedy actions (as upstream predict_action); > 0: sampling temperature.
    pub temperature: f64,
}

/// The built-in defaults: the tiny model on `tabletop_goal`, sized for a 2-core CPU.
pub const DEFAULT_TOML: &str = include_str!("../../../configs/default.toml");

impl TrainConfig {
    /// `configs/default.toml`, with the given file's fields over it (a config file need only
    /// name what it changes), then `overrides` ("a.b=value").
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self> {
        let mut value: toml::Value =
            toml::from_str(DEFAULT_TOML).context("parsing the built-in configs/default.toml")?;
        let origin = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
                let file: toml::Value =
                    toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
                merge(&mut value, file);
                p.display().to_string()
            }
            None => "configs/default.toml (built in)".to_string(),
        };
        for o in overrides {
            apply_override(&mut value, o)?;
        }
        let config: TrainConfig =
            value.try_into().with_context(|| format!("in {origin} (with overrides {overrides:?})"))?;
        config.validate()?;
        Ok(config)
    }

    pub fn run_dir(&self) -> PathBuf {
        self.runs_dir.join(&self.run_name)
    }

    /// The actor's learning rate in RL: `ppo.actor_lr`, or `ppo.hypervla_actor_lr` for HyperVLA.
    pub fn actor_lr(&self) -> f64 {
        match self.model.actor {
            ActorKind::Openvla => self.ppo.actor_lr,
            ActorKind::Hypervla => self.ppo.hypervla_actor_lr,
        }
    }

    /// The built-in name or folder the run's actor starts from before SFT.
    pub fn initial_actor(&self) -> &str {
        match self.model.actor {
            ActorKind::Openvla => &self.model.init,
            ActorKind::Hypervla => &self.model.hypervla,
        }
    }

    /// Whether the stages after the demonstrations read them: SFT (`sft.steps > 0`) or the RPRM
    /// of a dense reward. RL from `model.init` on the sparse reward reads none.
    pub fn reads_demos(&self) -> bool {
        self.sft.steps > 0 || self.reward.kind != reward_model::shaping::Kind::Sparse
    }

    /// Every check that needs no file: values out of range, settings that contradict each
    /// other, sizes that would exhaust memory. Runs before anything is written or started.
    fn validate(&self) -> Result<()> {
        let (p, e) = (&self.ppo, &self.env);
        let finite_pos = |x: f64| x.is_finite() && x > 0.0;
        let finite_nonneg = |x: f64| x.is_finite() && x >= 0.0;
        let checks = [
            (!(1..=MAX_ENVS).contains(&e.num_envs), format!("env.num_envs = {}: expected 1..={MAX_ENVS}", e.num_envs)),
            (!(1..=MAX_WORKERS).contains(&e.workers), format!("env.workers = {}: expected 1..={MAX_WORKERS}", e.workers)),
            (
                !(8..=MAX_IMAGE_SIZE).contains(&e.image_size),
                format!("env.image_size = {}: expected 8..={MAX_IMAGE_SIZE} pixels", e.image_size),
            ),
            (!finite_pos(e.step_timeout_s), format!("env.step_timeout_s = {}: expected a positive number of seconds", e.step_timeout_s)),
            (
                !(1..=50).contains(&self.demos.train_init_states),
                format!("demos.train_init_states = {}: expected 1..=50", self.demos.train_init_states),
            ),
            (!finite_nonneg(self.demos.noise_std), format!("demos.noise_std = {}: expected ≥ 0", self.demos.noise_std)),
            (
                !(0.0..=1.0).contains(&self.demos.gripper_noise),
                format!("demos.gripper_noise = {}: expected a probability in [0, 1]", self.demos.gripper_noise),
            ),
            (self.sft.steps > 0 && self.sft.batch_size == 0, "sft.batch_size must be ≥ 1".to_string()),
            (
                2 * self.sft.random_shift_px >= e.image_size,
                format!(
                    "sft.random_shift_px = {}: expected less than half of env.image_size ({})",
                    self.sft.random_shift_px, e.image_size
                ),
            ),
            (self.vision.steps > 0 && self.vision.batch_size == 0, "vision.batch_size must be ≥ 1".to_string()),
            (!finite_nonneg(self.vision.lr), format!("vision.lr = {}: expected a finite number ≥ 0", self.vision.lr)),
            (
                self.vision.steps > 0 && self.model.actor == ActorKind::Hypervla,
                "vision.steps > 0: the vision stage trains the OpenVLA actor's towers, and model.actor = \
                 \"hypervla\" has its own image encoder (set vision.steps = 0)"
                    .to_string(),
            ),
            (
                !finite_nonneg(self.sft.goal_position_coef),
                format!("sft.goal_position_coef = {}: expected a finite number ≥ 0", self.sft.goal_position_coef),
            ),
            (
                self.sft.goal_position_coef > 0.0 && self.model.actor == ActorKind::Hypervla,
                "sft.goal_position_coef > 0: the goal-position loss reads the OpenVLA actor's LLM hidden \
                 state, which model.actor = \"hypervla\" has not (set sft.goal_position_coef = 0)"
                    .to_string(),
            ),
            (
                self.sft.vision == SftVision::Frozen && self.sft.random_shift_px > 0,
                format!(
                    "sft.vision = \"frozen\" encodes each demo frame once, and sft.random_shift_px = {} \
                     shifts the images anew every step (set one of them back: sft.random_shift_px = 0 \
                     or sft.vision = \"train\")",
                    self.sft.random_shift_px
                ),
            ),
            (
                self.sft.vision == SftVision::Frozen && self.model.actor == ActorKind::Hypervla,
                "sft.vision = \"frozen\": the OpenVLA actor's towers; model.actor = \"hypervla\" \
                 has its own image encoder (set sft.vision = \"train\")"
                    .to_string(),
            ),
            (!finite_nonneg(self.sft.lr) || !finite_nonneg(self.sft.weight_decay), format!("sft.lr = {} and sft.weight_decay = {}: expected finite numbers ≥ 0", self.sft.lr, self.sft.weight_decay)),
            (p.iterations > 0 && p.rollout_steps == 0, "ppo.rollout_steps must be ≥ 1".to_string()),
            (p.minibatch_size == 0, "ppo.minibatch_size must be ≥ 1".to_string()),
            (!finite_nonneg(p.group_std_floor), format!("ppo.group_std_floor = {}: expected a finite number ≥ 0", p.group_std_floor)),
            (p.grad_accum == 0, "ppo.grad_accum must be ≥ 1".to_string()),
            (p.epochs == 0, "ppo.epochs must be ≥ 1".to_string()),
            (p.checkpoint_every == 0, "ppo.checkpoint_every must be ≥ 1".to_string()),
            (p.keep_checkpoints == 0, "ppo.keep_checkpoints must be ≥ 1 (the newest checkpoint is what --resume needs)".to_string()),
            (!finite_nonneg(p.temperature), format!("ppo.temperature = {}: expected a finite number ≥ 0 (0: greedy)", p.temperature)),
            (!finite_nonneg(self.eval.temperature), format!("eval.temperature = {}: expected a finite number ≥ 0 (0: greedy)", self.eval.temperature)),
            (
                ![p.actor_lr, p.hypervla_actor_lr, p.critic_lr].into_iter().all(finite_nonneg),
                format!(
                    "ppo.actor_lr = {}, ppo.hypervla_actor_lr = {}, ppo.critic_lr = {}: expected finite numbers ≥ 0",
                    p.actor_lr, p.hypervla_actor_lr, p.critic_lr
                ),
            ),
            (
                ![p.clip_low, p.clip_high, p.value_coef, p.entropy_coef, p.max_grad_norm, p.lora_alpha].into_iter().all(finite_nonneg)
                    || !p.value_clip.is_finite() || !p.target_kl.is_finite() || !p.hypervla_log_std.is_finite(),
                "ppo.clip_low, clip_high, value_coef, entropy_coef, max_grad_norm and lora_alpha must be finite and ≥ 0; value_clip, target_kl and hypervla_log_std finite".to_string(),
            ),
            (
                !(0.0..=1.0).contains(&p.gamma) || !(0.0..=1.0).contains(&p.lambda),
                format!("ppo.gamma = {} and ppo.lambda = {}: expected values in [0, 1]", p.gamma, p.lambda),
            ),
            (
                !(0.0..1.0).contains(&p.hypervla_noise_correlation),
                format!("ppo.hypervla_noise_correlation = {}: expected a value in [0, 1)", p.hypervla_noise_correlation),
            ),
            (
                p.rollout_dtype != RolloutDtype::F32 && self.model.actor != ActorKind::Openvla,
                "ppo.rollout_dtype = \"bf16\" or \"mixed\" is for the OpenVLA actor (model.actor = \"openvla\")".to_string(),
            ),
            (!(0..=1024).contains(&p.lora_rank), format!("ppo.lora_rank = {}: expected 0..=1024 (0: no LoRA)", p.lora_rank)),
            (
                p.advantage == Advantage::Group && (p.group_size < 2 || !e.num_envs.is_multiple_of(p.group_size)),
                format!(
                    "ppo.advantage = \"group\" needs ppo.group_size ≥ 2 dividing env.num_envs (group_size {}, num_envs {})",
                    p.group_size, e.num_envs
                ),
            ),
            (
                p.lora_rank > 0 && p.train_vision,
                "ppo.train_vision = true needs ppo.lora_rank = 0 (LoRA adapts the LLM only)".to_string(),
            ),
            (self.eval.episodes_per_task == 0, "eval.episodes_per_task must be ≥ 1".to_string()),
            (
                // run_libero_eval.py asserts the same: a checkpoint fine-tuned with image
                // augmentation (OpenVLA's LIBERO fine-tunes) expects the center crop.
                self.model.init.contains("image_aug") && e.libero_protocol == rollout::LiberoProtocol::Openvla,
                format!(
                    "model.init = {:?} was fine-tuned with image augmentation: set env.libero_protocol = \"openvla_center_crop\" (OpenVLA's center_crop = True)",
                    self.model.init
                ),
            ),
            (
                !finite_nonneg(self.reward.coef),
                format!("reward.coef = {}: expected a finite number ≥ 0", self.reward.coef),
            ),
            (
                ![self.dist.timeout_s, self.dist.stage_timeout_s, self.dist.bucket_mb].into_iter().all(finite_pos),
                format!(
                    "dist.timeout_s = {}, dist.stage_timeout_s = {}, dist.bucket_mb = {}: expected positive numbers",
                    self.dist.timeout_s, self.dist.stage_timeout_s, self.dist.bucket_mb
                ),
            ),
        ];
        for (bad, message) in checks {
            if bad {
                bail!("invalid config: {message}");
            }
        }
        self.curriculum.validate()?;
        self.rprm.labels.validate()
    }
}

/// Bounds that keep a typo from exhausting memory (`env.num_envs = 1e9` would allocate 24 GB of
/// image buffers before anything fails).
pub const MAX_ENVS: usize = 4096;
pub const MAX_WORKERS: usize = 256;
pub const MAX_IMAGE_SIZE: u32 = 1024;

/// `model.actor`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorKind {
    Openvla,
    Hypervla,
}

impl ActorKind {
    pub fn name(self) -> &'static str {
        match self {
            ActorKind::Openvla => "openvla",
            ActorKind::Hypervla => "hypervla",
        }
    }
}

impl std::fmt::Display for ActorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `ppo.advantage`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Advantage {
    /// GAE(γ, λ) with the critic as baseline.
    Gae,
    /// Group-relative (GRPO-style): each first episode against its layout group's.
    Group,
}

/// `ppo.episode_weighting` (group advantages).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeWeighting {
    Step,
    Episode,
}

/// `ppo.hypervla_train`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HyperVlaTrain {
    All,
    HeadBiases,
}

/// `ppo.rollout_dtype`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutDtype {
    F32,
    Bf16,
    Mixed,
}

/// `model.device`: `cpu`, `cuda` or `cuda:N`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceChoice {
    Cpu,
    /// `cuda` is `cuda:0`.
    Cuda(usize),
}

impl TryFrom<String> for DeviceChoice {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        match s.as_str() {
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceChoice::Cuda)
                .ok_or_else(|| format!("unknown device `{other}`, expected `cpu`, `cuda` or `cuda:N`")),
        }
    }
}

impl From<DeviceChoice> for String {
    fn from(d: DeviceChoice) -> String {
        match d {
            DeviceChoice::Cpu => "cpu".into(),
            DeviceChoice::Cuda(0) => "cuda".into(),
            DeviceChoice::Cuda(n) => format!("cuda:{n}"),
        }
    }
}

/// Loads the CUDA half of libtorch (`libtorch_cuda.so`, from the loader's path or the
/// binary's rpath) once. The binary links it, but nothing in it calls a symbol of that library
/// directly, so the linker's `--as-needed` drops it, and without it libtorch sees no GPU (its
/// CUDA hooks register when the library loads). A CPU-only libtorch has no such file: then
/// nothing is loaded and `tch::Cuda::device_count()` stays 0.
pub fn load_cuda_backend() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // SAFETY: dlopen of a library by name with a NUL-terminated literal; the handle is kept
        // open for the life of the process.
        unsafe {
            libc::dlopen(c"libtorch_cuda.so".as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL);
        }
    });
}

impl DeviceChoice {
    /// The libtorch device, refusing a CUDA device this machine does not have (rather than
    /// running on the CPU without a word).
    pub fn resolve(self) -> Result<tch::Device> {
        match self {
            DeviceChoice::Cpu => Ok(tch::Device::Cpu),
            DeviceChoice::Cuda(n) => {
                load_cuda_backend();
                let count = tch::Cuda::device_count().max(0) as usize;
                anyhow::ensure!(
                    n < count,
                    "model.device = \"{}\": this machine has {count} CUDA device(s){}",
                    String::from(self),
                    if count == 0 { " (no CUDA build of libtorch or no GPU): use \"cpu\"" } else { "" }
                );
                Ok(tch::Device::Cuda(n))
            }
        }
    }
}

/// Overlays `over` on `base`, table by table (unknown fields stay and are rejected later).
fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Sets `section.field = value` in a parsed TOML document; the field must exist.
fn apply_override(doc: &mut toml::Value, assignment: &str) -> Result<()> {
    let (key, raw) =
        assignment.split_once('=').with_context(|| format!("--set {assignment:?}: expected key=value"))?;
    let key = key.trim();
    // Values that are not valid TOML (a bare word) are taken as strings.
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .map(|mut t| t.remove("v").expect("parsed"))
        .unwrap_or_else(|_| toml::Value::String(raw.trim().to_string()));
    let mut node = doc;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let table = node
            .as_table_mut()
            .with_context(|| format!("--set {key}: {} is not a section", parts[..i].join(".")))?;
        if !table.contains_key(*part) {
            let known: Vec<&String> = table.keys().collect();
            bail!("--set {key}: no field `{part}` (known here: {known:?})");
        }
        if i + 1 == parts.len() {
            table.insert(part.to_string(), value);
            return Ok(());
        }
        node = table.get_mut(*part).expect("checked");
    }
    unreachable!("split yields at least one part")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_defaults_parse_and_overrides_apply() {
        let c = TrainConfig::load(None, &[]).unwrap();
        assert_eq!(c.model.init, "tiny");
        let c =
            TrainConfig::load(None, &["ppo.iterations=3".into(), "tasks=tabletop_spatial".into()]).unwrap();
        assert_eq!((c.ppo.iterations, c.tasks.as_str()), (3, "tabletop_spatial"));
    }

    #[test]
    fn the_rprm_section_matches_its_rust_defaults() {
        let c = TrainConfig::load(None, &[]).unwrap();
        assert_eq!(c.rprm, reward_model::RprmConfig::default());
        let c = TrainConfig::load(None, &["rprm.labels.failure_scale=0.25".into()]).unwrap();
        assert_eq!(c.rprm.labels.failure_scale, 0.25);
        let err =
            format!("{:#}", TrainConfig::load(None, &["rprm.labels.speed_window=2".into()]).unwrap_err());
        assert!(err.contains("speed_window must be odd"), "{err}");
        let err = TrainConfig::load(None, &["rprm.labels.speed_windw=3".into()]).unwrap_err().to_string();
        assert!(err.contains("speed_windw") && err.contains("speed_window"), "{err}");
    }

    #[test]
    fn the_dist_section_matches_its_rust_defaults_and_is_written_only_when_set() {
        let c = TrainConfig::load(None, &[]).unwrap();
        assert_eq!(c.dist, DistConfig::default());
        // A run folder's config.toml at the defaults is what it was before `[dist]` existed.
        let written = toml::to_string_pretty(&c).unwrap();
        assert!(!written.contains("[dist]"), "{written}");
        assert_eq!(toml::from_str::<TrainConfig>(&written).unwrap(), c);
        let c = TrainConfig::load(None, &["dist.timeout_s=30.0".into()]).unwrap();
        assert!(toml::to_string_pretty(&c).unwrap().contains("timeout_s = 30.0"));
        assert!(TrainConfig::load(None, &["dist.bucket_mb=0.0".into()]).is_err());
    }

    #[test]
    fn the_unnorm_key_is_written_only_when_set() {
        let c = TrainConfig::load(None, &[]).unwrap();
        assert_eq!(c.model.unnorm_key(), None);
        assert!(!toml::to_string_pretty(&c).unwrap().contains("unnorm_key"));
        let c = TrainConfig::load(None, &["model.unnorm_key=\"libero_10_no_noops\"".into()]).unwrap();
        assert_eq!(c.model.unnorm_key(), Some("libero_10_no_noops"));
        let written = toml::to_string_pretty(&c).unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&written).unwrap(), c);
    }

    /// Run folders from before `ppo.group_std_floor` compare equal to ones written now.
    #[test]
    fn the_group_std_floor_is_written_only_when_set() {
        let c = TrainConfig::load(None, &[]).unwrap();
        assert!(!toml::to_string_pretty(&c).unwrap().contains("group_std_floor"));
        let c = TrainConfig::load(None, &["ppo.group_std_floor=0.3".into()]).unwrap();
        let written = toml::to_string_pretty(&c).unwrap();
        assert!(written.contains("group_std_floor = 0.3"), "{written}");
        assert_eq!(toml::from_str::<TrainConfig>(&written).unwrap(), c);
    }

    #[test]
    fn a_config_file_only_names_what_it_changes() {
        let dir = std::env::temp_dir().join(format!("vla-rl-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("partial.toml");
        std::fs::write(&path, "run_name = \"x\"\n[ppo]\niterations = 7\n").unwrap();
        let c = TrainConfig::load(Some(&path), &["ppo.epochs=3".into()]).unwrap();
        let d = TrainConfig::load(None, &[]).unwrap();
        assert_eq!((c.run_name.as_str(), c.ppo.iterations, c.ppo.epochs), ("x", 7, 3));
        assert_eq!((c.ppo.actor_lr, &c.tasks), (d.ppo.actor_lr, &d.tasks));
        std::fs::write(&path, "[ppo]\niteratons = 7\n").unwrap();
        let err = format!("{:#}", TrainConfig::load(Some(&path), &[]).unwrap_err());
        assert!(err.contains("iteratons") && err.contains("partial.toml"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn unknown_fields_and_bad_values_are_named() {
        let err = TrainConfig::load(None, &["ppo.iteratons=3".into()]).unwrap_err().to_string();
        assert!(err.contains("iteratons") && err.contains("iterations"), "{err}");
        let err = format!("{:#}", TrainConfig::load(None, &["ppo.gamma=\"high\"".into()]).unwrap_err());
        assert!(err.contains("gamma"), "{err}");
        let dir = std::env::temp_dir().join(format!("vla-rl-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("bad.toml");
        std::fs::write(&file, DEFAULT_TOML.replace("[eval]", "[eval]\nepisodes = 3")).unwrap();
        let err = format!("{:#}", TrainConfig::load(Some(&file), &[]).unwrap_err());
        assert!(err.contains("bad.toml") && err.contains("episodes"), "{err}");
        let err = format!(
            "{:#}",
            TrainConfig::load(None, &["ppo.hypervla_noise_correlation=1.0".into()]).unwrap_err()
        );
        assert!(err.contains("hypervla_noise_correlation"), "{err}");
    }

    /// configs/hypervla.toml (the HyperVLA recipe) loads over the defaults as documented.
    #[test]
    fn the_hypervla_config_file_loads() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/hypervla.toml");
        let c = TrainConfig::load(Some(&file), &[]).unwrap();
        assert_eq!((c.model.actor, c.env.num_envs, c.ppo.minibatch_size), (ActorKind::Hypervla, 64, 128));
        assert_eq!(c.ppo.iterations, TrainConfig::load(None, &[]).unwrap().ppo.iterations);
    }

    /// The whole error of loading the defaults with `--set set`.
    fn refused(set: &str) -> String {
        format!("{:#}", TrainConfig::load(None, &[set.into()]).unwrap_err())
    }

    /// The run-config values a hostile but realistic user tried: each is refused before any
    /// stage runs, with the field named (NaN and negative numbers used to slip through).
    #[test]
    fn out_of_range_values_are_refused_naming_the_field() {
        for (set, field) in [
            ("env.step_timeout_s=-1.0", "env.step_timeout_s"),
            ("env.step_timeout_s=nan", "env.step_timeout_s"),
            ("env.image_size=0", "env.image_size"),
            ("env.num_envs=1000000000", "env.num_envs"),
            ("ppo.rollout_steps=0", "ppo.rollout_steps"),
            ("ppo.actor_lr=nan", "ppo.actor_lr"),
            ("ppo.temperature=-1.0", "ppo.temperature"),
            ("ppo.temperature=nan", "ppo.temperature"),
            ("eval.temperature=-0.5", "eval.temperature"),
            ("ppo.keep_checkpoints=0", "ppo.keep_checkpoints"),
            ("ppo.checkpoint_every=0", "ppo.checkpoint_every"),
            ("curriculum.decay=0.0", "curriculum.decay"),
            ("reward.coef=-1.0", "reward.coef"),
            ("sft.random_shift_px=32", "sft.random_shift_px"),
            ("demos.gripper_noise=1.5", "demos.gripper_noise"),
            ("demos.gripper_noise=nan", "demos.gripper_noise"),
            ("ppo.group_std_floor=-0.1", "ppo.group_std_floor"),
        ] {
            let err = refused(set);
            assert!(err.contains(field), "{set}: {err}");
        }
    }

    /// Frozen-vision SFT keeps one encoding per demo frame: random shifts, which change the
    /// images every step, and the HyperVLA actor, which has no such towers, are refused.
    #[test]
    fn frozen_vision_sft_refuses_shifts_and_the_hypervla_actor() {
        let load =
            |sets: &[&str]| TrainConfig::load(None, &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        let c = load(&["sft.vision=\"frozen\""]).unwrap();
        assert_eq!(c.sft.vision, SftVision::Frozen);
        assert_eq!(TrainConfig::load(None, &[]).unwrap().sft.vision, SftVision::Train);
        let err = format!("{:#}", load(&["sft.vision=\"frozen\"", "sft.random_shift_px=2"]).unwrap_err());
        assert!(err.contains("sft.random_shift_px = 2") && err.contains("sft.vision"), "{err}");
        let err = format!("{:#}", load(&["sft.vision=\"frozen\"", "model.actor=\"hypervla\""]).unwrap_err());
        assert!(err.contains("hypervla") && err.contains("sft.vision"), "{err}");
    }

    /// Every choice is an enum: unknown values are refused with the allowed ones listed.
    #[test]
    fn the_libero_protocol_defaults_to_openvla_and_mirrors_its_image_aug_check() {
        let c = TrainConfig::load(None, &[]).unwrap();
        assert_eq!(c.env.libero_protocol, rollout::LiberoProtocol::Openvla);
        let c = TrainConfig::load(None, &["env.libero_protocol=\"openvla_center_crop\"".into()]).unwrap();
        assert_eq!(c.env.libero_protocol, rollout::LiberoProtocol::OpenvlaCenterCrop);
        assert!(toml::to_string(&c.env).unwrap().contains("libero_protocol = \"openvla_center_crop\""));
        // A config written before the field existed still loads, with the default.
        let mut env = toml::Value::try_from(&c.env).unwrap();
        env.as_table_mut().unwrap().remove("libero_protocol");
        let old: EnvConfig = env.try_into().unwrap();
        assert_eq!(old.libero_protocol, rollout::LiberoProtocol::Openvla);
        // run_libero_eval.py: "image_aug" in the checkpoint -> center_crop must be on.
        let aug = "model.init=\"ckpts/openvla-7b+libero_spatial_no_noops+b16+lr-0.0005+lora-r32+dropout-0.0--image_aug\"";
        let err = refused(aug);
        assert!(err.contains("env.libero_protocol") && err.contains("openvla_center_crop"), "{err}");
        let ok = [aug.to_string(), "env.libero_protocol=\"openvla_center_crop\"".into()];
        // (Refused later only because the folder does not exist, not by this check.)
        assert!(TrainConfig::load(None, &ok)
            .map(|_| ())
            .err()
            .is_none_or(|e| !format!("{e:#}").contains("libero_protocol")));
    }

    #[test]
    fn unknown_choices_list_the_allowed_values() {
        for (set, allowed) in [
            ("ppo.advantage=\"grpo\"", "group"),
            ("model.actor=\"rt2\"", "hypervla"),
            ("ppo.rollout_dtype=\"fp8\"", "mixed"),
            ("ppo.episode_weighting=\"token\"", "episode"),
            ("ppo.hypervla_train=\"heads\"", "head_biases"),
            ("demos.init_states=\"some\"", "random"),
            ("model.device=\"gpu\"", "cuda:N"),
            ("reward.kind=\"dense\"", "rprm_potential"),
            ("reward.schedule=\"cosine\"", "linear_decay"),
            ("curriculum.rule=\"hard_first\"", "target50"),
            ("env.libero_protocol=\"tensorflow\"", "openvla_center_crop"),
            ("sft.lr_schedule=\"linear\"", "cosine"),
            ("demos.noise_dims=\"rotation\"", "translation"),
        ] {
            let err = refused(set);
            assert!(err.contains(allowed), "{set}: {err}");
        }
        let c = TrainConfig::load(None, &["model.device=\"cuda:1\"".into()]).unwrap();
        assert_eq!(c.model.device, DeviceChoice::Cuda(1));
        assert!(toml::to_string(&c.model).unwrap().contains("device = \"cuda:1\""));
    }

    /// Cosine: `lr` at the first step, half of it halfway, near 0 at the last; constant: `lr`.
    #[test]
    fn the_sft_learning_rate_follows_its_schedule() {
        let c =
            TrainConfig::load(None, &["sft.lr_schedule=\"cosine\"".into(), "sft.steps=100".into()]).unwrap();
        let lr = c.sft.lr;
        assert_eq!(c.sft.lr_at(0), lr);
        assert!((c.sft.lr_at(50) - lr / 2.0).abs() < 1e-12 * lr);
        assert!(c.sft.lr_at(99) < 0.001 * lr && c.sft.lr_at(99) > 0.0);
        assert!((1..100).all(|k| c.sft.lr_at(k) < c.sft.lr_at(k - 1)));
        let constant = TrainConfig::load(None, &[]).unwrap();
        assert_eq!(constant.sft.lr_schedule, LrSchedule::Constant);
        assert!((0..2000).step_by(250).all(|k| constant.sft.lr_at(k) == constant.sft.lr));
    }

    /// `model.device = "cuda"` on a machine without that GPU is refused, not run on the CPU.
    #[test]
    fn a_missing_cuda_device_is_refused() {
        let n = tch::Cuda::device_count().max(0) as usize;
        let err = DeviceChoice::Cuda(n).resolve().unwrap_err().to_string();
        assert!(err.contains(&format!("cuda:{n}")) || (n == 0 && err.contains("\"cuda\"")), "{err}");
        assert!(err.contains("CUDA device"), "{err}");
    }

    /// A few thousand mutated `--set` values over every field of the defaults: each loads or
    /// is an error, never a panic.
    #[test]
    fn mutated_overrides_are_errors_never_panics() {
        fn leaves(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                        leaves(&key, v, out);
                    }
                }
                _ => out.push(prefix.to_string()),
            }
        }
        let mut fields = Vec::new();
        leaves("", &toml::from_str(DEFAULT_TOML).unwrap(), &mut fields);
        assert!(fields.len() > 80, "{} fields", fields.len());
        let values = [
            "0",
            "-1",
            "1",
            "7",
            "1e9",
            "-1e300",
            "1e300",
            "nan",
            "inf",
            "-inf",
            "0.5",
            "-0.0",
            "18446744073709551615",
            "99999999999999999999",
            "\"\"",
            "\"x\"",
            "\"cuda:7\"",
            "true",
            "[]",
            "{}",
            "[1, 2]",
            "{ a = 1 }",
            "\"group\"",
            "\"0\"",
            "=",
            "\"\\u0000\"",
        ];
        let mut cases = 0;
        for f in &fields {
            for v in values {
                let set = format!("{f}={v}");
                let loaded = std::panic::catch_unwind(|| {
                    TrainConfig::load(None, std::slice::from_ref(&set)).map(drop)
                });
                assert!(loaded.is_ok(), "--set {set} panicked");
                cases += 1;
            }
        }
        assert!(cases > 2000, "{cases} cases");
    }
}
