//! The rollout engine: MuJoCo environments stepped in worker processes that embed Python.
//!
//! The engine knows nothing of models: it moves actions in and observations out. See
//! docs/ENGINE.md for the process layout, the shared-memory format and fault handling.
pub mod demos;
pub mod protocol;
pub mod python;
pub mod shm;
pub mod tasks;
pub mod vecenv;
pub mod worker;

pub use protocol::{LiberoProtocol, ResetSpec};
pub use vecenv::{EnvStep, FaultStats, OutOfRange, VecEnv, VecEnvConfig, WorkerRestart};
