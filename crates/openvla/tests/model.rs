//! Pure-Rust tests: config, checkpoints (round trip, errors), batched sampling/scoring.
mod common;

use common::*;
use openvla::checkpoint::{self, load, save, CheckpointError, LoadOptions, SaveOptions};
use openvla::config::OpenVlaConfig;
use openvla::{preprocess_images, OpenVla, PromptBatch, SampleOptions};
use tch::{nn::VarStore, Device, Kind, Tensor};

/// The released openvla/openvla-7b config.json as the reference describes it (full norm_stats
/// entry shape, text_config with only the non-default fields).
/// Tests here use all cores through libtorch; run them one at a time so the timing test is fair.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

const RELEASED_7B: &str = r#"{
  "arch_specifier": "no-align+fused-gelu-mlp",
  "architectures": ["OpenVLAForActionPrediction"],
  "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
               "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
  "hf_llm_id": "meta-llama/Llama-2-7b-hf",
  "image_resize_strategy": "resize-naive",
  "image_sizes": [224, 224],
  "llm_backbone_id": "llama2-7b-pure",
  "llm_max_length": 2048,
  "model_type": "openvla",
  "n_action_bins": 256,
  "norm_stats": {
    "bridge_orig": {
      "action": {
        "mask": [true, true, true, true, true, true, false],
        "max": [0.41, 0.40, 0.40, 0.60, 0.61, 0.81, 1.0],
        "mean": [0.0002, 0.0001, -0.0001, 0.0001, -0.0003, 0.0002, 0.57],
        "min": [-0.40, -0.41, -0.40, -0.62, -0.61, -0.80, 0.0],
        "q01": [-0.02872725307941437, -0.04170349963009357, -0.026093858778476715, -0.08092105075716972, -0.09288699507713317, -0.20718276381492615, 0.0],
        "q99": [0.028309678435325586, 0.040855254605412394, 0.040161586627364146, 0.08192047759890528, 0.07792850524187081, 0.20382574498653397, 1.0],
        "std": [0.009, 0.013, 0.012, 0.028, 0.030, 0.076, 0.49]
      },
      "num_trajectories": 60064,
      "num_transitions": 2135463,
      "proprio": {"max": [0,0,0,0,0,0,0], "mean": [0,0,0,0,0,0,0], "min": [0,0,0,0,0,0,0],
                  "q01": [0,0,0,0,0,0,0], "q99": [0,0,0,0,0,0,0], "std": [0,0,0,0,0,0,0]}
    }
  },
  "output_projector_states": false,
  "pad_to_multiple_of": 64,
  "pad_token_id": 32000,
  "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064},
  "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
  "timm_override_act_layers": [null, null],
  "torch_dtype": "bfloat16",
  "transformers_version": "4.40.1",
  "use_fused_vision_backbone": true,
  "vision_backbone_id": "dinosiglip-vit-so-224px"
}"#;

#[test]
fn released_7b_config_loads_and_counts_parameters() {
    let _g = serial();
    let c = OpenVlaConfig::from_json_str(RELEASED_7B).unwrap();
    assert_eq!(c.num_parameters().unwrap(), 7_541_237_184);
    let t = &c.text_config;
    assert_eq!(
        (t.hidden_size, t.intermediate_size, t.num_hidden_layers, t.num_attention_heads, t.kv_heads()),
        (4096, 11008, 32, 32, 32)
    );
    assert_eq!(
        (t.rms_norm_eps, t.rope_theta, t.vocab_size, t.max_position_embeddings),
        (1e-6, 10000.0, 32064, 2048)
    );
    let d = c.dims().unwrap();
    assert_eq!(
        (d.featurizer.width, d.featurizer.depth, d.featurizer.heads, d.featurizer.mlp_dim),
        (1024, 24, 16, 4096)
    );
    let s = d.fused_featurizer.unwrap();
    assert_eq!((s.width, s.depth, s.heads, s.mlp_dim), (1152, 27, 16, 4304));
    assert_eq!((d.num_patches, d.vision_dim), (256, 2176));
    assert_eq!(c.norm_stats.as_ref().unwrap()["bridge_orig"].action.q01[0], -0.02872725307941437);
    // Unknown fields survive a round trip.
    let again = OpenVlaConfig::from_json_str(&c.to_json_string().unwrap()).unwrap();
    assert_eq!(again, c);
    assert!(again.extra.contains_key("auto_map"));
    // The built-in agrees.
    assert_eq!(OpenVlaConfig::builtin("openvla-7b").unwrap().num_parameters().unwrap(), 7_541_237_184);
}

