//! `vla-rl bench rollout` (the trainer's own rollout, timed) and `vla-rl envs bench --out` end to
//! end, at sizes that take seconds: the reports have their sections and every figure in them is
//! a positive, finite number. No speed is asserted (the machine is shared; docs/BENCHMARKS.md has the measurements).

use std::path::Path;
use std::process::{Command, Output};

mod common;

fn vla_rl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vla-rl"))
        .args(args)
        .env("MUJOCO_GL", "egl")
        .env("PYOPENGL_PLATFORM", "egl")
        .output()
        .expect("running vla-rl")
}

fn ok(out: Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Cells of the markdown table row whose first cell starts with `first`.
fn row<'a>(report: &'a str, first: &str) -> Vec<&'a str> {
    let line = report
        .lines()
        .find(|l| l.starts_with(&format!("| {first}")))
        .unwrap_or_else(|| panic!("no row starting with {first:?} in:\n{report}"));
    line.trim_matches('|').split('|').map(str::trim).collect()
}

/// The leading number of a cell ("123 (4.5%)", "**812**", "1.23x", "0.4 / 0.9 ms").
fn number(cell: &str) -> f64 {
    let t = cell.trim_matches('*');
    let end = t.find(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-')).unwrap_or(t.len());
    t[..end].parse().unwrap_or_else(|_| panic!("not a number: {cell:?}"))
}

fn positive(x: f64, what: &str) {
    assert!(x.is_finite() && x > 0.0, "{what} = {x}");
}

/// The Rust loops (f32 and the bf16 sampler) and the Python baseline (f32 and bf16) on 2 envs for
/// 3 steps: the runner table with rates and
/// ratios, the breakdown with every stage for every runner (all finite, the policy's stages and
/// the wall time positive), the written file equal to what was printed.
#[test]
fn rollout_bench_reports_every_runner_and_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let md = tmp.path().join("rollout.md");
    let args = [
        "bench",
        "rollout",
        "--envs",
        "2",
        "--workers",
        "2",
        "--steps",
        "3",
        "--warmup",
        "1",
        "--image-size",
        "64",
        "--threads",
        "1",
        "--baseline",
        "--out",
        s(&md),
    ];
    let printed = ok(vla_rl(&args), "bench rollout");
    let written = std::fs::read_to_string(&md).expect("bench rollout wrote no --out file");
    assert_eq!(printed, written, "--out differs from what was printed");
    let runners = [
        "vla-rl, sequential",
        "vla-rl, overlapped (the trainer's default; 2 worker blocks of 1 env(s), each stepping while the next block's actions are inferred)",
        "vla-rl, overlapped (the trainer's default; 2 worker blocks of 1 env(s), each stepping while the next block's actions are inferred; bf16 sampler)",
        "vla-rl, overlapped (the trainer's default; 2 worker blocks of 1 env(s), each stepping while the next block's actions are inferred; mixed sampler",
        "baseline: PyTorch + HF transformers/timm, AsyncVectorEnv (2 processes) ",
        "baseline: PyTorch + HF transformers/timm, AsyncVectorEnv (2 processes), model in bf16",
    ];
    for r in runners {
        let cells = row(&printed, r);
        positive(number(cells[1]), &format!("{r} env-steps/s"));
        assert!(cells[2].ends_with('x'), "{r}: no ratio to the baseline: {cells:?}");
        positive(number(cells[2]), &format!("{r} ratio"));
        positive(number(cells[3]), &format!("{r} timed wall"));
    }
    assert!(printed.contains("Per env step, µs"), "{printed}");
    let header = row(&printed, "stage");
    let columns = [
        "vla-rl sequential",
        "vla-rl overlapped",
        "vla-rl overlapped bf16",
        "vla-rl overlapped mixed",
        "baseline",
        "baseline bf16",
    ];
    assert_eq!(&header[1..], columns, "{header:?}");
    let stages = [
        "env step",
        "gather images",
        "preprocess",
        "vision towers + projector",
        "prompt ids",
        "prompt embeddings",
        "LLM prefill",
        "LLM decode",
        "action head + sampling",
        "value head",
        "tokens -> env actions",
        "buffer",
        "V(final obs)",
        "other",
    ];
    for stage in stages {
        let cells = row(&printed, stage);
        assert_eq!(cells.len(), 1 + columns.len(), "{stage}: {cells:?}");
        for c in &cells[1..] {
            let us = number(c);
            assert!(us.is_finite() && us >= 0.0, "{stage}: {c}");
        }
    }
    // What only the trainer's rollout times (its start, the actor's glue between stages).
    for stage in ["episode draws + env resets", "actor: conversions"] {
        let cells = row(&printed, stage);
        assert_eq!(cells.len(), 1 + columns.len(), "{stage}: {cells:?}");
        for c in &cells[1..5] {
            let us = number(c);
            assert!(us.is_finite() && us >= 0.0, "{stage}: {c}");
        }
    }
    // The model's stages take time on every runner; the env step does where it is not hidden.
    for stage in ["vision towers + projector", "LLM prefill", "LLM decode", "action head + sampling"] {
        for c in &row(&printed, stage)[1..] {
            positive(number(c), &format!("{stage} {c}"));
        }
    }
    let env = row(&printed, "env step");
    positive(number(env[1]), "sequential env step");
    positive(number(env[5]), "baseline env step");
    positive(number(env[6]), "bf16 baseline env step");
    assert!(printed.contains("ran while the main process computed (hidden)"), "{printed}");
    for c in &row(&printed, "**wall**")[1..] {
        positive(number(c), "wall per env step");
    }
    assert!(printed.contains("Overlapping env stepping with inference"), "{printed}");
    assert!(printed.contains("The bf16 sampler, overlapped"), "{printed}");
    assert!(printed.contains("bf16 on both sides"), "{printed}");
    assert!(printed.contains("f32 decode steps beside the bf16 prefill (mixed)"), "{printed}");
    assert!(printed.contains("Baseline: torch "), "versions of the baseline's stack missing:\n{printed}");
}

