//! `VecEnv`: N environments in K worker processes, stepped as one batch.
//!
//! Each worker serves a contiguous block of environments. A step sends every worker its actions,
//! then collects the replies against a deadline. A rollout may also step the workers' blocks one
//! at a time (`groups`, `send_step`, `recv_step`): while one block steps, the caller infers the
//! next actions of another, so env stepping hides behind inference.
//!
//! # Faults
//! Every wait on a worker is bounded: a step (its request written to the worker's pipe and its
//! reply) and a reset of running workers by [`VecEnvConfig::step_timeout`], the start of a
//! worker process by [`VecEnvConfig::start_timeout`]. A worker that dies, misses its deadline
//! (hung, or stopped by `SIGSTOP`), or breaks the protocol is killed and started again, whether
//! the fault happened mid-step or while it sat idle between steps; the episodes it was running end
//! as truncated with the reason in [`EnvStep::fault`], and the run goes on. Every restart is
//! logged on stderr (`[rollout] worker W (envs ..) restarted (reason): ...`), counted in
//! [`FaultStats::worker_restarts`] ([`VecEnv::restarts`]) and kept in [`VecEnv::recent_restarts`].

use std::io::{BufReader, ErrorKind, Write};
use std::ops::Range;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, ensure, Context, Result};
use crossbeam_channel::{Receiver, RecvTimeoutError};

use crate::protocol::{
    encode_message, read_message, LiberoProtocol, Request, ResetSpec, Response, SlotInfo, SlotLayout,
    SlotStep,
};
use crate::shm::{ObsRef, SharedObs};
use crate::worker::WORKER_ENV;

/// What to do with an action component outside [-1, 1] (NaN is always an error).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutOfRange {
    Reject,
    Clip,
}

#[derive(Clone, Debug)]
pub struct VecEnvConfig {
    /// Task of each environment's first episode; its length is the number of environments.
    pub tasks: Vec<String>,
    pub image_size: u32,
    pub wrist_camera: bool,
    /// How LIBERO tasks' frames become the image (built-in tasks ignore it).
    pub libero_protocol: LiberoProtocol,
    pub workers: usize,
    /// Longest a running worker may take to answer a step of all its environments (auto-resets
    /// included) or a reset of all of them ([`VecEnv::reset`]) before it is declared hung, killed
    /// and restarted. The clock starts when the request is sent, and covers writing it.
    pub step_timeout: Duration,
    /// Longest a new worker process may take to start (Python imports, MuJoCo loads) and create
    /// its environments. Only process starts wait this long; see `step_timeout` for the rest.
    pub start_timeout: Duration,
    pub out_of_range: OutOfRange,
    /// Executable run as a worker (with `VLA_RL_ENV_WORKER=1`); default: this program.
    pub worker_exe: Option<PathBuf>,
    /// Attempts in a row to restart one worker (start it and reset its envs) after which the
    /// engine gives up and returns the error.
    pub max_restarts: usize,
    /// 0, or a step limit shorter than the tasks' own: an episode then ends as truncated after
    /// this many steps (smoke runs on LIBERO's long episodes).
    pub max_episode_steps: u32,
}

impl VecEnvConfig {
    pub fn new(tasks: Vec<String>, image_size: u32, workers: usize) -> Self {
        Self {
            tasks,
            image_size,
            wrist_camera: false,
            libero_protocol: LiberoProtocol::default(),
            workers,
            step_timeout: Duration::from_secs(30),
            start_timeout: Duration::from_secs(120),
            out_of_range: OutOfRange::Reject,
            worker_exe: None,
            max_restarts: 3,
            max_episode_steps: 0,
        }
    }
}

/// One environment's outcome of a step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EnvStep {
    pub reward: f32,
    /// The episode ended by the task's own criterion (success).
    pub terminated: bool,
    /// The episode was cut: step limit, a raised exception, or a worker fault. Bootstrap from
    /// the final observation's value, except for faults (the final observation is not valid).
    pub truncated: bool,
    pub success: bool,
    pub episode_step: u32,
    /// The episode ended and the env was reset: `obs` holds the next episode's first observation
    /// and, unless `fault` is set, `final_obs` the last observation of the finished episode.
    pub reset: bool,
    /// Why the episode ended abnormally: a Python exception or a worker fault.
    pub fault: Option<String>,
}

