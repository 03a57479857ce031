//! Data parallelism through the real program, Gloo on loopback, 2 ranks started by torchrun:
//! one PPO step on a batch split over the ranks is the single process's step on the union, and
//! so are a few SFT steps and RPRM training steps; a 2-rank main job trains SFT to equal weights, keeps the ranks'
//! weights equal through PPO, shares its evaluation, and with a rank
//! killed under `torchrun --max-restarts 1` restarts to the same metrics; without
//! launcher variables the main job is the single process it was (a golden metrics file); the
//! all-reduce benchmark runs both its sides.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tch::Tensor;

mod common;
use common::text;

const EXE: &str = env!("CARGO_BIN_EXE_vla-rl");

/// torchrun of the tests' Python (`common::python`), as `python -m torch.distributed.run` (the
/// project's thin `.venv` has no `bin/torchrun` of its own).
fn torchrun(ranks: usize) -> Command {
    torchrun_with(ranks, &[])
}

/// torchrun with launcher options of its own (`--max-restarts`).
fn torchrun_with(ranks: usize, options: &[&str]) -> Command {
    let mut c = Command::new(common::python());
    c.args(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node"])
        .arg(ranks.to_string())
        .args(options)
        .args(["--no-python", EXE])
        .env("MUJOCO_GL", "egl");
    c
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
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

/// `vla-rl dist-check ARGS OUT` in one process and under 2 ranks: both output folders.
fn one_and_two_ranks(args: &[&str], what: &str) -> (tempfile::TempDir, tempfile::TempDir) {
    let single = tempfile::tempdir().unwrap();
    let out = Command::new(EXE).args(args).arg(single.path()).output().unwrap();
    assert!(out.status.success(), "{what}, single process:\n{}", text(&out));
    let two = tempfile::tempdir().unwrap();
    let out = torchrun(2).args(args).arg(two.path()).output().unwrap();
    assert!(out.status.success(), "{what}, 2 ranks:\n{}", text(&out));
    (single, two)
}

/// The weights `dist-check` wrote before and after its steps: the ranks started equal, the
/// steps are real (the weights moved), identical on both ranks, and within 1e-5 of the single
/// process's steps on the whole batches.
fn same_steps_as_one_process(single: &Path, two: &Path, what: &str) {
    let start = weights(&single.join("rank-0-before.safetensors"));
    let union = weights(&single.join("rank-0-after.safetensors"));
    let (r0, r1) =
        (weights(&two.join("rank-0-after.safetensors")), weights(&two.join("rank-1-after.safetensors")));
    assert_eq!(max_diff(&start, &weights(&two.join("rank-1-before.safetensors"))), 0.0, "{what}: same start");
    let moved = max_diff(&start, &union);
    assert!(moved > 1e-4, "{what}: the steps moved the weights by only {moved}");
    assert_eq!(max_diff(&r0, &r1), 0.0, "{what}: the two ranks took different steps");
    let diff = max_diff(&r0, &union);
    assert!(diff < 1e-5, "{what}: 2 ranks vs one process: max |Δ| = {diff} (the steps moved {moved})");
}

/// One PPO step (the adapters' B and the critic move) on a batch split 10/6 over 2 ranks.
#[test]
fn one_step_on_two_ranks_equals_one_process_on_the_union() {
    let (single, two) = one_and_two_ranks(&["dist-check", "ppo-step", "--out"], "PPO");
    same_steps_as_one_process(single.path(), two.path(), "PPO");
}

/// The logged scalars of `dist-check sft-step` (step by step, name by name) and its final loss.
fn sft_log(path: &Path) -> (Vec<(String, f64)>, f64) {
    let v: serde_json::Value = serde_json::from_str(&read(path)).unwrap();
    let mut out = Vec::new();
    for step in v["steps"].as_array().unwrap() {
        for (name, x) in step["scalars"].as_object().unwrap() {
            out.push((format!("{}/{name}", step["step"]), x.as_f64().unwrap()));
        }
    }
    (out, v["final_loss"].as_f64().unwrap())
}

/// A few SFT steps with each batch split over 2 ranks are the single process's steps on the
/// whole batches, and the logged losses are the whole batches' means: OpenVLA on a batch cut
/// short by a 7-sample demo set (3 steps on slices of 4 and 3: the loss scaling matters),
/// HyperVLA in one step on equal slices (a batch of 8 from 24 samples). HyperVLA's attention
/// key biases have a zero gradient in exact arithmetic, and AdamW turns the rounding noise
/// there into moves of a fraction of the learning rate: 1.4e-5 after 3 steps here.
/// The vision stage (OpenVLA, `--stage vision`) is checked the same way, on the 7-sample set.
#[test]
fn sft_steps_on_two_ranks_equal_one_process() {
    for (actor, stage, samples, steps) in
        [("openvla", "sft", "7", 3), ("hypervla", "sft", "24", 1), ("openvla", "vision", "7", 3)]
    {
        let steps_arg = steps.to_string();
        let args = [
            "dist-check",
            "sft-step",
            "--actor",
            actor,
            "--stage",
            stage,
            "--samples",
            samples,
            "--steps",
            &steps_arg,
            "--out",
        ];
        let what = format!("{actor} {stage}");
        let actor = what.as_str();
        let (single, two) = one_and_two_ranks(&args, actor);
        same_steps_as_one_process(single.path(), two.path(), actor);

        let (want, want_final) = sft_log(&single.path().join("rank-0-sft.json"));
        assert_eq!(want.len(), steps * if actor.starts_with("hypervla") { 3 } else { 2 }, "{want:?}");
        for rank in 0..2 {
            let (got, got_final) = sft_log(&two.path().join(format!("rank-{rank}-sft.json")));
            assert_eq!(
                got.iter().map(|g| &g.0).collect::<Vec<_>>(),
                want.iter().map(|w| &w.0).collect::<Vec<_>>()
            );
            for ((name, g), (_, w)) in
                got.iter().zip(&want).chain([(&(String::new(), got_final), &(String::new(), want_final))])
            {
                assert!(
                    (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                    "{actor}, rank {rank}, {name}: {g} vs one process {w}"
                );
            }
        }
    }
}

/// A few RPRM training steps with each batch split over 2 ranks are the single process's steps
/// and losses: 3 steps on a batch cut short by 7 frames (slices of 4 and 3).
#[test]
fn rprm_steps_on_two_ranks_equal_one_process() {
    let args = ["dist-check", "rprm-step", "--frames", "7", "--out"];
    let (single, two) = one_and_two_ranks(&args, "RPRM");
    same_steps_as_one_process(single.path(), two.path(), "RPRM");
    let losses = |dir: &Path, rank: usize| -> Vec<f64> {
        let v: serde_json::Value =
            serde_json::from_str(&read(&dir.join(format!("rank-{rank}-rprm.json")))).unwrap();
        v["losses"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
    };
    let want = losses(single.path(), 0);
    assert_eq!(want.len(), 3);
    for rank in 0..2 {
        let got = losses(two.path(), rank);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() <= 1e-5 * w.abs().max(1.0),
                "rank {rank}: losses {got:?} vs one process {want:?}"
            );
        }
    }
}

/// A tiny main job: one task, 4 envs (2 per rank), 2 SFT steps on batches of 4 (2 per rank),
/// 2 PPO iterations of GAE (every row a sample).
fn tiny_job(runs: &Path, run_name: &str, extra: &[&str]) -> Vec<String> {
    let mut sets = vec![
        "tasks=\"tabletop_goal/lift_blue_can\"".to_string(),
        format!("runs_dir={:?}", runs.to_str().unwrap()),
        format!("run_name={run_name:?}"),
        "env.num_envs=4".into(),
        "env.workers=1".into(),
        "env.image_size=64".into(),
        "demos.episodes_per_task=1".into(),
        "sft.steps=2".into(),
        "sft.batch_size=4".into(),
        "ppo.iterations=2".into(),
        "ppo.advantage=\"gae\"".into(),
        "ppo.rollout_steps=12".into(),
        "ppo.minibatch_size=8".into(),
        "ppo.critic_warmup_iterations=0".into(),
        "ppo.checkpoint_every=1".into(),
        // 4 episodes: 2 on each rank's 2 envs.
        "eval.episodes_per_task=4".into(),
        // No reward without a success: the entropy bonus is what moves the actor.
        "ppo.entropy_coef=0.01".into(),
        "dist.timeout_s=120.0".into(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    sets.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect()
}

/// The pid of the main-job process of rank `rank` writing into `run_dir` (its command line
/// names the folder; its env workers' do not).
fn rank_pid(run_dir: &Path, rank: usize) -> Option<u32> {
    let name = run_dir.file_name()?.to_str()?.to_string();
    let runs = run_dir.parent()?.to_str()?.to_string();
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|entry| {
        let pid: u32 = entry.file_name().to_str()?.parse().ok()?;
        let cmdline = std::fs::read(entry.path().join("cmdline")).ok()?;
        let cmdline = String::from_utf8_lossy(&cmdline);
        let environ = std::fs::read(entry.path().join("environ")).ok()?;
        let has_rank = environ.split(|&b| b == 0).any(|v| v == format!("RANK={rank}").as_bytes());
        (cmdline.starts_with(EXE)
            && cmdline.contains(&runs)
            && cmdline.contains(&format!("{name:?}"))
            && has_rank)
            .then_some(pid)
    })
}

/// The weight checksums a rank's log reports, iteration by iteration.
fn checksums(log: &str) -> Vec<String> {
    log.lines()
        .filter(|l| l.contains("weights after iteration"))
        .map(|l| l.split(": ").last().unwrap().to_string())
        .collect()
}

#[test]
fn a_two_rank_run_keeps_equal_weights_and_a_killed_rank_restarts_to_the_same_metrics() {
    let runs = tempfile::tempdir().unwrap();
    let first = torchrun(2).args(tiny_job(runs.path(), "a", &[])).output().unwrap();
    assert!(first.status.success(), "2-rank run failed:\n{}", text(&first));
    let a = runs.path().join("a");
    let (log0, log1) = (read(&a.join("logs/rank-0.log")), read(&a.join("logs/rank-1.log")));
    let (c0, c1) = (checksums(&log0), checksums(&log1));
    assert_eq!(c0.len(), 2, "rank 0's log:\n{log0}");
    assert_eq!(c0, c1, "the ranks' weights differ:\nrank 0:\n{log0}\nrank 1:\n{log1}");
    assert!(log1.contains("2 of 4 envs") && log0.contains("2 of 4 envs"), "{log1}");
    // SFT ran on both ranks, on half of each batch, to the same weights; rank 0 wrote them.
    let sft = |log: &str| -> String {
        assert!(log.contains("batches of 4 (2 per rank, 2 ranks)") && log.contains("final loss"), "{log}");
        let line = log.lines().find(|l| l.contains("SFT weights: ")).unwrap_or_else(|| panic!("{log}"));
        line.split(": ").last().unwrap().to_string()
    };
    assert_eq!(sft(&log0), sft(&log1), "the ranks' SFT weights differ");
    assert!(a.join("sft/config.json").is_file());
    // One writer: two metrics lines, not four; one TensorBoard file; rank 0's checkpoints.
    let metrics = read(&a.join("metrics.jsonl"));
    assert_eq!(metrics.lines().count(), 2, "{metrics}");
    assert_eq!(std::fs::read_dir(a.join("tb")).unwrap().count(), 1);
    assert!(a.join("checkpoints/iter-000002/state.json").is_file());
    assert!(a.join("eval_after.json").is_file());
    let line: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    // Every rank's env steps: 4 envs x 12 steps per iteration.
    assert_eq!(line["env_steps"], 96, "{metrics}");
    assert!(line["approx_kl"].as_f64().unwrap() > 0.0, "{metrics}");

    // The same run again (the demos of the first), under `torchrun --max-restarts 1`, with
    // rank 1 killed (-9) once rank 0 has written the first checkpoint: torchrun restarts both
    // ranks, they resume from rank 0's newest checkpoint, and the run ends with the
    // uninterrupted run's numbers, line for line.
    let demos = format!("demos.dir={:?}", a.join("demos").to_str().unwrap());
    let b = runs.path().join("b");
    let second = torchrun_with(2, &["--max-restarts", "1"])
        .arg("--resume")
        .args(tiny_job(runs.path(), "b", &[&demos]))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    while !b.join("checkpoints/iter-000001/state.json").is_file() {
        assert!(Instant::now() < deadline, "no first checkpoint in {}", b.display());
        std::thread::sleep(Duration::from_millis(50));
    }
    let victim = rank_pid(&b, 1).expect("rank 1's process");
    // SAFETY: a plain kill(2) of a process this test's torchrun started.
    assert_eq!(unsafe { libc::kill(victim as i32, libc::SIGKILL) }, 0);
    let second = second.wait_with_output().unwrap();
    assert!(second.status.success(), "the restarted 2-rank run failed:\n{}", text(&second));
    let log1 = read(&b.join("logs/rank-1.log"));
    assert!(log1.contains("resuming from"), "rank 1 did not resume:\n{log1}");
    assert_eq!(read(&b.join("metrics.jsonl")), metrics);
    // The log holds both attempts: its last checksums are the uninterrupted run's.
    let tail: Vec<String> = checksums(&log1).into_iter().rev().take(c1.len()).rev().collect();
    assert_eq!(tail, c1, "{log1}");

    // The evaluation the ranks shared is one process's evaluation of the same policy.
    let single = Command::new(EXE).args(tiny_job(runs.path(), "a", &[])).arg("eval").output().unwrap();
    assert!(single.status.success(), "single-process eval failed:\n{}", text(&single));
    let table = |path: &Path| {
        let v: serde_json::Value = serde_json::from_str(&read(path)).unwrap();
        (v["tasks"].clone(), v["overall"].clone(), v["rerun"].clone(), v["lost"].clone())
    };
    let shared = table(&a.join("eval_after.json"));
    assert_eq!(shared.1["episodes"], 4, "{shared:?}");
    assert_eq!(table(&a.join("eval-iter-000002-t0.json")), shared);
}

#[test]
fn groups_are_never_split_across_ranks() {
    let runs = tempfile::tempdir().unwrap();
    let args = tiny_job(runs.path(), "split", &["ppo.advantage=\"group\"", "ppo.group_size=4"]);
    let out = torchrun(2).args(args).output().unwrap();
    assert!(!out.status.success());
    assert!(text(&out).contains("not a whole number of groups of ppo.group_size = 4"), "{}", text(&out));
}

#[test]
fn an_sft_batch_that_does_not_divide_over_the_ranks_is_refused() {
    let runs = tempfile::tempdir().unwrap();
    let out = torchrun(2).args(tiny_job(runs.path(), "odd", &["sft.batch_size=3"])).output().unwrap();
    assert!(!out.status.success());
    assert!(text(&out).contains("sft.batch_size = 3 does not divide over 2 ranks"), "{}", text(&out));
    assert!(!runs.path().join("odd/demos").exists(), "refused before anything ran");
}

/// The single-process main job is what it was before distribution: the golden metrics were
/// written by the binary of the commit before `dist` (reshape, ef024e9) with these settings on
/// the machine the tests were developed on (x86-64 AVX2, libtorch 2.11 CPU kernels): counts
/// exactly, floats to a part in 10^4 (other CPUs' kernels round differently). Rewritten once
/// since, by the binary of the commit that made the scripted expert's waits end on the fingers
/// (its demos, hence the SFT policy and the KL, differ; counts unchanged), on an AMD EPYC
/// (AVX2).
#[test]
fn without_launcher_variables_the_metrics_are_line_for_line_unchanged() {
    let runs = tempfile::tempdir().unwrap();
    let sets = [
        "tasks=\"tabletop_goal/lift_blue_can\"".to_string(),
        format!("runs_dir={:?}", runs.path().to_str().unwrap()),
        "run_name=\"gae\"".into(),
        "env.num_envs=2".into(),
        "env.workers=1".into(),
        "env.image_size=64".into(),
        "demos.episodes_per_task=2".into(),
        "sft.steps=4".into(),
        "sft.batch_size=4".into(),
        "ppo.iterations=2".into(),
        "ppo.group_size=2".into(),
        "ppo.rollout_steps=37".into(),
        "ppo.minibatch_size=8".into(),
        "ppo.critic_warmup_iterations=0".into(),
        "ppo.advantage=\"gae\"".into(),
        "ppo.checkpoint_every=1".into(),
        "ppo.keep_checkpoints=2".into(),
        "eval.episodes_per_task=1".into(),
        // Zero rewards and a zero-initialised critic leave only the entropy bonus to move the
        // actor: what makes approx_kl a number worth comparing.
        "ppo.entropy_coef=0.01".into(),
    ];
    let args: Vec<String> = sets.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect();
    let out = Command::new(EXE).args(&args).env("MUJOCO_GL", "egl").output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert!(!runs.path().join("gae/logs").exists(), "a single process keeps no rank logs");
    let golden = read(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden/single-process-gae.metrics.jsonl"),
    );
    let got = read(&runs.path().join("gae/metrics.jsonl"));
    assert_eq!(got.lines().count(), golden.lines().count(), "{got}");
    for (g, w) in got.lines().zip(golden.lines()) {
        let (g, w): (serde_json::Value, serde_json::Value) =
            (serde_json::from_str(g).unwrap(), serde_json::from_str(w).unwrap());
        let (g, w) = (g.as_object().unwrap(), w.as_object().unwrap());
        assert_eq!(g.keys().collect::<Vec<_>>(), w.keys().collect::<Vec<_>>());
        for (key, want) in w {
            let have = &g[key];
            if want.is_u64() {
                assert_eq!(have, want, "{key}:\n{got}");
            } else {
                // Losses and KL through libtorch's CPU kernels, which round differently on
                // other CPUs (AVX2 vs AVX-512/AMX): equal to a part in 10^4, far below what any
                // change to the algorithm moves them by.
                let (h, x) = (have.as_f64().unwrap(), want.as_f64().unwrap());
                assert!((h - x).abs() <= 1e-4 * x.abs() + 1e-9, "{key}: {h} vs golden {x}\n{got}");
            }
        }
    }
}

/// `vla-rl bench allreduce` end to end at its smallest (no speed asserted: the machine is
/// shared; docs/DISTRIBUTED.md has the measurements): both sides ran and reported a time.
#[test]
fn the_allreduce_bench_times_both_sides() {
    let out = Command::new(EXE)
        .args(["bench", "allreduce", "--cases", "one,tiny", "--reps", "2", "--rounds", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let report = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(report.contains("CPU: "), "{report}");
    for case in ["one", "tiny"] {
        let line = report.lines().find(|l| l.starts_with(&format!("| {case} |"))).expect(case);
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        for k in [5, 6, 8, 9] {
            let ms: f64 = cells[k].parse().unwrap_or_else(|_| panic!("{case}: cell {k} of {line}"));
            assert!(ms.is_finite() && ms > 0.0, "{line}");
        }
    }
}
