//! scripts/device_check.sh --dry-run: the GPU check's steps (checkpoint, decode against HF
//! generate, the LoRA PPO update, OpenVLA vs HyperVLA, the all-reduce from Python and through
//! the binary, two PPO iterations) with tiny shapes on the CPU, and its one JSON summary; and a
//! broken binary reported step by step while the other steps still run.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

const STEPS: &[&str] = &[
    "environment",
    "checkpoint",
    "decode",
    "ppo_update",
    "actor",
    "allreduce",
    "allreduce_embedded",
    "ppo_tiny",
];

fn check(bin: &str, work: &Path, extra: &[&str]) -> (Output, Value) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = Command::new("bash")
        .arg(root.join("scripts/device_check.sh"))
        .args(["--dry-run", "--bin", bin, "--work", work.to_str().unwrap()])
        .args(extra)
        .env("MUJOCO_GL", "egl")
        .env("PYOPENGL_PLATFORM", "egl")
        .output()
        .expect("running scripts/device_check.sh");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let summary: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
        panic!(
            "the summary is not one JSON object ({e}):\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out, summary)
}

fn positive(v: &Value, what: &str) -> f64 {
    let x = v.as_f64().unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!(x.is_finite() && x > 0.0, "{what} = {x}");
    x
}

#[test]
fn dry_run_runs_every_step_and_prints_one_summary() {
    let work = tempfile::tempdir().unwrap();
    let file = work.path().join("summary.json");
    let (out, s) = check(env!("CARGO_BIN_EXE_vla-rl"), work.path(), &["--out", file.to_str().unwrap()]);
    let steps = &s["steps"];
    for name in STEPS {
        assert_eq!(steps[name]["status"], "ok", "step {name}: {}", steps[name]);
    }
    assert!(out.status.success() && s["ok"] == true && s["dry_run"] == true, "{s}");
    let written: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(written, s, "--out differs from what was printed");

    let decode = &steps["decode"]["result"];
    assert_eq!(decode["device"], "cpu");
    assert_eq!(decode["dtype"], "bf16");
    let cases = decode["cases"].as_array().unwrap();
    assert_eq!(cases.iter().map(|c| c["batch"].as_i64().unwrap()).collect::<Vec<_>>(), [1, 2]);
    for c in cases {
        for key in ["rust_ms_per_step", "rust_actions_per_s", "rust_actor_ms_per_step", "hf_ms_per_step"] {
            positive(&c[key], key);
        }
        let (bad, tokens) = (c["token_mismatches"].as_u64().unwrap(), c["tokens"].as_u64().unwrap());
        assert!(tokens == 7 * c["batch"].as_u64().unwrap() && bad <= tokens, "{c}");
    }

    let update = &steps["ppo_update"]["result"];
    assert_eq!(update["lora_rank"], 32);
    assert_eq!(update["samples"], 4);
    assert_eq!(update["skipped_minibatches"], 0);
    let times = update["update_s"].as_array().unwrap();
    assert_eq!(times.len(), 2, "{update}");
    for t in times {
        positive(t, "update_s");
    }
    positive(&update["grad_norm"], "grad_norm");
    positive(&update["peak_host_rss_mib"], "peak_host_rss_mib");
    assert!(update["actor_trained_parameters"].as_i64().unwrap() > 0);

    let actor = &steps["actor"]["result"]["cases"];
    assert_eq!(actor.as_array().unwrap().len(), 2, "{actor}");
    for c in actor.as_array().unwrap() {
        positive(&c["openvla_ms_per_step"], "openvla_ms_per_step");
        positive(&c["hypervla_ms_per_step"], "hypervla_ms_per_step");
    }

    let reduce = &steps["allreduce"]["result"];
    assert!(
        reduce["correct"] == true && reduce["backend"] == "gloo" && reduce["world_size"] == 1,
        "{reduce}"
    );
    positive(&reduce["results"][1]["flat_s"], "flat_s");
    assert_eq!(steps["allreduce_embedded"]["result"]["world_size"], 1);
}

#[test]
fn a_broken_binary_fails_its_steps_and_the_others_still_run() {
    let work = tempfile::tempdir().unwrap();
    let (out, s) = check("/nonexistent/vla-rl", work.path(), &[]);
    assert!(!out.status.success() && s["ok"] == false, "{s}");
    let steps = &s["steps"];
    for name in ["checkpoint", "decode", "ppo_update", "actor", "ppo_tiny"] {
        let step = &steps[name];
        assert_eq!(step["status"], "failed", "{name}: {step}");
        assert!(step["error"].as_str().unwrap().starts_with("exit status 127"), "{name}: {step}");
        assert!(s["failed"].as_array().unwrap().contains(&(*name).into()), "{s}");
    }
    // The Python side does not need the binary: it still runs after the failures.
    assert_eq!(steps["allreduce"]["status"], "ok", "{}", steps["allreduce"]);
    assert_eq!(steps["allreduce"]["result"]["correct"], true);
}