#[test]
fn unknown_backbone_needs_explicit_dims() {
    let _g = serial();
    let bad = RELEASED_7B.replace("vit_so400m_patch14_siglip_224", "vit_giant_patch16_siglip_999");
    let err = format!("{:#}", OpenVlaConfig::from_json_str(&bad).unwrap_err());
    assert!(err.contains("vit_giant_patch16_siglip_999"), "{err}");
    // Explicit dims make it valid.
    let mut v: serde_json::Value = serde_json::from_str(&bad).unwrap();
    v["vision_config"] = serde_json::json!({"siglip": {"width": 1152, "depth": 27, "heads": 16, "mlp_dim": 4304,
        "patch_size": 14, "attn_pool": true}});
    let c = OpenVlaConfig::from_json_str(&v.to_string()).unwrap();
    assert_eq!(c.num_parameters().unwrap(), 7_541_237_184);
    assert!(OpenVlaConfig::builtin("nope").is_err());
}

#[test]
fn tiny_model_parameter_count_matches_varstore() {
    let _g = serial();
    for name in ["tiny", "tiny-224"] {
        let c = OpenVlaConfig::builtin(name).unwrap();
        let vs = VarStore::new(Device::Cpu);
        OpenVla::new(&vs.root(), &c, openvla::layers::WeightInit::Zeros).unwrap();
        let n: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
        assert_eq!(n as u64, c.num_parameters().unwrap(), "{name}");
    }
}

/// The activated count is the VarStore minus what one action step never reads: the embedding
/// rows other than the prompt's, the LM head's non-action rows, each tower's last block, final
/// norm and attention pool.
#[test]
fn activated_parameters_are_the_variables_one_step_reads() {
    let _g = serial();
    let c = OpenVlaConfig::builtin("tiny").unwrap();
    let vs = VarStore::new(Device::Cpu);
    OpenVla::new(&vs.root(), &c, openvla::layers::WeightInit::Zeros).unwrap();
    let h = c.text_config.hidden_size;
    let dims = c.dims().unwrap();
    let last = |tower: &str, depth: i64| format!("vision_backbone.{tower}.blocks.{}.", depth - 1);
    let (dino_last, siglip_last) = (
        last("featurizer", dims.featurizer.depth),
        last("fused_featurizer", dims.fused_featurizer.unwrap().depth),
    );
    let read: i64 = vs
        .variables()
        .iter()
        .filter(|(n, _)| {
            !(n.starts_with(&dino_last)
                || n.starts_with(&siglip_last)
                || n.ends_with("featurizer.norm.weight")
                || n.ends_with("featurizer.norm.bias")
                || n.contains(".attn_pool."))
        })
        .map(|(n, t)| match n.as_str() {
            "language_model.model.embed_tokens.weight" => 20 * h,
            "language_model.lm_head.weight" => 256 * h,
            _ => t.numel() as i64,
        })
        .sum();
    assert_eq!(c.activated_parameters(20).unwrap() as i64, read);
}

fn tiny_ckpt() -> (tempfile::TempDir, checkpoint::Checkpoint) {
    let dir = tempdir();
    checkpoint::init_random_builtin("tiny", dir.path()).unwrap();
    let ck = load(dir.path(), LoadOptions::default()).unwrap();
    (dir, ck)
}

fn images(b: i64, size: i64, seed: i64) -> Tensor {
    tch::manual_seed(seed);
    Tensor::randint(256, [b, size, size, 3], (Kind::Uint8, Device::Cpu))
}

const INSTR: [&str; 4] = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "turn on the stove",
    "open the top drawer of the cabinet and put the bowl inside",
    "put the cream cheese in the bowl",
];