/// Counters a run reports ([`VecEnv::stats`]); they only grow.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FaultStats {
    /// Workers replaced after a fault (crash, hang, stop, protocol break), mid-step or idle:
    /// one per fault, counted once the new worker runs. The trainer logs it as `env/restarts`.
    pub worker_restarts: u64,
    /// Episodes ended by a worker fault or an exception in the environment.
    pub lost_episodes: u64,
    /// Restart attempts that failed (the new worker did not start or could not reset its envs);
    /// after [`VecEnvConfig::max_restarts`] in a row the engine returns the error.
    pub failed_restarts: u64,
}

/// One worker restart, as logged on stderr ([`VecEnv::recent_restarts`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WorkerRestart {
    /// The worker (= the group of [`VecEnv::groups`]) and the envs it serves.
    pub worker: usize,
    pub envs: Range<usize>,
    /// What went wrong, e.g. `did not answer in time (stopped by a signal, e.g. SIGSTOP)`.
    pub reason: String,
    pub old_pid: u32,
    pub new_pid: u32,
}

impl std::fmt::Display for WorkerRestart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let WorkerRestart { worker, envs, reason, old_pid, new_pid } = self;
        write!(f, "worker {worker} (envs {envs:?}) restarted ({reason}): pid {old_pid} -> {new_pid}")
    }
}

/// What a restart during [`VecEnv::reset`] does to the envs' episodes (for the log line).
const RESTARTED_IN_RESET: &str = "its envs start the episodes of this reset";

/// How many restarts [`VecEnv::recent_restarts`] keeps.
pub const RECENT_RESTARTS: usize = 32;

struct WorkerProc {
    child: Child,
    /// Non-blocking: every write has a deadline ([`write_bounded`]).
    stdin: ChildStdin,
    replies: Receiver<Result<Response>>,
    slots: Range<usize>,
}

/// A step sent to a worker and not yet collected: the envs stepped and the specs they restart
/// with, the deadline, and whether the request could be written.
struct PendingStep {
    envs: Vec<usize>,
    next: Vec<ResetSpec>,
    deadline: Instant,
    sent: Result<(), String>,
}

pub struct VecEnv {
    config: VecEnvConfig,
    shm: SharedObs,
    workers: Vec<WorkerProc>,
    /// The task each environment is running now, and the spec its next episode starts with.
    tasks: Vec<String>,
    infos: Vec<SlotInfo>,
    stats: FaultStats,
    /// The latest restarts, oldest first (at most [`RECENT_RESTARTS`]).
    recent_restarts: Vec<WorkerRestart>,
    /// Per worker: its step in flight, if any.
    pending: Vec<Option<PendingStep>>,
}

impl VecEnv {
    /// Starts the workers and creates the environments; they still need a [`VecEnv::reset`].
    pub fn new(config: VecEnvConfig) -> Result<Self> {
        let n = config.tasks.len();
        if n == 0 {
            bail!("no environments: give at least one task");
        }
        let workers = config.workers.clamp(1, n);
        let probe = probe_proprio_dim(&config)?;
        let layout = SlotLayout {
            image_size: config.image_size,
            wrist_camera: config.wrist_camera,
            proprio_len: probe,
            libero_protocol: config.libero_protocol,
        };
        let shm = SharedObs::create(layout, n)?;
        let mut env = VecEnv {
            tasks: config.tasks.clone(),
            infos: Vec::new(),
            workers: Vec::new(),
            shm,
            stats: FaultStats::default(),
            recent_restarts: Vec::new(),
            pending: (0..workers).map(|_| None).collect(),
            config: VecEnvConfig { workers, ..config },
        };
        let per = n.div_ceil(workers);
        for w in 0..workers {
            let slots = (w * per)..((w + 1) * per).min(n);
            let (proc_, infos) = env.start_worker(slots)?;
            env.workers.push(proc_);
            env.infos.extend(infos);
        }
        Ok(env)
    }

