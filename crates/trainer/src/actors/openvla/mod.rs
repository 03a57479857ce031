//! The OpenVLA actor as the trainer uses it: environment images and instructions in, action
//! tokens, their log-probabilities, values and environment actions out.

pub mod sft;
pub mod vision;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use openvla::config::ActionStats;
use openvla::{
    time_stage, ActionOutput, ActionTokenizer, Checkpoint, LoadOptions, OpenVla, OpenVlaConfig, PromptBatch,
    SampleOptions, SampleTimings, ValueHead,
};
use tch::{nn, Device, Kind, Tensor};

use crate::actors::{self, Draws, Observation, VisionInput};
use crate::config::{PpoSection, RolloutDtype};
use crate::unnorm::{self, Gripper};

pub struct Policy {
    pub checkpoint: Checkpoint,
    /// The critic's head, in its own VarStore so it has its own optimiser and learning rate.
    pub critic_vs: nn::VarStore,
    pub value_head: ValueHead,
    /// The action statistics by key: the checkpoint's, or after SFT the demonstrations' alone
    /// (`unnorm::TRAINER_KEY`). `unnorm::key_for_task` picks each task's.
    pub norm_stats: BTreeMap<String, ActionStats>,
    /// `model.unnorm_key` (None: by the task's suite, or the only key).
    pub unnorm_key: Option<String>,
    pub action_tokenizer: ActionTokenizer,
    prompt_cache: openvla::preprocess::PromptCache,
    /// RL's LoRA adapters (their own VarStore: the actor's trained variables), if any.
    lora: Option<(nn::VarStore, openvla::Lora)>,
    /// `ppo.rollout_dtype = "bf16"` or `"mixed"`: the RL rollout samples with a bf16 copy of
    /// the (merged) weights, copied from the f32 ones when each rollout starts.
    sampler: Option<(nn::VarStore, OpenVla)>,
    /// `"mixed"`: the sampler's prefill hands its cache to the f32 model for the decode steps
    /// and action heads.
    decode_in_f32: bool,
    /// `act` and `values` use the sampler (RL rollouts only: evaluation stays f32).
    in_rollout: bool,
    /// `act` adds each stage's wall time here when set (`time_stages`: `vla-rl bench rollout`).
    stage_timings: Option<ActTimings>,
}

/// Wall seconds of each stage of `Policy::act_timed`, added up over calls.
#[derive(Debug, Clone, Default)]
pub struct ActTimings {
    /// uint8 images -> pixel values (both towers' normalisations).
    pub preprocess: f64,
    /// Both vision towers and the projector.
    pub vision: f64,
    /// Prompt token ids (tokenized once per instruction) and left padding.
    pub prompts: f64,
    pub sample: SampleTimings,
    pub value: f64,
}

/// What one batched forward pass of the actor gives.
pub struct Acted {
    pub out: ActionOutput,
    /// Summed over the 7 tokens: log π(a|s) of the whole action.
    pub logp: Tensor,
    /// V(s), [B].
    pub values: Tensor,
    /// The projected patch embeddings the action came from, [B, P, hidden] (no gradients when
    /// the vision towers are frozen: then the PPO update starts from them).
    pub patches: Tensor,
}

impl Policy {
    /// Loads `init`: a checkpoint folder, or a built-in config name written with random weights
    /// into `scratch` first (so every run starts from a real checkpoint on disk).
    pub fn create(init: &str, scratch: &Path, value_mlp_dim: i64, device: Device, seed: u64) -> Result<Self> {
        let dir = if Path::new(init).join("config.json").is_file() {
            PathBuf::from(init)
        } else {
            let config = OpenVlaConfig::builtin(init).with_context(|| {
                format!("model.init = {init:?} is neither a checkpoint folder nor a built-in config")
            })?;
            let dir = scratch.join(format!("init-{init}"));
            if !dir.join("config.json").is_file() {
                openvla::checkpoint::init_random_with_seed(&config, &dir, seed as i64)?;
            }
            dir
        };
        let checkpoint = openvla::load(&dir, LoadOptions { device, kind: Kind::Float })
            .with_context(|| format!("loading the policy from {}", dir.display()))?;
        let norm_stats: BTreeMap<String, ActionStats> =
            checkpoint.norm_stats.iter().map(|(k, v)| (k.clone(), v.action.clone())).collect();
        ensure!(
            !norm_stats.is_empty(),
            "{}: no action statistics (norm_stats / dataset_statistics.json)",
            dir.display()
        );
        // The input embedding table (32064 x hidden) stays as loaded, as with LoRA fine-tuning:
        // a step touches a few dozen of its rows, yet AdamW would sweep all of them, about half
        // of the tiny model's optimiser time.
        let mut embeddings = checkpoint.model.language_model.embed_tokens.shallow_clone();
        let _ = embeddings.requires_grad_(false);
        tch::manual_seed(seed as i64);
        let critic_vs = nn::VarStore::new(device);
        let hidden = checkpoint.model.config.text_config.hidden_size;
        let value_head = ValueHead::new(&critic_vs.root(), hidden, value_mlp_dim);
        Ok(Self {
            checkpoint,
            critic_vs,
            value_head,
            norm_stats,
            unnorm_key: None,
            action_tokenizer: ActionTokenizer::openvla(),
            prompt_cache: Default::default(),
            lora: None,
            sampler: None,
            decode_in_f32: false,
            in_rollout: false,
            stage_timings: None,
        })
    }

