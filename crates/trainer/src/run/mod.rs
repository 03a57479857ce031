//! The main job in one run folder, stage by stage: demonstrations → SFT → evaluation → (the
//! RPRM, for a dense reward) → PPO → evaluation. Stages whose output is already in the run
//! folder are not redone, so running them one by one (`vla-rl demos`, `vla-rl sft`) or all at
//! once is the same run. Everything that touches files lives here: checkpoints, TensorBoard,
//! `metrics.jsonl`, evaluation results.

pub mod atomic;
pub mod checkpoint;
pub mod distributed;
pub mod eval;
pub mod lock;
pub mod machine;
pub mod metrics;
pub mod record;
pub mod rprm;
pub mod sft_checkpoint;
pub mod tensorboard;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use dist::ProcessGroup;
use rollout::{tasks, OutOfRange, VecEnv, VecEnvConfig};
use tch::Device;

use crate::actors::{self, Actor};
use crate::config::TrainConfig;
use crate::demos::DemoSet;
use crate::rl::curriculum::{Candidates, Curriculum};
use crate::rl::{PpoTrainer, RewardShaper};
use eval::{evaluate, table, EvalReport, Sampling, Shard};
use record::EpisodeRecorder;
use reward_model::shaping::Kind as RewardKind;
use sft_checkpoint::{SftCheckpoints, SftFingerprint};
use tensorboard::EventWriter;

/// How far `run` goes: each stage is also a subcommand (`vla-rl demos`, `vla-rl sft`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Until {
    Demos,
    Sft,
    All,
}

/// `resume`: continue the RL stage from the run folder's newest checkpoint (if any). Without
/// it, a run folder that already holds RL checkpoints is an error rather than overwritten.
pub fn run(config: &TrainConfig, resume: bool) -> Result<()> {
    run_until(config, resume, Until::All)
}

pub fn run_until(config: &TrainConfig, resume: bool, until: Until) -> Result<()> {
    // Started by torchrun or srun with several processes: the data-parallel job.
    let world = dist::World::from_env()?;
    if world.is_distributed() {
        return distributed::run_until(config, resume, until, &world);
    }
    let started = Instant::now();
    // Everything that can be checked is checked before the run folder is touched.
    let task_names = tasks::resolve(&config.tasks)?;
    let start = Start::plan(config, &task_names)?;
    let device = config.model.device.resolve()?;
    let run_dir = config.run_dir();
    let checkpoints = run_dir.join("checkpoints");
    if until == Until::All && !resume {
        if let Some(dir) = checkpoint::latest(&checkpoints) {
            bail!(
                "{} already holds RL checkpoints (newest {}): pass --resume to continue that run, or \
                 choose another run_name",
                run_dir.display(),
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let _lock = lock::RunLock::acquire(&run_dir)?;
    for dir in [run_dir.clone(), checkpoints.clone(), run_dir.join("rprm")] {
        atomic::clean(&dir)?;
    }
    atomic::write(&run_dir.join("config.toml"), toml::to_string_pretty(config)?)?;
    if let Some(warning) = machine::record(&run_dir, &machine::Machine::this())? {
        eprintln!("{warning}");
    }
    tch::manual_seed(config.seed as i64);
    let mut log = EventWriter::create(&run_dir.join("tb"))?;

    let demo_dir = demos_stage(config, &task_names, &run_dir, start, until)?;
    if until == Until::Demos {
        return Ok(());
    }
    let group = Arc::new(ProcessGroup::single());
    let mut policy = sft_stage(config, &run_dir, demo_dir.as_deref(), device, Some(&mut log), &group)?;
    if until == Until::Sft {
        if start.sft(config) {
            println!("SFT policy: {}", run_dir.join("sft").display());
        }
        return Ok(());
    }

    let mut env = make_env(config, &task_names)?;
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
    rest.run(&mut *policy, &mut env, Some(&mut log))
}

/// The stages after SFT, the same for one process and for several (each rank on its shard of
/// the envs): the SFT policy's held-out evaluation, the RPRM (dense rewards), PPO, the
/// evaluation again and the results table.
struct AfterSft<'a> {
    config: &'a TrainConfig,
    task_names: &'a [String],
    run_dir: &'a Path,
    demo_dir: Option<&'a Path>,
    device: Device,
    group: &'a Arc<ProcessGroup>,
    resume: bool,
    started: Instant,
}

impl AfterSft<'_> {
    /// `log`: TensorBoard, on rank 0 only (`None` on the others).
    fn run(&self, policy: &mut dyn Actor, env: &mut VecEnv, mut log: Option<&mut EventWriter>) -> Result<()> {
        let (config, group) = (self.config, self.group);
        let ranks = group.world_size();
        println!(
            "[3/4] evaluating the SFT policy: {} episodes per task from random init states (seeds {}..){}",
            config.eval.episodes_per_task,
            config.eval.seed,
            if ranks > 1 { format!(", shared by {ranks} ranks") } else { String::new() }
        );
        let before = evaluate_and_log(
            config,
            policy,
            env,
            self.task_names,
            self.run_dir,
            log.as_deref_mut(),
            "eval_before",
            0,
            group,
        )?;
        println!("      success {}", percent(&before.overall));
        // With several ranks, rank 0 records the SFT policy's episodes, then every rank trains
        // on its slice.
        let rprm = rprm_stage(config, policy, env, self.task_names, self.demo_dir, self.device, group)?;
        let env_steps = rl_stage(
            config,
            policy,
            env,
            self.task_names,
            rprm,
            self.resume,
            self.run_dir,
            log.as_deref_mut(),
            group,
            self.device,
        )?;
        self.finish(policy, env, log, &before, env_steps)
    }

    /// After RL: the held-out evaluation again (on every rank's envs), the before/after table,
    /// where things are (rank 0: `log` is `None` on the others).
    fn finish(
        &self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        log: Option<&mut EventWriter>,
        before: &EvalReport,
        env_steps: u64,
    ) -> Result<()> {
        let (config, group, run_dir) = (self.config, self.group, self.run_dir);
        let after = evaluate_and_log(
            config,
            policy,
            env,
            self.task_names,
            run_dir,
            log,
            "eval_after",
            env_steps,
            group,
        )?;
        let elapsed = self.started.elapsed().as_secs_f64();
        if !group.world().is_main() {
            println!("rank {}: done ({elapsed:.0} s); rank 0 writes the results", group.rank());
            return Ok(());
        }
        let results = table(before, &after);
        atomic::write(&run_dir.join("results.md"), &results)?;
        println!("\nSuccess on held-out init states (Wilson 95% intervals), SFT -> after RL:\n\n{results}");
        println!("run folder: {}  ({elapsed:.0} s in all)", run_dir.display());
        println!("TensorBoard: .venv/bin/python -m tensorboard.main --logdir {}", config.runs_dir.display());
        Ok(())
    }
}

/// What RL starts from, decided before anything runs (`Start::plan`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// Demonstrations (`demos.dir`, or recorded by the scripted experts into `<run>/demos`),
    /// then SFT (unless `sft.steps = 0`).
    Demos,
    /// The checkpoint folder `model.init` as it is: LIBERO tasks without `demos.dir` (LIBERO
    /// has no scripted experts), e.g. an OpenVLA LIBERO fine-tune. No demonstrations, no SFT.
    Checkpoint,
}

