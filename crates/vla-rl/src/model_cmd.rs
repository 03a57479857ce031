//! OpenVLA model commands: `init-model` (random checkpoint), `predict` (one action from an image
//! and an instruction, as upstream `predict_action`) and `bench decode` (batched action decoding
//! against the Python transformers/timm baseline, benches/baseline/decode_hf.py).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use clap::{Args, Subcommand};
use openvla::checkpoint::{CONFIG_FILE, STATS_FILE};
use openvla::config::{DatasetStats, VitDims, BUILTIN_NAMES};
use openvla::{ActionTokenizer, LoadOptions, OpenVlaConfig, PromptBatch, SampleOptions};
use serde_json::{json, Value};
use tch::{Device, Kind, Tensor};

/// Built-in names plus `small` (defined here, for the decode benchmark).
const SMALL: &str = "small";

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

#[derive(Subcommand)]
pub enum BenchCommand {
    /// OpenVLA action decoding (vision + projector + prefill + 6 cached steps), Rust vs Python.
    Decode(DecodeBenchArgs),
    /// The PPO update's scoring pass (teacher-forced log-probs + backward) per minibatch: from
    /// images with trainable vision, and from cached patch embeddings with frozen vision.
    Update(BenchCaseArgs),
    /// OpenVLA vs HyperVLA per env step (latency, activated parameters), equal vision backbones.
    Actor(crate::actor_bench::ActorBenchArgs),
    /// Env-steps/s of a full PPO rollout (actor + envs + buffer), per-stage breakdown, and with
    /// --baseline the PyTorch + HF + AsyncVectorEnv loop side by side.
    Rollout(crate::bench_cmd::RolloutBenchArgs),
}

/// What to measure, for every model benchmark.
#[derive(Args)]
pub struct BenchCaseArgs {
    /// Model configs: built-in names (tiny, small, tiny-224, ...) or config.json paths.
    #[arg(long, default_value = "tiny,small", value_delimiter = ',')]
    pub configs: Vec<String>,
    #[arg(long, default_value = "1,16,64", value_delimiter = ',')]
    pub batches: Vec<i64>,
    /// Intra-op threads (default: libtorch's default).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Timed runs per case (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Also write the markdown report here.
    #[arg(long, value_name = "FILE.md")]
    pub out: Option<PathBuf>,
}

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

/// A built-in name, `small`, a config.json or a checkpoint folder -> (display name, config).
fn resolve_config(spec: &Path) -> Result<(String, OpenVlaConfig)> {
    let s = spec.to_string_lossy().to_string();
    if BUILTIN_NAMES.contains(&s.as_str()) {
        return Ok((s.clone(), OpenVlaConfig::builtin(&s)?));
    }
    if s == SMALL {
        return Ok((s, small_config()));
    }
    let file = if spec.is_dir() { spec.join(CONFIG_FILE) } else { spec.to_path_buf() };
    if !file.exists() {
        bail!(
            "unknown model config `{s}`: not a built-in ({}, {SMALL}) and no such file or folder",
            BUILTIN_NAMES.join(", ")
        );
    }
    Ok((file.display().to_string(), OpenVlaConfig::from_file(&file)?))
}

/// "small": the tiny config scaled up (112 px / patch 14 = 64 patches; towers 192 and 256 wide,
/// 6 blocks; Llama 512 hidden, 4 layers, 8 heads, MHA): ~53M parameters, still CPU-friendly.
pub fn small_config() -> OpenVlaConfig {
    let mut c = OpenVlaConfig::builtin("tiny").expect("built-in tiny config");
    c.vision_backbone_id = "dinosiglip-small-112px".into();
    c.llm_backbone_id = "llama2-small".into();
    c.timm_model_ids = vec!["small_dinov2_reg4".into(), "small_siglip".into()];
    c.image_sizes = vec![112, 112];
    let tower = |width, heads, class: bool| VitDims {
        width,
        depth: 6,
        heads,
        mlp_dim: 4 * width,
        patch_size: 14,
        num_registers: if class { 4 } else { 0 },
        class_token: class,
        layer_scale: class,
        attn_pool: !class,
    };
    let vc = c.vision_config.get_or_insert_with(Default::default);
    vc.featurizer = Some(tower(192, 6, true));
    vc.fused_featurizer = Some(tower(256, 4, false));
    let t = &mut c.text_config;
    t.hidden_size = 512;
    t.intermediate_size = 1376;
    t.num_hidden_layers = 4;
    t.num_attention_heads = 8;
    t.num_key_value_heads = None;
    c
}

