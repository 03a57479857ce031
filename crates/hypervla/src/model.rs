//! HyperVLA: the shared ViT (`vision.*`, timm names), the hypernetwork (`hypernet.*`) and the
//! RL policy's log σ (`log_std`); checkpoint folders (config.json, model.safetensors,
//! tokenizer.json) and the instruction tokenizer.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Context, Result};
use openvla::layers::WeightInit;
use openvla::vision::VisionTransformer;
use openvla::PromptTokenizer;
use tch::{nn, Device, Kind, Tensor};

use crate::base::{self, BaseOutput, TensorSpec};
use crate::config::HyperVlaConfig;
use crate::hypernet::HyperNetwork;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const TOKENIZER_FILE: &str = "tokenizer.json";

pub struct HyperVla {
    pub config: HyperVlaConfig,
    pub specs: Vec<TensorSpec>,
    pub vision: VisionTransformer,
    pub hypernet: HyperNetwork,
    /// log σ of the RL Gaussian over the normalised continuous action dimensions.
    pub log_std: Tensor,
}

/// Instruction tokens, right-padded: ids [B, T] and `mask` [B, T] (true on real tokens).
pub struct TextBatch {
    pub ids: Tensor,
    pub mask: Tensor,
}

impl HyperVla {
    pub fn new(root: &nn::Path, config: &HyperVlaConfig, init: WeightInit) -> Result<Self> {
        config.validate()?;
        let specs = base::specs(config);
        let vision = VisionTransformer::new(root / "vision", &config.vision, config.num_patches(), init);
        let hypernet = HyperNetwork::new(&(root / "hypernet"), config, &specs, init);
        let log_std = root.var(
            "log_std",
            &[config.action_dim - 1],
            nn::Init::Const(if init == WeightInit::Random { config.init_log_std } else { 0.0 }),
        );
        Ok(Self { config: config.clone(), specs, vision, hypernet, log_std })
    }

    pub fn device(&self) -> Device {
        self.log_std.device()
    }

    /// Shared-ViT variables (frozen in RL, so patch features can be cached).
    pub fn is_vision_variable(name: &str) -> bool {
        name.starts_with("vision.")
    }

    /// uint8 [B, H, W, 3] -> pixel values [B, 3, S, S] (DINOv2 normalisation, resized).
    pub fn pixel_values(&self, images: &Tensor) -> Result<Tensor> {
        openvla::preprocess_images(&images.to_device(self.device()), self.config.image_size, false)
    }

    /// Pixel values -> (class token [B, W], patch features [B, P, W]) from the ViT's
    /// second-to-last block. The first frame's class token is the hypernetwork's image input.
    pub fn encode_frames(&self, pixels: &Tensor) -> Result<(Tensor, Tensor)> {
        let tokens = self.vision.forward_tokens(pixels)?;
        let prefix = self.config.vision.num_prefix_tokens();
        let patches = tokens.narrow(1, prefix, self.config.num_patches());
        let class = if self.config.vision.class_token {
            tokens.select(1, 0)
        } else {
            patches.mean_dim(1, false, Kind::Float)
        };
        Ok((class, patches))
    }

    /// The context e [B, context width].
    pub fn context(&self, text: &TextBatch, image_token: &Tensor) -> Tensor {
        self.hypernet.context(&text.ids, &text.mask, image_token)
    }

    /// The base policy's tensors for each context, one [B, ...] tensor per `specs` entry.
    pub fn generate(&self, context: &Tensor) -> Vec<Tensor> {
        self.hypernet.generate(context, &self.specs)
    }

    /// One step of the generated policies: sample b runs with `weights[k][b]`.
    pub fn step(&self, weights: &[Tensor], patches: &Tensor) -> BaseOutput {
        base::forward(&self.config, weights, patches)
    }

    /// Parameters of one generated base policy (201,500 at the released design's size).
    pub fn generated_parameters(&self) -> i64 {
        self.specs.iter().map(TensorSpec::numel).sum()
    }
}

/// Instruction -> token ids (no prompt template: the hypernetwork reads the instruction alone),
/// cached per instruction string.
pub struct TextTokenizer {
    inner: PromptTokenizer,
    max_tokens: i64,
    cache: HashMap<String, Vec<i64>>,
}

impl TextTokenizer {
    pub fn new(inner: PromptTokenizer, max_tokens: i64) -> Self {
        Self { inner, max_tokens, cache: HashMap::new() }
    }

