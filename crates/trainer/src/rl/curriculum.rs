//! Which (task, init state) an environment starts next.
//!
//! Each pair keeps a decayed success count; its estimate is smoothed towards 1/2:
//!
//! ```text
//! s ← d·s + success,  n ← d·n + 1                    (d = `decay`, forgets an old policy)
//! p̂ = (s + 1) / (n + 2)                               (Laplace smoothing: an unseen pair is 1/2)
//! ```
//!
//! and the sampling weight of a pair is
//!
//! | rule | weight | why |
//! |---|---|---|
//! | `target50` (default) | p̂(1 − p̂) + `floor` | largest at 50% success, where the policy-gradient signal of a 0/1 reward is largest (its variance p(1−p)); the floor keeps mastered and hopeless pairs in the mix |
//! | `failure_weighted` | (1 − p̂)^(1/`temperature`) | the VLA-RL code's rule: favours failures |
//! | `uniform` | 1 | the ablation baseline |

use std::collections::BTreeMap;

use rand::Rng;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    Target50,
    FailureWeighted,
    Uniform,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurriculumConfig {
    pub rule: Rule,
    /// Per-outcome decay of old counts (1.0 = never forget).
    pub decay: f64,
    /// Added to every `target50` weight (the max of p(1-p) is 0.25).
    pub floor: f64,
    /// Temperature of `failure_weighted`.
    pub temperature: f64,
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        Self { rule: Rule::Target50, decay: 0.95, floor: 0.02, temperature: 1.0 }
    }
}

impl CurriculumConfig {
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.decay > 0.0 && self.decay <= 1.0,
            "invalid config: curriculum.decay = {}: expected a value in (0, 1]",
            self.decay
        );
        anyhow::ensure!(
            self.floor.is_finite() && self.floor >= 0.0,
            "invalid config: curriculum.floor = {}: expected a finite number ≥ 0",
            self.floor
        );
        anyhow::ensure!(
            self.temperature.is_finite() && self.temperature > 0.0,
            "invalid config: curriculum.temperature = {}: expected a positive number",
            self.temperature
        );
        Ok(())
    }
}

/// A (task, init state) pair.
pub type Pair = (String, u32);

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
struct Counts {
    successes: f64,
    episodes: f64,
}

/// Success estimates per pair, saved in checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    pub config: CurriculumConfig,
    counts: BTreeMap<String, BTreeMap<u32, Counts>>,
}

impl Curriculum {
    pub fn new(config: CurriculumConfig) -> Self {
        Self { config, counts: BTreeMap::new() }
    }

    /// Records the outcome of an episode started from `pair`.
    pub fn record(&mut self, task: &str, init_state: u32, success: bool) {
        let c = self.counts.entry(task.to_string()).or_default().entry(init_state).or_default();
        c.successes = self.config.decay * c.successes + f64::from(u8::from(success));
        c.episodes = self.config.decay * c.episodes + 1.0;
    }

    /// The smoothed success estimate p̂ of a pair.
    pub fn estimate(&self, task: &str, init_state: u32) -> f64 {
        let c = self.counts.get(task).and_then(|m| m.get(&init_state)).copied().unwrap_or_default();
        (c.successes + 1.0) / (c.episodes + 2.0)
    }

    /// The mean estimate over a task's pairs that have been seen (1/2 if none).
    pub fn task_estimate(&self, task: &str) -> f64 {
        match self.counts.get(task) {
            Some(m) if !m.is_empty() => {
                m.keys().map(|&k| self.estimate(task, k)).sum::<f64>() / m.len() as f64
            }
            _ => 0.5,
        }
    }

    pub fn weight(&self, task: &str, init_state: u32) -> f64 {
        let p = self.estimate(task, init_state);
        match self.config.rule {
            Rule::Target50 => p * (1.0 - p) + self.config.floor,
            Rule::FailureWeighted => (1.0 - p).powf(1.0 / self.config.temperature),
            Rule::Uniform => 1.0,
        }
    }

