//! Bad input is an `Err` naming what is wrong: never a panic, an abort, a hang or a large
//! allocation. Fixed-seed fuzzing of the config.json parser and of the checkpoint loader
//! (mutated configs, safetensors headers and bytes, shard indexes), then one test per check.
//!
//! "No large allocation" is measured with the kernel's peak resident set: before each case the
//! peak is reset (`5` into /proc/self/clear_refs) and after it `VmHWM` (/proc/self/status) may
//! exceed the resident set the case started with by at most `CASE_RSS_BOUND`. Unlike a timer
//! this catches a big allocation that is filled fast (a zeroed 4 GB model takes about a second)
//! and unlike an allocator hook it sees libtorch's allocations too. Where clear_refs cannot be
//! written, the growth of the (then only rising) peak is checked instead, which still catches
//! the case that crosses it. A watchdog aborts the run, naming the case, if one case takes
//! longer than `CASE_HANG_SECS` (a hang fails instead of stalling the test run). The tests of
//! this file run one at a time (a mutex), so that no other test's memory is counted.
mod common;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use openvla::checkpoint::{self, load, CheckpointError, LoadOptions, SaveOptions};
use openvla::config::OpenVlaConfig;
use openvla::{preprocess_images, OpenVla, PromptBatch, SampleOptions};
use serde_json::{json, Value};
use tch::{nn::VarStore, Device, Kind, Tensor};

/// Resident memory one case may add (the tiny checkpoint is 37 MB; the faults this guards
/// against allocate gigabytes).
const CASE_RSS_BOUND: u64 = 256 << 20;
/// Wall time one case may take (most take well under 10 ms) before it counts as a failure...
const CASE_SECS: f64 = 5.0;
/// ...and before the watchdog aborts the run as hung.
const CASE_HANG_SECS: u64 = 60;

static SERIAL: Mutex<()> = Mutex::new(());
/// One test at a time, on one libtorch thread: these models are small, and on a shared 2-core
/// machine spinning worker threads make run times erratic (see tests/model.rs).
fn serial() -> std::sync::MutexGuard<'static, ()> {
    let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    guard
}

// ---------------------------------------------------------------------------------------------
// Measuring a case.

fn status_bytes(key: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

/// The resident memory a closure added at its peak, and its wall time.
struct Meter {
    base: u64,
    started: Instant,
}

impl Meter {
    fn start() -> Meter {
        let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
        let base = if reset { status_bytes("VmRSS:") } else { status_bytes("VmHWM:") };
        Meter { base, started: Instant::now() }
    }
    fn grown(&self) -> u64 {
        status_bytes("VmHWM:").saturating_sub(self.base)
    }
    fn secs(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }
}

/// Aborts the process, naming the case, when one case runs past `CASE_HANG_SECS`.
struct Watchdog {
    label: Arc<Mutex<String>>,
    since: Arc<AtomicU64>,
    done: Arc<AtomicBool>,
    epoch: Instant,
}

impl Watchdog {
    fn new() -> Watchdog {
        let w = Watchdog {
            label: Arc::new(Mutex::new(String::new())),
            since: Arc::new(AtomicU64::new(0)),
            done: Arc::new(AtomicBool::new(false)),
            epoch: Instant::now(),
        };
        let (label, since, done, epoch) = (w.label.clone(), w.since.clone(), w.done.clone(), w.epoch);
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(200));
                let started = since.load(Ordering::Relaxed);
                if epoch.elapsed().as_secs().saturating_sub(started) > CASE_HANG_SECS {
                    eprintln!("case hung for over {CASE_HANG_SECS} s: {}", label.lock().unwrap());
                    std::process::abort();
                }
            }
        });
        w
    }
    fn case(&self, label: &str) {
        *self.label.lock().unwrap() = label.to_string();
        self.since.store(self.epoch.elapsed().as_secs(), Ordering::Relaxed);
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
    }
}

/// Runs fuzz cases, collecting every broken invariant (a panic, too much memory or time, or a
/// failed expectation) with the case's description.
struct Runner {
    watchdog: Watchdog,
    failures: Vec<String>,
    cases: usize,
    errors: usize,
}

impl Runner {
    fn new() -> Runner {
        Runner { watchdog: Watchdog::new(), failures: vec![], cases: 0, errors: 0 }
    }

    /// Runs `f` as case `label`: its result, or None if it panicked (recorded as a failure).
    fn run<T>(&mut self, label: &str, f: impl FnOnce() -> anyhow::Result<T>) -> Option<anyhow::Result<T>> {
        self.cases += 1;
        self.watchdog.case(label);
        let meter = Meter::start();
        let out = catch_unwind(AssertUnwindSafe(f));
        let (grown, secs) = (meter.grown(), meter.secs());
        if grown > CASE_RSS_BOUND {
            self.fail(label, &format!("resident memory grew by {} MB", grown >> 20));
        }
        if secs > CASE_SECS {
            self.fail(label, &format!("took {secs:.1} s"));
        }
        match out {
            Ok(r) => {
                self.errors += r.is_err() as usize;
                Some(r)
            }
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                self.fail(label, &format!("panicked: {msg}"));
                None
            }
        }
    }

    fn fail(&mut self, label: &str, what: &str) {
        self.failures.push(format!("{label}: {what}"));
    }

    fn finish(self, name: &str) {
        eprintln!("{name}: {} cases, {} errors, {} failures", self.cases, self.errors, self.failures.len());
        assert!(
            self.failures.is_empty(),
            "{name}: {} of {} cases broke an invariant; the first:\n{}",
            self.failures.len(),
            self.cases,
            self.failures.iter().take(15).cloned().collect::<Vec<_>>().join("\n")
        );
    }
}

// ---------------------------------------------------------------------------------------------
// A deterministic RNG and JSON mutations.

/// Fixed seeds (rand's ChaCha8): the same cases on every run and machine.
struct Rng(rand_chacha::ChaCha8Rng);

impl Rng {
    fn seeded(seed: u64) -> Self {
        Rng(rand::SeedableRng::seed_from_u64(seed))
    }
    fn next(&mut self) -> u64 {
        rand::RngCore::next_u64(&mut self.0)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn pick<'a, T>(&mut self, xs: &'a [T]) -> &'a T {
        &xs[self.below(xs.len())]
    }
    fn chance(&mut self, p: f64) -> bool {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
}

#[derive(Clone, Debug)]
enum Seg {
    Key(String),
    Idx(usize),
}

fn path_text(path: &[Seg]) -> String {
    path.iter()
        .map(|s| match s {
            Seg::Key(k) => format!(".{k}"),
            Seg::Idx(i) => format!("[{i}]"),
        })
        .collect()
}

/// Every node's path (the root excluded).
fn paths(v: &Value, prefix: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
    let children: Vec<(Seg, &Value)> = match v {
        Value::Object(m) => m.iter().map(|(k, c)| (Seg::Key(k.clone()), c)).collect(),
        Value::Array(a) => a.iter().enumerate().map(|(i, c)| (Seg::Idx(i), c)).collect(),
        _ => vec![],
    };
    for (seg, child) in children {
        prefix.push(seg);
        out.push(prefix.clone());
        paths(child, prefix, out);
        prefix.pop();
    }
}

fn get_mut<'a>(v: &'a mut Value, path: &[Seg]) -> Option<&'a mut Value> {
    path.iter().try_fold(v, |v, seg| match seg {
        Seg::Key(k) => v.get_mut(k.as_str()),
        Seg::Idx(i) => v.get_mut(*i),
    })
}

