//! [`ProcessGroup`]: the run's collectives on torch.distributed (c10d: Gloo on CPU, NCCL on
//! CUDA), called through the embedded interpreter on tch tensors viewed in place
//! (`python/vla_rl_dist.py`). A single process has a group whose every call returns at once:
//! no Python import, no copy, no cost.

use std::ffi::CString;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use anyhow::{anyhow, bail, ensure, Context, Result};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyModule};
use tch::{Device, Kind, Tensor};

use crate::bucket::{plan_tensors, Bucket};
use crate::world::World;

/// The Python half, embedded so the binary needs no file beside it.
const PY_SOURCE: &str = include_str!("../python/vla_rl_dist.py");

/// DDP's default bucket: big enough that per-call overheads vanish, small enough that the
/// packed copy of a step's gradients stays a fraction of their size.
pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;
/// How long a collective waits for the other ranks before it fails (torch's own default is
/// 10 minutes for NCCL, 30 for Gloo).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(300);

/// How the group is set up.
#[derive(Clone, Debug)]
pub struct Options {
    /// A collective that has not completed after this fails, naming itself and this rank.
    pub timeout: Duration,
    /// The timeout of [`ProcessGroup::wait_for_stage`]: ranks waiting while one works alone.
    pub stage_timeout: Duration,
    /// The largest flat bucket a tensor list is packed into per collective.
    pub bucket_bytes: usize,
    /// Where this rank's tensors live: CPU (Gloo) or one GPU (NCCL).
    pub device: Device,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            timeout: DEFAULT_TIMEOUT,
            stage_timeout: Duration::from_secs(24 * 3600),
            bucket_bytes: DEFAULT_BUCKET_BYTES,
            device: Device::Cpu,
        }
    }
}

/// A reduction of [`ProcessGroup::all_reduce_f64`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReduceOp {
    Sum,
    Min,
    Max,
}

impl ReduceOp {
    fn name(self) -> &'static str {
        match self {
            ReduceOp::Sum => "sum",
            ReduceOp::Min => "min",
            ReduceOp::Max => "max",
        }
    }
}

/// The process group of the run (module docs).
pub struct ProcessGroup {
    world: World,
    options: Options,
    /// The loaded `vla_rl_dist` module; `None` for a single process.
    module: Option<Py<PyModule>>,
    backend: &'static str,
    /// Collectives issued (buckets count one each): for tests and benchmarks.
    collectives: AtomicU64,
    /// A collective failed: the group is not torn down on drop (a broken NCCL communicator
    /// can block in destroy).
    failed: AtomicBool,
}

/// The dtype name the Python side knows a kind by.
fn dtype_name(kind: Kind) -> Result<&'static str> {
    Ok(match kind {
        Kind::Float => "float32",
        Kind::Double => "float64",
        Kind::Half => "float16",
        Kind::BFloat16 => "bfloat16",
        Kind::Int64 => "int64",
        Kind::Int => "int32",
        Kind::Int16 => "int16",
        Kind::Int8 => "int8",
        Kind::Uint8 => "uint8",
        Kind::Bool => "bool",
        other => bail!("no collective for tensors of kind {other:?}"),
    })
}

fn device_index(device: Device) -> i64 {
    match device {
        Device::Cuda(i) => i as i64,
        _ => -1,
    }
}

fn device_name(device: Device) -> String {
    match device {
        Device::Cuda(i) => format!("cuda:{i}"),
        _ => "cpu".to_string(),
    }
}

fn is_float(kind: Kind) -> bool {
    matches!(kind, Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16)
}

impl ProcessGroup {
    /// The group of one process: every collective is a no-op.
    pub fn single() -> Self {
        Self {
            world: World::single(),
            options: Options::default(),
            module: None,
            backend: "none",
            collectives: AtomicU64::new(0),
            failed: AtomicBool::new(false),
        }
    }