impl Start {
    /// The start of a run on `tasks`, with every check that reads only small files: a LIBERO
    /// task needs `demos.dir` (imported demos) or a checkpoint folder in `model.init`, and the
    /// checkpoint RL starts from must hold each task's action statistics (`trainer::unnorm`).
    pub fn plan(config: &TrainConfig, tasks: &[String]) -> Result<Start> {
        let libero: Vec<&String> = tasks.iter().filter(|t| tasks::libero_suite(t).is_some()).collect();
        let init = config.initial_actor();
        let init_is_folder = Path::new(init).join("config.json").is_file();
        let demos = &config.demos.dir;
        let start = match libero.first() {
            None => Start::Demos,
            Some(_) if !demos.is_empty() => {
                anyhow::ensure!(
                    Path::new(demos).join("index.json").is_file(),
                    "demos.dir = {demos}: no index.json there, and LIBERO tasks ({}) have no scripted \
                     experts to record with; import LIBERO's demonstration files first: \
                     `vla-rl demos import-libero HDF5_FILE_OR_DIR... --out {demos} --image-size {}`",
                    libero[0],
                    config.env.image_size
                );
                Start::Demos
            }
            Some(_) if init_is_folder => Start::Checkpoint,
            Some(first) => bail!(
                "{} of the {} tasks are real-LIBERO tasks (e.g. {first}), which have no scripted experts \
                 to record demonstrations with. Start the run from one of:\n\
                 \x20 - an OpenVLA LIBERO fine-tune (a folder such as openvla-7b-finetuned-libero-spatial): \
                 RL starts from it, with no demonstrations and no SFT:\n\
                 \x20     vla-rl --tasks {tasks} --set model.init=DIR\n\
                 \x20 - LIBERO's demonstration files (HDF5, original or no-noops), imported for SFT, then RL:\n\
                 \x20     vla-rl demos import-libero HDF5_FILE_OR_DIR... --out DEMOS --image-size {size}\n\
                 \x20     vla-rl --tasks {tasks} --set demos.dir=DEMOS\n\
                 (model.init = {init:?} is not a checkpoint folder, demos.dir is empty)",
                libero.len(),
                tasks.len(),
                tasks = config.tasks,
                size = config.env.image_size
            ),
        };
        if start == Start::Checkpoint && config.reward.kind != RewardKind::Sparse {
            bail!(
                "reward.kind = {:?} trains the RPRM on demonstrations, and this LIBERO run has none \
                 (it starts from model.init): import them (`vla-rl demos import-libero ... --out DEMOS`, \
                 then --set demos.dir=DEMOS) or keep reward.kind = \"sparse\"",
                config.reward.kind
            );
        }
        // Without SFT the checkpoint's own statistics decode the actions: each task needs its key.
        if !start.sft(config) {
            check_unnorm_keys(config, init, tasks)?;
        }
        Ok(start)
    }