    pub fn num_envs(&self) -> usize {
        self.tasks.len()
    }
    pub fn layout(&self) -> SlotLayout {
        self.shm.layout()
    }
    pub fn task(&self, env: usize) -> &str {
        &self.tasks[env]
    }
    pub fn instruction(&self, env: usize) -> &str {
        &self.infos[env].instruction
    }
    pub fn max_steps(&self, env: usize) -> u32 {
        self.infos[env].max_steps
    }
    /// Fault counters so far: worker restarts, lost episodes, failed restart attempts.
    pub fn stats(&self) -> FaultStats {
        self.stats
    }
    /// Workers restarted so far (`stats().worker_restarts`): what the trainer logs as
    /// `env/restarts`.
    pub fn restarts(&self) -> u64 {
        self.stats.worker_restarts
    }
    /// The latest worker restarts, oldest first (the last [`RECENT_RESTARTS`]), as logged.
    pub fn recent_restarts(&self) -> &[WorkerRestart] {
        &self.recent_restarts
    }
    /// Process ids of the workers (for monitoring, and for fault tests).
    pub fn worker_pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.child.id()).collect()
    }
    /// The current observation of `env`.
    pub fn obs(&self, env: usize) -> ObsRef<'_> {
        self.shm.obs(env, false)
    }
    /// The last observation of the episode that `env` finished at the latest step with `reset`.
    pub fn final_obs(&self, env: usize) -> ObsRef<'_> {
        self.shm.obs(env, true)
    }

    /// Copies all current images into `dst` ([N, H, W, 3] uint8), environments in parallel.
    pub fn copy_images(&self, dst: &mut [u8]) {
        self.copy_images_of(0..self.num_envs(), dst);
    }

    /// Copies the current images of envs `envs` into `dst` ([len, H, W, 3] uint8).
    pub fn copy_images_of(&self, envs: Range<usize>, dst: &mut [u8]) {
        let len = self.shm.layout().image_len();
        assert!(envs.end <= self.num_envs(), "envs {envs:?} of {}", self.num_envs());
        assert_eq!(dst.len(), len * envs.len(), "destination is not [{}, H, W, 3]", envs.len());
        // One thread: a frame is a few kB, and waking a thread pool per call (rayon's, which then
        // spins) cost more than the copies and took CPU from the env workers (docs/BENCHMARKS.md).
        for (k, out) in dst.chunks_mut(len).enumerate() {
            out.copy_from_slice(self.obs(envs.start + k).image);
        }
    }

    /// Starts a new episode in every environment. All workers reset at once, each within
    /// [`VecEnvConfig::step_timeout`]; one that dies, hangs or is stopped is restarted (logged and
    /// counted) and resets its envs to `specs` as a new worker.
    pub fn reset(&mut self, specs: &[ResetSpec]) -> Result<()> {
        self.check_len(specs.len(), "reset specs")?;
        ensure!(
            self.pending.iter().all(Option::is_none),
            "reset while a step is in flight (recv_step first)"
        );
        let resets_of = |slots: Range<usize>| -> Vec<(usize, ResetSpec)> {
            slots.map(|s| (s, specs[s].clone())).collect()
        };
        // Every worker gets its request before any reply is awaited, under one deadline.
        let deadline = deadline_after(self.config.step_timeout);
        let sent: Vec<Result<(), String>> = (0..self.workers.len())
            .map(|w| {
                let request = Request::Reset { resets: resets_of(self.workers[w].slots.clone()) };
                self.send(w, &request, deadline)
            })
            .collect();
        // Every reply is collected (none left behind to answer a later request) before any error.
        let replies: Vec<Result<Response, String>> = sent
            .into_iter()
            .enumerate()
            .map(|(w, sent)| sent.and_then(|()| self.receive(w, deadline)))
            .collect();
        let mut failed = None;
        for (w, reply) in replies.into_iter().enumerate() {
            let slots = self.workers[w].slots.clone();
            let infos = match reply {
                Ok(Response::Reset { infos }) => infos,
                Ok(Response::Failed { message }) => {
                    failed.get_or_insert_with(|| anyhow!("resetting envs {slots:?}: {message}"));
                    continue;
                }
                Ok(other) => {
                    let reason = format!("broke the protocol (answered {other:?} to Reset)");
                    self.restart(w, &reason, resets_of(slots.clone()), RESTARTED_IN_RESET)?
                }
                Err(reason) => self.restart(w, &reason, resets_of(slots.clone()), RESTARTED_IN_RESET)?,
            };
            for s in slots {
                self.tasks[s] = specs[s].task.clone();
            }
            for info in infos {
                let slot = info.slot;
                self.infos[slot] = info;
            }
        }
        failed.map_or(Ok(()), Err)
    }

    /// Steps every environment with its action. `next[i]` is how env i starts over if its
    /// episode ends at this step (auto-reset).
    pub fn step(&mut self, actions: &[[f32; 7]], next: &[ResetSpec]) -> Result<Vec<EnvStep>> {
        self.check_len(actions.len(), "actions")?;
        self.check_len(next.len(), "next-episode specs")?;
        ensure!(
            self.pending.iter().all(Option::is_none),
            "step while a group's step is in flight (recv_step first)"
        );
        // Every action checked before any worker gets one.
        let actions = self.checked_actions(0..self.num_envs(), actions)?;
        let groups = self.groups();
        // Send to all workers first, so they step in parallel, then collect.
        for (g, r) in groups.iter().enumerate() {
            self.send_step(g, &actions[r.clone()], &next[r.clone()])?;
        }
        let mut out = Vec::with_capacity(self.num_envs());
        for g in 0..groups.len() {
            out.extend(self.recv_step(g)?);
        }
        Ok(out)
    }

    /// The env index ranges that step together: one per worker, in order, covering 0..N.
    pub fn groups(&self) -> Vec<Range<usize>> {
        self.workers.iter().map(|w| w.slots.clone()).collect()
    }

    /// Sends the envs of group `g` (`groups()[g]`) their actions and returns at once; the
    /// worker steps them while the caller goes on. `actions` and `next` have one entry per env
    /// of the group. Collect the result with [`VecEnv::recv_step`] before the group's next
    /// step, reset or observation.
    pub fn send_step(&mut self, g: usize, actions: &[[f32; 7]], next: &[ResetSpec]) -> Result<()> {
        let envs: Vec<usize> = self.group_slots(g)?.collect();
        self.send_step_of(g, &envs, actions, next)
    }

    /// As [`VecEnv::send_step`], for some envs of group `g` only (`envs`, ascending): the others
    /// are not stepped and keep their observation. `actions` and `next` have one entry per env
    /// of `envs`, and so will the result of [`VecEnv::recv_step`]. Should the worker fault, it
    /// restarts all its envs: the stepped ones as usual, the others on a fresh episode of their
    /// task (random layout, seed 0).
    pub fn send_step_of(
        &mut self,
        g: usize,
        envs: &[usize],
        actions: &[[f32; 7]],
        next: &[ResetSpec],
    ) -> Result<()> {
        let slots = self.group_slots(g)?;
        ensure!(self.pending[g].is_none(), "group {g} (envs {slots:?}) already has a step in flight");
        ensure!(
            envs.iter().all(|e| slots.contains(e)) && envs.windows(2).all(|w| w[0] < w[1]),
            "envs {envs:?} are not ascending envs of group {g} ({slots:?})"
        );
        for (what, len) in [("actions", actions.len()), ("next-episode specs", next.len())] {
            ensure!(
                len == envs.len(),
                "{len} {what} for the {} environments stepped in group {g}",
                envs.len()
            );
        }
        let checked = self.checked_actions(envs.iter().copied(), actions)?;
        let batch = envs.iter().zip(checked).zip(next).map(|((&s, a), n)| (s, a, n.clone())).collect();
        // The deadline covers writing the request: a worker that stopped reading (hung or stopped
        // between steps) cannot block this call on a full pipe.
        let deadline = deadline_after(self.config.step_timeout);
        let sent = self.send(g, &Request::Step { actions: batch }, deadline);
        self.pending[g] = Some(PendingStep { envs: envs.to_vec(), next: next.to_vec(), deadline, sent });
        Ok(())
    }

    /// Waits for group `g`'s step sent by [`VecEnv::send_step`] (or `send_step_of`): one
    /// [`EnvStep`] per env stepped, in order. Waits at most until the step's deadline
    /// ([`VecEnvConfig::step_timeout`] after it was sent). A worker that died (mid-step or before),
    /// hung, was stopped or broke the protocol is restarted and its episodes end as truncated faults.
    pub fn recv_step(&mut self, g: usize) -> Result<Vec<EnvStep>> {
        self.group_slots(g)?;
        let pending = self.pending[g].take().with_context(|| format!("group {g}: no step in flight"))?;
        let mut out = vec![EnvStep::default(); pending.envs.len()];
        let reply = pending.sent.clone().and_then(|()| self.receive(g, pending.deadline));
        let steps = match reply {
            Ok(Response::Step { steps }) => order_steps(&pending.envs, steps)
                .map_err(|e| format!("broke the protocol ({e})"))
                .and_then(|steps| match steps.iter().find(|s| s.error.is_some() && !s.reset) {
                    // Its episode ended on an error and its next one could not start (the reset
                    // raised): the env is stuck, and only a new worker (new envs) frees it.
                    Some(stuck) => Err(format!(
                        "could not start env {}'s next episode ({})",
                        stuck.slot,
                        stuck.error.as_deref().unwrap_or_default().lines().next().unwrap_or_default()
                    )),
                    None => Ok(steps),
                }),
            Ok(other) => Err(format!("broke the protocol (answered {other:?} to Step)")),
            Err(reason) => Err(reason),
        };
        let steps = match steps {
            Ok(steps) => steps,
            Err(reason) => {
                self.fault(g, &reason, &pending, &mut out)?;
                return Ok(out);
            }
        };
        for (k, mut s) in steps.into_iter().enumerate() {
            if s.reset {
                self.tasks[s.slot] = pending.next[k].task.clone();
                // The instruction and step limit of the episode the env auto-reset into: with
                // several tasks it may be another task's than the one that ended.
                if let Some(info) = s.next_info.take() {
                    self.infos[s.slot] = info;
                }
            }
            if s.error.is_some() {
                self.stats.lost_episodes += 1;
            }
            out[k] = from_slot_step(s);
        }
        Ok(out)
    }

    fn group_slots(&self, g: usize) -> Result<Range<usize>> {
        self.workers
            .get(g)
            .map(|w| w.slots.clone())
            .with_context(|| format!("group {g}: the engine has {} groups (workers)", self.workers.len()))
    }

    fn check_len(&self, len: usize, what: &str) -> Result<()> {
        if len != self.num_envs() {
            bail!("{len} {what} for {} environments", self.num_envs());
        }
        Ok(())
    }

    /// `actions` of envs `envs` (one each, in order), checked (and clipped if so configured).
    fn checked_actions(
        &self,
        envs: impl IntoIterator<Item = usize>,
        actions: &[[f32; 7]],
    ) -> Result<Vec<[f32; 7]>> {
        let mut checked = actions.to_vec();
        for (env, action) in envs.into_iter().zip(checked.iter_mut()) {
            for (i, a) in action.iter_mut().enumerate() {
                if !a.is_finite() {
                    bail!("env {env} ({}): action[{i}] is {a}", self.tasks[env]);
                }
                if a.abs() > 1.0 {
                    match self.config.out_of_range {
                        OutOfRange::Reject => bail!(
                            "env {env} ({}): action[{i}] = {a} is outside [-1, 1] (allow clipping with out_of_range = clip)",
                            self.tasks[env]
                        ),
                        OutOfRange::Clip => *a = a.clamp(-1.0, 1.0),
                    }
                }
            }
        }
        Ok(checked)
    }

    /// A worker failed mid-step: restart it and end the stepped episodes as truncated faults
    /// (`out` holds the stepped envs). Envs of the worker that were not stepped restart on a
    /// fresh episode of their task.
    fn fault(&mut self, w: usize, reason: &str, pending: &PendingStep, out: &mut [EnvStep]) -> Result<()> {
        let slots = self.workers[w].slots.clone();
        let spec = |s: usize| match pending.envs.iter().position(|&e| e == s) {
            Some(k) => pending.next[k].clone(),
            None => ResetSpec { task: self.tasks[s].clone(), init_state: None, seed: 0 },
        };
        let resets: Vec<_> = slots.clone().map(|s| (s, spec(s))).collect();
        let idle: Vec<usize> = slots.filter(|s| !pending.envs.contains(s)).collect();
        let mut what = format!("episodes of envs {:?} truncated", pending.envs);
        if !idle.is_empty() {
            what += &format!(", envs {idle:?} (not stepped) start a fresh episode");
        }
        let infos = self.restart(w, reason, resets, &what)?;
        for info in infos {
            let slot = info.slot;
            self.infos[slot] = info;
        }
        let message = format!("worker {w} {reason}; restarted");
        for (k, &s) in pending.envs.iter().enumerate() {
            self.tasks[s] = pending.next[k].task.clone();
            self.stats.lost_episodes += 1;
            out[k] =
                EnvStep { truncated: true, reset: true, fault: Some(message.clone()), ..EnvStep::default() };
        }
        Ok(())
    }

    /// Kills worker `w` (for `reason`), starts a new one for its envs and resets them with
    /// `resets`, trying up to `max_restarts` times. Logs the restart on stderr (`what`: what
    /// became of the envs' episodes), counts it and records it; returns the envs' infos.
    fn restart(
        &mut self,
        w: usize,
        reason: &str,
        resets: Vec<(usize, ResetSpec)>,
        what: &str,
    ) -> Result<Vec<SlotInfo>> {
        let slots = self.workers[w].slots.clone();
        let old_pid = self.workers[w].child.id();
        let attempts = self.config.max_restarts.max(1);
        for attempt in 1..=attempts {
            // SIGKILL ends a hung or a stopped (SIGSTOP) process alike.
            kill_and_reap(&mut self.workers[w].child);
            let started = self.start_worker(slots.clone()).and_then(|(proc_, _)| {
                self.workers[w] = proc_;
                let deadline = deadline_after(self.config.step_timeout);
                let reply = self
                    .send(w, &Request::Reset { resets: resets.clone() }, deadline)
                    .and_then(|()| self.receive(w, deadline));
                match reply {
                    Ok(Response::Reset { infos }) => Ok(infos),
                    Ok(Response::Failed { message }) => bail!("resetting its envs failed: {message}"),
                    Ok(other) => bail!("it answered {other:?} to Reset"),
                    Err(e) => bail!("resetting its envs, it {e}"),
                }
            });
            match started {
                Ok(infos) => {
                    self.stats.worker_restarts += 1;
                    let restart = WorkerRestart {
                        worker: w,
                        envs: slots.clone(),
                        reason: reason.to_string(),
                        old_pid,
                        new_pid: self.workers[w].child.id(),
                    };
                    eprintln!(
                        "[rollout] {restart}; {what} ({} worker restarts in this run)",
                        self.stats.worker_restarts
                    );
                    if self.recent_restarts.len() == RECENT_RESTARTS {
                        self.recent_restarts.remove(0);
                    }
                    self.recent_restarts.push(restart);
                    return Ok(infos);
                }
                Err(e) => {
                    self.stats.failed_restarts += 1;
                    if attempt == attempts {
                        kill_and_reap(&mut self.workers[w].child);
                        return Err(e.context(format!(
                            "worker {w} (envs {slots:?}) {reason}, and could not be restarted ({attempts} attempts)"
                        )));
                    }
                    eprintln!(
                        "[rollout] restarting worker {w} (envs {slots:?}; {reason}) failed, attempt {attempt} of {attempts} ({e:#}); trying again"
                    );
                }
            }
        }
        unreachable!("the last attempt returns")
    }

    /// Starts a worker process for envs `slots` and creates their environments, within
    /// `start_timeout`; a worker that fails to start is killed, never left behind.
    fn start_worker(&self, slots: Range<usize>) -> Result<(WorkerProc, Vec<SlotInfo>)> {
        let tasks: Vec<String> = slots.clone().map(|s| self.tasks[s].clone()).collect();
        let mut worker = spawn_worker(&self.config, slots.clone())?;
        let init = Request::Init {
            shm_fd: self.shm.raw_fd(),
            total_slots: self.num_envs(),
            layout: self.shm.layout(),
            slots: slots.clone().collect(),
            tasks,
            max_episode_steps: self.config.max_episode_steps,
        };
        let deadline = deadline_after(self.config.start_timeout);
        let reply = encode_message(&init)
            .map_err(|e| format!("could not be sent Init ({e:#})"))
            .and_then(|bytes| write_bounded(&worker.stdin, &bytes, deadline))
            .and_then(|()| recv(&worker.replies, deadline));
        let result = match reply {
            Ok(Response::Ready { infos, .. }) => return Ok((worker, infos)),
            Ok(Response::Failed { message }) => anyhow!("creating envs {slots:?}: {message}"),
            Ok(other) => anyhow!("worker answered {other:?} to Init"),
            Err(reason) => {
                let reason = exit_reason(&mut worker.child).unwrap_or(reason);
                anyhow!(
                    "worker for envs {slots:?} {reason} while starting (start_timeout {:?})",
                    self.config.start_timeout
                )
            }
        };
        kill_and_reap(&mut worker.child);
        Err(result)
    }

    /// Writes `request` to worker `w` by `deadline`.
    fn send(&mut self, w: usize, request: &Request, deadline: Instant) -> Result<(), String> {
        let bytes = encode_message(request).map_err(|e| format!("could not be sent its request ({e:#})"))?;
        match write_bounded(&self.workers[w].stdin, &bytes, deadline) {
            Ok(()) => Ok(()),
            Err(e) if e == TIMED_OUT => {
                Err(format!("did not read its request in time ({})", stall_kind(self.workers[w].child.id())))
            }
            // Its end of the pipe is closed: it died, most likely while idle.
            Err(e) => Err(exit_reason(&mut self.workers[w].child)
                .map_or(e, |exit| format!("{exit} before its request was sent"))),
        }
    }

    /// Waits for worker `w`'s reply until `deadline`; the error says what became of the worker.
    fn receive(&mut self, w: usize, deadline: Instant) -> Result<Response, String> {
        let proc_ = &mut self.workers[w];
        match recv(&proc_.replies, deadline) {
            Ok(response) => Ok(response),
            Err(reason) if reason == TIMED_OUT => {
                Err(format!("did not answer in time ({})", stall_kind(proc_.child.id())))
            }
            // Say how it died when it did.
            Err(reason) => Err(exit_reason(&mut proc_.child).unwrap_or(reason)),
        }
    }

    /// Fault injection for tests: the worker stops answering, as a hung simulator would.
    pub fn inject_hang(&mut self, w: usize) -> Result<()> {
        let deadline = deadline_after(self.config.step_timeout);
        self.send(w, &Request::Hang, deadline).map_err(|e| anyhow!("worker {w} {e}"))
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        if let Ok(close) = encode_message(&Request::Close) {
            for w in &self.workers {
                // No waiting: a worker that cannot take it now is killed below.
                let _ = write_bounded(&w.stdin, &close, Instant::now());
            }
        }
        let deadline = Instant::now() + Duration::from_secs(2);
        for w in &mut self.workers {
            while Instant::now() < deadline {
                if let Ok(Some(_)) = w.child.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = w.child.kill();
            let _ = w.child.wait();
        }
    }
}

