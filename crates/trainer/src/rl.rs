//! The PPO loop: roll out the policy in the vectorized environments, estimate advantages, update.
//!
//! One iteration, top to bottom:
//! 0. every env starts a fresh episode drawn by the curriculum, and the iteration's random
//!    generators are seeded from (seed, iteration): an iteration depends only on the weights,
//!    optimiser and curriculum state at its start, which is what a checkpoint holds, so a
//!    resumed run repeats the uninterrupted one exactly;
//! 1. rollout: `rollout_steps` batched steps of all envs with temperature sampling; the log-prob
//!    of each sampled action (sum over its 7 tokens) is stored as the old policy's;
//! 2. advantages: group-relative (`ppo.advantage = "group"`, the default: every `group_size`
//!    envs ran one layout, each first episode is compared with its group's) or GAE(γ, λ) over
//!    env steps, truncated episodes bootstrapping from V(final observation);
//! 3. `epochs` passes over shuffled minibatches: teacher-forced scoring of the stored tokens
//!    (from the cached patch embeddings when vision is frozen),
//!    the clipped surrogate + value loss − entropy bonus (`ppo.rs`), gradient clipping; the actor
//!    is not stepped during the first `critic_warmup_iterations`; approx-KL early stop.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rollout::{ResetSpec, VecEnv};
use tch::Tensor;

use crate::actor::Actor;
use crate::config::PpoSection;
use crate::curriculum::{Curriculum, Pair};
use crate::gae::{gae, group_advantages, normalize, StepEnd};
use crate::optim::AdamW;
use crate::policy::Policy;
use crate::ppo::{explained_variance, ppo_losses, Minibatch, PpoConfig};
use crate::tensorboard::EventWriter;
use reward_model::shaping::{shaping, Kind as RewardKind, Next};
use reward_model::{RewardConfig, Rprm};

/// Everything a rollout stores per (step, env), row-major [T][N]. An env that idles (with
/// group advantages, once its first episode is over) has placeholder rows: no stored
/// observation, zero reward and value, `Continue`; no update sample is ever one of them.
struct Buffer {
    /// What the update's scoring pass starts from, the actor's parts [B, ...] of each acted
    /// batch in acting order (`actor::Acted::observation`: e.g. cached patch embeddings, no
    /// vision pass in the update).
    observations: Vec<Vec<Tensor>>,
    /// The sampled actions in the actor's terms, [B, ...] per acted batch.
    actions: Vec<Tensor>,
    /// Per (step, env): its row in the concatenated `observations` and `actions`, if it acted.
    stored_row: Vec<Option<usize>>,
    stored: usize,
    instructions: Vec<String>,
    logp: Vec<f32>,
    values: Vec<f32>,
    /// Success reward + λ · shaping (what advantages see).
    rewards: Vec<f32>,
    /// The shaping part of each reward, for the logs.
    shaping: Vec<f32>,
    ends: Vec<StepEnd>,
}

/// A rollout's running state between blocks and steps.
struct RolloutState {
    buffer: Buffer,
    episodes: Vec<(String, bool, f32, u32)>,
    faults: u64,
    /// λ at this iteration and the γ of the shaping.
    coef: f64,
    gamma: f64,
    /// Per env: φ of its current observation, and the buffer row whose shaping waits for φ of
    /// the next one.
    phi: Vec<f32>,
    pending: Vec<Option<usize>>,
    rprm_secs: f64,
    /// Per env: its current frame is an episode's first.
    new_episode: Vec<bool>,
    /// Per env: it still acts and steps. With group advantages only first episodes are
    /// scored, so an env idles once its first one ends, and the rollout does no work for it.
    active: Vec<bool>,
    first_episode_only: bool,
    /// The engine's groups (one per worker), fixed for the rollout.
    groups: Vec<std::ops::Range<usize>>,
    side: i64,
}

/// A block's env step in flight: the rollout step, the block's envs, the active ones that were
/// stepped and their instructions when acted.
struct Sent {
    t: usize,
    envs: std::ops::Range<usize>,
    stepped: Vec<usize>,
    instructions: Vec<String>,
}

