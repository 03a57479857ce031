//! The sweep's report, from the runs finished so far: one row per arm (held-out success before
//! and after RL pooled over seeds, env steps to a rollout-success threshold, wall time per run)
//! in `summary.csv` and `summary.md`, and the arms' pooled curves in `success.png`.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};

use super::file::Arm;
use super::plan::{self, Plan, Run};
use super::schedule::read_wall;
use crate::curves::{self, Curve, Held, RunRecord};

#[derive(Clone, Copy, Debug)]
pub struct ReportOptions {
    /// Env steps to the first window whose pooled rollout success reaches this.
    pub threshold: f64,
    /// Iterations pooled per point of the curves.
    pub window: usize,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self { threshold: 0.3, window: 10 }
    }
}

pub(super) fn duration(d: Duration) -> String {
    let s = d.as_secs_f64().round() as u64;
    match s {
        s if s >= 3600 => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
        s if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        s => format!("{s}s"),
    }
}

/// Held-out success of an arm's finished runs.
#[derive(Clone, Debug, PartialEq)]
pub struct PooledRate {
    /// Mean over seeds of each seed's success rate.
    pub mean: f64,
    /// Successes and episodes summed over seeds, and their Wilson 95% interval.
    pub successes: u64,
    pub episodes: u64,
    pub low: f64,
    pub high: f64,
}

impl PooledRate {
    fn from_runs(held: &[Held]) -> Option<Self> {
        let (total, _, low, high) = curves::pooled(held.iter().copied())?;
        let rates: Vec<f64> = held.iter().map(|h| h.successes as f64 / h.episodes as f64).collect();
        let mean = rates.iter().sum::<f64>() / rates.len() as f64;
        Some(Self { mean, successes: total.successes, episodes: total.episodes, low, high })
    }

    fn cell(&self) -> String {
        format!(
            "{:.1}% [{:.1}, {:.1}] ({}/{})",
            100.0 * self.mean,
            100.0 * self.low,
            100.0 * self.high,
            self.successes,
            self.episodes
        )
    }
}

/// One arm's row of the report; everything in it is over the arm's finished runs.
#[derive(Debug)]
pub struct ArmSummary {
    pub arm: String,
    pub overrides: Vec<String>,
    pub seeds: usize,
    /// Runs with eval_after.json.
    pub done: usize,
    pub before: Option<PooledRate>,
    pub after: Option<PooledRate>,
    /// Env steps at the end of the first window whose rollout success (pooled over seeds)
    /// reaches the threshold.
    pub steps_to_threshold: Option<f64>,
    /// Mean over the finished runs that have it (`sweep.json`).
    pub wall_s: Option<f64>,
    pub curve: Curve,
}

/// Aggregates an arm's run folders: only finished runs (eval_after.json) count, so before and
/// after, the curve and the threshold all describe the same runs.
pub fn summarize_arm(arm: &Arm, runs: &[PathBuf], opts: &ReportOptions) -> Result<ArmSummary> {
    let finished: Vec<&PathBuf> = runs.iter().filter(|d| plan::finished(d)).collect();
    let records: Vec<RunRecord> = finished.iter().map(|d| curves::read_run(d)).collect::<Result<_>>()?;
    let pick = |f: fn(&RunRecord) -> Option<Held>| -> Vec<Held> { records.iter().filter_map(f).collect() };
    let curve = curves::pool(&arm.name, &records, opts.window);
    let walls: Vec<f64> = finished.iter().filter_map(|d| read_wall(d)).collect();
    Ok(ArmSummary {
        arm: arm.name.clone(),
        overrides: arm.overrides.clone(),
        seeds: runs.len(),
        done: finished.len(),
        before: PooledRate::from_runs(&pick(|r| r.before)),
        after: PooledRate::from_runs(&pick(|r| r.after)),
        steps_to_threshold: curve.first_reaching(opts.threshold),
        wall_s: (!walls.is_empty()).then(|| walls.iter().sum::<f64>() / walls.len() as f64),
        curve,
    })
}

