//! The rollout: `rollout_steps` batched steps of every env with temperature sampling, stored
//! for the update.
//!
//! The envs act and step in blocks: one block of all envs, or with `env.overlap` one per env
//! worker. Each step, block by block: collect the block's previous env step and record it, act
//! on its new frames, send its next env step, and go on to the next block while the worker
//! steps. Everything per env (rewards, episode ends, curriculum draws) happens in env order
//! either way; only the sampler's batches differ. With group advantages an env idles after its
//! first episode: it is neither acted for nor stepped.

use std::collections::BTreeMap;
use std::ops::Range;
use std::time::Instant;

use anyhow::Result;
use rollout::{ResetSpec, VecEnv};
use tch::Tensor;

use super::advantages::StepEnd;
use super::shaping::Shaping;
use super::PpoTrainer;
use crate::actors::{Actor, Draws, Observation, VisionInput};
use crate::config::Advantage;
use crate::rl::curriculum::Pair;

/// Everything a rollout stores per (step, env), row-major [T][N]. An env that idles (with
/// group advantages, once its first episode is over) has placeholder rows: no stored
/// observation, zero reward and value, `Continue`; no update sample is ever one of them.
pub struct Buffer {
    /// What the update's scoring pass starts from, one per acted batch in acting order.
    pub observations: Vec<Observation>,
    /// The sampled actions in the actor's terms, [B, ...] per acted batch.
    pub actions: Vec<Tensor>,
    /// Per (step, env): its row in the concatenated `observations` and `actions`, if it acted.
    pub stored_row: Vec<Option<usize>>,
    stored: usize,
    pub instructions: Vec<String>,
    pub logp: Vec<f32>,
    pub values: Vec<f32>,
    /// Success reward + λ · shaping (what advantages see).
    pub rewards: Vec<f32>,
    /// The shaping part of each reward, for the logs.
    pub shaping: Vec<f32>,
    pub ends: Vec<StepEnd>,
}

impl Buffer {
    fn with_capacity(rows: usize, batches: usize) -> Self {
        Self {
            observations: Vec::with_capacity(batches),
            actions: Vec::with_capacity(batches),
            stored_row: Vec::with_capacity(rows),
            stored: 0,
            instructions: Vec::with_capacity(rows),
            logp: Vec::with_capacity(rows),
            values: Vec::with_capacity(rows),
            rewards: Vec::with_capacity(rows),
            shaping: Vec::with_capacity(rows),
            ends: Vec::with_capacity(rows),
        }
    }

    /// A buffer of one acted batch whose rows are all samples (row b: observation b, action b),
    /// for updates on a fixed batch (`vla-rl dist-check ppo-step`); rewards are zero.
    pub fn from_batch(
        observation: Observation,
        actions: Tensor,
        instructions: Vec<String>,
        logp: Vec<f32>,
        values: Vec<f32>,
    ) -> Self {
        let rows = logp.len();
        Self {
            observations: vec![observation],
            actions: vec![actions],
            stored_row: (0..rows).map(Some).collect(),
            stored: rows,
            instructions,
            logp,
            values,
            rewards: vec![0.0; rows],
            shaping: vec![0.0; rows],
            ends: vec![StepEnd::Continue; rows],
        }
    }

    /// An idle env's row at acting time: nothing stored.
    fn push_idle_action(&mut self) {
        self.logp.push(0.0);
        self.values.push(0.0);
        self.stored_row.push(None);
    }

    /// An idle env's row at collecting time.
    fn push_idle_outcome(&mut self) {
        self.rewards.push(0.0);
        self.shaping.push(0.0);
        self.ends.push(StepEnd::Continue);
        self.instructions.push(String::new());
    }
}

/// A finished episode of the rollout (serialisable: with several ranks, every rank's episodes
/// are gathered for the logs and the curriculum).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    pub task: String,
    pub init_state: u32,
    pub success: bool,
    /// Undiscounted return, shaping included.
    pub total_reward: f32,
    /// Env steps.
    pub length: u32,
}

/// What a rollout gives the update and the logs.
pub struct Rollout {
    pub buffer: Buffer,
    /// Finished episodes, in the order they ended (episodes cut by an env fault are not here).
    pub episodes: Vec<Episode>,
    /// V of every env's observation after the last step (GAE's bootstrap).
    pub last_values: Vec<f32>,
    /// Episodes cut by an env fault (a worker crashed or hung).
    pub lost_episodes: u64,
    /// The dense reward (`None`: sparse).
    pub shaping: Option<super::DenseReward>,
}