    pub fn encode(&mut self, instruction: &str) -> Result<&[i64]> {
        if !self.cache.contains_key(instruction) {
            let enc = self
                .inner
                .tokenizer
                .encode(instruction, false)
                .map_err(|e| anyhow!("tokenizing {instruction:?}: {e}"))?;
            let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i64::from(i)).collect();
            ids.truncate(self.max_tokens as usize);
            ensure!(!ids.is_empty(), "instruction {instruction:?} has no tokens");
            self.cache.insert(instruction.to_string(), ids);
        }
        Ok(&self.cache[instruction])
    }

    pub fn batch<S: AsRef<str>>(&mut self, instructions: &[S], device: Device) -> Result<TextBatch> {
        let rows = instructions
            .iter()
            .map(|s| self.encode(s.as_ref()).map(<[i64]>::to_vec))
            .collect::<Result<Vec<_>>>()?;
        let t = rows.iter().map(Vec::len).max().unwrap_or(1);
        let (mut ids, mut mask) = (Vec::with_capacity(rows.len() * t), Vec::with_capacity(rows.len() * t));
        for r in &rows {
            for k in 0..t {
                ids.push(r.get(k).copied().unwrap_or(self.inner.pad_id));
                mask.push(k < r.len());
            }
        }
        let b = rows.len() as i64;
        Ok(TextBatch {
            ids: Tensor::from_slice(&ids).view([b, t as i64]).to_device(device),
            mask: Tensor::from_slice(&mask).view([b, t as i64]).to_device(device),
        })
    }
}

/// A loaded checkpoint folder.
pub struct Checkpoint {
    pub vs: nn::VarStore,
    pub model: HyperVla,
    pub tokenizer: TextTokenizer,
    pub dir: PathBuf,
}

impl Checkpoint {
    /// Builds the model in a fresh VarStore (random or zero-filled weights) with the local
    /// Llama-style tokenizer.
    pub fn build(config: &HyperVlaConfig, device: Device, init: WeightInit) -> Result<Self> {
        let vs = nn::VarStore::new(device);
        let model = HyperVla::new(&vs.root(), config, init)?;
        // The text table stays as made (frozen, as the reference's T5 encoder).
        let mut table = model.hypernet.text_embed.shallow_clone();
        let _ = table.requires_grad_(false);
        let inner = PromptTokenizer::from_json_str(&openvla::preprocess::build_tokenizer_json())?;
        let tokenizer = TextTokenizer::new(inner, config.max_text_tokens);
        Ok(Self { vs, model, tokenizer, dir: PathBuf::new() })
    }

    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let config = HyperVlaConfig::from_file(&dir.join(CONFIG_FILE))?;
        let mut ckpt = Self::build(&config, device, WeightInit::Zeros)?;
        openvla::checkpoint::load_weights(&ckpt.vs, &[dir.join(WEIGHTS_FILE)])
            .with_context(|| format!("loading {}", dir.join(WEIGHTS_FILE).display()))?;
        let tok = dir.join(TOKENIZER_FILE);
        if tok.is_file() {
            ckpt.tokenizer = TextTokenizer::new(PromptTokenizer::from_file(&tok)?, config.max_text_tokens);
        }
        ckpt.dir = dir.to_path_buf();
        Ok(ckpt)
    }

    /// Writes config.json, model.safetensors (every variable, f32) and tokenizer.json.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut tensors: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        openvla::checkpoint::write_safetensors(&dir.join(WEIGHTS_FILE), &tensors)?;
        std::fs::write(dir.join(CONFIG_FILE), serde_json::to_string_pretty(&self.model.config)?)?;
        std::fs::write(dir.join(TOKENIZER_FILE), openvla::preprocess::build_tokenizer_json())?;
        Ok(())
    }

    /// Copies timm-layout ViT weights (e.g. a DINOv2 `state_dict` saved as safetensors, or the
    /// `vision_backbone.featurizer.*` tensors of an OpenVLA checkpoint with `prefix` given) into
    /// the shared ViT. Every `vision.*` variable must be found, with its shape.
    pub fn load_vision(&self, file: &Path, prefix: &str) -> Result<()> {
        let targets: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .filter_map(|(n, t)| n.strip_prefix("vision.").map(|rest| (format!("{prefix}{rest}"), t)))
            .collect();
        load_named(file, &targets)
    }
}

/// Copies the tensors named in `targets` from a safetensors file (others in the file are
/// ignored); every name must be there with the variable's shape.
fn load_named(file: &Path, targets: &[(String, Tensor)]) -> Result<()> {
    let data = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
    let st = safetensors::SafeTensors::deserialize(&data)
        .map_err(|e| anyhow!("{}: not a safetensors file ({e})", file.display()))?;
    let mut missing = Vec::new();
    for (key, var) in targets {
        let Ok(view) = st.tensor(key) else {
            missing.push(key.clone());
            continue;
        };
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        ensure!(
            shape == var.size(),
            "{}: {key} is {shape:?}, the model's is {:?}",
            file.display(),
            var.size()
        );
        ensure!(
            view.dtype() == safetensors::Dtype::F32,
            "{}: {key} is {:?}, expected F32",
            file.display(),
            view.dtype()
        );
        let src = Tensor::f_from_data_size(view.data(), &shape, Kind::Float)?;
        let mut dst = var.shallow_clone();
        tch::no_grad(|| dst.f_copy_(&src))?;
    }
    ensure!(missing.is_empty(), "{}: missing ViT tensors {missing:?}", file.display());
    Ok(())
}
