//! One file per command of `vla-rl` (benchmarks under `bench/`).

pub mod bench;
pub mod curves;
pub mod demos;
pub mod dist_check;
pub mod envs;
pub mod export;
pub mod init_model;
pub mod model_configs;
pub mod predict;
pub mod rprm;
pub mod serve;
pub mod sweep;
pub mod train;
