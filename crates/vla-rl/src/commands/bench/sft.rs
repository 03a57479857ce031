//! `vla-rl bench sft`: seconds per behaviour-cloning step of the OpenVLA actor, through the
//! trainer's own loop (`actors::openvla::sft::train`, `configs/default.toml`'s `[sft]`), with the
//! vision trained (the default) and frozen (`sft.vision = "frozen"`: the frames encoded once,
//! timed apart), and the optimiser's share of it: AdamW's clip + step on the same gradients,
//! row-sparse (the trainer's) against a dense sweep over every row.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use tch::{Device, Kind, Tensor};
use trainer::actors::openvla::{sft, Policy};
use trainer::config::{SftConfig, SftVision, TrainConfig};
use trainer::demos::DemoSet;
use trainer::optim::AdamW;
use trainer::run::sft_checkpoint::SftCheckpoints;

use super::decode::INSTRUCTIONS;
use super::{cpu_line, median, time_median, write_json};

#[derive(Args)]
pub struct SftBenchArgs {
    /// The initial actor, as `model.init`: a built-in config name or a checkpoint folder.
    #[arg(long, default_value = "tiny")]
    pub init: String,
    /// Samples per step (default: `sft.batch_size` of configs/default.toml).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Timed SFT steps (after 3 warm-up steps).
    #[arg(long, default_value_t = 30)]
    pub steps: usize,
    /// Timed optimiser steps per variant (median; after one warm-up).
    #[arg(long, default_value_t = 10)]
    pub reps: usize,
    /// Intra-op threads (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the results as one JSON object here.
    #[arg(long, value_name = "FILE.json")]
    pub json: Option<std::path::PathBuf>,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<std::path::PathBuf>,
}

