//! The OpenVLA actor as the trainer uses it: environment images and instructions in, action
//! tokens, their log-probabilities, values and environment actions out.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use openvla::config::ActionStats;
use openvla::{
    ActionOutput, ActionTokenizer, Checkpoint, LoadOptions, OpenVlaConfig, PromptBatch, SampleOptions,
    ValueHead,
};
use tch::{nn, Device, Kind, Tensor};

pub struct Policy {
    pub checkpoint: Checkpoint,
    /// The critic's head, in its own VarStore so it has its own optimiser and learning rate.
    pub critic_vs: nn::VarStore,
    pub value_head: ValueHead,
    pub action_stats: ActionStats,
    pub action_tokenizer: ActionTokenizer,
    prompt_ids: HashMap<String, Vec<i64>>,
}

/// What one batched forward pass of the actor gives.
pub struct Acted {
    pub out: ActionOutput,
    /// Summed over the 7 tokens: log π(a|s) of the whole action.
    pub logp: Tensor,
    /// V(s), [B].
    pub values: Tensor,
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
        let keys: Vec<&String> = checkpoint.norm_stats.keys().collect();
        let action_stats = match keys.as_slice() {
            [only] => checkpoint.norm_stats[*only].action.clone(),
            [] => anyhow::bail!(
                "{}: no action statistics (norm_stats / dataset_statistics.json)",
                dir.display()
            ),
            _ => anyhow::bail!(
                "{}: several action statistics {keys:?}; keep one (the trainer's SFT writes one)",
                dir.display()
            ),
        };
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
            action_stats,
            action_tokenizer: ActionTokenizer::openvla(),
            prompt_ids: HashMap::new(),
        })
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
        let mut ids = Vec::with_capacity(instructions.len());
        for instruction in instructions {
            let instruction = instruction.as_ref();
            if !self.prompt_ids.contains_key(instruction) {
                self.prompt_ids.insert(instruction.to_string(), tokenizer.encode(instruction)?);
            }
            ids.push(self.prompt_ids[instruction].clone());
        }
        Ok(PromptBatch::from_ids(&ids, tokenizer.pad_id, self.device()))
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
        let pixels = self.pixel_values(images)?;
        let prompts = self.prompts(instructions)?;
        let out = self.checkpoint.model.sample(&pixels, &prompts, &Self::options(temperature))?;
        let values = tch::no_grad(|| self.value_head.forward(&out.hidden));
        Ok(Acted { logp: out.log_probs.sum_dim_intlist(1, false, Kind::Float), values, out })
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
        let pixels = self.pixel_values(images)?;
        let prompts = self.prompts(instructions)?;
        let out = self.checkpoint.model.score(&pixels, &prompts, tokens, &Self::options(temperature))?;
        let values = self.value_head.forward(&out.hidden.detach());
        Ok(Acted { logp: out.log_probs.sum_dim_intlist(1, false, Kind::Float), values, out })
    }

    /// V(s) alone (e.g. of final observations, to bootstrap truncated episodes).
    pub fn values<S: AsRef<str>>(&mut self, images: &Tensor, instructions: &[S]) -> Result<Tensor> {
        let pixels = self.pixel_values(images)?;
        let prompts = self.prompts(instructions)?;
        let opts = SampleOptions { temperature: 0.0, action_dim: 1, ..SampleOptions::default() };
        let out = self.checkpoint.model.sample(&pixels, &prompts, &opts)?;
        Ok(tch::no_grad(|| self.value_head.forward(&out.hidden)))
    }

    /// Action tokens [B, 7] -> environment actions in [-1, 1].
    pub fn decode_actions(&self, tokens: &Tensor) -> Result<Vec<[f32; 7]>> {
        let ids = Vec::<i64>::try_from(tokens.to_device(Device::Cpu).flatten(0, -1))?;
        ids.chunks(7)
            .map(|t| {
                let a = openvla::unnormalize(&self.action_tokenizer.decode(t), &self.action_stats)?;
                Ok(std::array::from_fn(|i| (a[i] as f32).clamp(-1.0, 1.0)))
            })
            .collect()
    }
}
