//! `vla-rl sweep` through the real program on a tiny budget: two dense-reward arms share one
//! SFT and one RPRM stage; a sweep killed with SIGKILL after its first run takes its runs down
//! with it, and the rerun skips the finished run and finishes the other; the report pools what
//! finished, and `vla-rl curves` counts the same env steps to a threshold for those runs; a typo
//! fails before anything runs.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::text;

const EXE: &str = env!("CARGO_BIN_EXE_vla-rl");

fn sweep_file(dir: &Path, grid_values: &str) -> PathBuf {
    let runs = dir.join("runs");
    let text = format!(
        r#"name = "tiny"
seeds = [0]
set = [
  'runs_dir="{}"',
  'tasks="tabletop_goal/lift_blue_can"',
  "env.num_envs=2", "env.workers=1", "env.image_size=64",
  "demos.episodes_per_task=2", "sft.steps=4", "sft.batch_size=4",
  "env.max_episode_steps=12",
  "ppo.iterations=2", "ppo.group_size=2", "ppo.rollout_steps=12", "ppo.minibatch_size=8",
  "ppo.critic_warmup_iterations=1", "eval.episodes_per_task=2",
  'reward.kind="rprm_potential"', "rprm.train.steps=10", "rprm.train.rollout_episodes=4",
  "rprm.train.val_every=2",
]
[grid]
"curriculum.rule" = [{grid_values}]
"#,
        runs.display()
    );
    let path = dir.join("tiny.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn vla_rl(args: &[&str]) -> Output {
    Command::new(EXE).args(args).env("MUJOCO_GL", "egl").output().expect("running vla-rl")
}

fn read(path: PathBuf) -> String {
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// Processes whose command line mentions `needle` (zombies have none).
fn processes_with(needle: &str) -> Vec<u32> {
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|c| String::from_utf8_lossy(&c).contains(needle))
        })
        .collect()
}