/// A worker's per-env results in the order of `envs` (ascending): exactly one for each env
/// stepped, else the reply breaks the protocol (and would lose the fact that an env stepped).
fn order_steps(envs: &[usize], steps: Vec<SlotStep>) -> Result<Vec<SlotStep>, String> {
    if steps.len() != envs.len() {
        return Err(format!("answered for {} envs, {} were stepped", steps.len(), envs.len()));
    }
    let mut ordered: Vec<Option<SlotStep>> = vec![None; envs.len()];
    for s in steps {
        let k = envs
            .binary_search(&s.slot)
            .map_err(|_| format!("answered for env {}, which was not stepped", s.slot))?;
        if ordered[k].is_some() {
            return Err(format!("answered twice for env {}", s.slot));
        }
        match (&s.next_info, s.reset) {
            (Some(info), true) if info.slot != s.slot => {
                return Err(format!("gave env {}'s next episode the info of env {}", s.slot, info.slot))
            }
            (None, true) => return Err(format!("reset env {} without its next episode's info", s.slot)),
            (Some(_), false) => {
                return Err(format!("sent next-episode info for env {}, which did not reset", s.slot))
            }
            _ => {}
        }
        ordered[k] = Some(s);
    }
    Ok(ordered.into_iter().map(|s| s.expect("one reply per env, checked above")).collect())
}