    /// Sets the policy up for RL as `ppo` says: frozen vision (unless `train_vision`), LoRA
    /// adapters (if `lora_rank` > 0) with everything else frozen. Call before creating the
    /// optimiser and before loading an RL checkpoint, which holds exactly the trained variables.
    pub fn prepare_for_rl(&mut self, ppo: &PpoSection, seed: u64) -> Result<()> {
        if !ppo.train_vision {
            self.freeze_vision();
        }
        if ppo.lora_rank > 0 && self.lora.is_none() {
            self.checkpoint.vs.freeze();
            let mut targets: Vec<String> = openvla::lora::LLM_LINEARS.iter().map(|s| s.to_string()).collect();
            // The action logits come from the LM head's last 256 rows: RL must be able to move them.
            targets.push("lm_head".into());
            let config = openvla::LoraConfig {
                r: ppo.lora_rank,
                alpha: ppo.lora_alpha,
                target_modules: targets,
                ..openvla::LoraConfig::default()
            };
            let vs = nn::VarStore::new(self.device());
            // Seeded here, so the adapters' init does not depend on what ran before (a cached
            // SFT stage draws nothing).
            tch::manual_seed(seed.wrapping_add(0x10AA) as i64);
            let lora = self.checkpoint.model.add_lora(&vs, &config)?;
            self.lora = Some((vs, lora));
        }
        match ppo.rollout_dtype {
            RolloutDtype::F32 => self.sampler = None,
            RolloutDtype::Bf16 | RolloutDtype::Mixed if self.sampler.is_none() => {
                let mut vs = nn::VarStore::new(self.device());
                let model = OpenVla::new(
                    &vs.root(),
                    &self.checkpoint.model.config,
                    openvla::layers::WeightInit::Zeros,
                )?;
                vs.bfloat16();
                let ours = self.checkpoint.vs.variables();
                for name in vs.variables().keys() {
                    ensure!(ours.contains_key(name), "the bf16 sampler has {name}, which the policy lacks");
                }
                self.sampler = Some((vs, model));
            }
            RolloutDtype::Bf16 | RolloutDtype::Mixed => {}
        }
        self.decode_in_f32 = ppo.rollout_dtype == RolloutDtype::Mixed;
        Ok(())
    }

    /// Rollouts on (`true`) or off: with `ppo.rollout_dtype = "bf16"`, `act` and `values` then
    /// run the bf16 sampler, which a rollout's start fills with the merged f32 weights (they do
    /// not change within a rollout; the update runs between rollouts).
    pub fn set_in_rollout(&mut self, on: bool) {
        self.in_rollout = on;
        if on && self.sampler.is_some() {
            self.set_merged(true);
            let ours = self.checkpoint.vs.variables();
            let (vs, _) = self.sampler.as_ref().expect("checked");
            tch::no_grad(|| {
                for (name, mut t) in vs.variables() {
                    t.copy_(&ours[&name]);
                }
            });
        }
    }

    /// The model `act` and `values` run: the f32 policy (merged), or in a rollout the bf16
    /// sampler.
    fn acting_model(&mut self) -> &OpenVla {
        self.acting_models().0
    }

    /// In rollouts with a bf16 sampler: decode steps and heads with the f32 weights (`"mixed"`)
    /// or in bf16 (`"bf16"`); `prepare_for_rl` sets it from `ppo.rollout_dtype` (benchmarks
    /// switch it between runs of one policy).
    pub fn set_decode_in_f32(&mut self, on: bool) {
        self.decode_in_f32 = on;
    }

