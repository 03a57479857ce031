//! The main job with several ranks (started by torchrun or srun; docs/DISTRIBUTED.md).
//!
//! - Demonstrations: rank 0 records them (or finds `demos.dir`) as a single process would; the
//!   other ranks wait (`dist.stage_timeout_s`), then read the same folder: the run folder
//!   must be on a file system every node sees.
//! - SFT: every rank loads the whole demo set and draws each step's batch of `sft.batch_size`
//!   exactly as a single process does; rank r trains on the r-th contiguous slice of it
//!   (`sft.batch_size / W` samples: the batch size must be a multiple of W), the gradients
//!   are averaged before clipping (`dist::batch`), so every rank takes the single process's
//!   steps and logs the whole batch's losses. The ranks then compare weight checksums, and
//!   rank 0 writes `sft/`.
//! - The RPRM: rank 0 records the SFT policy's episodes on its envs (the others wait); then
//!   every rank trains on its slice of each `rprm.train.batch_size` batch, as for SFT, and
//!   rank 0 validates the model and writes it.
//! - Both evaluations are shared: each rank runs its shard of the held-out episodes
//!   (`eval::Shard`) on its envs, and rank 0 writes the union's table.
//! - RL: each rank steps `env.num_envs / W` envs (groups never split) in its own env workers,
//!   with generators seeded from (seed, iteration, rank); the trained weights are broadcast
//!   from rank 0 first; the PPO update all-reduces the gradients (`rl::update`), so every rank
//!   takes the same step, which is checked after every iteration (checksums).
//! - Files: only rank 0 writes checkpoints, TensorBoard, `metrics.jsonl` and the evaluations;
//!   every rank copies its console output to `logs/rank-K.log`.

use std::io::Write;
use std::os::fd::{AsRawFd, FromRawFd};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use dist::{Options, ProcessGroup, World};
use rollout::tasks;
use tch::{Device, Tensor};

use super::{atomic, checkpoint, demos_stage, lock, make_env_shard, sft_stage, AfterSft, Start, Until};
use crate::actors::Actor;
use crate::config::{Advantage, DeviceChoice, TrainConfig};
use crate::run::tensorboard::EventWriter;

/// This rank's device: the CPU, or with `model.device = "cuda"` the GPU of its local rank.
fn rank_device(config: &TrainConfig, world: &World) -> Result<Device> {
    match config.model.device {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Cuda(_) => {
            let count = tch::Cuda::device_count().max(0) as usize;
            ensure!(
                world.local_rank < count,
                "rank {} (local rank {}) needs GPU {} but this node has {count}: start one process per GPU",
                world.rank,
                world.local_rank,
                world.local_rank
            );
            Ok(Device::Cuda(world.local_rank))
        }
    }
}

/// The checks of a data-parallel config: the envs and their groups divide over the ranks, and
/// so does each SFT and RPRM batch.
fn check_shards(config: &TrainConfig, start: Start, ranks: usize) -> Result<()> {
    if start.sft(config) {
        dist::check_batch_size("sft.batch_size", config.sft.batch_size, usize::MAX, ranks)?;
    }
    let trained_rprm = super::rprm::model_dir(config).join(reward_model::model::META_FILE).is_file();
    if config.reward.kind != reward_model::shaping::Kind::Sparse && !trained_rprm {
        let t = &config.rprm.train;
        dist::check_batch_size("rprm.train.batch_size", t.batch_size, usize::MAX, ranks)?;
    }
    let (n, p) = (config.env.num_envs, &config.ppo);
    ensure!(
        n.is_multiple_of(ranks),
        "env.num_envs = {n} does not divide over {ranks} ranks: choose a multiple of {ranks}"
    );
    if p.advantage == Advantage::Group {
        ensure!(
            (n / ranks).is_multiple_of(p.group_size),
            "env.num_envs = {n} over {ranks} ranks is {} envs each, not a whole number of groups of \
             ppo.group_size = {} (groups are never split across ranks)",
            n / ranks,
            p.group_size
        );
    }
    Ok(())
}

