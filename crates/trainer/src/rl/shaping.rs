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

/// One rollout's shaping: the RPRM's scores fed to each env's `Progress`.
pub struct Shaping {
    /// Taken from the trainer for the rollout and handed back after it.
    pub shaper: RewardShaper,
    progress: Progress,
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
        // Group advantages compare undiscounted episode returns: with γ = 1 potential shaping
        // sums to φ(s_T) − φ(s_0) over an episode (φ(s_0) is the group's common start), i.e.
        // partial credit for how far a failed episode got; γ < 1 would also tax time spent in
        // high-progress states.
        let gamma = if advantage == Advantage::Group { 1.0 } else { gamma };
        let progress = Progress::new(shaper.config.kind, coef, gamma, envs);
        Self { shaper, progress, seconds: 0.0 }
    }

    /// λ at this iteration.
    pub fn coef(&self) -> f64 {
        self.progress.coef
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
        let completed = self.progress.observed(&now, ids);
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
        let out = self.progress.ended(&p, envs, terminated);
        self.seconds += timer.elapsed().as_secs_f64();
        Ok(out)
    }

    /// Env `env`'s step at buffer row `row` goes on: it waits for φ of its next observation.
    pub fn wait(&mut self, env: usize, row: usize) {
        self.progress.wait(env, row);
    }
}

/// Per env, the potential its next step's shaping compares with (φ of its current observation,
/// or with `rprm_peak` its episode's best) and the buffer row of the step that waits for φ of
/// the next observation: the bookkeeping of `Shaping`, apart from the model that scores.
struct Progress {
    kind: Kind,
    coef: f64,
    gamma: f64,
    phi: Vec<f32>,
    pending: Vec<Option<usize>>,
}

impl Progress {
    fn new(kind: Kind, coef: f64, gamma: f64, envs: usize) -> Self {
        Self { kind, coef, gamma, phi: vec![0.0; envs], pending: vec![None; envs] }
    }

    /// φ(now) of envs `ids` (row k is env `ids[k]`) scored: (k, buffer row, shaping) of every
    /// step that waited for it.
    fn observed(&mut self, now: &[f32], ids: &[usize]) -> Vec<(usize, usize, f32)> {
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
        completed
    }

    /// The shaping of the steps that ended the episodes of `envs`, from φ of their final
    /// observations `finals` (`terminated[e]`: env `envs[e]`'s episode terminated).
    fn ended(&self, finals: &[f32], envs: &[usize], terminated: &[bool]) -> Vec<f32> {
        envs.iter()
            .zip(terminated)
            .enumerate()
            .map(|(e, (&i, &term))| {
                let next = if term { Next::Terminal(finals[e]) } else { Next::State(finals[e]) };
                shaping(self.kind, self.coef, self.gamma, self.phi[i], next)
            })
            .collect()
    }

    fn wait(&mut self, env: usize, row: usize) {
        self.pending[env] = Some(row);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Drives env 0 through steps with the scores `phis` (the observation after each step;
    /// the first is the reset's), ending the episode after the last one; rows are numbered
    /// from `row0`. Returns each step's shaping.
    fn episode(p: &mut Progress, phis: &[f32], row0: usize) -> Vec<f32> {
        let mut out = Vec::new();
        for (t, &phi) in phis.iter().enumerate() {
            out.extend(p.observed(&[phi], &[0]).into_iter().map(|(_, row, r)| {
                assert_eq!(row, row0 + t - 1);
                r
            }));
            if t + 1 < phis.len() {
                p.wait(0, row0 + t);
            }
        }
        out
    }

    #[test]
    fn the_peak_pays_each_new_best_once_and_restarts_with_each_episode() {
        let mut p = Progress::new(Kind::RprmPeak, 1.0, 1.0, 2);
        let first = episode(&mut p, &[0.2, 0.5, 0.3, 0.6], 0);
        let close =
            |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        assert!(close(&first, &[0.3, 0.0, 0.1]), "{first:?}");
        // The episode ended (its last step is paid by `ended`, which sees the best, 0.6)...
        assert!(close(&p.ended(&[0.7], &[0], &[true]), &[0.1]));
        // ...and the next one starts from its own first score: climbing back to 0.5 pays again,
        // where the first episode's best (0.6) would have paid nothing.
        let second = episode(&mut p, &[0.1, 0.3, 0.5], 3);
        assert!(close(&second, &[0.2, 0.2]), "{second:?}");
    }

    #[test]
    fn potential_shaping_compares_consecutive_scores_per_env() {
        let mut p = Progress::new(Kind::RprmPotential, 0.5, 1.0, 2);
        // Both envs start; env 1's step waits, env 0's episode has ended (no wait).
        p.observed(&[0.4, 0.2], &[0, 1]);
        p.wait(1, 7);
        let done = p.observed(&[0.9], &[1]);
        assert_eq!(done.len(), 1);
        assert_eq!((done[0].0, done[0].1), (0, 7));
        assert!((done[0].2 - 0.5 * (0.9 - 0.2)).abs() < 1e-6, "{done:?}");
        // A terminal step pays −λ φ(s_t), whatever the final score.
        assert!((p.ended(&[1.0], &[1], &[true])[0] - (-0.5 * 0.9)).abs() < 1e-6);
        // Env 0, not waiting, was not paid again.
        assert!(p.observed(&[0.1], &[0]).is_empty());
    }
}