    /// Whether the SFT stage trains (else RL starts from `model.init`).
    pub fn sft(self, config: &TrainConfig) -> bool {
        self == Start::Demos && config.sft.steps > 0
    }

    /// Whether a run that goes `until` needs demonstrations: `vla-rl demos` itself, or a later
    /// stage that reads them (`TrainConfig::reads_demos`); none are recorded for RL from
    /// `model.init` on the sparse reward.
    pub fn needs_demos(self, config: &TrainConfig, until: Until) -> bool {
        self == Start::Demos && (until == Until::Demos || config.reads_demos())
    }
}

/// The OpenVLA checkpoint folder `init` (a built-in name has one key) holds each task's action
/// statistics, checked without loading the weights.
fn check_unnorm_keys(config: &TrainConfig, init: &str, tasks: &[String]) -> Result<()> {
    let dir = Path::new(init);
    if config.model.actor == crate::config::ActorKind::Openvla && dir.join("config.json").is_file() {
        let stats = openvla::checkpoint::read_norm_stats(dir)?;
        crate::unnorm::check_tasks(&stats, config.model.unnorm_key(), tasks, dir)?;
    }
    Ok(())
}

/// Stage 1: the expert demonstrations (`demos.dir`, or recorded into `<run>/demos`); `None` when
/// the run reads none (`Start::needs_demos`).
fn demos_stage(
    config: &TrainConfig,
    task_names: &[String],
    run_dir: &Path,
    start: Start,
    until: Until,
) -> Result<Option<PathBuf>> {
    if start == Start::Checkpoint {
        println!("[1/4] demonstrations: none (LIBERO from the checkpoint {})", config.initial_actor());
        return Ok(None);
    }
    if !start.needs_demos(config, until) {
        println!(
            "[1/4] demonstrations: none needed (sft.steps = 0 and the sparse reward: RL starts from {})",
            config.initial_actor()
        );
        return Ok(None);
    }
    let demo_dir =
        if config.demos.dir.is_empty() { run_dir.join("demos") } else { config.demos.dir.clone().into() };
    if demo_dir.join("index.json").is_file() {
        println!("[1/4] demonstrations: {} (cached)", demo_dir.display());
        return Ok(Some(demo_dir));
    }
    if !config.demos.dir.is_empty() && demo_dir.exists() {
        bail!(
            "demos.dir = {}: a folder without index.json (not a demonstrations folder)",
            demo_dir.display()
        );
    }
    println!(
        "[1/4] recording {} expert episodes per task into {}",
        config.demos.episodes_per_task,
        demo_dir.display()
    );
    atomic::folder(&demo_dir, |tmp| {
        let how = tasks::Recording {
            episodes_per_task: config.demos.episodes_per_task,
            image_size: config.env.image_size,
            seed: config.seed,
            noise_std: config.demos.noise_std,
            noise_dims: config.demos.noise_dims,
            gripper_noise: config.demos.gripper_noise,
            init_states: config.demos.init_states,
        };
        tasks::record_demos(task_names, &how, tmp)
    })?;
    Ok(Some(demo_dir))
}

/// Whether a cached stage output `file` exists, agreed by every rank (an error when the ranks
/// disagree: the run folder must be on a file system every rank sees).
pub(crate) fn cached_on_every_rank(file: &Path, what: &str, group: &ProcessGroup) -> Result<bool> {
    let cached = file.is_file();
    let folder = file.parent().unwrap_or(file);
    group.ensure_same(
        u64::from(cached),
        &format!(
            "whether {} holds {what} (the run folder must be on a file system every rank sees)",
            folder.display()
        ),
    )?;
    Ok(cached)
}