/// Numbers that break sizes and ids: zero, signs, off-by-ones around the real values,
/// overflowing magnitudes, fractions.
fn interesting_number(rng: &mut Rng) -> Value {
    let ints: [i64; 24] = [
        0,
        -1,
        -128,
        1,
        2,
        3,
        5,
        7,
        255,
        256,
        257,
        31743,
        31999,
        32000,
        32064,
        65536,
        65537,
        100_000,
        1_000_000,
        1_000_000_000,
        1_000_000_000_000,
        i64::MAX,
        i64::MIN,
        1 << 31,
    ];
    match rng.below(5) {
        0..=2 => json!(*rng.pick(&ints)),
        3 => json!(*rng.pick(&[u64::MAX, 1u64 << 63, 1u64 << 32])),
        _ => json!(*rng.pick(&[0.5, -0.0, 1e-300, 1e300, 2.5, -7.25, f64::MAX])),
    }
}

fn other_type(rng: &mut Rng) -> Value {
    rng.pick(&[
        json!("x"),
        json!(""),
        Value::Null,
        json!(true),
        json!(false),
        json!([]),
        json!({}),
        json!([1, 2]),
        json!({"a": 1}),
        json!("128"),
    ])
    .clone()
}

/// One random mutation of `v` (numbers preferred, as sizes and ids are); returns what it did.
fn mutate_json(rng: &mut Rng, v: &mut Value) -> String {
    let mut all = vec![];
    paths(v, &mut vec![], &mut all);
    if all.is_empty() {
        *v = other_type(rng);
        return "root replaced".into();
    }
    let numeric: Vec<&Vec<Seg>> =
        all.iter().filter(|p| v.pointer(&pointer(p)).is_some_and(Value::is_number)).collect();
    let path = if !numeric.is_empty() && rng.chance(0.6) {
        rng.pick(&numeric).to_vec()
    } else {
        rng.pick(&all).clone()
    };
    let at = path_text(&path);
    let node = get_mut(v, &path).expect("a listed path");
    match rng.below(6) {
        0 | 1 => {
            let n = interesting_number(rng);
            let d = format!("{at} = {n}");
            *node = n;
            d
        }
        2 => {
            let n = match node.as_f64() {
                Some(x) => {
                    let f = *rng.pick(&[-1.0, 10.0, 1000.0, 1e6, 1e12, 0.5, 2.0]);
                    let y = x * f;
                    if node.is_i64() && y.abs() < 9e18 {
                        json!(y as i64)
                    } else {
                        json!(y)
                    }
                }
                None => interesting_number(rng),
            };
            let d = format!("{at} scaled to {n}");
            *node = n;
            d
        }
        3 => {
            let n = other_type(rng);
            let d = format!("{at} = {n} (type)");
            *node = n;
            d
        }
        4 => {
            let (last, parent) = path.split_last().unwrap();
            let parent = get_mut(v, parent).unwrap();
            match (parent, last) {
                (Value::Object(m), Seg::Key(k)) => {
                    m.remove(k);
                }
                (Value::Array(a), Seg::Idx(i)) => {
                    a.remove(*i);
                }
                _ => {}
            }
            format!("{at} removed")
        }
        _ => match node {
            Value::Array(a) => {
                if rng.chance(0.5) {
                    a.clear();
                    format!("{at} emptied")
                } else {
                    let dup = a.last().cloned().unwrap_or(json!(1));
                    a.push(dup);
                    format!("{at} extended")
                }
            }
            Value::Object(m) => {
                m.insert("unexpected_key".into(), interesting_number(rng));
                format!("{at}.unexpected_key added")
            }
            _ => {
                *node = Value::Null;
                format!("{at} = null")
            }
        },
    }
}

fn pointer(path: &[Seg]) -> String {
    path.iter()
        .map(|s| match s {
            Seg::Key(k) => format!("/{}", k.replace('~', "~0").replace('/', "~1")),
            Seg::Idx(i) => format!("/{i}"),
        })
        .collect()
}

/// 1-3 JSON mutations, or a text-level one (truncation, a stray byte, a repeated key).
fn mutated_config_text(rng: &mut Rng, base: &Value) -> (String, String) {
    let mut v = base.clone();
    if rng.chance(0.1) {
        let text = serde_json::to_string_pretty(&v).unwrap();
        let mut bytes = text.into_bytes();
        let d = match rng.below(3) {
            0 => {
                let n = rng.below(bytes.len());
                bytes.truncate(n);
                format!("truncated at byte {n}")
            }
            1 => {
                let i = rng.below(bytes.len());
                bytes[i] = *rng.pick(b"{}[]\",:-0123456789.eax \n\\");
                format!("byte {i} replaced")
            }
            _ => {
                let s = String::from_utf8(bytes).unwrap().replacen("{", "{\"text_config\": 5, ", 1);
                bytes = s.into_bytes();
                "a repeated key".into()
            }
        };
        return (String::from_utf8_lossy(&bytes).into_owned(), d);
    }
    let k = 1 + rng.below(3);
    let d: Vec<String> = (0..k).map(|_| mutate_json(rng, &mut v)).collect();
    (v.to_string(), d.join("; "))
}

/// Edge values tried at every numeric key in turn.
fn edge_values() -> Vec<Value> {
    vec![
        json!(0),
        json!(-1),
        json!(1),
        json!(2),
        json!(3),
        json!(5),
        json!(255),
        json!(257),
        json!(32000),
        json!(65537),
        json!(1_000_000_000),
        json!(1_000_000_000_000i64),
        json!(i64::MAX),
        json!(i64::MIN),
        json!(u64::MAX),
        json!(0.5),
        json!(-0.0),
        json!(1e300),
    ]
}

/// Systematic single mutations: every numeric key set to each edge value, every key removed,
/// every key given a string and a null (what random mutations reach only by luck).
fn systematic_config_texts(base: &Value) -> Vec<(String, String)> {
    let mut all = vec![];
    paths(base, &mut vec![], &mut all);
    let mut out = vec![];
    for path in &all {
        let at = path_text(path);
        let mut edit = |what: String, f: &dyn Fn(&mut Value)| {
            let mut v = base.clone();
            f(&mut v);
            out.push((v.to_string(), what));
        };
        if base.pointer(&pointer(path)).is_some_and(Value::is_number) {
            for e in edge_values() {
                edit(format!("{at} = {e}"), &|v| *get_mut(v, path).unwrap() = e.clone());
            }
        }
        for e in [json!("x"), Value::Null] {
            edit(format!("{at} = {e}"), &|v| *get_mut(v, path).unwrap() = e.clone());
        }
        edit(format!("{at} removed"), &|v| {
            let (last, parent) = path.split_last().unwrap();
            match (get_mut(v, parent).unwrap(), last) {
                (Value::Object(m), Seg::Key(k)) => {
                    m.remove(k);
                }
                (Value::Array(a), Seg::Idx(i)) => {
                    a.remove(*i);
                }
                _ => {}
            }
        });
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Small checkpoints.

/// The built-in `tiny` config shrunk further (16 px, 4 patches, 1 LLM layer of 32, a 512-row
/// vocabulary with PAD at 320 and the 256 action ids below it): a ~200 KB checkpoint, so that
/// thousands of loads and rewrites take seconds. Without tokenizer.json (its ids need the full
/// 32064 rows).
fn nano_config() -> OpenVlaConfig {
    let mut c = OpenVlaConfig::builtin("tiny").unwrap();
    c.image_sizes = vec![16, 16];
    let vc = c.vision_config.as_mut().unwrap();
    for (d, w) in [(vc.featurizer.as_mut().unwrap(), 16), (vc.fused_featurizer.as_mut().unwrap(), 24)] {
        d.width = w;
        d.depth = 2;
        d.heads = 2;
        d.mlp_dim = 2 * w;
        d.patch_size = 8;
        d.num_registers = d.num_registers.min(2);
    }
    let t = &mut c.text_config;
    t.hidden_size = 32;
    t.intermediate_size = 64;
    t.num_hidden_layers = 1;
    t.num_attention_heads = 4;
    t.num_key_value_heads = Some(2);
    t.vocab_size = 512;
    t.pad_token_id = Some(320);
    c.pad_token_id = 320;
    c.validate().unwrap();
    c
}

fn nano_checkpoint(dir: &Path, shard_bytes: Option<usize>) {
    let c = nano_config();
    checkpoint::init_random_with_seed(&c, dir, 3).unwrap();
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    if shard_bytes.is_some() {
        let ck = load(dir, LoadOptions::default()).unwrap();
        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        checkpoint::save(dir, &ck.vs, &c, None, SaveOptions { kind: None, max_shard_bytes: shard_bytes })
            .unwrap();
    }
}

/// The built-in tiny checkpoint (with tokenizer), written once per run under Cargo's
/// per-target temporary folder and loaded fresh by each test.
fn tiny_checkpoint() -> openvla::Checkpoint {
    static DIR: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("robustness-tiny");
        let _ = std::fs::remove_dir_all(&dir);
        checkpoint::init_random_with_seed(&OpenVlaConfig::builtin("tiny").unwrap(), &dir, 1).unwrap();
        dir
    });
    load(dir, LoadOptions::default()).unwrap()
}

