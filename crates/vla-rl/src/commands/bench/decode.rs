//! `vla-rl bench decode`: batched OpenVLA action decoding (vision + projector + prefill + 6
//! cached steps) against Hugging Face transformers/timm on the same weights
//! (benches/baseline/decode_hf.py), with analytic FLOPs and token mismatches.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{ensure, Context, Result};
use clap::Args;
use openvla::config::VitDims;
use openvla::{LoadOptions, OpenVlaConfig, SampleOptions};
use serde_json::Value;
use tch::{Device, Kind, Tensor};

use super::{baseline_json, default_python, sync, time_median, workspace_path, write_json, BenchCaseArgs};
use crate::commands::model_configs::resolve_config;

#[derive(Args)]
pub struct DecodeBenchArgs {
    #[command(flatten)]
    pub case: BenchCaseArgs,
    /// Python with torch/transformers/timm (default: $VLA_RL_VENV/bin/python, else the workspace .venv).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Skip the Python baseline.
    #[arg(long)]
    pub no_baseline: bool,
}

/// Analytic FLOPs of one action (7 tokens) for one example, multiply-add = 2 FLOPs. Elementwise
/// work (norms, softmax, GELU/SiLU, RoPE) is left out. See docs/BENCHMARKS.md.
#[derive(Debug, Clone, Copy)]
struct Flops {
    vision: f64,
    projector: f64,
    prefill: f64,
    decode: f64,
}

impl Flops {
    fn total(&self) -> f64 {
        self.vision + self.projector + self.prefill + self.decode
    }
}

/// `prompt_len`: padded prompt tokens (pads are computed too); `head_rows`: lm_head rows per step
/// (vocab, or 256 with the action-restricted head).
fn action_flops(c: &OpenVlaConfig, prompt_len: i64, head_rows: i64, action_dim: i64) -> Result<Flops> {
    let d = c.dims()?;
    let p = d.num_patches as f64;
    let tower = |v: &VitDims| {
        let (w, m) = (v.width as f64, v.mlp_dim as f64);
        let n = p + v.num_prefix_tokens() as f64;
        // Features come from the second-to-last block: depth - 1 blocks run.
        let blocks = (v.depth - 1).max(1) as f64;
        let patch = 2.0 * p * 3.0 * (v.patch_size * v.patch_size) as f64 * w;
        patch + blocks * (2.0 * n * (4.0 * w * w + 2.0 * w * m) + 4.0 * n * n * w)
    };
    let vision = tower(&d.featurizer) + d.fused_featurizer.as_ref().map_or(0.0, tower);
    let t = &c.text_config;
    let (h, i) = (t.hidden_size as f64, t.intermediate_size as f64);
    let kv = (t.kv_heads() * t.head_dim()) as f64;
    let v = d.vision_dim as f64;
    let projector = 2.0 * p * (v * 4.0 * v + 4.0 * v * h + h * h);
    let layers = t.num_hidden_layers as f64;
    // q new tokens attending to k keys: projections + MLP + QK^T + AV (the full q x k product).
    let llm =
        |q: f64, k: f64| layers * (2.0 * q * (2.0 * h * h + 2.0 * h * kv + 3.0 * h * i) + 4.0 * q * k * h);
    let head = 2.0 * h * head_rows as f64;
    let l = (prompt_len + d.num_patches) as f64;
    let prefill = llm(l, l) + head;
    let decode = (1..action_dim).map(|s| llm(1.0, l + s as f64) + head).sum();
    Ok(Flops { vision, projector, prefill, decode })
}

/// LIBERO-style instructions of different lengths, so batches are left padded.
pub const INSTRUCTIONS: &[&str] = &[
    "pick up the black bowl and place it on the plate",
    "open the top drawer of the cabinet",
    "put the cream cheese in the bowl",
    "turn on the stove",
    "pick up the alphabet soup and place it in the basket",
    "put both the moka pots on the stove",
    "push the plate to the front of the stove",
    "close the microwave",
];

struct Case {
    config: String,
    params: u64,
    batch: i64,
    /// Padded prompt + patch tokens, e.g. "18+64".
    seq: String,
    flops: f64,
    flops_actor: f64,
    rust_s: f64,
    actor_s: f64,
    rust_tokens: Vec<i64>,
    hf: Option<(f64, Vec<i64>)>,
}

