//! `vla-rl sweep run`: the jobs still to do (shared stages first, a run after the stages it
//! takes output from), run a few at once, each failure reported while the others go on, then
//! the report.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};

use super::plan::{Plan, Run};
use super::process::{allowed_cpus, spawn, split_cpus};
use super::report::{duration, summary_table, write_report, ReportOptions};
use super::stage::{has_stage, link_stage, StageKind};
use crate::curves::{self, Held};

/// `vla-rl sweep run` settings.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Runs at once.
    pub parallel: usize,
    /// The report's rollout-success threshold and window (see [`ReportOptions`]).
    pub report: ReportOptions,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Target {
    Stage(usize),
    Run(usize),
}

enum State {
    Waiting,
    Running { child: Child, slot: usize, started: Instant, rest: VecDeque<Vec<String>> },
    Succeeded,
    Failed(String),
}

struct Job {
    target: Target,
    label: String,
    deps: Vec<usize>,
    state: State,
}

/// Runs every unfinished run of the plan (and the shared stages they need), `opts.parallel` at
/// once, each a subprocess of `exe`; a failure is reported and the others go on. Then writes the
/// report. Fails, after all that, if any run failed.
pub fn run(plan: &Plan, exe: &Path, opts: &RunOptions) -> Result<()> {
    ensure!(opts.parallel >= 1, "--parallel must be ≥ 1");
    std::fs::create_dir_all(&plan.dir).with_context(|| format!("creating {}", plan.dir.display()))?;
    let copy = plan.dir.join("sweep.toml");
    // Copying a file onto itself would truncate it.
    if std::fs::canonicalize(&plan.file).ok() != std::fs::canonicalize(&copy).ok() {
        std::fs::copy(&plan.file, &copy)
            .with_context(|| format!("copying {} to {}", plan.file.display(), copy.display()))?;
    }
    plan.check_unchanged()?;
    let mut jobs = schedule(plan);
    let finished_before = plan.runs.iter().filter(|r| r.finished()).count();
    println!(
        "sweep {}: {} runs ({} finished already, skipped), {} shared stages to run, {} at once -> {}",
        plan.name,
        plan.runs.len(),
        finished_before,
        jobs.iter().filter(|j| matches!(j.target, Target::Stage(_))).count(),
        opts.parallel,
        plan.dir.display()
    );
    let slots = (opts.parallel > 1).then(|| split_cpus(&allowed_cpus(), opts.parallel));
    let cpus_of = |slot: usize| slots.as_ref().map(|s| s[slot].as_slice());
    let mut free = vec![true; opts.parallel];
    let bar = trainer::progress::progress(plan.runs.len() as u64, "runs");
    bar.set_position(finished_before as u64);
    let mut ended = finished_before;
    let total = plan.runs.len();
    loop {
        // Jobs whose stage failed cannot run.
        for j in 0..jobs.len() {
            if !matches!(jobs[j].state, State::Waiting) {
                continue;
            }
            if let Some(&d) = jobs[j].deps.iter().find(|&&d| matches!(jobs[d].state, State::Failed(_))) {
                let why = anyhow::anyhow!("not started: its shared stage ({}) failed", jobs[d].label);
                settle(&mut jobs[j], Err(why), &mut ended, total, &bar);
            }
        }
        for j in 0..jobs.len() {
            let Some(slot) = free.iter().position(|&f| f) else { break };
            let ready = matches!(jobs[j].state, State::Waiting)
                && jobs[j].deps.iter().all(|&d| matches!(jobs[d].state, State::Succeeded));
            if !ready {
                continue;
            }
            match start(plan, exe, jobs[j].target, cpus_of(slot)) {
                Ok((child, rest)) => {
                    free[slot] = false;
                    jobs[j].state = State::Running { child, slot, started: Instant::now(), rest };
                }
                Err(e) => settle(&mut jobs[j], Err(e), &mut ended, total, &bar),
            }
        }
        let running: Vec<&str> = jobs
            .iter()
            .filter(|j| matches!(j.state, State::Running { .. }))
            .map(|j| j.label.as_str())
            .collect();
        if running.is_empty() && !jobs.iter().any(|j| matches!(j.state, State::Waiting)) {
            break;
        }
        bar.set_message(format!("running: {}", running.join(", ")));
        std::thread::sleep(Duration::from_millis(200));
        for job in jobs.iter_mut() {
            let State::Running { child, slot, started, rest } = &mut job.state else { continue };
            let Some(status) = child.try_wait().context("waiting for a run")? else { continue };
            let (slot, wall) = (*slot, started.elapsed());
            // A stage's next command (after one that succeeded) takes the same slot.
            let next = if status.success() { rest.pop_front() } else { None };
            let outcome = match next {
                Some(next) => match spawn(exe, &next, &log_path(plan, job.target), cpus_of(slot)) {
                    Ok(c) => {
                        *child = c;
                        continue;
                    }
                    Err(e) => Err(e),
                },
                None => finish(plan, job.target, status, wall),
            };
            free[slot] = true;
            settle(job, outcome, &mut ended, total, &bar);
        }
    }
    bar.finish_and_clear();
    let summaries = write_report(plan, &opts.report)?;
    println!("\n{}", summary_table(&summaries, &opts.report));
    println!("report: {}", plan.dir.join("summary.md").display());
    let failed: Vec<String> = jobs
        .iter()
        .filter_map(|j| match &j.state {
            State::Failed(why) => Some(format!("  {}: {why}", j.label)),
            _ => None,
        })
        .collect();
    if !failed.is_empty() {
        bail!("{} of the sweep's jobs failed:\n{}", failed.len(), failed.join("\n"));
    }
    Ok(())
}

