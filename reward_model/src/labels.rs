//! Pseudo-labels for the process reward model, computed per demonstration episode from the
//! commanded gripper and the measured end-effector path alone (no learned parts, deterministic).
//!
//! Labels are per step t of an episode (the observation action t was taken from, as in the demo
//! format): the progress the episode has made once action t is executed.
//!
//! 1. **Gripper state and events.** The commanded gripper after action t is closed when
//!    `actions[t][6] > 0`, open when `< 0`, unchanged when `== 0`, open before the first action
//!    (`executed_actions` when the episode has them: with the recorder's gripper noise the
//!    labels stay open through a spurious close that the gripper did execute)
//!    (the built-in env's rule, envs/README.md "Actions"; LIBERO uses the same sign). Events are
//!    the steps where that state flips (open→close, close→open); they must equal the episode's
//!    recorded `gripper_events`, else the episode is rejected (the actions are not the ones the
//!    recorder saw). Events split the episode into sub-tasks (reach+grasp, carry+release, ...).
//! 2. **End-effector speed.** s_t = ‖p_{t+1} − p_t‖ with p = `proprio[:, 0..3]` (the measured grip
//!    point, metres), the motion action t caused; the last step repeats the one before (there is
//!    no observation after the last action). It is smoothed with a centred moving average of
//!    `speed_window` steps (truncated at the ends).
//! 3. **Keyframes.** Inside each segment between events, the local minima of the smoothed speed
//!    (a run of equal values with a strictly faster step on both sides, the run's middle step)
//!    below `keyframe_speed_fraction` × the episode's median smoothed speed: where the arm slows
//!    down at a waypoint (above the object before the descent, at the top of the lift before
//!    the carry). Candidates are taken slowest first and kept when at least `min_keyframe_gap`
//!    steps from every event and every kept keyframe, and not within `edge_steps` of either end.
//! 4. **Progress** in [0, 1], non-decreasing. The milestones m_1 < … < m_K are the events and
//!    keyframes, plus, for a successful episode, the last step. Milestone k has the value
//!    (w_1 + … + w_k) / W, with w = `event_weight` or `keyframe_weight` and
//!    W = Σ w + `final_weight`, so with equal weights milestone k is worth k / (K + 1) and the
//!    final step of a success 1. Between milestones the label is linear, from 0 at t = 0; after
//!    the last one it stays flat. A failed episode gets the same construction without the final
//!    milestone, so it never reaches 1, times `failure_scale`. Why: a failure's milestones are
//!    real (it did grasp), but they did not lead to the goal, and a reward model trained on
//!    these labels should rank a trajectory that will fail below one that succeeds from the same
//!    point; 1.0 stays reserved for the state the sparse reward calls success.
//! 5. **Milestone** (binary, VLA-RL's released RPRM labels): 1 in a window
//!    of ±`milestone_half_window` steps around each gripper change, centred `close_offset` steps
//!    after an open→close flip (when the grasp has settled) and at a close→open flip, 1 on the
//!    last `final_steps` steps of a successful episode, 0 elsewhere. The released code uses ±2,
//!    11 and 10 steps on LIBERO (episodes of up to 220-520 steps at 20 Hz); our scripted demos
//!    are 15-24 steps (lift) to at most ~100 (long tasks) at 25 Hz, the fingers close within one
//!    step and the expert holds the grasp for 3 steps, so the defaults are ±1, 2 and 3: the
//!    window after a close at e covers e+1..e+3, the steps after the fingers have shut on the
//!    object (the grasp held, then the first lift step).
//!
//! Defaults, checked on 300 lift demos recorded with the default `[demos]` settings and on
//! freshly recorded goal, spatial and long demos (reward_model/README.md): `speed_window = 1`,
//! because the expert's slow-downs at waypoints last a single control step and a 3-step average
//! erases most of them (lift demos: 0.34 -> 0.07 keyframes per episode); noisier data wants a
//! wider window (demos recorded with `noise_std` 0.6: 6.6 keyframes per episode, 3.1 with 3
//! steps). `keyframe_speed_fraction = 0.8`: the minima that the demos' action noise makes sit at
//! 0.85-1 x the median speed, the expert's waypoint stops at 0.03-0.8 x.

