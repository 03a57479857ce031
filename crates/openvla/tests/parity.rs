//! Parity against Python references (timm ViTs, transformers Llama, their composition) at small
//! random dimensions, f32, loaded through the library's normal checkpoint loader.
mod common;

use common::*;
use openvla::checkpoint::{load, LoadOptions};
use openvla::{ActionTokenizer, PromptBatch, SampleOptions};
use tch::{Device, Kind, Tensor};

const TOL: f64 = 1e-4;

fn check(kv_heads: i64) {
    let dir = tempdir();
    let d = dir.path().to_str().unwrap();
    run_py("make_reference.py", &[d, "--kv-heads", &kv_heads.to_string(), "--seed", &kv_heads.to_string()]);
    let r = read_tensors(&dir.path().join("ref.safetensors"));
    let ck = load(dir.path(), LoadOptions::default()).expect("loading the reference checkpoint");
    let m = &ck.model;
    assert_eq!(m.config.text_config.kv_heads(), kv_heads);
    let pv = &r["pixel_values"];
    let ids = &r["input_ids"];
    tch::no_grad(|| {
        // Vision towers.
        let fd = m.vision_backbone.featurizer.forward_features(&pv.narrow(1, 0, 3)).unwrap();
        let fs = m
            .vision_backbone
            .fused_featurizer
            .as_ref()
            .unwrap()
            .forward_features(&pv.narrow(1, 3, 3))
            .unwrap();
        let e = max_abs_diff(&fd, &r["dino_features"]);
        assert!(e <= TOL, "DINOv2 features differ by {e}");
        let e = max_abs_diff(&fs, &r["siglip_features"]);
        assert!(e <= TOL, "SigLIP features differ by {e}");

        // LLM alone on token ids.
        let (b, t) = ids.size2().unwrap();
        let llm = &m.language_model;
        let pos = Tensor::arange(t, (Kind::Int64, Device::Cpu)).view([1, t]).expand([b, t], false);
        let mask = Tensor::ones([b, t], (Kind::Bool, Device::Cpu));
        let h = llm.forward_embeds(&llm.embed(ids), &pos, &mask, None);
        let e = max_abs_diff(&llm.logits(&h), &r["llm_logits"]);
        assert!(e <= TOL, "Llama logits differ by {e} (kv_heads {kv_heads})");

        // Full model.
        let logits = m.forward(pv, ids, None).unwrap();
        let e = max_abs_diff(&logits, &r["logits"]);
        assert!(e <= TOL, "OpenVLA logits differ by {e}");
        eprintln!(
            "kv {kv_heads}: full logits max diff {e:e}, ref logits std {}",
            r["logits"].std(true).double_value(&[])
        );
    });

    // Greedy generation through the cached sampler, full vocabulary and action-restricted.
    let prompts =
        PromptBatch { input_ids: ids.shallow_clone(), attention_mask: ids.ones_like().to_kind(Kind::Bool) };
    let full = m
        .sample(pv, &prompts, &SampleOptions { temperature: 0.0, restrict_to_actions: false, action_dim: 7 })
        .unwrap();
    assert_eq!(
        Vec::<i64>::try_from(full.tokens.flatten(0, 1)).unwrap(),
        Vec::<i64>::try_from(r["greedy_full"].flatten(0, 1)).unwrap()
    );
    let act = m.sample(pv, &prompts, &SampleOptions { temperature: 0.0, ..Default::default() }).unwrap();
    let toks: Vec<i64> = Vec::try_from(act.tokens.flatten(0, 1)).unwrap();
    assert_eq!(toks, Vec::<i64>::try_from(r["greedy_actions"].flatten(0, 1)).unwrap());
    eprintln!("greedy actions {toks:?}, full {:?}", Vec::<i64>::try_from(full.tokens.flatten(0, 1)).unwrap());
    let decoded = ActionTokenizer::openvla().decode(&toks);
    let want: Vec<f64> = Vec::try_from(r["decoded_actions"].flatten(0, 1)).unwrap();
    assert_eq!(decoded, want, "decoded actions differ");
}

#[test]
fn parity_mha() {
    check(4);
}

#[test]
fn parity_gqa() {
    check(2);
}