pub fn run_until(config: &TrainConfig, resume: bool, until: Until, world: &World) -> Result<()> {
    let started = Instant::now();
    let (rank, ranks) = (world.rank, world.world_size);
    let task_names = tasks::resolve(&config.tasks)?;
    let start = Start::plan(config, &task_names)?;
    check_shards(config, start, ranks)?;
    let device = rank_device(config, world)?;
    let run_dir = config.run_dir();
    if until == Until::All && !resume {
        if let Some(dir) = checkpoint::latest(&run_dir.join("checkpoints")) {
            bail!(
                "{} already holds RL checkpoints (newest {}): pass --resume to continue that run, or \
                 choose another run_name",
                run_dir.display(),
                dir.display()
            );
        }
    }
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    tee_output(&logs.join(format!("rank-{rank}.log")))?;
    let d = &config.dist;
    let options = Options {
        timeout: Duration::from_secs_f64(d.timeout_s),
        stage_timeout: Duration::from_secs_f64(d.stage_timeout_s),
        bucket_bytes: (d.bucket_mb * (1 << 20) as f64) as usize,
        device,
    };
    let group = Arc::new(ProcessGroup::new(world, options)?);
    println!(
        "rank {rank} of {ranks} ({:?} launcher, {} backend, {}): {} of {} envs",
        world.launcher,
        group.backend(),
        if device == Device::Cpu { "cpu".to_string() } else { format!("{device:?}") },
        config.env.num_envs / ranks,
        config.env.num_envs
    );
    tch::manual_seed(config.seed as i64);

    // Demonstrations: rank 0 alone, as a single process records them; then every rank reads them.
    let mut log = None;
    let mut demo_dir = None;
    let mut _lock = None;
    if world.is_main() {
        _lock = Some(lock::RunLock::acquire(&run_dir)?);
        for dir in [run_dir.clone(), run_dir.join("checkpoints"), run_dir.join("rprm")] {
            atomic::clean(&dir)?;
        }
        atomic::write(&run_dir.join("config.toml"), toml::to_string_pretty(config)?)?;
        if let Some(warning) = super::machine::record(&run_dir, &super::machine::Machine::this())? {
            eprintln!("{warning}");
        }
        log = Some(EventWriter::create(&run_dir.join("tb"))?);
        demo_dir = demos_stage(config, &task_names, &run_dir, start, until)?;
    }
    group.wait_for_stage("rank 0's demonstrations")?;
    if until == Until::Demos {
        return Ok(());
    }
    if !world.is_main() {
        demo_dir = follower_demos(config, start, until);
        if let Some(dir) = demo_dir.as_deref().filter(|d| !d.join("index.json").is_file()) {
            return Err(unseen(world, &run_dir, dir));
        }
    }
    // SFT: data-parallel, each rank on its slice of every batch; rank 0 writes `sft/`.
    let mut policy = sft_stage(config, &run_dir, demo_dir.as_deref(), device, log.as_mut(), &group)?;
    if until < Until::All {
        return Ok(());
    }
    let mut env = make_env_shard(config, &task_names, rank, ranks)?;
    let rest = AfterSft {
        config,
        task_names: &task_names,
        run_dir: &run_dir,
        demo_dir: demo_dir.as_deref(),
        device,
        group: &group,
        resume,
        started,
    };
    rest.run(&mut *policy, &mut env, log.as_mut())
}

/// The demonstrations rank 0's stage used (none when the run reads none).
fn follower_demos(config: &TrainConfig, start: Start, until: Until) -> Option<PathBuf> {
    if !start.needs_demos(config, until) {
        None
    } else if config.demos.dir.is_empty() {
        Some(config.run_dir().join("demos"))
    } else {
        Some(config.demos.dir.clone().into())
    }
}

fn unseen(world: &World, run_dir: &Path, what: &Path) -> anyhow::Error {
    anyhow::anyhow!(
        "rank {} does not see {}, which rank 0 wrote: the run folder ({}) must be on a file system \
         every node shares",
        world.rank,
        what.display(),
        run_dir.display()
    )
}

/// The trained variables (actor's, then critic's, each in name order) the ranks keep equal.
fn trained(policy: &mut dyn Actor) -> Vec<Tensor> {
    let (actor, critic) = policy.trained_mut();
    let mut out = Vec::new();
    for vs in [&*actor, &*critic] {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        out.extend(vars.into_iter().map(|(_, t)| t));
    }
    out
}

/// The checksum of the trained weights (actor, critic).
pub fn weights_checksum(policy: &dyn Actor) -> u64 {
    dist::checksum(policy.actor_vs()) ^ dist::checksum(policy.critic_vs()).rotate_left(1)
}

/// Rank 0's trained weights to every rank (the frozen rest comes from the same files), checked.
pub fn broadcast_weights(policy: &mut dyn Actor, group: &ProcessGroup) -> Result<()> {
    group.broadcast(&trained(policy), 0).context("broadcasting rank 0's initial weights")?;
    group.ensure_same(weights_checksum(policy), "the trained weights after rank 0's broadcast")
}

/// Every rank holds the same trained weights after `iteration` (the step is the same on all).
pub fn check_weights(policy: &dyn Actor, group: &ProcessGroup, iteration: usize) -> Result<()> {
    let sum = weights_checksum(policy);
    println!("      rank {} weights after iteration {iteration}: {sum:016x}", group.rank());
    group.ensure_same(sum, &format!("the trained weights after iteration {iteration}"))
}

/// Copies this process's stdout and stderr into `path` as well: one `tee -a` child per stream,
/// so what is written last (an error included) still reaches the file after this process
/// exits. The env workers inherit the same streams.
fn tee_output(path: &Path) -> Result<()> {
    std::io::stdout().flush()?;
    std::io::stderr().flush()?;
    for fd in [1, 2] {
        // SAFETY: dup of a standard stream; the new descriptor is handed to the child below.
        let console = unsafe { libc::dup(fd) };
        ensure!(console >= 0, "dup({fd}) failed");
        // SAFETY: `console` is a fresh descriptor owned by nothing else.
        let console = unsafe { Stdio::from_raw_fd(console) };
        let child = Command::new("tee")
            .arg("-a")
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(console)
            .spawn()
            .with_context(|| format!("starting `tee -a {}`", path.display()))?;
        let pipe = child.stdin.as_ref().context("tee's stdin")?;
        // SAFETY: both descriptors are open; fd now writes into tee's pipe.
        ensure!(unsafe { libc::dup2(pipe.as_raw_fd(), fd) } >= 0, "dup2 onto fd {fd} failed");
    }
    Ok(())
}