fn from_slot_step(s: SlotStep) -> EnvStep {
    EnvStep {
        reward: s.reward,
        terminated: s.terminated,
        truncated: s.truncated,
        success: s.success,
        episode_step: s.episode_step,
        reset: s.reset,
        fault: s.error,
    }
}

/// The reason [`recv`] and [`write_bounded`] give for a missed deadline (callers name the kind).
const TIMED_OUT: &str = "did not answer in time";

fn recv(replies: &Receiver<Result<Response>>, deadline: Instant) -> Result<Response, String> {
    match replies.recv_deadline(deadline) {
        Ok(Ok(response)) => Ok(response),
        Ok(Err(e)) => Err(format!("broke the protocol ({e:#})")),
        Err(RecvTimeoutError::Timeout) => Err(TIMED_OUT.into()),
        Err(RecvTimeoutError::Disconnected) => Err("closed its output (crashed)".into()),
    }
}

/// `timeout` from now; a timeout too large for an `Instant` (say `Duration::MAX`) means a
/// century, not a panic.
fn deadline_after(timeout: Duration) -> Instant {
    let now = Instant::now();
    now.checked_add(timeout).unwrap_or_else(|| now + Duration::from_secs(100 * 365 * 86_400))
}

/// Writes all of `bytes` to a worker's non-blocking stdin, waiting for room in the pipe until
/// `deadline`: a worker that stopped reading (hung, or stopped by `SIGSTOP`) cannot block the
/// engine once the pipe is full. Errors are [`TIMED_OUT`] or why the pipe cannot be written.
fn write_bounded(pipe: &ChildStdin, bytes: &[u8], deadline: Instant) -> Result<(), String> {
    let mut rest = bytes;
    while !rest.is_empty() {
        match (&*pipe).write(rest) {
            Ok(0) => return Err("could not be written to (pipe closed)".into()),
            Ok(n) => rest = &rest[n..],
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(TIMED_OUT.into());
                }
                let ms = left.as_nanos().div_ceil(1_000_000).min(i32::MAX as u128) as i32;
                let mut fd = libc::pollfd { fd: pipe.as_raw_fd(), events: libc::POLLOUT, revents: 0 };
                // SAFETY: one valid pollfd for the duration of the call. A timeout, EINTR or
                // POLLERR (reader gone) all lead back to `write`, which says which it was.
                unsafe { libc::poll(&mut fd, 1, ms) };
            }
            Err(e) => return Err(format!("could not be written to ({e})")),
        }
    }
    Ok(())
}