#[test]
fn save_load_round_trip_sharded_and_bf16() {
    let _g = serial();
    let (_d, ck) = tiny_ckpt();
    assert!(ck.tokenizer.is_some());
    assert!(ck.norm_stats.contains_key("identity"));
    let tok_json = std::fs::read_to_string(ck.dir.join("tokenizer.json")).unwrap();
    // Sharded f32.
    let d2 = tempdir();
    save(
        d2.path(),
        &ck.vs,
        &ck.model.config,
        Some(&tok_json),
        SaveOptions { kind: None, max_shard_bytes: Some(4 << 20) },
    )
    .unwrap();
    assert!(d2.path().join("model.safetensors.index.json").exists());
    let n_shards = std::fs::read_dir(d2.path())
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("model-"))
        .count();
    assert!(n_shards > 1, "expected several shards, got {n_shards}");
    let ck2 = load(d2.path(), LoadOptions::default()).unwrap();
    let (a, b) = (ck.vs.variables(), ck2.vs.variables());
    assert_eq!(a.len(), b.len());
    for (k, v) in &a {
        assert!(v.equal(&b[k]), "{k} differs after round trip");
    }
    // bf16 on disk, loaded as bf16 and as f32.
    let d3 = tempdir();
    save(
        d3.path(),
        &ck.vs,
        &ck.model.config,
        None,
        SaveOptions { kind: Some(Kind::BFloat16), max_shard_bytes: None },
    )
    .unwrap();
    let ckb = load(d3.path(), LoadOptions { device: Device::Cpu, kind: Kind::BFloat16 }).unwrap();
    let ckf = load(d3.path(), LoadOptions::default()).unwrap();
    assert!(ckb.tokenizer.is_none());
    for (k, v) in &a {
        let vb = &ckb.vs.variables()[k];
        assert_eq!(vb.kind(), Kind::BFloat16);
        assert!(vb.equal(&v.to_kind(Kind::BFloat16)), "{k}");
        assert!(ckf.vs.variables()[k].equal(&v.to_kind(Kind::BFloat16).to_kind(Kind::Float)), "{k}");
    }
    // A bf16 model runs (CPU bf16 kernels) and gives nearly the f32 result.
    let pv = preprocess_images(&images(2, 64, 3), 64, true).unwrap();
    let tok = ck.tokenizer.as_ref().unwrap();
    let p = tok.encode_batch(&INSTR[..2], Device::Cpu).unwrap();
    let lf = tch::no_grad(|| ckf.model.forward(&pv, &p.input_ids, Some(&p.attention_mask)).unwrap());
    let lb = tch::no_grad(|| ckb.model.forward(&pv, &p.input_ids, Some(&p.attention_mask)).unwrap());
    assert_eq!(lb.kind(), Kind::Float);
    assert!(max_abs_diff(&lf, &lb) < 0.1);
}