use anyhow::{bail, ensure, Context, Result};
use rollout::demos::DemoEpisode;
use serde::{Deserialize, Serialize};

/// Every threshold of the labelling (`[rprm.labels]` in the run config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelConfig {
    /// Centred moving-average window of the end-effector speed, in steps (odd; 1: no smoothing).
    pub speed_window: usize,
    /// A keyframe's smoothed speed must be below this fraction of the episode's median smoothed
    /// speed.
    pub keyframe_speed_fraction: f64,
    /// Steps a keyframe keeps from every other milestone (gripper events and other keyframes).
    pub min_keyframe_gap: usize,
    /// No keyframe within this many steps of the episode's first or last step.
    pub edge_steps: usize,
    /// Progress weight of a gripper event (≥ 0).
    pub event_weight: f64,
    /// Progress weight of a keyframe (≥ 0).
    pub keyframe_weight: f64,
    /// Progress weight of the final step of a successful episode (> 0: it is what makes a
    /// success reach 1).
    pub final_weight: f64,
    /// A failed episode's progress is multiplied by this (in [0, 1)).
    pub failure_scale: f64,
    /// Binary label: the window after an open→close flip is centred this many steps after it.
    pub close_offset: usize,
    /// Binary label: half-width of the window around each gripper change, in steps.
    pub milestone_half_window: usize,
    /// Binary label: the last this many steps of a successful episode are 1.
    pub final_steps: usize,
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            speed_window: 1,
            keyframe_speed_fraction: 0.8,
            min_keyframe_gap: 3,
            edge_steps: 2,
            event_weight: 1.0,
            keyframe_weight: 1.0,
            final_weight: 1.0,
            failure_scale: 0.5,
            close_offset: 2,
            milestone_half_window: 1,
            final_steps: 3,
        }
    }
}

impl LabelConfig {
    pub fn validate(&self) -> Result<()> {
        let weights_ok = [self.event_weight, self.keyframe_weight].iter().all(|w| w.is_finite() && *w >= 0.0);
        let checks = [
            (
                self.speed_window % 2 == 1,
                format!("speed_window must be odd (centred), got {}", self.speed_window),
            ),
            (
                self.keyframe_speed_fraction.is_finite() && self.keyframe_speed_fraction >= 0.0,
                format!("keyframe_speed_fraction must be ≥ 0, got {}", self.keyframe_speed_fraction),
            ),
            (
                weights_ok,
                format!(
                    "event_weight and keyframe_weight must be ≥ 0, got {} and {}",
                    self.event_weight, self.keyframe_weight
                ),
            ),
            (
                self.final_weight.is_finite() && self.final_weight > 0.0,
                format!("final_weight must be > 0, got {}", self.final_weight),
            ),
            (
                (0.0..1.0).contains(&self.failure_scale),
                format!("failure_scale must be in [0, 1), got {}", self.failure_scale),
            ),
        ];
        for (ok, message) in checks {
            ensure!(ok, "invalid rprm.labels: {message}");
        }
        Ok(())
    }
}

/// Which label a consumer wants (both are always computed).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelKind {
    /// Dense progress in [0, 1].
    Progress,
    /// VLA-RL's binary "milestone reached" label.
    Milestone,
}

/// The labels of one episode, one value per step.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeLabels {
    pub progress: Vec<f32>,
    /// 0 or 1.
    pub milestone: Vec<f32>,
    /// Smoothed end-effector speed, metres per step.
    pub speed: Vec<f32>,
    /// The keyframe threshold: `keyframe_speed_fraction` × the median of `speed`.
    pub speed_threshold: f32,
    /// Commanded gripper state after action t.
    pub gripper_closed: Vec<bool>,
    /// Steps where the commanded gripper flips.
    pub events: Vec<usize>,
    pub keyframes: Vec<usize>,
}

impl EpisodeLabels {
    pub fn get(&self, kind: LabelKind) -> &[f32] {
        match kind {
            LabelKind::Progress => &self.progress,
            LabelKind::Milestone => &self.milestone,
        }
    }
}

