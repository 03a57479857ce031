//! `OpenVlaConfig`: mirrors the HF `config.json` of `openvla/openvla-7b` (`model_type: "openvla"`).
//!
//! The released file only names its vision towers by timm id; their dimensions are derived here
//! from the known ids. Any other size states them in the optional `vision_config` field (see
//! docs/CHECKPOINTS.md). Unknown JSON fields are kept in `extra` so a config round-trips.
use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Dimensions of one timm ViT tower (pre-LN, qkv bias, LayerNorm eps 1e-6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitDims {
    pub width: i64,
    pub depth: i64,
    pub heads: i64,
    pub mlp_dim: i64,
    pub patch_size: i64,
    /// DINOv2 register tokens (4 for `*_reg4_dinov2`).
    #[serde(default)]
    pub num_registers: i64,
    /// Class token present (DINOv2 yes, SigLIP no).
    #[serde(default)]
    pub class_token: bool,
    /// LayerScale `ls1`/`ls2` with `scale_factor` (DINOv2 yes, SigLIP no).
    #[serde(default)]
    pub layer_scale: bool,
    /// SigLIP's attention-pool head `attn_pool.*` is stored in the checkpoint (unused for features).
    #[serde(default)]
    pub attn_pool: bool,
}

impl VitDims {
    /// Tokens before the patches (class + registers); dropped from the features.
    pub fn num_prefix_tokens(&self) -> i64 {
        self.class_token as i64 + self.num_registers
    }

    /// Dimensions of a known timm model id (pretrained tag after '.' ignored).
    pub fn from_timm_id(id: &str) -> Option<VitDims> {
        let base = id.split('.').next().unwrap_or(id);
        match base {
            "vit_large_patch14_reg4_dinov2" => Some(VitDims {
                width: 1024,
                depth: 24,
                heads: 16,
                mlp_dim: 4096,
                patch_size: 14,
                num_registers: 4,
                class_token: true,
                layer_scale: true,
                attn_pool: false,
            }),
            "vit_so400m_patch14_siglip_224" => Some(VitDims {
                width: 1152,
                depth: 27,
                heads: 16,
                // timm: int(1152 * 3.7362)
                mlp_dim: 4304,
                patch_size: 14,
                num_registers: 0,
                class_token: false,
                layer_scale: false,
                attn_pool: true,
            }),
            _ => None,
        }
    }
}

/// Explicit tower dimensions (optional; required for ids `VitDims::from_timm_id` does not know).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct VisionConfig {
    /// `vision_backbone.featurizer` (DINOv2 in OpenVLA).
    #[serde(alias = "dino", default, skip_serializing_if = "Option::is_none")]
    pub featurizer: Option<VitDims>,
    /// `vision_backbone.fused_featurizer` (SigLIP in OpenVLA).
    #[serde(alias = "siglip", default, skip_serializing_if = "Option::is_none")]
    pub fused_featurizer: Option<VitDims>,
}

fn d_hidden() -> i64 {
    4096
}
fn d_inter() -> i64 {
    11008
}
fn d_layers() -> i64 {
    32
}
fn d_heads() -> i64 {
    32
}
fn d_eps() -> f64 {
    1e-6
}
fn d_theta() -> f64 {
    10000.0
}
fn d_vocab() -> i64 {
    32000
}
fn d_maxpos() -> i64 {
    2048
}
fn d_bos() -> i64 {
    1
}
fn d_eos() -> i64 {
    2
}
fn d_act() -> String {
    "silu".into()
}

/// Llama `text_config`. Defaults are `transformers.LlamaConfig`'s, because the released OpenVLA
/// config only stores the fields that differ (vocab_size, pad_token_id).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    #[serde(default = "d_hidden")]
    pub hidden_size: i64,
    #[serde(default = "d_inter")]
    pub intermediate_size: i64,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: i64,
    #[serde(default = "d_heads")]
    pub num_attention_heads: i64,
    /// `None` = multi-head attention (as many KV heads as query heads).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_key_value_heads: Option<i64>,
    #[serde(default = "d_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "d_theta")]
    pub rope_theta: f64,
    #[serde(default = "d_vocab")]
    pub vocab_size: i64,
    #[serde(default = "d_maxpos")]
    pub max_position_embeddings: i64,
    #[serde(default = "d_bos")]
    pub bos_token_id: i64,
    #[serde(default = "d_eos")]
    pub eos_token_id: i64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_token_id: Option<i64>,
    #[serde(default = "d_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

