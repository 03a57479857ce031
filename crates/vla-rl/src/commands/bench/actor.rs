//! `vla-rl bench actor`: the two actors side by side, per env step. OpenVLA: both vision
//! towers, the projector, the LLM prefill and 6 KV-cached decode steps over the 256 action rows
//! (the RL actor, `Policy::act`). HyperVLA: the shared ViT and the episode's generated policy
//! (`HyperPolicy::act` with the per-episode cache warm); generating the policy, once per
//! episode, is timed apart. Each pair shares its vision backbone: HyperVLA's ViT has the shape of
//! the OpenVLA's DINOv2 featurizer.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use hypervla::HyperVlaConfig;
use openvla::OpenVlaConfig;
use tch::{Device, Kind, Tensor};
use trainer::actors::hypervla::HyperPolicy;
use trainer::actors::openvla::Policy;
use trainer::actors::{Actor, Draws};

use super::{parse_device, sync, time_median, write_json};
use crate::commands::model_configs::{medium_config, resolve_config, small_config};
use trainer::config::DeviceChoice;

#[derive(Args)]
pub struct ActorBenchArgs {
    /// Pairs OPENVLA:HYPERVLA of built-in configs: `small` is the decode benchmark's, `medium`
    /// has its towers and an LLM in OpenVLA-7B's proportion to them (`model_configs::medium_config`).
    #[arg(
        long,
        default_value = "tiny:hypervla-tiny,small:hypervla-small,medium:hypervla-small",
        value_delimiter = ','
    )]
    pub pairs: Vec<String>,
    /// Envs stepped together (1: latency of one env).
    #[arg(long, default_value = "1,8", value_delimiter = ',')]
    pub batches: Vec<i64>,
    /// Intra-op threads (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Timed steps per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Where both actors run: cpu, cuda or cuda:N (as `model.device`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: DeviceChoice,
    /// Also write the results as one JSON object here.
    #[arg(long, value_name = "FILE.json")]
    pub json: Option<PathBuf>,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
}

const INSTRUCTION: &str = "pick up the blue can and lift it";

struct Row {
    pair: String,
    batch: i64,
    openvla_ms: f64,
    hypervla_ms: f64,
    generate_ms: f64,
}

/// Milliseconds of `f`, the median of `reps` runs after a warm-up.
fn median_ms(reps: usize, f: impl FnMut() -> Result<()>) -> Result<f64> {
    Ok(time_median(reps, f)? * 1e3)
}

fn openvla_config(name: &str) -> Result<OpenVlaConfig> {
    match name {
        "small" => Ok(small_config()),
        "medium" => Ok(medium_config()),
        _ => Ok(resolve_config(std::path::Path::new(name))?.1),
    }
}

/// Activated parameters per step of a HyperVLA: the ViT up to its feature block and one
/// generated policy (the hypernetwork runs once per episode).
fn hypervla_activated(c: &HyperVlaConfig) -> i64 {
    let vit = c.vision.num_parameters(c.num_patches()) - c.vision.unused_parameters();
    vit + hypervla::base::specs(c).iter().map(|s| s.numel()).sum::<i64>()
}

pub fn run(args: ActorBenchArgs) -> Result<()> {
    if let Some(n) = args.threads {
        tch::set_num_threads(n);
    }
    let device = args.device.resolve()?;
    let scratch = tempfile::tempdir()?;
    let mut rows = Vec::new();
    let mut params = Vec::new();
    for pair in &args.pairs {
        let (ov_name, hv_name) =
            pair.split_once(':').with_context(|| format!("--pairs {pair:?}: expected OPENVLA:HYPERVLA"))?;
        let ov_config = openvla_config(ov_name)?;
        let hv_config = HyperVlaConfig::builtin(hv_name)?;
        // An OpenVLA checkpoint folder is used as it is (a 7B one is written once, by
        // `vla-rl init-model`); a config gets random weights here.
        let given = std::path::Path::new(ov_name);
        let dir = if given.join(openvla::checkpoint::CONFIG_FILE).is_file() {
            given.to_path_buf()
        } else {
            let dir = scratch.path().join(ov_name);
            openvla::checkpoint::init_random_with_seed(&ov_config, &dir, 0)?;
            dir
        };
        let mut openvla = Policy::create(&dir.to_string_lossy(), scratch.path(), 128, device, 0)?;
        let mut hyper = HyperPolicy::create(hv_name, scratch.path(), 128, device, 0)?;
        let prompt = openvla.prompts(&[INSTRUCTION])?.input_ids.size()[1];
        params.push((
            pair.clone(),
            ov_config.activated_parameters(prompt)? as i64,
            hypervla_activated(&hv_config),
            hyper.model().generated_parameters(),
        ));
        for &b in &args.batches {
            let side = i64::from(ov_config.image_sizes[0].max(hv_config.image_size) as i32);
            tch::manual_seed(b);
            let images = Tensor::randint(256, [b, side, side, 3], (Kind::Uint8, Device::Cpu));
            let instr = vec![INSTRUCTION; b as usize];
            let (fresh, warm) = (vec![true; b as usize], vec![false; b as usize]);
            let envs: Vec<usize> = (0..b as usize).collect();
            let openvla_ms = median_ms(args.reps, || {
                Actor::act(&mut openvla, &images, &instr, &envs, &warm, 1.0, Draws::Global)?;
                sync(device);
                Ok(())
            })?;
            let hypervla_ms = median_ms(args.reps, || {
                hyper.act(&images, &instr, &envs, &warm, 1.0, Draws::Global)?;
                sync(device);
                Ok(())
            })?;
            let with_generation = median_ms(args.reps, || {
                hyper.act(&images, &instr, &envs, &fresh, 1.0, Draws::Global)?;
                sync(device);
                Ok(())
            })?;
            rows.push(Row {
                pair: pair.clone(),
                batch: b,
                openvla_ms,
                hypervla_ms,
                generate_ms: (with_generation - hypervla_ms).max(0.0),
            });
            println!(
                "{pair} batch {b}: OpenVLA {openvla_ms:.2} ms, HyperVLA {hypervla_ms:.2} ms per step ({:.1}x)",
                openvla_ms / hypervla_ms
            );
        }
    }
    let report = report(&rows, &params, args.device, args.threads, args.reps)?;
    println!("\n{report}");
    if let Some(out) = &args.out {
        std::fs::write(out, &report).with_context(|| format!("writing {}", out.display()))?;
        println!("written: {}", out.display());
    }
    if let Some(path) = &args.json {
        write_json(path, &actor_json(&rows, &params, args.device))?;
    }
    Ok(())
}

