//! Learning curves of finished (or running) runs from their run folders: rollout success vs
//! env steps, pooled over windows of iterations with Wilson 95% intervals, and the held-out
//! evaluations before and after RL, one series per run, in one PNG.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use plot::{Panel, Series, Style};
use serde::{Deserialize, Serialize};

use crate::stats::wilson_interval;

#[derive(Deserialize)]
struct MetricsLine {
    env_steps: u64,
    episodes: u64,
    success_rate: f64,
}

#[derive(Deserialize)]
struct Eval {
    overall: EvalOverall,
}

#[derive(Deserialize)]
struct EvalOverall {
    rate: f64,
    low: f64,
    high: f64,
    episodes: u64,
}

/// One run's curve as plotted: (env steps, pooled success, low, high) per window.
#[derive(Debug, Serialize)]
pub struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
    /// Held-out (env steps, rate, low, high) before and after RL, where present.
    pub held_out: Vec<(f64, f64, f64, f64)>,
}

pub fn read_curve(label: &str, run: &Path, window: usize) -> Result<Curve> {
    let path = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let lines: Vec<MetricsLine> = text
        .lines()
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{}: line {}", path.display(), i + 1)))
        .collect::<Result<_>>()?;
    ensure!(!lines.is_empty(), "{}: no iterations yet", path.display());
    let points = lines
        .chunks(window.max(1))
        .map(|w| {
            let episodes: u64 = w.iter().map(|m| m.episodes).sum();
            let successes: u64 = w.iter().map(|m| (m.success_rate * m.episodes as f64).round() as u64).sum();
            let (lo, hi) = wilson_interval(successes, episodes, 1.959964);
            let x = w.last().expect("non-empty window").env_steps as f64;
            (x, successes as f64 / episodes.max(1) as f64, lo, hi)
        })
        .collect();
    let mut held_out = Vec::new();
    let last_steps = lines.last().map_or(0, |m| m.env_steps) as f64;
    for (file, x) in [("eval_before.json", 0.0), ("eval_after.json", last_steps)] {
        let p = run.join(file);
        if let Ok(text) = std::fs::read_to_string(&p) {
            let e: Eval = serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
            if e.overall.episodes > 0 {
                held_out.push((x, e.overall.rate, e.overall.low, e.overall.high));
            }
        }
    }
    Ok(Curve { label: label.to_string(), points, held_out })
}

/// Plots `runs` (label, run folder) into `out` (PNG) and returns the curves.
pub fn plot_runs(runs: &[(String, PathBuf)], window: usize, out: &Path) -> Result<Vec<Curve>> {
    ensure!(!runs.is_empty(), "no runs to plot");
    let curves: Vec<Curve> = runs.iter().map(|(l, d)| read_curve(l, d, window)).collect::<Result<_>>()?;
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
        let xy = c.points.iter().map(|p| (p.0, p.1)).collect();
        let band = c.points.iter().map(|p| (p.0, p.2, p.3)).collect();
        rollout = rollout.series(Series::new(&c.label, xy, Style::Line).band(band).colour(k));
        if !c.held_out.is_empty() {
            let xy = c.held_out.iter().map(|p| (p.0, p.1)).collect();
            let band = c.held_out.iter().map(|p| (p.0, p.2, p.3)).collect();
            held_out = held_out.series(Series::new(&c.label, xy, Style::Line).band(band).colour(k));
        }
    }
    if let Some(parent) = out.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let mut panels = vec![rollout];
    if !held_out.series.is_empty() {
        panels.push(held_out);
    }
    plot::write_png(out, "success vs env steps (shaded: Wilson 95%)", &panels, 2)?;
    Ok(curves)
}