impl TextConfig {
    pub fn kv_heads(&self) -> i64 {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }
    pub fn head_dim(&self) -> i64 {
        self.hidden_size / self.num_attention_heads
    }
}

/// Action statistics of one dataset (`norm_stats[name].action` / dataset_statistics.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionStats {
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    /// Which dimensions are un-normalised; missing = all.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Vec<bool>>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    pub action: ActionStats,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// Each entry's q01/q99/mask have one value per action dimension (`key` names the map in errors:
/// `norm_stats` or dataset_statistics.json).
pub fn validate_norm_stats(key: &str, stats: &BTreeMap<String, DatasetStats>) -> Result<()> {
    for (name, s) in stats {
        let a = &s.action;
        let n = a.q01.len();
        if n == 0 || a.q99.len() != n || a.mask.as_ref().is_some_and(|m| m.len() != n) {
            bail!(
                "{key}.{name}.action: q01 has {n} values, q99 {}, mask {} (one per action dimension needed)",
                a.q99.len(),
                a.mask.as_ref().map_or("absent".to_string(), |m| m.len().to_string())
            );
        }
        if let Some((i, v)) = a.q01.iter().chain(&a.q99).enumerate().find(|(_, v)| !v.is_finite()) {
            bail!("{key}.{name}.action: value {i} of q01 ++ q99 is {v}, not finite");
        }
    }
    Ok(())
}

fn d_bins() -> i64 {
    256
}
fn d_true() -> bool {
    true
}
fn d_pad_multiple() -> i64 {
    64
}
fn d_pad_id() -> i64 {
    32000
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpenVlaConfig {
    pub vision_backbone_id: String,
    pub llm_backbone_id: String,
    pub arch_specifier: String,
    #[serde(default)]
    pub image_resize_strategy: String,
    /// One (square) input size per tower.
    pub image_sizes: Vec<i64>,
    pub timm_model_ids: Vec<String>,
    #[serde(default = "d_true")]
    pub use_fused_vision_backbone: bool,
    #[serde(default = "d_bins")]
    pub n_action_bins: i64,
    #[serde(default = "d_pad_id")]
    pub pad_token_id: i64,
    #[serde(default = "d_pad_multiple")]
    pub pad_to_multiple_of: i64,
    pub text_config: TextConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_stats: Option<BTreeMap<String, DatasetStats>>,
    /// Explicit tower dimensions (not in the released file; see docs/CHECKPOINTS.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vision_config: Option<VisionConfig>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, Value>,
}

/// Resolved dimensions of the whole model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelDims {
    pub featurizer: VitDims,
    pub fused_featurizer: Option<VitDims>,
    pub image_size: i64,
    pub num_patches: i64,
    /// Concatenated vision channels (projector input).
    pub vision_dim: i64,
}

/// Upper bounds of config.json's sizes. Generous (the released 7B is far inside them, and so is
/// a 70B Llama), but they keep every count computed from a config inside an i64 and turn a typo
/// (a stray sign, three extra zeros) into an error before anything is allocated.
pub mod limits {
    /// `hidden_size`, ViT `width`.
    pub const MAX_WIDTH: i64 = 1 << 16;
    /// `intermediate_size`, ViT `mlp_dim`.
    pub const MAX_FFN: i64 = 1 << 20;
    /// `num_hidden_layers`, ViT `depth`.
    pub const MAX_LAYERS: i64 = 1024;
    pub const MAX_VOCAB: i64 = 1 << 24;
    pub const MAX_POSITIONS: i64 = 1 << 20;
    /// `image_sizes` (pixels per side).
    pub const MAX_IMAGE_SIZE: i64 = 4096;
    pub const MAX_REGISTERS: i64 = 1024;
}

/// `value` if `lo <= value <= hi`, else an error naming the key and the value.
fn in_range(key: &str, value: i64, lo: i64, hi: i64) -> Result<i64> {
    if value < lo || value > hi {
        bail!("config: {key} = {value} is out of range (expected {lo}..={hi})");
    }
    Ok(value)
}

/// A positive, finite float (eps, RoPE theta): 0, negatives and inf make NaNs at run time.
fn positive(key: &str, value: f64) -> Result<f64> {
    if !(value.is_finite() && value > 0.0) {
        bail!("config: {key} = {value} must be a positive finite number");
    }
    Ok(value)
}