/// The current frames [B, H, W, 3] and instructions of envs `ids`.
fn observe(env: &VecEnv, ids: &[usize]) -> (Tensor, Vec<String>) {
    let len = env.layout().image_len();
    let side = env.layout().image_size as i64;
    let mut images = vec![0u8; ids.len() * len];
    for (out, &i) in images.chunks_mut(len).zip(ids) {
        out.copy_from_slice(env.obs(i).image);
    }
    let batch = Tensor::from_slice(&images).view([ids.len() as i64, side, side, 3]);
    (batch, ids.iter().map(|&i| env.instruction(i).to_string()).collect())
}

/// The dense reward's parts: the RPRM and how its progress enters the reward.
pub struct RewardShaper {
    pub config: RewardConfig,
    kind: RewardKind,
    rprm: Rprm,
    /// The RPRM's vision and projector are the policy's own, frozen: it scores the rollout's
    /// patch embeddings instead of running the vision towers again.
    shares_patches: bool,
}

impl RewardShaper {
    pub fn new(config: RewardConfig, rprm: Rprm, actor: &dyn Actor) -> Result<Self> {
        let kind = config.kind()?;
        let shares_patches = actor.openvla().is_some_and(|policy| {
            rprm.vision_frozen() && policy.vision_frozen() && same_vision(policy, &rprm)
        });
        Ok(Self { config, kind, rprm, shares_patches })
    }

    /// φ of a batch of observations: from the policy's patch embeddings when shared.
    fn progress(
        &mut self,
        images: &Tensor,
        patches: Option<&Tensor>,
        instructions: &[&str],
    ) -> Result<Vec<f32>> {
        match (self.shares_patches, patches) {
            (true, Some(p)) => self.rprm.score_patches(p, instructions),
            _ => self.rprm.score(images, instructions),
        }
    }
}

/// `ppo.actor_lr`, or `ppo.hypervla_actor_lr` for the HyperVLA actor.
fn actor_lr(config: &PpoSection, actor: &dyn Actor) -> f64 {
    if actor.kind() == "hypervla" {
        config.hypervla_actor_lr
    } else {
        config.actor_lr
    }
}

fn same_vision(policy: &Policy, rprm: &Rprm) -> bool {
    let ours = policy.checkpoint.vs.variables();
    let theirs = rprm.checkpoint.vs.variables();
    let vision: Vec<&String> = ours.keys().filter(|n| openvla::OpenVla::is_vision_variable(n)).collect();
    !vision.is_empty()
        && vision
            .iter()
            .all(|n| theirs.get(*n).is_some_and(|t| t.size() == ours[*n].size() && t.equal(&ours[*n])))
}

/// The trainer's RL state: optimisers, curriculum, RNG and the env's episode bookkeeping.
pub struct PpoTrainer {
    pub config: PpoSection,
    actor_opt: AdamW,
    critic_opt: AdamW,
    pub curriculum: Curriculum,
    candidates: Vec<Pair>,
    rng: ChaCha8Rng,
    current: Vec<Pair>,
    upcoming: Vec<Pair>,
    episode_return: Vec<f32>,
    /// Dense reward from the RPRM (`reward.kind` other than sparse).
    pub shaper: Option<RewardShaper>,
    seed: u64,
    pub iteration: usize,
    pub env_steps: u64,
    /// `env.overlap`: step each worker's envs while the next block's actions are inferred.
    pub overlap: bool,
}

pub struct IterationSummary {
    pub episodes: usize,
    pub success_rate: f64,
    pub env_steps_per_s: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub approx_kl: f64,
    /// Mean shaping reward per step (dense reward only).
    pub shaping_per_step: Option<f64>,
}

