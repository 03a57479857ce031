//! Learning curves of finished (or running) runs from their run folders: rollout success vs
//! env steps, pooled over windows of iterations with Wilson 95% intervals, and the held-out
//! evaluations before and after RL, one series per run, in one PNG.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use plot::{Panel, Series, Style};
use serde::{Deserialize, Serialize};

use trainer::stats::wilson_interval;

/// One line of a run's `metrics.jsonl` (the fields curves use).
#[derive(Clone, Debug, Deserialize)]
pub struct MetricsLine {
    pub env_steps: u64,
    pub episodes: u64,
    pub success_rate: f64,
}

impl MetricsLine {
    /// Successful episodes of the iteration (metrics.jsonl stores the rate).
    pub fn successes(&self) -> u64 {
        (self.success_rate * self.episodes as f64).round() as u64
    }
}

#[derive(Deserialize)]
struct Eval {
    overall: Held,
}

/// A held-out evaluation's overall count (`eval_before.json` / `eval_after.json`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
pub struct Held {
    pub successes: u64,
    pub episodes: u64,
}

/// What curves read from one run folder; every part may be missing (a run still going).
#[derive(Clone, Debug, Default)]
pub struct RunRecord {
    pub metrics: Vec<MetricsLine>,
    pub before: Option<Held>,
    pub after: Option<Held>,
}

/// One run's (or several pooled runs') curve as plotted: (env steps, pooled success, low,
/// high) per window.
#[derive(Debug, Serialize)]
pub struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
    /// Held-out (env steps, rate, low, high) before and after RL, where present.
    pub held_out: Vec<(f64, f64, f64, f64)>,
}

impl Curve {
    /// Env steps at the end of the first window whose pooled success reaches `threshold`.
    pub fn first_reaching(&self, threshold: f64) -> Option<f64> {
        self.points.iter().find(|p| p.1 >= threshold).map(|p| p.0)
    }
}