/// Ends a job: prints its line (a run's with its place among the runs) and sets its state.
fn settle(
    job: &mut Job,
    outcome: Result<String>,
    ended: &mut usize,
    total: usize,
    bar: &indicatif::ProgressBar,
) {
    let prefix = match job.target {
        Target::Run(_) => {
            *ended += 1;
            bar.set_position(*ended as u64);
            format!("[{ended}/{total}] ")
        }
        Target::Stage(_) => String::new(),
    };
    job.state = match outcome {
        Ok(line) => {
            bar.suspend(|| println!("{prefix}{}: {line}", job.label));
            State::Succeeded
        }
        Err(e) => {
            let why = format!("{e:#}");
            bar.suspend(|| println!("{prefix}FAILED {}: {why}", job.label));
            State::Failed(why)
        }
    };
}

/// The jobs still to do, stages first: a stage is needed when a run still to do (or a needed RPRM
/// stage) lacks its output; a run waits for the stages it takes output from.
fn schedule(plan: &Plan) -> Vec<Job> {
    let todo: Vec<bool> = plan.runs.iter().map(|r| !r.finished()).collect();
    let lacks = |r: &Run, kind| !has_stage(&r.dir(), &r.config, kind);
    let mut needed = vec![false; plan.stages.len()];
    // RPRM stages first: a needed one may need its SFT stage.
    for (i, s) in plan.stages.iter().enumerate().filter(|(_, s)| s.kind == StageKind::Rprm) {
        needed[i] = !s.done() && s.users.iter().any(|&u| todo[u] && lacks(&plan.runs[u], StageKind::Rprm));
    }
    for (i, s) in plan.stages.iter().enumerate().filter(|(_, s)| s.kind == StageKind::Sft) {
        let for_runs = s.users.iter().any(|&u| todo[u] && lacks(&plan.runs[u], StageKind::Sft));
        let for_rprm =
            plan.stages.iter().enumerate().any(|(k, r)| {
                needed[k] && r.sft == Some(i) && !has_stage(&r.dir(), &r.config, StageKind::Sft)
            });
        needed[i] = !s.done() && (for_runs || for_rprm);
    }
    let mut jobs: Vec<Job> = Vec::new();
    let mut job_of_stage = vec![None; plan.stages.len()];
    for kind in [StageKind::Sft, StageKind::Rprm] {
        for (i, s) in plan.stages.iter().enumerate().filter(|(i, s)| s.kind == kind && needed[*i]) {
            let deps = s.sft.and_then(|k| job_of_stage[k]).into_iter().collect();
            job_of_stage[i] = Some(jobs.len());
            jobs.push(Job {
                target: Target::Stage(i),
                label: format!("shared {} s{} ({} runs)", kind.tag().to_uppercase(), s.seed, s.users.len()),
                deps,
                state: State::Waiting,
            });
        }
    }
    for (i, r) in plan.runs.iter().enumerate().filter(|(i, _)| todo[*i]) {
        let mut deps = Vec::new();
        for (stage, kind) in r.shared_stages() {
            if let Some(job) = job_of_stage[stage] {
                if lacks(r, kind) {
                    deps.push(job);
                }
            }
        }
        jobs.push(Job {
            target: Target::Run(i),
            label: format!("{} s{}", plan.arms[r.arm].name, r.seed),
            deps,
            state: State::Waiting,
        });
    }
    jobs
}