fn set_nonblocking(pipe: &ChildStdin) -> std::io::Result<()> {
    let fd = pipe.as_raw_fd();
    // SAFETY: fcntl on a descriptor owned by `pipe`; it only changes the write end's flags (the
    // worker's read end is another open file description, still blocking).
    let ok = unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        flags >= 0 && libc::fcntl(fd, libc::F_SETFL, flags | libc::O_NONBLOCK) >= 0
    };
    if ok {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// How a worker that dropped its pipes ended, if it did: `exited (signal: 9 (SIGKILL))`. A
/// process closes its pipes a moment before it can be reaped, so this waits up to 200 ms for it
/// (only on a fault path).
fn exit_reason(child: &mut Child) -> Option<String> {
    let until = Instant::now() + Duration::from_millis(200);
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return Some(format!("exited ({status})")),
            Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(5)),
            _ => return None,
        }
    }
}

/// Why a live worker misses its deadline, from its state in /proc.
fn stall_kind(pid: u32) -> &'static str {
    match proc_state(pid) {
        Some('T') => "stopped by a signal, e.g. SIGSTOP",
        Some('t') => "stopped by a debugger",
        Some('D') => "hung in uninterruptible I/O",
        _ => "hung",
    }
}

/// The state letter of process `pid` (`R`, `S`, `D`, `T` stopped, `t` traced, `Z` zombie...).
fn proc_state(pid: u32) -> Option<char> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces and parentheses: the state follows the last ')'.
    stat.rsplit_once(')')?.1.trim_start().chars().next()
}