fn err_text<T>(r: anyhow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

fn numel(shapes: &openvla::layers::Shapes) -> i128 {
    shapes.values().map(|s| s.iter().map(|&d| d as i128).product::<i128>()).sum()
}

fn varstore_shapes(c: &OpenVlaConfig) -> openvla::layers::Shapes {
    let vs = VarStore::new(Device::Cpu);
    OpenVla::new(&vs.root(), c, openvla::layers::WeightInit::Zeros).unwrap();
    vs.variables().into_iter().map(|(n, t)| (n, t.size())).collect()
}

// ---------------------------------------------------------------------------------------------
// Fuzzing.

/// Mutated config.json texts of the released 7B config and of a small one (every key with each
/// edge value, removed or retyped, then 3000 random 1-3-fold mutations): each parse
/// is an `Err`, or a config whose derived sizes are consistent: `num_parameters` equals the
/// elements of `OpenVla::tensor_shapes` (computed in i128, so an overflow would show), and for
/// small ones the shapes are exactly the variables `OpenVla::new` creates.
#[test]
fn fuzz_config_parser() {
    let _g = serial();
    let bases = [
        serde_json::from_str::<Value>(openvla::config::OPENVLA_7B_JSON).unwrap(),
        serde_json::from_str::<Value>(&nano_config().to_json_string().unwrap()).unwrap(),
    ];
    let mut rng = Rng::seeded(0x5EED_C0F1);
    let mut runner = Runner::new();
    let (mut accepted, mut built) = (0, 0);
    let mut cases: Vec<(String, String)> = bases.iter().flat_map(systematic_config_texts).collect();
    let systematic = cases.len();
    for case in 0..3000 {
        cases.push(mutated_config_text(&mut rng, &bases[(case % 4 != 0) as usize]));
    }
    for (case, (text, what)) in cases.iter().enumerate() {
        let label = format!("config case {case} ({what})");
        let r = runner.run(&label, || {
            let c = OpenVlaConfig::from_json_str(text)?;
            let shapes = OpenVla::tensor_shapes(&c)?;
            let n = c.num_parameters()?;
            c.activated_parameters(20)?;
            Ok((c, shapes, n))
        });
        let Some(Ok((c, shapes, n))) = r else { continue };
        accepted += 1;
        if numel(&shapes) != n as i128 {
            runner
                .fail(&label, &format!("num_parameters {n} != {} elements in tensor_shapes", numel(&shapes)));
        }
        if n < 3_000_000 && built < 150 {
            built += 1;
            if runner.run(&label, || Ok(varstore_shapes(&c))).is_some_and(|s| s.unwrap() != shapes) {
                runner.fail(&label, "tensor_shapes differs from the VarStore of OpenVla::new");
            }
        }
    }
    eprintln!("{} cases ({systematic} systematic), {accepted} accepted, {built} built", cases.len());
    // Both outcomes must be exercised, or the mutations test nothing.
    assert!(accepted > 300 && runner.errors > 1500, "accepted {accepted}, errors {}", runner.errors);
    runner.finish("fuzz_config_parser");
}

/// The loader on mutated inputs, a nano checkpoint each time:
/// - mutated config.json files (each key systematically, then 300 random mutations): `load`
///   succeeds exactly when the config is valid and implies the checkpoint's own shapes, and
///   never builds a model for one that does not;
/// - 1000 mutated model.safetensors files (truncated, wrong length prefix, mutated header
///   entries: dtype, shape, offsets, names; stray header bytes; data cut or extended; a NaN
///   written into a tensor): an `Err` (or, for a harmless change, a load whose tensors are all
///   finite), never a panic;
/// - 300 mutated shard indexes (paths escaping the folder, absolute paths, other shards, bad
///   types, removed or invented entries, repeated keys): always an `Err`.
#[test]
fn fuzz_checkpoint_loader() {
    let _g = serial();
    let root = tempdir();
    let good = root.path().join("good");
    nano_checkpoint(&good, None);
    let config_text = std::fs::read_to_string(good.join("config.json")).unwrap();
    let weights = std::fs::read(good.join("model.safetensors")).unwrap();
    let base_config: Value = serde_json::from_str(&config_text).unwrap();
    let base_shapes = OpenVla::tensor_shapes(&nano_config()).unwrap();
    let case_dir = root.path().join("case");
    std::fs::create_dir_all(&case_dir).unwrap();
    let mut rng = Rng::seeded(0xC4EC_4901);
    let mut runner = Runner::new();

    // Mutated config.json against good weights.
    let phase = Instant::now();
    std::fs::write(case_dir.join("model.safetensors"), &weights).unwrap();
    let mut loaded = 0;
    // (norm_stats values never change a shape: the parser fuzz covers them, and skipping them
    // here saves ~300 full loads.)
    let mut cases: Vec<(String, String)> = systematic_config_texts(&base_config)
        .into_iter()
        .filter(|(_, what)| !what.starts_with(".norm_stats"))
        .collect();
    for _ in 0..300 {
        cases.push(mutated_config_text(&mut rng, &base_config));
    }
    for (case, (text, what)) in cases.into_iter().enumerate() {
        std::fs::write(case_dir.join("config.json"), &text).unwrap();
        let label = format!("loader config case {case} ({what})");
        let valid = OpenVlaConfig::from_json_str(&text).ok().and_then(|c| OpenVla::tensor_shapes(&c).ok());
        let Some(r) = runner.run(&label, || load(&case_dir, LoadOptions::default())) else { continue };
        let expect_ok = valid.as_ref() == Some(&base_shapes);
        loaded += r.is_ok() as usize;
        if r.is_ok() != expect_ok {
            runner.fail(
                &label,
                &format!("load gave {:?}, expected ok = {expect_ok}", r.err().map(|e| format!("{e:#}"))),
            );
        }
    }
    assert!(
        loaded > 50,
        "only {loaded} mutated configs loaded: the mutations are too destructive to test Ok"
    );
    eprintln!("config.json: {} cases, {loaded} loaded, {:.1} s", runner.cases, phase.elapsed().as_secs_f64());
    let phase = Instant::now();

    // Mutated safetensors files against the good config.
    std::fs::write(case_dir.join("config.json"), &config_text).unwrap();
    for case in 0..1000 {
        let (bytes, what, must_fail) = mutated_safetensors(&mut rng, &weights);
        std::fs::write(case_dir.join("model.safetensors"), &bytes).unwrap();
        let label = format!("header case {case} ({what})");
        let Some(r) = runner.run(&label, || load(&case_dir, LoadOptions::default())) else { continue };
        match r {
            Ok(ck) => {
                if must_fail {
                    runner.fail(&label, "loaded, but this mutation must be an error");
                }
                for (name, t) in ck.vs.variables() {
                    if t.isfinite().all().int64_value(&[]) == 0 {
                        runner.fail(&label, &format!("loaded a non-finite {name}"));
                    }
                }
            }
            Err(e) => {
                let msg = format!("{e:#}");
                if !(msg.contains("model.safetensors") || e.downcast_ref::<CheckpointError>().is_some()) {
                    runner.fail(&label, &format!("the error does not name the file: {msg}"));
                }
            }
        }
    }

    eprintln!("model.safetensors: {:.1} s", phase.elapsed().as_secs_f64());
    let phase = Instant::now();
    // Mutated shard indexes.
    let sharded = root.path().join("sharded");
    nano_checkpoint(&sharded, Some(64 << 10));
    let index_text = std::fs::read_to_string(sharded.join(checkpoint::INDEX_FILE)).unwrap();
    let index: Value = serde_json::from_str(&index_text).unwrap();
    let shards: Vec<String> = {
        let mut s: Vec<String> = index["weight_map"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_str().unwrap().to_string())
            .collect();
        s.sort();
        s.dedup();
        s
    };
    assert!(shards.len() >= 3, "{shards:?}");
    // A valid shard outside the folder: an index that reaches it must still be refused.
    std::fs::copy(sharded.join(&shards[0]), root.path().join("outside.safetensors")).unwrap();
    load(&sharded, LoadOptions::default()).expect("the unmutated sharded checkpoint loads");
    for case in 0..300 {
        let (text, what) = mutated_index(&mut rng, &index, &shards, root.path());
        std::fs::write(sharded.join(checkpoint::INDEX_FILE), &text).unwrap();
        let label = format!("index case {case} ({what})");
        if let Some(Ok(_)) = runner.run(&label, || load(&sharded, LoadOptions::default())) {
            runner.fail(&label, "a bad index loaded");
        }
    }
    eprintln!("index: {:.1} s", phase.elapsed().as_secs_f64());
    runner.finish("fuzz_checkpoint_loader");
}

/// A mutated copy of a safetensors file, what was done, and whether it must fail to load.
fn mutated_safetensors(rng: &mut Rng, bytes: &[u8]) -> (Vec<u8>, String, bool) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    let names: Vec<String> =
        header.as_object().unwrap().keys().filter(|k| *k != "__metadata__").cloned().collect();
    let assemble = |h: &Value, pad: bool, data: &[u8]| {
        let mut hb = serde_json::to_vec(h).unwrap();
        while pad && !hb.len().is_multiple_of(8) {
            hb.push(b' ');
        }
        let mut out = (hb.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&hb);
        out.extend_from_slice(data);
        out
    };
    match rng.below(7) {
        0 => {
            let len = rng.below(bytes.len());
            (bytes[..len].to_vec(), format!("truncated to {len} bytes"), true)
        }
        1 => {
            let len = bytes.len() as u64;
            let p = *rng.pick(&[
                0,
                1,
                7,
                8,
                n as u64 - 1,
                n as u64 + 1,
                n as u64 + 8,
                len - 8,
                len,
                u64::MAX,
                1 << 63,
                100_000_001,
            ]);
            let mut out = bytes.to_vec();
            out[..8].copy_from_slice(&p.to_le_bytes());
            (out, format!("header length {p} (is {n})"), true)
        }
        2 | 3 => {
            let mut h = header.clone();
            let name = rng.pick(&names).clone();
            let entry = h.get_mut(&name).unwrap();
            let offsets: Vec<u64> = serde_json::from_value(entry["data_offsets"].clone()).unwrap();
            let shape: Vec<u64> = serde_json::from_value(entry["shape"].clone()).unwrap();
            let (what, must_fail) = match rng.below(10) {
                0 => {
                    let d = rng.pick(&[
                        "F16", "BF16", "F64", "I64", "I32", "U8", "BOOL", "I8", "F8_E4M3", "C64", "Q4", "",
                        "f32",
                    ]);
                    entry["dtype"] = json!(d);
                    (format!("{name} dtype {d}"), true)
                }
                1 => {
                    let mut s = shape.clone();
                    match rng.below(4) {
                        0 => {
                            s.pop();
                        }
                        1 => s.push(1),
                        2 => s.reverse(),
                        _ => s.insert(0, 2),
                    }
                    let changes = s.iter().product::<u64>() != shape.iter().product::<u64>() || s != shape;
                    entry["shape"] = json!(s);
                    // A reshape of the same size (e.g. [n] -> [n, 1]) is still the wrong shape.
                    (format!("{name} shape {s:?}"), changes)
                }
                2 => {
                    let s = rng
                        .pick(&[
                            vec![1u64 << 63, 0],
                            vec![u64::MAX],
                            vec![0],
                            vec![],
                            vec![1 << 62, 1 << 62],
                            vec![u64::MAX, 0, 5],
                        ])
                        .clone();
                    entry["shape"] = json!(s);
                    (format!("{name} shape {s:?}"), true)
                }
                3 => {
                    let (s, e) = (offsets[0], offsets[1]);
                    let o = rng
                        .pick(&[
                            vec![s + 1, e],
                            vec![s, e + 1],
                            vec![e, s],
                            vec![0, 0],
                            vec![s, u64::MAX],
                            vec![s.wrapping_sub(1), e],
                            vec![s],
                            vec![s, e, e],
                        ])
                        .clone();
                    entry["data_offsets"] = json!(o);
                    (format!("{name} offsets {o:?}"), true)
                }
                4 => {
                    h.as_object_mut().unwrap().remove(&name);
                    (format!("{name} removed"), true)
                }
                5 => {
                    let e = h.as_object_mut().unwrap().remove(&name).unwrap();
                    h[format!("{name}.renamed")] = e;
                    (format!("{name} renamed"), true)
                }
                6 => {
                    let other = rng.pick(&names).clone();
                    let o = h[&other]["data_offsets"].clone();
                    h[&name]["data_offsets"] = o;
                    (format!("{name} given the offsets of {other}"), other != name)
                }
                7 => {
                    h["__metadata__"] = rng
                        .pick(&[
                            json!({"format": 5}),
                            json!([1]),
                            json!("pt"),
                            json!({"format": "np", "extra": "x"}),
                        ])
                        .clone();
                    let harmless = h["__metadata__"].get("extra").is_some();
                    (format!("metadata {}", h["__metadata__"]), !harmless)
                }
                8 => {
                    let e = h[&name].clone();
                    h[format!("{name}.copy")] = e;
                    (format!("{name} listed twice"), true)
                }
                _ => {
                    entry["shape"] = json!(["a"]);
                    (format!("{name} shape of strings"), true)
                }
            };
            let pad = rng.chance(0.7);
            (assemble(&h, pad, data), what, must_fail)
        }
        4 => {
            let mut out = bytes.to_vec();
            let k = 1 + rng.below(8);
            for _ in 0..k {
                let i = 8 + rng.below(n);
                out[i] =
                    if rng.chance(0.5) { *rng.pick(b"{}[]\",:0123456789 eE.-") } else { rng.next() as u8 };
            }
            (out, format!("{k} header bytes replaced"), false)
        }
        5 => {
            let mut out = bytes.to_vec();
            let k = 1 + rng.below(64);
            let what = if rng.chance(0.5) {
                out.extend(std::iter::repeat_n(0u8, k));
                format!("{k} bytes appended")
            } else {
                out.truncate(out.len() - k);
                format!("{k} bytes cut")
            };
            (out, what, true)
        }
        _ => {
            // A NaN or inf in a tensor's first element: the load must name it.
            let name = rng.pick(&names).clone();
            let start = header[&name]["data_offsets"][0].as_u64().unwrap() as usize;
            let end = header[&name]["data_offsets"][1].as_u64().unwrap() as usize;
            let mut out = bytes.to_vec();
            let v = *rng.pick(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY]);
            let at = 8 + n + start + 4 * rng.below((end - start) / 4);
            out[at..at + 4].copy_from_slice(&v.to_le_bytes());
            (out, format!("{v} written into {name}"), true)
        }
    }
}

