//! The RPRM network: a VLM of the policy's family (the OpenVLA crate's vision towers, projector
//! and Llama, at any size) reading (image, instruction), with a progress head on the LLM's hidden
//! state at the last prompt position (the state that would predict the first action token).
//!
//! Progress is a regression target in [0, 1]: `sigmoid(head(h))`, trained with binary
//! cross-entropy against the soft pseudo-labels. Regression rather than ordinal bins because the
//! labels are a piecewise-linear interpolation (any value in [0, 1] occurs), bins would add a
//! quantisation choice and a decoding rule, and the BCE gradient stays well scaled near 0 and 1,
//! where most of the labels are.
//!
//! Checkpoint: the policy's format: an HF-layout OpenVLA folder (LoRA merged in, as the
//! sampler's weights are) plus `progress_head.safetensors` and `rprm.json`.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use openvla::layers::{gelu, Linear, WeightInit};
use openvla::{Checkpoint, LoadOptions, Lora, LoraConfig, OpenVla, PromptBatch};
use tch::{nn, Device, Kind, Tensor};

pub const HEAD_FILE: &str = "progress_head.safetensors";
pub const META_FILE: &str = "rprm.json";

/// `progress_head.fc1` (hidden -> mlp_dim) -> GELU -> `progress_head.fc2` (-> 1 logit).
pub struct ProgressHead {
    fc1: Linear,
    fc2: Linear,
}

impl ProgressHead {
    pub fn new(p: &nn::Path, hidden: i64, mlp_dim: i64) -> Self {
        let p = p / "progress_head";
        Self {
            fc1: Linear::new(&p / "fc1", hidden, mlp_dim, true, WeightInit::Random),
            fc2: Linear::new(&p / "fc2", mlp_dim, 1, true, WeightInit::Random),
        }
    }

    /// [B, hidden] -> progress logits [B].
    pub fn forward(&self, hidden: &Tensor) -> Tensor {
        let x = hidden.to_kind(self.fc1.weight.kind());
        self.fc2.forward(&gelu(&self.fc1.forward(&x))).squeeze_dim(-1)
    }
}

pub struct Rprm {
    pub checkpoint: Checkpoint,
    pub head_vs: nn::VarStore,
    head: ProgressHead,
    lora: Option<(nn::VarStore, Lora)>,
    prompt_cache: openvla::preprocess::PromptCache,
}

impl Rprm {
    /// A fresh RPRM on the VLM checkpoint `dir`, shaped by `train` (`[rprm.train]`): a new
    /// progress head of `head_mlp_dim`, and LoRA adapters of `lora_rank` and `lora_alpha` on the
    /// LLM's linears when the rank is > 0 (the base then frozen); vision frozen unless
    /// `train_vision`. Only those four fields are read here.
    pub fn from_vlm(
        dir: &Path,
        device: Device,
        train: &crate::train::RprmTrainConfig,
        seed: u64,
    ) -> Result<Self> {
        let crate::train::RprmTrainConfig { head_mlp_dim, lora_rank, lora_alpha, train_vision, .. } = *train;
        let checkpoint = openvla::load(dir, LoadOptions { device, kind: Kind::Float })
            .with_context(|| format!("loading the RPRM's VLM from {}", dir.display()))?;
        let mut rprm = Self::with_head(checkpoint, head_mlp_dim, seed)?;
        if lora_rank > 0 {
            rprm.checkpoint.vs.freeze();
            let config = LoraConfig { r: lora_rank, alpha: lora_alpha, ..LoraConfig::default() };
            let vs = nn::VarStore::new(device);
            tch::manual_seed(seed.wrapping_add(0x5EED) as i64);
            let lora = rprm.checkpoint.model.add_lora(&vs, &config)?;
            rprm.lora = Some((vs, lora));
        }
        // The input embedding table stays as loaded (a step touches a few of its rows).
        let _ = rprm.checkpoint.model.language_model.embed_tokens.shallow_clone().requires_grad_(false);
        if !train_vision {
            for (name, mut t) in rprm.checkpoint.vs.variables() {
                if OpenVla::is_vision_variable(&name) {
                    let _ = t.requires_grad_(false);
                }
            }
        }
        Ok(rprm)
    }

    fn with_head(checkpoint: Checkpoint, head_mlp_dim: i64, seed: u64) -> Result<Self> {
        ensure!(checkpoint.tokenizer.is_some(), "{}: no tokenizer.json", checkpoint.dir.display());
        tch::manual_seed(seed as i64);
        let head_vs = nn::VarStore::new(checkpoint.model.device());
        let hidden = checkpoint.model.config.text_config.hidden_size;
        let head = ProgressHead::new(&head_vs.root(), hidden, head_mlp_dim);
        Ok(Self { checkpoint, head_vs, head, lora: None, prompt_cache: Default::default() })
    }