/// SIGKILL (which ends a stopped process too) and reap, so no worker outlives its use.
fn kill_and_reap(child: &mut Child) {
    let _ = child.kill();
    let _ = child.wait();
}

/// Starts a worker process and a thread that turns its stdout into a channel of replies, so
/// that the engine can wait for any worker with a deadline.
fn spawn_worker(config: &VecEnvConfig, slots: Range<usize>) -> Result<WorkerProc> {
    let exe = match &config.worker_exe {
        Some(exe) => exe.clone(),
        // /proc/self/exe is this very program even after its file was replaced or deleted (a
        // rebuild during a long run), so restarted workers always speak the same protocol.
        None if Path::new("/proc/self/exe").exists() => PathBuf::from("/proc/self/exe"),
        None => std::env::current_exe().context("locating this executable to run workers")?,
    };
    let mut child = Command::new(&exe)
        .env(WORKER_ENV, "1")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting env worker {}", exe.display()))?;
    let stdin = child.stdin.take().expect("piped stdin");
    if let Err(e) = set_nonblocking(&stdin) {
        kill_and_reap(&mut child);
        bail!("making a worker's stdin non-blocking: {e}");
    }
    let mut stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
    let (tx, replies) = crossbeam_channel::bounded(1);
    std::thread::Builder::new().name(format!("env-worker-{}", child.id())).spawn(move || loop {
        match read_message::<Response>(&mut stdout) {
            Ok(Some(response)) => {
                if tx.send(Ok(response)).is_err() {
                    return;
                }
            }
            Ok(None) => return,
            Err(e) => {
                let _ = tx.send(Err(e));
                return;
            }
        }
    })?;
    Ok(WorkerProc { child, stdin, replies, slots })
}