fn parse_device(s: &str) -> Result<Device> {
    let dev = match s {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => Device::Cuda(i),
            _ => bail!("--device {s}: expected cpu, cuda or cuda:N"),
        },
    };
    if let Device::Cuda(i) = dev {
        let n = tch::Cuda::device_count();
        ensure!(
            (i as i64) < n,
            "--device {s}: CUDA device {i} not available ({n} visible; is libtorch built with CUDA?)"
        );
    }
    Ok(dev)
}

fn parse_kind(s: &str) -> Result<Kind> {
    Ok(match s {
        "f32" => Kind::Float,
        "bf16" => Kind::BFloat16,
        "f16" => Kind::Half,
        _ => bail!("--dtype {s}: expected f32, bf16 or f16"),
    })
}

/// config.json `norm_stats` with dataset_statistics.json laid over it (as `openvla::load`), read
/// without the weights so that a bad key fails before a long load.
fn read_norm_stats(dir: &Path) -> Result<BTreeMap<String, DatasetStats>> {
    let config = OpenVlaConfig::from_file(dir.join(CONFIG_FILE))?;
    let mut stats = config.norm_stats.unwrap_or_default();
    let p = dir.join(STATS_FILE);
    if p.exists() {
        let s = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let extra: BTreeMap<String, DatasetStats> =
            serde_json::from_str(&s).with_context(|| format!("parsing {}", p.display()))?;
        stats.extend(extra);
    }
    Ok(stats)
}

/// The un-normalisation key: the requested one, else the only one.
fn choose_unnorm_key(
    stats: &BTreeMap<String, DatasetStats>,
    requested: Option<&str>,
    dir: &Path,
) -> Result<String> {
    let keys: Vec<&str> = stats.keys().map(String::as_str).collect();
    let list = if keys.is_empty() { "(none)".to_string() } else { keys.join(", ") };
    match requested {
        Some(k) if stats.contains_key(k) => Ok(k.to_string()),
        Some(k) => bail!(
            "unnorm key `{k}` is not in the norm_stats of {} (config.json + {STATS_FILE}); available: {list}",
            dir.display()
        ),
        None if keys.len() == 1 => Ok(keys[0].to_string()),
        None if keys.is_empty() => bail!(
            "{} has no norm_stats (config.json `norm_stats` or {STATS_FILE}): cannot un-normalise the action",
            dir.display()
        ),
        None => bail!(
            "{} has norm_stats for {} datasets; choose one with --unnorm-key: {list}",
            dir.display(),
            keys.len()
        ),
    }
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
    let key = choose_unnorm_key(&read_norm_stats(dir)?, args.unnorm_key.as_deref(), dir)?;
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
const INSTRUCTIONS: &[&str] = &[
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

/// The JSON object a baseline script prints as its last stdout line (after it succeeded).
pub fn baseline_json(out: &std::process::Output, script: &Path) -> Result<Value> {
    ensure!(out.status.success(), "{} failed ({})", script.display(), out.status);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().last().unwrap_or("");
    serde_json::from_str(line)
        .with_context(|| format!("parsing the JSON printed by {}: {line:?}", script.display()))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn time_median(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut secs = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        secs.push(t.elapsed().as_secs_f64());
    }
    Ok(median(secs))
}

pub(crate) fn workspace_path(rel: &str) -> PathBuf {
    // Relative to the current folder if run from the workspace root, else to the source tree.
    let local = PathBuf::from(rel);
    if local.exists() {
        local
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel)
    }
}

pub(crate) fn default_python() -> PathBuf {
    match std::env::var_os("VLA_RL_VENV") {
        Some(v) => PathBuf::from(v).join("bin/python"),
        None => workspace_path(".venv/bin/python"),
    }
}

/// `small`'s vision towers with an LLM ~22x the DINOv2 tower (hidden 1024, 6 layers, 75M), the
/// proportion of OpenVLA-7B (Llama-2 6.7B : DINOv2 ViT-L 0.3B): `bench actor`'s equal-backbone
/// comparison at the released model's shape, at a size a CPU can step.
pub fn medium_config() -> OpenVlaConfig {
    let mut c = small_config();
    c.llm_backbone_id = "llama2-medium".into();
    let t = &mut c.text_config;
    t.hidden_size = 1024;
    t.intermediate_size = 2752;
    t.num_hidden_layers = 6;
    t.num_attention_heads = 16;
    c
}

pub fn bench(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Decode(args) => bench_decode(args),
        BenchCommand::Update(args) => bench_update(args),
        BenchCommand::Actor(args) => crate::actor_bench::run(args),
        BenchCommand::Rollout(args) => crate::bench_cmd::rollout(args),
    }
}