    /// `acting_model` and the model that runs its decode steps: itself, or with
    /// `ppo.rollout_dtype = "mixed"` in a rollout the f32 policy beside the bf16 sampler.
    fn acting_models(&mut self) -> (&OpenVla, &OpenVla) {
        self.set_merged(true);
        match &self.sampler {
            Some((_, model)) if self.in_rollout && self.decode_in_f32 => (model, &self.checkpoint.model),
            Some((_, model)) if self.in_rollout => (model, model),
            _ => (&self.checkpoint.model, &self.checkpoint.model),
        }
    }

    /// The actor's trained variables: the LoRA adapters, or the model's own.
    pub fn actor_vs(&self) -> &nn::VarStore {
        self.lora.as_ref().map_or(&self.checkpoint.vs, |(vs, _)| vs)
    }

    /// The trained variables (adapters or the model's own) and the critic's, writable: LoRA is
    /// unmerged first, so what is loaded into the adapters is what later merges.
    pub fn trained_mut(&mut self) -> (&mut nn::VarStore, &mut nn::VarStore) {
        self.set_merged(false);
        let actor = match self.lora.as_mut() {
            Some((vs, _)) => vs,
            None => &mut self.checkpoint.vs,
        };
        (actor, &mut self.critic_vs)
    }

    /// Sampling runs on merged weights (one matmul per linear, as deployment would); scoring
    /// with gradients runs through the adapters. Unmerging restores the base bit for bit.
    fn set_merged(&mut self, merged: bool) {
        if self.lora.is_some() {
            self.checkpoint.model.set_lora_merged(merged);
        }
    }

    /// Freezes the vision towers and the projector (`requires_grad = false`): RL then trains
    /// the LLM and the critic only, the optimisers and checkpoints leave these out, and the
    /// PPO update reuses the rollout's patch embeddings instead of recomputing them.
    pub fn freeze_vision(&mut self) {
        for (name, mut t) in self.checkpoint.vs.variables() {
            if OpenVla::is_vision_variable(&name) {
                let _ = t.requires_grad_(false);
            }
        }
    }

    /// Undoes `freeze_vision`: the towers and projector train again.
    pub fn unfreeze_vision(&mut self) {
        for (name, mut t) in self.checkpoint.vs.variables() {
            if OpenVla::is_vision_variable(&name) {
                let _ = t.requires_grad_(true);
            }
        }
    }

    /// True when no vision or projector weight is trained: patch embeddings can be cached.
    pub fn vision_frozen(&self) -> bool {
        !self
            .checkpoint
            .vs
            .variables()
            .iter()
            .any(|(name, t)| OpenVla::is_vision_variable(name) && t.requires_grad())
    }

    /// uint8 [B, H, W, 3] -> projected patch embeddings [B, P, hidden], without gradients.
    pub fn patch_embeddings(&self, images: &Tensor) -> Result<Tensor> {
        let pixels = self.pixel_values(images)?;
        tch::no_grad(|| self.checkpoint.model.patch_embeddings(&pixels))
    }

    pub fn device(&self) -> Device {
        self.checkpoint.model.device()
    }

    /// uint8 [B, H, W, 3] -> the model's pixel values.
    pub fn pixel_values(&self, images: &Tensor) -> Result<Tensor> {
        let model = &self.checkpoint.model;
        openvla::preprocess_images(
            &images.to_device(self.device()),
            model.dims.image_size,
            model.config.use_fused_vision_backbone,
        )
    }

    pub fn prompts<S: AsRef<str>>(&mut self, instructions: &[S]) -> Result<PromptBatch> {
        let tokenizer = self.checkpoint.tokenizer.as_ref().context("the checkpoint has no tokenizer.json")?;
        let device = self.checkpoint.model.device();
        self.prompt_cache.batch(tokenizer, instructions, device)
    }

    fn options(temperature: f64) -> SampleOptions {
        SampleOptions { temperature, ..SampleOptions::default() }
    }

    /// Samples actions (no gradients). `temperature` 0 is greedy.
    pub fn act<S: AsRef<str>>(
        &mut self,
        images: &Tensor,
        instructions: &[S],
        temperature: f64,
    ) -> Result<Acted> {
        self.act_at(images, instructions, temperature, None)
    }

