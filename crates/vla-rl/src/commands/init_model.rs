//! `vla-rl init-model`: a randomly initialised OpenVLA checkpoint in the Hugging Face layout.

use std::path::PathBuf;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use tch::Kind;

use super::model_configs::resolve_config;

#[derive(Args)]
pub struct InitModelArgs {
    /// A built-in config (openvla-7b, tiny, tiny-224, small), a config.json, or a checkpoint folder.
    // Same id and type as the global `--config`, so clap lets this one shadow it here.
    #[arg(long, value_name = "NAME|FILE")]
    pub config: PathBuf,
    /// Output folder (must not exist or be empty, unless --force).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Stored dtype: f32 or bf16.
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// Write into a non-empty folder (files of the same name are replaced).
    #[arg(long)]
    pub force: bool,
}

pub fn init_model(args: InitModelArgs) -> Result<()> {
    let (name, config) = resolve_config(&args.config)?;
    let kind = match args.dtype.as_str() {
        "f32" => Kind::Float,
        "bf16" => Kind::BFloat16,
        d => bail!("--dtype {d}: expected f32 or bf16"),
    };
    if args.out.exists() && !args.force {
        let non_empty = std::fs::read_dir(&args.out)
            .with_context(|| format!("reading {}", args.out.display()))?
            .next()
            .is_some();
        ensure!(!non_empty, "{} exists and is not empty (use --force to write into it)", args.out.display());
    }
    let n = config.num_parameters()?;
    let bytes = n as f64 * kind.elt_size_in_bytes() as f64;
    // Printed before the (possibly long, ~30 GB for openvla-7b f32) write starts.
    eprintln!(
        "init-model: config {name}, {n} parameters, {} ({}), writing {} ...",
        human_bytes(bytes),
        args.dtype,
        args.out.display()
    );
    openvla::init_random_with(&config, &args.out, args.seed, kind)
        .with_context(|| format!("writing a random {name} checkpoint to {}", args.out.display()))?;
    let keys: Vec<&String> = config.norm_stats.iter().flat_map(|s| s.keys()).collect();
    println!(
        "wrote {}: config {name}, {n} parameters ({}), tokenizer.json, seed {}, norm_stats {keys:?}",
        args.out.display(),
        human_bytes(bytes),
        args.seed
    );
    Ok(())
}

fn human_bytes(b: f64) -> String {
    if b >= 1e9 {
        format!("{:.1} GB", b / 1e9)
    } else {
        format!("{:.1} MB", b / 1e6)
    }
}
