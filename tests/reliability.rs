//! Faults a real user meets, through the real program on a tiny budget: two jobs on one run
//! folder, `kill -9` at the stage boundaries, an env worker killed during evaluation. Each
//! must end in the results of an uninterrupted run (or say what was lost), never in a run
//! folder that later runs trust but cannot use.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

mod common;

use common::{command, has_entry, kill_when, read, spawn, text, tiny_args_with, vla_rl, with};

/// The tiny run with 4 envs in 2 workers (an overlapped rollout).
fn tiny_args(runs: &Path, run_name: &str) -> Vec<String> {
    tiny_args_with(runs, run_name, 4, 2)
}

/// The uninterrupted tiny run the fault tests compare with, run once for all of them.
fn whole() -> &'static Path {
    static WHOLE: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    WHOLE
        .get_or_init(|| {
            let runs = tempfile::tempdir().unwrap();
            let out = vla_rl(&tiny_args(runs.path(), "whole"));
            assert!(out.status.success(), "{}", text(&out));
            runs
        })
        .path()
}

/// The held-out table of an evaluation JSON: per task and overall (episodes, successes).
fn table(json: &str) -> serde_json::Value {
    let v: serde_json::Value = serde_json::from_str(json).unwrap();
    serde_json::json!({ "tasks": v["tasks"], "overall": v["overall"] })
}

#[test]
fn a_second_job_on_a_busy_run_folder_is_refused_and_the_first_finishes_clean() {
    let runs = tempfile::tempdir().unwrap();
    let args = tiny_args(runs.path(), "shared");
    let first = spawn(&args);
    let lock = runs.path().join("shared/.lock");
    let deadline = Instant::now() + Duration::from_secs(120);
    while !std::fs::read_to_string(&lock).is_ok_and(|s| s.starts_with("pid")) {
        assert!(Instant::now() < deadline, "the first job never took the lock");
        std::thread::sleep(Duration::from_millis(5));
    }
    let second = vla_rl(&with(args.clone(), &["--resume"]));
    assert!(!second.status.success(), "the second job ran:\n{}", text(&second));
    let msg = text(&second);
    assert!(msg.contains("in use by another job") && msg.contains(&format!("pid {}", first.id())), "{msg}");
    let out = first.wait_with_output().unwrap();
    assert!(out.status.success());
    let iterations: Vec<u64> = read(runs.path().join("shared/metrics.jsonl"))
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["iteration"].as_u64().unwrap())
        .collect();
    assert_eq!(iterations, [1, 2, 3]);
    // The lock dies with its holder: a later job (here: the resumed, finished run) proceeds.
    let again = vla_rl(&with(args, &["--resume"]));
    assert!(again.status.success(), "{}", text(&again));
}

