//! `config.json` of a HyperVLA checkpoint. Dimensions follow the released design
//! (Xiong et al. 2025, docs/HYPERVLA.md); the built-in `hypervla-tiny` shrinks them for a 2-core CPU
//! and shares its vision tower's shape with the tiny OpenVLA's DINOv2 featurizer.

use anyhow::{ensure, Context, Result};
use openvla::config::{ActionStats, VitDims};
use serde::{Deserialize, Serialize};

/// A pre-LN transformer's size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerDims {
    pub width: i64,
    pub depth: i64,
    pub heads: i64,
    pub mlp_dim: i64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HyperVlaConfig {
    /// Always "hypervla" (tells this folder from an OpenVLA one).
    pub model_type: String,
    /// Square input side of the shared ViT.
    pub image_size: i64,
    /// The shared image encoder (not generated): a DINOv2-shaped timm ViT stored under `vision.*`
    /// with timm's tensor names. Features come from its second-to-last block, as OpenVLA's.
    pub vision: VitDims,
    /// The instruction's token embeddings: a frozen table over the Llama tokenizer's vocabulary
    /// (`text_embed.weight`, OpenVLA's `embed_tokens` layout), the stand-in for the reference's
    /// frozen T5 encoder. Random for built-in configs, or copied from an OpenVLA checkpoint.
    pub text_vocab_size: i64,
    pub text_dim: i64,
    /// Instruction tokens kept (longer ones are cut, shorter ones padded and masked).
    pub max_text_tokens: i64,
    /// The hypernetwork's context encoder (runs once per episode).
    pub context: TransformerDims,
    /// The generated base policy's transformer (runs every step).
    pub base: TransformerDims,
    /// Action dimensions: the first `action_dim - 1` are continuous, the last is the gripper.
    pub action_dim: i64,
    /// Actions predicted from one frame (the reference uses 4; rollouts execute the first).
    pub action_chunk: i64,
    /// e = LayerNorm(h) / sqrt(d): generated weights then move at the scale of direct SGD.
    pub context_norm: bool,
    /// Heads start with zero weights and the base network's ordinary init as biases, so at step
    /// 0 every context generates the same ordinary policy. Off: hyperfan-style random heads.
    pub bias_hyper_init: bool,
    /// Initial log σ of the RL Gaussian over the normalised continuous actions.
    pub init_log_std: f64,
    /// q01/q99 normalisation of the actions (set by SFT from the demos).
    #[serde(default)]
    pub action_stats: Option<ActionStats>,
}

pub const BUILTIN_NAMES: &[&str] = &["hypervla-tiny", "hypervla-small", "hypervla-paper"];

impl HyperVlaConfig {
    pub fn builtin(name: &str) -> Result<Self> {
        Ok(match name {
            // The tiny OpenVLA's DINOv2 tower (64 px, patch 8, width 64, 3 blocks, 4 registers).
            "hypervla-tiny" => Self {
                image_size: 64,
                vision: dino(64, 3, 4, 256, 8, 4),
                text_dim: 128,
                context: TransformerDims { width: 128, depth: 2, heads: 4, mlp_dim: 256 },
                base: TransformerDims { width: 64, depth: 2, heads: 4, mlp_dim: 128 },
                action_chunk: 1,
                ..Self::paper()
            },
            // The `small` OpenVLA's DINOv2 tower (112 px, patch 14, width 192, 6 blocks), for
            // `vla-rl bench actor`'s larger config.
            "hypervla-small" => Self {
                image_size: 112,
                vision: dino(192, 6, 6, 768, 14, 4),
                text_dim: 512,
                context: TransformerDims { width: 128, depth: 4, heads: 4, mlp_dim: 512 },
                base: TransformerDims { width: 64, depth: 4, heads: 4, mlp_dim: 128 },
                action_chunk: 1,
                ..Self::paper()
            },
            "hypervla-paper" => Self::paper(),
            _ => anyhow::bail!("unknown HyperVLA config `{name}` (known: {})", BUILTIN_NAMES.join(", ")),
        })
    }

    /// The released design: DINOv2 ViT-B/14 at 224, context encoder 6 x 128, base 4 x 64,
    /// chunks of 4 (201,500 generated parameters). T5-base's 768-wide embeddings become the
    /// text table's width.
    fn paper() -> Self {
        Self {
            model_type: "hypervla".into(),
            image_size: 224,
            vision: dino(768, 12, 12, 3072, 14, 0),
            text_vocab_size: 32064,
            text_dim: 768,
            max_text_tokens: 32,
            context: TransformerDims { width: 128, depth: 6, heads: 4, mlp_dim: 512 },
            base: TransformerDims { width: 64, depth: 4, heads: 4, mlp_dim: 128 },
            action_dim: 7,
            action_chunk: 4,
            context_norm: true,
            bias_hyper_init: true,
            init_log_std: -1.2,
            action_stats: None,
        }
    }

    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let config: Self =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        config.validate().with_context(|| format!("in {}", path.display()))?;
        Ok(config)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(self.model_type == "hypervla", "model_type is {:?}, expected \"hypervla\"", self.model_type);
        ensure!(
            self.image_size % self.vision.patch_size == 0,
            "image_size {} is not a multiple of vision.patch_size {}",
            self.image_size,
            self.vision.patch_size
        );
        for (name, d) in [("context", &self.context), ("base", &self.base)] {
            ensure!(
                d.width % d.heads == 0 && d.depth > 0,
                "{name}: width {} must divide into {} heads, depth ≥ 1",
                d.width,
                d.heads
            );
        }
        ensure!(self.action_dim >= 2 && self.action_chunk >= 1, "action_dim ≥ 2 and action_chunk ≥ 1");
        Ok(())
    }

    pub fn num_patches(&self) -> i64 {
        (self.image_size / self.vision.patch_size).pow(2)
    }

    /// Outputs of the action head: continuous means then gripper logits, for each chunk step.
    pub fn head_outputs(&self) -> i64 {
        self.action_dim * self.action_chunk
    }
}

fn dino(width: i64, depth: i64, heads: i64, mlp_dim: i64, patch_size: i64, num_registers: i64) -> VitDims {
    VitDims {
        width,
        depth,
        heads,
        mlp_dim,
        patch_size,
        num_registers,
        class_token: true,
        layer_scale: true,
        attn_pool: false,
    }
}
