//! `vla-rl export` end to end: a tiny run with one RL iteration (LoRA), its policy exported
//! through the binary, then
//! - `hf`: reloaded by the project (`actors::create` on the folder), the same greedy actions and
//!   log-probs as the run's policy (f32: identical; bf16: identical to the policy with its
//!   merged weights rounded to bf16), sharded with an index, bf16 on disk, with the tokenizer;
//! - `peft`: loaded by `peft.PeftModel.from_pretrained` onto a transformers `LlamaForCausalLM`
//!   built from the exported SFT base; merged, its logits equal the project's merged Llama's.
mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};

use common::*;
use tch::{Device, Kind, Tensor};
use trainer::actors::{Actor, Draws};
use trainer::config::TrainConfig;

/// The task the tiny run trains on (tests/common), whose statistics the policy decodes with.
const TASK: &str = "tabletop_goal/lift_blue_can";

fn ok(out: Output, what: &str) -> String {
    assert!(out.status.success(), "{what} failed:\n{}", text(&out));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn err(out: Output, what: &str) -> String {
    assert!(!out.status.success(), "{what} should fail, printed {}", text(&out));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn export(run: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["export".to_string(), "--run".into(), run.to_str().unwrap().into()];
    args.extend(extra.iter().map(|s| s.to_string()));
    vla_rl(&args)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shape mismatch");
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double)).abs().max().double_value(&[])
}

/// Greedy action tokens [B, 7] and their log-probs [B].
fn greedy(policy: &mut dyn Actor, images: &Tensor, instructions: &[&str]) -> (Tensor, Tensor) {
    let b = instructions.len();
    let envs: Vec<usize> = (0..b).collect();
    let a = policy.act(images, instructions, &envs, &vec![true; b], 0.0, Draws::Global).unwrap();
    (a.action, a.logp)
}

/// The project's Llama logits [B, T, vocab] on token ids (the parity tests' route).
fn llm_logits(policy: &dyn Actor, ids: &Tensor) -> Tensor {
    let llm = &policy.as_openvla().unwrap().checkpoint.model.language_model;
    let (b, t) = ids.size2().unwrap();
    let pos = Tensor::arange(t, (Kind::Int64, Device::Cpu)).view([1, t]).expand([b, t], false);
    let mask = Tensor::ones([b, t], (Kind::Bool, Device::Cpu));
    tch::no_grad(|| llm.logits(&llm.forward_embeds(&llm.embed(ids), &pos, &mask, None)))
}

/// One RL iteration's adapters barely move (B starts at 0): give every `lora_B` random values
/// so that the adapters change the logits and a wrong export cannot pass.
fn randomise_lora_b(checkpoint: &Path) {
    let path = checkpoint.join("policy.safetensors");
    tch::manual_seed(5);
    let tensors: Vec<(String, Tensor)> = Tensor::read_safetensors(&path)
        .unwrap()
        .into_iter()
        .map(|(n, t)| {
            let t = if n.contains("lora_B") { t.randn_like() * 0.05 } else { t };
            (n, t)
        })
        .collect();
    assert!(tensors.iter().any(|(n, _)| n.contains("lora_B")), "the run has no LoRA adapters");
    Tensor::write_safetensors(&tensors, &path).unwrap();
}

