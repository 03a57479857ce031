//! The collectives on a real 2-rank Gloo group over loopback, started as users start it:
//! `torchrun --standalone --nproc-per-node 2 --no-python dist-check ...`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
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

#[test]
fn two_ranks_sum_average_broadcast_and_gather_exactly() {
    let out = tempfile::tempdir().unwrap();
    let run = launch("collectives", out.path(), 15);
    assert!(run.status.success(), "torchrun failed:\n{}", text(&run));
    for rank in 0..2 {
        let report = std::fs::read_to_string(out.path().join(format!("rank-{rank}.txt"))).unwrap();
        assert!(report.starts_with("ok "), "rank {rank}: {report}");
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
