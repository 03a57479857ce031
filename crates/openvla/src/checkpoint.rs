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
use serde_json::Value;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::config::{validate_norm_stats, DatasetStats, OpenVlaConfig};
use crate::layers::{Shapes, WeightInit};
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
///
/// Everything that can be checked without the weights is checked before the model is
/// allocated: config.json (`OpenVlaConfig::validate`), dataset_statistics.json, tokenizer.json
/// against the vocabulary, the shard index, and every safetensors header's names, shapes and
/// dtypes against the shapes the config implies (`OpenVla::tensor_shapes`), so a config that
/// disagrees with the weights is a `CheckpointError::Mismatch` and not a model-sized
/// allocation. Loading then checks each tensor for NaN/inf.
pub fn load(dir: impl AsRef<Path>, opts: LoadOptions) -> Result<Checkpoint> {
    let dir = dir.as_ref();
    let config_path = dir.join(CONFIG_FILE);
    let mut config = OpenVlaConfig::from_file(&config_path)?;
    let norm_stats = norm_stats_of(dir, &config)?;
    if !norm_stats.is_empty() {
        config.norm_stats = Some(norm_stats.clone());
    }
    let tok_path = dir.join(TOKENIZER_FILE);
    let tokenizer = if tok_path.exists() {
        let tok = PromptTokenizer::from_file(&tok_path)?;
        check_tokenizer(&tok, &config)
            .with_context(|| format!("{} does not fit {}", tok_path.display(), config_path.display()))?;
        Some(tok)
    } else {
        None
    };
    let index = read_index(dir)?;
    let files = shard_files(dir, index.as_ref())?;
    let headers = read_headers(&files)?;
    if let Some(index) = &index {
        check_index(index, &headers)?;
    }
    check_headers(&OpenVla::tensor_shapes(&config)?, &headers).with_context(|| {
        format!("the weights in {} do not match {}", dir.display(), config_path.display())
    })?;
    let mut vs = VarStore::new(opts.device);
    vs.set_kind(opts.kind);
    let model = OpenVla::new(&vs.root(), &config, WeightInit::Zeros)?;
    load_weights(&vs, &files)?;
    Ok(Checkpoint { vs, model, tokenizer, norm_stats, dir: dir.to_path_buf() })
}

/// A folder's action statistics, as `load` sees them (config.json `norm_stats` with
/// dataset_statistics.json laid over it), read without the weights so that a bad un-normalisation
/// key fails before a long load.
pub fn read_norm_stats(dir: &Path) -> Result<BTreeMap<String, DatasetStats>> {
    norm_stats_of(dir, &OpenVlaConfig::from_file(dir.join(CONFIG_FILE))?)
}

fn norm_stats_of(dir: &Path, config: &OpenVlaConfig) -> Result<BTreeMap<String, DatasetStats>> {
    let mut norm_stats = config.norm_stats.clone().unwrap_or_default();
    let stats_path = dir.join(STATS_FILE);
    if stats_path.exists() {
        let s = std::fs::read_to_string(&stats_path)
            .with_context(|| format!("reading {}", stats_path.display()))?;
        let extra: BTreeMap<String, DatasetStats> =
            serde_json::from_str(&s).with_context(|| format!("parsing {}", stats_path.display()))?;
        validate_norm_stats(&stats_path.display().to_string(), &extra)?;
        norm_stats.extend(extra);
    }
    Ok(norm_stats)
}

/// The un-normalisation key, as upstream `predict_action(unnorm_key=...)`: the requested one, else
/// the only one (`dir` names the folder in errors).
pub fn choose_unnorm_key<V>(
    stats: &BTreeMap<String, V>,
    requested: Option<&str>,
    dir: &Path,
    how: &str,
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
            "{} has norm_stats for {} datasets; choose one with {how}: {list}",
            dir.display(),
            keys.len()
        ),
    }
}