impl PpoTrainer {
    pub fn new(
        policy: &dyn Actor,
        config: PpoSection,
        curriculum: Curriculum,
        candidates: Vec<Pair>,
        seed: u64,
    ) -> Result<Self> {
        let actor_opt = AdamW::new(policy.actor_vs(), actor_lr(&config, policy), 0.0).eps(1e-5);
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
            episode_return: Vec::new(),
            shaper: None,
            iteration: 0,
            env_steps: 0,
            overlap: false,
        })
    }

    /// What a checkpoint saves of this trainer (with the policy's weights).
    pub fn checkpoint_parts<'a>(&self, policy: &'a dyn Actor) -> crate::checkpoint::Parts<'a> {
        crate::checkpoint::Parts {
            actor: policy.actor_vs(),
            critic: policy.critic_vs(),
            actor_optimizer: self.actor_opt.state_tensors(),
            critic_optimizer: self.critic_opt.state_tensors(),
            state: crate::checkpoint::TrainerState {
                format: crate::checkpoint::STATE_FORMAT.to_string(),
                iteration: self.iteration,
                env_steps: self.env_steps,
                seed: self.seed,
                actor_optimizer_steps: self.actor_opt.steps,
                critic_optimizer_steps: self.critic_opt.steps,
                curriculum: self.curriculum.clone(),
            },
        }
    }

    /// Continues from a checkpoint (whose weights `checkpoint::load` already copied in).
    pub fn restore(&mut self, loaded: crate::checkpoint::Loaded) -> Result<()> {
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

    fn draw(&mut self) -> Pair {
        self.curriculum.sample(&self.candidates, &mut self.rng).clone()
    }

    /// A pair's index is a fixed init state, or with `random_init_states` a random layout's seed.
    fn spec(&self, pair: &Pair) -> ResetSpec {
        if self.config.random_init_states > 0 {
            let seed = self.seed * 1_000_000 + u64::from(pair.1);
            ResetSpec { task: pair.0.clone(), init_state: None, seed }
        } else {
            ResetSpec { task: pair.0.clone(), init_state: Some(pair.1), seed: 0 }
        }
    }

    /// Starts every env on a curriculum draw (with group advantages, one draw per group).
    fn start(&mut self, env: &mut VecEnv) -> Result<()> {
        let n = env.num_envs();
        let group = if self.config.advantage == "group" { self.config.group_size.max(1) } else { 1 };
        let draws: Vec<Pair> = (0..n.div_ceil(group)).map(|_| self.draw()).collect();
        self.current = (0..n).map(|i| draws[i / group].clone()).collect();
        self.upcoming = (0..n).map(|_| self.draw()).collect();
        self.episode_return = vec![0.0; n];
        let specs: Vec<ResetSpec> = self.current.iter().map(|p| self.spec(p)).collect();
        env.reset(&specs)
    }

    pub fn iterate(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        log: &mut EventWriter,
    ) -> Result<IterationSummary> {
        let started = Instant::now();
        let iteration_seed =
            self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(self.iteration as u64);
        self.rng = ChaCha8Rng::seed_from_u64(iteration_seed);
        tch::manual_seed(iteration_seed as i64);
        self.start(env)?;
        policy.set_in_rollout(true);
        let rolled = self.rollout(policy, env, log);
        policy.set_in_rollout(false);
        let (buffer, episodes, last_values, rprm_secs) = rolled?;
        let rollout_secs = started.elapsed().as_secs_f64();
        let cfg = self.config.clone();
        let mut adv = gae(
            &buffer.rewards,
            &buffer.values,
            &buffer.ends,
            &last_values,
            cfg.gamma as f32,
            cfg.lambda as f32,
        );
        let explained = explained_variance(&buffer.values, &adv.returns);
        // The samples the update uses: all of them, or with group advantages the steps of
        // each env's first episode.
        let sample_ids: Vec<usize> = if cfg.advantage == "group" {
            let (a, valid) = group_advantages(&buffer.rewards, &buffer.ends, env.num_envs(), cfg.group_size);
            adv.advantages = a;
            if cfg.episode_weighting == "episode" {
                crate::gae::weight_by_episode(&mut adv.advantages, &valid, env.num_envs());
            }
            crate::gae::update_samples(&valid, &adv.advantages, cfg.skip_zero_advantage)
        } else {
            if cfg.normalize_advantages {
                normalize(&mut adv.advantages);
            }
            (0..buffer.rewards.len()).collect()
        };
        let update = self.update(policy, &buffer, &sample_ids, &adv.advantages, &adv.returns)?;
        self.iteration += 1;
        let step = self.env_steps as i64;
        let successes = episodes.iter().filter(|e| e.1).count();
        let success_rate = successes as f64 / episodes.len().max(1) as f64;
        let samples = buffer.rewards.len();
        let mut scalars: BTreeMap<&str, f64> = BTreeMap::new();
        scalars.insert("rollout/success_rate", success_rate);
        scalars.insert("rollout/episodes", episodes.len() as f64);
        if !episodes.is_empty() {
            scalars.insert(
                "rollout/episode_return",
                episodes.iter().map(|e| e.2 as f64).sum::<f64>() / episodes.len() as f64,
            );
            scalars.insert(
                "rollout/episode_length",
                episodes.iter().map(|e| e.3 as f64).sum::<f64>() / episodes.len() as f64,
            );
        }
        let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len().max(1) as f64;
        let shaping_mean = mean(&buffer.shaping);
        scalars.insert("reward/total_per_step", mean(&buffer.rewards));
        scalars.insert("reward/shaping_per_step", shaping_mean);
        scalars.insert("reward/success_per_step", mean(&buffer.rewards) - shaping_mean);
        if let Some(shaper) = &self.shaper {
            scalars.insert("reward/coef", shaper.config.coef_at(self.iteration - 1, cfg.iterations)?);
            scalars.insert("perf/rprm_seconds", rprm_secs);
        }
        scalars.insert("perf/env_steps_per_s", samples as f64 / rollout_secs);
        scalars.insert("perf/action_tokens_per_s", 7.0 * samples as f64 / rollout_secs);
        scalars.insert("perf/update_samples_per_s", update.samples as f64 / update.seconds);
        scalars.insert("loss/policy", update.policy_loss);
        scalars.insert("loss/value", update.value_loss);
        scalars.insert("loss/entropy", update.entropy);
        scalars.insert("ppo/approx_kl", update.approx_kl);
        scalars.insert("ppo/clip_fraction", update.clip_fraction);
        scalars.insert("ppo/explained_variance", explained);
        scalars.insert("ppo/grad_norm_actor", update.grad_norm);
        scalars.insert("ppo/epochs_run", update.epochs as f64);
        scalars.insert("ppo/samples_used", sample_ids.len() as f64);
        scalars.insert("ppo/skipped_updates", update.skipped as f64);
        scalars.insert(
            "lr/actor",
            if self.iteration <= cfg.critic_warmup_iterations { 0.0 } else { self.actor_opt.lr },
        );
        scalars.insert("lr/critic", cfg.critic_lr);
        for (name, value) in &scalars {
            log.add_scalar(name, *value as f32, step)?;
        }
        for (task, p) in self.curriculum.task_distribution(&self.candidates) {
            log.add_scalar(&format!("curriculum/{task}"), p as f32, step)?;
        }
        for (task, p) in per_task_success(&episodes) {
            log.add_scalar(&format!("rollout/success_rate/{task}"), p as f32, step)?;
        }
        log.flush()?;
        Ok(IterationSummary {
            episodes: episodes.len(),
            success_rate,
            env_steps_per_s: samples as f64 / rollout_secs,
            policy_loss: update.policy_loss,
            value_loss: update.value_loss,
            approx_kl: update.approx_kl,
            shaping_per_step: self.shaper.is_some().then_some(shaping_mean),
        })
    }

    /// Returns the buffer, finished episodes (task, success, return, length), V(s_T) and the
    /// seconds spent in the reward model.
    ///
    /// The envs act and step in blocks (`blocks`): one block of all envs, or with `env.overlap`
    /// one per worker. Each step, block by block: collect the block's previous env step and
    /// record it, act on its new frames, send its next env step, and go on to the next block
    /// while the worker steps. Everything per env (rewards, episode ends, curriculum draws)
    /// happens in env order either way; only the sampler's batches differ. With group
    /// advantages an env idles after its first episode: it is neither acted for nor stepped.
    #[allow(clippy::type_complexity)]
    fn rollout(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        log: &mut EventWriter,
    ) -> Result<(Buffer, Vec<(String, bool, f32, u32)>, Vec<f32>, f64)> {
        let n = env.num_envs();
        let t_len = self.config.rollout_steps;
        let groups = env.groups();
        // Each block: the engine's groups (workers) it is made of.
        let blocks: Vec<Vec<usize>> = if self.overlap {
            (0..groups.len()).map(|g| vec![g]).collect()
        } else {
            vec![(0..groups.len()).collect()]
        };
        let block_envs = |b: &[usize]| groups[b[0]].start..groups[*b.last().unwrap()].end;
        let mut r = RolloutState {
            buffer: Buffer {
                observations: Vec::with_capacity(t_len * blocks.len()),
                actions: Vec::with_capacity(t_len * blocks.len()),
                stored_row: Vec::with_capacity(t_len * n),
                stored: 0,
                instructions: Vec::with_capacity(t_len * n),
                logp: Vec::with_capacity(t_len * n),
                values: Vec::with_capacity(t_len * n),
                rewards: Vec::with_capacity(t_len * n),
                shaping: Vec::with_capacity(t_len * n),
                ends: Vec::with_capacity(t_len * n),
            },
            episodes: Vec::new(),
            faults: 0,
            // Dense reward: step t's shaping needs φ(s_{t+1}), known when the next observation is
            // scored (next step), or at once from the final observation when the episode ends.
            coef: match &self.shaper {
                Some(s) => s.config.coef_at(self.iteration, self.config.iterations)?,
                None => 0.0,
            },
            // Group advantages compare undiscounted episode returns: with γ = 1 potential shaping
            // sums to φ(s_T) − φ(s_0) over an episode (φ(s_0) is the group's common start), i.e.
            // partial credit for how far a failed episode got; γ < 1 would also tax time spent in
            // high-progress states.
            gamma: if self.config.advantage == "group" { 1.0 } else { self.config.gamma },
            phi: vec![0.0f32; n],
            pending: vec![None; n],
            rprm_secs: 0.0,
            // Every env starts an episode at t = 0 (`start`); later, those that reset last step.
            new_episode: vec![true; n],
            active: vec![true; n],
            first_episode_only: self.config.advantage == "group",
            groups: groups.clone(),
            side: env.layout().image_size as i64,
        };
        let mut in_flight: Vec<Option<Sent>> = blocks.iter().map(|_| None).collect();
        for t in 0..t_len {
            for (k, block) in blocks.iter().enumerate() {
                if let Some(sent) = in_flight[k].take() {
                    self.collect(policy, env, block, sent, &mut r)?;
                }
                let envs = block_envs(block);
                let (acted, sent) = self.act_and_send(policy, env, block, envs, t, &mut r)?;
                if let Some(acted) = acted {
                    r.buffer.observations.push(acted.observation);
                    r.buffer.actions.push(acted.action);
                }
                in_flight[k] = Some(sent);
            }
        }
        for (k, block) in blocks.iter().enumerate() {
            if let Some(sent) = in_flight[k].take() {
                self.collect(policy, env, block, sent, &mut r)?;
            }
        }
        if r.faults > 0 {
            log.add_scalar("rollout/lost_episodes", r.faults as f32, self.env_steps as i64)?;
        }
        let all: Vec<usize> = (0..n).collect();
        let (batch, instructions) = observe(env, &all);
        let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
        // Envs whose episode ended at the last step (or that idle) now show a new episode's
        // first frame; their value is never used (the ended episode bootstrapped from its final
        // observation).
        let last_values = Vec::<f32>::try_from(policy.values(&batch, &instr, &all)?)?;
        if let Some(shaper) = self.shaper.as_mut() {
            let timer = Instant::now();
            let last = shaper.progress(&batch, None, &instr)?;
            for (i, &phi_last) in last.iter().enumerate() {
                if let Some(j) = r.pending[i].take() {
                    let reward = shaping(shaper.kind, r.coef, r.gamma, r.phi[i], Next::State(phi_last));
                    r.buffer.rewards[j] += reward;
                    r.buffer.shaping[j] += reward;
                }
            }
            r.rprm_secs += timer.elapsed().as_secs_f64();
        }
        Ok((r.buffer, r.episodes, last_values, r.rprm_secs))
    }

    /// Step `t` of the envs `envs` (a block): act on the frames of its active envs, score them
    /// with the RPRM (completing the previous step's shaping), store what the update needs and
    /// send the actions to the block's workers. Returns what was acted (none if every env of
    /// the block idles).
    fn act_and_send(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        block: &[usize],
        envs: std::ops::Range<usize>,
        t: usize,
        r: &mut RolloutState,
    ) -> Result<(Option<crate::actor::Acted>, Sent)> {
        let ids: Vec<usize> = envs.clone().filter(|&i| r.active[i]).collect();
        if ids.is_empty() {
            let rows = envs.len();
            r.buffer.logp.extend(std::iter::repeat_n(0.0, rows));
            r.buffer.values.extend(std::iter::repeat_n(0.0, rows));
            r.buffer.stored_row.extend(std::iter::repeat_n(None, rows));
            return Ok((None, Sent { t, envs, stepped: ids, instructions: Vec::new() }));
        }
        let (batch, instructions) = observe(env, &ids);
        let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
        let new_episode: Vec<bool> = ids.iter().map(|&i| r.new_episode[i]).collect();
        let acted = policy.act(&batch, &instr, &ids, &new_episode, self.config.temperature)?;
        if let Some(shaper) = self.shaper.as_mut() {
            let timer = Instant::now();
            let now = shaper.progress(&batch, acted.observation.first(), &instr)?;
            for (k, &i) in ids.iter().enumerate() {
                if let Some(j) = r.pending[i].take() {
                    let reward = shaping(shaper.kind, r.coef, r.gamma, r.phi[i], Next::State(now[k]));
                    r.buffer.rewards[j] += reward;
                    r.buffer.shaping[j] += reward;
                    self.episode_return[i] += reward;
                }
                r.phi[i] = now[k];
            }
            r.rprm_secs += timer.elapsed().as_secs_f64();
        }
        let actions = policy.decode_actions(&acted.action)?;
        let (logp, values) = (Vec::<f32>::try_from(&acted.logp)?, Vec::<f32>::try_from(&acted.values)?);
        let mut k = 0;
        for i in envs.clone() {
            if r.active[i] {
                r.buffer.logp.push(logp[k]);
                r.buffer.values.push(values[k]);
                r.buffer.stored_row.push(Some(r.buffer.stored + k));
                k += 1;
            } else {
                r.buffer.logp.push(0.0);
                r.buffer.values.push(0.0);
                r.buffer.stored_row.push(None);
            }
        }
        r.buffer.stored += ids.len();
        for &g in block {
            let of_group: Vec<usize> = (0..ids.len()).filter(|&k| r.groups[g].contains(&ids[k])).collect();
            if of_group.is_empty() {
                continue;
            }
            let stepped: Vec<usize> = of_group.iter().map(|&k| ids[k]).collect();
            let group_actions: Vec<[f32; 7]> = of_group.iter().map(|&k| actions[k]).collect();
            let next: Vec<ResetSpec> = stepped.iter().map(|&i| self.spec(&self.upcoming[i])).collect();
            env.send_step_of(g, &stepped, &group_actions, &next)?;
        }
        Ok((Some(acted), Sent { t, envs, stepped: ids, instructions }))
    }

    /// Collects the block's env step sent by `act_and_send` and records it: rewards (and the
    /// shaping of ended episodes), episode ends with their bootstrap values, finished episodes
    /// and the curriculum's statistics and next draws; idle envs get placeholder rows.
    fn collect(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        block: &[usize],
        sent: Sent,
        r: &mut RolloutState,
    ) -> Result<()> {
        let Sent { t, envs, stepped, instructions } = sent;
        let n = env.num_envs();
        let side = r.side;
        let mut steps = Vec::with_capacity(stepped.len());
        for &g in block {
            if stepped.iter().any(|i| r.groups[g].contains(i)) {
                steps.extend(env.recv_step(g)?);
            }
        }
        self.env_steps += stepped.len() as u64;
        for (k, s) in steps.iter().enumerate() {
            r.new_episode[stepped[k]] = s.reset;
        }
        // Bootstrap values of truncated episodes from their final observations, batched.
        let truncated: Vec<usize> =
            (0..steps.len()).filter(|&k| steps[k].truncated && steps[k].fault.is_none()).collect();
        let mut bootstrap = BTreeMap::new();
        if !truncated.is_empty() {
            let finals: Vec<u8> =
                truncated.iter().flat_map(|&k| env.final_obs(stepped[k]).image.to_vec()).collect();
            let finals = Tensor::from_slice(&finals).view([truncated.len() as i64, side, side, 3]);
            let instr: Vec<&str> = truncated.iter().map(|&k| instructions[k].as_str()).collect();
            let ids: Vec<usize> = truncated.iter().map(|&k| stepped[k]).collect();
            let v = Vec::<f32>::try_from(policy.values(&finals, &instr, &ids)?)?;
            bootstrap.extend(truncated.iter().copied().zip(v));
        }
        // Shaping of the steps that ended an episode, from φ of its final observation.
        let mut final_shaping = vec![0.0f32; steps.len()];
        if let Some(shaper) = self.shaper.as_mut() {
            let timer = Instant::now();
            let ended: Vec<usize> =
                (0..steps.len()).filter(|&k| steps[k].reset && steps[k].fault.is_none()).collect();
            if !ended.is_empty() {
                let finals: Vec<u8> =
                    ended.iter().flat_map(|&k| env.final_obs(stepped[k]).image.to_vec()).collect();
                let finals = Tensor::from_slice(&finals).view([ended.len() as i64, side, side, 3]);
                let instr: Vec<&str> = ended.iter().map(|&k| instructions[k].as_str()).collect();
                let p = shaper.progress(&finals, None, &instr)?;
                for (e, &k) in ended.iter().enumerate() {
                    let next = if steps[k].terminated { Next::Terminal(p[e]) } else { Next::State(p[e]) };
                    final_shaping[k] = shaping(shaper.kind, r.coef, r.gamma, r.phi[stepped[k]], next);
                }
            }
            for (k, s) in steps.iter().enumerate() {
                if !s.reset {
                    r.pending[stepped[k]] = Some(t * n + stepped[k]);
                }
            }
            r.rprm_secs += timer.elapsed().as_secs_f64();
        }
        let mut stepped_steps = stepped.iter().zip(steps.iter().zip(instructions)).enumerate().peekable();
        for i in envs {
            let Some((k, (_, (s, instruction)))) = stepped_steps.next_if(|(_, (&e, _))| e == i) else {
                // An idle env's placeholder row.
                r.buffer.rewards.push(0.0);
                r.buffer.shaping.push(0.0);
                r.buffer.ends.push(StepEnd::Continue);
                r.buffer.instructions.push(String::new());
                continue;
            };
            r.buffer.rewards.push(s.reward + final_shaping[k]);
            r.buffer.shaping.push(final_shaping[k]);
            r.buffer.instructions.push(instruction);
            self.episode_return[i] += s.reward + final_shaping[k];
            r.buffer.ends.push(if s.terminated {
                StepEnd::Terminated
            } else if s.truncated {
                // A fault leaves no valid final observation: bootstrap from V(s_t).
                let v = bootstrap.get(&k).copied().unwrap_or(r.buffer.values[t * n + i]);
                StepEnd::Truncated { bootstrap_value: v }
            } else {
                StepEnd::Continue
            });
            if s.reset {
                let (task, init_state) = self.current[i].clone();
                if s.fault.is_some() {
                    r.faults += 1;
                } else {
                    self.curriculum.record(&task, init_state, s.success);
                    r.episodes.push((task, s.success, self.episode_return[i], s.episode_step));
                }
                self.episode_return[i] = 0.0;
                let drawn = self.draw();
                self.current[i] = std::mem::replace(&mut self.upcoming[i], drawn);
                if r.first_episode_only {
                    r.active[i] = false;
                }
            }
        }
        Ok(())
    }

    fn update(
        &mut self,
        policy: &mut dyn Actor,
        buffer: &Buffer,
        sample_ids: &[usize],
        advantages: &[f32],
        returns: &[f32],
    ) -> Result<UpdateStats> {
        let cfg = self.config.clone();
        let started = Instant::now();
        let samples = sample_ids.len();
        let device = policy.device();
        // Each observation part over all acted rows (`buffer.stored_row` maps samples to rows).
        let parts = buffer.observations.first().map_or(0, Vec::len);
        let observations: Vec<Tensor> = (0..parts)
            .map(|k| {
                let batches: Vec<&Tensor> = buffer.observations.iter().map(|o| &o[k]).collect();
                Tensor::cat(&batches, 0).to_device(device)
            })
            .collect();
        let actions = Tensor::cat(&buffer.actions, 0).to_device(device);
        let ppo = PpoConfig {
            clip_low: cfg.clip_low,
            clip_high: cfg.clip_high,
            value_clip: (cfg.value_clip > 0.0).then_some(cfg.value_clip),
            value_coef: cfg.value_coef,
            entropy_coef: cfg.entropy_coef,
        };
        let warmup = self.iteration < cfg.critic_warmup_iterations;
        let mut stats = UpdateStats::default();
        let mut order: Vec<usize> = sample_ids.to_vec();
        'epochs: for _ in 0..cfg.epochs {
            stats.epochs += 1;
            order.shuffle(&mut self.rng);
            let mut epoch_kl = Vec::new();
            for (m, chunk) in order.chunks(cfg.minibatch_size).enumerate() {
                let idx = chunk;
                let stored: Vec<i64> = idx
                    .iter()
                    .map(|&i| buffer.stored_row[i].map(|row| row as i64))
                    .collect::<Option<_>>()
                    .context("an update sample is an idle env's placeholder row")?;
                let rows = Tensor::from_slice(&stored).to_device(device);
                let obs: Vec<Tensor> = observations.iter().map(|o| o.index_select(0, &rows)).collect();
                let instructions: Vec<&str> = idx.iter().map(|&i| buffer.instructions[i].as_str()).collect();
                let taken = actions.index_select(0, &rows);
                let pick = |v: &[f32]| {
                    Tensor::from_slice(&idx.iter().map(|&i| v[i]).collect::<Vec<f32>>()).to_device(device)
                };
                let acted = policy.score(&obs, &instructions, &taken, cfg.temperature)?;
                let entropy = acted.entropy;
                let (old_logp, adv, old_v, ret) =
                    (pick(&buffer.logp), pick(advantages), pick(&buffer.values), pick(returns));
                let batch = Minibatch {
                    logp: &acted.logp,
                    old_logp: &old_logp,
                    advantages: &adv,
                    values: &acted.values,
                    old_values: &old_v,
                    returns: &ret,
                    entropy: &entropy,
                };
                let losses = ppo_losses(&batch, &ppo);
                let total =
                    if warmup { cfg.value_coef * &losses.value_loss } else { losses.total.shallow_clone() };
                if !total.double_value(&[]).is_finite() {
                    eprintln!("[ppo] non-finite loss in minibatch {m}: update skipped");
                    stats.skipped += 1;
                    self.actor_opt.zero_grad();
                    self.critic_opt.zero_grad();
                    continue;
                }
                (total / cfg.grad_accum as f64).backward();
                stats.add(&losses);
                epoch_kl.push(losses.approx_kl);
                if (m + 1) % cfg.grad_accum == 0 || (m + 1) * cfg.minibatch_size >= samples {
                    if !warmup {
                        stats.grad_norm = self.actor_opt.clip_grad_norm(cfg.max_grad_norm);
                        self.actor_opt.step();
                    }
                    self.critic_opt.clip_grad_norm(cfg.max_grad_norm);
                    self.critic_opt.step();
                    self.actor_opt.zero_grad();
                    self.critic_opt.zero_grad();
                }
            }
            let kl = epoch_kl.iter().sum::<f64>() / epoch_kl.len().max(1) as f64;
            if cfg.target_kl > 0.0 && kl > cfg.target_kl && !warmup {
                break 'epochs;
            }
        }
        stats.finish(samples * stats.epochs, started.elapsed().as_secs_f64());
        Ok(stats)
    }
}