    /// Samples a pair from `candidates` in proportion to the weights.
    pub fn sample<'a>(&self, candidates: &'a [Pair], rng: &mut impl Rng) -> &'a Pair {
        assert!(!candidates.is_empty(), "no (task, init state) to sample from");
        let weights: Vec<f64> = candidates.iter().map(|(t, k)| self.weight(t, *k)).collect();
        let total: f64 = weights.iter().sum();
        let mut x = rng.random::<f64>() * total;
        for (pair, w) in candidates.iter().zip(&weights) {
            if x < *w {
                return pair;
            }
            x -= w;
        }
        candidates.last().expect("non-empty")
    }

    /// Sampling probability per task (summed over its pairs in `candidates`), for logging.
    pub fn task_distribution(&self, candidates: &[Pair]) -> BTreeMap<String, f64> {
        let mut out: BTreeMap<String, f64> = BTreeMap::new();
        let mut total = 0.0;
        for (t, k) in candidates {
            let w = self.weight(t, *k);
            *out.entry(t.clone()).or_default() += w;
            total += w;
        }
        out.values_mut().for_each(|w| *w /= total);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn pairs() -> Vec<Pair> {
        ["easy", "half", "hard"].iter().map(|t| (t.to_string(), 0)).collect()
    }

    fn trained(rule: Rule) -> Curriculum {
        let mut c = Curriculum::new(CurriculumConfig { rule, decay: 1.0, ..Default::default() });
        for i in 0..40 {
            c.record("easy", 0, true);
            c.record("half", 0, i % 2 == 0);
            c.record("hard", 0, false);
        }
        c
    }

    fn frequencies(c: &Curriculum) -> BTreeMap<String, f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let candidates = pairs();
        let mut counts: BTreeMap<String, f64> = BTreeMap::new();
        for _ in 0..20_000 {
            *counts.entry(c.sample(&candidates, &mut rng).0.clone()).or_default() += 1.0 / 20_000.0;
        }
        counts
    }

    #[test]
    fn target50_prefers_the_task_near_half_success() {
        let f = frequencies(&trained(Rule::Target50));
        assert!(f["half"] > 0.6, "{f:?}");
        assert!(f["easy"] > 0.03 && f["hard"] > 0.03, "the floor keeps every task: {f:?}");
        let expected = trained(Rule::Target50).task_distribution(&pairs());
        for (t, p) in &expected {
            assert!((f[t] - p).abs() < 0.02, "sampled {f:?} vs weights {expected:?}");
        }
    }

    #[test]
    fn failure_weighted_prefers_failures_and_uniform_is_flat() {
        let f = frequencies(&trained(Rule::FailureWeighted));
        assert!(f["hard"] > f["half"] && f["half"] > f["easy"], "{f:?}");
        let f = frequencies(&trained(Rule::Uniform));
        for p in f.values() {
            assert!((p - 1.0 / 3.0).abs() < 0.02, "{f:?}");
        }
    }

    #[test]
    fn estimates_are_smoothed_and_decay_forgets() {
        let mut c = Curriculum::new(CurriculumConfig { decay: 0.5, ..Default::default() });
        assert_eq!(c.estimate("t", 3), 0.5);
        for _ in 0..20 {
            c.record("t", 3, false);
        }
        assert!(c.estimate("t", 3) < 0.35);
        for _ in 0..5 {
            c.record("t", 3, true);
        }
        assert!(c.estimate("t", 3) > 0.65, "old failures are forgotten: {}", c.estimate("t", 3));
    }

    #[test]
    fn sampling_is_deterministic_for_a_seed_and_survives_serialisation() {
        let c = trained(Rule::Target50);
        let restored: Curriculum = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(restored, c);
        let draw = |c: &Curriculum| {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            (0..50).map(|_| c.sample(&pairs(), &mut rng).0.clone()).collect::<Vec<_>>()
        };
        assert_eq!(draw(&c), draw(&restored));
    }
}