/// Every id the tokenizer can produce (its vocabulary, BOS, PAD) must be an embedding row.
fn check_tokenizer(tok: &PromptTokenizer, config: &OpenVlaConfig) -> Result<()> {
    let vocab = config.text_config.vocab_size;
    let max_id = tok.tokenizer.get_vocab(true).into_values().max().map_or(0, i64::from);
    for (what, id) in [("largest token id", max_id), ("BOS id", tok.bos_id), ("PAD id", tok.pad_id)] {
        if id >= vocab {
            bail!("its {what} {id} is not below text_config.vocab_size = {vocab}");
        }
    }
    Ok(())
}

/// A sharded checkpoint's index: its path and (tensor, shard path) in file order.
pub struct WeightIndex {
    pub path: PathBuf,
    pub entries: Vec<(String, PathBuf)>,
}

/// `weight_map` entries as written: serde_json's `Value` keeps only the last of a repeated key,
/// which would hide a tensor listed for two shards.
fn ordered_entries<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<(String, Value)>, D::Error> {
    struct Entries;
    impl<'de> serde::de::Visitor<'de> for Entries {
        type Value = Vec<(String, Value)>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an object mapping tensor names to shard files")
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some(entry) = map.next_entry::<String, Value>()? {
                out.push(entry);
            }
            Ok(out)
        }
    }
    d.deserialize_map(Entries)
}

#[derive(serde::Deserialize)]
struct IndexJson {
    #[serde(deserialize_with = "ordered_entries")]
    weight_map: Vec<(String, Value)>,
}

/// Reads `model.safetensors.index.json` if there is one. Each shard must be named by a relative
/// path inside the folder (no `..`, no absolute path: an index must not make the loader read
/// files elsewhere; symlinked shards, as in the HF cache's snapshots, are fine), each tensor
/// listed once, the map non-empty.
pub fn read_index(dir: &Path) -> Result<Option<WeightIndex>> {
    let index = dir.join(INDEX_FILE);
    if !index.exists() {
        return Ok(None);
    }
    let s = std::fs::read_to_string(&index).with_context(|| format!("reading {}", index.display()))?;
    let parsed: IndexJson =
        serde_json::from_str(&s).with_context(|| format!("parsing {}", index.display()))?;
    if parsed.weight_map.is_empty() {
        bail!("{}: `weight_map` lists no tensors", index.display());
    }
    let mut seen: HashMap<String, String> = HashMap::new();
    let mut entries = Vec::with_capacity(parsed.weight_map.len());
    for (name, file) in parsed.weight_map {
        let Some(file) = file.as_str() else {
            bail!("{}: weight_map[{name:?}] is {file}, not a shard file name", index.display());
        };
        let inside = !file.is_empty()
            && Path::new(file).components().all(|c| matches!(c, std::path::Component::Normal(_)));
        if !inside {
            bail!(
                "{}: tensor {name} is mapped to {file:?}, which is not a file inside {} (absolute paths \
                 and `..` are refused)",
                index.display(),
                dir.display()
            );
        }
        if let Some(first) = seen.insert(name.clone(), file.to_string()) {
            bail!("{}: tensor {name} is listed twice, for {first} and for {file}", index.display());
        }
        entries.push((name, dir.join(file)));
    }
    Ok(Some(WeightIndex { path: index, entries }))
}

/// The safetensors files of a folder: the shards named by the index (checked by `read_index`),
/// else `model.safetensors`.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    shard_files(dir, read_index(dir)?.as_ref())
}

fn shard_files(dir: &Path, index: Option<&WeightIndex>) -> Result<Vec<PathBuf>> {
    if let Some(index) = index {
        let files: BTreeSet<PathBuf> = index.entries.iter().map(|(_, f)| f.clone()).collect();
        for p in &files {
            if !p.is_file() {
                bail!("shard {} listed in {} is missing", p.display(), index.path.display());
            }
        }
        return Ok(files.into_iter().collect());
    }
    let single = dir.join(WEIGHTS_FILE);
    if !single.exists() {
        bail!("no {WEIGHTS_FILE} or {INDEX_FILE} in {}", dir.display());
    }
    Ok(vec![single])
}