pub fn run(args: DecodeBenchArgs) -> Result<()> {
    if let Some(n) = args.case.threads {
        tch::set_num_threads(n);
    }
    let threads = tch::get_num_threads();
    let device = args.case.device.resolve()?;
    let kind = args.case.dtype.kind();
    let python = args.python.clone().unwrap_or_else(default_python);
    let script = workspace_path("benches/baseline/decode_hf.py");
    let mut cases = Vec::new();
    let mut versions = None;
    for name in &args.case.configs {
        let (_, config) = resolve_config(Path::new(name))?;
        let tmp = tempfile::tempdir().context("creating a temporary folder")?;
        // A checkpoint folder is benchmarked as it is (a 7B one is written once, by
        // `vla-rl init-model`); a config gets random weights here.
        let dir = if Path::new(name).join(openvla::checkpoint::CONFIG_FILE).is_file() {
            PathBuf::from(name)
        } else {
            let dir = tmp.path().join("checkpoint");
            openvla::checkpoint::init_random_with_seed(&config, &dir, args.case.seed)?;
            dir
        };
        let ck = openvla::load(&dir, LoadOptions { device, kind })?;
        let tok = ck.tokenizer.as_ref().context("bench checkpoint has no tokenizer")?;
        let m = &ck.model;
        let (size, fused) = (m.dims.image_size, m.config.use_fused_vision_backbone);
        let vocab = m.config.text_config.vocab_size;
        let params = config.num_parameters()?;
        let mut inputs = Vec::new();
        for &b in &args.case.batches {
            eprintln!("bench decode: {name} B={b} (Rust)");
            tch::manual_seed(args.case.seed + b);
            let images = Tensor::randint(256, [b, size, size, 3], (Kind::Uint8, Device::Cpu));
            let pixels = openvla::preprocess_images(&images, size, fused)?;
            let instr: Vec<&str> = (0..b as usize).map(|i| INSTRUCTIONS[i % INSTRUCTIONS.len()]).collect();
            let prompts = tok.encode_batch(&instr, device)?;
            let seq = prompts.input_ids.size()[1];
            let full = SampleOptions { temperature: 0.0, restrict_to_actions: false, action_dim: 7 };
            let actor = SampleOptions { temperature: 0.0, ..Default::default() };
            let mut tokens = Tensor::new();
            let rust_s = time_median(args.case.reps, || {
                tokens = m.sample(&pixels, &prompts, &full)?.tokens;
                sync(device);
                Ok(())
            })?;
            let actor_s = time_median(args.case.reps, || {
                m.sample(&pixels, &prompts, &actor)?;
                sync(device);
                Ok(())
            })?;
            let file = tmp.path().join(format!("inputs-b{b}.safetensors"));
            let named = [
                ("pixel_values", pixels.contiguous()),
                ("input_ids", prompts.input_ids.to_device(Device::Cpu).contiguous()),
                (
                    "attention_mask",
                    prompts.attention_mask.to_device(Device::Cpu).to_kind(Kind::Int64).contiguous(),
                ),
            ];
            Tensor::write_safetensors(&named, &file)
                .with_context(|| format!("writing {}", file.display()))?;
            inputs.push(file);
            cases.push(Case {
                config: name.clone(),
                params,
                batch: b,
                seq: format!("{seq}+{}", m.dims.num_patches),
                flops: action_flops(&config, seq, vocab, 7)?.total() * b as f64,
                flops_actor: action_flops(&config, seq, m.config.n_action_bins, 7)?.total() * b as f64,
                rust_s,
                actor_s,
                rust_tokens: Vec::try_from(tokens.flatten(0, 1).to_device(Device::Cpu))?,
                hf: None,
            });
        }
        // The baseline loads its own copy: free this one's device memory first (a 7B model and
        // its cached buffers would otherwise share the GPU with it).
        drop(ck);
        if args.no_baseline {
            continue;
        }
        eprintln!("bench decode: {name} (Python baseline, {})", script.display());
        let out = Command::new(&python)
            .arg(&script)
            .arg(&dir)
            .arg("--reps")
            .arg(args.case.reps.to_string())
            .arg("--threads")
            .arg(threads.to_string())
            .arg("--device")
            .arg(String::from(args.case.device))
            .arg("--dtype")
            .arg(args.case.dtype.name())
            .arg("--inputs")
            .args(&inputs)
            .stderr(Stdio::inherit())
            .output()
            .with_context(|| format!("running {} {}", python.display(), script.display()))?;
        let v = baseline_json(&out, &script)?;
        versions = Some(format!(
            "torch {}, transformers {}, timm {}, threads: {}",
            v["torch"].as_str().unwrap_or("?"),
            v["transformers"].as_str().unwrap_or("?"),
            v["timm"].as_str().unwrap_or("?"),
            v["threads"]
        ));
        let results = v["results"].as_array().context("baseline JSON: no `results` array")?;
        let first = cases.len() - args.case.batches.len();
        ensure!(results.len() == args.case.batches.len(), "baseline returned {} results", results.len());
        for (case, r) in cases[first..].iter_mut().zip(results) {
            let secs = r["median_s"].as_f64().context("baseline JSON: no `median_s`")?;
            let toks: Vec<i64> = r["tokens"]
                .as_array()
                .context("baseline JSON: no `tokens`")?
                .iter()
                .flat_map(|row| row.as_array().into_iter().flatten().filter_map(Value::as_i64))
                .collect();
            case.hf = Some((secs, toks));
        }
    }
    let setting = super::setting(args.case.device, args.case.dtype);
    let report = decode_report(&cases, &setting, threads, versions.as_deref(), args.case.reps);
    print!("{report}");
    if let Some(path) = &args.case.out {
        std::fs::write(path, &report).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.case.json {
        write_json(path, &decode_json(&cases, &args, threads, versions.as_deref()))?;
    }
    let bad: usize = cases.iter().map(mismatches).sum();
    if bad > 0 {
        eprintln!("WARNING: {bad} greedy tokens differ between Rust and the Python baseline");
    }
    Ok(())
}

fn mismatches(c: &Case) -> usize {
    match &c.hf {
        Some((_, t)) if t.len() == c.rust_tokens.len() => {
            t.iter().zip(&c.rust_tokens).filter(|(a, b)| a != b).count()
        }
        Some(_) => c.rust_tokens.len(),
        None => 0,
    }
}

/// The cases as one JSON object (`--json`): per batch, milliseconds per batched sampling call
/// (one env step of B envs) and actions/s of each side, and the greedy tokens that differ.
fn decode_json(cases: &[Case], args: &DecodeBenchArgs, threads: i32, versions: Option<&str>) -> Value {
    let rows: Vec<Value> = cases
        .iter()
        .map(|c| {
            let b = c.batch as f64;
            let hf = c.hf.as_ref().map(|(secs, _)| *secs);
            serde_json::json!({
                "config": c.config,
                "params": c.params,
                "batch": c.batch,
                "prompt_plus_patches": c.seq,
                "gflop_per_action": c.flops / b / 1e9,
                "rust_ms_per_step": c.rust_s * 1e3,
                "rust_actions_per_s": b / c.rust_s,
                "rust_actor_ms_per_step": c.actor_s * 1e3,
                "rust_actor_actions_per_s": b / c.actor_s,
                "hf_ms_per_step": hf.map(|s| s * 1e3),
                "hf_actions_per_s": hf.map(|s| b / s),
                "rust_vs_hf": hf.map(|s| s / c.rust_s),
                "token_mismatches": c.hf.as_ref().map(|_| mismatches(c)),
                "tokens": c.rust_tokens.len(),
            })
        })
        .collect();
    serde_json::json!({
        "device": String::from(args.case.device),
        "dtype": args.case.dtype.name(),
        "threads": threads,
        "reps": args.case.reps,
        "baseline": versions,
        "cases": rows,
    })
}

fn decode_report(cases: &[Case], setting: &str, threads: i32, versions: Option<&str>, reps: usize) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{setting}, random weights, intra-op threads: {threads}, greedy 7 tokens/action, median of {reps} \
         runs after a warm-up. Baseline: {}.\n",
        versions.unwrap_or("not run")
    );
    let _ = writeln!(
        s,
        "| config | params | batch | prompt+patches | GFLOP/action | Rust actions/s | Rust GFLOP/s | \
         HF actions/s | HF GFLOP/s | Rust/HF | Rust actor actions/s | token mismatches |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for c in cases {
        let b = c.batch as f64;
        let (hf_aps, hf_gf, ratio, mism) = match &c.hf {
            Some((secs, _)) => (
                format!("{:.1}", b / secs),
                format!("{:.1}", c.flops / secs / 1e9),
                format!("{:.2}x", secs / c.rust_s),
                format!("{} / {}", mismatches(c), c.rust_tokens.len()),
            ),
            None => ("-".into(), "-".into(), "-".into(), "-".into()),
        };
        let _ = writeln!(
            s,
            "| {} | {:.1}M | {} | {} | {:.3} | {:.1} | {:.1} | {hf_aps} | {hf_gf} | {ratio} | \
             {:.1} ({:.1} GFLOP/s) | {mism} |",
            c.config,
            c.params as f64 / 1e6,
            c.batch,
            c.seq,
            c.flops / b / 1e9,
            b / c.rust_s,
            c.flops / c.rust_s / 1e9,
            b / c.actor_s,
            c.flops_actor / c.actor_s / 1e9,
        );
    }
    s
}