    /// A trained RPRM folder (`save`), frozen: for scoring.
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let meta_path = dir.join(META_FILE);
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&meta_path)
                .with_context(|| format!("{}: not an RPRM folder (no {META_FILE})", dir.display()))?,
        )
        .with_context(|| format!("parsing {}", meta_path.display()))?;
        let mlp = meta["head_mlp_dim"]
            .as_i64()
            .with_context(|| format!("{}: no head_mlp_dim", meta_path.display()))?;
        let checkpoint = openvla::load(dir, LoadOptions { device, kind: Kind::Float })
            .with_context(|| format!("loading the RPRM from {}", dir.display()))?;
        let mut rprm = Self::with_head(checkpoint, mlp, 0)?;
        let head_path = dir.join(HEAD_FILE);
        openvla::checkpoint::load_weights(&rprm.head_vs, std::slice::from_ref(&head_path))
            .with_context(|| format!("loading {}", head_path.display()))?;
        rprm.checkpoint.vs.freeze();
        rprm.head_vs.freeze();
        Ok(rprm)
    }

    /// Writes the HF folder (adapters merged in), the head and `meta` (+ `head_mlp_dim`).
    pub fn save(&mut self, dir: &Path, mut meta: serde_json::Value) -> Result<()> {
        self.set_merged(true);
        let ckpt = &self.checkpoint;
        let tokenizer = std::fs::read_to_string(ckpt.dir.join("tokenizer.json")).ok();
        let saved =
            openvla::save(dir, &ckpt.vs, &ckpt.model.config, tokenizer.as_deref(), Default::default());
        self.set_merged(false);
        saved?;
        // In name order, so one model gives one file, byte for byte.
        let mut head: Vec<(String, Tensor)> = self.head_vs.variables().into_iter().collect();
        head.sort_by(|a, b| a.0.cmp(&b.0));
        openvla::checkpoint::write_safetensors(&dir.join(HEAD_FILE), &head)?;
        meta["format"] = "vla_rl.rprm.v1".into();
        meta["head_mlp_dim"] = self.head.fc1.weight.size()[0].into();
        std::fs::write(dir.join(META_FILE), serde_json::to_string_pretty(&meta)?)?;
        Ok(())
    }

    fn set_merged(&mut self, merged: bool) {
        if self.lora.is_some() {
            self.checkpoint.model.set_lora_merged(merged);
        }
    }

    /// The trained variables: adapters (or the model's own trainable ones) and the head.
    pub fn trained_stores(&self) -> Vec<&nn::VarStore> {
        let base = self.lora.as_ref().map_or(&self.checkpoint.vs, |(vs, _)| vs);
        vec![base, &self.head_vs]
    }

    pub fn device(&self) -> Device {
        self.checkpoint.model.device()
    }

    /// True when vision and projector are frozen: patch embeddings can be computed once.
    pub fn vision_frozen(&self) -> bool {
        !self
            .checkpoint
            .vs
            .variables()
            .iter()
            .any(|(n, t)| OpenVla::is_vision_variable(n) && t.requires_grad())
    }

    /// uint8 [B, H, W, 3] -> projected patch embeddings [B, P, hidden], no gradients.
    pub fn patch_embeddings(&self, images: &Tensor) -> Result<Tensor> {
        tch::no_grad(|| self.patch_embeddings_with_grad(images))
    }

    /// As `patch_embeddings`, with gradients into trainable vision.
    pub fn patch_embeddings_with_grad(&self, images: &Tensor) -> Result<Tensor> {
        let model = &self.checkpoint.model;
        let pixels = openvla::preprocess_images(
            &images.to_device(self.device()),
            model.dims.image_size,
            model.config.use_fused_vision_backbone,
        )?;
        model.patch_embeddings(&pixels)
    }

    fn prompts<S: AsRef<str>>(&mut self, instructions: &[S]) -> Result<PromptBatch> {
        let tokenizer = self.checkpoint.tokenizer.as_ref().context("the RPRM has no tokenizer")?;
        let device = self.checkpoint.model.device();
        self.prompt_cache.batch(tokenizer, instructions, device)
    }

    /// Progress logits [B] from patch embeddings, with gradients (training: through adapters).
    pub fn logits_from_patches<S: AsRef<str>>(
        &mut self,
        patches: &Tensor,
        instructions: &[S],
    ) -> Result<Tensor> {
        self.set_merged(false);
        let prompts = self.prompts(instructions)?;
        let hidden = self.checkpoint.model.prompt_hidden_from_patches(patches, &prompts)?;
        Ok(self.head.forward(&hidden))
    }

    /// Predicted progress in [0, 1] per image, no gradients, on merged weights.
    pub fn score_patches<S: AsRef<str>>(&mut self, patches: &Tensor, instructions: &[S]) -> Result<Vec<f32>> {
        self.set_merged(true);
        let prompts = self.prompts(instructions)?;
        let progress = tch::no_grad(|| -> Result<Tensor> {
            let hidden = self.checkpoint.model.prompt_hidden_from_patches(patches, &prompts)?;
            Ok(self.head.forward(&hidden).sigmoid())
        })?;
        Ok(Vec::<f32>::try_from(progress.to_device(Device::Cpu).to_kind(Kind::Float))?)
    }

    /// `score_patches` from uint8 images [B, H, W, 3].
    pub fn score<S: AsRef<str>>(&mut self, images: &Tensor, instructions: &[S]) -> Result<Vec<f32>> {
        let patches = self.patch_embeddings(images)?;
        self.score_patches(&patches, instructions)
    }
}