    /// Joins the world's process group (`env://` rendezvous at MASTER_ADDR:MASTER_PORT; Gloo
    /// for a CPU device, NCCL for CUDA), or the single-process group for a world of one.
    pub fn new(world: &World, options: Options) -> Result<Self> {
        if !world.is_distributed() {
            let mut group = Self::single();
            group.options = options;
            return Ok(group);
        }
        let backend = match options.device {
            Device::Cpu => "gloo",
            Device::Cuda(_) => "nccl",
            other => bail!("no process-group backend for device {other:?}"),
        };
        rollout::python::init()?;
        let rank = world.rank;
        let module = Python::attach(|py| -> PyResult<Py<PyModule>> {
            let code = CString::new(PY_SOURCE).expect("no NUL in the module source");
            let module = PyModule::from_code(py, &code, c"vla_rl_dist.py", c"vla_rl_dist")?;
            let (got_rank, got_size): (usize, usize) = module
                .call_method1(
                    "init",
                    (
                        backend,
                        options.timeout.as_secs_f64(),
                        options.stage_timeout.as_secs_f64(),
                        world.env_vars(),
                        device_index(options.device),
                    ),
                )?
                .extract()?;
            if (got_rank, got_size) != (world.rank, world.world_size) {
                return Err(pyo3::exceptions::PyRuntimeError::new_err(format!(
                    "torch.distributed says rank {got_rank} of {got_size}"
                )));
            }
            Ok(module.unbind())
        })
        .map_err(|e| {
            anyhow!(
                "rank {rank} of {}: joining the {backend} process group at {}:{} failed: {e}",
                world.world_size,
                world.master_addr.as_deref().unwrap_or("?"),
                world.master_port.unwrap_or(0)
            )
        })?;
        Ok(Self {
            world: world.clone(),
            options,
            module: Some(module),
            backend,
            collectives: AtomicU64::new(0),
            failed: AtomicBool::new(false),
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn rank(&self) -> usize {
        self.world.rank
    }

    pub fn world_size(&self) -> usize {
        self.world.world_size
    }

    /// More than one rank: the collectives do something.
    pub fn is_distributed(&self) -> bool {
        self.module.is_some()
    }

    /// `gloo`, `nccl`, or `none` for a single process.
    pub fn backend(&self) -> &'static str {
        self.backend
    }

    pub fn options(&self) -> &Options {
        &self.options
    }

    /// Collectives issued so far (a bucket is one).
    pub fn collectives(&self) -> u64 {
        self.collectives.load(Ordering::Relaxed)
    }

    /// Runs `f` on the Python module; a failure names this rank and `what`.
    fn call<R>(
        &self,
        what: impl FnOnce() -> String,
        f: impl for<'py> FnOnce(&Bound<'py, PyModule>) -> PyResult<R>,
    ) -> Result<R> {
        let module = self.module.as_ref().expect("only called when distributed");
        self.collectives.fetch_add(1, Ordering::Relaxed);
        Python::attach(|py| f(module.bind(py))).map_err(|e| {
            self.failed.store(true, Ordering::Relaxed);
            anyhow!(
                "rank {} of {}: {} failed ({} backend, timeout {:.0} s): {e}",
                self.world.rank,
                self.world.world_size,
                what(),
                self.backend,
                self.options.timeout.as_secs_f64()
            )
        })
    }

    /// Sums every tensor over the ranks, in place.
    pub fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<()> {
        self.reduce_buckets(tensors, false, "all_reduce(sum)")
    }

    /// Averages every tensor (floating kinds) over the ranks, in place: the sum, divided by
    /// the world size.
    pub fn all_reduce_mean(&self, tensors: &[Tensor]) -> Result<()> {
        self.reduce_buckets(tensors, true, "all_reduce(mean)")
    }

    fn reduce_buckets(&self, tensors: &[Tensor], mean: bool, op: &str) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        let buckets = plan_tensors(tensors, self.options.bucket_bytes);
        let w = self.world.world_size as f64;
        for (b, bucket) in buckets.iter().enumerate() {
            ensure!(
                !mean || is_float(bucket.kind),
                "{op} of {:?} tensors: only floating kinds average",
                bucket.kind
            );
            let what = || describe(op, b, buckets.len(), bucket);
            tch::no_grad(|| -> Result<()> {
                let mut flat = self.pack(tensors, bucket, true);
                let args = (
                    flat.data_ptr() as usize,
                    bucket.numel,
                    dtype_name(bucket.kind)?,
                    device_index(bucket.device),
                );
                self.call(what, |m| {
                    m.call_method1("all_reduce", (args.0, args.1, args.2, args.3, "sum")).map(drop)
                })?;
                if mean {
                    let _ = flat.g_div_scalar_(w);
                }
                unpack(tensors, bucket, &flat)
            })?;
        }
        Ok(())
    }