    /// `act` with token k of row b drawn at `uniforms[b][k]` in (0, 1] ([B, 7]; `None`:
    /// libtorch's generator).
    pub fn act_at<S: AsRef<str>>(
        &mut self,
        images: &Tensor,
        instructions: &[S],
        temperature: f64,
        uniforms: Option<&Tensor>,
    ) -> Result<Acted> {
        let mut timings = self.stage_timings.take();
        let acted = self.act_timed(images, instructions, temperature, uniforms, timings.as_mut());
        self.stage_timings = timings;
        acted
    }

    /// From now on `act` adds its stages' wall times up (`stage_timings`), from zero; `false`
    /// stops (nothing is measured by default).
    pub fn time_stages(&mut self, on: bool) {
        self.stage_timings = on.then(ActTimings::default);
    }

    pub fn stage_timings(&self) -> Option<&ActTimings> {
        self.stage_timings.as_ref()
    }

    /// `act_at`, adding each stage's wall time to `timings` when given (`vla-rl bench rollout`); with `None` nothing is measured.
    fn act_timed<S: AsRef<str>>(
        &mut self,
        images: &Tensor,
        instructions: &[S],
        temperature: f64,
        uniforms: Option<&Tensor>,
        mut timings: Option<&mut ActTimings>,
    ) -> Result<Acted> {
        let dev = self.device();
        let pixels =
            time_stage(timings.as_deref_mut().map(|t| &mut t.preprocess), dev, || self.pixel_values(images))?;
        let prompts =
            time_stage(timings.as_deref_mut().map(|t| &mut t.prompts), dev, || self.prompts(instructions))?;
        let (model, decoder) = self.acting_models();
        let patches = time_stage(timings.as_deref_mut().map(|t| &mut t.vision), dev, || {
            tch::no_grad(|| model.patch_embeddings(&pixels))
        })?;
        let out = model.sample_from_patches_decoding_with(
            decoder,
            &patches,
            &prompts,
            &Self::options(temperature),
            uniforms,
            timings.as_deref_mut().map(|t| &mut t.sample),
        )?;
        let values = time_stage(timings.map(|t| &mut t.value), dev, || {
            tch::no_grad(|| self.value_head.forward(&out.hidden))
        });
        Ok(Acted { logp: out.log_probs.sum_dim_intlist(1, false, Kind::Float), values, out, patches })
    }

    /// Teacher-forced log-probabilities of `tokens` with gradients; the value head reads the
    /// hidden state detached, so the critic's loss does not move the policy's backbone.
    pub fn score<S: AsRef<str>>(
        &mut self,
        images: &Tensor,
        instructions: &[S],
        tokens: &Tensor,
        temperature: f64,
    ) -> Result<Acted> {
        self.set_merged(false);
        let pixels = self.pixel_values(images)?;
        let patches = self.checkpoint.model.patch_embeddings(&pixels)?;
        self.score_patches(&patches, instructions, tokens, temperature)
    }

    /// `score` from patch embeddings kept from the rollout (frozen vision): the update then runs
    /// no vision forward or backward.
    pub fn score_patches<S: AsRef<str>>(
        &mut self,
        patches: &Tensor,
        instructions: &[S],
        tokens: &Tensor,
        temperature: f64,
    ) -> Result<Acted> {
        self.set_merged(false);
        let prompts = self.prompts(instructions)?;
        let out = self.checkpoint.model.score_from_patches(
            patches,
            &prompts,
            tokens,
            &Self::options(temperature),
        )?;
        let values = self.value_head.forward(&out.hidden.detach());
        let logp = out.log_probs.sum_dim_intlist(1, false, Kind::Float);
        Ok(Acted { logp, values, out, patches: patches.shallow_clone() })
    }

    /// V(s) alone (e.g. of final observations, to bootstrap truncated episodes).
    pub fn values<S: AsRef<str>>(&mut self, images: &Tensor, instructions: &[S]) -> Result<Tensor> {
        let pixels = self.pixel_values(images)?;
        let prompts = self.prompts(instructions)?;
        let opts = SampleOptions { temperature: 0.0, action_dim: 1, ..SampleOptions::default() };
        let out = self.acting_model().sample(&pixels, &prompts, &opts)?;
        Ok(tch::no_grad(|| self.value_head.forward(&out.hidden)))
    }

    /// Statistics and gripper convention of `task`'s actions (`unnorm::key_for_task`).
    pub fn action_stats_for(&self, task: &str) -> Result<(&ActionStats, Gripper)> {
        let key =
            unnorm::key_for_task(&self.norm_stats, self.unnorm_key.as_deref(), task, &self.checkpoint.dir)?;
        Ok((&self.norm_stats[&key], Gripper::of_key(&key)))
    }