/// Asks a short-lived worker for the proprio size of the first task (it sizes shared memory).
fn probe_proprio_dim(config: &VecEnvConfig) -> Result<usize> {
    let mut worker = spawn_worker(config, 0..0)?;
    let probe = Request::Probe {
        task: config.tasks[0].clone(),
        image_size: config.image_size,
        libero_protocol: config.libero_protocol,
    };
    let deadline = deadline_after(config.start_timeout);
    let reply = encode_message(&probe)
        .map_err(|e| format!("could not be sent Probe ({e:#})"))
        .and_then(|bytes| write_bounded(&worker.stdin, &bytes, deadline))
        .and_then(|()| recv(&worker.replies, deadline));
    // A worker that answered is asked to leave (and given a moment); any other is killed.
    if reply.is_ok() {
        if let Ok(close) = encode_message(&Request::Close) {
            let _ = write_bounded(&worker.stdin, &close, Instant::now());
            let _ = recv(&worker.replies, deadline_after(Duration::from_secs(2)));
        }
    }
    kill_and_reap(&mut worker.child);
    match reply {
        Ok(Response::Probed { proprio_dim }) => Ok(proprio_dim),
        Ok(Response::Failed { message }) => Err(anyhow!("{message}")),
        Ok(other) => bail!("worker answered {other:?} to Probe"),
        Err(reason) => {
            bail!("the probe worker {reason} (start_timeout {:?})", config.start_timeout)
        }
    }
}
