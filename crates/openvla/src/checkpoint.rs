//! HF-folder checkpoints: `config.json`, `model.safetensors` (or shards +
//! `model.safetensors.index.json`), `tokenizer.json`, optional `dataset_statistics.json`.
//!
//! Loading memory-maps each file and copies one tensor at a time straight into the VarStore
//! variable (converting dtype/device there), so a bf16 7B model never exists twice in memory.
//! Every name/shape problem is reported together in one `CheckpointError::Mismatch`.
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::config::{DatasetStats, OpenVlaConfig};
use crate::layers::WeightInit;
use crate::openvla::OpenVla;
use crate::preprocess::{build_tokenizer_json, PromptTokenizer};

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const INDEX_FILE: &str = "model.safetensors.index.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
pub const STATS_FILE: &str = "dataset_statistics.json";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint tensors do not match the model:\n{}", describe(.missing, .unexpected, .wrong_shape))]
    Mismatch {
        /// (name, shape the model expects)
        missing: Vec<(String, Vec<i64>)>,
        /// (name, shape found in the file)
        unexpected: Vec<(String, Vec<i64>)>,
        /// (name, expected, found)
        wrong_shape: Vec<(String, Vec<i64>, Vec<i64>)>,
    },
}

fn describe(
    m: &[(String, Vec<i64>)],
    u: &[(String, Vec<i64>)],
    w: &[(String, Vec<i64>, Vec<i64>)],
) -> String {
    let mut s = String::new();
    for (n, e) in m {
        s += &format!("  missing {n}: expected {e:?}\n");
    }
    for (n, f) in u {
        s += &format!("  unexpected {n}: found {f:?}\n");
    }
    for (n, e, f) in w {
        s += &format!("  wrong shape {n}: expected {e:?}, found {f:?}\n");
    }
    s
}

/// Device and dtype of the loaded variables (weights are converted on load).
#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    pub device: Device,
    pub kind: Kind,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { device: Device::Cpu, kind: Kind::Float }
    }
}

/// A loaded checkpoint. `model`'s tensors are the variables of `vs` (train through `vs`).
pub struct Checkpoint {
    pub vs: VarStore,
    pub model: OpenVla,
    pub tokenizer: Option<PromptTokenizer>,
    /// `config.norm_stats` with `dataset_statistics.json` entries laid over it.
    pub norm_stats: BTreeMap<String, DatasetStats>,
    pub dir: PathBuf,
}

/// Loads a checkpoint folder (see docs/CHECKPOINTS.md).
pub fn load(dir: impl AsRef<Path>, opts: LoadOptions) -> Result<Checkpoint> {
    let dir = dir.as_ref();
    let mut config = OpenVlaConfig::from_file(dir.join(CONFIG_FILE))?;
    let mut norm_stats = config.norm_stats.clone().unwrap_or_default();
    let stats_path = dir.join(STATS_FILE);
    if stats_path.exists() {
        let s = std::fs::read_to_string(&stats_path)
            .with_context(|| format!("reading {}", stats_path.display()))?;
        let extra: BTreeMap<String, DatasetStats> =
            serde_json::from_str(&s).with_context(|| format!("parsing {}", stats_path.display()))?;
        norm_stats.extend(extra);
        config.norm_stats = Some(norm_stats.clone());
    }
    let mut vs = VarStore::new(opts.device);
    vs.set_kind(opts.kind);
    let model = OpenVla::new(&vs.root(), &config, WeightInit::Zeros)?;
    load_weights(&vs, &weight_files(dir)?)?;
    let tok_path = dir.join(TOKENIZER_FILE);
    let tokenizer = if tok_path.exists() { Some(PromptTokenizer::from_file(&tok_path)?) } else { None };
    Ok(Checkpoint { vs, model, tokenizer, norm_stats, dir: dir.to_path_buf() })
}

/// The safetensors files of a folder: the shards named by the index, else `model.safetensors`.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let index = dir.join(INDEX_FILE);
    if index.exists() {
        let s = std::fs::read_to_string(&index).with_context(|| format!("reading {}", index.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&s).with_context(|| format!("parsing {}", index.display()))?;
        let map = v
            .get("weight_map")
            .and_then(|m| m.as_object())
            .with_context(|| format!("{}: no `weight_map` object", index.display()))?;
        let files: BTreeSet<String> = map.values().filter_map(|f| f.as_str().map(String::from)).collect();
        let mut out = Vec::new();
        for f in files {
            let p = dir.join(&f);
            if !p.exists() {
                bail!("shard {} listed in {} is missing", p.display(), index.display());
            }
            out.push(p);
        }
        return Ok(out);
    }
    let single = dir.join(WEIGHTS_FILE);
    if !single.exists() {
        bail!("no {WEIGHTS_FILE} or {INDEX_FILE} in {}", dir.display());
    }
    Ok(vec![single])
}