/// A mutated shard index (text) and what was done; every mutation makes it wrong.
fn mutated_index(rng: &mut Rng, index: &Value, shards: &[String], root: &Path) -> (String, String) {
    let mut v = index.clone();
    let names: Vec<String> = v["weight_map"].as_object().unwrap().keys().cloned().collect();
    let name = rng.pick(&names).clone();
    let outside_abs = root.join("outside.safetensors").display().to_string();
    let what = match rng.below(9) {
        0 | 1 => {
            let bad = rng
                .pick(&[
                    "../outside.safetensors".to_string(),
                    outside_abs.clone(),
                    "".into(),
                    ".".into(),
                    "..".into(),
                    "./".into(),
                    format!("sub/../../{}", "outside.safetensors"),
                    format!("./{}", shards[0]),
                    format!("{}/", shards[0]),
                    "/dev/zero".into(),
                    "/proc/self/mem".into(),
                    "missing.safetensors".into(),
                ])
                .clone();
            v["weight_map"][&name] = json!(bad);
            format!("{name} -> {bad:?}")
        }
        2 => {
            let current = v["weight_map"][&name].as_str().unwrap().to_string();
            let other = shards.iter().find(|s| **s != current).unwrap().clone();
            v["weight_map"][&name] = json!(other);
            format!("{name} -> another shard {other}")
        }
        3 => {
            let bad = other_type(rng);
            v["weight_map"][&name] = bad.clone();
            format!("{name} -> {bad}")
        }
        4 => {
            v["weight_map"].as_object_mut().unwrap().remove(&name);
            format!("{name} unlisted")
        }
        5 => {
            v["weight_map"]["language_model.model.layers.7.mlp.up_proj.weight"] = json!(shards[0]);
            "an invented tensor listed".into()
        }
        6 => {
            let bad = rng.pick(&[json!([]), json!("x"), Value::Null, json!({}), json!([["a", "b"]])]).clone();
            v["weight_map"] = bad.clone();
            format!("weight_map = {bad}")
        }
        7 => {
            v.as_object_mut().unwrap().remove("weight_map");
            "no weight_map".into()
        }
        _ => {
            // The same tensor listed twice, for two shards (a JSON object with a repeated key).
            let current = v["weight_map"][&name].as_str().unwrap().to_string();
            let other = shards.iter().find(|s| **s != current).unwrap().clone();
            let text = v.to_string();
            let dup =
                text.replacen("\"weight_map\":{", &format!("\"weight_map\":{{\"{name}\":\"{other}\","), 1);
            assert_ne!(dup, text);
            return (dup, format!("{name} listed for {current} and {other}"));
        }
    };
    (v.to_string(), what)
}

