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
//!
//! With several ranks (`group`, torchrun or srun; docs/DISTRIBUTED.md) each rank runs this on
//! its own envs, with generators seeded from (seed, iteration, rank); what must be global is
//! made so by collectives, in the same order on every rank: the rollout's episodes (gathered:
//! the logs and the curriculum's counts, replayed in rank order, so every rank's curriculum is
//! the same), its counts and sums; advantage statistics (GAE normalisation, the mean episode
//! length); and in the update the gradients, the KL early stop and the logged means. With one
//! process none of this runs: no collective, no extra operation.

pub mod advantages;
pub mod curriculum;
pub mod ppo;
pub mod rollout;
pub mod shaping;
pub mod update;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use ::rollout::VecEnv;
use anyhow::{Context, Result};
use dist::{ProcessGroup, ReduceOp};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::actors::Actor;
use crate::config::{Advantage, EpisodeWeighting, PpoSection};
use crate::optim::AdamW;
use advantages::{
    episode_lengths, gae, group_advantages, normalize, scale_by_episode_length, standardize, update_samples,
    weight_by_episode,
};
use curriculum::{Candidates, Curriculum, Pair};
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
    candidates: Candidates,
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
    /// The ranks training together (a single process by default: every collective a no-op).
    pub group: Arc<ProcessGroup>,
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
    /// The dense reward this iteration (`None`: sparse).
    pub shaping: Option<DenseReward>,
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