/// Wall seconds of the rollout's stages, added up (`vla-rl bench rollout`): the timing hook
/// of the one rollout the trainer runs.
#[derive(Debug, Clone, Default)]
pub struct RolloutTimings {
    /// Episode draws and env resets at the rollout's start.
    pub reset: f64,
    /// Waiting for env steps (physics + render + IPC) while the main process had nothing else.
    pub env_step: f64,
    /// Env stepping that ran while the main process computed (overlapped blocks): send to
    /// reply, an upper bound.
    pub env_in_flight: f64,
    /// Gathering frames and instructions.
    pub observe: f64,
    /// The actor's batched forward (its own stages: `Policy::stage_timings`).
    pub act: f64,
    /// The actor's actions -> env actions.
    pub decode: f64,
    /// Log-probs, values and observations into the buffer, actions sent.
    pub store: f64,
    /// Values of final observations (truncated episodes) and of the last observations.
    pub bootstrap: f64,
    /// The reward model.
    pub rprm: f64,
}

/// Adds the seconds `f` takes to `slot` when timing.
fn timed<T>(slot: Option<&mut f64>, f: impl FnOnce() -> T) -> T {
    match slot {
        Some(s) => {
            let timer = Instant::now();
            let out = f();
            *s += timer.elapsed().as_secs_f64();
            out
        }
        None => f(),
    }
}

/// A rollout in progress.
struct State<'t> {
    buffer: Buffer,
    episodes: Vec<Episode>,
    lost_episodes: u64,
    shaping: Option<Shaping>,
    /// Per env: the return of its episode so far.
    returns: Vec<f32>,
    /// Per env: its current frame is an episode's first.
    new_episode: Vec<bool>,
    /// Per env: it still acts and steps. With group advantages only first episodes are
    /// scored, so an env idles once its first one ends, and the rollout does no work for it.
    active: Vec<bool>,
    first_episode_only: bool,
    /// The envs of each env worker, fixed for the rollout.
    worker_envs: Vec<Range<usize>>,
    side: i64,
    timings: Option<&'t mut RolloutTimings>,
}

impl State<'_> {
    fn time(&mut self, stage: fn(&mut RolloutTimings) -> &mut f64) -> Option<&mut f64> {
        self.timings.as_deref_mut().map(stage)
    }
}

/// A block's env step in flight: the rollout step, the block's envs, the active ones that were
/// stepped, their instructions when acted and when it was sent.
struct Sent {
    t: usize,
    envs: Range<usize>,
    stepped: Vec<usize>,
    instructions: Vec<String>,
    at: Instant,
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

/// The final observations [B, H, W, 3] of envs `ids` (their episodes just ended).
fn final_frames(env: &VecEnv, ids: &[usize], side: i64) -> Tensor {
    let finals: Vec<u8> = ids.iter().flat_map(|&i| env.final_obs(i).image.to_vec()).collect();
    Tensor::from_slice(&finals).view([ids.len() as i64, side, side, 3])
}

impl PpoTrainer {
    /// Which (task, init state) an env runs next.
    fn draw(&mut self) -> Pair {
        self.curriculum.sample(&self.candidates, &mut self.rng)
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
        let group = if self.config.advantage == Advantage::Group { self.config.group_size.max(1) } else { 1 };
        let draws: Vec<Pair> = (0..n.div_ceil(group)).map(|_| self.draw()).collect();
        self.current = (0..n).map(|i| draws[i / group].clone()).collect();
        self.upcoming = (0..n).map(|_| self.draw()).collect();
        let specs: Vec<ResetSpec> = self.current.iter().map(|p| self.spec(p)).collect();
        env.reset(&specs)
    }

    /// One rollout of the policy in `env` (module docs); `timings`: the stages' seconds.
    pub fn rollout(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        mut timings: Option<&mut RolloutTimings>,
    ) -> Result<Rollout> {
        timed(timings.as_deref_mut().map(|t| &mut t.reset), || self.start(env))?;
        policy.set_in_rollout(true);
        let rolled = self.roll(policy, env, timings);
        policy.set_in_rollout(false);
        rolled
    }