// ---------------------------------------------------------------------------------------------
// 1. config.json values.

/// `base` with the key at `pointer` (a JSON pointer) set to `value`, added if absent.
fn with(base: &str, pointer: &str, value: Value) -> String {
    let mut v: Value = serde_json::from_str(base).unwrap();
    let (parent, key) = pointer.rsplit_once('/').unwrap();
    let parent = v.pointer_mut(parent).unwrap_or_else(|| panic!("{pointer}"));
    match parent {
        Value::Object(m) => {
            m.insert(key.to_string(), value);
        }
        Value::Array(a) => a[key.parse::<usize>().unwrap()] = value,
        _ => panic!("{pointer}"),
    }
    v.to_string()
}

/// Each bad value a user reported is an error naming its key and value.
#[test]
fn bad_config_values_name_the_key_and_value() {
    let _g = serial();
    let base = openvla::config::OPENVLA_7B_JSON;
    let tiny = OpenVlaConfig::builtin("tiny").unwrap().to_json_string().unwrap();
    let cases: Vec<(String, &str)> = vec![
        (with(base, "/text_config/hidden_size", json!(-128)), "text_config.hidden_size = -128"),
        (with(&tiny, "/text_config/hidden_size", json!(-128)), "text_config.hidden_size = -128"),
        (
            with(&tiny, "/text_config/hidden_size", json!(1_000_000_000)),
            "text_config.hidden_size = 1000000000",
        ),
        (
            with(base, "/text_config/vocab_size", json!(1_000_000_000_000i64)),
            "text_config.vocab_size = 1000000000000",
        ),
        (with(base, "/image_sizes", json!([1_000_000, 1_000_000])), "image_sizes[0] = 1000000"),
        (with(base, "/n_action_bins", json!(0)), "n_action_bins = 0"),
        (with(base, "/n_action_bins", json!(100_000)), "n_action_bins = 100000"),
        (with(base, "/pad_token_id", json!(5)), "pad_token_id = 5"),
        (with(base, "/pad_token_id", json!(32064)), "pad_token_id = 32064"),
        (with(base, "/pad_token_id", json!(-1)), "pad_token_id = -1"),
        (with(&tiny, "/text_config/num_attention_heads", json!(3)), "hidden_size 128 / heads 3"),
        (with(&tiny, "/text_config/num_attention_heads", json!(0)), "text_config.num_attention_heads = 0"),
        (with(&tiny, "/text_config/num_key_value_heads", json!(0)), "text_config.num_key_value_heads = 0"),
        (with(&tiny, "/text_config/num_key_value_heads", json!(3)), "heads 4 / kv heads 3"),
        (with(&tiny, "/text_config/num_hidden_layers", json!(0)), "text_config.num_hidden_layers = 0"),
        (with(&tiny, "/text_config/intermediate_size", json!(-1)), "text_config.intermediate_size = -1"),
        (
            with(&tiny, "/text_config/max_position_embeddings", json!(0)),
            "text_config.max_position_embeddings = 0",
        ),
        (with(&tiny, "/text_config/max_position_embeddings", json!(60)), "max_position_embeddings = 60"),
        (with(&tiny, "/text_config/rms_norm_eps", json!(0.0)), "text_config.rms_norm_eps = 0"),
        (with(&tiny, "/text_config/rope_theta", json!(-1.0)), "text_config.rope_theta = -1"),
        (with(&tiny, "/text_config/bos_token_id", json!(40000)), "text_config.bos_token_id = 40000"),
        (
            with(&tiny, "/text_config/eos_token_id", json!(31800)),
            "text_config.eos_token_id = 31800 falls inside",
        ),
        (with(&tiny, "/text_config/pad_token_id", json!(99999)), "text_config.pad_token_id = 99999"),
        (with(&tiny, "/text_config/hidden_act", json!("gelu")), "hidden_act `gelu`"),
        (with(&tiny, "/vision_config/featurizer/width", json!(0)), "vision_config.featurizer.width = 0"),
        (with(&tiny, "/vision_config/featurizer/heads", json!(0)), "vision_config.featurizer.heads = 0"),
        (with(&tiny, "/vision_config/featurizer/depth", json!(0)), "vision_config.featurizer.depth = 0"),
        (
            with(&tiny, "/vision_config/fused_featurizer/patch_size", json!(-8)),
            "vision_config.fused_featurizer.patch_size = -8",
        ),
        (
            with(
                &with(&tiny, "/vision_config/featurizer/patch_size", json!(1)),
                "/vision_config/fused_featurizer/patch_size",
                json!(1),
            ),
            "give 4096 patches, more than text_config.max_position_embeddings = 2048",
        ),
        (
            with(&tiny, "/vision_config/featurizer/num_registers", json!(-4)),
            "vision_config.featurizer.num_registers = -4",
        ),
        (with(&tiny, "/image_sizes", json!([-64, -64])), "image_sizes[0] = -64"),
        (
            with(&tiny, "/norm_stats/identity/action/q99", json!([1.0, 1.0])),
            "norm_stats.identity.action: q01 has 7 values, q99 2",
        ),
        (with(base, "/pad_to_multiple_of", json!(-64)), "pad_to_multiple_of = -64"),
        // Wrong types and missing keys name the key (serde_path_to_error).
        (
            with(&tiny, "/text_config/hidden_size", json!("128")),
            "text_config.hidden_size: invalid type: string",
        ),
        (with(base, "/image_sizes", json!([224, "x"])), "image_sizes[1]: invalid type"),
        (with(base, "/n_action_bins", json!(2.5)), "n_action_bins: invalid type: floating point"),
        (with(base, "/text_config/vocab_size", json!(1e30)), "text_config.vocab_size: invalid type"),
        (base.replace("\"timm_model_ids\"", "\"timm_ids\""), "missing field `timm_model_ids`"),
    ];
    for (text, want) in &cases {
        let err = err_text(OpenVlaConfig::from_json_str(text));
        assert!(err.contains(want), "expected {want:?} in: {err}");
    }
    // ... and a file's error names the file.
    let dir = tempdir();
    let p = dir.path().join("config.json");
    std::fs::write(&p, &cases[5].0).unwrap();
    let err = err_text(OpenVlaConfig::from_file(&p));
    assert!(err.contains(&p.display().to_string()) && err.contains("n_action_bins = 0"), "{err}");
    // The valid configs stay valid.
    for name in openvla::config::BUILTIN_NAMES {
        OpenVlaConfig::builtin(name).unwrap().validate().unwrap();
    }
    OpenVlaConfig::from_json_str(&tiny).unwrap();
}