    /// Every tensor takes rank `src`'s values, in place.
    pub fn broadcast(&self, tensors: &[Tensor], src: usize) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        ensure!(
            src < self.world.world_size,
            "broadcast from rank {src} in a world of {}",
            self.world.world_size
        );
        let buckets = plan_tensors(tensors, self.options.bucket_bytes);
        for (b, bucket) in buckets.iter().enumerate() {
            let op = format!("broadcast(from rank {src})");
            let what = || describe(&op, b, buckets.len(), bucket);
            tch::no_grad(|| -> Result<()> {
                let flat = self.pack(tensors, bucket, self.world.rank == src);
                let args = (
                    flat.data_ptr() as usize,
                    bucket.numel,
                    dtype_name(bucket.kind)?,
                    device_index(bucket.device),
                );
                self.call(what, |m| {
                    m.call_method1("broadcast", (args.0, args.1, args.2, args.3, src)).map(drop)
                })?;
                unpack(tensors, bucket, &flat)
            })?;
        }
        Ok(())
    }

    /// The bucket's contiguous buffer: the tensor itself when it is alone and contiguous (no
    /// copy), else a new one with the members' values (`fill`) or uninitialised.
    fn pack(&self, tensors: &[Tensor], bucket: &Bucket, fill: bool) -> Tensor {
        if let [only] = bucket.members[..] {
            if tensors[only].is_contiguous() {
                return tensors[only].shallow_clone();
            }
        }
        if !fill {
            return Tensor::empty([bucket.numel as i64], (bucket.kind, bucket.device));
        }
        let parts: Vec<Tensor> = bucket.members.iter().map(|&i| tensors[i].reshape([-1])).collect();
        Tensor::cat(&parts, 0)
    }

    /// Reduces a few numbers over the ranks (sums of statistics, counts, flags), in place.
    pub fn all_reduce_f64(&self, values: &mut [f64], op: ReduceOp) -> Result<()> {
        if !self.is_distributed() || values.is_empty() {
            return Ok(());
        }
        let out: Vec<f64> = self.call(
            || format!("all_reduce({}) of {} statistics", op.name(), values.len()),
            |m| m.call_method1("all_reduce_values", (values.to_vec(), op.name()))?.extract(),
        )?;
        ensure!(out.len() == values.len(), "all_reduce of {} statistics gave {}", values.len(), out.len());
        values.copy_from_slice(&out);
        Ok(())
    }

    /// Every rank's `bytes`, in rank order (episode records, small structured results).
    pub fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
        if !self.is_distributed() {
            return Ok(vec![bytes.to_vec()]);
        }
        self.call(
            || format!("all_gather of {} bytes", bytes.len()),
            |m| {
                let list = m.call_method1("all_gather_bytes", (PyBytes::new(m.py(), bytes),))?;
                let mut out = Vec::new();
                for item in list.try_iter()? {
                    out.push(item?.cast_into::<PyBytes>()?.as_bytes().to_vec());
                }
                Ok(out)
            },
        )
    }

    /// Returns once every rank has called it.
    pub fn barrier(&self) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        self.call(|| "barrier".to_string(), |m| m.call_method0("barrier").map(drop))
    }

    /// A barrier with the stage timeout (a Gloo group of its own): the other ranks wait here
    /// while rank 0 runs a stage alone (demonstrations, writing a checkpoint), however long it takes up to
    /// `stage_timeout`; `what` names the stage in the error. A rank that dies meanwhile makes
    /// the others fail at once.
    pub fn wait_for_stage(&self, what: &str) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        let stage_timeout = self.options.stage_timeout.as_secs_f64();
        self.call(
            || format!("waiting for {what} (stage timeout {stage_timeout:.0} s)"),
            |m| m.call_method0("wait_for_stage").map(drop),
        )
    }

    /// Fails unless every rank passed the same `value` (a checksum of weights, a config hash);
    /// `what` names it in the error.
    pub fn ensure_same(&self, value: u64, what: &str) -> Result<()> {
        if !self.is_distributed() {
            return Ok(());
        }
        // Two exact halves, and their negations: one max-reduce gives max and min of each.
        let (hi, lo) = ((value >> 32) as f64, (value & 0xFFFF_FFFF) as f64);
        let mut v = [hi, lo, -hi, -lo];
        self.all_reduce_f64(&mut v, ReduceOp::Max)
            .with_context(|| format!("comparing {what} over the ranks"))?;
        ensure!(
            v[0] == -v[2] && v[1] == -v[3],
            "rank {} of {}: the ranks disagree on {what} (this rank: {value:016x})",
            self.world.rank,
            self.world.world_size
        );
        Ok(())
    }
}

/// "all_reduce(sum) of bucket 2/3 (4 float32 tensors, 1.0 MB on cpu)".
fn describe(op: &str, b: usize, of: usize, bucket: &Bucket) -> String {
    format!(
        "{op} of bucket {}/{of} ({} {} tensor{}, {} bytes on {})",
        b + 1,
        bucket.members.len(),
        dtype_name(bucket.kind).unwrap_or("?"),
        if bucket.members.len() == 1 { "" } else { "s" },
        bucket.bytes(),
        device_name(bucket.device)
    )
}

/// Copies the flat buffer's values back into the bucket's tensors (nothing to do when the
/// buffer is the tensor itself).
fn unpack(tensors: &[Tensor], bucket: &Bucket, flat: &Tensor) -> Result<()> {
    if let [only] = bucket.members[..] {
        if tensors[only].data_ptr() == flat.data_ptr() {
            return Ok(());
        }
    }
    let mut offset = 0i64;
    for &i in &bucket.members {
        let n = tensors[i].numel() as i64;
        let mut dst = tensors[i].shallow_clone();
        dst.f_copy_(&flat.narrow(0, offset, n).view(tensors[i].size().as_slice()))
            .context("copying a reduced bucket back")?;
        offset += n;
    }
    Ok(())
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        if let Some(module) = self.module.take() {
            if !self.failed.load(Ordering::Relaxed) {
                Python::attach(|py| {
                    let _ = module.bind(py).call_method0("destroy");
                });
            }
        }
    }
}
