//! Generalised advantage estimation over a rollout of T steps x N environments.
//!
//! Termination and truncation are different: a terminated episode has no future (its next value
//! is 0), a truncated one does (its next value is V of the final observation, bootstrapped), and
//! in both cases the advantage does not flow back across the episode boundary, because the
//! buffer's next row already belongs to a new episode (auto-reset).

/// How an environment's episode stands after a step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StepEnd {
    /// The episode goes on: the next row's value is the bootstrap.
    Continue,
    /// Ended by the task (success or failure criterion): no future reward.
    Terminated,
    /// Cut by a step limit or a fault: bootstrap with `V(final observation)`.
    Truncated { bootstrap_value: f32 },
}

/// Advantages and returns, row-major [T][N] like the inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct Advantages {
    pub advantages: Vec<f32>,
    /// `advantages + values`: the value-function targets.
    pub returns: Vec<f32>,
}

/// GAE(γ, λ). `rewards`, `values`, `ends` are row-major [T][N]; `last_values` [N] are the values
/// of the observations after the last step (for environments whose last step was `Continue`).
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    ends: &[StepEnd],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
) -> Advantages {
    let n = last_values.len();
    assert!(n > 0 && rewards.len().is_multiple_of(n), "rewards are not [T][{n}]");
    assert_eq!(values.len(), rewards.len(), "values and rewards differ in length");
    assert_eq!(ends.len(), rewards.len(), "ends and rewards differ in length");
    let steps = rewards.len() / n;
    let mut advantages = vec![0.0f32; rewards.len()];
    let mut running = vec![0.0f32; n];
    for t in (0..steps).rev() {
        for e in 0..n {
            let i = t * n + e;
            let following = if t + 1 < steps { values[i + n] } else { last_values[e] };
            let (next_value, continues) = match ends[i] {
                StepEnd::Continue => (following, 1.0),
                StepEnd::Terminated => (0.0, 0.0),
                StepEnd::Truncated { bootstrap_value } => (bootstrap_value, 0.0),
            };
            let delta = rewards[i] + gamma * next_value - values[i];
            running[e] = delta + gamma * lambda * continues * running[e];
            advantages[i] = running[e];
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    Advantages { advantages, returns }
}

/// Group-relative advantages (GRPO-style, as SimpleVLA-RL): environments `[g·G, (g+1)·G)` ran
/// the same layout, so each one's first episode is compared with its group's, A = (R − mean) /
/// max(std, `std_floor`) over the group's finished first episodes, given to every step of that
/// episode. A group whose episodes all agree (all fail or all succeed) carries no signal and
/// gets 0. Steps after
/// an env's first episode (auto-reset into an episode the rollout cuts off) and first episodes
/// that did not end within the rollout are not valid samples (`valid[i] = false`).
pub fn group_advantages(
    rewards: &[f32],
    ends: &[StepEnd],
    n: usize,
    group_size: usize,
    std_floor: f64,
) -> (Vec<f32>, Vec<bool>) {
    assert!(n > 0 && rewards.len().is_multiple_of(n), "rewards are not [T][{n}]");
    assert!(
        group_size > 0 && n.is_multiple_of(group_size),
        "{n} envs do not split into groups of {group_size}"
    );
    assert_eq!(ends.len(), rewards.len(), "ends and rewards differ in length");
    let steps = rewards.len() / n;
    // Per env: the first episode's return and length, if it ended within the rollout.
    let first: Vec<Option<(f32, usize)>> = (0..n)
        .map(|e| {
            let mut ret = 0.0;
            for t in 0..steps {
                ret += rewards[t * n + e];
                if ends[t * n + e] != StepEnd::Continue {
                    return Some((ret, t + 1));
                }
            }
            None
        })
        .collect();
    let mut advantages = vec![0.0f32; rewards.len()];
    let mut valid = vec![false; rewards.len()];
    for group in (0..n).collect::<Vec<_>>().chunks(group_size) {
        let finished: Vec<f64> = group.iter().filter_map(|&e| first[e].map(|(r, _)| r as f64)).collect();
        let k = finished.len() as f64;
        let mean = finished.iter().sum::<f64>() / k.max(1.0);
        let std = (finished.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / k.max(1.0)).sqrt();
        for &e in group {
            let Some((ret, len)) = first[e] else { continue };
            let a = if std > 1e-6 { ((ret as f64 - mean) / std.max(std_floor)) as f32 } else { 0.0 };
            for t in 0..len {
                advantages[t * n + e] = a;
                valid[t * n + e] = true;
            }
        }
    }
    (advantages, valid)
}

/// The samples a group-advantage update uses: the steps of first episodes (`valid`), without
/// those whose advantage is 0 when `skip_zero` (their group agreed: no policy gradient).
pub fn update_samples(valid: &[bool], advantages: &[f32], skip_zero: bool) -> Vec<usize> {
    (0..valid.len()).filter(|&i| valid[i] && !(skip_zero && advantages[i] == 0.0)).collect()
}

/// Scales each first episode's advantages by L̄ / L (L its length in steps, L̄ the mean length
/// of the rollout's first episodes; `valid` [T][n] marks their steps), so that every episode
/// weighs the same in the policy loss's per-step mean (GRPO's 1/|o| per sequence). Per step,
/// a failed episode that runs to the time limit would otherwise outweigh a success that ended
/// early, and the update would mostly push probability off failed actions.
pub fn weight_by_episode(advantages: &mut [f32], valid: &[bool], n: usize) {
    let lengths = episode_lengths(valid, n);
    let episodes = lengths.iter().filter(|&&l| l > 0).count();
    if episodes == 0 {
        return;
    }
    let mean = lengths.iter().sum::<usize>() as f32 / episodes as f32;
    scale_by_episode_length(advantages, valid, &lengths, mean);
}

/// Per env of `valid` [T][n]: the steps of its first episode (0: none).
pub fn episode_lengths(valid: &[bool], n: usize) -> Vec<usize> {
    assert!(n > 0 && valid.len().is_multiple_of(n), "not [T][{n}]");
    (0..n).map(|e| valid.iter().skip(e).step_by(n).filter(|&&v| v).count()).collect()
}

/// `weight_by_episode` with the mean length `mean` given (with several ranks: over every
/// rank's first episodes).
pub fn scale_by_episode_length(advantages: &mut [f32], valid: &[bool], lengths: &[usize], mean: f32) {
    let n = lengths.len();
    assert!(valid.len() == advantages.len() && valid.len().is_multiple_of(n), "not [T][{n}]");
    for (i, a) in advantages.iter_mut().enumerate() {
        if valid[i] {
            *a *= mean / lengths[i % n] as f32;
        }
    }
}

/// Normalises advantages to zero mean and unit std (an option of the PPO update).
pub fn normalize(advantages: &mut [f32]) {
    let n = advantages.len() as f64;
    if n < 2.0 {
        return;
    }
    let mean = advantages.iter().map(|&a| a as f64).sum::<f64>() / n;
    let var = advantages.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
    standardize(advantages, mean, var);
}

/// (a − mean) / std, std = √var floored at 1e-8 (`normalize` with the moments given: with
/// several ranks, those of every rank's advantages).
pub fn standardize(advantages: &mut [f32], mean: f64, var: f64) {
    let std = var.sqrt().max(1e-8);
    for a in advantages {
        *a = ((*a as f64 - mean) / std) as f32;
    }
}

#[cfg(test)]
mod tests {
    /// Two groups of 2 envs over 2 steps: one group split (A = ±1), one that agreed (A = 0).
    #[test]
    fn skipping_zero_advantages_keeps_only_groups_that_disagreed() {
        use super::*;
        let (n, group) = (4, 2);
        // Step 0: env 0 succeeds, env 1 fails (group 0 split); envs 2, 3 both fail (group 1 agreed).
        let rewards = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let t = StepEnd::Terminated;
        let c = StepEnd::Truncated { bootstrap_value: 0.0 };
        let ends = [t, c, c, c, StepEnd::Continue, StepEnd::Continue, StepEnd::Continue, StepEnd::Continue];
        let (adv, valid) = group_advantages(&rewards, &ends, n, group, 0.0);
        assert_eq!(update_samples(&valid, &adv, false), [0, 1, 2, 3]);
        assert_eq!(update_samples(&valid, &adv, true), [0, 1]);
        assert!(adv[0] > 0.0 && adv[1] < 0.0 && adv[2] == 0.0 && adv[3] == 0.0, "{adv:?}");
    }

    /// A group of failures that a dense reward tells apart by 0.02: divided by its std the
    /// difference becomes ±1, as large as a success against a failure; with a floor of 0.3 it
    /// stays small, and the group with a success (std 0.45) is unchanged.
    #[test]
    fn a_std_floor_keeps_small_reward_differences_small() {
        use super::*;
        let (n, group) = (4, 2);
        let f = StepEnd::Truncated { bootstrap_value: 0.0 };
        // One step each: group 0 a success (1.0) and a failure (0.1); group 1 two failures
        // whose shaping differs by 0.02.
        let rewards = [1.0, 0.1, 0.12, 0.1];
        let ends = [StepEnd::Terminated, f, f, f];
        let (plain, _) = group_advantages(&rewards, &ends, n, group, 0.0);
        let (floored, _) = group_advantages(&rewards, &ends, n, group, 0.3);
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(&plain, &[1.0, -1.0, 1.0, -1.0]), "{plain:?}");
        assert!(close(&floored, &[1.0, -1.0, 0.01 / 0.3, -0.01 / 0.3]), "{floored:?}");
    }

    /// A 1-step success and a 3-step failure in one group: per step the failure had 3x the
    /// weight; scaled by L̄ / L both episodes sum to the same magnitude.
    #[test]
    fn weighting_by_episode_gives_every_episode_the_same_total_weight() {
        use super::*;
        let n = 2;
        let c = StepEnd::Continue;
        let rewards = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let ends = [StepEnd::Terminated, c, c, c, c, StepEnd::Truncated { bootstrap_value: 0.0 }];
        let (mut adv, valid) = group_advantages(&rewards, &ends, n, 2, 0.0);
        let total = |adv: &[f32], e: usize| (0..3).map(|t| adv[t * n + e]).sum::<f32>();
        assert!((total(&adv, 0) - 1.0).abs() < 1e-6 && (total(&adv, 1) + 3.0).abs() < 1e-6, "{adv:?}");
        weight_by_episode(&mut adv, &valid, n);
        // L̄ = 2: the success's step x2, the failure's steps x2/3.
        assert!((total(&adv, 0) - 2.0).abs() < 1e-5, "{adv:?}");
        assert!((total(&adv, 1) + 2.0).abs() < 1e-5, "{adv:?}");
        assert!(valid.iter().zip(&adv).all(|(v, a)| *v || *a == 0.0));
    }

    use super::*;

    /// The textbook definition, one environment, written as sums of discounted deltas.
    fn reference(
        rewards: &[f32],
        values: &[f32],
        next_values: &[f32],
        cuts: &[bool],
        g: f32,
        l: f32,
    ) -> Vec<f32> {
        let t = rewards.len();
        (0..t)
            .map(|s| {
                let mut sum = 0.0;
                let mut w = 1.0;
                for k in s..t {
                    sum += w * (rewards[k] + g * next_values[k] - values[k]);
                    if cuts[k] {
                        break;
                    }
                    w *= g * l;
                }
                sum
            })
            .collect()
    }

    #[test]
    fn matches_the_definition_with_a_terminated_and_a_truncated_episode() {
        let rewards = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5];
        let values = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7];
        let ends = [
            StepEnd::Continue,
            StepEnd::Continue,
            StepEnd::Terminated,
            StepEnd::Continue,
            StepEnd::Truncated { bootstrap_value: 0.9 },
            StepEnd::Continue,
            StepEnd::Continue,
        ];
        let last = [0.8];
        let (g, l) = (0.99, 0.95);
        let out = gae(&rewards, &values, &ends, &last, g, l);
        let next_values = [0.2, 0.3, 0.0, 0.5, 0.9, 0.7, 0.8];
        let cuts = [false, false, true, false, true, false, false];
        let expected = reference(&rewards, &values, &next_values, &cuts, g, l);
        for (a, b) in out.advantages.iter().zip(&expected) {
            assert!((a - b).abs() < 1e-6, "{:?} vs {expected:?}", out.advantages);
        }
        for ((ret, adv), v) in out.returns.iter().zip(&out.advantages).zip(&values) {
            assert!((ret - adv - v).abs() < 1e-6);
        }
    }

    #[test]
    fn truncation_bootstraps_and_termination_does_not() {
        let values = [0.5];
        let terminated = gae(&[0.0], &values, &[StepEnd::Terminated], &[10.0], 0.9, 0.9);
        let truncated =
            gae(&[0.0], &values, &[StepEnd::Truncated { bootstrap_value: 2.0 }], &[10.0], 0.9, 0.9);
        assert!((terminated.advantages[0] - (-0.5)).abs() < 1e-6);
        assert!((truncated.advantages[0] - (0.9 * 2.0 - 0.5)).abs() < 1e-6);
    }

    #[test]
    fn environments_are_independent_columns() {
        // Two envs interleaved row-major: each column must equal its single-env result.
        let r = [[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]];
        let v = [[0.3, 0.1], [0.2, 0.4], [0.6, 0.5]];
        let e = [
            [StepEnd::Continue, StepEnd::Terminated],
            [StepEnd::Terminated, StepEnd::Continue],
            [StepEnd::Continue, StepEnd::Continue],
        ];
        let last = [0.7, 0.2];
        let flat = |x: &[[f32; 2]; 3]| x.iter().flatten().copied().collect::<Vec<_>>();
        let ends: Vec<StepEnd> = e.iter().flatten().copied().collect();
        let both = gae(&flat(&r), &flat(&v), &ends, &last, 0.97, 0.9);
        for col in 0..2 {
            let column = |x: &[[f32; 2]; 3]| x.iter().map(|row| row[col]).collect::<Vec<_>>();
            let ends: Vec<StepEnd> = e.iter().map(|row| row[col]).collect();
            let one = gae(&column(&r), &column(&v), &ends, &[last[col]], 0.97, 0.9);
            let picked: Vec<f32> = (0..3).map(|t| both.advantages[t * 2 + col]).collect();
            assert_eq!(picked, one.advantages);
        }
    }

    #[test]
    fn group_advantages_compare_first_episodes_within_each_group() {
        use StepEnd::*;
        // 4 envs in 2 groups, 3 steps. Env 0 succeeds at step 2, env 1 fails (truncated) at
        // step 3, env 2 fails at step 1 then starts another episode, env 3 never finishes.
        let n = 4;
        let rewards = [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let t = Truncated { bootstrap_value: 0.5 };
        let ends = [
            Continue, Continue, t, Continue, Terminated, Continue, Continue, Continue, Continue, t,
            Terminated, Continue,
        ];
        let (a, valid) = group_advantages(&rewards, &ends, n, 2, 0.0);
        // Group 0: returns 1 and 0, mean 0.5, std 0.5: +1 for every step of env 0's episode, -1 for env 1's.
        assert_eq!((a[0], a[4]), (1.0, 1.0));
        assert!(!valid[8], "env 0's second episode is not a sample");
        assert_eq!((a[1], a[5], a[9]), (-1.0, -1.0, -1.0));
        assert!(valid[1] && valid[5] && valid[9]);
        // Group 1: only env 2 finished (alone: no comparison, advantage 0); env 3 is not a sample.
        assert_eq!(a[2], 0.0);
        assert!(valid[2] && !valid[6] && !valid[10]);
        assert!(!valid[3] && !valid[7] && !valid[11]);
    }

    #[test]
    fn normalized_advantages_have_zero_mean_unit_std() {
        let mut a = vec![1.0, 2.0, 3.0, 10.0];
        normalize(&mut a);
        let mean: f32 = a.iter().sum::<f32>() / 4.0;
        let var: f32 = a.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 3.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
    }
}