// ---------------------------------------------------------------------------------------------
// 2. Headers against the config before the model is built.

/// `tensor_shapes` lists exactly the variables `OpenVla::new` makes, for the layouts a config
/// can ask for (fused or not, GQA or not, tied embeddings, attention biases, registers).
#[test]
fn tensor_shapes_match_the_model_variables() {
    let _g = serial();
    let mut configs = vec![
        OpenVlaConfig::builtin("tiny").unwrap(),
        OpenVlaConfig::builtin("tiny-224").unwrap(),
        nano_config(),
    ];
    let mut c = nano_config();
    c.use_fused_vision_backbone = false;
    configs.push(c);
    let mut c = nano_config();
    c.text_config.tie_word_embeddings = true;
    c.text_config.attention_bias = true;
    c.text_config.num_key_value_heads = None;
    configs.push(c);
    let mut c = nano_config();
    let vc = c.vision_config.as_mut().unwrap();
    vc.featurizer.as_mut().unwrap().num_registers = 0;
    vc.featurizer.as_mut().unwrap().class_token = false;
    vc.fused_featurizer.as_mut().unwrap().layer_scale = true;
    vc.fused_featurizer.as_mut().unwrap().attn_pool = false;
    configs.push(c);
    for c in &configs {
        let shapes = OpenVla::tensor_shapes(c).unwrap();
        assert_eq!(shapes, varstore_shapes(c), "{}", c.vision_backbone_id);
        assert_eq!(numel(&shapes), c.num_parameters().unwrap() as i128);
    }
}

/// A reported case: `hidden_size` 8192 against the tiny checkpoint (37 MB) used to build a
/// 4 GB model before the mismatch; now the headers are compared first, naming the tensors.
#[test]
fn a_config_that_disagrees_with_the_weights_allocates_nothing() {
    let _g = serial();
    let dir = tempdir();
    let ck = tiny_checkpoint();
    for f in ["model.safetensors", "tokenizer.json"] {
        std::fs::copy(ck.dir.join(f), dir.path().join(f)).unwrap();
    }
    drop(ck);
    let mut c = OpenVlaConfig::builtin("tiny").unwrap();
    c.text_config.hidden_size = 8192;
    std::fs::write(dir.path().join("config.json"), c.to_json_string().unwrap()).unwrap();
    let meter = Meter::start();
    let r = load(dir.path(), LoadOptions::default());
    let (grown, secs) = (meter.grown(), meter.secs());
    assert!(grown < 64 << 20, "the failed load grew the resident set by {} MB", grown >> 20);
    assert!(secs < 5.0, "{secs} s");
    let e = r.err().expect("a mismatch");
    let msg = format!("{e:#}");
    assert!(e.downcast_ref::<CheckpointError>().is_some(), "{msg}");
    assert!(msg.contains("config.json") && msg.contains(&dir.path().display().to_string()), "{msg}");
    assert!(
        msg.contains("wrong shape language_model.model.embed_tokens.weight: expected [32064, 8192], found [32064, 128]"),
        "{msg}"
    );
}

/// Header faults the fuzzer meets at random, each checked once by name.
#[test]
fn bad_headers_are_errors_naming_tensor_and_file() {
    let _g = serial();
    let dir = tempdir();
    nano_checkpoint(dir.path(), None);
    let file = dir.path().join("model.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let rewrite = |h: &Value| {
        let hb = serde_json::to_vec(h).unwrap();
        let mut out = (hb.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&hb);
        out.extend_from_slice(&bytes[8 + n..]);
        std::fs::write(&file, out).unwrap();
    };
    let name = "projector.fc1.bias";
    // A dimension beyond i64 next to a zero one: zero bytes, so safetensors accepts it. Its
    // bytes are cut out of the data and every later tensor's offsets move down.
    let (s, e) = (
        header[name]["data_offsets"][0].as_u64().unwrap(),
        header[name]["data_offsets"][1].as_u64().unwrap(),
    );
    let mut h = header.clone();
    for (k, entry) in h.as_object_mut().unwrap().iter_mut() {
        if k == "__metadata__" {
            continue;
        }
        let (a, b) = (entry["data_offsets"][0].as_u64().unwrap(), entry["data_offsets"][1].as_u64().unwrap());
        if k == name {
            entry["shape"] = json!([1u64 << 63, 0]);
            entry["data_offsets"] = json!([a, a]);
        } else if a > s {
            entry["data_offsets"] = json!([a - (e - s), b - (e - s)]);
        }
    }
    let hb = serde_json::to_vec(&h).unwrap();
    let mut out = (hb.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&hb);
    let data = &bytes[8 + n..];
    out.extend_from_slice(&data[..s as usize]);
    out.extend_from_slice(&data[e as usize..]);
    std::fs::write(&file, out).unwrap();
    let msg = err_text(load(dir.path(), LoadOptions::default()));
    assert!(msg.contains(name) && msg.contains("beyond i64") && msg.contains("model.safetensors"), "{msg}");
    let mut h = header.clone();
    // An integer dtype of the same byte size.
    h[name]["dtype"] = json!("I32");
    rewrite(&h);
    let msg = err_text(load(dir.path(), LoadOptions::default()));
    assert!(
        msg.contains(name) && msg.contains("unsupported dtype I32") && msg.contains("model.safetensors"),
        "{msg}"
    );
    // Overlapping offsets, and a header length past the end.
    let mut h = header.clone();
    h[name]["data_offsets"] = json!([0, 4]);
    rewrite(&h);
    assert!(err_text(load(dir.path(), LoadOptions::default())).contains("not a valid safetensors file"));
    let mut out = bytes.clone();
    out[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&file, out).unwrap();
    assert!(err_text(load(dir.path(), LoadOptions::default())).contains("not a valid safetensors file"));
}

