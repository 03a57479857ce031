//! PPO for VLA policies, the algorithm alone: no file I/O, no logging (`run/` writes what an
//! iteration reports).
//!
//! One iteration (`PpoTrainer::iterate`), top to bottom:
//! 0. the iteration's random generators are seeded from (seed, iteration): an iteration depends
//!    only on the weights, optimiser and curriculum state at its start, which is what a
//!    checkpoint holds, so a resumed run repeats the uninterrupted one exactly;
//! 1. rollout (`rollout.rs`): every env starts a fresh episode drawn by the curriculum
//!    (`curriculum.rs`), then `rollout_steps` batched steps of all envs with temperature
//!    sampling; the log-prob of each sampled action is stored as the old policy's, and a dense
//!    reward adds its shaping (`shaping.rs`);
//! 2. advantages (`advantages.rs`): group-relative (`ppo.advantage = "group"`, the default:
//!    every `group_size` envs ran one layout, each first episode is compared with its group's)
//!    or GAE(γ, λ) over env steps, truncated episodes bootstrapping from V(final observation);
//! 3. update (`update.rs`): `epochs` passes over shuffled minibatches of the clipped surrogate,
//!    value loss and entropy bonus (`ppo.rs`); only the critic trains during the first
//!    `critic_warmup_iterations`;
//! 4. summary: what the iteration did, for the logs.

pub mod advantages;
pub mod curriculum;
pub mod ppo;
pub mod rollout;
pub mod shaping;
pub mod update;

use std::collections::BTreeMap;
use std::time::Instant;

use ::rollout::VecEnv;
use anyhow::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::actors::Actor;
use crate::config::{Advantage, EpisodeWeighting, PpoSection};
use crate::optim::AdamW;
use advantages::{gae, group_advantages, normalize, update_samples, weight_by_episode};
use curriculum::{Curriculum, Pair};
pub use rollout::{Buffer, Episode, Rollout, RolloutTimings};
pub use shaping::RewardShaper;
use update::UpdateStats;

/// The trainer's RL state: optimisers, curriculum, RNG and the envs' episode draws.
pub struct PpoTrainer {
    pub config: PpoSection,
    actor_opt: AdamW,
    critic_opt: AdamW,
    pub curriculum: Curriculum,
    /// Every (task, init state) an RL episode may start from.
    candidates: Vec<Pair>,
    rng: ChaCha8Rng,
    /// Per env: the pair it runs, and the one it starts when that episode ends.
    current: Vec<Pair>,
    upcoming: Vec<Pair>,
    /// Dense reward from the RPRM (`reward.kind` other than sparse).
    pub shaper: Option<RewardShaper>,
    seed: u64,
    pub iteration: usize,
    pub env_steps: u64,
    /// `env.overlap`: step each worker's envs while the next block's actions are inferred.
    pub overlap: bool,
}

/// What one iteration did.
pub struct IterationReport {
    /// The rollout's finished episodes.
    pub episodes: Vec<Episode>,
    /// Episodes cut by env faults.
    pub lost_episodes: u64,
    /// Buffer rows (env steps, idle envs' placeholders included) and the samples updated on.
    pub rows: usize,
    pub samples_used: usize,
    /// Mean reward per buffer row, and its shaping part.
    pub reward_per_step: f64,
    pub shaping_per_step: f64,
    /// The dense reward's λ this iteration and its model's seconds (`None`: sparse).
    pub shaping: Option<(f64, f64)>,
    /// Rollout wall seconds (episode starts included).
    pub rollout_seconds: f64,
    pub update: UpdateStats,
    pub explained_variance: f64,
    /// The actor's learning rate this iteration (0 during the critic's warm-up).
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// The curriculum's sampling distribution over tasks after the iteration.
    pub task_distribution: BTreeMap<String, f64>,
}

impl IterationReport {
    pub fn success_rate(&self) -> f64 {
        self.episodes.iter().filter(|e| e.success).count() as f64 / self.episodes.len().max(1) as f64
    }

    pub fn env_steps_per_s(&self) -> f64 {
        self.rows as f64 / self.rollout_seconds
    }

    /// Rollout success per task.
    pub fn task_success(&self) -> BTreeMap<String, f64> {
        let mut counts: BTreeMap<String, (f64, f64)> = BTreeMap::new();
        for e in &self.episodes {
            let c = counts.entry(e.task.clone()).or_default();
            c.0 += f64::from(u8::from(e.success));
            c.1 += 1.0;
        }
        counts.into_iter().map(|(t, (s, n))| (t, s / n)).collect()
    }
}

/// The trainer's state in an RL checkpoint (`state.json`; `run::checkpoint` writes and reads
/// it). All randomness of iteration k derives from (seed, k), so no generator state is needed.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct TrainerState {
    pub format: String,
    /// Completed PPO iterations.
    pub iteration: usize,
    pub env_steps: u64,
    pub seed: u64,
    pub actor_optimizer_steps: i64,
    pub critic_optimizer_steps: i64,
    pub curriculum: Curriculum,
}

pub const STATE_FORMAT: &str = "vla_rl.rl_checkpoint.v1";

/// What an RL checkpoint saves, borrowed from the trainer and the policy.
pub struct Snapshot<'a> {
    pub actor: &'a tch::nn::VarStore,
    pub critic: &'a tch::nn::VarStore,
    pub actor_optimizer: Vec<(String, tch::Tensor)>,
    pub critic_optimizer: Vec<(String, tch::Tensor)>,
    pub state: TrainerState,
}

/// What loading an RL checkpoint gives back besides the weights it copies into the policy.
pub struct Restored {
    pub state: TrainerState,
    pub actor_optimizer: Vec<(String, tch::Tensor)>,
    pub critic_optimizer: Vec<(String, tch::Tensor)>,
}

