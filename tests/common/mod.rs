//! What the main-job tests share: the tiny run's settings and running the real program.
#![allow(dead_code)] // each test file uses its own part

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

pub const EXE: &str = env!("CARGO_BIN_EXE_vla-rl");

/// A run of a few seconds per stage: one task, `envs` envs in `workers` worker processes (with 2
/// workers the rollout overlaps: one worker's envs step while the other's actions are
/// inferred), 3 PPO iterations with a checkpoint each. Episodes are capped at 12 steps
/// (`env.max_episode_steps`), so each env ends one episode in each 12-step rollout: these runs
/// test the machinery (stages, checkpoints, resume), not learning, and the cap halves their time.
pub fn tiny_args_with(runs: &Path, run_name: &str, envs: usize, workers: usize) -> Vec<String> {
    let sets = [
        "tasks=\"tabletop_goal/lift_blue_can\"".to_string(),
        format!("runs_dir={:?}", runs.to_str().unwrap()),
        format!("run_name={run_name:?}"),
        format!("env.num_envs={envs}"),
        format!("env.workers={workers}"),
        "env.image_size=64".into(),
        "demos.episodes_per_task=2".into(),
        "sft.steps=4".into(),
        "sft.batch_size=4".into(),
        "ppo.iterations=3".into(),
        "env.max_episode_steps=12".into(),
        // Group advantages (the default) with groups of 2; 12 steps cover a whole capped episode.
        "ppo.group_size=2".into(),
        "ppo.rollout_steps=12".into(),
        "ppo.minibatch_size=8".into(),
        "ppo.critic_warmup_iterations=1".into(),
        "ppo.checkpoint_every=1".into(),
        "ppo.keep_checkpoints=2".into(),
        "eval.episodes_per_task=2".into(),
    ];
    sets.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect()
}

/// `args` followed by `extra`.
pub fn with(mut args: Vec<String>, extra: &[&str]) -> Vec<String> {
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

pub fn command(args: &[String]) -> Command {
    let mut c = Command::new(EXE);
    c.args(args).env("MUJOCO_GL", "egl");
    c
}

/// The Python of `$VLA_RL_VENV`, else of the workspace's `.venv`.
pub fn python() -> PathBuf {
    std::env::var_os("VLA_RL_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv"))
        .join("bin/python")
}

pub fn vla_rl(args: &[String]) -> Output {
    command(args).output().expect("running vla-rl")
}

pub fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

pub fn read(path: PathBuf) -> String {
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

pub fn spawn(args: &[String]) -> Child {
    command(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().expect("starting vla-rl")
}

/// Waits until `ready()` (polling every millisecond), then kills `child` with SIGKILL.
pub fn kill_when(mut child: Child, what: &str, ready: impl Fn() -> bool) {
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
pub fn has_entry(dir: &Path, prefix: &str) -> bool {
    std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().starts_with(prefix)))
        .unwrap_or(false)
}
