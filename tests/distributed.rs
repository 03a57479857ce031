//! Data parallelism through the real program, Gloo on loopback, 2 ranks started by torchrun:
//! one PPO step on a batch split over the ranks is the single process's step on the union.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use tch::Tensor;

const EXE: &str = env!("CARGO_BIN_EXE_vla-rl");

/// torchrun of `$VLA_RL_VENV`, else of the workspace's venv, as `python -m torch.distributed.run`
/// (the project's thin `.venv` has no `bin/torchrun` of its own).
fn torchrun(ranks: usize) -> Command {
    let venv = std::env::var_os("VLA_RL_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv"));
    let mut c = Command::new(venv.join("bin/python"));
    c.args(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node"])
        .arg(ranks.to_string())
        .args(["--no-python", EXE])
        .env("MUJOCO_GL", "egl");
    c
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn weights(path: &Path) -> Vec<(String, Tensor)> {
    let mut w = Tensor::read_safetensors(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

/// max |a − b| over every variable (same names required).
fn max_diff(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> f64 {
    assert_eq!(a.iter().map(|x| &x.0).collect::<Vec<_>>(), b.iter().map(|x| &x.0).collect::<Vec<_>>());
    a.iter().zip(b).map(|((_, x), (_, y))| (x - y).abs().max().double_value(&[])).fold(0.0, f64::max)
}

#[test]
fn one_step_on_two_ranks_equals_one_process_on_the_union() {
    let single = tempfile::tempdir().unwrap();
    let out =
        Command::new(EXE).args(["dist-check", "ppo-step", "--out"]).arg(single.path()).output().unwrap();
    assert!(out.status.success(), "single process:\n{}", text(&out));
    let two = tempfile::tempdir().unwrap();
    let out = torchrun(2).args(["dist-check", "ppo-step", "--out"]).arg(two.path()).output().unwrap();
    assert!(out.status.success(), "2 ranks:\n{}", text(&out));

    let union = weights(&single.path().join("rank-0-after.safetensors"));
    let start = weights(&single.path().join("rank-0-before.safetensors"));
    let (r0, r1) = (
        weights(&two.path().join("rank-0-after.safetensors")),
        weights(&two.path().join("rank-1-after.safetensors")),
    );
    assert_eq!(max_diff(&start, &weights(&two.path().join("rank-1-before.safetensors"))), 0.0, "same start");
    // The step is real (the adapters' B and the critic move), identical on both ranks, and the
    // single process's on the union.
    let moved = max_diff(&start, &union);
    assert!(moved > 1e-4, "the step moved the weights by only {moved}");
    assert_eq!(max_diff(&r0, &r1), 0.0, "the two ranks took different steps");
    let diff = max_diff(&r0, &union);
    assert!(diff < 1e-5, "2 ranks vs one process on the union: max |Δ| = {diff} (the step moved {moved})");
}