fn log_path(plan: &Plan, target: Target) -> PathBuf {
    match target {
        Target::Stage(s) => plan.stages[s].dir().join("log.txt"),
        Target::Run(r) => plan.runs[r].dir().join("log.txt"),
    }
}

/// Prepares the job's folder (links the shared stages it takes) and starts its first command.
fn start(
    plan: &Plan,
    exe: &Path,
    target: Target,
    cpus: Option<&[usize]>,
) -> Result<(Child, VecDeque<Vec<String>>)> {
    let mut commands: VecDeque<Vec<String>> = match target {
        Target::Stage(s) => {
            let stage = &plan.stages[s];
            let dir = stage.dir();
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            // The key names what the folder holds; a folder of another key is never reused.
            let key_file = dir.join("stage_key.toml");
            match std::fs::read_to_string(&key_file) {
                Ok(k) if k != stage.key => bail!(
                    "{} holds a stage of another config than this sweep's ({}); remove the folder",
                    dir.display(),
                    key_file.display()
                ),
                Ok(_) => {}
                Err(_) => std::fs::write(&key_file, &stage.key)
                    .with_context(|| format!("writing {}", key_file.display()))?,
            }
            if let Some(sft) = stage.sft {
                link_stage(&plan.stages[sft].dir(), &dir, &stage.config, StageKind::Sft)?;
            }
            plan.stage_commands(stage).into()
        }
        Target::Run(r) => {
            let run = &plan.runs[r];
            let dir = run.dir();
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for (stage, kind) in run.shared_stages() {
                link_stage(&plan.stages[stage].dir(), &dir, &run.config, kind)?;
            }
            VecDeque::from([plan.run_args(run)])
        }
    };
    let first = commands.pop_front().expect("every job has a command");
    Ok((spawn(exe, &first, &log_path(plan, target), cpus)?, commands))
}

/// A job's outcome line (or why it failed); a run's wall time goes into its `sweep.json`.
fn finish(plan: &Plan, target: Target, status: std::process::ExitStatus, wall: Duration) -> Result<String> {
    let log = log_path(plan, target);
    // A failed command: its exit status and the last line of its log.
    let exited_ok = || -> Result<()> {
        if status.success() {
            return Ok(());
        }
        let last_line = std::fs::read_to_string(&log)
            .ok()
            .and_then(|t| t.lines().rev().find(|l| !l.trim().is_empty()).map(str::to_string))
            .unwrap_or_default();
        bail!("{status} after {}; log {}: {last_line}", duration(wall), log.display())
    };
    match target {
        Target::Stage(s) => {
            let stage = &plan.stages[s];
            exited_ok()?;
            ensure!(
                stage.done(),
                "exited 0 but left no output in {} (log {})",
                stage.dir().display(),
                log.display()
            );
            Ok(format!("done in {} -> {}", duration(wall), stage.dir().display()))
        }
        Target::Run(r) => {
            let run = &plan.runs[r];
            let dir = run.dir();
            let record = dir.join("sweep.json");
            let previous = read_wall(&dir).unwrap_or(0.0);
            let total = previous + wall.as_secs_f64();
            let meta = serde_json::json!({ "wall_s": total, "exit": status.code() });
            std::fs::write(&record, serde_json::to_string_pretty(&meta)?)
                .with_context(|| format!("writing {}", record.display()))?;
            exited_ok()?;
            ensure!(run.finished(), "exited 0 without eval_after.json (log {})", log.display());
            let rec = curves::read_run(&dir)?;
            let rate = |h: Option<Held>| {
                h.map_or("-".into(), |h| {
                    format!(
                        "{:.1}% ({}/{})",
                        100.0 * h.successes as f64 / h.episodes as f64,
                        h.successes,
                        h.episodes
                    )
                })
            };
            Ok(format!(
                "held-out {} -> {} | {}",
                rate(rec.before),
                rate(rec.after),
                duration(Duration::from_secs_f64(total))
            ))
        }
    }
}