impl VitDims {
    /// The tower's own sizes (`key` names it in errors, e.g. `vision_config.featurizer`).
    fn validate(&self, key: &str, image_size: i64) -> Result<()> {
        use limits::*;
        let width = in_range(&format!("{key}.width"), self.width, 1, MAX_WIDTH)?;
        in_range(&format!("{key}.depth"), self.depth, 1, MAX_LAYERS)?;
        let heads = in_range(&format!("{key}.heads"), self.heads, 1, width)?;
        in_range(&format!("{key}.mlp_dim"), self.mlp_dim, 1, MAX_FFN)?;
        in_range(&format!("{key}.num_registers"), self.num_registers, 0, MAX_REGISTERS)?;
        let patch = in_range(&format!("{key}.patch_size"), self.patch_size, 1, image_size)?;
        if image_size % patch != 0 {
            bail!(
                "config: image size {image_size} is not a multiple of patch size {patch} ({key}.patch_size)"
            );
        }
        if width % heads != 0 {
            bail!("config: ViT width {width} not divisible by heads {heads} ({key})");
        }
        Ok(())
    }
}

impl TextConfig {
    /// Every size and id of `text_config` (errors name the key and the value).
    pub fn validate(&self) -> Result<()> {
        use limits::*;
        let h = in_range("text_config.hidden_size", self.hidden_size, 2, MAX_WIDTH)?;
        in_range("text_config.intermediate_size", self.intermediate_size, 1, MAX_FFN)?;
        in_range("text_config.num_hidden_layers", self.num_hidden_layers, 1, MAX_LAYERS)?;
        let heads = in_range("text_config.num_attention_heads", self.num_attention_heads, 1, h)?;
        if let Some(kv) = self.num_key_value_heads {
            in_range("text_config.num_key_value_heads", kv, 1, heads)?;
        }
        if h % heads != 0 || heads % self.kv_heads() != 0 {
            bail!(
                "config: text_config hidden_size {h} / heads {heads} / kv heads {} are inconsistent",
                self.kv_heads()
            );
        }
        if self.head_dim() % 2 != 0 {
            bail!("config: RoPE needs an even head_dim, got {}", self.head_dim());
        }
        positive("text_config.rms_norm_eps", self.rms_norm_eps)?;
        positive("text_config.rope_theta", self.rope_theta)?;
        let vocab = in_range("text_config.vocab_size", self.vocab_size, 1, MAX_VOCAB)?;
        in_range("text_config.max_position_embeddings", self.max_position_embeddings, 1, MAX_POSITIONS)?;
        in_range("text_config.bos_token_id", self.bos_token_id, 0, vocab - 1)?;
        in_range("text_config.eos_token_id", self.eos_token_id, 0, vocab - 1)?;
        if let Some(pad) = self.pad_token_id {
            in_range("text_config.pad_token_id", pad, 0, vocab - 1)?;
        }
        if self.hidden_act != "silu" {
            bail!("config: text_config.hidden_act `{}` not supported (only silu, as Llama)", self.hidden_act);
        }
        Ok(())
    }
}

impl OpenVlaConfig {
    /// Parses and validates a config.json (`validate`), naming the key of a field of the wrong
    /// type or a missing one.
    pub fn from_json_str(s: &str) -> Result<Self> {
        let mut de = serde_json::Deserializer::from_str(s);
        let cfg: OpenVlaConfig = serde_path_to_error::deserialize(&mut de)
            .map_err(|e| anyhow::anyhow!("{e}"))
            .context("parsing OpenVLA config.json")?;
        de.end().context("parsing OpenVLA config.json: trailing characters")?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let s = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_json_str(&s).with_context(|| format!("in {}", path.display()))
    }

    pub fn to_json_string(&self) -> Result<String> {
        Ok(serde_json::to_string_pretty(self)?)
    }

    /// Checks every size, id and tower of the config before anything is built from it: each
    /// dimension within `limits`, heads dividing widths, token ids inside the vocabulary and
    /// outside the action tokens, the image's patches within the LLM's positions. Errors name
    /// the key and its value. `dims` (and so `OpenVla::new`) calls it.
    pub fn validate(&self) -> Result<()> {
        self.dims().map(|_| ())
    }

