//! The collectives on a real 2-rank Gloo group over loopback, started as users start it:
//! `torchrun --standalone --nproc-per-node 2 --no-python dist-check ...`; as two nodes of one
//! process each (two torchrun agents meeting at a c10d rendezvous endpoint); and as `srun`
//! starts its tasks (no torchrun: the `SLURM_*` variables of a job step, rank 0 serving the
//! store).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const CHECK: &str = env!("CARGO_BIN_EXE_dist-check");

/// torchrun of `$VLA_RL_VENV`, else of the venv this crate was built with: its `bin/torchrun`,
/// or `python -m torch.distributed.run` (the same program; the project's thin `.venv` has no
/// scripts of its own).
fn torchrun() -> Command {
    let venv = std::env::var_os("VLA_RL_VENV")
        .map(PathBuf::from)
        .or_else(|| option_env!("VLA_RL_BUILD_VENV").map(PathBuf::from))
        .expect("no venv: run `make setup` or set VLA_RL_VENV");
    let script = venv.join("bin/torchrun");
    if script.is_file() {
        return Command::new(script);
    }
    let mut python = Command::new(venv.join("bin/python"));
    python.args(["-m", "torch.distributed.run"]);
    python
}

fn launch(mode: &str, out: &Path, timeout_s: u64) -> Output {
    torchrun()
        .args(["--standalone", "--nproc-per-node", "2", "--no-python", CHECK, mode])
        .arg(out)
        .env("DIST_CHECK_TIMEOUT_S", timeout_s.to_string())
        .output()
        .expect("running torchrun")
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// Each rank's `collectives` report, checked to start with "ok ".
fn reports_ok(out: &Path, ranks: usize, how: &str) -> Vec<String> {
    (0..ranks)
        .map(|rank| {
            let path = out.join(format!("rank-{rank}.txt"));
            let report = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("{how}: rank {rank} wrote no report ({e})"));
            assert!(report.starts_with("ok "), "{how}: rank {rank}: {report}");
            report
        })
        .collect()
}

#[test]
fn two_ranks_sum_average_broadcast_and_gather_exactly() {
    let out = tempfile::tempdir().unwrap();
    let run = launch("collectives", out.path(), 15);
    assert!(run.status.success(), "torchrun failed:\n{}", text(&run));
    for (rank, report) in reports_ok(out.path(), 2, "torchrun").iter().enumerate() {
        assert!(report.contains(&format!("launcher=Torchrun rank={rank}/2 local_rank={rank}/2")), "{report}");
    }
}

