//! LIBERO's two ways in, through the real program: an OpenVLA LIBERO fine-tune (a checkpoint
//! folder in that exact layout: sharded bf16 weights, `dataset_statistics.json` with
//! `libero_*_no_noops` keys), and LIBERO's own demonstration files (HDF5, written by
//! envs/tests/libero_fixture.py from real LIBERO steps); and the message when neither is given.
//! Needs `make libero` (as `make test` does).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use openvla::config::{ActionStats, DatasetStats};
use openvla::layers::WeightInit;
use openvla::{ActionTokenizer, OpenVla, OpenVlaConfig, SaveOptions};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};
use trainer::config::TrainConfig;

mod common;

use common::{text, vla_rl};

const SPATIAL: &str =
    "libero_spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate";
const OBJECT: &str = "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket";

/// LIBERO-like statistics (gripper not normalised, as OpenVLA's LIBERO datasets), `shift`ed so
/// that two suites' differ.
fn stats(shift: f64) -> DatasetStats {
    let action = ActionStats {
        q01: [-0.75, -0.86, -0.94, -0.11, -0.16, -0.19, 0.0].map(|v| v + shift).to_vec(),
        q99: [0.94, 0.86, 0.94, 0.14, 0.18, 0.31, 1.0].map(|v| v + shift).to_vec(),
        mask: Some(vec![true, true, true, true, true, true, false]),
        extra: BTreeMap::new(),
    };
    DatasetStats { action, extra: BTreeMap::new() }
}

/// A tiny OpenVLA in the layout of the `openvla-7b-finetuned-libero-*` folders: bf16 weights in
/// shards with `model.safetensors.index.json`, `norm_stats` in config.json (the spatial key) and
/// dataset_statistics.json (both keys).
fn libero_finetune(dir: &Path) -> BTreeMap<String, DatasetStats> {
    let all = BTreeMap::from([
        ("libero_spatial_no_noops".to_string(), stats(0.0)),
        ("libero_object_no_noops".to_string(), stats(0.05)),
    ]);
    let mut config = OpenVlaConfig::builtin("tiny").unwrap();
    config.norm_stats = Some(all.iter().take(1).map(|(k, v)| (k.clone(), v.clone())).collect());
    tch::manual_seed(5);
    let mut vs = VarStore::new(Device::Cpu);
    vs.set_kind(Kind::BFloat16);
    OpenVla::new(&vs.root(), &config, WeightInit::Random).unwrap();
    let tokenizer = openvla::preprocess::build_tokenizer_json();
    let opts = SaveOptions { kind: Some(Kind::BFloat16), max_shard_bytes: Some(4 << 20) };
    openvla::save(dir, &vs, &config, Some(&tokenizer), opts).unwrap();
    std::fs::write(dir.join("dataset_statistics.json"), serde_json::to_string_pretty(&all).unwrap()).unwrap();
    let shards = std::fs::read_dir(dir).unwrap().filter(|e| {
        let name = e.as_ref().unwrap().file_name().to_string_lossy().into_owned();
        name.starts_with("model-") && name.ends_with(".safetensors")
    });
    assert!(shards.count() >= 2, "the fine-tune's weights must be sharded");
    assert!(dir.join("model.safetensors.index.json").is_file());
    all
}

fn config(sets: &[String]) -> TrainConfig {
    TrainConfig::load(None, sets).unwrap()
}

