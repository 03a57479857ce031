//! Fault paths of the engine against fake workers: small Python scripts that speak the protocol
//! and misbehave on purpose (no MuJoCo, so each test takes a second or two). The real workers'
//! faults (SIGKILL, SIGSTOP, hangs) are tested in the workspace's tests/engine.rs.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rollout::{ResetSpec, VecEnv, VecEnvConfig};

/// The fake worker; `MODE` picks its misbehaviour.
const FAKE_WORKER: &str = r#"
import json, os, struct, sys, time

MODE = "{mode}"
MARKER = "{marker}"
inp, out = sys.stdin.buffer, sys.stdout.buffer

def read():
    head = inp.read(4)
    if len(head) < 4:
        sys.exit(0)
    return json.loads(inp.read(struct.unpack("<I", head)[0]))

def write(message):
    body = json.dumps(message).encode()
    out.write(struct.pack("<I", len(body)) + body)
    out.flush()

def info(slot):
    return {"slot": slot, "instruction": "fake", "max_steps": 100}

steps = 0
while True:
    request = read()
    if request == "Close":
        write("Closed")
        sys.exit(0)
    if request == "Hang":
        time.sleep(1e6)
    (kind, body), = request.items()
    if kind == "Probe":
        if MODE == "silent_probe":
            time.sleep(1e6)
        write({"Probed": {"proprio_dim": 8}})
    elif kind == "Init":
        if MODE == "crash_then_fail_restarts" and os.path.exists(MARKER):
            write({"Failed": {"message": "no more envs today"}})
            continue
        open(MARKER, "w").close()
        write({"Ready": {"infos": [info(s) for s in body["slots"]]}})
    elif kind == "Reset":
        write({"Reset": {"infos": [info(s) for s, _ in body["resets"]]}})
        if MODE == "deaf_after_reset":
            time.sleep(1e6)  # reads nothing more: the engine's pipe fills up
    elif kind == "Step":
        if MODE == "crash_then_fail_restarts":
            os._exit(3)
        steps += 1
        slots = [a[0] for a in body["actions"]]
        if MODE == "drops_an_env":
            slots = slots[1:]
        replies = [
            {"slot": s, "reward": 0.5, "terminated": False, "truncated": False, "success": False,
             "episode_step": steps, "reset": False, "error": None}
            for s in slots]
        if MODE == "next_episode_fails":
            # The episode raised, and so did the reset that should have started the next one.
            replies[0].update(truncated=True, error="resetting env 0: IndexError: no init state 99\nTraceback")
        write({"Step": {"steps": replies}})
"#;

/// A fake worker script in `dir` behaving as `mode`, run by the project's Python.
fn fake_worker(dir: &Path, mode: &str) -> PathBuf {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(python.exists(), "{}: run scripts/setup.sh", python.display());
    let script = dir.join(format!("{mode}.py"));
    let text =
        FAKE_WORKER.replace("{mode}", mode).replace("{marker}", &dir.join("started").to_string_lossy());
    std::fs::write(&script, format!("#!{}\n{text}", python.display())).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    script
}

fn config(dir: &Path, mode: &str, envs: usize, workers: usize) -> VecEnvConfig {
    let mut config = VecEnvConfig::new(vec!["fake/task".into(); envs], 8, workers);
    config.worker_exe = Some(fake_worker(dir, mode));
    config.step_timeout = Duration::from_secs(1);
    // Far above every bound the tests check: a wait that uses it instead fails them.
    config.start_timeout = Duration::from_secs(60);
    config
}

fn specs(n: usize) -> Vec<ResetSpec> {
    (0..n).map(|i| ResetSpec { task: "fake/task".into(), init_state: Some(i as u32), seed: 0 }).collect()
}

#[test]
fn a_probe_that_never_answers_fails_within_the_start_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = config(dir.path(), "silent_probe", 1, 1);
    config.start_timeout = Duration::from_secs(1);
    let started = Instant::now();
    let err = VecEnv::new(config).err().expect("a silent probe fails the start").to_string();
    // The probe worker is killed, not waited for (it would sleep for days).
    assert!(started.elapsed() < Duration::from_secs(10), "took {:?}", started.elapsed());
    assert!(err.contains("probe worker did not answer in time"), "{err}");
}