    /// Tower dimensions (explicit `vision_config` first, then the known timm ids), after the
    /// checks of `validate`.
    pub fn dims(&self) -> Result<ModelDims> {
        let t = &self.text_config;
        t.validate()?;
        let vocab = t.vocab_size;
        let bins = self.n_action_bins;
        if bins < 2 {
            bail!("config: n_action_bins = {bins} is out of range (expected at least 2)");
        }
        if self.pad_token_id >= vocab || self.pad_token_id < bins {
            bail!(
                "config: pad_token_id = {} with n_action_bins = {bins} and text_config.vocab_size = {vocab}: \
                 the action tokens are the ids [pad_token_id - n_action_bins, pad_token_id) and the pad \
                 token an embedding row, so n_action_bins <= pad_token_id < vocab_size is needed",
                self.pad_token_id
            );
        }
        let actions = self.pad_token_id - bins..self.pad_token_id;
        for (key, id) in
            [("text_config.bos_token_id", t.bos_token_id), ("text_config.eos_token_id", t.eos_token_id)]
        {
            if actions.contains(&id) {
                bail!(
                    "config: {key} = {id} falls inside the action token ids {}..{}",
                    actions.start,
                    actions.end
                );
            }
        }
        in_range("pad_to_multiple_of", self.pad_to_multiple_of, 0, limits::MAX_VOCAB)?;
        if let Some(stats) = &self.norm_stats {
            validate_norm_stats("norm_stats", stats)?;
        }
        let n_towers = if self.use_fused_vision_backbone { 2 } else { 1 };
        if self.timm_model_ids.len() < n_towers {
            bail!(
                "config: timm_model_ids has {} entries, {} needed (use_fused_vision_backbone={})",
                self.timm_model_ids.len(),
                n_towers,
                self.use_fused_vision_backbone
            );
        }
        let explicit = self.vision_config.clone().unwrap_or_default();
        let tower = |i: usize, e: Option<VitDims>| -> Result<VitDims> {
            let id = &self.timm_model_ids[i];
            e.or_else(|| VitDims::from_timm_id(id)).with_context(|| {
                format!(
                    "unknown vision backbone timm id `{id}` (vision_backbone_id `{}`): state its dimensions in \
                     config.vision_config.{}",
                    self.vision_backbone_id,
                    if i == 0 { "featurizer" } else { "fused_featurizer" }
                )
            })
        };
        let featurizer = tower(0, explicit.featurizer)?;
        let fused =
            if self.use_fused_vision_backbone { Some(tower(1, explicit.fused_featurizer)?) } else { None };
        let image_size = *self.image_sizes.first().context("config: image_sizes is empty")?;
        for (i, &s) in self.image_sizes.iter().enumerate() {
            in_range(&format!("image_sizes[{i}]"), s, 1, limits::MAX_IMAGE_SIZE)?;
        }
        if self.image_sizes.iter().any(|&s| s != image_size) {
            bail!("config: towers with different image_sizes {:?} are not supported", self.image_sizes);
        }
        featurizer.validate("vision_config.featurizer", image_size)?;
        if let Some(f) = &fused {
            f.validate("vision_config.fused_featurizer", image_size)?;
        }
        let grid = |d: &VitDims| (image_size / d.patch_size).pow(2);
        let num_patches = grid(&featurizer);
        if let Some(f) = &fused {
            if grid(f) != num_patches {
                bail!("config: the two towers give different patch counts");
            }
        }
        // BOS, the patches and at least one action token must have positions.
        if num_patches + 2 > t.max_position_embeddings {
            bail!(
                "config: image_sizes {image_size} / patch_size {} give {num_patches} patches, more than \
                 text_config.max_position_embeddings = {} leaves room for (with BOS and an action token)",
                featurizer.patch_size,
                t.max_position_embeddings
            );
        }
        if !self.arch_specifier.ends_with("fused-gelu-mlp") {
            bail!("config: arch_specifier `{}` not supported (only *fused-gelu-mlp)", self.arch_specifier);
        }
        let vision_dim = featurizer.width + fused.as_ref().map_or(0, |f| f.width);
        Ok(ModelDims { featurizer, fused_featurizer: fused, image_size, num_patches, vision_dim })
    }

    /// Hidden size of the projector's first layer (`fused-gelu-mlp`: 4 x vision dim).
    pub fn projector_hidden(&self) -> Result<i64> {
        Ok(4 * self.dims()?.vision_dim)
    }