/// Labels one episode (algorithm: module doc). Errors name the episode file.
pub fn label_episode(ep: &DemoEpisode, cfg: &LabelConfig) -> Result<EpisodeLabels> {
    cfg.validate()?;
    let name = ep.path.display();
    let steps = ep.len();
    ensure!(steps > 0, "{name}: no steps to label");
    let proprio = ep.proprio.as_ref().with_context(|| {
        format!("{name}: no tensor `proprio` (gripper and end-effector data are needed for RPRM labels)")
    })?;
    let recorded_events = ep.gripper_events.as_ref().with_context(|| {
        format!(
            "{name}: no tensor `gripper_events` (gripper and end-effector data are needed for RPRM labels)"
        )
    })?;
    ensure!(proprio.len() == steps, "{name}: {} proprio rows for {steps} actions", proprio.len());
    for (t, row) in proprio.iter().enumerate() {
        ensure!(
            row.len() >= 3,
            "{name}: proprio row {t} has {} values, expected ≥ 3 (x, y, z first)",
            row.len()
        );
        if let Some(i) = row[..3].iter().position(|v| !v.is_finite()) {
            bail!("{name}: `proprio` holds {} at step {t}, entry {i}", row[i]);
        }
    }
    let (commanded, which) = match &ep.executed_actions {
        Some(executed) => (executed, "executed_actions"),
        None => (&ep.actions, "actions"),
    };
    if let Some(t) = commanded.iter().position(|a| !a[6].is_finite()) {
        bail!("{name}: `{which}` holds {} at step {t}, entry 6 (the gripper)", commanded[t][6]);
    }

    let (gripper_closed, events) = gripper_states(commanded.iter().map(|a| a[6]));
    let recorded: Vec<usize> = recorded_events.iter().map(|&e| e as usize).collect();
    ensure!(
        events == recorded,
        "{name}: the commanded gripper (sign of {which}[:, 6]) flips at steps {events:?}, but the \
         recorded `gripper_events` are {recorded:?}"
    );

    let raw = raw_speed(proprio);
    let speed = moving_average(&raw, cfg.speed_window);
    let threshold = cfg.keyframe_speed_fraction * median(&speed);
    let keyframes = keyframes(&speed, threshold, &events, cfg);
    let success = ep.metadata.success;
    let progress = progress(steps, &events, &keyframes, success, cfg);
    let milestone = milestone(steps, &events, &gripper_closed, success, cfg);
    Ok(EpisodeLabels {
        progress: progress.iter().map(|&v| v as f32).collect(),
        milestone,
        speed: speed.iter().map(|&v| v as f32).collect(),
        speed_threshold: threshold as f32,
        gripper_closed,
        events,
        keyframes,
    })
}

/// Commanded gripper state after each action and the steps where it flips.
fn gripper_states(commands: impl Iterator<Item = f32>) -> (Vec<bool>, Vec<usize>) {
    let (mut closed, mut states, mut events) = (false, Vec::new(), Vec::new());
    for (t, g) in commands.enumerate() {
        // 0 keeps the previous command, as the env does.
        if g != 0.0 && (g > 0.0) != closed {
            closed = g > 0.0;
            events.push(t);
        }
        states.push(closed);
    }
    (states, events)
}

/// ‖p_{t+1} − p_t‖ of the first three proprio entries; the last step repeats the previous one.
fn raw_speed(proprio: &[Vec<f32>]) -> Vec<f64> {
    let mut speed: Vec<f64> = proprio
        .windows(2)
        .map(|w| (0..3).map(|i| f64::from(w[1][i] - w[0][i]).powi(2)).sum::<f64>().sqrt())
        .collect();
    speed.push(speed.last().copied().unwrap_or(0.0));
    speed
}

/// Centred moving average over `window` (odd) steps, the window cut at both ends.
fn moving_average(x: &[f64], window: usize) -> Vec<f64> {
    let half = window / 2;
    (0..x.len())
        .map(|t| {
            let (lo, hi) = (t.saturating_sub(half), (t + half).min(x.len() - 1));
            x[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64
        })
        .collect()
}

fn median(x: &[f64]) -> f64 {
    let mut sorted = x.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    }
}