/// The parity check can fail: perturbing one loaded weight breaks the logits comparison.
#[test]
fn parity_detects_a_wrong_weight() {
    let dir = tempdir();
    let d = dir.path().to_str().unwrap();
    run_py("make_reference.py", &[d, "--kv-heads", "4", "--seed", "7"]);
    let r = read_tensors(&dir.path().join("ref.safetensors"));
    let ck = load(dir.path(), LoadOptions::default()).unwrap();
    let w = ck.vs.variables()["language_model.model.layers.1.mlp.down_proj.weight"].shallow_clone();
    tch::no_grad(|| {
        let _ = w.get(0).get(0).fill_(1.0);
        let logits = ck.model.forward(&r["pixel_values"], &r["input_ids"], None).unwrap();
        assert!(max_abs_diff(&logits, &r["logits"]) > TOL);
    });
}

/// Action tokenizer, un-normalisation and gripper vs a numpy port of the reference code.
#[test]
fn action_tokenizer_matches_numpy_reference() {
    use openvla::config::ActionStats;
    let at = ActionTokenizer::openvla();
    let mut values: Vec<f64> = vec![-2.0, -1.0, -0.0, 0.0, 1.0, 2.0, 1e-300, -1e-300, f64::EPSILON];
    // Every bin edge and its float neighbours (np.digitize's right=False edge semantics).
    for &b in &at.bins {
        values.extend([b, f64::from_bits(b.to_bits() + 1), f64::from_bits(b.to_bits() - 1)]);
    }
    tch::manual_seed(1);
    values
        .extend(Vec::<f64>::try_from(Tensor::rand([5000], (Kind::Double, Device::Cpu)) * 3.0 - 1.5).unwrap());
    values.extend(
        Vec::<f32>::try_from(Tensor::rand([2000], (Kind::Float, Device::Cpu)) * 2.0 - 1.0)
            .unwrap()
            .iter()
            .map(|&v| v as f64),
    );
    let tokens: Vec<i64> = (31600..32064).chain([0, 1, 29871]).collect();
    let actions: Vec<Vec<f64>> = (0..64)
        .map(|i| {
            let mut a: Vec<f64> = (0..7).map(|j| ((i * 7 + j) as f64 * 0.37).sin()).collect();
            a[6] = [0.0, 0.5, 1.0, 0.25, 0.75, 0.5000001, 0.4999999, 0.999][i % 8];
            a
        })
        .collect();
    let stats = ActionStats {
        q01: vec![-0.0287, -0.0417, -0.0260, -0.0809, -0.0928, -0.2071, 0.0],
        q99: vec![0.0283, 0.0408, 0.0401, 0.0819, 0.0779, 0.2038, 1.0],
        mask: Some(vec![true, true, true, true, true, true, false]),
        extra: Default::default(),
    };
    let dir = tempdir();
    let inp = dir.path().join("in.json");
    let out = dir.path().join("out.json");
    let j = serde_json::json!({"values": values, "tokens": tokens, "actions": actions,
        "stats": {"q01": stats.q01, "q99": stats.q99, "mask": stats.mask}});
    std::fs::write(&inp, j.to_string()).unwrap();
    run_py("action_tokenizer_ref.py", &[inp.to_str().unwrap(), out.to_str().unwrap()]);
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let want_enc: Vec<i64> = serde_json::from_value(r["encoded"].clone()).unwrap();
    let got_enc = at.encode(&values);
    for (i, (g, w)) in got_enc.iter().zip(&want_enc).enumerate() {
        assert_eq!(g, w, "encode({:e}) = {g}, reference {w}", values[i]);
    }
    assert_eq!(got_enc.len(), want_enc.len());
    let f = |v: &serde_json::Value| -> Vec<f64> {
        serde_json::from_value::<Vec<u64>>(v.clone()).unwrap().into_iter().map(f64::from_bits).collect()
    };
    let f2 = |v: &serde_json::Value| -> Vec<Vec<f64>> { v.as_array().unwrap().iter().map(f).collect() };
    assert_eq!(at.decode(&tokens), f(&r["decoded"]));
    let want_un = f2(&r["unnormalized"]);
    let want_gr = f2(&r["gripper"]);
    for (i, a) in actions.iter().enumerate() {
        assert_eq!(openvla::unnormalize(a, &stats).unwrap(), want_un[i]);
        let mut g = a.clone();
        openvla::libero_gripper(&mut g);
        assert_eq!(g, want_gr[i]);
    }
    // Missing mask = all dimensions un-normalised.
    let no_mask = ActionStats { mask: None, ..stats.clone() };
    let u = openvla::unnormalize(&[1.0; 7], &no_mask).unwrap();
    for (a, b) in u.iter().zip(&no_mask.q99) {
        assert!((a - b).abs() < 1e-12, "{u:?}");
    }
    // Round trip token -> centre -> token; 31744 (only a == 1.0 exactly) decodes to the top
    // centre like 31745 (the reference clips the index to 254).
    for t in 31745..32000 {
        assert_eq!(at.encode(&at.decode(&[t])), vec![t]);
    }
    assert_eq!(at.decode(&[31744]), at.decode(&[31745]));
    assert_eq!(at.encode(&[1.0]), vec![31744]);
    assert_eq!(at.encode(&[-1.0]), vec![31999]);
}