/// A port nothing listens on now (the OS's pick; released before the launch takes it).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Waits for every child, killing the rest when one fails or the deadline passes, so a broken
/// launch fails the test instead of hanging it.
fn wait_all(children: Vec<Child>, how: &str) -> Vec<Output> {
    let deadline = Instant::now() + Duration::from_secs(180);
    let mut children: Vec<Option<Child>> = children.into_iter().map(Some).collect();
    let mut outputs: Vec<Option<Output>> = children.iter().map(|_| None).collect();
    while outputs.iter().any(Option::is_none) {
        for (k, slot) in children.iter_mut().enumerate() {
            let done = slot.as_mut().is_some_and(|c| c.try_wait().unwrap().is_some());
            if done {
                let output = slot.take().unwrap().wait_with_output().unwrap();
                let failed = !output.status.success();
                outputs[k] = Some(output);
                if failed {
                    for c in children.iter_mut().flatten() {
                        let _ = c.kill();
                    }
                    let out = outputs[k].as_ref().unwrap();
                    panic!("{how}: process {k} failed:\n{}", text(out));
                }
            }
        }
        if Instant::now() > deadline {
            for c in children.iter_mut().flatten() {
                let _ = c.kill();
            }
            panic!("{how}: not done after 180 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    outputs.into_iter().map(Option::unwrap).collect()
}

/// Two nodes of one process each, as `--nnodes M` starts them: one torchrun agent per node,
/// meeting at a c10d rendezvous endpoint (here both on loopback). The node ranks are the
/// rendezvous's to give, so the report is checked per global rank.
#[test]
fn two_nodes_meet_at_a_c10d_rendezvous_endpoint() {
    let out = tempfile::tempdir().unwrap();
    let endpoint = format!("127.0.0.1:{}", free_port());
    let agents: Vec<Child> = (0..2)
        .map(|_| {
            torchrun()
                .args(["--nnodes", "2", "--nproc-per-node", "1", "--rdzv-backend", "c10d"])
                .args(["--rdzv-endpoint", &endpoint, "--rdzv-id", "vla-rl-test", "--no-python", CHECK])
                .arg("collectives")
                .arg(out.path())
                .env("DIST_CHECK_TIMEOUT_S", "15")
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("running torchrun")
        })
        .collect();
    wait_all(agents, "2 nodes");
    for (rank, report) in reports_ok(out.path(), 2, "2 nodes").iter().enumerate() {
        // One process per node: local rank 0 of 1 on both.
        assert!(report.contains(&format!("launcher=Torchrun rank={rank}/2 local_rank=0/1")), "{report}");
    }
}

/// Two tasks as `srun --ntasks 2` starts them on one node: no torchrun, only the variables of a
/// Slurm job step (`SLURM_STEP_ID`, `SLURM_PROCID`, ...), the host from the step's node list;
/// rank 0 serves the store.
#[test]
fn two_srun_tasks_form_a_group_from_slurm_variables() {
    let out = tempfile::tempdir().unwrap();
    let port = free_port().to_string();
    let tasks: Vec<Child> = (0..2)
        .map(|rank| {
            let rank = rank.to_string();
            let mut c = Command::new(CHECK);
            for var in ["RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "TORCHELASTIC_USE_AGENT_STORE"] {
                c.env_remove(var);
            }
            c.arg("collectives")
                .arg(out.path())
                .envs([
                    ("SLURM_STEP_ID", "0"),
                    ("SLURM_PROCID", rank.as_str()),
                    ("SLURM_LOCALID", rank.as_str()),
                    ("SLURM_NTASKS", "2"),
                    ("SLURM_NTASKS_PER_NODE", "2"),
                    ("SLURM_STEP_NODELIST", "localhost"),
                    ("MASTER_PORT", port.as_str()),
                    ("DIST_CHECK_TIMEOUT_S", "15"),
                ])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .expect("starting dist-check")
        })
        .collect();
    wait_all(tasks, "srun tasks");
    for (rank, report) in reports_ok(out.path(), 2, "srun tasks").iter().enumerate() {
        assert!(report.contains(&format!("launcher=Slurm rank={rank}/2 local_rank={rank}/2")), "{report}");
    }
}

/// Rank 0's report of its failed all-reduce after rank 1 left (`kill`) or stalled (`hang`):
/// the message, and the seconds the collective took to fail.
fn failed_collective(mode: &str, timeout_s: u64) -> (String, f64) {
    let out = tempfile::tempdir().unwrap();
    let started = Instant::now();
    let run = launch(mode, out.path(), timeout_s);
    let took = started.elapsed();
    let report = std::fs::read_to_string(out.path().join("rank-0.txt"))
        .unwrap_or_else(|e| panic!("rank 0 wrote no report ({e}):\n{}", text(&run)));
    assert!(report.starts_with("error after"), "{report}");
    assert!(report.contains("rank 0 of 2") && report.contains("all_reduce(sum)"), "{report}");
    assert!(report.contains("bucket 1/1"), "{report}");
    let secs: f64 = report.split_whitespace().nth(2).unwrap().parse().unwrap();
    // The whole launch (two interpreters, torch imports) ends in bounded time: no hang.
    assert!(took < Duration::from_secs(120 + timeout_s), "torchrun took {took:?}");
    (report, secs)
}

#[test]
fn a_rank_that_dies_makes_the_other_fail_fast_naming_the_collective() {
    let timeout_s = 10;
    let (report, secs) = failed_collective("kill", timeout_s);
    assert!(secs <= timeout_s as f64 + 5.0, "rank 0 took {secs} s to notice: {report}");
}

#[test]
fn a_rank_that_stalls_makes_the_other_fail_at_the_timeout() {
    let timeout_s = 8;
    let (report, secs) = failed_collective("hang", timeout_s);
    assert!(secs >= timeout_s as f64 - 1.0, "failed before the timeout ({secs} s): {report}");
    assert!(secs <= timeout_s as f64 + 10.0, "rank 0 took {secs} s past a {timeout_s} s timeout: {report}");
}