/// Stage 2: the SFT policy (`<run>/sft`, cached), or the initial actor when `sft.steps = 0` or
/// there are no demonstrations (`demo_dir` None: a LIBERO run from a checkpoint). With several
/// ranks (`group`) every rank trains on its slice of each batch (`Actor::behaviour_cloning`)
/// and ends with the same weights; rank 0 alone writes `<run>/sft` and TensorBoard (`log` is
/// `None` on the others).
fn sft_stage(
    config: &TrainConfig,
    run_dir: &Path,
    demo_dir: Option<&Path>,
    device: Device,
    mut log: Option<&mut EventWriter>,
    group: &ProcessGroup,
) -> Result<Box<dyn Actor>> {
    let sft_dir = run_dir.join("sft");
    let Some(demo_dir) = demo_dir.filter(|_| config.sft.steps > 0) else {
        if demo_dir.is_none() {
            println!("[2/4] SFT: none, RL starts from {}", config.initial_actor());
        }
        return initial_actor(config, run_dir, device, group);
    };
    let checkpoint_dir = run_dir.join("sft-checkpoint");
    if cached_on_every_rank(&sft_dir.join("config.json"), "an SFT policy", group)? {
        println!("[2/4] SFT {} policy: {} (cached)", config.model.actor, sft_dir.display());
        if group.world().is_main() && checkpoint_dir.exists() {
            // Left by a kill between writing `sft/` and removing it.
            std::fs::remove_dir_all(&checkpoint_dir)
                .with_context(|| format!("removing {}", checkpoint_dir.display()))?;
        }
        return actors::create(config, &sft_dir.to_string_lossy(), run_dir, device);
    }
    let demos = DemoSet::load(demo_dir)?;
    let mut policy = if config.vision.steps > 0 {
        vision_stage(config, run_dir, &demos, device, log.as_deref_mut(), group)?
    } else {
        initial_actor(config, run_dir, device, group)?
    };
    let ranks = group.world_size();
    println!(
        "[2/4] SFT of the {} actor on {} steps of {} demonstrations{}",
        policy.kind(),
        demos.len(),
        demos.episodes,
        if ranks > 1 {
            format!(
                ", batches of {} ({} per rank, {ranks} ranks)",
                config.sft.batch_size,
                config.sft.batch_size / ranks
            )
        } else {
            String::new()
        }
    );
    let checkpoints = SftCheckpoints::new(
        checkpoint_dir,
        config.sft.checkpoint_every,
        SftFingerprint::new(
            policy.kind(),
            config.initial_actor(),
            config.seed,
            demos.identity(),
            &config.sft,
        ),
        group.world().is_main(),
    );
    let sft_started = Instant::now();
    let loss = {
        let mut write = progress_log(log.as_deref_mut(), config.sft.steps, "sft/loss", sft_started);
        policy.behaviour_cloning(&demos, &config.sft, config.seed, &mut write, &checkpoints, group)?
    };
    if let Some(log) = log {
        log.flush()?;
    }
    println!("      final loss {loss:.3} ({:.0} s)", sft_started.elapsed().as_secs_f64());
    if group.is_distributed() {
        let sum = distributed::weights_checksum(&*policy);
        println!("      rank {} SFT weights: {sum:016x}", group.rank());
        group.ensure_same(sum, "the SFT weights")?;
    }
    if group.world().is_main() {
        atomic::folder(&sft_dir, |tmp| policy.save(tmp))?;
        checkpoints.remove()?;
    }
    group.wait_for_stage("rank 0's writing of the SFT policy")?;
    Ok(policy)
}

/// The vision stage (`vision.steps > 0`): the initial actor's towers trained on the demos'
/// scene targets (`Actor::pretrain_vision`), cached in `<run>/vision`; SFT starts from it.
fn vision_stage(
    config: &TrainConfig,
    run_dir: &Path,
    demos: &DemoSet,
    device: Device,
    log: Option<&mut EventWriter>,
    group: &ProcessGroup,
) -> Result<Box<dyn Actor>> {
    let vision_dir = run_dir.join("vision");
    if cached_on_every_rank(&vision_dir.join("config.json"), "a vision stage", group)? {
        println!("[2/4] vision stage: {} (cached)", vision_dir.display());
        return actors::create(config, &vision_dir.to_string_lossy(), run_dir, device);
    }
    let mut policy = initial_actor(config, run_dir, device, group)?;
    let targets = demos
        .scene
        .as_ref()
        .map_err(|why| anyhow::anyhow!("vision stage (vision.steps = {}): {why}", config.vision.steps))?;
    println!(
        "[2/4] vision stage: {} steps on the {} scene targets of {} frames",
        config.vision.steps,
        targets.names.len(),
        demos.len()
    );
    let started = Instant::now();
    let mut write = progress_log(log, config.vision.steps, "vision/loss", started);
    let loss = policy.pretrain_vision(demos, &config.vision, config.seed, &mut write, group)?;
    println!("      final loss {loss:.3} ({:.0} s)", started.elapsed().as_secs_f64());
    if group.world().is_main() {
        atomic::folder(&vision_dir, |tmp| policy.save(tmp))?;
    }
    group.wait_for_stage("rank 0's writing of the vision stage")?;
    Ok(policy)
}