/// Rust prompt ids (tokenizers crate) == Python `tokenizers` on the locally built tokenizer.json.
#[test]
fn prompt_tokenization_matches_python() {
    let dir = tempdir();
    let tok_path = dir.path().join("tokenizer.json");
    std::fs::write(&tok_path, openvla::preprocess::build_tokenizer_json()).unwrap();
    let instructions = vec![
        "pick up the black bowl between the plate and the ramekin and place it on the plate",
        "Open the top drawer of the cabinet",
        "put both the alphabet soup and the tomato sauce in the basket",
        "turn on the stove",
        "PUT THE WINE BOTTLE ON TOP OF THE CABINET",
        "stack the zebra-striped mug (left) onto 3 plates, quickly!",
        "déplacer la tasse \u{2603} vers le four",
        "",
    ];
    let inp = dir.path().join("inst.json");
    let out = dir.path().join("ids.json");
    std::fs::write(&inp, serde_json::to_string(&instructions).unwrap()).unwrap();
    run_py("tokenize_ref.py", &[tok_path.to_str().unwrap(), inp.to_str().unwrap(), out.to_str().unwrap()]);
    let want: Vec<Vec<i64>> = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let tok = openvla::PromptTokenizer::from_file(&tok_path).unwrap();
    for (inst, w) in instructions.iter().zip(&want) {
        let got = tok.encode(inst).unwrap();
        assert_eq!(&got, w, "prompt ids for {inst:?}");
        assert_eq!(got[0], 1);
        assert_eq!(*got.last().unwrap(), 29871);
        assert!(got.contains(&13), "newline is byte-fallback <0x0A> = 13");
        assert!(got.iter().all(|&i| i < 31744), "text never produces action tokens");
    }
    // Left padding with <PAD> = 32000.
    let batch = tok.encode_batch(&instructions[..3], Device::Cpu).unwrap();
    let (b, t) = batch.input_ids.size2().unwrap();
    assert_eq!(b, 3);
    assert_eq!(t as usize, want[..3].iter().map(Vec::len).max().unwrap());
    let row3: Vec<i64> = Vec::try_from(batch.input_ids.get(2)).unwrap();
    let pad = t as usize - want[2].len();
    assert!(row3[..pad].iter().all(|&i| i == 32000));
    assert_eq!(&row3[pad..], &want[2][..]);
}