#[test]
fn a_step_reply_missing_an_env_is_a_fault_not_a_default_result() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = VecEnv::new(config(dir.path(), "drops_an_env", 2, 1)).unwrap();
    env.reset(&specs(2)).unwrap();
    let out = env.step(&[[0.0; 7]; 2], &specs(2)).unwrap();
    for s in &out {
        let reason = s.fault.as_deref().expect("both envs of the worker end as faults");
        assert!(reason.contains("broke the protocol (answered for 1 envs, 2 were stepped)"), "{reason}");
        assert!(s.truncated && s.reset, "{s:?}");
    }
    assert_eq!(env.restarts(), 1);
    assert_eq!(env.stats().lost_episodes, 2);
    let restart = &env.recent_restarts()[0];
    assert_eq!((restart.worker, restart.envs.clone()), (0, 0..2));
    assert!(
        restart.to_string().starts_with("worker 0 (envs 0..2) restarted (broke the protocol"),
        "{restart}"
    );
}

#[test]
fn an_env_whose_next_episode_cannot_start_restarts_its_worker() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = VecEnv::new(config(dir.path(), "next_episode_fails", 2, 1)).unwrap();
    env.reset(&specs(2)).unwrap();
    let out = env.step(&[[0.0; 7]; 2], &specs(2)).unwrap();
    // Not a lone error on env 0 with no reset (which would leave it stepping a finished
    // episode): its worker is replaced and both episodes end as faults.
    for s in &out {
        let reason = s.fault.as_deref().expect("both envs of the worker end as faults");
        assert!(
            reason.contains("could not start env 0's next episode (resetting env 0: IndexError"),
            "{reason}"
        );
        assert!(!reason.contains("Traceback"), "one line: {reason}");
        assert!(s.truncated && s.reset, "{s:?}");
    }
    assert_eq!((env.restarts(), env.stats().lost_episodes), (1, 2));
}

#[test]
fn a_worker_that_stops_reading_cannot_block_a_step_larger_than_its_pipe() {
    let dir = tempfile::tempdir().unwrap();
    // 2000 envs: a step request of ~150 kB, more than a pipe holds (64 kB).
    let n = 2000;
    let mut env = VecEnv::new(config(dir.path(), "deaf_after_reset", n, 1)).unwrap();
    env.reset(&specs(n)).unwrap();
    let started = Instant::now();
    let out = env.step(&vec![[0.0; 7]; n], &specs(n)).unwrap();
    assert!(started.elapsed() < Duration::from_secs(15), "took {:?}", started.elapsed());
    let reason = out[0].fault.as_deref().expect("the deaf worker's envs end as faults");
    assert!(reason.contains("did not read its request in time (hung)"), "{reason}");
    assert!(out.iter().all(|s| s.fault.is_some() && s.truncated));
    assert_eq!(env.restarts(), 1);
}

#[test]
fn a_reset_of_a_hung_worker_waits_the_step_timeout_not_the_start_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = VecEnv::new(config(dir.path(), "deaf_after_reset", 2, 2)).unwrap();
    env.reset(&specs(2)).unwrap();
    // Both workers went deaf after that reset: this one waits for both at once, 1 s, then
    // restarts them (a new worker answers its first reset).
    let started = Instant::now();
    env.reset(&specs(2)).unwrap();
    assert!(started.elapsed() < Duration::from_secs(15), "took {:?}", started.elapsed());
    assert_eq!(env.restarts(), 2);
    for (w, restart) in env.recent_restarts().iter().enumerate() {
        assert_eq!(restart.worker, w);
        assert!(restart.reason.contains("did not answer in time (hung)"), "{restart}");
    }
}

#[test]
fn restart_attempts_are_bounded_counted_and_end_in_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = config(dir.path(), "crash_then_fail_restarts", 1, 1);
    config.max_restarts = 2;
    let mut env = VecEnv::new(config).unwrap();
    env.reset(&specs(1)).unwrap();
    let err = env.step(&[[0.0; 7]], &specs(1)).unwrap_err();
    let err = format!("{err:#}");
    assert!(err.contains("worker 0 (envs 0..1) exited (exit status: 3)"), "{err}");
    assert!(
        err.contains("could not be restarted (2 attempts)") && err.contains("no more envs today"),
        "{err}"
    );
    assert_eq!((env.stats().failed_restarts, env.restarts()), (2, 0));
}