/// The text of `path`, or `None` where there is no such file (a run still going).
fn read_if_there(path: &Path) -> Result<Option<String>> {
    match std::fs::read_to_string(path) {
        Ok(text) => Ok(Some(text)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Reads `metrics.jsonl` (absent: no iterations) and the held-out evaluations of a run folder.
pub fn read_run(run: &Path) -> Result<RunRecord> {
    let path = run.join("metrics.jsonl");
    let metrics = match read_if_there(&path)? {
        Some(text) => text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                serde_json::from_str(l).with_context(|| format!("{}: line {}", path.display(), i + 1))
            })
            .collect::<Result<_>>()?,
        None => Vec::new(),
    };
    let held = |file: &str| -> Result<Option<Held>> {
        let p = run.join(file);
        let Some(text) = read_if_there(&p)? else { return Ok(None) };
        let e: Eval = serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
        Ok((e.overall.episodes > 0).then_some(e.overall))
    };
    Ok(RunRecord { metrics, before: held("eval_before.json")?, after: held("eval_after.json")? })
}

/// Pools successes and episodes over `held` and gives (rate, Wilson 95% low, high).
pub fn pooled(held: impl IntoIterator<Item = Held>) -> Option<(Held, f64, f64, f64)> {
    let total = held.into_iter().fold(Held::default(), |a, h| Held {
        successes: a.successes + h.successes,
        episodes: a.episodes + h.episodes,
    });
    if total.episodes == 0 {
        return None;
    }
    let (lo, hi) = wilson_interval(total.successes, total.episodes, 1.959964);
    Some((total, total.successes as f64 / total.episodes as f64, lo, hi))
}

/// The runs' curve with their episodes pooled: window k holds iterations k·window+1 ..
/// (k+1)·window of every run that has them; the held-out points pool the runs' evaluations
/// (before at 0 env steps, after at the last window's env steps).
pub fn pool(label: &str, runs: &[RunRecord], window: usize) -> Curve {
    let window = window.max(1);
    let windows = runs.iter().map(|r| r.metrics.len().div_ceil(window)).max().unwrap_or(0);
    let points: Vec<(f64, f64, f64, f64)> = (0..windows)
        .map(|k| {
            let chunks: Vec<&[MetricsLine]> =
                runs.iter().filter_map(|r| r.metrics.chunks(window).nth(k)).collect();
            let episodes: u64 = chunks.iter().flat_map(|c| c.iter()).map(|m| m.episodes).sum();
            let successes: u64 = chunks.iter().flat_map(|c| c.iter()).map(MetricsLine::successes).sum();
            let (lo, hi) = wilson_interval(successes, episodes, 1.959964);
            let x = chunks.iter().filter_map(|c| c.last()).map(|m| m.env_steps).max().unwrap_or(0) as f64;
            (x, successes as f64 / episodes.max(1) as f64, lo, hi)
        })
        .collect();
    let mut held_out = Vec::new();
    let last_steps = points.last().map_or(0.0, |p| p.0);
    let before: Vec<Held> = runs.iter().filter_map(|r| r.before).collect();
    let after: Vec<Held> = runs.iter().filter_map(|r| r.after).collect();
    for (x, held) in [(0.0, before), (last_steps, after)] {
        if let Some((_, rate, lo, hi)) = pooled(held) {
            held_out.push((x, rate, lo, hi));
        }
    }
    Curve { label: label.to_string(), points, held_out }
}

pub fn read_curve(label: &str, run: &Path, window: usize) -> Result<Curve> {
    let record = read_run(run)?;
    ensure!(!record.metrics.is_empty(), "{}: no iterations yet", run.join("metrics.jsonl").display());
    Ok(pool(label, &[record], window))
}

/// Plots `runs` (label, run folder) into `out` (PNG) and returns the curves.
pub fn plot_runs(runs: &[(String, PathBuf)], window: usize, out: &Path) -> Result<Vec<Curve>> {
    ensure!(!runs.is_empty(), "no runs to plot");
    let curves: Vec<Curve> = runs.iter().map(|(l, d)| read_curve(l, d, window)).collect::<Result<_>>()?;
    plot_curves(&curves, window, "success vs env steps (shaded: Wilson 95%)", out)?;
    Ok(curves)
}

/// Two panels, curve k in palette colour k in both: rollout success per window and held-out
/// success before/after RL. Curves without points (no iterations) are left out of the first.
pub fn plot_curves(curves: &[Curve], window: usize, title: &str, out: &Path) -> Result<()> {
    let mut rollout = Panel::new(
        format!("rollout success (T = sampling temperature), pooled over {window} iterations"),
        "env steps",
        "success rate",
    )
    .y_range(0.0, 1.0);
    let mut held_out =
        Panel::new("held-out success (greedy), before and after RL", "env steps", "success rate")
            .y_range(0.0, 1.0);
    for (k, c) in curves.iter().enumerate() {
        if !c.points.is_empty() {
            let xy = c.points.iter().map(|p| (p.0, p.1)).collect();
            let band = c.points.iter().map(|p| (p.0, p.2, p.3)).collect();
            // A line through one point (fewer iterations than a window) draws nothing.
            let style = if c.points.len() == 1 { Style::Markers } else { Style::Line };
            rollout = rollout.series(Series::new(&c.label, xy, style).band(band).colour(k));
        }
        if !c.held_out.is_empty() {
            let xy = c.held_out.iter().map(|p| (p.0, p.1)).collect();
            let band = c.held_out.iter().map(|p| (p.0, p.2, p.3)).collect();
            held_out = held_out.series(Series::new(&c.label, xy, Style::Line).band(band).colour(k));
        }
    }
    let panels: Vec<Panel> = [rollout, held_out].into_iter().filter(|p| !p.series.is_empty()).collect();
    ensure!(
        !panels.is_empty(),
        "{}: nothing to plot (no iterations and no held-out evaluations)",
        out.display()
    );
    if let Some(parent) = out.parent() {
        std::fs::create_dir_all(parent)?;
    }
    plot::write_png(out, title, &panels, 2)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(env_steps: u64, episodes: u64, successes: u64) -> MetricsLine {
        MetricsLine { env_steps, episodes, success_rate: successes as f64 / episodes.max(1) as f64 }
    }

    #[test]
    fn pooling_sums_episodes_per_window_over_runs() {
        let a = RunRecord {
            metrics: vec![line(100, 10, 1), line(200, 10, 3), line(300, 10, 9)],
            before: Some(Held { successes: 2, episodes: 20 }),
            after: Some(Held { successes: 10, episodes: 20 }),
        };
        // A shorter run (still going): only its first window counts, and only in window 0.
        let b = RunRecord {
            metrics: vec![line(100, 5, 0)],
            before: Some(Held { successes: 4, episodes: 20 }),
            after: None,
        };
        let c = pool("x", &[a, b], 2);
        assert_eq!(c.points.len(), 2);
        let (x0, p0, lo0, hi0) = c.points[0];
        assert_eq!((x0, p0), (200.0, 4.0 / 25.0));
        assert_eq!((lo0, hi0), wilson_interval(4, 25, 1.959964));
        assert_eq!((c.points[1].0, c.points[1].1), (300.0, 0.9));
        // Held out: before pools both runs (6/40), after only the finished one, at the last x.
        assert_eq!((c.held_out[0].0, c.held_out[0].1), (0.0, 6.0 / 40.0));
        assert_eq!((c.held_out[1].0, c.held_out[1].1), (300.0, 0.5));
        assert_eq!(c.first_reaching(0.16), Some(200.0));
        assert_eq!(c.first_reaching(0.5), Some(300.0));
        assert_eq!(c.first_reaching(0.95), None);
    }

    #[test]
    fn a_run_folder_reads_back_and_missing_parts_are_none() {
        let dir = tempfile::tempdir().unwrap();
        let r = read_run(dir.path()).unwrap();
        assert!(r.metrics.is_empty() && r.before.is_none() && r.after.is_none());
        std::fs::write(
            dir.path().join("metrics.jsonl"),
            "{\"iteration\":1,\"env_steps\":74,\"episodes\":4,\"success_rate\":0.25,\"policy_loss\":0.1}\n",
        )
        .unwrap();
        std::fs::write(
            dir.path().join("eval_after.json"),
            r#"{"tasks":{},"overall":{"episodes":8,"successes":3,"rate":0.375,"low":0.1,"high":0.7}}"#,
        )
        .unwrap();
        let r = read_run(dir.path()).unwrap();
        assert_eq!((r.metrics.len(), r.metrics[0].successes()), (1, 1));
        assert_eq!(r.after, Some(Held { successes: 3, episodes: 8 }));
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"env_steps\":1}\n").unwrap();
        let e = format!("{:#}", read_run(dir.path()).unwrap_err());
        assert!(e.contains("metrics.jsonl: line 1"), "{e}");
    }
}