/// Killed while recording demos, while writing the SFT policy, after the first evaluation and
/// after the first checkpoint, rerun each time: the job ends with the uninterrupted run's
/// numbers and TensorBoard scalars. A checkpoint write cut short leaves the temporary folder a kill would leave; it is
/// removed and ignored.
#[test]
fn kill_9_at_every_stage_boundary_then_rerun_gives_the_uninterrupted_run() {
    let runs = tempfile::tempdir().unwrap();
    let (whole_dir, dir) = (whole().join("whole"), runs.path().join("killed"));
    let args = with(tiny_args(runs.path(), "killed"), &["--resume"]);

    kill_when(spawn(&args), "demos recording", || has_entry(&dir, ".tmp-demos"));
    assert!(!dir.join("demos").exists(), "a half-recorded demos folder is in place");
    kill_when(spawn(&args), "the SFT save", || has_entry(&dir, ".tmp-sft"));
    assert!(!dir.join("sft").exists(), "a half-written SFT policy is in place");
    kill_when(spawn(&args), "the first evaluation", || dir.join("eval_before.json").is_file());
    kill_when(spawn(&args), "the first checkpoint", || {
        dir.join("checkpoints/iter-000001/state.json").is_file()
    });
    // What a kill in the middle of writing checkpoint 2 leaves behind.
    let torn = dir.join("checkpoints/.tmp-iter-000002-4242424");
    std::fs::create_dir_all(&torn).unwrap();
    std::fs::write(torn.join("policy.safetensors"), b"cut short").unwrap();

    let done = vla_rl(&args);
    assert!(done.status.success(), "{}", text(&done));
    assert!(text(&done).contains("resuming from"), "{}", text(&done));
    assert!(!torn.exists(), "the torn checkpoint was not cleaned up");
    let whole_metrics = read(whole_dir.join("metrics.jsonl"));
    assert_eq!(whole_metrics.lines().count(), 3, "{whole_metrics}");
    assert_eq!(read(dir.join("metrics.jsonl")), whole_metrics);
    // keep_checkpoints = 2: the oldest of the three is gone, in both runs.
    for run in [&whole_dir, &dir] {
        let mut kept: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        kept.sort();
        assert_eq!(kept, ["iter-000002", "iter-000003"], "{}", run.display());
    }
    for f in ["eval_before.json", "eval_after.json"] {
        assert_eq!(table(&read(dir.join(f))), table(&read(whole_dir.join(f))), "{f}");
    }
    // TensorBoard, over the five processes' event files, as the uninterrupted run's.
    for tag in [
        "sft/loss",
        "eval_before/success_rate",
        "rollout/success_rate",
        "loss/value",
        "eval_after/success_rate",
    ] {
        assert_eq!(
            tensorboard_scalars(&dir.join("tb"), tag),
            tensorboard_scalars(&whole_dir.join("tb"), tag),
            "{tag}"
        );
    }
    // A refused job leaves the folder's record as it was: a bad task is refused before anything
    // is written, and so is a run without --resume over the checkpoints.
    let record = read(dir.join("config.toml"));
    let bogus = vla_rl(&with(args.clone(), &["--tasks", "tabletop_goal/bogus_task"]));
    assert!(!bogus.status.success() && text(&bogus).contains("bogus_task"), "{}", text(&bogus));
    let fresh = vla_rl(&tiny_args(runs.path(), "killed"));
    assert!(!fresh.status.success() && text(&fresh).contains("--resume"), "{}", text(&fresh));
    assert_eq!(read(dir.join("config.toml")), record);
}

/// The newest checkpoint damaged on disk: `--resume` says so and continues from the one before,
/// ending with the uninterrupted run's numbers.
#[test]
fn a_damaged_newest_checkpoint_falls_back_to_the_previous_one() {
    let runs = tempfile::tempdir().unwrap();
    let dir = runs.path().join("damaged");
    let args = with(tiny_args(runs.path(), "damaged"), &["--resume"]);
    kill_when(spawn(&args), "the second checkpoint", || {
        dir.join("checkpoints/iter-000002/state.json").is_file()
    });
    std::fs::write(dir.join("checkpoints/iter-000002/policy.safetensors"), b"disk error").unwrap();
    let out = vla_rl(&args);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("falling back to") && text(&out).contains("iter-000001"), "{}", text(&out));
    assert_eq!(read(dir.join("metrics.jsonl")), read(whole().join("whole/metrics.jsonl")));
}

/// The pids of the env workers a running `vla-rl` started (its child processes).
fn workers_of(pid: u32) -> Vec<i32> {
    let children = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
    children.split_whitespace().filter_map(|p| p.parse().ok()).collect()
}

/// An env worker killed in the middle of `vla-rl eval` (greedy): the episodes it cut are run
/// again, and the table equals the uninterrupted evaluation's.
#[test]
fn an_env_worker_killed_during_evaluation_does_not_change_the_table() {
    // A copy of the uninterrupted run (evaluating writes into the run folder).
    let runs = tempfile::tempdir().unwrap();
    let status = std::process::Command::new("cp")
        .arg("-a")
        .arg(whole().join("whole"))
        .arg(runs.path())
        .status()
        .unwrap();
    assert!(status.success());
    let eval_args = with(tiny_args(runs.path(), "whole"), &["eval", "--set", "eval.episodes_per_task=40"]);
    let clean = vla_rl(&eval_args);
    assert!(clean.status.success(), "{}", text(&clean));
    let written = runs.path().join("whole/eval-iter-000003-t0.json");
    let reference = read(written.clone());

    let mut child = command(&eval_args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    // "evaluating ..." is printed once the env workers are up, as the episodes start.
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut seen = String::new();
    while !seen.contains("evaluating") {
        let mut line = String::new();
        assert!(
            std::io::BufRead::read_line(&mut stdout, &mut line).unwrap() > 0,
            "no evaluation started: {seen}"
        );
        seen += &line;
    }
    std::thread::sleep(Duration::from_millis(1500));
    let workers = workers_of(child.id());
    assert!(workers.len() >= 2, "env workers {workers:?}");
    unsafe { libc::kill(workers[0], libc::SIGKILL) };
    let out = child.wait_with_output().unwrap();
    let rest = std::io::read_to_string(stdout).unwrap_or_default();
    let msg = format!("{seen}{rest}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{msg}");
    let faulted: serde_json::Value = serde_json::from_str(&read(written)).unwrap();
    assert!(faulted["rerun"].as_u64().unwrap() > 0, "the kill cut no episode (too late?):\n{msg}");
    assert_eq!(faulted["lost"], 0);
    assert_eq!(table(&faulted.to_string()), table(&reference));
}

/// The files of `dir`, by name, with their bytes.
fn files(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap())
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect()
}