    /// The demonstrations' statistics replace the checkpoint's (SFT trains on them): one key,
    /// in the environments' units.
    pub fn set_action_stats(&mut self, stats: ActionStats) {
        self.norm_stats = BTreeMap::from([(unnorm::TRAINER_KEY.to_string(), stats)]);
    }

    /// Action tokens [B, 7] of envs running `tasks` (one per row) -> environment actions in
    /// [-1, 1]: un-normalised with the task's statistics; the gripper post-processed as
    /// OpenVLA's LIBERO evaluation when they are OpenVLA's (`unnorm::Gripper`).
    pub fn decode_actions(&self, tokens: &Tensor, tasks: &[&str]) -> Result<Vec<[f32; 7]>> {
        let ids = Vec::<i64>::try_from(tokens.to_device(Device::Cpu).flatten(0, -1))?;
        ensure!(ids.len() == 7 * tasks.len(), "{} action tokens for {} tasks", ids.len(), tasks.len());
        ids.chunks(7)
            .zip(tasks)
            .map(|(t, task)| {
                let (stats, gripper) = self.action_stats_for(task)?;
                let mut a = openvla::unnormalize(&self.action_tokenizer.decode(t), stats)?;
                if gripper == Gripper::OpenVla {
                    openvla::libero_gripper(&mut a);
                }
                Ok(std::array::from_fn(|i| (a[i] as f32).clamp(-1.0, 1.0)))
            })
            .collect()
    }
}

impl actors::Actor for Policy {
    fn kind(&self) -> crate::config::ActorKind {
        crate::config::ActorKind::Openvla
    }

    fn device(&self) -> Device {
        Policy::device(self)
    }

    fn act(
        &mut self,
        images: &Tensor,
        instructions: &[&str],
        _envs: &[usize],
        _new_episode: &[bool],
        temperature: f64,
        mut draws: Draws<'_>,
    ) -> Result<actors::Acted> {
        let rows: Vec<usize> = (0..instructions.len()).collect();
        let uniforms = if temperature > 0.0 {
            draws.uniforms(&rows, Self::options(temperature).action_dim as usize, self.device())?
        } else {
            None
        };
        let a = self.act_at(images, instructions, temperature, uniforms.as_ref())?;
        // Frozen vision: the update starts from the patch embeddings; else from the images.
        let vision = if self.vision_frozen() {
            VisionInput::Patches(a.patches)
        } else {
            VisionInput::Images(images.shallow_clone())
        };
        Ok(actors::Acted {
            entropy: a.out.entropy.sum_dim_intlist(1, false, Kind::Float),
            logp: a.logp,
            values: a.values,
            action: a.out.tokens,
            observation: Observation { vision, episode: None },
        })
    }

    fn score(
        &mut self,
        observation: &Observation,
        instructions: &[&str],
        actions: &Tensor,
        temperature: f64,
    ) -> Result<actors::Scored> {
        let a = match &observation.vision {
            VisionInput::Images(images) => Policy::score(self, images, instructions, actions, temperature)?,
            VisionInput::Patches(patches) => {
                self.score_patches(patches, instructions, actions, temperature)?
            }
        };
        Ok(actors::Scored {
            entropy: a.out.entropy.sum_dim_intlist(1, false, Kind::Float),
            logp: a.logp,
            values: a.values,
        })
    }

    fn values(&mut self, images: &Tensor, instructions: &[&str], _envs: &[usize]) -> Result<Tensor> {
        Policy::values(self, images, instructions)
    }

    fn decode_actions(&self, actions: &Tensor, tasks: &[&str]) -> Result<Vec<[f32; 7]>> {
        Policy::decode_actions(self, actions, tasks)
    }

    fn prepare_for_rl(&mut self, ppo: &PpoSection, seed: u64) -> Result<()> {
        Policy::prepare_for_rl(self, ppo, seed)
    }

    fn actor_vs(&self) -> &nn::VarStore {
        Policy::actor_vs(self)
    }

    fn critic_vs(&self) -> &nn::VarStore {
        &self.critic_vs
    }

    fn trained_mut(&mut self) -> (&mut nn::VarStore, &mut nn::VarStore) {
        Policy::trained_mut(self)
    }

    fn set_in_rollout(&mut self, on: bool) {
        Policy::set_in_rollout(self, on)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.save_with(dir, Default::default())
    }

