//! `vla-rl dist-check ppo-step --out DIR` (hidden; `tests/distributed.rs` runs it): one PPO
//! optimiser step of the tiny OpenVLA policy (LoRA adapters and the critic) on one fixed batch
//! of samples. Alone it steps on the whole batch; under `torchrun --nproc-per-node 2` rank 0
//! takes the first `--first-rank-samples` samples and rank 1 the rest (an uneven split, so the
//! loss scaling of `rl::update` matters), and the step all-reduces their gradients. Each rank
//! writes its trained weights before and after the step to `DIR/rank-K-{before,after}.safetensors`:
//! the test compares the ranks with each other and with the single process on the union.
//! `--init`, `--device`, `--lora-rank` and `--json` make the same step a measurement at other
//! sizes (scripts/device_check.sh: OpenVLA-7B shapes on a GPU).
//!
//! `vla-rl dist-check sft-step --out DIR`: a few SFT steps (`Actor::behaviour_cloning`) on a
//! small synthetic demo set, alone or with each step's batch split over the ranks. Each rank
//! writes its weights before and after to the same files, and the scalars it logged at every
//! step to `DIR/rank-K-sft.json`.
//!
//! `vla-rl dist-check rprm-step --out DIR`: the same for a few RPRM training steps
//! (`reward_model::train::train`, the config's `[rprm.train]` on the tiny VLM) on synthetic
//! labelled frames: the trained variables to `DIR/rank-K-{before,after}.safetensors`, the
//! losses to `DIR/rank-K-rprm.json`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{ensure, Result};
use clap::{Args, Subcommand, ValueEnum};
use dist::{Options, ProcessGroup, World};
use reward_model::train::{train, LabelledEpisode, TrainSettings};
use reward_model::Rprm;
use tch::{Device, Kind, Tensor};
use trainer::actors::{self, Actor, Draws};
use trainer::config::{ActorKind, DeviceChoice, SftConfig, TrainConfig};
use trainer::demos::DemoSet;
use trainer::rl::curriculum::{Candidates, Curriculum};
use trainer::rl::{Buffer, PpoTrainer};

// The variants name the subcommands: ppo-step, sft-step, rprm-step.
#[allow(clippy::enum_variant_names)]
#[derive(Subcommand)]
pub enum DistCheckCommand {
    /// One optimiser step on a fixed batch, split over the ranks.
    PpoStep(PpoStepArgs),
    /// A few SFT steps on a synthetic demo set, each batch split over the ranks.
    SftStep(SftStepArgs),
    /// A few RPRM training steps on synthetic frames, each batch split over the ranks.
    RprmStep(RprmStepArgs),
}

#[derive(Args)]
pub struct RprmStepArgs {
    /// Where every rank writes its trained variables and losses.
    #[arg(long)]
    pub out: PathBuf,
    /// Labelled frames, in episodes of 10 (the last shorter).
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
    /// Training steps.
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// `rprm.train.batch_size` (the global batch; fewer frames make the batch all of them).
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
}

/// `model.actor` of `dist-check sft-step` (its built-in tiny config).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CheckActor {
    Openvla,
    Hypervla,
}

/// What `dist-check sft-step` trains: behaviour cloning, or the OpenVLA actor's vision stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CheckStage {
    Sft,
    Vision,
}

impl From<CheckActor> for ActorKind {
    fn from(a: CheckActor) -> Self {
        match a {
            CheckActor::Openvla => ActorKind::Openvla,
            CheckActor::Hypervla => ActorKind::Hypervla,
        }
    }
}

#[derive(Args)]
pub struct SftStepArgs {
    /// Where every rank writes its weights and logged scalars.
    #[arg(long)]
    pub out: PathBuf,
    /// The actor, at the default config's built-in tiny size.
    #[arg(long, value_enum, default_value = "openvla")]
    pub actor: CheckActor,
    /// Samples (demo steps) in the synthetic demo set, in episodes of 8 steps (the last shorter).
    #[arg(long, default_value_t = 24)]
    pub samples: usize,
    /// `sft.steps` (SFT runs with `sft.random_shift_px = 2` and the cosine schedule).
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// `sft.batch_size` (the global batch; a demo set smaller than it makes the batch the whole set).
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// `vision`: the steps are the vision stage's (`vision.steps`, `vision.batch_size`).
    #[arg(long, value_enum, default_value = "sft")]
    pub stage: CheckStage,
}

