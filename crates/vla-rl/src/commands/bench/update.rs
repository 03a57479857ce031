//! `vla-rl bench update`: the PPO update's scoring pass per minibatch, from images with trainable
//! vision and from cached patch embeddings with frozen vision.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use openvla::{LoadOptions, SampleOptions};
use tch::{Device, Kind, Tensor};

use super::decode::INSTRUCTIONS;
use super::{sync, time_median, write_json, BenchCaseArgs};
use crate::commands::model_configs::resolve_config;

/// Samples/s of the update's scoring pass both ways. The full path runs both vision towers and
/// the projector forward and backward; the cached path starts from the patch embeddings the
/// rollout kept (as the trainer does with `ppo.train_vision = false`), so only the LLM runs.
pub fn run(args: BenchCaseArgs) -> Result<()> {
    if let Some(n) = args.threads {
        tch::set_num_threads(n);
    }
    let device = args.device.resolve()?;
    let kind = args.dtype.kind();
    let mut rows = Vec::new();
    let mut report = String::from(
        "| config | batch | from images, vision trained (samples/s) | from cached patches, vision frozen (samples/s) | speed-up |\n|---|---|---|---|---|\n"
    );
    for name in &args.configs {
        let (_, config) = resolve_config(Path::new(name))?;
        let tmp = tempfile::tempdir().context("creating a temporary folder")?;
        let dir = tmp.path().join("checkpoint");
        openvla::checkpoint::init_random_with_seed(&config, &dir, args.seed)?;
        let ck = openvla::load(&dir, LoadOptions { device, kind })?;
        let tok = ck.tokenizer.as_ref().context("bench checkpoint has no tokenizer")?;
        let m = &ck.model;
        let (size, fused) = (m.dims.image_size, m.config.use_fused_vision_backbone);
        let (start, bins) = m.action_token_range();
        let opts = SampleOptions::default();
        for &b in &args.batches {
            tch::manual_seed(args.seed + b);
            let images = Tensor::randint(256, [b, size, size, 3], (Kind::Uint8, Device::Cpu));
            let pixels = openvla::preprocess_images(&images, size, fused)?;
            let instr: Vec<&str> = (0..b as usize).map(|i| INSTRUCTIONS[i % INSTRUCTIONS.len()]).collect();
            let prompts = tok.encode_batch(&instr, device)?;
            let tokens = Tensor::randint_low(start, start + bins, [b, 7], (Kind::Int64, Device::Cpu))
                .to_device(device);
            let step = |out: openvla::ActionOutput| -> Result<()> {
                out.log_probs.sum(Kind::Float).backward();
                for (_, v) in ck.vs.variables() {
                    if v.grad().defined() {
                        let _ = v.grad().zero_();
                    }
                }
                sync(device);
                Ok(())
            };
            // As the trainer: everything trains except the input embeddings.
            for (n, mut v) in ck.vs.variables() {
                let _ = v.requires_grad_(!n.contains("embed_tokens"));
            }
            eprintln!("bench update: {name} B={b}, from images");
            let full = time_median(args.reps, || step(m.score(&pixels, &prompts, &tokens, &opts)?))?;
            for (n, mut v) in ck.vs.variables() {
                if openvla::OpenVla::is_vision_variable(&n) {
                    let _ = v.requires_grad_(false);
                }
            }
            let patches = tch::no_grad(|| m.patch_embeddings(&pixels))?;
            eprintln!("bench update: {name} B={b}, from cached patches");
            let cached =
                time_median(args.reps, || step(m.score_from_patches(&patches, &prompts, &tokens, &opts)?))?;
            let _ = writeln!(
                report,
                "| {name} | {b} | {:.0} | {:.0} | {:.2}x |",
                b as f64 / full,
                b as f64 / cached,
                full / cached
            );
            rows.push(serde_json::json!({
                "config": name,
                "batch": b,
                "from_images_samples_per_s": b as f64 / full,
                "from_patches_samples_per_s": b as f64 / cached,
            }));
        }
    }
    let _ = writeln!(
        report,
        "\n(threads: {}; median of {} runs after a warm-up)",
        tch::get_num_threads(),
        args.reps
    );
    print!("{report}");
    if let Some(out) = &args.out {
        std::fs::write(out, &report).with_context(|| format!("writing {}", out.display()))?;
    }
    if let Some(path) = &args.json {
        let v = serde_json::json!({
            "device": String::from(args.device),
            "dtype": args.dtype.name(),
            "reps": args.reps,
            "cases": rows,
        });
        write_json(path, &v)?;
    }
    Ok(())
}