/// The index and the shards' headers agree: each tensor is in the shard the index names for it.
fn check_index(index: &WeightIndex, headers: &BTreeMap<String, TensorHeader>) -> Result<()> {
    let mut problems = Vec::new();
    let mut listed = BTreeSet::new();
    for (name, file) in &index.entries {
        listed.insert(name.as_str());
        match headers.get(name) {
            None => problems.push(format!("{name} is listed for {} but no shard holds it", file.display())),
            Some(h) if h.file != *file => problems.push(format!(
                "{name} is listed for {} but stored in {}",
                file.display(),
                h.file.display()
            )),
            Some(_) => {}
        }
    }
    for (name, h) in headers {
        if !listed.contains(name.as_str()) {
            problems.push(format!("{name} is stored in {} but not listed", h.file.display()));
        }
    }
    if !problems.is_empty() {
        let n = problems.len();
        problems.truncate(10);
        let more = if n > 10 { format!("\n  ... and {} more", n - 10) } else { String::new() };
        bail!(
            "{} disagrees with the shards' headers:\n  {}{more}",
            index.path.display(),
            problems.join("\n  ")
        );
    }
    Ok(())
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

/// One tensor as a safetensors header describes it (its data is not read).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorHeader {
    pub file: PathBuf,
    /// The name in the file (before any renaming).
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<i64>,
}

/// Memory-maps each file and parses its header. Only the header's pages are read; safetensors
/// checks that the tensors' offsets tile the data exactly and that each byte length is its
/// shape times its dtype size, so a header cannot describe more data than the file holds.
fn map_files(files: &[PathBuf]) -> Result<Vec<memmap2::Mmap>> {
    files
        .iter()
        .map(|p| {
            let f = File::open(p).with_context(|| format!("opening {}", p.display()))?;
            // Safety: read-only mapping of a file we do not modify while it is mapped.
            unsafe { memmap2::Mmap::map(&f) }.with_context(|| format!("memory-mapping {}", p.display()))
        })
        .collect()
}

fn parse_files<'a>(files: &[PathBuf], maps: &'a [memmap2::Mmap]) -> Result<Vec<SafeTensors<'a>>> {
    files
        .iter()
        .zip(maps)
        .map(|(p, m)| {
            SafeTensors::deserialize(m)
                .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file ({e})", p.display()))
        })
        .collect()
}

/// Name (after `rename`) -> header of every tensor in `parsed`. A name stored twice (in two
/// shards, or two file names renamed onto one) is an error naming both files; so is a
/// dimension beyond i64 (safetensors accepts e.g. [2^63, 0]: zero bytes).
fn collect_headers(
    files: &[PathBuf],
    parsed: &[SafeTensors],
    rename: &dyn Fn(&str) -> String,
) -> Result<BTreeMap<String, TensorHeader>> {
    let mut found: BTreeMap<String, TensorHeader> = BTreeMap::new();
    for (path, st) in files.iter().zip(parsed) {
        let mut tensors = st.tensors();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, view) in tensors {
            let shape =
                view.shape().iter().map(|&d| i64::try_from(d)).collect::<Result<Vec<i64>, _>>().map_err(
                    |_| {
                        anyhow::anyhow!(
                            "{}: tensor {name} has shape {:?} (beyond i64)",
                            path.display(),
                            view.shape()
                        )
                    },
                )?;
            let key = rename(&name);
            let header = TensorHeader { file: path.clone(), name, dtype: view.dtype(), shape };
            if let Some(first) = found.get(&key) {
                bail!(
                    "tensor {key} is stored twice: as {} in {} and as {} in {} (each tensor must be in one \
                     file)",
                    first.name,
                    first.file.display(),
                    header.name,
                    header.file.display()
                );
            }
            found.insert(key, header);
        }
    }
    Ok(found)
}

/// The headers of `files`: tensor name -> file, dtype and shape, without reading any tensor
/// data (see `map_files`). A tensor stored in two files is an error naming both.
pub fn read_headers(files: &[PathBuf]) -> Result<BTreeMap<String, TensorHeader>> {
    let maps = map_files(files)?;
    let parsed = parse_files(files, &maps)?;
    collect_headers(files, &parsed, &|n| n.to_string())
}