#[derive(Args)]
pub struct PpoStepArgs {
    /// Where every rank writes its weights.
    #[arg(long)]
    pub out: PathBuf,
    /// Samples in the batch (one global minibatch).
    #[arg(long, default_value_t = 16)]
    pub samples: usize,
    /// With 2 ranks: rank 0's share of the samples.
    #[arg(long, default_value_t = 10)]
    pub first_rank_samples: usize,
    /// The policy: a built-in OpenVLA config (random weights) or a checkpoint folder.
    #[arg(long, default_value = "tiny")]
    pub init: String,
    /// Where the policy runs: cpu, cuda or cuda:N (as `model.device`).
    #[arg(long, default_value = "cpu", value_parser = crate::commands::bench::parse_device)]
    pub device: DeviceChoice,
    /// `ppo.lora_rank` (default: the config's).
    #[arg(long)]
    pub lora_rank: Option<i64>,
    /// Optimiser steps to take (each on the same batch; the timings of all are reported, the
    /// first one pays for the device's warm-up).
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    /// Do not write the trained weights (a 7B model's adapters are hundreds of MB).
    #[arg(long)]
    pub no_weights: bool,
    /// Also write what the step did and took as one JSON object here.
    #[arg(long, value_name = "FILE.json")]
    pub json: Option<PathBuf>,
}

pub fn run(command: DistCheckCommand) -> Result<()> {
    match command {
        DistCheckCommand::PpoStep(args) => ppo_step(args),
        DistCheckCommand::SftStep(args) => sft_step(args),
        DistCheckCommand::RprmStep(args) => rprm_step(args),
    }
}