/// What the dense reward did in an iteration.
pub struct DenseReward {
    /// λ, the shaping's weight.
    pub coef: f64,
    /// Seconds spent in the RPRM.
    pub rprm_seconds: f64,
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

/// A rollout's numbers for the report: this rank's, or with several ranks every rank's.
struct Totals {
    episodes: Vec<Episode>,
    rows: usize,
    /// Σ reward and Σ shaping over the rows.
    reward_sum: f64,
    shaping_sum: f64,
    lost_episodes: u64,
    /// Wall seconds (with several ranks, the slowest rank's).
    rollout_seconds: f64,
    rprm_seconds: Option<f64>,
}

impl Totals {
    fn local(rollout: &Rollout, rollout_seconds: f64) -> Self {
        let sum = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>();
        let b = &rollout.buffer;
        Self {
            episodes: rollout.episodes.clone(),
            rows: b.rewards.len(),
            reward_sum: sum(&b.rewards),
            shaping_sum: sum(&b.shaping),
            lost_episodes: rollout.lost_episodes,
            rollout_seconds,
            rprm_seconds: rollout.shaping.as_ref().map(|s| s.rprm_seconds),
        }
    }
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
        candidates: Candidates,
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
            group: Arc::new(ProcessGroup::single()),
        })
    }

    /// One PPO iteration: rollout, advantages, update, summary.
    pub fn iterate(&mut self, policy: &mut dyn Actor, env: &mut VecEnv) -> Result<IterationReport> {
        let started = Instant::now();
        self.seed_iteration();
        let before = self.group.is_distributed().then(|| (self.curriculum.clone(), self.env_steps));
        let rollout = self.rollout(policy, env, None)?;
        let rollout_seconds = started.elapsed().as_secs_f64();
        let mut totals = Totals::local(&rollout, rollout_seconds);
        if let Some((curriculum, env_steps)) = before {
            self.merge_rollouts(&mut totals, curriculum, env_steps)?;
        }
        let estimates = self.advantages(&rollout, env.num_envs())?;
        let update = self.update(
            policy,
            &rollout.buffer,
            &estimates.samples,
            &estimates.advantages,
            &estimates.returns,
        )?;
        self.iteration += 1;
        Ok(self.summary(rollout, totals, estimates, update))
    }

    /// Seeds the curriculum's draws, the minibatch order and libtorch's sampling from
    /// (seed, iteration), and with several ranks the rank: rank 0's seeds are a single
    /// process's.
    pub fn seed_iteration(&mut self) {
        let mut iteration_seed =
            self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(self.iteration as u64);
        let rank = self.group.rank() as u64;
        if rank > 0 {
            iteration_seed ^= rank.wrapping_mul(0xD1B5_4A32_D192_ED03).rotate_left(17);
        }
        self.rng = ChaCha8Rng::seed_from_u64(iteration_seed);
        tch::manual_seed(iteration_seed as i64);
    }

    /// With several ranks: every rank's episodes (in rank order) and totals, the curriculum
    /// rebuilt from its state before the rollout with every rank's outcomes, the env steps
    /// counted over the ranks.
    fn merge_rollouts(&mut self, totals: &mut Totals, curriculum: Curriculum, env_steps: u64) -> Result<()> {
        let g = &self.group;
        let mine = serde_json::to_vec(&totals.episodes)?;
        let mut episodes = Vec::new();
        for (rank, bytes) in g.all_gather_bytes(&mine)?.iter().enumerate() {
            let theirs: Vec<Episode> =
                serde_json::from_slice(bytes).with_context(|| format!("rank {rank}'s episodes"))?;
            episodes.extend(theirs);
        }
        self.curriculum = curriculum;
        for e in &episodes {
            self.curriculum.record(&e.task, e.init_state, e.success);
        }
        totals.episodes = episodes;
        let mut sums = [
            totals.rows as f64,
            totals.reward_sum,
            totals.shaping_sum,
            totals.lost_episodes as f64,
            (self.env_steps - env_steps) as f64,
        ];
        g.all_reduce_f64(&mut sums, ReduceOp::Sum)?;
        let mut slowest = [totals.rollout_seconds, totals.rprm_seconds.unwrap_or(0.0)];
        g.all_reduce_f64(&mut slowest, ReduceOp::Max)?;
        totals.rows = sums[0] as usize;
        totals.reward_sum = sums[1];
        totals.shaping_sum = sums[2];
        totals.lost_episodes = sums[3] as u64;
        self.env_steps = env_steps + sums[4] as u64;
        totals.rollout_seconds = slowest[0];
        totals.rprm_seconds = totals.rprm_seconds.map(|_| slowest[1]);
        Ok(())
    }

    /// GAE, or group-relative advantages over first episodes (`ppo.advantage`); with several
    /// ranks the statistics over envs (normalisation, mean episode length, explained variance)
    /// are every rank's.
    fn advantages(&self, rollout: &Rollout, envs: usize) -> Result<Estimates> {
        let cfg = &self.config;
        let b = &rollout.buffer;
        let distributed = self.group.is_distributed();
        let mut adv =
            gae(&b.rewards, &b.values, &b.ends, &rollout.last_values, cfg.gamma as f32, cfg.lambda as f32);
        let explained_variance = if distributed {
            self.global_explained_variance(&b.values, &adv.returns)?
        } else {
            ppo::explained_variance(&b.values, &adv.returns)
        };
        let samples = match cfg.advantage {
            Advantage::Group => {
                let (a, valid) =
                    group_advantages(&b.rewards, &b.ends, envs, cfg.group_size, cfg.group_std_floor);
                adv.advantages = a;
                if cfg.episode_weighting == EpisodeWeighting::Episode {
                    if distributed {
                        let lengths = episode_lengths(&valid, envs);
                        let mut s = [
                            lengths.iter().sum::<usize>() as f64,
                            lengths.iter().filter(|&&l| l > 0).count() as f64,
                        ];
                        self.group.all_reduce_f64(&mut s, ReduceOp::Sum)?;
                        if s[1] > 0.0 {
                            let mean = s[0] as usize as f32 / s[1] as usize as f32;
                            scale_by_episode_length(&mut adv.advantages, &valid, &lengths, mean);
                        }
                    } else {
                        weight_by_episode(&mut adv.advantages, &valid, envs);
                    }
                }
                update_samples(&valid, &adv.advantages, cfg.skip_zero_advantage)
            }
            Advantage::Gae => {
                if cfg.normalize_advantages {
                    if distributed {
                        self.global_normalize(&mut adv.advantages)?;
                    } else {
                        normalize(&mut adv.advantages);
                    }
                }
                (0..b.rewards.len()).collect()
            }
        };
        Ok(Estimates { advantages: adv.advantages, returns: adv.returns, samples, explained_variance })
    }

    /// `normalize` with the mean and variance of every rank's advantages (two passes).
    fn global_normalize(&self, advantages: &mut [f32]) -> Result<()> {
        let mut s = [advantages.len() as f64, advantages.iter().map(|&a| a as f64).sum::<f64>()];
        self.group.all_reduce_f64(&mut s, ReduceOp::Sum)?;
        let n = s[0];
        if n < 2.0 {
            return Ok(());
        }
        let mean = s[1] / n;
        let mut sq = [advantages.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>()];
        self.group.all_reduce_f64(&mut sq, ReduceOp::Sum)?;
        standardize(advantages, mean, sq[0] / (n - 1.0));
        Ok(())
    }

    /// `ppo::explained_variance` over every rank's rows (from their sums).
    fn global_explained_variance(&self, values: &[f32], returns: &[f32]) -> Result<f64> {
        let mut s = [0.0f64; 5];
        for (&r, &v) in returns.iter().zip(values) {
            let (r, d) = (r as f64, (r - v) as f64);
            s[0] += 1.0;
            s[1] += r;
            s[2] += r * r;
            s[3] += d;
            s[4] += d * d;
        }
        self.group.all_reduce_f64(&mut s, ReduceOp::Sum)?;
        let n = s[0].max(1.0);
        let var_returns = s[2] / n - (s[1] / n).powi(2);
        if var_returns <= 0.0 {
            return Ok(f64::NAN);
        }
        Ok(1.0 - (s[4] / n - (s[3] / n).powi(2)) / var_returns)
    }

    fn summary(&self, rollout: Rollout, t: Totals, e: Estimates, update: UpdateStats) -> IterationReport {
        IterationReport {
            rows: t.rows,
            samples_used: update.global_samples.unwrap_or(e.samples.len()),
            reward_per_step: t.reward_sum / t.rows.max(1) as f64,
            shaping_per_step: t.shaping_sum / t.rows.max(1) as f64,
            shaping: rollout
                .shaping
                .as_ref()
                .zip(t.rprm_seconds)
                .map(|(s, rprm_seconds)| DenseReward { coef: s.coef, rprm_seconds }),
            rollout_seconds: t.rollout_seconds,
            explained_variance: e.explained_variance,
            actor_lr: if self.iteration <= self.config.critic_warmup_iterations {
                0.0
            } else {
                self.actor_opt.lr
            },
            critic_lr: self.config.critic_lr,
            task_distribution: self.curriculum.task_distribution(&self.candidates),
            lost_episodes: t.lost_episodes,
            episodes: t.episodes,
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