/// The rows and the measured pairs' parameters as one JSON object (`--json`).
fn actor_json(rows: &[Row], params: &[(String, i64, i64, i64)], device: DeviceChoice) -> serde_json::Value {
    let steps: Vec<serde_json::Value> = rows
        .iter()
        .map(|r| {
            serde_json::json!({
                "pair": r.pair,
                "batch": r.batch,
                "openvla_ms_per_step": r.openvla_ms,
                "hypervla_ms_per_step": r.hypervla_ms,
                "speedup": r.openvla_ms / r.hypervla_ms,
                "hypervla_generation_ms_per_episode": r.generate_ms,
            })
        })
        .collect();
    let activated: Vec<serde_json::Value> = params
        .iter()
        .map(|(pair, ov, hv, generated)| {
            serde_json::json!({
                "pair": pair,
                "openvla_activated": ov,
                "hypervla_activated": hv,
                "hypervla_generated": generated,
            })
        })
        .collect();
    serde_json::json!({
        "device": String::from(device),
        "threads": tch::get_num_threads(),
        "cases": steps,
        "activated_parameters": activated,
    })
}

fn millions(n: i64) -> String {
    if n >= 1_000_000_000 {
        format!("{:.2}B", n as f64 / 1e9)
    } else if n >= 1_000_000 {
        format!("{:.2}M", n as f64 / 1e6)
    } else {
        format!("{:.1}k", n as f64 / 1e3)
    }
}

fn report(
    rows: &[Row],
    params: &[(String, i64, i64, i64)],
    device: DeviceChoice,
    threads: Option<i32>,
    reps: usize,
) -> Result<String> {
    let mut s = String::new();
    let threads =
        threads.map_or_else(|| format!("libtorch default ({})", tch::get_num_threads()), |t| t.to_string());
    writeln!(
        s,
        "{}, random weights, intra-op threads: {threads}, median of {reps} steps after a warm-up.\n",
        super::setting(device, super::BenchDtype::F32)
    )?;
    writeln!(s, "| pair (OpenVLA : HyperVLA) | envs | OpenVLA ms/step | HyperVLA ms/step | speed-up | HyperVLA generation ms/episode |")?;
    writeln!(s, "|---|---:|---:|---:|---:|---:|")?;
    for r in rows {
        writeln!(
            s,
            "| {} | {} | {:.2} | {:.2} | **{:.1}x** | {:.2} |",
            r.pair,
            r.batch,
            r.openvla_ms,
            r.hypervla_ms,
            r.openvla_ms / r.hypervla_ms,
            r.generate_ms
        )?;
    }
    writeln!(s, "\nActivated parameters per step (analytic, `OpenVlaConfig::activated_parameters`):\n")?;
    writeln!(s, "| pair | OpenVLA | HyperVLA (ViT + generated policy) | generated | ratio |")?;
    writeln!(s, "|---|---:|---:|---:|---:|")?;
    let mut all = params.to_vec();
    // The released scales, computed only: OpenVLA-7B against the paper's HyperVLA (DINOv2
    // ViT-B/14) and against a HyperVLA whose ViT is OpenVLA-7B's own DINOv2 ViT-L/14.
    let ov7b = OpenVlaConfig::builtin("openvla-7b")?;
    let prompt = 25; // ~ "In: What action should the robot take to <instruction>?\nOut:" in Llama tokens
    let paper = HyperVlaConfig::builtin("hypervla-paper")?;
    let ov_dino = ov7b.dims()?.featurizer;
    let equal = HyperVlaConfig { vision: ov_dino, ..paper.clone() };
    for (name, c) in [
        ("openvla-7b : hypervla-paper (ViT-B/14), computed", &paper),
        ("openvla-7b : HyperVLA on OpenVLA's DINOv2 ViT-L/14, computed", &equal),
    ] {
        let generated = hypervla::base::specs(c).iter().map(|s| s.numel()).sum();
        all.push((
            name.to_string(),
            ov7b.activated_parameters(prompt)? as i64,
            hypervla_activated(c),
            generated,
        ));
    }
    for (pair, ov, hv, generated) in &all {
        writeln!(
            s,
            "| {pair} | {} | {} | {} | **{:.0}x** |",
            millions(*ov),
            millions(*hv),
            millions(*generated),
            *ov as f64 / *hv as f64
        )?;
    }
    Ok(s)
}