/// The actor's trained variables as `actor.<name>`, the critic's as `critic.<name>`.
fn trained(policy: &dyn Actor) -> Vec<(String, Tensor)> {
    let mut out = Vec::new();
    for (prefix, vs) in [("actor", policy.actor_vs()), ("critic", policy.critic_vs())] {
        for (name, t) in vs.variables() {
            if t.requires_grad() {
                out.push((format!("{prefix}.{name}"), t.detach().to_device(Device::Cpu).copy()));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn save(policy: &dyn Actor, path: &Path) -> Result<()> {
    Tensor::write_safetensors(&trained(policy), path)?;
    Ok(())
}

/// This process's world (one process without launcher variables) and its group, with a
/// collective timeout of 120 s.
fn join() -> Result<(World, ProcessGroup)> {
    let world = World::from_env()?;
    let options = Options { timeout: Duration::from_secs(120), ..Options::default() };
    let group = ProcessGroup::new(&world, options)?;
    Ok((world, group))
}

fn ppo_step(a: PpoStepArgs) -> Result<()> {
    let (world, group) = join()?;
    let (rank, ranks) = (world.rank, world.world_size);
    ensure!(ranks <= 2, "dist-check ppo-step splits over 1 or 2 ranks");
    ensure!(ranks == 1 || a.first_rank_samples <= a.samples, "--first-rank-samples > --samples");
    let group = Arc::new(group);
    let s = a.samples;
    ensure!(a.steps >= 1, "--steps 0: take at least one step");
    let device = a.device.resolve()?;
    let mut overrides: Vec<String> = [
        format!("model.init={:?}", a.init),
        format!("ppo.minibatch_size={s}"),
        "ppo.epochs=1".into(),
        "ppo.grad_accum=1".into(),
        "ppo.critic_warmup_iterations=0".into(),
        "ppo.target_kl=0.0".into(),
        "ppo.entropy_coef=0.01".into(),
    ]
    .into();
    if let Some(r) = a.lora_rank {
        overrides.push(format!("ppo.lora_rank={r}"));
    }
    let config = TrainConfig::load(None, &overrides)?;
    // Each rank writes its own copy of the random initial weights (same seed: same weights).
    let scratch = a.out.join(format!("scratch-{rank}"));
    std::fs::create_dir_all(&scratch)?;
    let mut policy = actors::create(&config, &a.init, &scratch, device)?;
    policy.prepare_for_rl(&config.ppo, config.seed)?;

    // The fixed batch: random frames, acted on once (same seed on every rank: same samples).
    tch::manual_seed(1234);
    let images = Tensor::randint(256, [s as i64, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let instructions: Vec<String> = (0..s)
        .map(|i| ["pick up the blue can", "put the red block in the bowl"][i % 2].to_string())
        .collect();
    let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
    let envs: Vec<usize> = (0..s).collect();
    let started = Instant::now();
    let acted = policy.act(&images, &instr, &envs, &vec![true; s], 1.0, Draws::Global)?;
    crate::commands::bench::sync(device);
    let act_s = started.elapsed().as_secs_f64();
    let logp = Vec::<f32>::try_from(&acted.logp)?;
    let values = Vec::<f32>::try_from(&acted.values)?;
    let advantages: Vec<f32> = (0..s).map(|i| ((i * 7919) % 13) as f32 / 6.0 - 1.0).collect();
    let returns: Vec<f32> = (0..s).map(|i| (i % 3) as f32 * 0.5).collect();
    let buffer = Buffer::from_batch(acted.observation, acted.action, instructions, logp, values);
    let samples: Vec<usize> = match (ranks, rank) {
        (1, _) => (0..s).collect(),
        (_, 0) => (0..a.first_rank_samples).collect(),
        _ => (a.first_rank_samples..s).collect(),
    };

    if !a.no_weights {
        save(&*policy, &a.out.join(format!("rank-{rank}-before.safetensors")))?;
    }
    let mut trainer = PpoTrainer::new(
        &*policy,
        config.ppo.clone(),
        config.actor_lr(),
        Curriculum::new(config.curriculum),
        Candidates::default(),
        config.seed,
    )?;
    trainer.group = group.clone();
    // Wall seconds of each step, the device's queue drained (the optimiser's kernels too).
    let mut update_s = Vec::new();
    let mut stats = None;
    for _ in 0..a.steps {
        let started = Instant::now();
        stats = Some(trainer.update(&mut *policy, &buffer, &samples, &advantages, &returns)?);
        crate::commands::bench::sync(device);
        update_s.push(started.elapsed().as_secs_f64());
    }
    let stats = stats.expect("at least one step");
    if !a.no_weights {
        save(&*policy, &a.out.join(format!("rank-{rank}-after.safetensors")))?;
    }
    if let Some(path) = &a.json {
        let numel = |vs: &tch::nn::VarStore| -> i64 {
            vs.variables().values().filter(|t| t.requires_grad()).map(|t| t.numel() as i64).sum()
        };
        let v = serde_json::json!({
            "init": a.init,
            "device": String::from(a.device),
            "rank": rank,
            "world_size": ranks,
            "samples": samples.len(),
            "lora_rank": config.ppo.lora_rank,
            "actor_trained_parameters": numel(policy.actor_vs()),
            "critic_parameters": numel(policy.critic_vs()),
            "act_s": act_s,
            "update_s": update_s,
            "policy_loss": stats.policy_loss,
            "value_loss": stats.value_loss,
            "grad_norm": stats.grad_norm,
            "skipped_minibatches": stats.skipped,
            "peak_host_rss_mib": crate::commands::bench::peak_rss_mib(),
        });
        crate::commands::bench::write_json(path, &v)?;
    }
    println!(
        "rank {rank} of {ranks}: {} of {s} samples, policy loss {:+.6}, value loss {:.6}, grad norm {:.6}, actor {:016x}, critic {:016x}",
        samples.len(),
        stats.policy_loss,
        stats.value_loss,
        stats.grad_norm,
        dist::checksum(policy.actor_vs()),
        dist::checksum(policy.critic_vs())
    );
    Ok(())
}

/// `samples` demo steps of random frames and actions, in episodes of 8 steps, two instructions.
fn synthetic_demos(samples: usize) -> DemoSet {
    tch::manual_seed(4321);
    let n = samples as i64;
    let images = Tensor::randint(256, [n, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let motion = Tensor::randn([n, 6], (Kind::Float, Device::Cpu)).clamp(-1.0, 1.0) * 0.8;
    let gripper = Tensor::randn([n, 1], (Kind::Float, Device::Cpu)).sign();
    let episode_rows: Vec<(usize, usize)> =
        (0..samples).map(|i| (i / 8 * 8, (i / 8 * 8 + 8).min(samples))).collect();
    DemoSet {
        images,
        actions: Tensor::cat(&[motion, gripper], 1),
        instruction_ids: (0..samples).map(|i| (i / 8) % 2).collect(),
        instructions: vec!["pick up the blue can".into(), "put the red block in the bowl".into()],
        episodes: samples.div_ceil(8),
        episode_rows,
        scene: Ok(trainer::demos::SceneTargets {
            names: vec!["cube.x".into(), "cube.y".into(), "ee.z".into()],
            values: Tensor::randn([n, 3], (Kind::Float, Device::Cpu)) * 0.1,
        }),
    }
}

fn sft_step(a: SftStepArgs) -> Result<()> {
    let (world, group) = join()?;
    let rank = world.rank;
    ensure!(a.samples > 0 && a.steps > 0, "--samples and --steps must be at least 1");
    let actor = ActorKind::from(a.actor);
    let overrides = vec![format!("model.actor={:?}", actor.name())];
    let config = TrainConfig::load(None, &overrides)?;
    let scratch = a.out.join(format!("scratch-{rank}"));
    std::fs::create_dir_all(&scratch)?;
    let mut policy = actors::create(&config, config.initial_actor(), &scratch, Device::Cpu)?;
    let demos = synthetic_demos(a.samples);
    save(&*policy, &a.out.join(format!("rank-{rank}-before.safetensors")))?;
    // Shifted images and a cosine learning rate: ranks must draw every offset in step.
    let sft = SftConfig {
        steps: a.steps,
        batch_size: a.batch_size,
        random_shift_px: 2,
        lr_schedule: trainer::config::LrSchedule::Cosine,
        ..config.sft.clone()
    };
    let mut logged: Vec<serde_json::Value> = Vec::new();
    let mut log = |step: usize, scalars: &[(&str, f64)]| -> Result<()> {
        let values: serde_json::Map<String, serde_json::Value> =
            scalars.iter().map(|(k, v)| (k.to_string(), serde_json::json!(v))).collect();
        logged.push(serde_json::json!({ "step": step, "scalars": values }));
        Ok(())
    };
    let loss = match a.stage {
        CheckStage::Sft => {
            let none = trainer::run::sft_checkpoint::SftCheckpoints::none();
            policy.behaviour_cloning(&demos, &sft, config.seed, &mut log, &none, &group)?
        }
        CheckStage::Vision => {
            let vision = trainer::config::VisionStageConfig {
                steps: a.steps,
                batch_size: a.batch_size,
                ..Default::default()
            };
            policy.pretrain_vision(&demos, &vision, config.seed, &mut log, &group)?
        }
    };
    save(&*policy, &a.out.join(format!("rank-{rank}-after.safetensors")))?;
    let report = serde_json::json!({ "final_loss": loss, "steps": logged });
    crate::commands::bench::write_json(&a.out.join(format!("rank-{rank}-sft.json")), &report)?;
    println!(
        "rank {rank} of {}: {} {:?} steps of {} from {} samples, final loss {loss:.6}, actor {:016x}",
        world.world_size,
        a.steps,
        a.stage,
        a.batch_size.min(a.samples),
        a.samples,
        dist::checksum(policy.actor_vs())
    );
    Ok(())
}

/// `frames` frames in episodes of 10 whose brightness grows with their progress label.
fn synthetic_frames(frames: usize) -> Vec<LabelledEpisode> {
    tch::manual_seed(2468);
    (0..frames.div_ceil(10))
        .map(|k| {
            let len = (frames - 10 * k).min(10);
            let targets: Vec<f32> = (0..len).map(|t| (t as f32 + 1.0) / 10.0).collect();
            let level = Tensor::from_slice(&targets).view([-1, 1, 1, 1]) * 200.0 + 20.0;
            let noise = Tensor::randn([len as i64, 64, 64, 3], (Kind::Float, Device::Cpu)) * 8.0;
            LabelledEpisode {
                name: format!("synthetic/{k}"),
                instruction: ["pick up the blue can", "put the red block in the bowl"][k % 2].into(),
                success: true,
                images: (level + noise).clamp(0.0, 255.0).to_kind(Kind::Uint8),
                targets,
            }
        })
        .collect()
}

fn save_stores(stores: &[&tch::nn::VarStore], path: &Path) -> Result<()> {
    let mut named = Vec::new();
    for (k, vs) in stores.iter().enumerate() {
        for (name, t) in vs.variables() {
            if t.requires_grad() {
                named.push((format!("{k}.{name}"), t.detach().copy()));
            }
        }
    }
    Tensor::write_safetensors(&named, path)?;
    Ok(())
}

fn rprm_step(a: RprmStepArgs) -> Result<()> {
    let (world, group) = join()?;
    let rank = world.rank;
    ensure!(a.frames > 0 && a.steps > 0, "--frames and --steps must be at least 1");
    let config = TrainConfig::load(None, &[])?;
    let t = &config.rprm.train;
    let vlm = a.out.join(format!("scratch-{rank}"));
    openvla::checkpoint::init_random_with_seed(&openvla::OpenVlaConfig::builtin("tiny")?, &vlm, 0)?;
    let mut rprm = Rprm::from_vlm(&vlm, Device::Cpu, t, config.seed)?;
    save_stores(&rprm.trained_stores(), &a.out.join(format!("rank-{rank}-before.safetensors")))?;
    let settings = TrainSettings { steps: a.steps, batch_size: a.batch_size, lr: t.lr, seed: config.seed };
    let losses = train(&mut rprm, &synthetic_frames(a.frames), &settings, &group)?;
    save_stores(&rprm.trained_stores(), &a.out.join(format!("rank-{rank}-after.safetensors")))?;
    let report = serde_json::json!({ "losses": losses });
    crate::commands::bench::write_json(&a.out.join(format!("rank-{rank}-rprm.json")), &report)?;
    println!(
        "rank {rank} of {}: {} RPRM steps of {} from {} frames, last loss {:.6}",
        world.world_size,
        a.steps,
        a.batch_size.min(a.frames),
        a.frames,
        losses.last().copied().unwrap_or(f64::NAN)
    );
    Ok(())
}