/// Compares headers with the expected name -> shape table: every name/shape problem together in
/// one `CheckpointError::Mismatch`, then any dtype the loader does not convert.
pub fn check_headers(expected: &Shapes, found: &BTreeMap<String, TensorHeader>) -> Result<()> {
    let (mut missing, mut unexpected, mut wrong) = (vec![], vec![], vec![]);
    for (name, shape) in expected {
        match found.get(name) {
            None => missing.push((name.clone(), shape.clone())),
            Some(h) if h.shape != *shape => wrong.push((name.clone(), shape.clone(), h.shape.clone())),
            _ => {}
        }
    }
    for (name, h) in found {
        if !expected.contains_key(name) {
            unexpected.push((name.clone(), h.shape.clone()));
        }
    }
    if !(missing.is_empty() && unexpected.is_empty() && wrong.is_empty()) {
        return Err(CheckpointError::Mismatch { missing, unexpected, wrong_shape: wrong }.into());
    }
    for (name, h) in found {
        if kind_of(h.dtype).is_none() {
            bail!(
                "{}: tensor {name} has unsupported dtype {:?} (F32, BF16, F16 and F64 load)",
                h.file.display(),
                h.dtype
            );
        }
    }
    Ok(())
}

/// Strictly loads safetensors files into every variable of `vs` (names must match exactly).
pub fn load_weights(vs: &VarStore, files: &[PathBuf]) -> Result<()> {
    load_weights_renamed(vs, files, |n| n.to_string())
}

/// `load_weights` with file tensor names mapped onto VarStore names by `rename` first. Names,
/// shapes and dtypes are all checked (`check_headers`) before any data is copied; each copied
/// tensor is then checked for NaN/inf (`check_finite`).
pub fn load_weights_renamed(vs: &VarStore, files: &[PathBuf], rename: impl Fn(&str) -> String) -> Result<()> {
    let maps = map_files(files)?;
    let parsed = parse_files(files, &maps)?;
    let found = collect_headers(files, &parsed, &rename)?;
    let vars = vs.variables();
    let expected: Shapes = vars.iter().map(|(n, v)| (n.clone(), v.size())).collect();
    check_headers(&expected, &found)?;
    let index_of = |p: &Path| files.iter().position(|f| f == p).expect("a header's file is one of `files`");
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in names {
        let var = &vars[name];
        let h = &found[name];
        let file = &h.file;
        let view = parsed[index_of(file)]
            .tensor(&h.name)
            .with_context(|| format!("{}: reading {name}", file.display()))?;
        let kind = kind_of(h.dtype).expect("dtypes checked by check_headers");
        let src = Tensor::f_from_data_size(view.data(), &h.shape, kind)
            .with_context(|| format!("{}: converting {name}", file.display()))?;
        let mut dst = var.shallow_clone();
        tch::no_grad(|| dst.f_copy_(&src)).with_context(|| format!("copying {name} into the model"))?;
        check_finite(&dst, &src, name, file)?;
    }
    Ok(())
}

/// Fails on a NaN or infinite value, naming the tensor, its file and the first bad element: a
/// corrupt or diverged checkpoint otherwise loads and the sampler turns its NaN logits into
/// the top action bin. One `isfinite().all()` per tensor (a reduction, at load only).
fn check_finite(t: &Tensor, src: &Tensor, name: &str, file: &Path) -> Result<()> {
    if t.isfinite().all().int64_value(&[]) != 0 {
        return Ok(());
    }
    let bad = t.isfinite().logical_not().flatten(0, -1);
    let count = bad.sum(Kind::Int64).int64_value(&[]);
    // argmax of a 0/1 vector: the first bad element.
    let first = bad.to_kind(Kind::Int64).argmax(0, false).int64_value(&[]);
    let value = t.flatten(0, -1).double_value(&[first]);
    let mut at = vec![0i64; t.dim()];
    let mut rest = first;
    for (slot, &d) in at.iter_mut().zip(&t.size()).rev() {
        *slot = rest % d;
        rest /= d;
    }
    let how = if src.isfinite().all().int64_value(&[]) != 0 {
        format!(" after conversion from {:?} to {:?} (out of range)", src.kind(), t.kind())
    } else {
        String::new()
    };
    bail!(
        "{}: tensor {name} holds {count} non-finite value(s){how}; the first, {value}, at {at:?}",
        file.display()
    )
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