fn kind_of(dtype: Dtype) -> Option<Kind> {
    match dtype {
        Dtype::F32 => Some(Kind::Float),
        Dtype::BF16 => Some(Kind::BFloat16),
        Dtype::F16 => Some(Kind::Half),
        Dtype::F64 => Some(Kind::Double),
        _ => None,
    }
}

/// Strictly loads safetensors files into every variable of `vs` (names must match exactly).
pub fn load_weights(vs: &VarStore, files: &[PathBuf]) -> Result<()> {
    load_weights_renamed(vs, files, |n| n.to_string())
}

/// `load_weights` with file tensor names mapped onto VarStore names by `rename` first.
pub fn load_weights_renamed(vs: &VarStore, files: &[PathBuf], rename: impl Fn(&str) -> String) -> Result<()> {
    let maps = files
        .iter()
        .map(|p| {
            let f = File::open(p).with_context(|| format!("opening {}", p.display()))?;
            // Safety: read-only mapping of a file we do not modify while it is mapped.
            let m = unsafe { memmap2::Mmap::map(&f) }
                .with_context(|| format!("memory-mapping {}", p.display()))?;
            Ok((p.clone(), m))
        })
        .collect::<Result<Vec<_>>>()?;
    let parsed = maps
        .iter()
        .map(|(p, m)| {
            SafeTensors::deserialize(m)
                .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file ({e})", p.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    let vars = vs.variables();
    // VarStore name -> (file index, name in the file, shape)
    let mut found: HashMap<String, (usize, String, Vec<i64>)> = HashMap::new();
    for (fi, st) in parsed.iter().enumerate() {
        for (name, view) in st.tensors() {
            found.insert(rename(&name), (fi, name, view.shape().iter().map(|&d| d as i64).collect()));
        }
    }
    let (mut missing, mut unexpected, mut wrong) = (vec![], vec![], vec![]);
    for (name, var) in &vars {
        match found.get(name) {
            None => missing.push((name.clone(), var.size())),
            Some((_, _, shape)) if *shape != var.size() => {
                wrong.push((name.clone(), var.size(), shape.clone()))
            }
            _ => {}
        }
    }
    for (name, (_, _, shape)) in &found {
        if !vars.contains_key(name) {
            unexpected.push((name.clone(), shape.clone()));
        }
    }
    if !(missing.is_empty() && unexpected.is_empty() && wrong.is_empty()) {
        missing.sort();
        unexpected.sort();
        wrong.sort();
        return Err(CheckpointError::Mismatch { missing, unexpected, wrong_shape: wrong }.into());
    }
    for (name, var) in &vars {
        let (fi, file_name, shape) = &found[name];
        let view = parsed[*fi]
            .tensor(file_name)
            .with_context(|| format!("{}: reading {name}", files[*fi].display()))?;
        let kind = kind_of(view.dtype()).with_context(|| {
            format!("{}: tensor {name} has unsupported dtype {:?}", files[*fi].display(), view.dtype())
        })?;
        let src = Tensor::f_from_data_size(view.data(), shape, kind)
            .with_context(|| format!("{}: converting {name}", files[*fi].display()))?;
        let mut dst = var.shallow_clone();
        tch::no_grad(|| dst.f_copy_(&src)).with_context(|| format!("copying {name} into the model"))?;
    }
    Ok(())
}

fn dtype_str(kind: Kind) -> Result<&'static str> {
    Ok(match kind {
        Kind::Float => "F32",
        Kind::BFloat16 => "BF16",
        Kind::Half => "F16",
        Kind::Double => "F64",
        k => bail!("cannot save tensors of kind {k:?}"),
    })
}

/// Writes named tensors as one safetensors file, streaming one tensor at a time.
pub fn write_safetensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let mut header = serde_json::Map::new();
    header.insert("__metadata__".into(), serde_json::json!({"format": "pt"}));
    let mut offset = 0usize;
    for (name, t) in tensors {
        let n = t.numel() * t.kind().elt_size_in_bytes();
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": dtype_str(t.kind())?, "shape": t.size(), "data_offsets": [offset, offset + n]}),
        );
        offset += n;
    }
    let mut h = serde_json::to_string(&header)?.into_bytes();
    // Data starts 8-byte aligned.
    while (8 + h.len()) % 8 != 0 {
        h.push(b' ');
    }
    let f = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = BufWriter::new(f);
    w.write_all(&(h.len() as u64).to_le_bytes())?;
    w.write_all(&h)?;
    for (name, t) in tensors {
        let t = t.to_device(Device::Cpu).contiguous();
        let mut buf = vec![0u8; t.numel() * t.kind().elt_size_in_bytes()];
        t.f_copy_data_u8(&mut buf, t.numel()).with_context(|| format!("reading {name}"))?;
        w.write_all(&buf).with_context(|| format!("writing {}", path.display()))?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Save options: dtype of the stored tensors (None = as in memory) and the shard size limit.
#[derive(Debug, Clone, Copy, Default)]
pub struct SaveOptions {
    pub kind: Option<Kind>,
    /// Split into `model-0000i-of-0000n.safetensors` + index when the total exceeds this.
    pub max_shard_bytes: Option<usize>,
}

/// Saves `vs` (+ config, optional tokenizer.json text) as an HF folder loadable by `load`.
pub fn save(
    dir: impl AsRef<Path>,
    vs: &VarStore,
    config: &OpenVlaConfig,
    tokenizer_json: Option<&str>,
    opts: SaveOptions,
) -> Result<()> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(dir.join(CONFIG_FILE), config.to_json_string()?)
        .with_context(|| format!("writing config in {}", dir.display()))?;
    if let Some(t) = tokenizer_json {
        std::fs::write(dir.join(TOKENIZER_FILE), t)
            .with_context(|| format!("writing tokenizer in {}", dir.display()))?;
    }
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let named: Vec<(String, Tensor)> = named
        .into_iter()
        .map(|(n, t)| {
            let t = t.detach();
            (
                n,
                match opts.kind {
                    Some(k) => t.to_kind(k),
                    None => t,
                },
            )
        })
        .collect();
    let bytes = |t: &Tensor| t.numel() * t.kind().elt_size_in_bytes();
    let total: usize = named.iter().map(|(_, t)| bytes(t)).sum();
    match opts.max_shard_bytes {
        Some(max) if total > max => {
            let mut shards: Vec<Vec<(String, Tensor)>> = vec![vec![]];
            let mut cur = 0;
            for (n, t) in named {
                let b = bytes(&t);
                if cur + b > max && !shards.last().unwrap().is_empty() {
                    shards.push(vec![]);
                    cur = 0;
                }
                cur += b;
                shards.last_mut().unwrap().push((n, t));
            }
            let k = shards.len();
            let mut map = serde_json::Map::new();
            for (i, shard) in shards.iter().enumerate() {
                let fname = format!("model-{:05}-of-{:05}.safetensors", i + 1, k);
                write_safetensors(&dir.join(&fname), shard)?;
                for (n, _) in shard {
                    map.insert(n.clone(), fname.clone().into());
                }
            }
            let index = serde_json::json!({"metadata": {"total_size": total}, "weight_map": map});
            std::fs::write(dir.join(INDEX_FILE), serde_json::to_string_pretty(&index)?)?;
        }
        _ => write_safetensors(&dir.join(WEIGHTS_FILE), &named)?,
    }
    Ok(())
}

