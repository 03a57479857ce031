//! The dense reward: success + λ · shaping from the RPRM's progress φ(s) (`reward.kind`,
//! `reward_model::shaping`). Step t's shaping needs φ(s_{t+1}): it is known when the env's next
//! observation is scored (the next step), or at once from the final observation when the
//! episode ends. `Shaping` keeps one rollout's steps waiting for it.

use std::time::Instant;

use anyhow::Result;
use reward_model::shaping::{potential, shaping, Kind, Next};
use reward_model::{RewardConfig, Rprm};
use tch::Tensor;

use crate::actors::Actor;
use crate::config::Advantage;

/// The dense reward's parts: the RPRM and how its progress enters the reward.
pub struct RewardShaper {
    pub config: RewardConfig,
    rprm: Rprm,
    /// The RPRM's vision and projector are the policy's own, frozen: it scores the rollout's
    /// patch embeddings instead of running the vision towers again.
    shares_patches: bool,
}

impl RewardShaper {
    pub fn new(config: RewardConfig, rprm: Rprm, actor: &dyn Actor) -> Result<Self> {
        let shares_patches = actor.as_openvla().is_some_and(|policy| {
            rprm.vision_frozen() && policy.vision_frozen() && same_vision(policy, &rprm)
        });
        Ok(Self { config, rprm, shares_patches })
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

fn same_vision(policy: &crate::actors::openvla::Policy, rprm: &Rprm) -> bool {
    let ours = policy.checkpoint.vs.variables();
    let theirs = rprm.checkpoint.vs.variables();
    let vision: Vec<&String> = ours.keys().filter(|n| openvla::OpenVla::is_vision_variable(n)).collect();
    !vision.is_empty()
        && vision
            .iter()
            .all(|n| theirs.get(*n).is_some_and(|t| t.size() == ours[*n].size() && t.equal(&ours[*n])))
}

/// One rollout's shaping: φ of each env's current observation and the buffer row of its step
/// that waits for φ of the next one.
pub struct Shaping {
    /// Taken from the trainer for the rollout and handed back after it.
    pub shaper: RewardShaper,
    kind: Kind,
    /// λ at this iteration.
    pub coef: f64,
    gamma: f64,
    phi: Vec<f32>,
    pending: Vec<Option<usize>>,
    /// Seconds spent in the RPRM.
    pub seconds: f64,
}

impl Shaping {
    pub fn new(
        shaper: RewardShaper,
        iteration: usize,
        iterations: usize,
        advantage: Advantage,
        gamma: f64,
        envs: usize,
    ) -> Self {
        let coef = shaper.config.coef_at(iteration, iterations);
        Self {
            kind: shaper.config.kind,
            shaper,
            coef,
            // Group advantages compare undiscounted episode returns: with γ = 1 potential shaping
            // sums to φ(s_T) − φ(s_0) over an episode (φ(s_0) is the group's common start), i.e.
            // partial credit for how far a failed episode got; γ < 1 would also tax time spent in
            // high-progress states.
            gamma: if advantage == Advantage::Group { 1.0 } else { gamma },
            phi: vec![0.0; envs],
            pending: vec![None; envs],
            seconds: 0.0,
        }
    }

    /// Scores the current observations of envs `ids` (row k is env `ids[k]`): each env's
    /// waiting step gets its shaping from φ(now). Returns, per env of `ids` whose step waited,
    /// (row k, the buffer row completed, its shaping).
    pub fn observe(
        &mut self,
        images: &Tensor,
        patches: Option<&Tensor>,
        instructions: &[&str],
        ids: &[usize],
    ) -> Result<Vec<(usize, usize, f32)>> {
        let timer = Instant::now();
        let now = self.shaper.progress(images, patches, instructions)?;
        let mut completed = Vec::new();
        for (k, &i) in ids.iter().enumerate() {
            // A step waiting for this observation means it continues that step's episode;
            // none (an episode's end, or the rollout's start) means it begins one.
            let waiting = self.pending[i].take();
            if let Some(row) = waiting {
                completed.push((
                    k,
                    row,
                    shaping(self.kind, self.coef, self.gamma, self.phi[i], Next::State(now[k])),
                ));
            }
            self.phi[i] = potential(self.kind, self.phi[i], now[k], waiting.is_some());
        }
        self.seconds += timer.elapsed().as_secs_f64();
        Ok(completed)
    }

    /// The shaping of steps that ended an episode, from φ of the final observations `finals`
    /// (row e is env `envs[e]`, `terminated[e]`: its episode terminated rather than timed out).
    pub fn episode_ends(
        &mut self,
        finals: &Tensor,
        instructions: &[&str],
        envs: &[usize],
        terminated: &[bool],
    ) -> Result<Vec<f32>> {
        let timer = Instant::now();
        let p = self.shaper.progress(finals, None, instructions)?;
        let out = envs
            .iter()
            .zip(terminated)
            .enumerate()
            .map(|(e, (&i, &term))| {
                let next = if term { Next::Terminal(p[e]) } else { Next::State(p[e]) };
                shaping(self.kind, self.coef, self.gamma, self.phi[i], next)
            })
            .collect();
        self.seconds += timer.elapsed().as_secs_f64();
        Ok(out)
    }

    /// Env `env`'s step at buffer row `row` goes on: it waits for φ of its next observation.
    pub fn wait(&mut self, env: usize, row: usize) {
        self.pending[env] = Some(row);
    }
}