/// A training stage's logger: every scalar to TensorBoard (rank 0, `log`), and a line every
/// tenth of the steps with `loss_tag`'s value (a long stage is minutes to hours otherwise silent).
fn progress_log<'a>(
    mut log: Option<&'a mut EventWriter>,
    steps: usize,
    loss_tag: &'a str,
    started: Instant,
) -> impl FnMut(usize, &[(&str, f64)]) -> Result<()> + 'a {
    let every = steps.div_ceil(10).max(1);
    move |step: usize, scalars: &[(&str, f64)]| -> Result<()> {
        if let Some(log) = log.as_deref_mut() {
            for (tag, value) in scalars {
                log.add_scalar(tag, *value as f32, step as i64)?;
            }
            // On disk at once: a killed stage keeps every step it logged up to its checkpoint.
            log.flush()?;
            let done = step + 1;
            if done.is_multiple_of(every) && done < steps {
                let loss = scalars.iter().find(|(tag, _)| *tag == loss_tag).map_or(f64::NAN, |s| s.1);
                let rest: String = scalars
                    .iter()
                    .filter(|(tag, _)| *tag != loss_tag)
                    .map(|(tag, v)| format!(" | {} {v:.3}", tag.rsplit('/').next().unwrap_or(tag)))
                    .collect();
                println!(
                    "      step {done}/{steps} | loss {loss:.3}{rest} | {:.0} s",
                    started.elapsed().as_secs_f64()
                );
            }
        }
        Ok(())
    }
}

/// The run's initial actor (`model.init`); with several ranks rank 0 creates it first, since a
/// built-in config is written into the run folder on first use.
fn initial_actor(
    config: &TrainConfig,
    run_dir: &Path,
    device: Device,
    group: &ProcessGroup,
) -> Result<Box<dyn Actor>> {
    let main = group.world().is_main();
    let policy =
        if main { Some(actors::create(config, config.initial_actor(), run_dir, device)?) } else { None };
    group.wait_for_stage("rank 0's initial actor")?;
    match policy {
        Some(policy) => Ok(policy),
        None => actors::create(config, config.initial_actor(), run_dir, device),
    }
}

/// The dense reward's model (`reward.kind` other than sparse), trained on demos and the SFT
/// policy's own episodes (cached); data-parallel training with several ranks (`rprm::build`).
fn rprm_stage(
    config: &TrainConfig,
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    task_names: &[String],
    demo_dir: Option<&Path>,
    device: Device,
    group: &ProcessGroup,
) -> Result<Option<PathBuf>> {
    if config.reward.kind == RewardKind::Sparse {
        return Ok(None);
    }
    // `Start::plan` refuses a dense reward without demonstrations.
    let demo_dir = demo_dir.context("the RPRM needs demonstrations (demos.dir)")?;
    println!("[3/4] RPRM for reward.kind = {:?}", config.reward.kind);
    rprm::build(config, policy, env, task_names, demo_dir, device, group).map(Some)
}

/// Every (task, init state) RL episodes start from: the fixed init states, or
/// `ppo.random_init_states` random layouts.
pub fn rl_candidates(config: &TrainConfig, task_names: &[String]) -> Candidates {
    let per_task = match config.ppo.random_init_states {
        0 => config.demos.train_init_states,
        n => n,
    };
    Candidates::new(task_names.to_vec(), per_task)
}

/// With group advantages a first episode that has not ended within the rollout is no sample,
/// and failures run to the step limit: a rollout shorter than a task's limit leaves that task's
/// failures out of every update (the groups then hold its fast successes). `limits`: each
/// task's step limit, before `env.max_episode_steps` caps it.
pub fn rollout_window_warning(config: &TrainConfig, limits: &[(String, u32)]) -> Option<String> {
    if config.ppo.advantage != crate::config::Advantage::Group {
        return None;
    }
    let cap = |limit: u32| tasks::capped_max_steps(limit, config.env.max_episode_steps);
    let short: Vec<String> = limits
        .iter()
        .filter(|(_, limit)| cap(*limit) as usize > config.ppo.rollout_steps)
        .map(|(task, limit)| format!("{task} ({})", cap(*limit)))
        .collect();
    let longest = limits.iter().map(|(_, l)| cap(*l)).max()?;
    (!short.is_empty()).then(|| {
        format!(
            "warning: ppo.rollout_steps = {} is shorter than the step limit of {} of the {} tasks: {}{}. \
             With group advantages their failures, which run to the limit, never end within a rollout \
             and so never enter the update; --set ppo.rollout_steps={longest} covers every task",
            config.ppo.rollout_steps,
            short.len(),
            limits.len(),
            short.iter().take(3).cloned().collect::<Vec<_>>().join(", "),
            if short.len() > 3 { ", ..." } else { "" },
        )
    })
}

