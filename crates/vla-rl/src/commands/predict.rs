//! `vla-rl predict`: one action from an image and an instruction, as upstream `predict_action`.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use openvla::checkpoint::CONFIG_FILE;
use openvla::{ActionTokenizer, LoadOptions, PromptBatch, SampleOptions};
use serde_json::json;
use tch::{Device, Kind, Tensor};
use trainer::config::DeviceChoice;

#[derive(Args)]
pub struct PredictArgs {
    /// Checkpoint folder (config.json, weights, tokenizer.json).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// RGB image, PNG or JPEG (resized to the model's input size).
    #[arg(long)]
    pub image: PathBuf,
    #[arg(long)]
    pub instruction: String,
    /// norm_stats dataset to un-normalise with (required when the checkpoint has several).
    #[arg(long)]
    pub unnorm_key: Option<String>,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Compute dtype: f32, bf16 or f16.
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// Greedy over the 256 action tokens only (the RL actor's head) instead of upstream's full
    /// vocabulary, where an untrained model mostly picks text tokens (decoded as the edge bins).
    #[arg(long)]
    pub actions_only: bool,
    /// Also write the f32 logits [7, vocab] (full vocabulary) of the decoded positions and the
    /// tokens [7] here.
    #[arg(long, value_name = "FILE.safetensors")]
    pub dump_logits: Option<PathBuf>,
}

/// `--device`: cpu, cuda or cuda:N, refused when this machine lacks it.
pub(crate) fn parse_device(s: &str) -> Result<Device> {
    DeviceChoice::try_from(s.to_string()).map_err(|e| anyhow::anyhow!("--device {s}: {e}"))?.resolve()
}

pub(crate) fn parse_kind(s: &str) -> Result<Kind> {
    Ok(match s {
        "f32" => Kind::Float,
        "bf16" => Kind::BFloat16,
        "f16" => Kind::Half,
        _ => bail!("--dtype {s}: expected f32, bf16 or f16"),
    })
}

/// An RGB image file -> uint8 [1, H, W, 3].
fn read_image(path: &Path) -> Result<Tensor> {
    ensure!(path.is_file(), "image {}: no such file", path.display());
    let img = image::ImageReader::open(path)
        .with_context(|| format!("opening image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("reading image {}", path.display()))?
        .decode()
        .with_context(|| format!("decoding image {} (PNG or JPEG expected)", path.display()))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    Ok(Tensor::from_slice(img.as_raw()).view([1, h as i64, w as i64, 3]))
}

pub fn predict(args: PredictArgs) -> Result<()> {
    let dir = &args.checkpoint;
    ensure!(dir.is_dir(), "checkpoint {}: no such folder", dir.display());
    ensure!(
        dir.join(CONFIG_FILE).is_file(),
        "{} is not an OpenVLA checkpoint folder: no {CONFIG_FILE} (write one with `vla-rl init-model`)",
        dir.display()
    );
    let device = parse_device(&args.device)?;
    let kind = parse_kind(&args.dtype)?;
    let image = read_image(&args.image)?;
    let key = openvla::checkpoint::choose_unnorm_key(
        &openvla::checkpoint::read_norm_stats(dir)?,
        args.unnorm_key.as_deref(),
        dir,
        "--unnorm-key",
    )?;
    let ck = openvla::load(dir, LoadOptions { device, kind })
        .with_context(|| format!("loading checkpoint {}", dir.display()))?;
    let tokenizer =
        ck.tokenizer.as_ref().with_context(|| format!("{} has no tokenizer.json", dir.display()))?;
    let stats = &ck.norm_stats[&key].action;
    let m = &ck.model;
    let pixels = openvla::preprocess_images(&image, m.dims.image_size, m.config.use_fused_vision_backbone)
        .with_context(|| format!("preprocessing {}", args.image.display()))?;
    let prompts = tokenizer.encode_batch(&[args.instruction.as_str()], device)?;
    // Upstream predict_action: greedy generate of 7 tokens over the whole vocabulary.
    // (--actions-only: over the action tokens, as the RL actor.)
    let opts = SampleOptions { temperature: 0.0, restrict_to_actions: args.actions_only, action_dim: 7 };
    let out = m.sample(&pixels, &prompts, &opts)?;
    let tokens: Vec<i64> = Vec::try_from(out.tokens.flatten(0, 1).to_device(Device::Cpu))?;
    let (first, n_bins) = m.action_token_range();
    let text = tokens.iter().filter(|&&t| t < first || t >= first + n_bins).count();
    if text > 0 {
        eprintln!(
            "predict: {text} of {} tokens are not action tokens [{first}, {}): decoded as the edge bin \
             (as upstream); --actions-only restricts the choice",
            tokens.len(),
            first + n_bins
        );
    }
    let normalized = ActionTokenizer::new(first + n_bins, n_bins as usize).decode(&tokens);
    let action = openvla::unnormalize(&normalized, stats).with_context(|| format!("norm_stats `{key}`"))?;
    if let Some(path) = &args.dump_logits {
        let logits = decoded_logits(m, &pixels, &prompts, &out.tokens)?;
        let t = Tensor::from_slice(&tokens);
        Tensor::write_safetensors(&[("logits", &logits), ("tokens", &t)], path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let report = json!({
        "action": action,
        "normalized_action": normalized,
        "tokens": tokens,
        "unnorm_key": key,
        "instruction": args.instruction,
    });
    println!("{report}");
    Ok(())
}

/// f32 logits [action_dim, vocab] at the positions that predicted `tokens` [1, action_dim], by one
/// teacher-forced full forward (a check on the cached decoding as well).
fn decoded_logits(
    m: &openvla::OpenVla,
    pixels: &Tensor,
    prompts: &PromptBatch,
    tokens: &Tensor,
) -> Result<Tensor> {
    let a = tokens.size()[1];
    let ids = Tensor::cat(&[&prompts.input_ids, &tokens.narrow(1, 0, a - 1).to_device(m.device())], 1);
    let logits = tch::no_grad(|| m.forward(pixels, &ids, None))?;
    let n = logits.size()[1];
    Ok(logits.get(0).narrow(0, n - a, a).to_device(Device::Cpu).contiguous())
}