fn err_text<T>(r: anyhow::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn bad_checkpoints_give_documented_errors() {
    let _g = serial();
    let (d, ck) = tiny_ckpt();
    let cfg = ck.model.config.clone();
    let vars = ck.vs.variables();

    // Missing + unexpected + wrong shape: one error listing each.
    let bad = tempdir();
    let mut named: Vec<(String, Tensor)> = vars.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.retain(|(k, _)| k != "projector.fc3.bias");
    for (k, v) in named.iter_mut() {
        if k == "language_model.model.norm.weight" {
            *v = Tensor::zeros([7], (Kind::Float, Device::Cpu));
        }
    }
    named.push((
        "language_model.model.layers.9.mlp.up_proj.weight".into(),
        Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
    ));
    std::fs::write(bad.path().join("config.json"), cfg.to_json_string().unwrap()).unwrap();
    checkpoint::write_safetensors(&bad.path().join("model.safetensors"), &named).unwrap();
    let e = load(bad.path(), LoadOptions::default()).err().unwrap();
    let m = e.downcast_ref::<CheckpointError>().expect("a CheckpointError");
    let CheckpointError::Mismatch { missing, unexpected, wrong_shape } = m;
    assert_eq!(missing, &vec![("projector.fc3.bias".to_string(), vec![128])]);
    assert_eq!(
        unexpected,
        &vec![("language_model.model.layers.9.mlp.up_proj.weight".to_string(), vec![2, 3])]
    );
    assert_eq!(wrong_shape, &vec![("language_model.model.norm.weight".to_string(), vec![128], vec![7])]);
    let msg = format!("{e:#}");
    assert!(
        msg.contains("missing projector.fc3.bias: expected [128]")
            && msg.contains("found [2, 3]")
            && msg.contains("expected [128], found [7]"),
        "{msg}"
    );

    // Config/weights disagreement (a different config) -> wrong shapes, not a panic.
    let mut cfg2 = cfg.clone();
    cfg2.text_config.intermediate_size += 8;
    std::fs::write(bad.path().join("config.json"), cfg2.to_json_string().unwrap()).unwrap();
    std::fs::copy(d.path().join("model.safetensors"), bad.path().join("model.safetensors")).unwrap();
    let msg = err_text(load(bad.path(), LoadOptions::default()));
    assert!(msg.contains("wrong shape language_model.model.layers.0.mlp.gate_proj.weight: expected [352, 128], found [344, 128]"), "{msg}");

    // Truncated file -> error naming the file.
    std::fs::write(bad.path().join("config.json"), cfg.to_json_string().unwrap()).unwrap();
    let full = std::fs::read(d.path().join("model.safetensors")).unwrap();
    std::fs::write(bad.path().join("model.safetensors"), &full[..full.len() / 2]).unwrap();
    let msg = err_text(load(bad.path(), LoadOptions::default()));
    assert!(msg.contains("model.safetensors") && msg.contains("not a valid safetensors file"), "{msg}");
    // Corrupt header.
    let mut corrupt = full.clone();
    for b in &mut corrupt[8..40] {
        *b = b'#';
    }
    std::fs::write(bad.path().join("model.safetensors"), &corrupt).unwrap();
    let msg = err_text(load(bad.path(), LoadOptions::default()));
    assert!(msg.contains("model.safetensors") && msg.contains("not a valid safetensors file"), "{msg}");
    // Empty file.
    std::fs::write(bad.path().join("model.safetensors"), b"").unwrap();
    assert!(err_text(load(bad.path(), LoadOptions::default())).contains("model.safetensors"));

    // Missing shard -> error naming it.
    let sh = tempdir();
    save(sh.path(), &ck.vs, &cfg, None, SaveOptions { kind: None, max_shard_bytes: Some(4 << 20) }).unwrap();
    let gone = sh.path().join("model-00002-of-00004.safetensors");
    let gone = if gone.exists() {
        gone
    } else {
        std::fs::read_dir(sh.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.to_string_lossy().contains("model-00002"))
            .unwrap()
    };
    std::fs::remove_file(&gone).unwrap();
    let msg = err_text(load(sh.path(), LoadOptions::default()));
    assert!(msg.contains(gone.file_name().unwrap().to_str().unwrap()) && msg.contains("missing"), "{msg}");

    // No weights at all, no config.
    let empty = tempdir();
    assert!(err_text(load(empty.path(), LoadOptions::default())).contains("config.json"));
    std::fs::write(empty.path().join("config.json"), cfg.to_json_string().unwrap()).unwrap();
    assert!(err_text(load(empty.path(), LoadOptions::default())).contains("no model.safetensors"));

    // Unknown backbone id in a checkpoint's config.
    let mut v: serde_json::Value = serde_json::from_str(&cfg.to_json_string().unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("vision_config");
    std::fs::write(empty.path().join("config.json"), v.to_string()).unwrap();
    let msg = err_text(load(empty.path(), LoadOptions::default()));
    assert!(msg.contains("unknown vision backbone timm id `tiny_dinov2_reg4`"), "{msg}");
}

#[test]
fn bad_model_inputs_are_errors() {
    let _g = serial();
    let (_d, ck) = tiny_ckpt();
    let m = &ck.model;
    let tok = ck.tokenizer.as_ref().unwrap();
    let p = tok.encode_batch(&INSTR[..2], Device::Cpu).unwrap();
    // Wrong image size / channels / batch.
    let wrong = Tensor::zeros([2, 6, 56, 56], (Kind::Float, Device::Cpu));
    assert!(format!("{:#}", m.forward(&wrong, &p.input_ids, Some(&p.attention_mask)).unwrap_err())
        .contains("[B,3,64,64]"));
    let wrong = Tensor::zeros([2, 3, 64, 64], (Kind::Float, Device::Cpu));
    assert!(format!("{:#}", m.forward(&wrong, &p.input_ids, None).unwrap_err()).contains("[B,6,H,W]"));
    let pv = preprocess_images(&images(3, 64, 1), 64, true).unwrap();
    assert!(format!("{:#}", m.sample(&pv, &p, &SampleOptions::default()).unwrap_err()).contains("batch"));
    assert!(preprocess_images(&Tensor::zeros([2, 64, 64], (Kind::Uint8, Device::Cpu)), 64, true).is_err());
    // Scoring non-action tokens when restricted.
    let pv = preprocess_images(&images(2, 64, 1), 64, true).unwrap();
    let toks = Tensor::from_slice(&[5i64; 14]).view([2, 7]);
    assert!(format!("{:#}", m.score(&pv, &p, &toks, &SampleOptions::default()).unwrap_err())
        .contains("action range"));
}

#[test]
fn preprocess_normalises_and_resizes() {
    let _g = serial();
    let img = images(2, 64, 5);
    let pv = preprocess_images(&img, 64, true).unwrap();
    assert_eq!(pv.size(), vec![2, 6, 64, 64]);
    let x = img.to_kind(Kind::Float).permute([0, 3, 1, 2]) / 255.0;
    let r = (x.get(0).get(0) - 0.484375) / 0.228515625;
    assert!(max_abs_diff(&pv.get(0).get(0), &r) < 1e-6);
    let s = (x.get(1).get(2) - 0.5) / 0.5;
    assert!(max_abs_diff(&pv.get(1).get(5), &s) < 1e-6);
    // Resize path: a constant image stays constant.
    let c = Tensor::full([1, 100, 80, 3], 200, (Kind::Uint8, Device::Cpu));
    let pv = preprocess_images(&c, 64, true).unwrap();
    assert_eq!(pv.size(), vec![1, 6, 64, 64]);
    assert!(
        max_abs_diff(
            &pv.get(0).get(3),
            &Tensor::full([64, 64], (200.0 / 255.0 - 0.5) / 0.5, (Kind::Float, Device::Cpu))
        ) < 1e-6
    );
}

fn to_vec_f(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.flatten(0, -1).to_kind(Kind::Float)).unwrap()
}

#[test]
fn sampling_scoring_and_padding_agree() {
    let _g = serial();
    let (_d, ck) = tiny_ckpt();
    let m = &ck.model;
    let tok = ck.tokenizer.as_ref().unwrap();
    let b = INSTR.len() as i64;
    let pv = preprocess_images(&images(b, 64, 11), 64, true).unwrap();
    let batch = tok.encode_batch(&INSTR, Device::Cpu).unwrap();
    let lens: Vec<usize> = INSTR.iter().map(|s| tok.encode(s).unwrap().len()).collect();
    assert!(lens.iter().min() != lens.iter().max(), "prompts must differ in length: {lens:?}");

    for opts in [
        SampleOptions { temperature: 1.6, ..Default::default() },
        SampleOptions { temperature: 0.0, ..Default::default() },
        SampleOptions { temperature: 1.0, restrict_to_actions: false, action_dim: 7 },
    ] {
        tch::manual_seed(42);
        let s = m.sample(&pv, &batch, &opts).unwrap();
        assert_eq!(s.tokens.size(), vec![b, 7]);
        assert_eq!(s.log_probs.size(), vec![b, 7]);
        assert_eq!(s.entropy.size(), vec![b, 7]);
        assert_eq!(s.hidden.size(), vec![b, 128]);
        if opts.restrict_to_actions {
            let t: Vec<i64> = Vec::try_from(s.tokens.flatten(0, 1)).unwrap();
            assert!(t.iter().all(|&x| (31744..32000).contains(&x)), "{t:?}");
        }
        // Teacher-forced scoring reproduces the sampler's log-probs, entropy and hidden state.
        let sc = m.score(&pv, &batch, &s.tokens, &opts).unwrap();
        assert!(sc.log_probs.requires_grad());
        assert!(
            max_abs_diff(&sc.log_probs, &s.log_probs) <= 1e-5,
            "{opts:?}: {}",
            max_abs_diff(&sc.log_probs, &s.log_probs)
        );
        assert!(max_abs_diff(&sc.entropy, &s.entropy) <= 1e-5);
        assert!(max_abs_diff(&sc.hidden, &s.hidden) <= 1e-5);
        let lp = to_vec_f(&s.log_probs);
        assert!(lp.iter().all(|&x| x <= 0.0 && x.is_finite()));

        // Padded batch == each example alone (unpadded), for sampled tokens and scores.
        for i in 0..b {
            let one = tok.encode_batch(&INSTR[i as usize..i as usize + 1], Device::Cpu).unwrap();
            let pvi = pv.narrow(0, i, 1);
            let si = m.score(&pvi, &one, &s.tokens.narrow(0, i, 1), &opts).unwrap();
            let e = max_abs_diff(&si.log_probs, &s.log_probs.narrow(0, i, 1));
            assert!(e <= 1e-5, "example {i}: padded vs unpadded log-prob diff {e}");
            assert!(max_abs_diff(&si.hidden, &s.hidden.narrow(0, i, 1)) <= 1e-5);
            if opts.temperature <= 0.0 {
                let g = m.sample(&pvi, &one, &opts).unwrap();
                assert!(g.tokens.equal(&s.tokens.narrow(0, i, 1)), "greedy tokens differ for example {i}");
            }
        }
    }

    // Right padding gives the same scores as left padding.
    let ids: Vec<Vec<i64>> = INSTR.iter().map(|s| tok.encode(s).unwrap()).collect();
    let t = ids.iter().map(Vec::len).max().unwrap();
    let mut flat = vec![];
    let mut mask = vec![];
    for r in &ids {
        flat.extend(r.iter().copied().chain(std::iter::repeat_n(32000, t - r.len())));
        mask.extend(std::iter::repeat_n(true, r.len()).chain(std::iter::repeat_n(false, t - r.len())));
    }
    let right = PromptBatch {
        input_ids: Tensor::from_slice(&flat).view([b, t as i64]),
        attention_mask: Tensor::from_slice(&mask).view([b, t as i64]),
    };
    let opts = SampleOptions { temperature: 0.0, ..Default::default() };
    let l = m.sample(&pv, &batch, &opts).unwrap();
    let r = m.sample(&pv, &right, &opts).unwrap();
    assert!(l.tokens.equal(&r.tokens));
    assert!(max_abs_diff(&l.log_probs, &r.log_probs) <= 1e-5);

    // Gradients flow from the score into the weights.
    let sc =
        m.score(&pv, &batch, &l.tokens, &SampleOptions { temperature: 1.0, ..Default::default() }).unwrap();
    sc.log_probs.sum(Kind::Float).backward();
    let g = ck.vs.variables()["language_model.model.layers.0.self_attn.q_proj.weight"].grad();
    assert!(g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0);
    let g = ck.vs.variables()["vision_backbone.featurizer.blocks.0.attn.qkv.weight"].grad();
    assert!(g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0);
}

/// The tiny model is the CPU RL default: a batch-16 prefill must take well under a second.
/// Measured on one intra-op thread: with other processes on the 2 cores, libtorch's spinning
/// worker threads make 2-thread timings erratic (10x), while one thread stays steady (~50 ms).
#[test]
fn lora_training_setup_and_value_head() {
    let _g = serial();
    let (_d, mut ck) = tiny_ckpt();
    let tok = ck.tokenizer.as_ref().unwrap();
    let batch = tok.encode_batch(&INSTR[..2], Device::Cpu).unwrap();
    let pv = preprocess_images(&images(2, 64, 9), 64, true).unwrap();
    let opts = SampleOptions { temperature: 0.0, ..Default::default() };
    let base = ck.model.sample(&pv, &batch, &opts).unwrap();
    ck.vs.freeze();
    let lvs = VarStore::new(Device::Cpu);
    let lora = ck.model.add_lora(&lvs, &openvla::LoraConfig { r: 8, ..Default::default() }).unwrap();
    assert_eq!(lora.modules.len(), 2 * 7);
    assert!(lvs.variables().contains_key("language_model.model.layers.0.self_attn.q_proj.lora_A.weight"));
    // B = 0 at init: the model is unchanged.
    let same = ck.model.sample(&pv, &batch, &opts).unwrap();
    assert!(same.tokens.equal(&base.tokens));
    assert!(max_abs_diff(&same.log_probs, &base.log_probs) < 1e-6);
    // A value head on the sampler's hidden state; gradients reach adapters + head only.
    let hvs = VarStore::new(Device::Cpu);
    let head = openvla::ValueHead::new(&hvs.root(), 128, 64);
    let v = head.forward(&base.hidden);
    assert_eq!(v.size(), vec![2]);
    assert!(max_abs_diff(&v, &v.zeros_like()) == 0.0, "zero-initialised output layer");
    let sc = ck.model.score(&pv, &batch, &base.tokens, &SampleOptions::default()).unwrap();
    let loss = sc.log_probs.sum(Kind::Float) + head.forward(&sc.hidden).sum(Kind::Float);
    loss.backward();
    let gb = lvs.variables()["language_model.model.layers.1.mlp.down_proj.lora_B.weight"].grad();
    assert!(gb.defined() && gb.abs().sum(Kind::Float).double_value(&[]) > 0.0);
    assert!(!ck.vs.variables()["language_model.model.layers.0.self_attn.q_proj.weight"].grad().defined());
    assert!(hvs.variables()["value_head.fc2.weight"].grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    // Tokens -> LIBERO actions with the tiny model's identity statistics.
    let acts = openvla::actions_from_tokens(
        &openvla::ActionTokenizer::openvla(),
        &base.tokens,
        Some(&ck.norm_stats["identity"].action),
        true,
    )
    .unwrap();
    assert_eq!(acts.len(), 2);
    assert!(acts.iter().all(|a| a.len() == 7 && a[..6].iter().all(|x| x.abs() < 1.0) && a[6].abs() <= 1.0));
    // Nothing matches -> error.
    let bad = openvla::LoraConfig { target_modules: vec!["qkv".into()], ..Default::default() };
    assert!(ck.model.add_lora(&VarStore::new(Device::Cpu), &bad).is_err());
}

/// The RL pattern: sample on merged weights, unmerge, update the adapters, re-merge. After each
/// update the merged sampler must equal the adapter path on the same (changed) adapters.
#[test]
fn merged_sampler_follows_adapter_updates() {
    use tch::nn::OptimizerConfig;
    let _g = serial();
    let (_d, mut ck) = tiny_ckpt();
    let tok = ck.tokenizer.as_ref().unwrap();
    let batch = tok.encode_batch(&INSTR[..2], Device::Cpu).unwrap();
    let pv = preprocess_images(&images(2, 64, 4), 64, true).unwrap();
    let greedy = SampleOptions { temperature: 0.0, ..Default::default() };
    ck.vs.freeze();
    let lvs = VarStore::new(Device::Cpu);
    ck.model.add_lora(&lvs, &openvla::LoraConfig { r: 4, ..Default::default() }).unwrap();
    let mut opt = tch::nn::Sgd::default().build(&lvs, 0.5).unwrap();
    let fixed = ck.model.sample(&pv, &batch, &greedy).unwrap().tokens;
    let mut previous: Option<Tensor> = None;
    let base = |ck: &openvla::Checkpoint| {
        let vars = ck.vs.variables();
        vars["language_model.model.layers.0.self_attn.q_proj.weight"].copy()
    };
    for _ in 0..2 {
        let before = base(&ck);
        // An update of the adapters (adapter path active, unmerged).
        let scored = ck.model.score(&pv, &batch, &fixed, &greedy).unwrap();
        opt.zero_grad();
        (-scored.log_probs.sum(Kind::Float)).backward();
        opt.step();
        let adapter = tch::no_grad(|| ck.model.score(&pv, &batch, &fixed, &greedy).unwrap().log_probs);
        ck.model.merge_lora();
        let merged = ck.model.score(&pv, &batch, &fixed, &greedy).unwrap().log_probs;
        let sampled = ck.model.sample(&pv, &batch, &greedy).unwrap();
        ck.model.unmerge_lora();
        // Bit for bit: RL merges and unmerges every iteration, and a resumed run (base weights
        // fresh from disk) must repeat an uninterrupted one exactly.
        assert!(base(&ck).equal(&before), "unmerge must restore the base weight exactly");
        assert!(max_abs_diff(&merged, &adapter) < 1e-4, "merged != adapter path after an update");
        if let Some(p) = &previous {
            assert!(max_abs_diff(&merged, p) > 1e-4, "the update did not reach the merged weights");
        }
        assert_eq!(sampled.tokens.size(), vec![2, 7]);
        previous = Some(merged);
    }
}

/// `sample_from_patches_decoding_with`: the prefill of one model hands its KV cache and hidden
/// state to another for the decode steps and every token's head. With a second copy of the same
/// f32 weights it is `sample_from_patches` exactly; with a bf16 prefill it stays close; and the
/// decoder's head, not the prefill model's, scores all 7 tokens.
#[test]
fn decoding_with_another_model_continues_the_prefill() {
    let _g = serial();
    let (dir, ck) = tiny_ckpt();
    let m = &ck.model;
    let twin = load(dir.path(), LoadOptions::default()).unwrap();
    let tok = ck.tokenizer.as_ref().unwrap();
    let pv = preprocess_images(&images(4, 64, 13), 64, true).unwrap();
    let batch = tok.encode_batch(&INSTR, Device::Cpu).unwrap();
    let patches = tch::no_grad(|| m.patch_embeddings(&pv)).unwrap();
    for opts in [SampleOptions { temperature: 0.0, ..Default::default() }, SampleOptions::default()] {
        tch::manual_seed(7);
        let alone = m.sample_from_patches(&patches, &batch, &opts).unwrap();
        tch::manual_seed(7);
        let handed =
            m.sample_from_patches_decoding_with(&twin.model, &patches, &batch, &opts, None, None).unwrap();
        assert!(alone.tokens.equal(&handed.tokens), "{opts:?}: tokens differ");
        assert!(alone.log_probs.equal(&handed.log_probs), "{opts:?}: log-probs differ");
        assert!(alone.hidden.equal(&handed.hidden));
    }

    // A bf16 prefill, f32 decode: the f32 scorer's log-probs of the same tokens are close.
    let bf16 = load(dir.path(), LoadOptions { kind: Kind::BFloat16, ..LoadOptions::default() }).unwrap();
    let greedy = SampleOptions { temperature: 0.0, ..Default::default() };
    let bf16_patches = tch::no_grad(|| bf16.model.patch_embeddings(&pv)).unwrap();
    let mixed =
        bf16.model.sample_from_patches_decoding_with(m, &bf16_patches, &batch, &greedy, None, None).unwrap();
    assert_eq!(mixed.hidden.kind(), Kind::Float, "the decoder's dtype");
    let scored = m.score_from_patches(&patches, &batch, &mixed.tokens, &greedy).unwrap();
    let gap = max_abs_diff(&scored.log_probs, &mixed.log_probs);
    assert!(gap > 0.0 && gap < 0.3, "bf16 prefill + f32 decode vs the f32 scorer: |Δ log π| = {gap}");

    // A decoder whose action rows of lm_head are zero: every token, the first included, is
    // then scored uniformly over the 256 bins.
    let (start, n) = twin.model.action_token_range();
    tch::no_grad(|| {
        let _ = twin.model.language_model.lm_head.weight.narrow(0, start, n).zero_();
    });
    let flat =
        m.sample_from_patches_decoding_with(&twin.model, &patches, &batch, &greedy, None, None).unwrap();
    let uniform = -(256f64).ln();
    assert!(
        to_vec_f(&flat.log_probs).iter().all(|&lp| (f64::from(lp) - uniform).abs() < 1e-5),
        "log-probs {:?}, expected {uniform} everywhere",
        to_vec_f(&flat.log_probs)
    );
}

/// Tokens drawn at given uniforms (one stream per row, as an evaluation's episodes have) are a
/// function of the row alone: the same with the row alone, in another batch order, or after
/// libtorch's generator moved; other uniforms draw other tokens.
#[test]
fn tokens_drawn_at_given_uniforms_do_not_depend_on_the_batch() {
    let _g = serial();
    let (_d, ck) = tiny_ckpt();
    let m = &ck.model;
    let tok = ck.tokenizer.as_ref().unwrap();
    let b = INSTR.len() as i64;
    let pv = preprocess_images(&images(b, 64, 17), 64, true).unwrap();
    let batch = tok.encode_batch(&INSTR, Device::Cpu).unwrap();
    let patches = tch::no_grad(|| m.patch_embeddings(&pv)).unwrap();
    let opts = SampleOptions::default();
    tch::manual_seed(3);
    let u: Tensor = 1.0 - Tensor::rand([b, 7], (Kind::Float, Device::Cpu));
    let draw = |rows: &[i64], seed: i64| {
        tch::manual_seed(seed);
        let at = Tensor::from_slice(rows);
        let instr: Vec<&str> = rows.iter().map(|&r| INSTR[r as usize]).collect();
        let prompts = tok.encode_batch(&instr, Device::Cpu).unwrap();
        let p = patches.index_select(0, &at);
        m.sample_from_patches_decoding_with(m, &p, &prompts, &opts, Some(&u.index_select(0, &at)), None)
            .unwrap()
    };
    let all = m.sample_from_patches_decoding_with(m, &patches, &batch, &opts, Some(&u), None).unwrap();
    for (rows, seed) in [(vec![2], 1), (vec![3, 1], 2), (vec![3, 2, 1, 0], 9)] {
        let part = draw(&rows, seed);
        for (k, &r) in rows.iter().enumerate() {
            assert!(part.tokens.get(k as i64).equal(&all.tokens.get(r)), "row {r} in batch {rows:?}");
            assert!(max_abs_diff(&part.log_probs.get(k as i64), &all.log_probs.get(r)) <= 1e-5);
        }
    }
    let other = 1.0 - Tensor::rand([b, 7], (Kind::Float, Device::Cpu));
    let moved = m.sample_from_patches_decoding_with(m, &patches, &batch, &opts, Some(&other), None).unwrap();
    assert!(!moved.tokens.equal(&all.tokens), "other uniforms drew the same 28 tokens");
    let bad = Tensor::ones([b, 6], (Kind::Float, Device::Cpu));
    let err = m.sample_from_patches_decoding_with(m, &patches, &batch, &opts, Some(&bad), None).unwrap_err();
    assert!(err.to_string().contains("expected [4, 7]"), "{err}");
}