/// Stage 4: PPO with checkpoints, continuing from the newest one with `resume`. Returns the
/// env steps at its end. With several ranks (`group`) every rank runs it on its own envs;
/// rank 0's weights are broadcast first, and only rank 0 writes files (`log` is `None` on the
/// others); after every iteration the ranks check they hold the same weights.
#[allow(clippy::too_many_arguments)]
fn rl_stage(
    config: &TrainConfig,
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    task_names: &[String],
    rprm: Option<PathBuf>,
    resume: bool,
    run_dir: &Path,
    mut log: Option<&mut EventWriter>,
    group: &Arc<ProcessGroup>,
    device: Device,
) -> Result<u64> {
    policy.prepare_for_rl(&config.ppo, config.seed)?;
    if group.world().is_main() {
        let limits = task_names
            .iter()
            .map(|t| Ok((t.clone(), tasks::task_info(t)?.max_steps)))
            .collect::<Result<Vec<_>>>()?;
        if let Some(warning) = rollout_window_warning(config, &limits) {
            eprintln!("{warning}");
        }
    }
    let mut trainer = PpoTrainer::new(
        &*policy,
        config.ppo.clone(),
        config.actor_lr(),
        Curriculum::new(config.curriculum),
        rl_candidates(config, task_names),
        config.seed,
    )?;
    trainer.overlap = config.env.overlap;
    trainer.group = group.clone();
    let main = group.world().is_main();
    if let Some(dir) = rprm {
        let rprm = reward_model::Rprm::load(&dir, device)?;
        trainer.shaper = Some(RewardShaper::new(config.reward.clone(), rprm, &*policy)?);
    }
    let checkpoints = run_dir.join("checkpoints");
    let metrics_path = run_dir.join("metrics.jsonl");
    if resume {
        if let Some((dir, restored)) = checkpoint::load_newest(&checkpoints, policy)? {
            trainer.restore(restored)?;
            if main {
                metrics::keep_up_to(&metrics_path, trainer.iteration)?;
            }
            println!("      resuming from {} (iteration {})", dir.display(), trainer.iteration);
        }
    }
    if trainer.iteration == 0 && main {
        let _ = std::fs::remove_file(&metrics_path);
    }
    if group.is_distributed() {
        distributed::broadcast_weights(policy, group)?;
    }
    let iterations = config.ppo.iterations;
    if trainer.iteration < iterations {
        let ranks = group.world_size();
        println!(
            "[4/4] PPO: {iterations} iterations of {} steps x {} envs{}",
            config.ppo.rollout_steps,
            env.num_envs() * ranks,
            if ranks > 1 { format!(" ({} per rank, {ranks} ranks)", env.num_envs()) } else { String::new() }
        );
    }
    let rl_started = Instant::now();
    while trainer.iteration < iterations {
        let report = trainer.iterate(policy, env)?;
        if let Some(log) = log.as_deref_mut() {
            metrics::log_iteration(log, &report, env.restarts(), trainer.env_steps as i64)?;
        }
        if main {
            metrics::append(&metrics_path, &report, &trainer)?;
            if trainer.iteration % config.ppo.checkpoint_every == 0 || trainer.iteration == iterations {
                checkpoint::save(&checkpoints, trainer.snapshot(&*policy), config.ppo.keep_checkpoints)?;
            }
        }
        let u = &report.update;
        println!(
            "      it {:>3}/{iterations} | env-steps {:>6} | success {:>5.1}% ({:>3} episodes) | {:>6.1} env-steps/s | policy {:+.4} value {:.4} kl {:.4} | {:.0} s",
            trainer.iteration,
            trainer.env_steps,
            100.0 * report.success_rate(),
            report.episodes.len(),
            report.env_steps_per_s(),
            u.policy_loss,
            u.value_loss,
            u.approx_kl,
            rl_started.elapsed().as_secs_f64()
        );
        if group.is_distributed() {
            distributed::check_weights(policy, group, trainer.iteration)?;
        }
    }
    Ok(trainer.env_steps)
}

fn percent(r: &eval::TaskResult) -> String {
    format!("{:.1}% [{:.1}, {:.1}]", 100.0 * r.rate, 100.0 * r.low, 100.0 * r.high)
}

pub fn make_env(config: &TrainConfig, task_names: &[String]) -> Result<VecEnv> {
    make_env_shard(config, task_names, 0, 1)
}

/// Rank `rank`'s share of `env.num_envs` over `ranks` ranks: envs rank·n/W .. (rank+1)·n/W,
/// env i running task i mod the number of tasks, in its own `env.workers` worker processes.
pub fn make_env_shard(
    config: &TrainConfig,
    task_names: &[String],
    rank: usize,
    ranks: usize,
) -> Result<VecEnv> {
    let per_rank = config.env.num_envs / ranks;
    let first = rank * per_rank;
    let mut env_config = VecEnvConfig::new(
        (first..first + per_rank).map(|i| task_names[i % task_names.len()].clone()).collect(),
        config.env.image_size,
        config.env.workers,
    );
    env_config.step_timeout = Duration::from_secs_f64(config.env.step_timeout_s);
    env_config.max_episode_steps = config.env.max_episode_steps;
    env_config.out_of_range = OutOfRange::Clip;
    env_config.libero_protocol = config.env.libero_protocol;
    VecEnv::new(env_config)
}