/// Random frames in the tiny model's image size, with each of `INSTRUCTIONS` in turn and
/// actions spread over [-1, 1] (the loop's cost does not depend on what the pixels show).
fn synthetic_demos(frames: usize, image_size: i64, seed: u64) -> DemoSet {
    tch::manual_seed(seed as i64);
    let n = frames as i64;
    let instructions: Vec<String> = INSTRUCTIONS.iter().map(|s| s.to_string()).collect();
    DemoSet {
        images: Tensor::randint(256, [n, image_size, image_size, 3], (Kind::Uint8, Device::Cpu)),
        actions: Tensor::rand([n, 7], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        instruction_ids: (0..frames).map(|i| i % instructions.len()).collect(),
        instructions,
        episodes: 1,
        episode_rows: vec![(0, frames); frames],
        scene: Err("synthetic frames".into()),
    }
}

pub fn run(args: SftBenchArgs) -> Result<()> {
    if let Some(n) = args.threads {
        tch::set_num_threads(n);
    }
    let defaults = TrainConfig::load(None, &[])?;
    let mut config = defaults.sft.clone();
    config.batch_size = args.batch.unwrap_or(config.batch_size);
    let tmp = tempfile::tempdir().context("creating a temporary folder")?;
    let create =
        || Policy::create(&args.init, tmp.path(), defaults.model.value_mlp_dim, Device::Cpu, args.seed);
    let mut policy = create()?;
    let image_size = policy.checkpoint.model.dims.image_size;
    let demos = synthetic_demos(512.max(config.batch_size), image_size, args.seed);
    config.steps = args.steps + 3;

    // The trainer's loop: 3 warm-up steps, then `steps` timed ones (median seconds per step).
    let steps = |policy: &mut Policy, config: &SftConfig| -> Result<f64> {
        let mut stamps: Vec<Instant> = Vec::new();
        let mut log = |_step: usize, _scalars: &[(&str, f64)]| -> Result<()> {
            stamps.push(Instant::now());
            Ok(())
        };
        eprintln!(
            "bench sft: {} steps of batch {} ({}, vision {:?})",
            config.steps, config.batch_size, args.init, config.vision
        );
        sft::train(
            policy,
            &demos,
            config,
            args.seed,
            &mut log,
            &SftCheckpoints::none(),
            &dist::ProcessGroup::single(),
        )?;
        Ok(median(stamps.windows(2).skip(2).map(|w| (w[1] - w[0]).as_secs_f64()).collect()))
    };
    let step_median = steps(&mut policy, &config)?;
    let mut frozen = create()?;
    let frozen_median = steps(&mut frozen, &SftConfig { vision: SftVision::Frozen, ..config.clone() })?;
    // What frozen vision pays once, before its first step: every demo frame through the towers.
    let encode = time_median(3, || sft::encode_frames(&frozen, &demos.images).map(|_| ()))?;

    // The optimiser alone, on one step's gradients: dense sweep vs the trainer's row-sparse one.
    let tokens = demos.action_tokens(&demos.action_stats(), &policy.action_tokenizer)?;
    let idx = Tensor::arange(config.batch_size as i64, (Kind::Int64, Device::Cpu));
    let instructions: Vec<&str> =
        (0..config.batch_size).map(|i| demos.instructions[demos.instruction_ids[i]].as_str()).collect();
    for v in policy.checkpoint.vs.trainable_variables() {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    let acted = policy.score(
        &demos.images.index_select(0, &idx),
        &instructions,
        &tokens.index_select(0, &idx),
        1.0,
    )?;
    (-acted.out.log_probs.mean(Kind::Float)).backward();
    let vs = &policy.checkpoint.vs;
    let grads: Vec<(Tensor, Tensor)> = vs
        .trainable_variables()
        .into_iter()
        .filter(|v| v.grad().defined())
        .map(|v| (v.grad(), v.grad().copy()))
        .collect();
    let optimiser = |rows_from: i64| -> Result<f64> {
        // A tiny rate: the weights hardly move, so both variants see the same model.
        let mut opt = AdamW::new(vs, 1e-9, 0.0).row_sparse_from(rows_from);
        time_median(args.reps, || {
            // Every run starts from the same gradients (clipping scales them in place).
            for (g, saved) in &grads {
                tch::no_grad(|| g.shallow_clone().copy_(saved));
            }
            opt.clip_grad_norm(1.0);
            opt.step();
            Ok(())
        })
    };
    eprintln!("bench sft: optimiser, dense and row-sparse");
    let dense = optimiser(i64::MAX)?;
    let sparse = optimiser(trainer::optim::ROW_SPARSE_MIN_ROWS)?;
    let trained: i64 =
        vs.trainable_variables().iter().filter(|v| v.requires_grad()).map(|v| v.numel() as i64).sum();

    let mut report = String::new();
    let _ = writeln!(report, "CPU: {}; threads: {}", cpu_line(), tch::get_num_threads());
    let _ = writeln!(
        report,
        "\n| actor | vision (`sft.vision`) | batch | SFT step (s, median of {}) | samples/s |",
        args.steps
    );
    let _ = writeln!(report, "|---|---|---|---|---|");
    for (vision, s) in [("train", step_median), ("frozen", frozen_median)] {
        let _ = writeln!(
            report,
            "| {} | {vision} | {} | {s:.3} | {:.0} |",
            args.init,
            config.batch_size,
            config.batch_size as f64 / s
        );
    }
    let frames = demos.len();
    let _ = writeln!(
        report,
        "\nFrozen vision first encodes every demo frame once: {frames} frames in {encode:.2} s ({:.0} frames/s).",
        frames as f64 / encode
    );
    let _ = writeln!(report, "\n| AdamW clip + step over {trained} trained weights | ms |\n|---|---|");
    let _ = writeln!(report, "| dense (every row) | {:.1} |", dense * 1e3);
    let _ = writeln!(
        report,
        "| row-sparse (the trainer's: touched rows of tall variables) | {:.1} |",
        sparse * 1e3
    );
    print!("{report}");
    if let Some(out) = &args.out {
        std::fs::write(out, &report).with_context(|| format!("writing {}", out.display()))?;
    }
    if let Some(path) = &args.json {
        write_json(
            path,
            &serde_json::json!({
                "cpu": cpu_line(),
                "threads": tch::get_num_threads(),
                "init": args.init,
                "batch": config.batch_size,
                "sft_step_s": step_median,
                "sft_step_frozen_vision_s": frozen_median,
                "encode_frames_per_s": demos.len() as f64 / encode,
                "optimizer_dense_s": dense,
                "optimizer_row_sparse_s": sparse,
                "trained_weights": trained,
            }),
        )?;
    }
    Ok(())
}