/// `vla-rl sft` killed after its first SFT checkpoint: a rerun with other SFT settings is
/// refused, naming the setting; the rerun with the same ones continues from the checkpoint and
/// writes the uninterrupted SFT's policy, byte for byte, and its TensorBoard steps once each,
/// and drops the checkpoint.
#[test]
fn sft_killed_midway_resumes_from_its_checkpoint_to_the_same_policy() {
    let runs = tempfile::tempdir().unwrap();
    let sft = |name: &str, extra: &[&str]| {
        let args = with(
            tiny_args(runs.path(), name),
            &["sft", "--set", "sft.steps=12", "--set", "sft.checkpoint_every=4"],
        );
        with(args, extra)
    };
    let whole = vla_rl(&sft("whole", &[]));
    assert!(whole.status.success(), "{}", text(&whole));
    let demos = format!("demos.dir={:?}", runs.path().join("whole/demos").to_str().unwrap());
    let killed = sft("killed", &["--set", &demos]);
    let dir = runs.path().join("killed");
    // Killed after its first checkpoint and after logging steps past it (0-5), which the
    // resumed process logs again.
    let logged = |dir: &Path| -> usize {
        let files = std::fs::read_dir(dir.join("tb")).into_iter().flatten().filter_map(|e| e.ok());
        let bytes: Vec<u8> = files.flat_map(|f| std::fs::read(f.path()).unwrap_or_default()).collect();
        bytes.windows(8).filter(|w| w == b"sft/loss").count()
    };
    kill_when(spawn(&killed), "the first SFT checkpoint and 6 logged steps", || {
        dir.join("sft-checkpoint/state.json").is_file() && logged(&dir) >= 6
    });
    assert!(!dir.join("sft").exists());

    let other = vla_rl(&with(killed.clone(), &["--set", "sft.lr=1e-3"]));
    assert!(!other.status.success(), "{}", text(&other));
    assert!(text(&other).contains("sft.lr = 0.0003 (this run: 0.001)"), "{}", text(&other));

    let resumed = vla_rl(&killed);
    assert!(resumed.status.success(), "{}", text(&resumed));
    assert!(text(&resumed).contains("resuming SFT from step"), "{}", text(&resumed));
    assert_eq!(files(&dir.join("sft")), files(&runs.path().join("whole/sft")));
    assert!(!dir.join("sft-checkpoint").exists(), "the SFT checkpoint outlived the SFT policy");
    // TensorBoard (its own reader, purging nothing itself) shows each step once, as the
    // uninterrupted run's: the steps the killed process logged after its checkpoint are gone.
    assert!(std::fs::read_dir(dir.join("tb")).unwrap().count() >= 2, "one event file per process");
    assert_eq!(
        tensorboard_scalars(&dir.join("tb"), "sft/loss"),
        tensorboard_scalars(&runs.path().join("whole/tb"), "sft/loss")
    );
}

/// (step, value) of `tag` in the event files of `logdir`, as TensorBoard's EventAccumulator
/// reads them (its own purging off).
fn tensorboard_scalars(logdir: &Path, tag: &str) -> String {
    let script = "import sys\n\
from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer\n\
m = EventMultiplexer(purge_orphaned_data=False)\n\
m.AddRunsFromDirectory(sys.argv[1]); m.Reload()\n\
print([(e.step, e.value) for r in m.Runs() for e in m.Scalars(r, sys.argv[2])])";
    let out = std::process::Command::new(common::python())
        .args(["-c", script])
        .arg(logdir)
        .arg(tag)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let scalars = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(scalars.len() > 10, "no {tag} in {}: {scalars}", logdir.display());
    scalars
}