/// Samples/s of the update's scoring pass both ways. The full path runs both vision towers and
/// the projector forward and backward; the cached path starts from the patch embeddings the
/// rollout kept (as the trainer does with `ppo.train_vision = false`), so only the LLM runs.
fn bench_update(args: BenchCaseArgs) -> Result<()> {
    if let Some(n) = args.threads {
        tch::set_num_threads(n);
    }
    let mut report = String::from(
        "| config | batch | from images, vision trained (samples/s) | from cached patches, vision frozen (samples/s) | speed-up |\n|---|---|---|---|---|\n"
    );
    for name in &args.configs {
        let (_, config) = resolve_config(Path::new(name))?;
        let tmp = tempfile::tempdir().context("creating a temporary folder")?;
        let dir = tmp.path().join("checkpoint");
        openvla::checkpoint::init_random_with_seed(&config, &dir, args.seed)?;
        let ck = openvla::load(&dir, LoadOptions::default())?;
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
            let prompts = tok.encode_batch(&instr, Device::Cpu)?;
            let tokens = Tensor::randint_low(start, start + bins, [b, 7], (Kind::Int64, Device::Cpu));
            let step = |out: openvla::ActionOutput| -> Result<()> {
                out.log_probs.sum(Kind::Float).backward();
                for (_, v) in ck.vs.variables() {
                    if v.grad().defined() {
                        let _ = v.grad().zero_();
                    }
                }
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
    Ok(())
}

fn bench_decode(args: DecodeBenchArgs) -> Result<()> {
    if let Some(n) = args.case.threads {
        tch::set_num_threads(n);
    }
    let threads = tch::get_num_threads();
    let python = args.python.clone().unwrap_or_else(default_python);
    let script = workspace_path("benches/baseline/decode_hf.py");
    let mut cases = Vec::new();
    let mut versions = None;
    for name in &args.case.configs {
        let (_, config) = resolve_config(Path::new(name))?;
        let tmp = tempfile::tempdir().context("creating a temporary folder")?;
        let dir = tmp.path().join("checkpoint");
        openvla::checkpoint::init_random_with_seed(&config, &dir, args.case.seed)?;
        let ck = openvla::load(&dir, LoadOptions::default())?;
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
            let prompts = tok.encode_batch(&instr, Device::Cpu)?;
            let seq = prompts.input_ids.size()[1];
            let full = SampleOptions { temperature: 0.0, restrict_to_actions: false, action_dim: 7 };
            let actor = SampleOptions { temperature: 0.0, ..Default::default() };
            let mut tokens = Tensor::new();
            let rust_s = time_median(args.case.reps, || {
                tokens = m.sample(&pixels, &prompts, &full)?.tokens;
                Ok(())
            })?;
            let actor_s = time_median(args.case.reps, || m.sample(&pixels, &prompts, &actor).map(|_| ()))?;
            let file = tmp.path().join(format!("inputs-b{b}.safetensors"));
            let named = [
                ("pixel_values", pixels.contiguous()),
                ("input_ids", prompts.input_ids.contiguous()),
                ("attention_mask", prompts.attention_mask.to_kind(Kind::Int64).contiguous()),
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
                rust_tokens: Vec::try_from(tokens.flatten(0, 1))?,
                hf: None,
            });
        }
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
    let report = decode_report(&cases, threads, versions.as_deref(), args.case.reps);
    print!("{report}");
    if let Some(path) = &args.case.out {
        std::fs::write(path, &report).with_context(|| format!("writing {}", path.display()))?;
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

fn decode_report(cases: &[Case], threads: i32, versions: Option<&str>, reps: usize) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "CPU f32, random weights, intra-op threads: {threads}, greedy 7 tokens/action, median of {reps} \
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