    fn behaviour_cloning(
        &mut self,
        demos: &crate::demos::DemoSet,
        config: &crate::config::SftConfig,
        seed: u64,
        log: actors::SftLog<'_>,
        checkpoints: &crate::run::sft_checkpoint::SftCheckpoints,
        group: &dist::ProcessGroup,
    ) -> Result<f64> {
        sft::train(self, demos, config, seed, log, checkpoints, group)
    }

    fn pretrain_vision(
        &mut self,
        demos: &crate::demos::DemoSet,
        config: &crate::config::VisionStageConfig,
        seed: u64,
        log: actors::SftLog<'_>,
        group: &dist::ProcessGroup,
    ) -> Result<f64> {
        vision::train(self, demos, config, seed, log, group)
    }

    fn as_openvla(&self) -> Option<&Policy> {
        Some(self)
    }

    fn as_openvla_mut(&mut self) -> Option<&mut Policy> {
        Some(self)
    }
}

/// The tokenizer files of a HF model folder that an export carries over (the project reads
/// `tokenizer.json`; the others are for transformers' `AutoTokenizer`).
pub const TOKENIZER_FILES: [&str; 5] = [
    "tokenizer.json",
    "tokenizer.model",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
];

impl Policy {
    /// The policy as a HF OpenVLA folder (`config.json`, weights, `dataset_statistics.json`,
    /// `tokenizer.json`): the SFT stage's output, and with `opts` what `vla-rl export` writes.
    /// The statistics are the policy's own action statistics (one key).
    pub fn save_with(&self, dir: &Path, opts: openvla::SaveOptions) -> Result<()> {
        let ckpt = &self.checkpoint;
        let tokenizer = std::fs::read_to_string(ckpt.dir.join("tokenizer.json")).ok();
        // The statistics as the policy decodes with them (after SFT: the demos' alone, one key,
        // as upstream's fine-tunes carry theirs).
        let stats: BTreeMap<String, openvla::config::DatasetStats> = self
            .norm_stats
            .iter()
            .map(|(k, a)| {
                (k.clone(), openvla::config::DatasetStats { action: a.clone(), extra: Default::default() })
            })
            .collect();
        let mut config = ckpt.model.config.clone();
        config.norm_stats = Some(stats.clone());
        openvla::save(dir, &ckpt.vs, &config, tokenizer.as_deref(), opts)?;
        let path = dir.join("dataset_statistics.json");
        std::fs::write(&path, serde_json::to_string_pretty(&stats)?)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }

    /// Writes the policy with its LoRA adapters merged into the weights (a HF OpenVLA folder, as
    /// `save_with`), plus the tokenizer files of the folder it was loaded from, then of
    /// `more_tokenizer_dirs` (first found wins). The weights stay merged afterwards.
    pub fn export_merged(
        &mut self,
        dir: &Path,
        opts: openvla::SaveOptions,
        more_tokenizer_dirs: &[&Path],
    ) -> Result<()> {
        self.set_merged(true);
        self.save_with(dir, opts)?;
        for file in TOKENIZER_FILES {
            let to = dir.join(file);
            if to.exists() {
                continue;
            }
            let from = std::iter::once(self.checkpoint.dir.as_path())
                .chain(more_tokenizer_dirs.iter().copied())
                .map(|d| d.join(file))
                .find(|p| p.is_file());
            if let Some(from) = from {
                std::fs::copy(&from, &to)
                    .with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
            }
        }
        Ok(())
    }

    /// Whether RL added LoRA adapters (`ppo.lora_rank` > 0, after `prepare_for_rl`).
    pub fn has_lora(&self) -> bool {
        self.lora.is_some()
    }