    /// Vocabulary of the tokenizer without the padding rows (ids of action tokens count down
    /// from here): `pad_token_id` is the first padded id (32000 for Llama-2).
    pub fn tokenizer_vocab_size(&self) -> i64 {
        self.pad_token_id
    }

    /// Number of parameters, computed from the dimensions only (nothing allocated). Counts every
    /// tensor stored in the checkpoint, including unused ones (ViT final norms, SigLIP attn_pool).
    pub fn num_parameters(&self) -> Result<u64> {
        let d = self.dims()?;
        let mut n = vit_params(&d.featurizer, d.num_patches);
        if let Some(f) = &d.fused_featurizer {
            n += vit_params(f, d.num_patches);
        }
        let t = &self.text_config;
        let (v, h) = (d.vision_dim, t.hidden_size);
        let ph = self.projector_hidden()?;
        n += v * ph + ph + ph * h + h + h * h + h;
        let kv = t.kv_heads() * t.head_dim();
        let bias = if t.attention_bias { 2 * h + 2 * kv } else { 0 };
        let layer = h * h * 2 + h * kv * 2 + bias + 3 * h * t.intermediate_size + 2 * h;
        n += self.embedding_parameters() + t.num_hidden_layers * layer + h;
        Ok(n as u64)
    }

    /// `embed_tokens` and `lm_head` (one matrix when `tie_word_embeddings`).
    fn embedding_parameters(&self) -> i64 {
        let t = &self.text_config;
        t.vocab_size * t.hidden_size * if t.tie_word_embeddings { 1 } else { 2 }
    }

    /// Parameters one RL action step reads, from the dimensions: both towers up to the
    /// second-to-last block (whose output is the feature), the projector, every LLM layer, the
    /// `prompt_tokens` embedding rows looked up and the 256 action rows of `lm_head` the actor
    /// scores (`SampleOptions::restrict_to_actions`).
    pub fn activated_parameters(&self, prompt_tokens: i64) -> Result<u64> {
        let d = self.dims()?;
        let t = &self.text_config;
        let h = t.hidden_size;
        let mut n = self.num_parameters()? as i64 - self.embedding_parameters();
        n += (prompt_tokens + self.n_action_bins) * h;
        for tower in std::iter::once(&d.featurizer).chain(d.fused_featurizer.as_ref()) {
            n -= tower.unused_parameters();
        }
        Ok(n as u64)
    }

    /// Named built-in configs: `openvla-7b`, `tiny` (64 px, patch 8), `tiny-224` (224 px, patch 14).
    pub fn builtin(name: &str) -> Result<Self> {
        match name {
            "openvla-7b" => Self::from_json_str(OPENVLA_7B_JSON),
            "tiny" => Ok(tiny_config(64, 8)),
            "tiny-224" => Ok(tiny_config(224, 14)),
            _ => bail!("unknown built-in model config `{name}` (known: {})", BUILTIN_NAMES.join(", ")),
        }
    }
}

pub const BUILTIN_NAMES: &[&str] = &["openvla-7b", "tiny", "tiny-224"];

fn vit_params(d: &VitDims, num_patches: i64) -> i64 {
    d.num_parameters(num_patches)
}

impl VitDims {
    /// Every tensor of the tower (as stored), from the dimensions.
    pub fn num_parameters(&self, num_patches: i64) -> i64 {
        let w = self.width;
        let mut n = w * 3 * self.patch_size * self.patch_size + w; // patch_embed.proj
        n += (self.num_prefix_tokens() + num_patches) * w; // cls, reg, pos_embed
        n += self.depth * self.block_parameters() + 2 * w; // + final norm
        n + self.unused_parameters() - self.block_parameters() - 2 * w
    }

    fn block_parameters(&self) -> i64 {
        let (w, m) = (self.width, self.mlp_dim);
        4 * w /* norms */ + 3 * w * w + 3 * w + w * w + w + 2 * w * m + m + w
            + if self.layer_scale { 2 * w } else { 0 }
    }

    /// Stored but not run for features: the last block, the final norm and SigLIP's attn_pool.
    pub fn unused_parameters(&self) -> i64 {
        let (w, m) = (self.width, self.mlp_dim);
        let pool = if self.attn_pool {
            // latent, q, kv, proj, norm, mlp
            w + (w * w + w) + (2 * w * w + 2 * w) + (w * w + w) + 2 * w + 2 * w * m + m + w
        } else {
            0
        };
        self.block_parameters() + 2 * w + pool
    }
}