#[test]
fn a_killed_sweep_reruns_only_what_is_unfinished_and_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let file = sweep_file(tmp.path(), r#"'"uniform"', '"failure_weighted"'"#);
    let file_arg = file.to_str().unwrap();
    let sweep = tmp.path().join("runs/sweeps/tiny");
    let (first, second) = (sweep.join("uniform-s0"), sweep.join("failure_weighted-s0"));

    let dry = vla_rl(&["sweep", "run", file_arg, "--dry-run"]);
    assert!(dry.status.success(), "{}", text(&dry));
    let plan = text(&dry);
    assert!(plan.contains("2 arms x 1 seeds = 2 runs") && plan.contains("SFT s0 (2 runs)"), "{plan}");
    assert!(plan.contains("RPRM s0 (2 runs)") && plan.contains("rprm collect"), "{plan}");
    assert!(!sweep.exists(), "a dry run writes nothing");

    let mut child = Command::new(EXE)
        .args(["sweep", "run", file_arg])
        .env("MUJOCO_GL", "egl")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    while !first.join("eval_after.json").is_file() {
        assert!(child.try_wait().unwrap().is_none(), "the sweep ended before its first run finished");
        assert!(Instant::now() < deadline, "no finished run after 300 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
    child.wait().unwrap();
    assert!(!second.join("eval_after.json").exists(), "killed too late to test anything");
    // The second run (if it had started) dies with the sweep: nothing races the rerun.
    let deadline = Instant::now() + Duration::from_secs(10);
    while !processes_with("sweeps/tiny/failure_weighted-s0").is_empty() {
        assert!(Instant::now() < deadline, "a run outlived its sweep by 10 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    let first_metrics = read(first.join("metrics.jsonl"));

    let rerun = vla_rl(&["sweep", "run", file_arg]);
    let out = text(&rerun);
    assert!(rerun.status.success(), "rerun failed:\n{out}");
    assert!(out.contains("(1 finished already, skipped), 0 shared stages to run"), "{out}");
    assert!(out.contains("[2/2] failure_weighted s0: held-out"), "{out}");
    assert!(!out.contains("uniform s0: held-out"), "the finished run ran again:\n{out}");
    assert_eq!(read(first.join("metrics.jsonl")), first_metrics);
    assert_eq!(read(first.join("log.txt")).matches("\n=== ").count(), 1);
    assert_eq!(read(second.join("metrics.jsonl")).lines().count(), 2);

    // One SFT and one RPRM for both arms, each trained once, linked into both runs.
    let shared: Vec<String> = std::fs::read_dir(&sweep)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("shared-"))
        .collect();
    assert_eq!(shared.len(), 2, "{shared:?}");
    for run in [&first, &second] {
        let log = read(run.join("log.txt"));
        assert!(log.contains("sft (cached)") && log.contains("rprm/model (cached)"), "{log}");
    }
    let rprm = shared.iter().find(|n| n.contains("-rprm-")).unwrap();
    assert_eq!(read(sweep.join(rprm).join("log.txt")).matches("rprm train").count(), 1);

    let csv = read(sweep.join("summary.csv"));
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert!(rows[1].starts_with("uniform,1,1,") && rows[2].starts_with("failure_weighted,1,1,"), "{csv}");
    assert!(sweep.join("summary.md").is_file() && sweep.join("success.png").is_file());

    // On demand, with every iteration a window and a threshold every run reaches at once: the
    // first iteration's env steps (its 2 envs' first episodes, as its metrics.jsonl says).
    let report = vla_rl(&["sweep", "report", file_arg, "--threshold", "0", "--window", "1"]);
    assert!(report.status.success(), "{}", text(&report));
    let csv = read(sweep.join("summary.csv"));
    let mut steps = Vec::new();
    for (row, run) in csv.lines().skip(1).zip([&first, &second]) {
        let metrics = read(run.join("metrics.jsonl"));
        let first_iteration: serde_json::Value =
            serde_json::from_str(metrics.lines().next().unwrap()).unwrap();
        let s = first_iteration["env_steps"].as_u64().unwrap();
        assert!((2..=2 * 12).contains(&s), "{s} env steps in the first iteration");
        assert!(row.contains(&format!(",0,{s},")), "{csv}");
        steps.push(s);
    }
    assert!(text(&report).contains("| env steps to 0% |"), "{}", text(&report));

    // `vla-rl curves` counts the same env steps for the same runs, alone or as one pooled arm
    // (its first window ends where the later of the two first iterations does).
    let (a, b) = (format!("both={}", first.display()), format!("both={}", second.display()));
    let png = tmp.path().join("curves.png");
    let curves = vla_rl(&[
        "curves",
        "--threshold",
        "0",
        "--window",
        "1",
        "--run",
        &a,
        "--run",
        &b,
        "--out",
        png.to_str().unwrap(),
    ]);
    let table = text(&curves);
    assert!(curves.status.success(), "{table}");
    assert!(table.contains(&format!("| both | {} | {} |", first.display(), steps[0])), "{table}");
    assert!(table.contains(&format!("| both | {} | {} |", second.display(), steps[1])), "{table}");
    let pooled = steps.iter().max().unwrap();
    assert!(table.contains(&format!("| **both** | 2 runs pooled | {pooled} |")), "{table}");
    assert!(png.is_file());
    let bad = vla_rl(&["curves", "--threshold", "30", "--run", &a, "--out", png.to_str().unwrap()]);
    assert!(!bad.status.success() && text(&bad).contains("--threshold 30: expected a success rate in 0-1"));
}

#[test]
fn a_typo_in_an_arm_fails_before_anything_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let file = sweep_file(tmp.path(), r#"'"uniform"', '"failure_weigthed"'"#);
    let out = vla_rl(&["sweep", "run", file.to_str().unwrap()]);
    assert!(!out.status.success());
    let msg = text(&out);
    assert!(msg.contains("arm \"failure_weigthed\"") && msg.contains("failure_weigthed"), "{msg}");
    assert!(msg.contains("tiny.toml"), "{msg}");
    assert!(!tmp.path().join("runs").exists(), "nothing may run or be written");
    let out = vla_rl(&["sweep", "run", file.to_str().unwrap(), "--config", "configs/default.toml"]);
    assert!(text(&out).contains("`base`"), "{}", text(&out));
}
