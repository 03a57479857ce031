//! Faults a real user meets, through the real program on a tiny budget: two jobs on one run
//! folder, `kill -9` at the stage boundaries, an env worker killed during evaluation. Each
//! must end in the results of an uninterrupted run (or say what was lost), never in a run
//! folder that later runs trust but cannot use.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_vla-rl");

/// One task, 4 envs in 2 workers, 3 PPO iterations with a checkpoint each, a few seconds a stage.
fn tiny_args(runs: &Path, run_name: &str) -> Vec<String> {
    let sets = [
        "tasks=\"tabletop_goal/lift_blue_can\"".to_string(),
        format!("runs_dir={:?}", runs.to_str().unwrap()),
        format!("run_name={run_name:?}"),
        "env.num_envs=4".into(),
        "env.workers=2".into(),
        "env.image_size=64".into(),
        "demos.episodes_per_task=2".into(),
        "sft.steps=4".into(),
        "sft.batch_size=4".into(),
        "ppo.iterations=3".into(),
        "ppo.group_size=2".into(),
        "ppo.rollout_steps=37".into(),
        "ppo.minibatch_size=8".into(),
        "ppo.critic_warmup_iterations=1".into(),
        "ppo.checkpoint_every=1".into(),
        "eval.episodes_per_task=4".into(),
    ];
    sets.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect()
}

fn command(args: &[String]) -> Command {
    let mut c = Command::new(EXE);
    c.args(args).env("MUJOCO_GL", "egl");
    c
}

fn vla_rl(args: &[String]) -> Output {
    command(args).output().expect("running vla-rl")
}

fn spawn(args: &[String]) -> Child {
    command(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("starting vla-rl")
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn read(path: PathBuf) -> String {
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

fn with(mut args: Vec<String>, extra: &[&str]) -> Vec<String> {
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

/// Waits until `ready()` (polling every millisecond), then kills `child` with SIGKILL.
fn kill_when(mut child: Child, what: &str, ready: impl Fn() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(300);
    while !ready() {
        assert!(child.try_wait().unwrap().is_none(), "the job ended before {what}");
        assert!(Instant::now() < deadline, "no {what} after 300 s");
        std::thread::sleep(Duration::from_millis(1));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
}

/// A name in `dir` starting with `prefix`.
fn has_entry(dir: &Path, prefix: &str) -> bool {
    std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().starts_with(prefix)))
        .unwrap_or(false)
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
/// numbers. A checkpoint write cut short leaves the temporary folder a kill would leave; it is
/// removed and ignored.
#[test]
fn kill_9_at_every_stage_boundary_then_rerun_gives_the_uninterrupted_run() {
    let runs = tempfile::tempdir().unwrap();
    let whole = vla_rl(&tiny_args(runs.path(), "whole"));
    assert!(whole.status.success(), "{}", text(&whole));
    let (whole_dir, dir) = (runs.path().join("whole"), runs.path().join("killed"));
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
    assert!(!torn.exists(), "the torn checkpoint was not cleaned up");
    assert_eq!(read(dir.join("metrics.jsonl")), read(whole_dir.join("metrics.jsonl")));
    for f in ["eval_before.json", "eval_after.json"] {
        assert_eq!(table(&read(dir.join(f))), table(&read(whole_dir.join(f))), "{f}");
    }
}

/// The newest checkpoint damaged on disk: `--resume` says so and continues from the one before,
/// ending with the uninterrupted run's numbers.
#[test]
fn a_damaged_newest_checkpoint_falls_back_to_the_previous_one() {
    let runs = tempfile::tempdir().unwrap();
    let whole = vla_rl(&tiny_args(runs.path(), "whole"));
    assert!(whole.status.success(), "{}", text(&whole));
    let dir = runs.path().join("damaged");
    let args = with(tiny_args(runs.path(), "damaged"), &["--resume"]);
    kill_when(spawn(&args), "the second checkpoint", || {
        dir.join("checkpoints/iter-000002/state.json").is_file()
    });
    std::fs::write(dir.join("checkpoints/iter-000002/policy.safetensors"), b"disk error").unwrap();
    let out = vla_rl(&args);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("falling back to") && text(&out).contains("iter-000001"), "{}", text(&out));
    assert_eq!(read(dir.join("metrics.jsonl")), read(runs.path().join("whole/metrics.jsonl")));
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
    let runs = tempfile::tempdir().unwrap();
    let mut args = tiny_args(runs.path(), "evaluated");
    args.extend(["--set".into(), "ppo.iterations=1".into()]);
    let trained = vla_rl(&args);
    assert!(trained.status.success(), "{}", text(&trained));
    let eval_args = with(args.clone(), &["eval", "--set", "eval.episodes_per_task=40"]);
    let clean = vla_rl(&eval_args);
    assert!(clean.status.success(), "{}", text(&clean));
    let written = runs.path().join("evaluated/eval-iter-000001-t0.json");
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