#[test]
fn export_hf_reloads_identically_and_peft_matches_transformers() {
    let runs = tempfile::tempdir().unwrap();
    let mut args = tiny_args_with(runs.path(), "export", 2, 1);
    for s in [
        "ppo.iterations=1",
        "ppo.rollout_steps=8",
        "ppo.critic_warmup_iterations=0",
        "eval.episodes_per_task=1",
    ] {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    ok(vla_rl(&args), "the tiny run");
    let run = runs.path().join("export");
    randomise_lora_b(&run.join("checkpoints/iter-000001"));
    let out = runs.path().join("out");
    let (hf, hf32, sft, peft) = (out.join("hf"), out.join("hf32"), out.join("sft"), out.join("peft"));
    let p = |p: &Path| p.to_str().unwrap().to_string();
    let said = ok(export(&run, &["--out", &p(&hf), "--format", "hf", "--max-shard-mb", "4"]), "export hf");
    assert!(said.contains("exported iter-000001"), "{said}");
    ok(
        export(&run, &["--policy", "1", "--out", &p(&hf32), "--format", "hf", "--dtype", "f32"]),
        "export hf f32",
    );
    ok(
        export(&run, &["--policy", "sft", "--out", &p(&sft), "--format", "hf", "--dtype", "f32"]),
        "export sft",
    );
    ok(export(&run, &["--out", &p(&peft), "--format", "peft"]), "export peft");

    // The folder: shards + index, bf16 weights, statistics, the run's tokenizer.
    let index: serde_json::Value =
        serde_json::from_str(&read(hf.join("model.safetensors.index.json"))).unwrap();
    let shards: std::collections::BTreeSet<&str> =
        index["weight_map"].as_object().unwrap().values().map(|v| v.as_str().unwrap()).collect();
    assert!(shards.len() >= 2, "expected several shards at 4 MB, got {shards:?}");
    for shard in &shards {
        for (name, t) in Tensor::read_safetensors(hf.join(shard)).unwrap() {
            assert_eq!(t.kind(), Kind::BFloat16, "{shard}: {name}");
            assert!(!name.contains("lora"), "{name}: the adapters are merged, not stored");
        }
    }
    assert_eq!(read(hf.join("tokenizer.json")), read(run.join("sft/tokenizer.json")));
    let stats: serde_json::Value = serde_json::from_str(&read(hf.join("dataset_statistics.json"))).unwrap();
    assert!(stats["vla_rl"]["action"]["q01"].is_array(), "{stats}");

    let config = TrainConfig::load(Some(&run.join("config.toml")), &[]).unwrap();
    let (mut policy, label) = trainer::run::load_policy(&config, &run, "latest", &[], Device::Cpu).unwrap();
    assert_eq!(label, "iter-000001");
    tch::manual_seed(9);
    let images = Tensor::randint(256, [4, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let instructions =
        ["lift the blue can", "open the drawer", "lift the blue can", "put the bowl on the plate"];
    let (tokens, logp) = greedy(&mut *policy, &images, &instructions);
    let scratch = runs.path().join("scratch");

    // f32: the same policy, bit for bit.
    let mut reloaded = trainer::actors::create(&config, &p(&hf32), &scratch, Device::Cpu).unwrap();
    let (t2, l2) = greedy(&mut *reloaded, &images, &instructions);
    assert_eq!(
        Vec::<i64>::try_from(t2.flatten(0, 1)).unwrap(),
        Vec::<i64>::try_from(tokens.flatten(0, 1)).unwrap()
    );
    assert_eq!(max_abs_diff(&l2, &logp), 0.0, "f32 export: log-probs differ");
    let tasks = [TASK; 4];
    assert_eq!(
        reloaded.decode_actions(&t2, &tasks).unwrap(),
        policy.decode_actions(&tokens, &tasks).unwrap()
    );

    // PEFT: transformers Llama from the exported SFT base + the adapter, merged by peft.
    let sft_policy = trainer::run::load_policy(&config, &run, "sft", &[], Device::Cpu).unwrap().0;
    tch::manual_seed(10);
    let ids = Tensor::randint_low(3, 32000, [2, 9], (Kind::Int64, Device::Cpu));
    let _ = ids.narrow(1, 0, 1).fill_(1);
    let ids_file = out.join("ids.safetensors");
    Tensor::write_safetensors(&[("input_ids", &ids)], &ids_file).unwrap();
    let ref_file = out.join("peft_ref.safetensors");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/py/peft_export_ref.py");
    let py =
        Command::new(python()).arg(script).args([p(&sft), p(&peft), p(&ids_file), p(&ref_file)]).output();
    ok(py.expect("running python"), "peft_export_ref.py");
    let r: BTreeMap<String, Tensor> = Tensor::read_safetensors(&ref_file).unwrap().into_iter().collect();
    let ours = llm_logits(&*policy, &ids);
    let merged = max_abs_diff(&ours, &r["merged_logits"]);
    assert!(merged <= 1e-4, "peft-merged logits differ from the project's by {merged}");
    let e = max_abs_diff(&ours, &r["peft_logits"]);
    assert!(e <= 1e-4, "peft (unmerged) logits differ from the project's by {e}");
    let e = max_abs_diff(&llm_logits(&*sft_policy, &ids), &r["base_logits"]);
    assert!(e <= 1e-4, "the transformers base differs from the project's SFT Llama by {e}");
    let moved = max_abs_diff(&r["merged_logits"], &r["base_logits"]);
    assert!(moved > 1e-2, "the adapter must change the logits (max change {moved})");
    eprintln!("peft: merged logits agree to {merged:e}; the adapter moves them by up to {moved:.3}");
    // The project reads the Llama-keyed adapter back onto the SFT base.
    let mut base = openvla::load(&sft, openvla::LoadOptions::default()).unwrap();
    let lvs = tch::nn::VarStore::new(Device::Cpu);
    let lora = openvla::import_peft(&peft, &mut base.model, &lvs).unwrap();
    assert_eq!(lora.modules.len(), 2 * 7 + 1, "7 linears per layer and the LM head");
    let llm = &base.model.language_model;
    let (b, t) = ids.size2().unwrap();
    let pos = Tensor::arange(t, (Kind::Int64, Device::Cpu)).view([1, t]).expand([b, t], false);
    let mask = Tensor::ones([b, t], (Kind::Bool, Device::Cpu));
    let imported = tch::no_grad(|| llm.logits(&llm.forward_embeds(&llm.embed(&ids), &pos, &mask, None)));
    let e = max_abs_diff(&imported, &ours);
    assert!(e <= 1e-4, "import_peft of the export differs from the policy by {e}");

    // bf16: the policy with its merged weights rounded to bf16, exactly.
    let mut reloaded = trainer::actors::create(&config, &p(&hf), &scratch, Device::Cpu).unwrap();
    let (t3, l3) = greedy(&mut *reloaded, &images, &instructions);
    let same = Vec::<i64>::try_from(t3.flatten(0, 1)).unwrap()
        == Vec::<i64>::try_from(tokens.flatten(0, 1)).unwrap();
    eprintln!("bf16 export: greedy tokens {} the f32 policy's", if same { "equal" } else { "differ from" });
    tch::no_grad(|| {
        for (_, mut t) in policy.as_openvla().unwrap().checkpoint.vs.variables() {
            let rounded = t.to_kind(Kind::BFloat16).to_kind(Kind::Float);
            t.copy_(&rounded);
        }
    });
    let (t4, l4) = greedy(&mut *policy, &images, &instructions);
    assert_eq!(
        Vec::<i64>::try_from(t3.flatten(0, 1)).unwrap(),
        Vec::<i64>::try_from(t4.flatten(0, 1)).unwrap()
    );
    assert_eq!(max_abs_diff(&l3, &l4), 0.0, "bf16 export: log-probs differ from the rounded policy's");

    // What cannot be exported, and a folder that is not empty.
    let e = err(
        export(&run, &["--policy", "sft", "--out", &p(&out.join("x")), "--format", "peft"]),
        "peft of sft",
    );
    assert!(e.contains("has no LoRA adapters") && e.contains("--format hf"), "{e}");
    let e = err(export(&run, &["--policy", "7", "--out", &p(&out.join("x")), "--format", "hf"]), "policy 7");
    assert!(e.contains("no RL checkpoint") && e.contains("iter-000001"), "{e}");
    let e = err(export(&run, &["--out", &p(&hf), "--format", "hf"]), "non-empty out");
    assert!(e.contains("is not empty") && e.contains("--force"), "{e}");
    let e = err(export(runs.path(), &["--out", &p(&out.join("x")), "--format", "hf"]), "not a run");
    assert!(e.contains("no config.toml"), "{e}");
}

/// HyperVLA exports its own checkpoint folder (docs/HYPERVLA.md), which reloads as the run's
/// RL policy: the same greedy actions. It has no adapters to export as PEFT.
#[test]
fn export_hypervla_writes_its_own_folder_and_refuses_peft() {
    let runs = tempfile::tempdir().unwrap();
    let mut args = tiny_args_with(runs.path(), "hyper", 2, 1);
    for s in [
        "model.actor=\"hypervla\"",
        "ppo.iterations=1",
        "ppo.rollout_steps=8",
        "ppo.critic_warmup_iterations=0",
        "eval.episodes_per_task=1",
    ] {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    ok(vla_rl(&args), "the tiny HyperVLA run");
    let run = runs.path().join("hyper");
    let out = runs.path().join("out");
    let p = |p: &Path| p.to_str().unwrap().to_string();
    ok(export(&run, &["--out", &p(&out), "--format", "hf"]), "export hypervla");
    let mut files: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(files, ["config.json", "model.safetensors", "tokenizer.json"]);
    let config = TrainConfig::load(Some(&run.join("config.toml")), &[]).unwrap();
    let (mut policy, _) = trainer::run::load_policy(&config, &run, "latest", &[], Device::Cpu).unwrap();
    let mut reloaded =
        trainer::actors::create(&config, &p(&out), &runs.path().join("scratch"), Device::Cpu).unwrap();
    tch::manual_seed(9);
    let images = Tensor::randint(256, [2, 64, 64, 3], (Kind::Uint8, Device::Cpu));
    let instructions = ["lift the blue can", "open the drawer"];
    let (a, _) = greedy(&mut *policy, &images, &instructions);
    let (b, _) = greedy(&mut *reloaded, &images, &instructions);
    let tasks = [TASK; 2];
    assert_eq!(policy.decode_actions(&a, &tasks).unwrap(), reloaded.decode_actions(&b, &tasks).unwrap());
    let e = err(export(&run, &["--out", &p(&runs.path().join("x")), "--format", "peft"]), "peft of hypervla");
    assert!(e.contains("HyperVLA policy has no LoRA adapters"), "{e}");
}