/// Advantages, value targets and the samples the update uses.
struct Estimates {
    advantages: Vec<f32>,
    returns: Vec<f32>,
    samples: Vec<usize>,
    explained_variance: f64,
}

impl PpoTrainer {
    pub fn new(
        policy: &dyn Actor,
        config: PpoSection,
        actor_lr: f64,
        curriculum: Curriculum,
        candidates: Vec<Pair>,
        seed: u64,
    ) -> Result<Self> {
        let actor_opt = AdamW::new(policy.actor_vs(), actor_lr, 0.0).eps(1e-5);
        let critic_opt = AdamW::new(policy.critic_vs(), config.critic_lr, 0.0).eps(1e-5);
        Ok(Self {
            config,
            actor_opt,
            critic_opt,
            curriculum,
            candidates,
            rng: ChaCha8Rng::seed_from_u64(seed),
            seed,
            current: Vec::new(),
            upcoming: Vec::new(),
            shaper: None,
            iteration: 0,
            env_steps: 0,
            overlap: false,
        })
    }

    /// One PPO iteration: rollout, advantages, update, summary.
    pub fn iterate(&mut self, policy: &mut dyn Actor, env: &mut VecEnv) -> Result<IterationReport> {
        let started = Instant::now();
        self.seed_iteration();
        let rollout = self.rollout(policy, env, None)?;
        let rollout_seconds = started.elapsed().as_secs_f64();
        let estimates = self.advantages(&rollout, env.num_envs());
        let update = self.update(
            policy,
            &rollout.buffer,
            &estimates.samples,
            &estimates.advantages,
            &estimates.returns,
        )?;
        self.iteration += 1;
        Ok(self.summary(rollout, estimates, update, rollout_seconds))
    }

    /// Seeds the curriculum's draws, the minibatch order and libtorch's sampling from
    /// (seed, iteration).
    pub fn seed_iteration(&mut self) {
        let iteration_seed =
            self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(self.iteration as u64);
        self.rng = ChaCha8Rng::seed_from_u64(iteration_seed);
        tch::manual_seed(iteration_seed as i64);
    }

    /// GAE, or group-relative advantages over first episodes (`ppo.advantage`).
    fn advantages(&self, rollout: &Rollout, envs: usize) -> Estimates {
        let cfg = &self.config;
        let b = &rollout.buffer;
        let mut adv =
            gae(&b.rewards, &b.values, &b.ends, &rollout.last_values, cfg.gamma as f32, cfg.lambda as f32);
        let explained_variance = ppo::explained_variance(&b.values, &adv.returns);
        let samples = match cfg.advantage {
            Advantage::Group => {
                let (a, valid) = group_advantages(&b.rewards, &b.ends, envs, cfg.group_size);
                adv.advantages = a;
                if cfg.episode_weighting == EpisodeWeighting::Episode {
                    weight_by_episode(&mut adv.advantages, &valid, envs);
                }
                update_samples(&valid, &adv.advantages, cfg.skip_zero_advantage)
            }
            Advantage::Gae => {
                if cfg.normalize_advantages {
                    normalize(&mut adv.advantages);
                }
                (0..b.rewards.len()).collect()
            }
        };
        Estimates { advantages: adv.advantages, returns: adv.returns, samples, explained_variance }
    }

    fn summary(
        &self,
        rollout: Rollout,
        e: Estimates,
        update: UpdateStats,
        rollout_seconds: f64,
    ) -> IterationReport {
        let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len().max(1) as f64;
        let b = &rollout.buffer;
        IterationReport {
            rows: b.rewards.len(),
            samples_used: e.samples.len(),
            reward_per_step: mean(&b.rewards),
            shaping_per_step: mean(&b.shaping),
            shaping: rollout.shaping_coef.zip(rollout.rprm_seconds),
            rollout_seconds,
            explained_variance: e.explained_variance,
            actor_lr: if self.iteration <= self.config.critic_warmup_iterations {
                0.0
            } else {
                self.actor_opt.lr
            },
            critic_lr: self.config.critic_lr,
            task_distribution: self.curriculum.task_distribution(&self.candidates),
            lost_episodes: rollout.lost_episodes,
            episodes: rollout.episodes,
            update,
        }
    }

    /// What a checkpoint saves of this trainer (with the policy's weights).
    pub fn snapshot<'a>(&self, policy: &'a dyn Actor) -> Snapshot<'a> {
        Snapshot {
            actor: policy.actor_vs(),
            critic: policy.critic_vs(),
            actor_optimizer: self.actor_opt.state_tensors(),
            critic_optimizer: self.critic_opt.state_tensors(),
            state: TrainerState {
                format: STATE_FORMAT.to_string(),
                iteration: self.iteration,
                env_steps: self.env_steps,
                seed: self.seed,
                actor_optimizer_steps: self.actor_opt.steps,
                critic_optimizer_steps: self.critic_opt.steps,
                curriculum: self.curriculum.clone(),
            },
        }
    }

    /// Continues from a checkpoint (whose weights `run::checkpoint::load` already copied in).
    pub fn restore(&mut self, loaded: Restored) -> Result<()> {
        let state = loaded.state;
        anyhow::ensure!(
            state.seed == self.seed,
            "the checkpoint was written by a run with seed {}, this run has seed {}",
            state.seed,
            self.seed
        );
        self.actor_opt.load_state(loaded.actor_optimizer, state.actor_optimizer_steps)?;
        self.critic_opt.load_state(loaded.critic_optimizer, state.critic_optimizer_steps)?;
        self.curriculum = state.curriculum;
        self.iteration = state.iteration;
        self.env_steps = state.env_steps;
        Ok(())
    }
}
