//! `vla-rl dist-check ppo-step --out DIR` (hidden; `tests/distributed.rs` runs it): one PPO
//! optimiser step of the tiny OpenVLA policy (LoRA adapters and the critic) on one fixed batch
//! of samples. Alone it steps on the whole batch; under `torchrun --nproc-per-node 2` rank 0
//! takes the first `--first-rank-samples` samples and rank 1 the rest (an uneven split, so the
//! loss scaling of `rl::update` matters), and the step all-reduces their gradients. Each rank
//! writes its trained weights before and after the step to `DIR/rank-K-{before,after}.safetensors`:
//! the test compares the ranks with each other and with the single process on the union.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{ensure, Result};
use clap::{Args, Subcommand};
use dist::{Options, ProcessGroup, World};
use tch::{Device, Kind, Tensor};
use trainer::actors::{self, Actor};
use trainer::config::TrainConfig;
use trainer::rl::curriculum::Curriculum;
use trainer::rl::{Buffer, PpoTrainer};

#[derive(Subcommand)]
pub enum DistCheckCommand {
    /// One optimiser step on a fixed batch, split over the ranks.
    PpoStep(PpoStepArgs),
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
}

pub fn run(command: DistCheckCommand) -> Result<()> {
    match command {
        DistCheckCommand::PpoStep(args) => ppo_step(args),
    }
}

/// The actor's trained variables as `actor.<name>`, the critic's as `critic.<name>`.
fn trained(policy: &dyn Actor) -> Vec<(String, Tensor)> {
    let mut out = Vec::new();
    for (prefix, vs) in [("actor", policy.actor_vs()), ("critic", policy.critic_vs())] {
        for (name, t) in vs.variables() {
            if t.requires_grad() {
                out.push((format!("{prefix}.{name}"), t.detach().copy()));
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

fn ppo_step(a: PpoStepArgs) -> Result<()> {
    let world = World::from_env()?;
    let (rank, ranks) = (world.rank, world.world_size);
    ensure!(ranks <= 2, "dist-check ppo-step splits over 1 or 2 ranks");
    ensure!(a.first_rank_samples <= a.samples, "--first-rank-samples > --samples");
    let options = Options { timeout: Duration::from_secs(120), ..Options::default() };
    let group = Arc::new(ProcessGroup::new(&world, options)?);
    let s = a.samples;
    let overrides: Vec<String> = [
        "model.init=\"tiny\"".to_string(),
        format!("ppo.minibatch_size={s}"),
        "ppo.epochs=1".into(),
        "ppo.grad_accum=1".into(),
        "ppo.critic_warmup_iterations=0".into(),
        "ppo.target_kl=0.0".into(),
        "ppo.entropy_coef=0.01".into(),
    ]
    .into();
    let config = TrainConfig::load(None, &overrides)?;
    // Each rank writes its own copy of the random initial weights (same seed: same weights).
    let scratch = a.out.join(format!("scratch-{rank}"));
    std::fs::create_dir_all(&scratch)?;
    let mut policy = actors::create(&config, "tiny", &scratch, Device::Cpu)?;
    policy.prepare_for_rl(&config.ppo, config.seed)?;

    // The fixed batch: random frames, acted on once (same seed on every rank: same samples).
    tch::manual_seed(1234);
    let images = Tensor::randint(256, [s as i64, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let instructions: Vec<String> = (0..s)
        .map(|i| ["pick up the blue can", "put the red block in the bowl"][i % 2].to_string())
        .collect();
    let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
    let envs: Vec<usize> = (0..s).collect();
    let acted = policy.act(&images, &instr, &envs, &vec![true; s], 1.0)?;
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

    save(&*policy, &a.out.join(format!("rank-{rank}-before.safetensors")))?;
    let mut trainer = PpoTrainer::new(
        &*policy,
        config.ppo.clone(),
        config.actor_lr(),
        Curriculum::new(config.curriculum),
        Vec::new(),
        config.seed,
    )?;
    trainer.group = group.clone();
    let stats = trainer.update(&mut *policy, &buffer, &samples, &advantages, &returns)?;
    save(&*policy, &a.out.join(format!("rank-{rank}-after.safetensors")))?;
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