/// `<sweep>/summary.csv`, `summary.md` and `success.png` (when a finished run has something to
/// plot), from the runs finished so far.
pub fn write_report(plan: &Plan, opts: &ReportOptions) -> Result<Vec<ArmSummary>> {
    let summaries: Vec<ArmSummary> = plan
        .arms
        .iter()
        .enumerate()
        .map(|(a, arm)| {
            let dirs: Vec<PathBuf> = plan.runs_of(a).map(Run::dir).collect();
            summarize_arm(arm, &dirs, opts).with_context(|| format!("arm {:?}", arm.name))
        })
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(&plan.dir).with_context(|| format!("creating {}", plan.dir.display()))?;
    let csv_path = plan.dir.join("summary.csv");
    std::fs::write(&csv_path, summary_csv(&summaries, opts))
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let png = plan.dir.join("success.png");
    let plotted: Vec<Curve> = summaries
        .iter()
        .map(|s| Curve {
            label: format!("{} ({} seed{})", s.arm, s.done, if s.done == 1 { "" } else { "s" }),
            points: s.curve.points.clone(),
            held_out: s.curve.held_out.clone(),
        })
        .collect();
    let figure = if plotted.iter().any(|c| !c.points.is_empty() || !c.held_out.is_empty()) {
        let title = format!("sweep {}: success vs env steps, seeds pooled (shaded: Wilson 95%)", plan.name);
        curves::plot_curves(&plotted, opts.window, &title, &png)?;
        true
    } else {
        // A stale figure would contradict the table.
        let _ = std::fs::remove_file(&png);
        false
    };
    let md_path = plan.dir.join("summary.md");
    std::fs::write(&md_path, summary_md(plan, &summaries, opts, figure))
        .with_context(|| format!("writing {}", md_path.display()))?;
    Ok(summaries)
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub fn summary_csv(summaries: &[ArmSummary], opts: &ReportOptions) -> String {
    let mut out = String::from(
        "arm,seeds,seeds_done,before_mean,before_low,before_high,before_successes,before_episodes,\
         after_mean,after_low,after_high,after_successes,after_episodes,threshold,env_steps_to_threshold,\
         wall_s_mean,overrides\n",
    );
    let rate = |r: &Option<PooledRate>| match r {
        Some(r) => format!("{:.4},{:.4},{:.4},{},{}", r.mean, r.low, r.high, r.successes, r.episodes),
        None => ",,,,".into(),
    };
    for s in summaries {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{}",
            csv_field(&s.arm),
            s.seeds,
            s.done,
            rate(&s.before),
            rate(&s.after),
            opts.threshold,
            s.steps_to_threshold.map_or(String::new(), |x| format!("{x:.0}")),
            s.wall_s.map_or(String::new(), |w| format!("{w:.0}")),
            csv_field(&s.overrides.join(" ")),
        );
    }
    out
}

/// The report's table (markdown), also printed at the end of a sweep.
pub fn summary_table(summaries: &[ArmSummary], opts: &ReportOptions) -> String {
    let mut out = format!(
        "| arm | seeds done | held-out before RL | held-out after RL | env steps to {:.0}% | wall / run |\n\
         |---|---|---|---|---|---|\n",
        100.0 * opts.threshold
    );
    let cell = |r: &Option<PooledRate>| r.as_ref().map_or("-".into(), PooledRate::cell);
    for s in summaries {
        let _ = writeln!(
            out,
            "| {} | {}/{} | {} | {} | {} | {} |",
            s.arm,
            s.done,
            s.seeds,
            cell(&s.before),
            cell(&s.after),
            s.steps_to_threshold.map_or("-".into(), plot::compact_number),
            s.wall_s.map_or("-".into(), |w| duration(Duration::from_secs_f64(w))),
        );
    }
    out
}