#[derive(Default)]
struct UpdateStats {
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    grad_norm: f64,
    minibatches: usize,
    epochs: usize,
    skipped: usize,
    samples: usize,
    seconds: f64,
}

impl UpdateStats {
    fn add(&mut self, l: &crate::ppo::PpoLosses) {
        self.policy_loss += l.policy_loss.double_value(&[]);
        self.value_loss += l.value_loss.double_value(&[]);
        self.entropy += l.entropy.double_value(&[]);
        self.approx_kl += l.approx_kl;
        self.clip_fraction += l.clip_fraction;
        self.minibatches += 1;
    }
    fn finish(&mut self, samples: usize, seconds: f64) {
        let m = self.minibatches.max(1) as f64;
        for x in [
            &mut self.policy_loss,
            &mut self.value_loss,
            &mut self.entropy,
            &mut self.approx_kl,
            &mut self.clip_fraction,
        ] {
            *x /= m;
        }
        self.samples = samples;
        self.seconds = seconds.max(1e-9);
    }
}

fn per_task_success(episodes: &[(String, bool, f32, u32)]) -> BTreeMap<String, f64> {
    let mut counts: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    for (task, success, _, _) in episodes {
        let c = counts.entry(task.clone()).or_default();
        c.0 += f64::from(u8::from(*success));
        c.1 += 1.0;
    }
    counts.into_iter().map(|(t, (s, n))| (t, s / n)).collect()
}