    fn roll(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        timings: Option<&mut RolloutTimings>,
    ) -> Result<Rollout> {
        let n = env.num_envs();
        let t_len = self.config.rollout_steps;
        let worker_envs = env.groups();
        // Each block: the env workers it is made of.
        let blocks: Vec<Vec<usize>> = if self.overlap {
            (0..worker_envs.len()).map(|w| vec![w]).collect()
        } else {
            vec![(0..worker_envs.len()).collect()]
        };
        let block_envs = |b: &[usize]| worker_envs[b[0]].start..worker_envs[*b.last().unwrap()].end;
        let shaping = self.shaper.take().map(|shaper| {
            Shaping::new(
                shaper,
                self.iteration,
                self.config.iterations,
                self.config.advantage,
                self.config.gamma,
                n,
            )
        });
        let mut r = State {
            buffer: Buffer::with_capacity(t_len * n, t_len * blocks.len()),
            episodes: Vec::new(),
            lost_episodes: 0,
            shaping,
            returns: vec![0.0; n],
            // Every env starts an episode at t = 0 (`start`); later, those that reset last step.
            new_episode: vec![true; n],
            active: vec![true; n],
            first_episode_only: self.config.advantage == Advantage::Group,
            worker_envs: worker_envs.clone(),
            side: env.layout().image_size as i64,
            timings,
        };
        let mut in_flight: Vec<Option<Sent>> = blocks.iter().map(|_| None).collect();
        for t in 0..t_len {
            for (k, block) in blocks.iter().enumerate() {
                if let Some(sent) = in_flight[k].take() {
                    self.collect(policy, env, block, sent, &mut r)?;
                }
                in_flight[k] = Some(self.act_and_send(policy, env, block, block_envs(block), t, &mut r)?);
            }
        }
        for (k, block) in blocks.iter().enumerate() {
            if let Some(sent) = in_flight[k].take() {
                self.collect(policy, env, block, sent, &mut r)?;
            }
        }
        let all: Vec<usize> = (0..n).collect();
        let (batch, instructions) = timed(r.time(|t| &mut t.observe), || observe(env, &all));
        let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
        // Envs whose episode ended at the last step (or that idle) now show a new episode's
        // first frame; their value is never used (the ended episode bootstrapped from its final
        // observation).
        let last_values = timed(r.time(|t| &mut t.bootstrap), || -> Result<Vec<f32>> {
            Ok(Vec::<f32>::try_from(policy.values(&batch, &instr, &all)?)?)
        })?;
        // The steps still waiting complete from φ of the last observations.
        if let Some(shaping) = r.shaping.as_mut() {
            for (_, row, reward) in shaping.observe(&batch, None, &instr, &all)? {
                r.buffer.rewards[row] += reward;
                r.buffer.shaping[row] += reward;
            }
        }
        let shaping =
            r.shaping.as_ref().map(|s| super::DenseReward { coef: s.coef(), rprm_seconds: s.seconds });
        if let (Some(t), Some(s)) = (r.timings.as_deref_mut(), &shaping) {
            t.rprm += s.rprm_seconds;
        }
        self.shaper = r.shaping.map(|s| s.shaper);
        Ok(Rollout {
            buffer: r.buffer,
            episodes: r.episodes,
            last_values,
            lost_episodes: r.lost_episodes,
            shaping,
        })
    }

