//! Which (task, init state) an environment starts next.
//!
//! Each task and each (task, init state) pair keep decayed success counts, and a pair's
//! estimate is shrunk towards its task's:
//!
//! ```text
//! s ← d·s + success,  n ← d·n + 1                  (per pair and per task; d = `decay`)
//! p̂_task = (S + 1) / (N + 2)                       (Laplace: a task not yet tried is 1/2)
//! p̂ = (s + 2·p̂_task) / (n + 2)                     (a prior of strength 2 centred on the task)
//! ```
//!
//! An unseen pair is as good as its task. With the default's 100,000 random layouts a pair is
//! seldom drawn twice, so the task's estimate is what ranks the tasks; with the 50 fixed init
//! states the pairs' own counts soon dominate.
//!
//! The sampling weight of a pair is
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

/// Every pair RL episodes may start from: each task with the init states `0..per_task` (the
/// fixed ones, or with `ppo.random_init_states` the random layouts' indices). Kept as the
/// product, not a list: ten tasks x 100,000 layouts are a million pairs, and a draw costs
/// O(pairs seen) instead of O(pairs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Candidates {
    pub tasks: Vec<String>,
    pub per_task: u32,
}

impl Candidates {
    pub fn new(tasks: Vec<String>, per_task: u32) -> Self {
        Self { tasks, per_task }
    }

    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty() || self.per_task == 0
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
struct Counts {
    successes: f64,
    episodes: f64,
}

impl Counts {
    fn add(&mut self, decay: f64, success: bool) {
        self.successes = decay * self.successes + f64::from(u8::from(success));
        self.episodes = decay * self.episodes + 1.0;
    }
}

/// Success estimates per task and per pair, saved in checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    pub config: CurriculumConfig,
    counts: BTreeMap<String, BTreeMap<u32, Counts>>,
    /// Per task, over all its pairs (decayed per episode of the task). Absent in checkpoints
    /// written before it existed: such a run resumes with fresh task counts.
    #[serde(default)]
    task_counts: BTreeMap<String, Counts>,
}

impl Curriculum {
    pub fn new(config: CurriculumConfig) -> Self {
        Self { config, counts: BTreeMap::new(), task_counts: BTreeMap::new() }
    }

    /// Records the outcome of an episode started from `pair`.
    pub fn record(&mut self, task: &str, init_state: u32, success: bool) {
        let d = self.config.decay;
        self.counts.entry(task.to_string()).or_default().entry(init_state).or_default().add(d, success);
        self.task_counts.entry(task.to_string()).or_default().add(d, success);
    }

    /// The task's success estimate over all its pairs, (S + 1) / (N + 2): 1/2 before its first
    /// episode.
    pub fn task_estimate(&self, task: &str) -> f64 {
        let c = self.task_counts.get(task).copied().unwrap_or_default();
        (c.successes + 1.0) / (c.episodes + 2.0)
    }

    /// The smoothed success estimate p̂ of a pair: its counts under a prior of strength 2 whose
    /// mean is the task's estimate, so an unseen pair is as good as its task.
    pub fn estimate(&self, task: &str, init_state: u32) -> f64 {
        let c = self.counts.get(task).and_then(|m| m.get(&init_state)).copied().unwrap_or_default();
        (c.successes + 2.0 * self.task_estimate(task)) / (c.episodes + 2.0)
    }

    fn weight_of(&self, p: f64) -> f64 {
        match self.config.rule {
            Rule::Target50 => p * (1.0 - p) + self.config.floor,
            Rule::FailureWeighted => (1.0 - p).powf(1.0 / self.config.temperature),
            Rule::Uniform => 1.0,
        }
    }

    pub fn weight(&self, task: &str, init_state: u32) -> f64 {
        self.weight_of(self.estimate(task, init_state))
    }

    /// The pairs of `task` seen so far within `0..per_task`, in order, with their weights,
    /// and the weight every unseen pair shares.
    fn task_weights(&self, task: &str, per_task: u32) -> (Vec<(u32, f64)>, f64) {
        let seen = self.counts.get(task).map_or_else(Vec::new, |m| {
            m.keys().filter(|&&k| k < per_task).map(|&k| (k, self.weight(task, k))).collect()
        });
        (seen, self.weight_of(self.task_estimate(task)))
    }

    /// The summed weight of a task's pairs.
    fn task_total(&self, seen: &[(u32, f64)], unseen_weight: f64, per_task: u32) -> f64 {
        let unseen = f64::from(per_task) - seen.len() as f64;
        unseen * unseen_weight + seen.iter().map(|(_, w)| w).sum::<f64>()
    }