    /// The RL LoRA adapters as a PEFT adapter folder for the Llama alone (a transformers
    /// `LlamaForCausalLM` built from this policy's base weights); an error without adapters.
    pub fn export_peft(&self, dir: &Path, base_model: &str) -> Result<()> {
        let (vs, lora) = self.lora.as_ref().context("the policy has no LoRA adapters")?;
        openvla::export_peft(dir, vs, lora, base_model, openvla::PeftBase::Llama, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_policy(tag: &str) -> (Policy, PathBuf) {
        let dir = std::env::temp_dir().join(format!("vla-rl-policy-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        (Policy::create("tiny", &dir, 32, Device::Cpu, 3).unwrap(), dir)
    }

    fn images(b: i64) -> Tensor {
        tch::manual_seed(11);
        Tensor::randint(256, [b, 64, 64, 3], (Kind::Uint8, Device::Cpu))
    }

    /// The frozen-vision update scores the rollout's cached patch embeddings: it must give the
    /// same log-probs as scoring from the images, and no gradient may reach the vision towers.
    #[test]
    fn cached_patch_embeddings_score_like_images_and_frozen_vision_gets_no_gradient() {
        let (mut policy, dir) = tiny_policy("cache");
        assert!(!policy.vision_frozen());
        policy.freeze_vision();
        assert!(policy.vision_frozen());
        let (obs, instr) = (images(3), ["pick up the blue can and lift it"; 3]);
        let acted = policy.act(&obs, &instr, 1.0).unwrap();
        let from_images = policy.score(&obs, &instr, &acted.out.tokens, 1.0).unwrap();
        let from_patches = policy.score_patches(&acted.patches, &instr, &acted.out.tokens, 1.0).unwrap();
        let diff = (&from_images.logp - &from_patches.logp).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "log-probs differ by {diff}");
        let sampled = (&acted.logp - &from_patches.logp).abs().max().double_value(&[]);
        assert!(sampled < 1e-4, "sampler and scorer disagree by {sampled}");
        from_patches.logp.sum(Kind::Float).backward();
        let vars = policy.checkpoint.vs.variables();
        let vision_grads = vars
            .iter()
            .filter(|(n, _)| OpenVla::is_vision_variable(n))
            .filter(|(_, t)| t.grad().defined())
            .count();
        assert_eq!(vision_grads, 0);
        let llm_grads =
            vars.iter().filter(|(n, t)| n.starts_with("language_model.") && t.grad().defined()).count();
        assert!(llm_grads > 0, "the LLM must still train");
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// RL with LoRA: only adapters train, sampling runs on merged weights and agrees with the
    /// adapter path, and the base weights come back bit for bit after each merge.
    #[test]
    fn lora_actor_samples_merged_scores_through_adapters_and_keeps_the_base() {
        let (mut policy, dir) = tiny_policy("lora");
        let mut ppo = crate::config::TrainConfig::load(None, &[]).unwrap().ppo;
        ppo.lora_rank = 4;
        policy.prepare_for_rl(&ppo, 0).unwrap();
        assert!(policy.vision_frozen());
        let trained = policy.checkpoint.vs.variables().values().filter(|t| t.requires_grad()).count();
        assert_eq!(trained, 0, "the base must be frozen");
        let names: Vec<String> = policy.actor_vs().variables().into_keys().collect();
        assert!(!names.is_empty() && names.iter().all(|n| n.contains(".lora_")), "{names:?}");
        assert!(names.iter().any(|n| n.contains("lm_head.lora_B")), "the LM head is adapted");
        // Move the adapters off their zero init so merged and unmerged weights differ.
        tch::no_grad(|| {
            for (_, mut v) in policy.actor_vs().variables() {
                let _ = v.g_add_(&(v.randn_like() * 0.05));
            }
        });
        let q = "language_model.model.layers.0.self_attn.q_proj.weight";
        let base = policy.checkpoint.vs.variables()[q].copy();
        let (obs, instr) = (images(2), ["pick up the blue can and lift it"; 2]);
        let acted = policy.act(&obs, &instr, 1.0).unwrap();
        assert!(!policy.checkpoint.vs.variables()[q].equal(&base), "sampling runs merged");
        let scored = policy.score_patches(&acted.patches, &instr, &acted.out.tokens, 1.0).unwrap();
        assert!(policy.checkpoint.vs.variables()[q].equal(&base), "unmerge restores the base exactly");
        let diff = (&acted.logp - &scored.logp).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "merged sampler and adapter scorer differ by {diff}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// A tiny policy set up for RL (LoRA rank 4) with `ppo.rollout_dtype = rollout_dtype`.
    fn rl_policy(rollout_dtype: RolloutDtype) -> (Policy, PathBuf) {
        let (mut policy, dir) = tiny_policy(&format!("{rollout_dtype:?}"));
        let mut ppo = crate::config::TrainConfig::load(None, &[]).unwrap().ppo;
        ppo.lora_rank = 4;
        ppo.rollout_dtype = rollout_dtype;
        policy.prepare_for_rl(&ppo, 0).unwrap();
        (policy, dir)
    }

    /// `ppo.rollout_dtype = "bf16"`: inside rollouts the policy acts through a bf16 copy of the
    /// merged weights (its patch embeddings are bf16), close to the f32 scorer; outside them it
    /// acts in f32 as before; after the weights change, the next rollout's copy follows them.
    #[test]
    fn the_bf16_sampler_acts_in_rollouts_only_and_follows_the_weights() {
        let (mut policy, dir) = rl_policy(RolloutDtype::Bf16);
        let (obs, instr) = (images(4), ["pick up the blue can and lift it"; 4]);
        let f32_act = policy.act(&obs, &instr, 0.0).unwrap();
        assert_eq!(f32_act.patches.kind(), Kind::Float, "outside rollouts the f32 policy acts");
        policy.set_in_rollout(true);
        // Greedy (log π of the temperature-1 distribution): no draws from the global generator.
        let bf16_act = policy.act(&obs, &instr, 0.0).unwrap();
        assert_eq!(bf16_act.patches.kind(), Kind::BFloat16, "inside rollouts the bf16 sampler acts");
        let scored = policy.score_patches(&bf16_act.patches, &instr, &bf16_act.out.tokens, 1.0).unwrap();
        let gap = (&bf16_act.logp - &scored.logp).abs().max().double_value(&[]);
        assert!(gap > 0.0 && gap < 0.5, "bf16 sampler vs f32 scorer: |Δ log π| = {gap}");
        // Move the adapters by a fixed pattern: the next rollout action must come from the new
        // weights.
        tch::no_grad(|| {
            for (_, mut v) in policy.actor_vs().variables() {
                let pattern = Tensor::arange(v.numel() as i64, (Kind::Float, v.device())).sin().view_as(&v);
                let _ = v.g_add_(&(pattern * 0.05));
            }
        });
        // The next rollout starts from the new weights.
        policy.set_in_rollout(true);
        let moved = policy.act(&obs, &instr, 0.0).unwrap();
        let rescored = policy.score_patches(&moved.patches, &instr, &moved.out.tokens, 1.0).unwrap();
        let gap = (&moved.logp - &rescored.logp).abs().max().double_value(&[]);
        // The change matters: a sampler left on the old weights would be far off.
        let old = policy.score_patches(&bf16_act.patches, &instr, &bf16_act.out.tokens, 1.0).unwrap();
        let moved_by = (&bf16_act.logp - &old.logp).abs().max().double_value(&[]);
        assert!(moved_by > 0.5, "the adapters' change moved log π by only {moved_by}");
        // The new sampler is off by bf16 rounding alone. With sampled actions and random moves
        // it was 0.05-0.6 over seven runs (one CI failure), where a stale sampler was off by
        // 3.7-16; the bound stays relative to the latter, the initial weights being drawn from
        // the global generator that tests running beside this one share.
        assert!(
            gap < 0.25 * moved_by,
            "after the change, bf16 sampler vs f32 scorer: |Δ log π| = {gap}, a stale sampler's {moved_by}"
        );
        policy.set_in_rollout(false);
        assert_eq!(policy.act(&obs, &instr, 0.0).unwrap().patches.kind(), Kind::Float);
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// `ppo.rollout_dtype = "mixed"`: in rollouts the bf16 copy runs the towers and the prefill
    /// (bf16 patch embeddings), the f32 weights the decode steps (an f32 hidden state), closer
    /// to the f32 scorer than the all-bf16 sampler; outside rollouts the f32 policy acts.
    #[test]
    fn the_mixed_sampler_decodes_with_the_f32_weights() {
        let (mut policy, dir) = rl_policy(RolloutDtype::Mixed);
        let (obs, instr) = (images(4), ["pick up the blue can and lift it"; 4]);
        policy.set_in_rollout(true);
        tch::manual_seed(3);
        let mixed = policy.act(&obs, &instr, 1.0).unwrap();
        assert_eq!(mixed.patches.kind(), Kind::BFloat16, "the bf16 copy runs the towers");
        assert_eq!(mixed.out.hidden.kind(), Kind::Float, "the f32 weights decode");
        let scored = policy.score_patches(&mixed.patches, &instr, &mixed.out.tokens, 1.0).unwrap();
        let gap = (&mixed.logp - &scored.logp).abs().max().double_value(&[]);
        assert!(gap > 0.0 && gap < 0.5, "mixed sampler vs f32 scorer: |Δ log π| = {gap}");
        policy.set_in_rollout(false);
        let outside = policy.act(&obs, &instr, 0.0).unwrap();
        assert_eq!(outside.patches.kind(), Kind::Float);
        std::fs::remove_dir_all(dir).unwrap();
    }
}