/// Each task's tokens are un-normalised with its own suite's statistics and the gripper
/// post-processed as OpenVLA's LIBERO evaluation (`openvla::actions_from_tokens` with
/// `libero = true`, pinned to upstream's numpy by the parity tests); `model.unnorm_key` makes
/// one key serve every task.
#[test]
fn a_libero_finetune_decodes_each_suite_with_its_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let all = libero_finetune(dir.path());
    let init = format!("model.init={:?}", dir.path().to_str().unwrap());
    let scratch = tempfile::tempdir().unwrap();
    let c = config(std::slice::from_ref(&init));
    let policy = trainer::actors::create(&c, &c.model.init, scratch.path(), Device::Cpu).unwrap();
    // Tokens over the whole bin range, the gripper's at both ends and at the middle.
    let tokens = Tensor::from_slice(&[
        // The lowest id is the top bin: a gripper of ~1 (open), then of ~-1 (below 0: close).
        31744i64, 31800, 31850, 31900, 31950, 31999, 31744, 31999, 31900, 31800, 31760, 31870, 31744, 31999,
        31870, 31871, 31872, 31873, 31874, 31875, 31871,
    ])
    .view([3, 7]);
    let tok = ActionTokenizer::openvla();
    let want = |key: &str| -> Vec<Vec<f64>> {
        openvla::actions_from_tokens(&tok, &tokens, Some(&all[key].action), true).unwrap()
    };
    let close = |got: &[[f32; 7]], want: &[Vec<f64>]| {
        for (g, w) in got.iter().zip(want) {
            for (a, b) in g.iter().zip(w) {
                assert!((f64::from(*a) - b.clamp(-1.0, 1.0)).abs() < 1e-6, "{g:?} vs {w:?}");
            }
        }
    };
    let got = policy.decode_actions(&tokens, &[SPATIAL, OBJECT, SPATIAL]).unwrap();
    let (spatial, object) = (want("libero_spatial_no_noops"), want("libero_object_no_noops"));
    close(&got[0..1], &spatial[0..1]);
    close(&got[1..2], &object[1..2]);
    close(&got[2..3], &spatial[2..3]);
    assert_ne!(spatial[1], object[1], "the two suites' statistics must differ for this test");
    // OpenVLA's 0 = close / 1 = open, binarised and flipped into LIBERO's +1 close / -1 open.
    assert_eq!((got[0][6], got[1][6]), (-1.0, 1.0));
    // One key for every task.
    let c = config(&[init.clone(), "model.unnorm_key=\"libero_object_no_noops\"".into()]);
    let policy = trainer::actors::create(&c, &c.model.init, scratch.path(), Device::Cpu).unwrap();
    close(&policy.decode_actions(&tokens, &[SPATIAL; 3]).unwrap(), &object);
    // A task whose suite the folder lacks is refused, naming the keys and the override.
    let c = config(std::slice::from_ref(&init));
    let policy = trainer::actors::create(&c, &c.model.init, scratch.path(), Device::Cpu).unwrap();
    let goal = "libero_goal/open_the_middle_drawer_of_the_cabinet";
    let err = format!("{:#}", policy.decode_actions(&tokens.narrow(0, 0, 1), &[goal]).unwrap_err());
    assert!(
        err.contains(goal)
            && err.contains("libero_object_no_noops")
            && err.contains("--set model.unnorm_key"),
        "{err}"
    );
}