fn keyframes(speed: &[f64], threshold: f64, events: &[usize], cfg: &LabelConfig) -> Vec<usize> {
    let steps = speed.len();
    let mut bounds = vec![0];
    bounds.extend(events.iter().copied().filter(|&e| e > 0));
    bounds.push(steps);
    // Local minima inside each segment [a, b): a run of equal values with a faster step on
    // each side, both inside the segment; the run's middle step stands for it.
    let mut candidates: Vec<(f64, usize)> = Vec::new();
    for seg in bounds.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        let mut t = a + 1;
        while t + 1 < b {
            let mut end = t;
            while end + 1 < b && speed[end + 1] == speed[t] {
                end += 1;
            }
            if end + 1 < b && speed[t - 1] > speed[t] && speed[end + 1] > speed[t] && speed[t] < threshold {
                candidates.push((speed[t], (t + end) / 2));
            }
            t = end + 1;
        }
    }
    candidates.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    let mut kept: Vec<usize> = Vec::new();
    for (_, t) in candidates {
        let inside = t >= cfg.edge_steps && t + cfg.edge_steps < steps;
        let apart = events.iter().chain(&kept).all(|&m| t.abs_diff(m) >= cfg.min_keyframe_gap);
        if inside && apart {
            kept.push(t);
        }
    }
    kept.sort_unstable();
    kept
}

fn progress(
    steps: usize,
    events: &[usize],
    keyframes: &[usize],
    success: bool,
    cfg: &LabelConfig,
) -> Vec<f64> {
    let mut milestones: Vec<(usize, f64)> = events
        .iter()
        .map(|&e| (e, cfg.event_weight))
        .chain(keyframes.iter().map(|&k| (k, cfg.keyframe_weight)))
        .collect();
    milestones.sort_by_key(|m| m.0);
    // The final milestone's weight is in the total for failures too: the goal they missed.
    let total: f64 = milestones.iter().map(|m| m.1).sum::<f64>() + cfg.final_weight;
    if success {
        milestones.push((steps - 1, cfg.final_weight));
    }
    // Anchors (step, value): 0 at t = 0, then each milestone's cumulative value; milestones on
    // the same step keep the largest (the cumulative value grows along the list).
    let mut anchors: Vec<(usize, f64)> = vec![(0, 0.0)];
    let mut cumulative = 0.0;
    for (t, w) in milestones {
        cumulative += w;
        let value = if success && t == steps - 1 { 1.0 } else { cumulative / total };
        match anchors.last_mut() {
            Some(last) if last.0 == t => last.1 = last.1.max(value),
            _ => anchors.push((t, value)),
        }
    }
    let scale = if success { 1.0 } else { cfg.failure_scale };
    (0..steps)
        .map(|t| {
            let i = anchors.partition_point(|a| a.0 <= t) - 1;
            let (t0, v0) = anchors[i];
            let value = match anchors.get(i + 1) {
                Some(&(t1, v1)) => v0 + (v1 - v0) * (t - t0) as f64 / (t1 - t0) as f64,
                None => v0,
            };
            scale * value
        })
        .collect()
}

fn milestone(steps: usize, events: &[usize], closed: &[bool], success: bool, cfg: &LabelConfig) -> Vec<f32> {
    let mut label = vec![0.0f32; steps];
    let mut mark = |centre: usize| {
        let lo = centre.saturating_sub(cfg.milestone_half_window);
        let hi = (centre + cfg.milestone_half_window).min(steps - 1);
        for v in label.iter_mut().take(hi + 1).skip(lo) {
            *v = 1.0;
        }
    };
    for &e in events {
        // After an open->close flip the grasp needs a few steps to settle; a release is done
        // when commanded.
        let centre = if closed[e] { e + cfg.close_offset } else { e };
        if centre < steps {
            mark(centre);
        }
    }
    if success {
        for v in label.iter_mut().skip(steps.saturating_sub(cfg.final_steps)) {
            *v = 1.0;
        }
    }
    label
}

#[cfg(test)]
mod tests {
    use super::*;
    use rollout::demos::EpisodeMetadata;
    use std::path::PathBuf;