/// LoRA vs peft: importing a PEFT adapter reproduces peft's logits; merge/unmerge; export
/// round trip with PEFT key names.
#[test]
fn lora_matches_peft() {
    let dir = tempdir();
    let d = dir.path().join("ckpt");
    let l = dir.path().join("lora");
    run_py(
        "make_reference.py",
        &[d.to_str().unwrap(), "--kv-heads", "2", "--seed", "3", "--lora", l.to_str().unwrap()],
    );
    let r = read_tensors(&d.join("ref.safetensors"));
    let want = read_tensors(&l.join("ref.safetensors"))["lora_logits"].shallow_clone();
    let mut ck = load(&d, LoadOptions::default()).unwrap();
    let lvs = tch::nn::VarStore::new(Device::Cpu);
    let lora = openvla::import_peft(&l, &mut ck.model, &lvs).unwrap();
    assert_eq!(lora.modules.len(), 2 * 7);
    assert_eq!(lora.config.scaling(), 2.0);
    let logits =
        |m: &openvla::OpenVla| tch::no_grad(|| m.forward(&r["pixel_values"], &r["input_ids"], None).unwrap());
    let e = max_abs_diff(&logits(&ck.model), &want);
    assert!(e <= TOL, "LoRA logits differ from peft by {e}");
    assert!(max_abs_diff(&want, &r["logits"]) > 1e-2, "the adapter must change the logits");
    let w_name = "language_model.model.layers.0.self_attn.q_proj.weight";
    let w0 = ck.vs.variables()[w_name].copy();
    ck.model.merge_lora();
    assert!(max_abs_diff(&ck.vs.variables()[w_name], &w0) > 1e-3, "merge changes the base weight");
    let e = max_abs_diff(&logits(&ck.model), &want);
    assert!(e <= TOL, "merged LoRA logits differ by {e}");
    ck.model.unmerge_lora();
    assert!(max_abs_diff(&ck.vs.variables()[w_name], &w0) < 1e-6, "unmerge restores the base weight");
    let e = max_abs_diff(&logits(&ck.model), &want);
    assert!(e <= TOL, "unmerged (adapter active) logits differ by {e}");

    // Export, compare key names with peft's, re-import into a fresh model.
    let out = dir.path().join("exported");
    openvla::export_peft(&out, &lvs, &lora, "test", openvla::PeftBase::OpenVla, None).unwrap();
    let keys = |p: &std::path::Path| {
        let mut k: Vec<String> = Tensor::read_safetensors(p).unwrap().into_iter().map(|(n, _)| n).collect();
        k.sort();
        k
    };
    assert_eq!(keys(&out.join("adapter_model.safetensors")), keys(&l.join("adapter_model.safetensors")));
    let mut ck2 = load(&d, LoadOptions::default()).unwrap();
    let lvs2 = tch::nn::VarStore::new(Device::Cpu);
    openvla::import_peft(&out, &mut ck2.model, &lvs2).unwrap();
    let e = max_abs_diff(&logits(&ck2.model), &want);
    assert!(e <= TOL, "re-imported LoRA logits differ by {e}");
    // Without adapters: the base model again.
    ck2.model.remove_lora();
    let e = max_abs_diff(&logits(&ck2.model), &r["logits"]);
    assert!(e <= TOL, "base logits after remove_lora differ by {e}");
}

/// Resizing uint8 images agrees with PIL's BICUBIC resize to within one grey level.
#[test]
fn image_resize_matches_pil() {
    let dir = tempdir();
    tch::manual_seed(4);
    // Smooth-ish content plus noise, non-square, up- and down-sampling.
    for (h, w, s) in [(100i64, 80i64, 64i64), (256, 256, 224), (40, 50, 64)] {
        let base = Tensor::rand([1, 3, h / 4 + 1, w / 4 + 1], (Kind::Float, Device::Cpu))
            .upsample_bilinear2d([h, w], false, None, None);
        let img = ((base * 200.0 + Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu)) * 55.0)
            .clamp(0.0, 255.0))
        .to_kind(Kind::Uint8)
        .permute([0, 2, 3, 1])
        .contiguous();
        let inp = dir.path().join("img.safetensors");
        let out = dir.path().join("out.safetensors");
        Tensor::write_safetensors(&[("images", &img)], &inp).unwrap();
        run_py("resize_ref.py", &[inp.to_str().unwrap(), out.to_str().unwrap(), &s.to_string()]);
        let pil = read_tensors(&out)["resized"].shallow_clone();
        let want = openvla::preprocess_images(&pil, s, true).unwrap();
        let got = openvla::preprocess_images(&img, s, true).unwrap();
        // One grey level in SigLIP units is (1/255)/0.5; in DINO units at most (1/255)/0.2236.
        let e = max_abs_diff(&got, &want);
        assert!(e <= 1.0 / 255.0 / 0.2236 + 1e-6, "{h}x{w}->{s}: {e}");
    }
}