// ---------------------------------------------------------------------------------------------
// 3. The shard index.

#[test]
fn shard_index_cannot_leave_the_folder_or_store_a_tensor_twice() {
    let _g = serial();
    let root = tempdir();
    let dir = root.path().join("ckpt");
    nano_checkpoint(&dir, Some(64 << 10));
    let index_path = dir.join(checkpoint::INDEX_FILE);
    let index: Value = serde_json::from_str(&std::fs::read_to_string(&index_path).unwrap()).unwrap();
    let map = index["weight_map"].as_object().unwrap();
    // A tensor of a shard that holds others too (so that the shard stays listed when the tensor
    // is mapped elsewhere).
    let shard_of = |k: &str| map[k].as_str().unwrap().to_string();
    let name =
        map.keys().find(|k| map.keys().filter(|o| shard_of(o) == shard_of(k)).count() > 1).unwrap().clone();
    let shard = shard_of(&name);
    // A real shard outside the folder, reached through `..` or an absolute path: refused.
    std::fs::copy(dir.join(&shard), root.path().join("x.safetensors")).unwrap();
    for bad in ["../x.safetensors".to_string(), root.path().join("x.safetensors").display().to_string()] {
        let mut v = index.clone();
        for (_, f) in v["weight_map"].as_object_mut().unwrap().iter_mut() {
            if f.as_str() == Some(shard.as_str()) {
                *f = json!(bad);
            }
        }
        std::fs::write(&index_path, v.to_string()).unwrap();
        let msg = err_text(load(&dir, LoadOptions::default()));
        assert!(msg.contains(&format!("{bad:?}")) && msg.contains("not a file inside"), "{msg}");
        assert!(msg.contains("model.safetensors.index.json"), "{msg}");
    }
    // One tensor listed twice in the index (a repeated JSON key).
    let other = map.values().map(|v| v.as_str().unwrap()).find(|s| *s != shard).unwrap().to_string();
    let text = index.to_string().replacen(
        "\"weight_map\":{",
        &format!("\"weight_map\":{{\"{name}\":\"{other}\","),
        1,
    );
    std::fs::write(&index_path, text).unwrap();
    let msg = err_text(load(&dir, LoadOptions::default()));
    assert!(
        msg.contains(&format!("tensor {name} is listed twice"))
            && msg.contains(&shard)
            && msg.contains(&other),
        "{msg}"
    );
    // One tensor stored in two shards (a copy added to another shard): both files named.
    std::fs::write(&index_path, index.to_string()).unwrap();
    let other_path = dir.join(&other);
    let mut tensors: Vec<(String, Tensor)> = Tensor::read_safetensors(&other_path).unwrap();
    let copy =
        Tensor::read_safetensors(dir.join(&shard)).unwrap().into_iter().find(|(n, _)| *n == name).unwrap();
    tensors.push(copy);
    checkpoint::write_safetensors(&other_path, &tensors).unwrap();
    let msg = err_text(load(&dir, LoadOptions::default()));
    assert!(
        msg.contains(&format!("tensor {name} is stored twice"))
            && msg.contains(&shard)
            && msg.contains(&other),
        "{msg}"
    );
    // The same through `load_weights` (HyperVLA and the reward model use it directly).
    let vs = VarStore::new(Device::Cpu);
    OpenVla::new(&vs.root(), &nano_config(), openvla::layers::WeightInit::Zeros).unwrap();
    let files = vec![dir.join(&shard), other_path.clone()];
    let msg = err_text(checkpoint::load_weights(&vs, &files));
    assert!(msg.contains("stored twice"), "{msg}");
    // The index names one shard, the headers another.
    tensors.pop();
    checkpoint::write_safetensors(&other_path, &tensors).unwrap();
    let mut v = index.clone();
    v["weight_map"][&name] = json!(other);
    std::fs::write(&index_path, v.to_string()).unwrap();
    let msg = err_text(load(&dir, LoadOptions::default()));
    assert!(msg.contains(&format!("{name} is listed for")) && msg.contains("but stored in"), "{msg}");
    // Restored, it loads.
    std::fs::write(&index_path, index.to_string()).unwrap();
    load(&dir, LoadOptions::default()).unwrap();
}

// ---------------------------------------------------------------------------------------------
// 4. Non-finite weights and logits.

#[test]
fn non_finite_weights_fail_the_load_naming_tensor_and_file() {
    let _g = serial();
    let dir = tempdir();
    nano_checkpoint(dir.path(), None);
    let file = dir.path().join("model.safetensors");
    let read = || {
        let mut t = Tensor::read_safetensors(&file).unwrap();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        t
    };
    let tensors = read();
    let name = "language_model.model.layers.0.mlp.down_proj.weight";
    let t = &tensors.iter().find(|(n, _)| n == name).unwrap().1;
    let _ = t.get(3).get(5).fill_(f64::NAN);
    let _ = t.get(4).get(0).fill_(f64::INFINITY);
    checkpoint::write_safetensors(&file, &tensors).unwrap();
    let msg = err_text(load(dir.path(), LoadOptions::default()));
    assert!(
        msg.contains("model.safetensors")
            && msg.contains(name)
            && msg.contains("2 non-finite")
            && msg.contains("[3, 5]"),
        "{msg}"
    );
    // A finite f32 value out of f16's range becomes inf on the way in: said so.
    nano_checkpoint(dir.path(), None);
    let tensors = read();
    let _ = tensors.iter().find(|(n, _)| n == name).unwrap().1.get(0).get(1).fill_(1e6);
    checkpoint::write_safetensors(&file, &tensors).unwrap();
    load(dir.path(), LoadOptions::default()).expect("finite in f32");
    let msg = err_text(load(dir.path(), LoadOptions { device: Device::Cpu, kind: Kind::Half }));
    assert!(
        msg.contains(name) && msg.contains("after conversion from Float to Half") && msg.contains("[0, 1]"),
        "{msg}"
    );
}