fn runs_sets(runs: &Path, extra: &[&str]) -> Vec<String> {
    let mut sets = vec![
        format!("runs_dir={:?}", runs.to_str().unwrap()),
        "run_name=\"libero\"".to_string(),
        "env.image_size=64".into(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    sets.iter().flat_map(|s| ["--set".to_string(), s.clone()]).collect()
}

fn args(first: &[&str], runs: &Path, extra: &[&str]) -> Vec<String> {
    first.iter().map(|s| s.to_string()).chain(runs_sets(runs, extra)).collect()
}

/// `--tasks libero_spatial --set model.init=DIR`: no demonstrations, no SFT, the policy is the
/// checkpoint; a multi-suite run whose suites the folder lacks, and a LIBERO run with neither
/// source, fail before anything runs (no run folder), with the commands to type.
#[test]
fn a_libero_run_starts_from_the_checkpoint_or_says_what_to_give_it() {
    let ckpt = tempfile::tempdir().unwrap();
    libero_finetune(ckpt.path());
    let init = format!("model.init={:?}", ckpt.path().to_str().unwrap());
    let runs = tempfile::tempdir().unwrap();
    let run_dir = runs.path().join("libero");

    let out = vla_rl(&args(&["sft", "--tasks", "libero_spatial"], runs.path(), &[&init]));
    assert!(out.status.success(), "{}", text(&out));
    let t = text(&out);
    assert!(t.contains("[1/4] demonstrations: none") && t.contains("[2/4] SFT: none"), "{t}");
    assert!(!run_dir.join("demos").exists() && !run_dir.join("sft").exists(), "{t}");

    let out = vla_rl(&args(&["--tasks", "libero_40"], runs.path(), &[&init]));
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    for part in [
        "task libero_goal/",
        "libero_goal_no_noops",
        "libero_object_no_noops, libero_spatial_no_noops",
        "--set model.unnorm_key=KEY",
    ] {
        assert!(t.contains(part), "{part}: {t}");
    }
    // With one key for all, the same command passes the check (stopped after it by `sft`).
    let out = vla_rl(&args(
        &["sft", "--tasks", "libero_40"],
        runs.path(),
        &[&init, "model.unnorm_key=\"libero_spatial_no_noops\""],
    ));
    assert!(out.status.success(), "{}", text(&out));

    let missing = format!("demos.dir={:?}", runs.path().join("no-demos").to_str().unwrap());
    let dense = "reward.kind=\"rprm_potential\"";
    for (extra, says) in [
        (&[missing.as_str()][..], "no index.json there"),
        (&[init.as_str(), dense][..], "trains the RPRM on demonstrations"),
    ] {
        let out = vla_rl(&args(&["--tasks", "libero_spatial"], runs.path(), extra));
        assert!(!out.status.success() && text(&out).contains(says), "{says}: {}", text(&out));
    }

    let runs = tempfile::tempdir().unwrap();
    for extra in [&[][..], &["sft.steps=0"][..]] {
        let out = vla_rl(&args(&["--tasks", "libero_40"], runs.path(), extra));
        let t = text(&out);
        assert!(!out.status.success(), "{t}");
        for part in [
            "no scripted experts",
            "vla-rl --tasks libero_40 --set model.init=DIR",
            "vla-rl demos import-libero HDF5_FILE_OR_DIR... --out DEMOS --image-size 64",
            "vla-rl --tasks libero_40 --set demos.dir=DEMOS",
        ] {
            assert!(t.contains(part), "{part}: {t}");
        }
        assert!(!runs.path().join("libero").exists(), "nothing may run before the message");
    }
}

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python")
}

/// The fixture's HDF5 files (both layouts, from real LIBERO steps) imported with
/// `vla-rl demos import-libero` into `tmp/demos` at 64 px: (task, files, demos folder).
fn import_fixture(tmp: &Path) -> (String, [String; 2], PathBuf) {
    let fixture = tmp.join("hdf5");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = Command::new(python())
        .arg(root.join("envs/tests/libero_fixture.py"))
        .arg(&fixture)
        .env("MUJOCO_GL", "egl")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let files: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture.join("fixture.json")).unwrap()).unwrap();
    let task = files["task"].as_str().unwrap().to_string();
    let files = ["original", "no_noops"].map(|k| files[k].as_str().unwrap().to_string());
    let demos = tmp.join("demos");
    let out = import(&files, &demos, &["--image-size", "64"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(text(&out).contains("imported 5 episodes"), "{}", text(&out));
    (task, files, demos)
}

fn import(files: &[String], demos: &Path, extra: &[&str]) -> std::process::Output {
    let mut a: Vec<String> = vec!["demos".into(), "import-libero".into()];
    a.extend(files.iter().cloned());
    a.extend(["--out".to_string(), demos.to_str().unwrap().to_string()]);
    a.extend(extra.iter().map(|s| s.to_string()));
    vla_rl(&a)
}

/// `vla-rl demos import-libero` on both of LIBERO's layouts, then SFT on the imported folder:
/// the statistics file is numpy's over the files' actions as h5py reads them, and the SFT
/// policy carries the same statistics.
#[test]
fn imported_libero_demos_have_numpys_statistics_and_train_sft() {
    let tmp = tempfile::tempdir().unwrap();
    let (task, [original, no_noops], demos) = import_fixture(tmp.path());
    let again = import(std::slice::from_ref(&original), &demos, &[]);
    assert!(
        !again.status.success() && text(&again).contains("already holds demonstrations"),
        "{}",
        text(&again)
    );
    // The reference: numpy over every demo's actions, read with h5py.
    let reference = Command::new(python())
        .args(["-c", "import sys, json, h5py, numpy as np\n\
a = np.concatenate([np.asarray(f['data'][k]['actions'], np.float64) for p in sys.argv[1:] \
for f in [h5py.File(p, 'r')] for k in sorted(f['data'], key=lambda k: int(k[5:]))])\n\
print(json.dumps({'q01': np.quantile(a, 0.01, axis=0).tolist(), 'q99': np.quantile(a, 0.99, axis=0).tolist(), \
'mean': a.mean(0).tolist(), 'std': a.std(0).tolist(), 'min': a.min(0).tolist(), 'max': a.max(0).tolist(), 'n': len(a)}))"])
        .args([&original, &no_noops])
        .output()
        .unwrap();
    assert!(reference.status.success(), "{}", text(&reference));
    let want: serde_json::Value = serde_json::from_slice(&reference.stdout).unwrap();
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demos.join("dataset_statistics.json")).unwrap())
            .unwrap();
    let got = &written["vla_rl"]["action"];
    for field in ["q01", "q99", "mean", "std", "min", "max"] {
        let (g, w) = (got[field].as_array().unwrap(), want[field].as_array().unwrap());
        assert_eq!(g.len(), 7, "{field}");
        for (a, b) in g.iter().zip(w) {
            let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
            assert!((a - b).abs() < 1e-6, "{field}: {g:?} vs numpy {w:?}");
        }
    }
    assert_eq!(got["mask"], serde_json::json!([true, true, true, true, true, true, false]));
    assert_eq!(written["vla_rl"]["num_transitions"], want["n"]);
    assert_eq!(written["vla_rl"]["num_trajectories"], 5);

    let runs = tempfile::tempdir().unwrap();
    let demos_set = format!("demos.dir={:?}", demos.to_str().unwrap());
    let out = vla_rl(&args(
        &["sft", "--tasks", &task],
        runs.path(),
        &[&demos_set, "sft.steps=2", "sft.batch_size=4"],
    ));
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("SFT of the openvla actor on 20 steps of 5 demonstrations"),
        "{}",
        text(&out)
    );
    let sft: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(runs.path().join("libero/sft/dataset_statistics.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(sft["vla_rl"]["action"], *got, "SFT trains with the import's statistics");
}

/// The LIBERO RL smoke: the whole main job (SFT, evaluation, 2 PPO iterations of 8 steps on 2
/// envs, evaluation) on real LIBERO from imported demo files, tiny model, with episodes cut at
/// 12 steps (`env.max_episode_steps`; LIBERO's own 220 would make each evaluation minutes).
#[test]
fn the_main_job_runs_on_imported_libero_demos() {
    let tmp = tempfile::tempdir().unwrap();
    let (task, _, demos) = import_fixture(tmp.path());
    let runs = tempfile::tempdir().unwrap();
    let demos_set = format!("demos.dir={:?}", demos.to_str().unwrap());
    // One evaluation episode (12 steps), 2 iterations of 8 steps on 2 envs, the evaluation again.
    let rl = [
        demos_set.as_str(),
        "sft.steps=2",
        "sft.batch_size=4",
        "env.num_envs=2",
        "env.workers=2",
        "env.step_timeout_s=120.0",
        "env.max_episode_steps=12",
        "ppo.iterations=2",
        "ppo.rollout_steps=8",
        "ppo.advantage=\"gae\"",
        "ppo.minibatch_size=8",
        "ppo.critic_warmup_iterations=1",
        "eval.episodes_per_task=1",
    ];
    let out = vla_rl(&args(&["--tasks", &task], runs.path(), &rl));
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(
        t.contains("[1/4] demonstrations: ")
            && t.contains("SFT of the openvla actor")
            && t.contains("it   2/2"),
        "{t}"
    );
    let run_dir = runs.path().join("libero");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 2, "{metrics}");
    for file in ["eval_before.json", "eval_after.json", "results.md", "checkpoints/iter-000002/state.json"] {
        assert!(run_dir.join(file).is_file(), "{file}: {t}");
    }
    let after: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("eval_after.json")).unwrap()).unwrap();
    assert_eq!(after["tasks"][&task]["episodes"], 1, "{after}");
    // The cap ended the episodes: 2 envs x 8 steps per iteration, none longer than 12 steps.
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["env_steps"], 32, "{metrics}");
}