fn summary_md(plan: &Plan, summaries: &[ArmSummary], opts: &ReportOptions, figure: bool) -> String {
    let code = |v: &[String]| {
        if v.is_empty() {
            "(none)".to_string()
        } else {
            v.iter().map(|o| format!("`{o}`")).collect::<Vec<_>>().join(", ")
        }
    };
    let mut out = format!("# Sweep `{}`\n\n", plan.name);
    let _ = writeln!(
        out,
        "Sweep file `{}`; base config {}; seeds {:?}; every arm: {}{}.\n",
        plan.file.display(),
        plan.base.as_ref().map_or("the built-in defaults".into(), |b| format!("`{}`", b.display())),
        plan.seeds,
        code(&plan.set),
        if plan.extra.is_empty() { String::new() } else { format!("; command line: {}", code(&plan.extra)) },
    );
    out += &summary_table(summaries, opts);
    let _ = writeln!(
        out,
        "\nEvery column is over an arm's finished runs (`eval_after.json` present). Held-out success: \
         the mean over seeds, with the Wilson 95% interval of the episodes pooled over seeds \
         (successes/episodes). Env steps to {:.0}%: the end of the first window of {} PPO iterations whose \
         rollout success, pooled over seeds, reaches it (\"-\": never). Wall / run: the mean time the \
         sweep waited on a run (shared stages not included; attempts cut short by killing the sweep \
         not counted).\n",
        100.0 * opts.threshold,
        opts.window
    );
    out += "## Arms\n\n";
    for s in summaries {
        let _ = writeln!(out, "- `{}`: {}", s.arm, code(&s.overrides));
    }
    if !plan.stages.is_empty() {
        out += "\n## Shared stages\n\n";
        for s in &plan.stages {
            let users: Vec<String> = s
                .users
                .iter()
                .map(|&u| format!("{}-s{}", plan.arms[plan.runs[u].arm].name, plan.runs[u].seed))
                .collect();
            let _ = writeln!(
                out,
                "- {} s{}: `{}` ({}), linked into {}",
                s.kind.tag().to_uppercase(),
                s.seed,
                s.dir().display(),
                if s.done() { "done" } else { "not done" },
                users.join(", ")
            );
        }
    }
    if figure {
        out += "\n![success vs env steps per arm, seeds pooled](success.png)\n";
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::{plan, write};
    use super::*;

    fn eval(successes: u64, episodes: u64) -> String {
        format!(
            r#"{{"tasks":{{}},"overall":{{"episodes":{episodes},"successes":{successes},"rate":0.0,"low":0.0,"high":1.0}}}}"#
        )
    }

    fn metrics(lines: &[(u64, u64, u64)]) -> String {
        lines
            .iter()
            .enumerate()
            .map(|(i, (steps, episodes, successes))| {
                format!(
                    "{{\"iteration\":{},\"env_steps\":{steps},\"episodes\":{episodes},\"success_rate\":{}}}\n",
                    i + 1,
                    *successes as f64 / *episodes as f64
                )
            })
            .collect()
    }

    #[test]
    fn the_report_pools_finished_seeds() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(
            dir.path(),
            "name = \"rep\"\nseeds = [0, 1]\nset = [RUNS_DIR]\n[grid]\n\"curriculum.rule\" = ['\"uniform\"', '\"target50\"']\n",
        );
        let run = |arm: &str, seed: u64| plan.dir.join(format!("{arm}-s{seed}"));
        // uniform: both seeds finished. Windows of 2: (1+3)/(10+10) + (2+2)/(8+12) = 8/40 first,
        // then (5)/(10) + (9)/(10) = 14/20.
        write(run("uniform", 0).join("metrics.jsonl"), &metrics(&[(100, 10, 1), (200, 10, 3), (300, 10, 5)]));
        write(run("uniform", 1).join("metrics.jsonl"), &metrics(&[(100, 8, 2), (200, 12, 2), (300, 10, 9)]));
        write(run("uniform", 0).join("eval_before.json"), &eval(2, 20));
        write(run("uniform", 1).join("eval_before.json"), &eval(6, 20));
        write(run("uniform", 0).join("eval_after.json"), &eval(10, 20));
        write(run("uniform", 1).join("eval_after.json"), &eval(15, 20));
        write(run("uniform", 0).join("sweep.json"), "{\"wall_s\": 100.0}");
        write(run("uniform", 1).join("sweep.json"), "{\"wall_s\": 300.0}");
        // target50: seed 1 still running (no eval_after): left out of everything.
        write(run("target50", 0).join("metrics.jsonl"), &metrics(&[(100, 10, 0), (200, 10, 1)]));
        write(run("target50", 0).join("eval_before.json"), &eval(4, 20));
        write(run("target50", 0).join("eval_after.json"), &eval(4, 20));
        write(run("target50", 1).join("metrics.jsonl"), &metrics(&[(100, 10, 10), (200, 10, 10)]));
        write(run("target50", 1).join("eval_before.json"), &eval(20, 20));

        let opts = ReportOptions { threshold: 0.3, window: 2 };
        let s = write_report(&plan, &opts).unwrap();
        assert_eq!((s[0].arm.as_str(), s[0].seeds, s[0].done), ("uniform", 2, 2));
        let after = s[0].after.as_ref().unwrap();
        assert_eq!((after.successes, after.episodes), (25, 40));
        assert!((after.mean - 0.625).abs() < 1e-12);
        assert_eq!((after.low, after.high), trainer::stats::wilson_interval(25, 40, 1.959964));
        let before = s[0].before.as_ref().unwrap();
        assert_eq!((before.successes, before.episodes, before.mean), (8, 40, 0.2));
        assert_eq!(s[0].curve.points.len(), 2);
        assert_eq!(s[0].curve.points[0].1, 8.0 / 40.0);
        // 20% in the first window, 70% in the second (ending at 300 env steps).
        assert_eq!(s[0].steps_to_threshold, Some(300.0));
        assert_eq!(s[0].wall_s, Some(200.0));
        assert_eq!((s[1].done, s[1].steps_to_threshold, s[1].wall_s), (1, None, None));
        assert_eq!(s[1].before.as_ref().unwrap().successes, 4, "the unfinished seed's 20/20 is not counted");

        let csv = std::fs::read_to_string(plan.dir.join("summary.csv")).unwrap();
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 3, "{csv}");
        assert!(
            rows[1].starts_with("uniform,2,2,0.2000,") && rows[1].contains(",25,40,0.3,300,200,"),
            "{csv}"
        );
        assert!(rows[2].starts_with("target50,2,1,") && rows[2].contains(",0.3,,,"), "{csv}");
        let md = std::fs::read_to_string(plan.dir.join("summary.md")).unwrap();
        assert!(md.contains("| uniform | 2/2 | 20.0% [") && md.contains("(25/40) | 300 | 3m20s |"), "{md}");
        assert!(md.contains("| target50 | 1/2 |") && md.contains("success.png"), "{md}");
        assert!(plan.dir.join("success.png").is_file());
        // A lower threshold is reached in the first window.
        let s = write_report(&plan, &ReportOptions { threshold: 0.2, window: 2 }).unwrap();
        assert_eq!(s[0].steps_to_threshold, Some(200.0));
    }
}
