//! Data-parallel training over torch.distributed's c10d, from Rust.
//!
//! - [`World`]: this process's rank among the run's processes, from torchrun's variables or
//!   Slurm's (`srun`), else one process.
//! - [`ProcessGroup`]: all-reduce (sum, mean) of tensor lists through flat buckets, broadcast,
//!   small reductions of statistics, an all-gather of bytes, a barrier, a check that every
//!   rank holds the same value. Gloo for CPU tensors, NCCL for CUDA, through the embedded
//!   interpreter's `torch.distributed` on the tensors' memory in place (no copy between tch
//!   and torch; docs/DISTRIBUTED.md says why this route). For a single process every call
//!   returns at once without importing Python.
//! - [`batch`]: a global batch split over the ranks, for supervised training (SFT, the RPRM)
//!   that takes one process's steps.
//! - [`checksum`]: an exact checksum of a VarStore, to compare weights over the ranks.
//!
//! Failures (a rank that died, a timeout) are errors that name this rank and the collective,
//! after at most [`Options::timeout`].

pub mod batch;
pub mod bucket;
pub mod checksum;
pub mod group;
pub mod world;

pub use batch::{check_batch_size, BatchShard};
pub use checksum::checksum;
pub use group::{Options, ProcessGroup, ReduceOp, DEFAULT_BUCKET_BYTES, DEFAULT_TIMEOUT};
pub use world::{first_host, Launcher, World};
