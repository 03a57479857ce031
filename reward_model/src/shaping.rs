//! Reward = success + λ · shaping, the shaping from the RPRM's progress φ(s) in [0, 1].
//!
//! - `sparse`: no shaping (1.0 on the successful step, as the environments give).
//! - `rprm`: the raw progress of the state reached, λ · φ(s_{t+1}) (VLA-RL's paper adds the
//!   RPRM's score to the reward; it changes which policy is optimal, so λ must stay small).
//! - `rprm_potential`: potential-based shaping λ · (γ φ(s_{t+1}) − φ(s_t)) (Ng et al. 1999),
//!   which leaves the optimal policy unchanged; φ of a terminal state is 0, and a truncated
//!   episode uses φ of its final observation (the episode would have gone on).
//! - `rprm_peak`: λ · (max(φ̄_t, φ(s_{t+1})) − φ̄_t), φ̄_t the episode's best progress so far
//!   (φ of its first observation to begin with): each new best is paid once, so an episode's
//!   shaping sums to λ (max_t φ(s_t) − φ(s_0)), credit for the furthest a failed episode got
//!   rather than for where it stopped. On the lift task the RPRM's φ of a failure's last frame
//!   does not rank failures by how far they got (ρ −0.03), its maximum does (ρ 0.38;
//!   docs/RESULTS.md, "Does the dense RPRM reward help?").

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// `sparse` | `rprm` | `rprm_potential`.
    pub kind: Kind,
    /// λ, the weight of the shaping term.
    pub coef: f64,
    /// How λ changes over RL: `constant`, or `linear_decay` (λ · (1 − iteration / iterations),
    /// handing the objective back to success alone by the end).
    pub schedule: Schedule,
    /// The RPRM folder (`vla-rl rprm train`); empty: `<run>/rprm/model`, trained by the main job
    /// when `kind` is not `sparse`.
    pub model: String,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self { kind: Kind::Sparse, coef: 0.1, schedule: Schedule::Constant, model: String::new() }
    }
}

/// `reward.kind`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    Sparse,
    Rprm,
    RprmPotential,
    RprmPeak,
}

/// `reward.schedule`: how λ changes over RL.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    Constant,
    LinearDecay,
}

/// What followed step t: the next state of the same episode, or the episode's end.
#[derive(Clone, Copy, Debug)]
pub enum Next {
    /// φ(s_{t+1}) of the episode's next observation (or of a truncated episode's final one).
    State(f32),
    /// The episode terminated; φ of its final observation.
    Terminal(f32),
}

impl RewardConfig {
    /// λ at RL iteration `iteration` of `iterations`.
    pub fn coef_at(&self, iteration: usize, iterations: usize) -> f64 {
        match self.schedule {
            Schedule::Constant => self.coef,
            Schedule::LinearDecay => self.coef * (1.0 - iteration as f64 / iterations.max(1) as f64).max(0.0),
        }
    }
}

/// The shaping term of step t (to be multiplied by nothing more: λ is applied here). `phi_t` is
/// the potential `potential` left for s_t: φ(s_t), or with `rprm_peak` the best so far.
pub fn shaping(kind: Kind, coef: f64, gamma: f64, phi_t: f32, next: Next) -> f32 {
    let (coef, gamma) = (coef as f32, gamma as f32);
    match (kind, next) {
        (Kind::Sparse, _) => 0.0,
        (Kind::Rprm, Next::State(p) | Next::Terminal(p)) => coef * p,
        (Kind::RprmPotential, Next::State(p)) => coef * (gamma * p - phi_t),
        (Kind::RprmPotential, Next::Terminal(_)) => -coef * phi_t,
        (Kind::RprmPeak, Next::State(p) | Next::Terminal(p)) => coef * (p - phi_t).max(0.0),
    }
}

/// What step t+1's shaping compares with, once φ(s_{t+1}) = `now` is known: `now` itself, or
/// with `rprm_peak` the best of the episode so far (`continues`: s_{t+1} is in the same
/// episode as s_t, whose potential was `phi_t`; otherwise it starts a new one).
pub fn potential(kind: Kind, phi_t: f32, now: f32, continues: bool) -> f32 {
    match kind {
        Kind::RprmPeak if continues => phi_t.max(now),
        _ => now,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Potential-based shaping telescopes: over an episode it sums to −λ φ(s_0) when γ = 1,
    /// whatever path the states took, so it cannot make a detour pay.
    #[test]
    fn potential_shaping_telescopes_over_an_episode() {
        let phis = [0.1f32, 0.5, 0.3, 0.9, 0.7];
        let total: f32 = (0..phis.len())
            .map(|t| {
                let next = if t + 1 < phis.len() { Next::State(phis[t + 1]) } else { Next::Terminal(1.0) };
                shaping(Kind::RprmPotential, 0.5, 1.0, phis[t], next)
            })
            .sum();
        assert!((total - (-0.5 * phis[0])).abs() < 1e-6, "{total}");
    }

    /// Peak shaping pays each new best once: over an episode it sums to λ (max φ − φ(s_0)),
    /// whatever came after the peak, and a new episode starts from its own first φ.
    #[test]
    fn peak_shaping_sums_to_the_best_progress_reached() {
        let phis = [0.1f32, 0.5, 0.3, 0.7, 0.2];
        let mut phi = potential(Kind::RprmPeak, 0.9, phis[0], false);
        assert_eq!(phi, 0.1, "a new episode does not inherit the last one's best");
        let mut total = 0.0;
        for t in 0..phis.len() - 1 {
            let next =
                if t + 2 < phis.len() { Next::State(phis[t + 1]) } else { Next::Terminal(phis[t + 1]) };
            total += shaping(Kind::RprmPeak, 0.5, 0.99, phi, next);
            phi = potential(Kind::RprmPeak, phi, phis[t + 1], true);
        }
        assert!((total - 0.5 * (0.7 - 0.1)).abs() < 1e-6, "{total}");
        assert_eq!(phi, 0.7);
        assert_eq!(potential(Kind::RprmPotential, 0.7, 0.2, true), 0.2);
    }

    #[test]
    fn raw_progress_rewards_the_state_reached_and_sparse_adds_nothing() {
        assert!((shaping(Kind::Rprm, 0.2, 0.99, 0.1, Next::State(0.6)) - 0.12).abs() < 1e-6);
        assert!((shaping(Kind::Rprm, 0.2, 0.99, 0.1, Next::Terminal(1.0)) - 0.2).abs() < 1e-6);
        assert_eq!(shaping(Kind::Sparse, 0.2, 0.99, 0.1, Next::State(0.6)), 0.0);
    }

    /// Unknown values are refused by name, with the allowed ones listed.
    #[test]
    fn bad_kind_and_schedule_are_named() {
        let parse = |kind: &str, schedule: &str| {
            let text = format!(r#"{{"kind": "{kind}", "coef": 0.1, "schedule": "{schedule}", "model": ""}}"#);
            serde_json::from_str::<RewardConfig>(&text).unwrap_err().to_string()
        };
        let e = parse("dense", "constant");
        assert!(e.contains("dense") && e.contains("rprm_potential"), "{e}");
        let e = parse("rprm", "cosine");
        assert!(e.contains("cosine") && e.contains("linear_decay"), "{e}");
        let c = RewardConfig { schedule: Schedule::LinearDecay, ..RewardConfig::default() };
        assert!((c.coef_at(5, 10) - 0.05).abs() < 1e-12);
    }
}
