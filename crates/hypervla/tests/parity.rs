//! The hypernetwork and the generated base policy against a PyTorch reference built from
//! `torch.nn.TransformerEncoderLayer` with the same weights (tests/py/reference.py).

use std::path::{Path, PathBuf};
use std::process::Command;

use hypervla::model::Checkpoint;
use hypervla::HyperVlaConfig;
use openvla::layers::WeightInit;
use tch::{Device, Kind, Tensor};

fn python() -> PathBuf {
    match std::env::var_os("VLA_RL_VENV") {
        Some(v) => PathBuf::from(v).join("bin/python"),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python"),
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

#[test]
fn context_generated_weights_and_base_policy_match_torch() {
    for context_norm in [true, false] {
        let config = HyperVlaConfig { context_norm, ..HyperVlaConfig::builtin("hypervla-tiny").unwrap() };
        tch::manual_seed(21);
        let mut ckpt = Checkpoint::build(&config, Device::Cpu, WeightInit::Random).unwrap();
        // Heads away from zero, so the generated weights depend on the context.
        tch::no_grad(|| {
            for (name, mut v) in ckpt.vs.variables() {
                if name.starts_with("hypernet.heads.") && name.ends_with(".weight") {
                    let _ = v.g_add_(&(v.randn_like() * 0.05));
                }
            }
        });
        let dir = tempfile::tempdir().unwrap();
        ckpt.save(dir.path()).unwrap();
        // Instructions of different lengths, so padding is masked.
        let text = ckpt
            .tokenizer
            .batch(&["pick up the blue can and lift it", "open the drawer"], Device::Cpu)
            .unwrap();
        let image_token = Tensor::randn([2, config.vision.width], (Kind::Float, Device::Cpu));
        let patches =
            Tensor::randn([2, config.num_patches(), config.vision.width], (Kind::Float, Device::Cpu));
        Tensor::write_safetensors(
            &[
                ("text_ids", text.ids.shallow_clone()),
                ("text_mask", text.mask.to_kind(Kind::Uint8)),
                ("image_token", image_token.shallow_clone()),
                ("patches", patches.shallow_clone()),
            ],
            dir.path().join("inputs.safetensors"),
        )
        .unwrap();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/reference.py");
        let out = Command::new(python()).arg(script).arg(dir.path()).output().expect("running python");
        assert!(out.status.success(), "reference.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
        let r: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(dir.path().join("ref.safetensors")).unwrap().into_iter().collect();
        tch::no_grad(|| {
            let e = ckpt.model.context(&text, &image_token);
            let d = max_diff(&e, &r["context"]);
            assert!(d < 1e-5, "context differs by {d} (context_norm {context_norm})");
            let out = ckpt.model.step(&ckpt.model.generate(&e), &patches);
            // Relative to the reference's scale: the generated weights pass through two more
            // matmul stacks, whose f32 rounding differs between libtorch builds' kernels (a fresh
            // clone once measured 2e-4 absolute on the head).
            let scale = |t: &Tensor| t.abs().max().double_value(&[]).max(1.0);
            let d = max_diff(&out.head.select(1, 0), &r["head"]) / scale(&r["head"]);
            assert!(d < 1e-4, "action head differs by {d} (relative)");
            let d = max_diff(&out.hidden, &r["hidden"]) / scale(&r["hidden"]);
            assert!(d < 1e-4, "hidden state differs by {d} (relative)");
        });
    }
}