/// Writes a randomly initialised checkpoint (f32) + the local tokenizer for `config` into `dir`.
pub fn init_random(config: &OpenVlaConfig, dir: impl AsRef<Path>) -> Result<()> {
    init_random_with_seed(config, dir, 0)
}

pub fn init_random_with_seed(config: &OpenVlaConfig, dir: impl AsRef<Path>, seed: i64) -> Result<()> {
    init_random_with(config, dir, seed, Kind::Float)
}

/// `init_random` with a seed and a dtype (use `Kind::BFloat16` for 7B-sized configs: the
/// variables are created in that kind on the CPU).
pub fn init_random_with(config: &OpenVlaConfig, dir: impl AsRef<Path>, seed: i64, kind: Kind) -> Result<()> {
    tch::manual_seed(seed);
    let mut vs = VarStore::new(Device::Cpu);
    vs.set_kind(kind);
    OpenVla::new(&vs.root(), config, WeightInit::Random)?;
    save(dir, &vs, config, Some(&build_tokenizer_json()), SaveOptions::default())
}

/// `init_random` for a built-in config name (`openvla-7b`, `tiny`, `tiny-224`).
pub fn init_random_builtin(name: &str, dir: impl AsRef<Path>) -> Result<()> {
    init_random(&OpenVlaConfig::builtin(name)?, dir)
}
