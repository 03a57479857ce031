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
#[derive(Clone, Debug, Serialize)]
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

/// One arm of `vla-rl curves`: the runs given one label (its seeds), pooled, and each alone.
#[derive(Debug)]
pub struct ArmCurves {
    pub pooled: Curve,
    pub runs: Vec<(PathBuf, Curve)>,
}

impl ArmCurves {
    /// The arm's name in a plot's legend: its label, and how many runs it pools when several.
    pub fn legend(&self) -> String {
        match self.runs.len() {
            0 | 1 => self.pooled.label.clone(),
            n => format!("{} ({n} runs)", self.pooled.label),
        }
    }
}

/// Reads `runs` (label, run folder) into arms, in the order their labels first appear: runs
/// sharing a label pool into one curve, as a sweep's seeds do.
pub fn read_arms(runs: &[(String, PathBuf)], window: usize) -> Result<Vec<ArmCurves>> {
    ensure!(!runs.is_empty(), "no runs to plot");
    let mut labels: Vec<&str> = Vec::new();
    for (label, _) in runs {
        if !labels.contains(&label.as_str()) {
            labels.push(label);
        }
    }
    labels
        .into_iter()
        .map(|label| {
            let dirs: Vec<&PathBuf> = runs.iter().filter(|(l, _)| l == label).map(|(_, d)| d).collect();
            let mut records = Vec::new();
            for dir in &dirs {
                let record = read_run(dir)?;
                ensure!(
                    !record.metrics.is_empty(),
                    "{}: no iterations yet",
                    dir.join("metrics.jsonl").display()
                );
                records.push(record);
            }
            let each = dirs
                .iter()
                .zip(&records)
                .map(|(d, r)| ((*d).clone(), pool(label, std::slice::from_ref(r), window)));
            Ok(ArmCurves { runs: each.collect(), pooled: pool(label, &records, window) })
        })
        .collect()
}

/// Plots `runs` (label, run folder; a label given several runs is one pooled curve) into `out`
/// (PNG) and returns the arms.
pub fn plot_runs(runs: &[(String, PathBuf)], window: usize, out: &Path) -> Result<Vec<ArmCurves>> {
    let arms = read_arms(runs, window)?;
    let pooled: Vec<Curve> = arms.iter().map(|a| Curve { label: a.legend(), ..a.pooled.clone() }).collect();
    plot_curves(&pooled, window, "success vs env steps (shaded: Wilson 95%)", out)?;
    Ok(arms)
}

/// How fast each run and arm learned on its rollouts, as markdown: env steps at the end of the
/// first window reaching `threshold` (`Curve::first_reaching`, the sweep report's figure), the
/// first and last windows' success, and the held-out success before → after RL.
pub fn threshold_table(arms: &[ArmCurves], threshold: f64, window: usize) -> String {
    let pct = |x: f64| format!("{:.1}%", 100.0 * x);
    let row = |label: &str, run: &str, c: &Curve| {
        let steps = c.first_reaching(threshold).map_or("not reached".to_string(), |x| format!("{x:.0}"));
        let (first, last) = (c.points.first().map_or(0.0, |p| p.1), c.points.last().map_or(0.0, |p| p.1));
        let held: Vec<String> = c.held_out.iter().map(|h| pct(h.1)).collect();
        format!("| {label} | {run} | {steps} | {} | {} | {} |\n", pct(first), pct(last), held.join(" → "))
    };
    let mut out = format!(
        "| arm | run | env steps to {} ({window}-iteration windows) | first window | last window | held-out before → after |\n|---|---|---|---|---|---|\n",
        pct(threshold)
    );
    for arm in arms {
        for (dir, c) in &arm.runs {
            out += &row(&arm.pooled.label, &dir.display().to_string(), c);
        }
        if arm.runs.len() > 1 {
            out += &row(
                &format!("**{}**", arm.pooled.label),
                &format!("{} runs pooled", arm.runs.len()),
                &arm.pooled,
            );
        }
    }
    out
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

    fn write_run(dir: &Path, lines: &[(u64, u64, u64)]) {
        std::fs::create_dir_all(dir).unwrap();
        let text: String = lines
            .iter()
            .map(|&(s, n, k)| {
                format!("{{\"env_steps\":{s},\"episodes\":{n},\"success_rate\":{}}}\n", k as f64 / n as f64)
            })
            .collect();
        std::fs::write(dir.join("metrics.jsonl"), text).unwrap();
    }

    #[test]
    fn runs_sharing_a_label_pool_into_one_arm_with_steps_to_a_threshold() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
        write_run(&a, &[(100, 10, 1), (200, 10, 5), (300, 10, 6)]);
        write_run(&b, &[(100, 10, 1), (200, 10, 1), (300, 10, 2)]);
        write_run(&c, &[(100, 10, 9), (200, 10, 9), (300, 10, 9)]);
        let runs = [("x".to_string(), a.clone()), ("y".to_string(), c), ("x".to_string(), b)];
        let arms = read_arms(&runs, 1).unwrap();
        assert_eq!(arms.iter().map(|a| a.pooled.label.as_str()).collect::<Vec<_>>(), ["x", "y"]);
        assert_eq!(arms[0].runs.len(), 2);
        // Pooled: 2/20, 6/20, 8/20 per window; run a alone reaches 50% at 200, run b never.
        assert_eq!(arms[0].pooled.points.iter().map(|p| p.1).collect::<Vec<_>>(), [0.1, 0.3, 0.4]);
        assert_eq!(arms[0].pooled.first_reaching(0.3), Some(200.0));
        let table = threshold_table(&arms, 0.5, 1);
        assert!(table.contains(&format!("| x | {} | 200 | 10.0% | 60.0% |", a.display())), "{table}");
        assert!(table.contains("| not reached | 10.0% | 20.0% |"), "{table}");
        assert!(table.contains("| **x** | 2 runs pooled | not reached | 10.0% | 40.0% |"), "{table}");
        assert!(table.contains("| y | ") && !table.contains("**y**"), "{table}");
        assert_eq!(arms.iter().map(ArmCurves::legend).collect::<Vec<_>>(), ["x (2 runs)", "y"]);
        let png = dir.path().join("curves.png");
        assert_eq!(plot_runs(&runs, 1, &png).unwrap().len(), 2);
        assert!(png.is_file());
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