    /// A scripted pick: approach fast, slow down to a stop above the object (a keyframe),
    /// descend, close and hold, lift; 24 steps, the gripper closes at step 12.
    fn pick(success: bool) -> DemoEpisode {
        let mut z = 0.20f32;
        let mut x = 0.0f32;
        let mut proprio = Vec::new();
        let mut actions = Vec::new();
        for t in 0..24 {
            proprio.push(vec![x, 0.0, z, 0.0, 0.0, 0.0, 0.045, 0.045]);
            let (dx, dz, grip) = match t {
                0..=4 => (0.02, 0.0, -1.0),
                5 => (0.008, 0.0, -1.0),
                6 => (0.001, 0.0, -1.0),
                7 => (0.01, -0.01, -1.0),
                8..=11 => (0.0, -0.02, -1.0),
                12..=14 => (0.0, 0.0, 1.0),
                _ => (0.0, 0.02, 1.0),
            };
            x += dx;
            z += dz;
            actions.push([dx / 0.02, 0.0, dz / 0.02, 0.0, 0.0, 0.0, grip]);
        }
        episode("pick", actions, proprio, vec![12], success)
    }

    fn episode(
        name: &str,
        actions: Vec<[f32; 7]>,
        proprio: Vec<Vec<f32>>,
        events: Vec<i64>,
        success: bool,
    ) -> DemoEpisode {
        let steps = actions.len();
        DemoEpisode {
            path: PathBuf::from(format!("demos/suite/{name}/0007.safetensors")),
            metadata: EpisodeMetadata {
                task: format!("suite/{name}"),
                instruction: "pick it up".into(),
                success,
                suite: None,
                init_state: None,
                seed: None,
                image_size: None,
                noise_std: None,
            },
            images: vec![0; steps * 3],
            scene_state: None,
            image_shape: [steps, 1, 1, 3],
            actions,
            executed_actions: None,
            proprio: Some(proprio),
            gripper_events: Some(events),
            rewards: None,
        }
    }

    fn err(ep: &DemoEpisode, cfg: &LabelConfig) -> String {
        format!("{:#}", label_episode(ep, cfg).unwrap_err())
    }

    #[test]
    fn events_and_the_slow_down_keyframe_are_found() {
        let l = label_episode(&pick(true), &LabelConfig::default()).unwrap();
        assert_eq!(l.events, [12]);
        assert_eq!(l.keyframes, [6], "speed {:?} threshold {}", l.speed, l.speed_threshold);
        assert_eq!(&l.gripper_closed[10..14], [false, false, true, true]);
        // Milestones at 6 and 12, and the final step 23: 1/3, 2/3, 1.
        assert!((l.progress[6] - 1.0 / 3.0).abs() < 1e-6, "{:?}", l.progress);
        assert!((l.progress[12] - 2.0 / 3.0).abs() < 1e-6, "{:?}", l.progress);
        assert!((l.progress[3] - 0.5 / 3.0).abs() < 1e-6, "linear from 0 at t = 0: {:?}", l.progress);
        assert_eq!((l.progress[0], l.progress[23]), (0.0, 1.0));
    }

    /// With the recorder's gripper noise the gripper executed a close (steps 2-3) that the
    /// labels (`actions`) do not show; the recorded events are the executed ones, and so are the
    /// labeller's.
    #[test]
    fn the_executed_gripper_gives_the_events_when_the_episode_has_it() {
        let mut ep = pick(true);
        let mut executed = ep.actions.clone();
        executed[2][6] = 1.0;
        executed[3][6] = 1.0;
        ep.gripper_events = Some(vec![2, 4, 12]);
        assert!(err(&ep, &LabelConfig::default()).contains("sign of actions[:, 6]"));
        ep.executed_actions = Some(executed);
        let l = label_episode(&ep, &LabelConfig::default()).unwrap();
        assert_eq!(l.events, [2, 4, 12]);
        assert_eq!(&l.gripper_closed[1..5], [false, true, true, false]);
    }