    /// Samples a pair from `candidates` in proportion to the weights: a task by its pairs'
    /// summed weight, then a pair of it, from one uniform draw.
    pub fn sample(&self, candidates: &Candidates, rng: &mut impl Rng) -> Pair {
        assert!(!candidates.is_empty(), "no (task, init state) to sample from");
        let n = candidates.per_task;
        let tasks: Vec<_> = candidates.tasks.iter().map(|t| (t, self.task_weights(t, n))).collect();
        let totals: Vec<f64> = tasks.iter().map(|(_, (seen, w0))| self.task_total(seen, *w0, n)).collect();
        let total: f64 = totals.iter().sum();
        let mut x = rng.random::<f64>() * total;
        for ((task, (seen, w0)), task_total) in tasks.iter().zip(&totals) {
            if x >= *task_total {
                x -= task_total;
                continue;
            }
            // Within the task: runs of unseen pairs (weight w0 each) between the seen ones.
            let mut next = 0u32;
            let unseen_run = |x: f64, from: u32, to: u32| -> Option<u32> {
                let run = f64::from(to - from) * w0;
                (x < run).then(|| from + ((x / w0) as u32).min(to - from - 1))
            };
            for &(k, w) in seen {
                if let Some(i) = unseen_run(x, next, k) {
                    return ((*task).clone(), i);
                }
                x -= f64::from(k - next) * w0;
                if x < w {
                    return ((*task).clone(), k);
                }
                x -= w;
                next = k + 1;
            }
            if next < n {
                if let Some(i) = unseen_run(x, next, n) {
                    return ((*task).clone(), i);
                }
            }
        }
        // Rounding at the end of the last task's range.
        (candidates.tasks.last().expect("non-empty").clone(), n - 1)
    }

    /// Sampling probability per task (summed over its pairs in `candidates`), for logging.
    pub fn task_distribution(&self, candidates: &Candidates) -> BTreeMap<String, f64> {
        let n = candidates.per_task;
        let mut out: BTreeMap<String, f64> = candidates
            .tasks
            .iter()
            .map(|t| {
                let (seen, w0) = self.task_weights(t, n);
                (t.clone(), self.task_total(&seen, w0, n))
            })
            .collect();
        let total: f64 = out.values().sum();
        out.values_mut().for_each(|w| *w /= total);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn pairs() -> Candidates {
        Candidates::new(["easy", "half", "hard"].iter().map(|t| t.to_string()).collect(), 1)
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
            *counts.entry(c.sample(&candidates, &mut rng).0).or_default() += 1.0 / 20_000.0;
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
            (0..50).map(|_| c.sample(&pairs(), &mut rng)).collect::<Vec<_>>()
        };
        assert_eq!(draw(&c), draw(&restored));
    }

    #[test]
    fn on_fresh_layouts_the_task_estimate_ranks_the_tasks() {
        // Every episode on a layout never drawn before, as with 100,000 random layouts: the
        // pairs' own counts say nothing, their task's do.
        let mut c = Curriculum::new(CurriculumConfig { decay: 1.0, ..Default::default() });
        for i in 0..40 {
            c.record("easy", i, true);
            c.record("half", 1000 + i, i % 2 == 0);
            c.record("hard", 2000 + i, false);
        }
        let candidates = Candidates::new(pairs().tasks, 100_000);
        let d = c.task_distribution(&candidates);
        assert!(d["half"] > 0.6, "{d:?}");
        assert!(c.task_estimate("easy") > 0.95 && c.task_estimate("hard") < 0.05);
        assert!((c.estimate("half", 99_999) - 0.5).abs() < 0.01);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let half = (0..2000).filter(|_| c.sample(&candidates, &mut rng).0 == "half").count();
        assert!((half as f64 / 2000.0 - d["half"]).abs() < 0.04, "{half}/2000 vs {d:?}");
    }

    #[test]
    fn each_pair_is_drawn_in_proportion_to_its_weight() {
        // Seen pairs at the start, middle and end of a task's range, a task never seen: the
        // runs of unseen pairs between them are drawn as the explicit weights say.
        let mut c = Curriculum::new(CurriculumConfig { decay: 1.0, ..Default::default() });
        for _ in 0..6 {
            c.record("a", 0, true);
            c.record("a", 3, false);
            c.record("a", 6, true);
        }
        c.record("a", 4, false);
        let candidates = Candidates::new(vec!["a".into(), "b".into()], 7);
        let all: Vec<Pair> = candidates
            .tasks
            .iter()
            .flat_map(|t| (0..candidates.per_task).map(move |k| (t.clone(), k)))
            .collect();
        let total: f64 = all.iter().map(|(t, k)| c.weight(t, *k)).sum();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 100_000;
        let mut counts: BTreeMap<Pair, usize> = BTreeMap::new();
        for _ in 0..n {
            *counts.entry(c.sample(&candidates, &mut rng)).or_default() += 1;
        }
        for pair in &all {
            let expected = c.weight(&pair.0, pair.1) / total;
            let drawn = counts.get(pair).copied().unwrap_or(0) as f64 / n as f64;
            assert!((drawn - expected).abs() < 0.006, "{pair:?}: drawn {drawn:.4}, weight {expected:.4}");
        }
        let d = c.task_distribution(&candidates);
        let a: f64 = (0..7).map(|k| c.weight("a", k)).sum::<f64>() / total;
        assert!((d["a"] - a).abs() < 1e-12, "{d:?} vs {a}");
    }
}