/// One policy of the run folder `run_dir` (run with `config`). `which`: `latest` (the newest RL
/// checkpoint, else the SFT policy), `sft`, an iteration number (`checkpoints/iter-NNNNNN`), an
/// RL checkpoint folder or a HF checkpoint folder. RL checkpoints load on top of the SFT policy
/// (or, without one, the run's initial actor). Returns the policy and its label (`sft`,
/// `iter-000012`, the folder's name). A checkpoint folder must have the statistics `tasks` decode
/// with (`unnorm`).
pub fn load_policy(
    config: &TrainConfig,
    run_dir: &Path,
    which: &str,
    tasks: &[String],
    device: Device,
) -> Result<(Box<dyn Actor>, String)> {
    let sft_dir = run_dir.join("sft");
    let base = if sft_dir.join("config.json").is_file() {
        sft_dir.to_string_lossy().into_owned()
    } else {
        config.initial_actor().to_string()
    };
    let checkpoints = run_dir.join("checkpoints");
    // Which policy: the SFT checkpoint alone, or an RL checkpoint on top of it, or any HF folder.
    let (init, rl, label) = match which {
        "sft" => {
            // With sft.steps = 0 the main job's SFT policy is the initial actor (`model.init`).
            anyhow::ensure!(
                sft_dir.join("config.json").is_file() || config.sft.steps == 0,
                "{}: no SFT policy in this run folder (run the main job first)",
                sft_dir.display()
            );
            (base, None, "sft".to_string())
        }
        "latest" => match checkpoint::latest(&checkpoints) {
            Some(dir) => {
                let label = dir.file_name().unwrap_or_default().to_string_lossy().into_owned();
                (base, Some(dir), label)
            }
            None => (base, None, "sft".to_string()),
        },
        n if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => {
            let iteration: usize =
                n.parse().with_context(|| format!("policy {n}: not an iteration number"))?;
            let dir = checkpoint::iteration_dir(&checkpoints, iteration);
            if !dir.join("state.json").is_file() {
                let have: Vec<String> = checkpoint::all(&checkpoints)
                    .iter()
                    .filter_map(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
                    .collect();
                bail!(
                    "policy {n}: no RL checkpoint {} (this run folder has: {})",
                    dir.display(),
                    if have.is_empty() { "none".to_string() } else { have.join(", ") }
                );
            }
            let label = dir.file_name().unwrap_or_default().to_string_lossy().into_owned();
            (base, Some(dir), label)
        }
        path => {
            let dir = Path::new(path);
            let label = dir.file_name().unwrap_or_default().to_string_lossy().into_owned();
            if dir.join("state.json").is_file() {
                (base, Some(dir.to_path_buf()), label)
            } else if dir.join("config.json").is_file() {
                (path.to_string(), None, label)
            } else {
                bail!(
                    "{path}: neither an RL checkpoint (state.json) nor a HF checkpoint folder \
                     (config.json); expected latest, sft, an iteration number or a folder"
                )
            }
        }
    };
    check_unnorm_keys(config, &init, tasks)?;
    let mut policy = actors::create(config, &init, run_dir, device)?;
    if let Some(dir) = rl {
        policy.prepare_for_rl(&config.ppo, config.seed)?;
        checkpoint::load(&dir, &mut *policy)?;
    }
    Ok((policy, label))
}

/// `vla-rl eval`: the held-out evaluation of one policy of the run folder, at the config's
/// `eval` settings. `which`: as for `load_policy`. Writes `eval-<label>-t<temperature>.json` into the run folder and prints the success table.
pub fn evaluate_command(config: &TrainConfig, which: &str, save_episodes: Option<&Path>) -> Result<()> {
    anyhow::ensure!(
        !dist::World::from_env()?.is_distributed(),
        "`vla-rl eval` runs in one process: start it without torchrun or srun"
    );
    let run_dir = config.run_dir();
    let task_names = tasks::resolve(&config.tasks)?;
    let device = config.model.device.resolve()?;
    std::fs::create_dir_all(&run_dir)?;
    let (mut policy, label) = load_policy(config, &run_dir, which, &task_names, device)?;
    let mut env = make_env(config, &task_names)?;
    let e = &config.eval;
    println!(
        "evaluating {label}: {} episodes per task, temperature {}, random init states (seeds {}..){}",
        e.episodes_per_task,
        e.temperature,
        e.seed,
        eval::protocol_note(&task_names, config.env.libero_protocol)
    );
    let mut recorder = save_episodes.map(|dir| EpisodeRecorder::new(dir, &env)).transpose()?;
    let report = evaluate(
        &mut *policy,
        &mut env,
        &task_names,
        e.episodes_per_task,
        e.seed,
        Sampling::held_out(e.temperature),
        Shard::ALL,
        recorder.as_mut(),
    )?;
    if let (Some(r), Some(dir)) = (recorder.as_mut(), save_episodes) {
        println!("episodes written: {} in {} (demos format)", r.write_index()?, dir.display());
    }
    let path = run_dir.join(format!("eval-{label}-t{}.json", e.temperature));
    atomic::write(&path, serde_json::to_string_pretty(&report)?)?;
    print!("{}", eval::report_table(&report));
    println!("written: {}", path.display());
    Ok(())
}

/// The held-out evaluation (the same episodes before and after RL), written to `<tag>.json`
/// and TensorBoard where there is a `log` (rank 0). With several ranks each runs its shard of
/// the episodes (`Shard`) on its envs and every rank gets the union's report: the same
/// episodes and, greedy, the same table as one process.
#[allow(clippy::too_many_arguments)]
fn evaluate_and_log(
    config: &TrainConfig,
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    tasks: &[String],
    run_dir: &Path,
    log: Option<&mut EventWriter>,
    tag: &str,
    step: u64,
    group: &ProcessGroup,
) -> Result<EvalReport> {
    let e = &config.eval;
    let shard = Shard { rank: group.rank(), ranks: group.world_size() };
    let mut report = evaluate(
        policy,
        env,
        tasks,
        e.episodes_per_task,
        e.seed,
        Sampling::held_out(e.temperature),
        shard,
        None,
    )?;
    if group.is_distributed() {
        let parts = group
            .all_gather_bytes(&serde_json::to_vec(&report)?)
            .with_context(|| format!("gathering the ranks' {tag} episodes"))?;
        let mut parts: Vec<EvalReport> = parts
            .iter()
            .map(|p| serde_json::from_slice(p).context("a rank's evaluation report"))
            .collect::<Result<_>>()?;
        // Frames do not travel: rank 0 films episode 0 itself, as a single process does.
        parts[0].frames = std::mem::take(&mut report.frames);
        report = EvalReport::merge(parts);
    }
    if let Some(log) = log {
        write_eval(&run_dir.join(format!("{tag}.json")), &report, log, tag, step as i64)?;
    }
    Ok(report)
}

fn write_eval(path: &Path, report: &EvalReport, log: &mut EventWriter, tag: &str, step: i64) -> Result<()> {
    atomic::write(path, serde_json::to_string_pretty(report)?)?;
    log.add_scalar(&format!("{tag}/success_rate"), report.overall.rate as f32, step)?;
    // A strip of up to 16 frames of the first episode, side by side.
    if let Some(first) = report.frames.first() {
        let side = ((first.len() / 3) as f64).sqrt() as usize;
        let frames: Vec<&Vec<u8>> =
            report.frames.iter().step_by(report.frames.len().div_ceil(16).max(1)).collect();
        let width = side * frames.len();
        let mut strip = vec![0u8; side * width * 3];
        for (k, f) in frames.iter().enumerate() {
            for row in 0..side {
                let dst = (row * width + k * side) * 3;
                strip[dst..dst + side * 3].copy_from_slice(&f[row * side * 3..(row + 1) * side * 3]);
            }
        }
        log.add_image(&format!("{tag}/frames"), &strip, side as u32, width as u32, step)?;
    }
    log.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(overrides: &[&str]) -> TrainConfig {
        let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        TrainConfig::load(None, &overrides).unwrap()
    }

    #[test]
    fn a_rollout_shorter_than_a_tasks_limit_is_warned_of_under_group_advantages() {
        let limits = vec![("lift".to_string(), 36), ("put".to_string(), 64)];
        let w = rollout_window_warning(&config(&[]), &limits).unwrap();
        assert!(w.contains("ppo.rollout_steps = 40") && w.contains("1 of the 2 tasks: put (64)"), "{w}");
        assert!(w.contains("--set ppo.rollout_steps=64"), "{w}");
        assert_eq!(rollout_window_warning(&config(&["ppo.rollout_steps=64"]), &limits), None);
        assert_eq!(rollout_window_warning(&config(&[]), &limits[..1]), None, "the lift fits in 40");
        // Episodes capped to fit; GAE bootstraps truncated episodes, so every step counts there.
        assert_eq!(rollout_window_warning(&config(&["env.max_episode_steps=40"]), &limits), None);
        assert_eq!(rollout_window_warning(&config(&["ppo.advantage=\"gae\""]), &limits), None);
    }
}