    #[test]
    fn progress_is_monotone_in_range_and_reaches_one_only_on_success() {
        let cfg = LabelConfig::default();
        let ok = label_episode(&pick(true), &cfg).unwrap();
        let failed = label_episode(&pick(false), &cfg).unwrap();
        for l in [&ok, &failed] {
            assert!(l.progress.windows(2).all(|w| w[0] <= w[1]), "{:?}", l.progress);
            assert!(l.progress.iter().all(|v| (0.0..=1.0).contains(v)), "{:?}", l.progress);
        }
        assert_eq!(*ok.progress.last().unwrap(), 1.0);
        assert!(failed.progress.iter().all(|&v| v < 1.0), "{:?}", failed.progress);
        // The same signals: the failure is lower wherever the success has made progress.
        for (t, (f, s)) in failed.progress.iter().zip(&ok.progress).enumerate() {
            assert!(f < s || *s == 0.0, "step {t}: failed {f} vs success {s}");
        }
        // Without the final milestone the failure stays flat after its last milestone (12):
        // 2/3 of the way, halved.
        assert!((failed.progress[23] - 0.5 * 2.0 / 3.0).abs() < 1e-6, "{:?}", failed.progress);
        assert_eq!(failed.progress[12], failed.progress[23]);
    }

    #[test]
    fn the_binary_label_marks_the_grasp_and_the_end_of_a_success() {
        let cfg = LabelConfig::default();
        let l = label_episode(&pick(true), &cfg).unwrap();
        let ones: Vec<usize> = (0..24).filter(|&t| l.milestone[t] == 1.0).collect();
        // Close at 12: window centred at 14 (±1); the last 3 steps of the success.
        assert_eq!(ones, [13, 14, 15, 21, 22, 23]);
        let l = label_episode(&pick(false), &cfg).unwrap();
        let ones: Vec<usize> = (0..24).filter(|&t| l.milestone[t] == 1.0).collect();
        assert_eq!(ones, [13, 14, 15]);
        assert_eq!(l.get(LabelKind::Milestone), &l.milestone[..]);
        // A release is marked at the flip itself.
        let mut ep = pick(false);
        for a in &mut ep.actions[18..] {
            a[6] = -1.0;
        }
        ep.gripper_events = Some(vec![12, 18]);
        let l = label_episode(&ep, &cfg).unwrap();
        assert_eq!(l.events, [12, 18]);
        let ones: Vec<usize> = (0..24).filter(|&t| l.milestone[t] == 1.0).collect();
        assert_eq!(ones, [13, 14, 15, 17, 18, 19]);
    }

    /// Moves along x with the given per-step speeds (units of 1/128 m, exact in f32, so equal
    /// speeds compare equal), the gripper closing at `close`.
    fn along_x(speeds: &[u32], close: usize) -> DemoEpisode {
        let unit = 1.0 / 128.0;
        let mut x = 0u32;
        let proprio: Vec<Vec<f32>> = speeds
            .iter()
            .map(|s| {
                let row = vec![x as f32 * unit, 0.0, 0.1];
                x += s;
                row
            })
            .collect();
        let actions: Vec<[f32; 7]> = (0..speeds.len())
            .map(|t| [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, if t >= close { 1.0 } else { -1.0 }])
            .collect();
        episode("gaps", actions, proprio, vec![close as i64], true)
    }

    #[test]
    fn keyframes_keep_their_distance_and_the_edges() {
        // Slow-downs at 5 (3), 7 (2) and 15 (1), a close at 17; elsewhere 6, median 6.
        let speeds = [6, 6, 6, 6, 4, 3, 4, 2, 6, 6, 6, 6, 6, 6, 4, 1, 4, 6, 6, 6];
        let ep = along_x(&speeds, 17);
        let cfg = LabelConfig::default();
        let l = label_episode(&ep, &cfg).unwrap();
        // 15 is kept first (slowest) but sits 2 steps from the event; 7 is next; 5 is 2 from 7.
        assert_eq!(l.keyframes, [7], "speed {:?} threshold {}", l.speed, l.speed_threshold);
        let all: Vec<usize> = l.keyframes.iter().chain(&l.events).copied().collect();
        for (i, a) in all.iter().enumerate() {
            for b in &all[i + 1..] {
                assert!(a.abs_diff(*b) >= cfg.min_keyframe_gap, "{all:?}");
            }
        }
        let near = LabelConfig { min_keyframe_gap: 1, ..cfg.clone() };
        assert_eq!(label_episode(&ep, &near).unwrap().keyframes, [5, 7, 15]);
        let edges = LabelConfig { edge_steps: 6, ..near.clone() };
        let l = label_episode(&ep, &edges).unwrap();
        assert_eq!(l.keyframes, [7], "5 is within 6 steps of the start, 15 within 6 of the end");
        let strict = LabelConfig { keyframe_speed_fraction: 0.4, ..near.clone() };
        assert_eq!(label_episode(&ep, &strict).unwrap().keyframes, [7, 15], "3 is not below 0.4 x 6");
        // A plateau at the minimum counts once, at its middle; a still stretch that reaches an
        // event (the grasp) is no minimum at all.
        let speeds = [6, 6, 6, 6, 4, 1, 1, 1, 4, 6, 6, 6, 0, 0, 0, 6, 6, 6];
        let l = label_episode(&along_x(&speeds, 12), &near).unwrap();
        assert_eq!(l.keyframes, [6], "speed {:?}", l.speed);
    }