#[test]
fn rollout_bench_rejects_bad_settings_with_reasons() {
    let out = vla_rl(&["bench", "rollout", "--modes", "fast"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--modes \"fast\"") && err.contains("sequential"), "{err}");
    let out = vla_rl(&["bench", "rollout", "--envs", "1", "--modes", "overlapped", "--steps", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("at least 2 environments"), "{err}");
}

/// The baseline's actor is the Rust actor: on one image, its greedy tokens over the 256 action
/// rows are `vla-rl predict --actions-only`'s (the same checkpoint, preprocessing, prompt, head).
#[test]
fn baseline_actor_picks_the_rust_actors_greedy_tokens() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = tmp.path().join("tiny");
    ok(vla_rl(&["init-model", "--config", "tiny", "--out", s(&ck), "--seed", "4"]), "init-model");
    let png = tmp.path().join("scene.png");
    image_png(&png);
    let instr = "put the red cube on the plate";
    let rust = ok(
        vla_rl(&[
            "predict",
            "--checkpoint",
            s(&ck),
            "--image",
            s(&png),
            "--instruction",
            instr,
            "--actions-only",
        ]),
        "predict",
    );
    let rust: serde_json::Value = serde_json::from_str(rust.trim()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../benches/baseline/rollout_torch.py");
    let out = Command::new(common::python())
        .arg(script)
        .arg(&ck)
        .args(["--threads", "1", "--greedy-tokens", s(&png), instr])
        .output()
        .expect("running rollout_torch.py");
    let py = ok(out, "rollout_torch.py --greedy-tokens");
    let py: serde_json::Value = serde_json::from_str(py.lines().last().unwrap()).unwrap();
    assert_eq!(py["tokens"], rust["tokens"], "baseline {py} vs Rust {rust}");
    assert_eq!(py["tokens"].as_array().map(Vec::len), Some(7), "{py}");
}

/// A 64x64 RGB PNG with structure (gradients), the model's own size.
fn image_png(path: &Path) {
    let img = image::RgbImage::from_fn(64, 64, |x, y| {
        image::Rgb([(4 * x) as u8, (3 * y) as u8, (2 * (x ^ y)) as u8])
    });
    img.save(path).unwrap();
}

/// `--workers 1,2` runs twice and `--out` gets one table row per run.
#[test]
fn envs_bench_writes_a_row_per_worker_count() {
    let tmp = tempfile::tempdir().unwrap();
    let md = tmp.path().join("envs.md");
    let args = [
        "envs",
        "bench",
        "--envs",
        "2",
        "--steps",
        "3",
        "--workers",
        "1,2",
        "--image-size",
        "32",
        "--out",
        s(&md),
    ];
    let printed = ok(vla_rl(&args), "envs bench");
    assert_eq!(printed.lines().filter(|l| l.contains("env-steps/s")).count(), 2, "{printed}");
    let table = std::fs::read_to_string(&md).expect("envs bench wrote no --out file");
    for workers in ["1", "2"] {
        let cells = row(&table, &format!("{workers} |"));
        assert_eq!(cells[1], "2", "{cells:?}");
        positive(number(cells[3]), "env-steps/s");
        // Start + reset and memory per env, then the faults.
        assert!(cells[6].ends_with(" s") && cells[7].ends_with(" MB"), "{cells:?}");
        positive(number(cells[7].trim_end_matches(" MB")), "MB per env");
        assert!(cells[8].starts_with("0 restarts"), "{cells:?}");
    }
}

/// `vla-rl bench sft` at a few steps: a row for trained and for frozen vision, each a positive
/// step time, the frames' encoding rate, and the JSON's figures the same as the table's.
#[test]
fn sft_bench_times_trained_and_frozen_vision() {
    let tmp = tempfile::tempdir().unwrap();
    let (md, json) = (tmp.path().join("sft.md"), tmp.path().join("sft.json"));
    let args =
        ["bench", "sft", "--steps", "2", "--reps", "1", "--batch", "8", "--out", s(&md), "--json", s(&json)];
    let printed = ok(vla_rl(&args), "bench sft");
    let table = std::fs::read_to_string(&md).expect("bench sft wrote no --out file");
    assert_eq!(printed, table);
    let figures: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for (vision, key) in [("train", "sft_step_s"), ("frozen", "sft_step_frozen_vision_s")] {
        let cells = row(&table, &format!("tiny | {vision} |"));
        positive(number(cells[3]), "SFT step");
        let from_json = figures[key].as_f64().unwrap_or_else(|| panic!("no {key} in {figures}"));
        assert!((number(cells[3]) - from_json).abs() < 1e-3, "{key}: {from_json} against {cells:?}");
    }
    positive(figures["encode_frames_per_s"].as_f64().unwrap(), "frames encoded per second");
    assert!(table.contains("frames/s"), "{table}");
}