/// The released `openvla/openvla-7b` config.json, norm_stats reduced to `bridge_orig`'s action
/// quantiles (all the model needs).
pub const OPENVLA_7B_JSON: &str = r#"{
  "arch_specifier": "no-align+fused-gelu-mlp",
  "architectures": ["OpenVLAForActionPrediction"],
  "hf_llm_id": "meta-llama/Llama-2-7b-hf",
  "image_resize_strategy": "resize-naive",
  "image_sizes": [224, 224],
  "llm_backbone_id": "llama2-7b-pure",
  "llm_max_length": 2048,
  "model_type": "openvla",
  "n_action_bins": 256,
  "norm_stats": {
    "bridge_orig": {
      "action": {
        "mask": [true, true, true, true, true, true, false],
        "q01": [-0.02872725307941437, -0.04170349963009357, -0.026093858778476715, -0.08092105075716972, -0.09288699507713317, -0.20718276381492615, 0.0],
        "q99": [0.028309678435325586, 0.040855254605412394, 0.040161586627364146, 0.08192047759890528, 0.07792850524187081, 0.20382574498653397, 1.0]
      }
    }
  },
  "output_projector_states": false,
  "pad_to_multiple_of": 64,
  "pad_token_id": 32000,
  "text_config": {
    "model_type": "llama",
    "pad_token_id": 32000,
    "torch_dtype": "bfloat16",
    "vocab_size": 32064
  },
  "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
  "timm_override_act_layers": [null, null],
  "torch_dtype": "bfloat16",
  "transformers_version": "4.40.1",
  "use_fused_vision_backbone": true,
  "vision_backbone_id": "dinosiglip-vit-so-224px"
}"#;

/// Tiny random-weight model for CPU RL and tests: real vocabulary (32064, so action ids are the
/// real ones), two small towers, a 2-layer GQA Llama.
fn tiny_config(image: i64, patch: i64) -> OpenVlaConfig {
    let mut norm_stats = BTreeMap::new();
    // q01=-1, q99=1: un-normalisation is the identity, for envs that take actions in [-1, 1].
    norm_stats.insert(
        "identity".to_string(),
        DatasetStats {
            action: ActionStats {
                q01: vec![-1.0; 7],
                q99: vec![1.0; 7],
                mask: Some(vec![true, true, true, true, true, true, false]),
                extra: BTreeMap::new(),
            },
            extra: BTreeMap::new(),
        },
    );
    let mut text_extra = BTreeMap::new();
    text_extra.insert("model_type".to_string(), Value::from("llama"));
    let mut extra = BTreeMap::new();
    extra.insert("model_type".to_string(), Value::from("openvla"));
    OpenVlaConfig {
        vision_backbone_id: format!("dinosiglip-tiny-{image}px"),
        llm_backbone_id: "llama2-tiny".into(),
        arch_specifier: "no-align+fused-gelu-mlp".into(),
        image_resize_strategy: "resize-naive".into(),
        image_sizes: vec![image, image],
        timm_model_ids: vec!["tiny_dinov2_reg4".into(), "tiny_siglip".into()],
        use_fused_vision_backbone: true,
        n_action_bins: 256,
        pad_token_id: 32000,
        pad_to_multiple_of: 64,
        text_config: TextConfig {
            hidden_size: 128,
            intermediate_size: 344,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: Some(2),
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            vocab_size: 32064,
            max_position_embeddings: 2048,
            bos_token_id: 1,
            eos_token_id: 2,
            pad_token_id: Some(32000),
            hidden_act: "silu".into(),
            attention_bias: false,
            tie_word_embeddings: false,
            extra: text_extra,
        },
        norm_stats: Some(norm_stats),
        vision_config: Some(VisionConfig {
            featurizer: Some(VitDims {
                width: 64,
                depth: 3,
                heads: 4,
                mlp_dim: 256,
                patch_size: patch,
                num_registers: 4,
                class_token: true,
                layer_scale: true,
                attn_pool: false,
            }),
            fused_featurizer: Some(VitDims {
                width: 96,
                depth: 3,
                heads: 4,
                mlp_dim: 384,
                patch_size: patch,
                num_registers: 0,
                class_token: false,
                layer_scale: false,
                attn_pool: true,
            }),
        }),
        extra,
    }
}