/// NaN weights used to give the top action bin on every dimension (argmax of NaN) or
/// libtorch's multinomial error; now both samplers fail naming the token position and rows.
#[test]
fn non_finite_logits_fail_sampling_naming_step_and_row() {
    let _g = serial();
    let ck = tiny_checkpoint();
    let m = &ck.model;
    let tok = ck.tokenizer.as_ref().unwrap();
    let batch = tok
        .encode_batch(&["put the bowl on the plate", "open the drawer", "turn on the stove"], Device::Cpu)
        .unwrap();
    tch::manual_seed(3);
    let images = Tensor::randint(256, [3, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let pv = preprocess_images(&images, 64, true).unwrap();
    let greedy = SampleOptions { temperature: 0.0, ..Default::default() };
    let hot = SampleOptions { temperature: 1.0, ..Default::default() };
    let full = SampleOptions { restrict_to_actions: false, ..Default::default() };
    let before = m.sample(&pv, &batch, &greedy).unwrap();

    // One row's pixels NaN: that row, from the first token on.
    let bad_pv = pv.copy();
    let _ = bad_pv.get(1).get(0).get(0).get(0).fill_(f64::NAN);
    for opts in [&greedy, &hot, &full] {
        let msg = err_text(m.sample(&bad_pv, &batch, opts));
        assert!(
            msg.contains("action token 1 of 7") && msg.contains("row(s) [1]") && msg.contains("not finite"),
            "{opts:?}: {msg}"
        );
    }
    // A NaN in the action rows of lm_head: every row, every sampler.
    let (start, _) = m.action_token_range();
    let w = m.language_model.lm_head.weight.shallow_clone();
    let saved = w.get(start + 10).copy();
    tch::no_grad(|| {
        let _ = w.get(start + 10).get(0).fill_(f64::NAN);
    });
    for opts in [&greedy, &hot] {
        let msg = err_text(m.sample(&pv, &batch, opts));
        assert!(msg.contains("action token 1 of 7") && msg.contains("row(s) [0, 1, 2]"), "{msg}");
    }
    let patches = tch::no_grad(|| m.patch_embeddings(&pv)).unwrap();
    let msg = err_text(m.sample_from_patches_decoding_with(m, &patches, &batch, &hot, None, None));
    assert!(msg.contains("action token 1 of 7"), "{msg}");
    tch::no_grad(|| w.get(start + 10).copy_(&saved));
    // An overflow that starts after the prefill (a huge embedding row of an action token, fed
    // back at a decode step) is reported at that step.
    let after = m.sample(&pv, &batch, &greedy).unwrap();
    assert!(
        after.tokens.equal(&before.tokens) && after.log_probs.equal(&before.log_probs),
        "restored weights"
    );
    let first: Vec<i64> = Vec::try_from(after.tokens.select(1, 0)).unwrap();
    let emb = m.language_model.embed_tokens.shallow_clone();
    tch::no_grad(|| {
        let _ = emb.get(first[2]).fill_(f64::INFINITY);
    });
    let rows: Vec<i64> = (0..3).filter(|&r| first[r as usize] == first[2]).collect();
    let msg = err_text(m.sample(&pv, &batch, &greedy));
    assert!(
        msg.contains("action token 2 of 7 (decode step 1)") && msg.contains(&format!("row(s) {rows:?}")),
        "{msg}"
    );
    // A temperature so small that the scaled logits overflow.
    let msg = err_text(m.sample(&pv, &batch, &SampleOptions { temperature: 1e-300, ..Default::default() }));
    assert!(msg.contains("temperature 1e-300"), "{msg}");
}

// ---------------------------------------------------------------------------------------------
// 5. Prompt length and other sampler inputs.

/// A 100 KB instruction used to allocate ~9 GB (a [T, T] mask and attention); now it is an
/// error naming `max_position_embeddings`, before anything sequence-sized exists. The limit
/// itself is exact: the longest prompt that fits samples.
#[test]
fn prompts_longer_than_the_positions_are_errors() {
    let _g = serial();
    let mut ck = tiny_checkpoint();
    let tok = ck.tokenizer.as_ref().unwrap();
    let long = "pick up the black bowl and place it on the plate ".repeat(2100);
    assert!(long.len() > 100_000);
    let batch = tok.encode_batch(&[long.as_str()], Device::Cpu).unwrap();
    let t = batch.input_ids.size()[1];
    assert!(t > 10_000, "{t} tokens");
    eprintln!("a {} byte instruction: {t} prompt tokens", long.len());
    let pv = preprocess_images(&Tensor::zeros([1, 64, 64, 3], (Kind::Uint8, Device::Cpu)), 64, true).unwrap();
    let meter = Meter::start();
    let msg = err_text(ck.model.sample(&pv, &batch, &SampleOptions::default()));
    assert!(meter.grown() < 64 << 20, "grew by {} MB", meter.grown() >> 20);
    assert!(
        msg.contains(&format!("{t} prompt tokens")) && msg.contains("max_position_embeddings = 2048"),
        "{msg}"
    );
    let tokens = Tensor::full([1, 7], 31800, (Kind::Int64, Device::Cpu));
    assert!(err_text(ck.model.score(&pv, &batch, &tokens, &SampleOptions::default()))
        .contains("max_position_embeddings"));

    // At the boundary: prompt + 64 patches + 6 fed-back action tokens = max positions.
    ck.model.config.text_config.max_position_embeddings = 100;
    let ids = |n: usize| {
        PromptBatch::from_ids(
            &[std::iter::once(1).chain(std::iter::repeat_n(300, n - 1)).collect()],
            32000,
            Device::Cpu,
        )
    };
    let fits = ids(100 - 64 - 6);
    let s = ck.model.sample(&pv, &fits, &SampleOptions::default()).unwrap();
    ck.model.score(&pv, &fits, &s.tokens, &SampleOptions::default()).unwrap();
    let msg = err_text(ck.model.sample(&pv, &ids(100 - 64 - 5), &SampleOptions::default()));
    assert!(msg.contains("= 101 positions"), "{msg}");
}

/// Ids outside the embedding, an empty batch and zero action tokens: errors, not panics.
#[test]
fn bad_prompt_ids_and_options_are_errors() {
    let _g = serial();
    let ck = tiny_checkpoint();
    let m = &ck.model;
    let pv = preprocess_images(&Tensor::zeros([1, 64, 64, 3], (Kind::Uint8, Device::Cpu)), 64, true).unwrap();
    for bad in [40_000i64, -3] {
        let p = PromptBatch::from_ids(&[vec![1, bad, 29871]], 32000, Device::Cpu);
        let msg = err_text(m.sample(&pv, &p, &SampleOptions::default()));
        assert!(msg.contains("outside the embedding rows 0..32064"), "{msg}");
    }
    // A tokenizer whose PAD is no embedding row shows up the same way.
    let p = PromptBatch::from_ids(&[vec![1, 5, 29871], vec![1, 29871]], 99_999, Device::Cpu);
    let pv2 = pv.repeat([2, 1, 1, 1]);
    assert!(err_text(m.sample(&pv2, &p, &SampleOptions::default())).contains("99999"));
    let empty = PromptBatch::from_ids(&[vec![]], 32000, Device::Cpu);
    assert!(err_text(m.sample(&pv, &empty, &SampleOptions::default())).contains("empty prompt batch"));
    let ok = PromptBatch::from_ids(&[vec![1, 5, 29871]], 32000, Device::Cpu);
    let none = SampleOptions { action_dim: 0, ..Default::default() };
    assert!(err_text(m.sample(&pv, &ok, &none)).contains("action_dim"));
    let toks = Tensor::zeros([1, 0], (Kind::Int64, Device::Cpu));
    assert!(err_text(m.score(&pv, &ok, &toks, &none)).contains("action_dim"));
    let full = SampleOptions { restrict_to_actions: false, ..Default::default() };
    let toks = Tensor::full([1, 7], 70_000, (Kind::Int64, Device::Cpu));
    assert!(err_text(m.score(&pv, &ok, &toks, &full)).contains("outside the vocabulary"));
}

/// tokenizer.json must fit the vocabulary: checked at load, before the weights.
#[test]
fn a_tokenizer_larger_than_the_vocabulary_is_refused_at_load() {
    let _g = serial();
    let dir = tempdir();
    nano_checkpoint(dir.path(), None);
    std::fs::write(dir.path().join("tokenizer.json"), openvla::preprocess::build_tokenizer_json()).unwrap();
    let msg = err_text(load(dir.path(), LoadOptions::default()));
    assert!(msg.contains("tokenizer.json") && msg.contains("vocab_size = 512"), "{msg}");
}