    #[test]
    fn labels_are_deterministic_and_the_weights_apply() {
        let cfg = LabelConfig::default();
        assert_eq!(label_episode(&pick(true), &cfg).unwrap(), label_episode(&pick(true), &cfg).unwrap());
        let heavy_events = LabelConfig { event_weight: 2.0, ..cfg };
        let l = label_episode(&pick(true), &heavy_events).unwrap();
        // Weights 1 (keyframe 6), 2 (event 12), 1 (final): 1/4 then 3/4.
        assert!(
            (l.progress[6] - 0.25).abs() < 1e-6 && (l.progress[12] - 0.75).abs() < 1e-6,
            "{:?}",
            l.progress
        );
    }

    #[test]
    fn smoothing_widens_a_one_step_dip() {
        let raw = [4.0, 4.0, 1.0, 4.0, 4.0];
        assert_eq!(moving_average(&raw, 1), raw);
        assert_eq!(moving_average(&raw, 3), [4.0, 3.0, 3.0, 3.0, 4.0]);
        assert_eq!(median(&[3.0, 1.0, 2.0, 10.0]), 2.5);
    }

    #[test]
    fn missing_or_bad_data_names_the_episode() {
        let cfg = LabelConfig::default();
        let mut ep = pick(true);
        ep.proprio = None;
        let e = err(&ep, &cfg);
        assert!(e.contains("demos/suite/pick/0007.safetensors: no tensor `proprio`"), "{e}");
        assert!(e.contains("needed for RPRM labels"), "{e}");
        let mut ep = pick(true);
        ep.gripper_events = None;
        assert!(err(&ep, &cfg).contains("0007.safetensors: no tensor `gripper_events`"));
        let mut ep = pick(true);
        ep.gripper_events = Some(vec![11]);
        let e = err(&ep, &cfg);
        assert!(e.contains("0007.safetensors") && e.contains("[12]") && e.contains("[11]"), "{e}");
        let mut ep = pick(true);
        ep.proprio.as_mut().unwrap()[4][2] = f32::NAN;
        let e = err(&ep, &cfg);
        assert!(e.contains("0007.safetensors: `proprio` holds NaN at step 4, entry 2"), "{e}");
        let mut ep = pick(true);
        ep.actions[3][6] = f32::INFINITY;
        let e = err(&ep, &cfg);
        assert!(e.contains("0007.safetensors: `actions` holds inf at step 3"), "{e}");
        let e = err(&pick(true), &LabelConfig { speed_window: 4, ..cfg.clone() });
        assert!(e.contains("speed_window must be odd") && e.contains("got 4"), "{e}");
        let e = err(&pick(true), &LabelConfig { failure_scale: 1.0, ..cfg });
        assert!(e.contains("failure_scale"), "{e}");
    }

    #[test]
    fn a_zero_gripper_command_keeps_the_state() {
        let (closed, events) = gripper_states([-1.0, 0.0, 0.5, 0.0, 0.0, -0.2, 0.0].into_iter());
        assert_eq!(closed, [false, false, true, true, true, false, false]);
        assert_eq!(events, [2, 5]);
    }
}