/// The seconds the sweep waited on a run (its attempts that ended while the sweep watched).
pub(super) fn read_wall(dir: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(dir.join("sweep.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["wall_s"].as_f64()
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::sweep_file;
    use super::*;

    /// Stands in for `vla-rl`: does what each subcommand leaves in its run folder, fails for arms
    /// named `bad*`, and logs its calls to `<run>/calls`.
    const FAKE_VLA_RL: &str = r#"#!/bin/sh
runs=runs; name=
for a in "$@"; do
  case "$a" in
    runs_dir=*) runs=$(printf %s "${a#runs_dir=}" | tr -d '"');;
    run_name=*) name=$(printf %s "${a#run_name=}" | tr -d '"');;
  esac
done
d="$runs/$name"
case "$1" in rprm) echo "$1 $2";; *) echo "$1";; esac >> "$d/calls"
case "$1" in
  sft) mkdir -p "$d/demos" "$d/sft" && echo '{}' > "$d/demos/index.json" && echo '{}' > "$d/sft/config.json";;
  rprm)
    test -f "$d/sft/config.json" || { echo "no sft in $d" >&2; exit 5; }
    case "$2" in
      collect) mkdir -p "$d/rprm/rollouts" && echo '{}' > "$d/rprm/rollouts/index.json";;
      train) mkdir -p "$d/rprm/model" && echo '{}' > "$d/rprm/model/rprm.json";;
    esac;;
  train)
    case "$name" in */bad*) echo "boom: the run broke" >&2; exit 3;; esac
    test -f "$d/sft/config.json" -a -f "$d/rprm/model/rprm.json" || { echo "stages not linked" >&2; exit 4; }
    printf '{"iteration":1,"env_steps":74,"episodes":4,"success_rate":0.5}\n' > "$d/metrics.jsonl"
    echo '{"tasks":{},"overall":{"episodes":10,"successes":2,"rate":0.2,"low":0,"high":1}}' > "$d/eval_before.json"
    echo '{"tasks":{},"overall":{"episodes":10,"successes":6,"rate":0.6,"low":0,"high":1}}' > "$d/eval_after.json";;
esac
"#;

    #[test]
    fn a_failed_run_does_not_stop_the_others_and_a_rerun_skips_finished_runs() {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        let dir = tempfile::tempdir().unwrap();
        let exe = dir.path().join("fake-vla-rl");
        std::fs::write(&exe, FAKE_VLA_RL).unwrap();
        std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
        let file = sweep_file(
            dir.path(),
            r#"
name = "fake"
seeds = [0]
set = [RUNS_DIR, "reward.kind=rprm_potential"]
[[arms]]
name = "uniform"
set = ["curriculum.rule=uniform"]
[[arms]]
name = "bad"
[[arms]]
name = "target50"
"#,
        );
        let plan = Plan::load(&file, &[]).unwrap();
        assert_eq!(plan.stages.len(), 2);
        assert!(
            plan.describe("vla-rl").contains("uniform s0 ->") && plan.describe("vla-rl").contains(": to run")
        );
        let opts = RunOptions { parallel: 2, report: ReportOptions::default() };
        let e = format!("{:#}", run(&plan, &exe, &opts).unwrap_err());
        assert!(
            e.contains("1 of the sweep's jobs failed") && e.contains("bad s0") && e.contains("boom"),
            "{e}"
        );
        let calls = |d: PathBuf| std::fs::read_to_string(d.join("calls")).unwrap_or_default();
        let (sft, rprm) = (plan.stages[0].dir(), plan.stages[1].dir());
        assert_eq!(calls(sft.clone()), "sft\n");
        assert_eq!(calls(rprm.clone()), "rprm collect\nrprm train\n");
        let uniform = plan.dir.join("uniform-s0");
        assert!(
            uniform.join("eval_after.json").is_file()
                && plan.dir.join("target50-s0/eval_after.json").is_file()
        );
        let inode = |p: PathBuf| std::fs::metadata(p).unwrap().ino();
        assert_eq!(inode(uniform.join("sft/config.json")), inode(sft.join("sft/config.json")), "hard-linked");
        assert_eq!(inode(uniform.join("rprm/model/rprm.json")), inode(rprm.join("rprm/model/rprm.json")));
        assert!(std::fs::read_to_string(uniform.join("log.txt")).unwrap().contains("=== "));
        assert!(read_wall(&uniform).is_some());
        let csv = std::fs::read_to_string(plan.dir.join("summary.csv")).unwrap();
        assert!(csv.contains("\nbad,1,0,") && csv.contains("\nuniform,1,1,0.2000,"), "{csv}");

        // The rerun retries only the failed run; finished runs and done stages are not touched.
        let plan = Plan::load(&file, &[]).unwrap();
        assert!(
            plan.describe("vla-rl").contains("uniform s0 ->")
                && plan.describe("vla-rl").contains("finished (skipped)")
        );
        assert!(run(&plan, &exe, &RunOptions { parallel: 1, ..opts }).is_err());
        assert_eq!(calls(uniform), "train\n");
        assert_eq!(calls(sft), "sft\n");
        assert_eq!(calls(rprm), "rprm collect\nrprm train\n");
        assert_eq!(calls(plan.dir.join("bad-s0")), "train\ntrain\n");
    }
}