    /// Step `t` of the envs `envs` (a block): act on the frames of its active envs, score them
    /// with the RPRM (completing the previous step's shaping), store what the update needs and
    /// send the actions to the block's workers.
    fn act_and_send(
        &mut self,
        policy: &mut dyn Actor,
        env: &mut VecEnv,
        block: &[usize],
        envs: Range<usize>,
        t: usize,
        r: &mut State<'_>,
    ) -> Result<Sent> {
        let ids: Vec<usize> = envs.clone().filter(|&i| r.active[i]).collect();
        if ids.is_empty() {
            for _ in envs.clone() {
                r.buffer.push_idle_action();
            }
            return Ok(Sent { t, envs, stepped: ids, instructions: Vec::new(), at: Instant::now() });
        }
        let (batch, instructions) = timed(r.time(|t| &mut t.observe), || observe(env, &ids));
        let instr: Vec<&str> = instructions.iter().map(String::as_str).collect();
        let new_episode: Vec<bool> = ids.iter().map(|&i| r.new_episode[i]).collect();
        let temperature = self.config.temperature;
        let acted = timed(r.time(|t| &mut t.act), || {
            policy.act(&batch, &instr, &ids, &new_episode, temperature, Draws::Global)
        })?;
        if let Some(shaping) = r.shaping.as_mut() {
            let patches = match &acted.observation.vision {
                VisionInput::Patches(p) => Some(p),
                VisionInput::Images(_) => None,
            };
            for (k, row, reward) in shaping.observe(&batch, patches, &instr, &ids)? {
                r.buffer.rewards[row] += reward;
                r.buffer.shaping[row] += reward;
                r.returns[ids[k]] += reward;
            }
        }
        let tasks: Vec<&str> = ids.iter().map(|&i| env.task(i)).collect();
        let actions = timed(r.time(|t| &mut t.decode), || policy.decode_actions(&acted.action, &tasks))?;
        let store = Instant::now();
        let (logp, values) = (Vec::<f32>::try_from(&acted.logp)?, Vec::<f32>::try_from(&acted.values)?);
        let mut k = 0;
        for i in envs.clone() {
            if r.active[i] {
                r.buffer.logp.push(logp[k]);
                r.buffer.values.push(values[k]);
                r.buffer.stored_row.push(Some(r.buffer.stored + k));
                k += 1;
            } else {
                r.buffer.push_idle_action();
            }
        }
        r.buffer.stored += ids.len();
        r.buffer.observations.push(acted.observation);
        r.buffer.actions.push(acted.action);
        for &w in block {
            let of_worker: Vec<usize> =
                (0..ids.len()).filter(|&k| r.worker_envs[w].contains(&ids[k])).collect();
            if of_worker.is_empty() {
                continue;
            }
            let stepped: Vec<usize> = of_worker.iter().map(|&k| ids[k]).collect();
            let worker_actions: Vec<[f32; 7]> = of_worker.iter().map(|&k| actions[k]).collect();
            let next: Vec<ResetSpec> = stepped.iter().map(|&i| self.spec(&self.upcoming[i])).collect();
            env.send_step_of(w, &stepped, &worker_actions, &next)?;
        }
        if let Some(s) = r.time(|t| &mut t.store) {
            *s += store.elapsed().as_secs_f64();
        }
        Ok(Sent { t, envs, stepped: ids, instructions, at: Instant::now() })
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
        r: &mut State<'_>,
    ) -> Result<()> {
        let Sent { t, envs, stepped, instructions, at } = sent;
        let n = env.num_envs();
        let waited = Instant::now();
        let mut steps = Vec::with_capacity(stepped.len());
        for &w in block {
            if stepped.iter().any(|i| r.worker_envs[w].contains(i)) {
                steps.extend(env.recv_step(w)?);
            }
        }
        if let Some(tm) = r.timings.as_deref_mut() {
            tm.env_step += waited.elapsed().as_secs_f64();
            tm.env_in_flight += at.elapsed().as_secs_f64();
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
            let ids: Vec<usize> = truncated.iter().map(|&k| stepped[k]).collect();
            let finals = final_frames(env, &ids, r.side);
            let instr: Vec<&str> = truncated.iter().map(|&k| instructions[k].as_str()).collect();
            let v = timed(r.time(|t| &mut t.bootstrap), || -> Result<Vec<f32>> {
                Ok(Vec::<f32>::try_from(policy.values(&finals, &instr, &ids)?)?)
            })?;
            bootstrap.extend(truncated.iter().copied().zip(v));
        }
        // Shaping of the steps that ended an episode, from φ of its final observation; the
        // others wait for φ of their next observation.
        let mut final_shaping = vec![0.0f32; steps.len()];
        if let Some(shaping) = r.shaping.as_mut() {
            let ended: Vec<usize> =
                (0..steps.len()).filter(|&k| steps[k].reset && steps[k].fault.is_none()).collect();
            if !ended.is_empty() {
                let ids: Vec<usize> = ended.iter().map(|&k| stepped[k]).collect();
                let finals = final_frames(env, &ids, r.side);
                let instr: Vec<&str> = ended.iter().map(|&k| instructions[k].as_str()).collect();
                let terminated: Vec<bool> = ended.iter().map(|&k| steps[k].terminated).collect();
                let shaped = shaping.episode_ends(&finals, &instr, &ids, &terminated)?;
                for (&k, s) in ended.iter().zip(shaped) {
                    final_shaping[k] = s;
                }
            }
            for (k, s) in steps.iter().enumerate() {
                if !s.reset {
                    shaping.wait(stepped[k], t * n + stepped[k]);
                }
            }
        }
        let mut stepped_steps = stepped.iter().zip(steps.iter().zip(instructions)).enumerate().peekable();
        for i in envs {
            let Some((k, (_, (s, instruction)))) = stepped_steps.next_if(|(_, (&e, _))| e == i) else {
                r.buffer.push_idle_outcome();
                continue;
            };
            r.buffer.rewards.push(s.reward + final_shaping[k]);
            r.buffer.shaping.push(final_shaping[k]);
            r.buffer.instructions.push(instruction);
            r.returns[i] += s.reward + final_shaping[k];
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
                    r.lost_episodes += 1;
                } else {
                    self.curriculum.record(&task, init_state, s.success);
                    r.episodes.push(Episode {
                        task,
                        init_state,
                        success: s.success,
                        total_reward: r.returns[i],
                        length: s.episode_step,
                    });
                }
                r.returns[i] = 0.0;
                let drawn = self.draw();
                self.current[i] = std::mem::replace(&mut self.upcoming[i], drawn);
                if r.first_episode_only {
                    r.active[i] = false;
                }
            }
        }
        Ok(())
    }
}
