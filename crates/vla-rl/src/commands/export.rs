//! `vla-rl export`: one policy of a run folder as a self-contained model folder (docs/EXPORT.md).
//! - `hf`: OpenVLA's Hugging Face layout with the RL LoRA adapters merged (config, weights in
//!   bf16 shards + index, dataset statistics, tokenizer), loadable by `openvla::load`, `predict`
//!   and `serve`; HyperVLA: its own checkpoint folder (docs/HYPERVLA.md).
//! - `peft`: the RL LoRA adapters alone, keyed for a transformers `LlamaForCausalLM` built from
//!   the policy's base (the run's SFT policy).

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use clap::{Args, ValueEnum};
use tch::Kind;
use trainer::config::{ActorKind, TrainConfig};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ExportFormat {
    /// A merged HF model folder (OpenVLA) or the actor's own folder (HyperVLA).
    Hf,
    /// A PEFT LoRA adapter folder for the Llama of the run's SFT policy.
    Peft,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ExportDtype {
    Bf16,
    F32,
}

#[derive(Args)]
pub struct ExportArgs {
    /// The run folder (its config.toml says how the policy was built).
    #[arg(long)]
    pub run: PathBuf,
    /// latest (the newest RL checkpoint, else SFT), sft, or an RL iteration number (12 =
    /// checkpoints/iter-000012).
    #[arg(long, default_value = "latest")]
    pub policy: String,
    /// Output folder (must not exist or be empty, unless --force: then it is replaced).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// Weight dtype of an OpenVLA `hf` export (the adapters of `peft` stay f32).
    #[arg(long, value_enum, default_value = "bf16")]
    pub dtype: ExportDtype,
    /// Largest weight shard of an OpenVLA `hf` export, in MB (10^6 bytes; transformers'
    /// default 5 GB). A model that fits is one `model.safetensors`.
    #[arg(long, default_value_t = 5000.0)]
    pub max_shard_mb: f64,
    #[arg(long)]
    pub force: bool,
}

/// The run's resolved configuration, as the main job wrote it.
pub fn run_config(run: &Path) -> Result<TrainConfig> {
    ensure!(run.is_dir(), "run folder {}: no such folder", run.display());
    let path = run.join("config.toml");
    ensure!(
        path.is_file(),
        "{} is not a run folder: no config.toml (the main job writes it when it starts)",
        run.display()
    );
    TrainConfig::load(Some(&path), &[])
        .with_context(|| format!("reading the run's configuration {}", path.display()))
}

fn check_out(out: &Path, force: bool) -> Result<()> {
    if out.exists() && !force {
        let non_empty =
            std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))?.next().is_some();
        ensure!(!non_empty, "{} exists and is not empty (use --force to replace it)", out.display());
    }
    Ok(())
}

pub fn export(args: ExportArgs) -> Result<()> {
    let config = run_config(&args.run)?;
    check_out(&args.out, args.force)?;
    ensure!(
        args.max_shard_mb.is_finite() && args.max_shard_mb > 0.0,
        "--max-shard-mb {}: expected a positive size",
        args.max_shard_mb
    );
    // Exports run on the CPU: the weights are copied out once, whatever device trained them.
    let (mut policy, label) =
        trainer::run::load_policy(&config, &args.run, &args.policy, &[], tch::Device::Cpu)
            .with_context(|| format!("loading policy `{}` of {}", args.policy, args.run.display()))?;
    let out = &args.out;
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    match (config.model.actor, args.format) {
        (ActorKind::Openvla, ExportFormat::Hf) => {
            let p = policy.as_openvla_mut().context("the OpenVLA actor")?;
            let opts = openvla::SaveOptions {
                kind: Some(match args.dtype {
                    ExportDtype::Bf16 => Kind::BFloat16,
                    ExportDtype::F32 => Kind::Float,
                }),
                max_shard_bytes: Some((args.max_shard_mb * 1e6) as usize),
            };
            // Tokenizer files the SFT folder lacks come from the folder the run started from.
            let init = Path::new(&config.model.init);
            let more: Vec<&Path> = if init.is_dir() { vec![init] } else { vec![] };
            trainer::run::atomic::folder(out, |tmp| p.export_merged(tmp, opts, &more))?;
        }
        (ActorKind::Openvla, ExportFormat::Peft) => {
            let base = args.run.join("sft");
            let base = std::fs::canonicalize(&base).unwrap_or(base);
            let p = policy.as_openvla_mut().context("the OpenVLA actor")?;
            ensure!(
                p.has_lora(),
                "policy `{}` ({label}) of {} has no LoRA adapters to export as PEFT (an SFT policy, or \
                 RL with ppo.lora_rank = 0, which trains the weights themselves): use --format hf",
                args.policy,
                args.run.display()
            );
            trainer::run::atomic::folder(out, |tmp| p.export_peft(tmp, &base.to_string_lossy()))?;
        }
        (ActorKind::Hypervla, ExportFormat::Hf) => {
            trainer::run::atomic::folder(out, |tmp| policy.save(tmp))?;
        }
        (ActorKind::Hypervla, ExportFormat::Peft) => bail!(
            "{}: a HyperVLA policy has no LoRA adapters; export it with --format hf (its own folder, \
             docs/HYPERVLA.md)",
            args.run.display()
        ),
    }
    let files: Vec<String> = {
        let mut v: Vec<String> = std::fs::read_dir(out)?
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    println!(
        "exported {label} ({} actor, {}) of {} to {}: {}",
        config.model.actor.name(),
        match args.format {
            ExportFormat::Hf => "hf",
            ExportFormat::Peft => "peft",
        },
        args.run.display(),
        out.display(),
        files.join(", ")
    );
    Ok(())
}
