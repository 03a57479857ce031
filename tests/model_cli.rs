//! `vla-rl init-model` and `vla-rl predict` end to end through the binary, on the tiny config.

use std::path::Path;
use std::process::{Command, Output};

use tch::{Kind, Tensor};

fn vla_rl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vla-rl")).args(args).output().expect("running vla-rl")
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

fn err(out: Output, what: &str) -> String {
    assert!(!out.status.success(), "{what} should fail, printed {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8(out.stderr).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A tiny checkpoint and an 80x60 PNG (not the model's 64x64, so the resize runs).
fn setup() -> (tempfile::TempDir, std::path::PathBuf, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let ck = tmp.path().join("tiny");
    let printed =
        ok(vla_rl(&["init-model", "--config", "tiny", "--out", s(&ck), "--seed", "3"]), "init-model");
    assert!(printed.contains("9412480 parameters"), "{printed}");
    for f in ["config.json", "model.safetensors", "tokenizer.json"] {
        assert!(ck.join(f).is_file(), "init-model wrote no {f}");
    }
    let png = tmp.path().join("scene.png");
    image::RgbImage::from_fn(80, 60, |x, y| image::Rgb([(3 * x) as u8, (4 * y) as u8, (2 * (x + y)) as u8]))
        .save(&png)
        .unwrap();
    (tmp, ck, png)
}

#[test]
fn predict_prints_an_unnormalised_action_and_dumps_its_logits() {
    let (tmp, ck, png) = setup();
    let dump = tmp.path().join("logits.safetensors");
    let instr = "pick up the black bowl and place it on the plate";
    let args = ["predict", "--checkpoint", s(&ck), "--image", s(&png), "--instruction", instr];
    let printed = ok(vla_rl(&[&args[..], &["--dump-logits", s(&dump)]].concat()), "predict");
    let v: serde_json::Value = serde_json::from_str(printed.trim()).expect("predict prints one JSON object");
    assert_eq!(v["unnorm_key"], "identity", "the only norm_stats key is used: {v}");
    let action: Vec<f64> = serde_json::from_value(v["action"].clone()).unwrap();
    assert_eq!(action.len(), 7, "{v}");
    // tiny's `identity` stats: q01 = -1, q99 = 1 (gripper not un-normalised, bin centres in (-1, 1)).
    assert!(action.iter().all(|a| a.is_finite() && (-1.0..=1.0).contains(a)), "{action:?}");
    let tokens: Vec<i64> = serde_json::from_value(v["tokens"].clone()).unwrap();

    let t: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(&dump).unwrap().into_iter().collect();
    let (logits, dumped) = (&t["logits"], &t["tokens"]);
    assert_eq!(logits.size(), [7, 32064]);
    assert_eq!(logits.kind(), Kind::Float);
    assert_eq!(dumped.size(), [7]);
    assert_eq!(Vec::<i64>::try_from(dumped).unwrap(), tokens);
    assert_eq!(Vec::<i64>::try_from(logits.argmax(1, false)).unwrap(), tokens, "argmax rows != tokens");

    // Deterministic: the same action again (without the dump).
    let again: serde_json::Value = serde_json::from_str(ok(vla_rl(&args), "predict").trim()).unwrap();
    assert_eq!(again["action"], v["action"]);
}

#[test]
fn predict_errors_are_clear() {
    let (tmp, ck, png) = setup();
    let base = |image: &Path| {
        vec![
            "predict".to_string(),
            "--checkpoint".into(),
            s(&ck).into(),
            "--image".into(),
            s(image).into(),
            "--instruction".into(),
            "open the drawer".into(),
        ]
    };
    let run = |a: &[String]| vla_rl(&a.iter().map(String::as_str).collect::<Vec<_>>());

    let e = err(run(&[base(&png), vec!["--unnorm-key".into(), "nope".into()]].concat()), "bad key");
    assert!(e.contains("unnorm key `nope`") && e.contains("available: identity"), "{e}");

    let missing = tmp.path().join("missing.png");
    let e = err(run(&base(&missing)), "missing image");
    assert!(e.contains(&format!("image {}: no such file", missing.display())), "{e}");

    let garbage = tmp.path().join("garbage.png");
    std::fs::write(&garbage, b"not an image").unwrap();
    let e = err(run(&base(&garbage)), "garbage image");
    assert!(e.contains("garbage.png"), "{e}");

    let e = err(
        vla_rl(&["predict", "--checkpoint", s(tmp.path()), "--image", s(&png), "--instruction", "x"]),
        "non-checkpoint folder",
    );
    assert!(e.contains("is not an OpenVLA checkpoint folder: no config.json"), "{e}");

    // A second dataset: the key must then be chosen, and a chosen one is used.
    let stats = r#"{"libero_spatial": {"action": {"q01": [-2,-2,-2,-2,-2,-2,0], "q99": [2,2,2,2,2,2,1]}}}"#;
    std::fs::write(ck.join("dataset_statistics.json"), stats).unwrap();
    let e = err(run(&base(&png)), "ambiguous key");
    assert!(e.contains("choose one with --unnorm-key: identity, libero_spatial"), "{e}");
    let out = ok(run(&[base(&png), vec!["--unnorm-key".into(), "libero_spatial".into()]].concat()), "key");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let (a, n): (Vec<f64>, Vec<f64>) = (
        serde_json::from_value(v["action"].clone()).unwrap(),
        serde_json::from_value(v["normalized_action"].clone()).unwrap(),
    );
    // Unmasked: a = 0.5 (n + 1)(q99 - q01) + q01 on every dimension.
    assert!((a[0] - 2.0 * n[0]).abs() < 1e-12 && (a[6] - 0.5 * (n[6] + 1.0)).abs() < 1e-12, "{a:?} {n:?}");
}
