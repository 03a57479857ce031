//! The main job through the real program on a tiny budget: the overlapped rollout, the dense
//! reward, the HyperVLA actor (with an exact resume), the argument order; bad input gives one
//! clear error each. A run killed in the middle of RL and resumed: tests/reliability.rs.

use std::path::Path;

mod common;

use common::{has_entry, kill_when, read, spawn, text, tiny_args_with, vla_rl};

/// The tiny run with 2 envs in 1 worker.
fn tiny_args(runs: &Path, run_name: &str) -> Vec<String> {
    tiny_args_with(runs, run_name, 2, 1)
}

/// The overlapped rollout does the same bookkeeping as the sequential one: greedy actions
/// (temperature 0, so the two schedules' sampler batches cannot differ by random draws) give the
/// same episodes, successes and env steps, iteration by iteration, and the same value loss up to
/// float rounding. (With the tiny run's near-constant critic, the value loss would not notice
/// values swapped between envs of a block; the episode bookkeeping is what this pins down.)
#[test]
fn overlapped_and_sequential_rollouts_record_the_same_episodes() {
    let runs = tempfile::tempdir().unwrap();
    let fields = |name: &str, overlap: bool| {
        let mut args = tiny_args_with(runs.path(), name, 4, 2);
        for set in ["ppo.temperature=0.0", "ppo.iterations=2", "eval.episodes_per_task=1"] {
            args.extend(["--set".into(), set.into()]);
        }
        args.extend(["--set".into(), format!("env.overlap={overlap}")]);
        let out = vla_rl(&args);
        assert!(out.status.success(), "overlap={overlap} failed:\n{}", text(&out));
        read(runs.path().join(name).join("metrics.jsonl"))
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                let same = (
                    v["iteration"].clone(),
                    v["env_steps"].clone(),
                    v["episodes"].clone(),
                    v["success_rate"].clone(),
                );
                (same, v["value_loss"].as_f64().unwrap())
            })
            .collect::<Vec<_>>()
    };
    let overlapped = fields("overlapped", true);
    let sequential = fields("sequential", false);
    assert_eq!(overlapped.len(), 2);
    for ((o, o_value), (s, s_value)) in overlapped.iter().zip(&sequential) {
        assert_eq!(o, s);
        let tolerance = 1e-3 * s_value.abs().max(1e-6);
        assert!((o_value - s_value).abs() <= tolerance, "value loss {o_value} vs {s_value}");
    }
}

#[test]
fn bad_input_gives_one_clear_error_each() {
    let runs = tempfile::tempdir().unwrap();
    let mut unknown_task = tiny_args(runs.path(), "bad");
    unknown_task.extend(["--tasks".into(), "tabletop_goal/fly_to_the_moon".into()]);
    let out = vla_rl(&unknown_task);
    assert!(!out.status.success());
    assert!(text(&out).contains("fly_to_the_moon") && text(&out).contains("tabletop_goal"), "{}", text(&out));

    let mut wrong_field = tiny_args(runs.path(), "bad");
    wrong_field.extend(["--set".into(), "ppo.clip_lo=0.1".into()]);
    let out = vla_rl(&wrong_field);
    assert!(!out.status.success());
    assert!(text(&out).contains("clip_lo"), "{}", text(&out));

    let mut vision_hypervla = tiny_args(runs.path(), "bad");
    vision_hypervla
        .extend(["--set", "vision.steps=2", "--set", "model.actor=\"hypervla\""].map(String::from));
    let out = vla_rl(&vision_hypervla);
    assert!(!out.status.success());
    assert!(text(&out).contains("vision.steps") && text(&out).contains("hypervla"), "{}", text(&out));

    let not_a_checkpoint = tempfile::tempdir().unwrap();
    std::fs::write(not_a_checkpoint.path().join("notes.txt"), "hello").unwrap();
    let mut bad_init = tiny_args(runs.path(), "bad");
    bad_init.extend(["--set".into(), format!("model.init={:?}", not_a_checkpoint.path().to_str().unwrap())]);
    let out = vla_rl(&bad_init);
    assert!(!out.status.success());
    let msg = text(&out);
    assert!(msg.contains(not_a_checkpoint.path().to_str().unwrap()), "{msg}");
}

/// `reward.kind = "rprm_potential"`: the main job records the SFT policy's episodes, trains and
/// validates an RPRM, and the rollout adds its shaping to the rewards. Killed while the RPRM
/// trains, the rerun keeps the recorded episodes and trains the model again.
#[test]
fn the_dense_reward_trains_an_rprm_and_shapes_the_rewards() {
    let runs = tempfile::tempdir().unwrap();
    let mut args = tiny_args(runs.path(), "dense");
    for set in [
        "ppo.iterations=2",
        "reward.kind=\"rprm_potential\"",
        "reward.coef=0.5",
        "rprm.train.steps=10",
        "rprm.train.rollout_episodes=4",
        "rprm.train.val_every=2",
    ] {
        args.extend(["--set".into(), set.into()]);
    }
    let dir = runs.path().join("dense");
    kill_when(spawn(&args), "the RPRM's training", || has_entry(&dir.join("rprm"), ".tmp-model"));
    assert!(dir.join("rprm/rollouts/index.json").is_file() && !dir.join("rprm/model").exists());
    let out = vla_rl(&args);
    assert!(out.status.success(), "dense-reward run failed:\n{}", text(&out));
    let rollouts = read(dir.join("rprm/rollouts/index.json"));
    assert_eq!(rollouts.matches("\"path\"").count(), 4, "{rollouts}");
    for file in ["rprm.json", "progress_head.safetensors", "validation.json", "validation.png", "config.json"]
    {
        assert!(dir.join("rprm/model").join(file).is_file(), "rprm/model/{file} missing");
    }
    assert!(text(&out).contains("Spearman vs label"), "{}", text(&out));
    let metrics = read(dir.join("metrics.jsonl"));
    let shaping: Vec<f64> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["shaping_per_step"].as_f64().unwrap())
        .collect();
    assert_eq!(shaping.len(), 2);
    assert!(
        shaping.iter().all(|s| s.is_finite() && *s != 0.0),
        "no shaping reached the rewards: {shaping:?}"
    );
}

/// `--actor hypervla`: the same main job (SFT, evaluation, PPO with checkpoints) with the
/// HyperVLA actor; a run stopped after 1 iteration and resumed to 2 repeats the 2-iteration
/// run exactly (the per-episode policy cache holds nothing a checkpoint would miss). With 2
/// workers, so the overlapped rollout acts on two env blocks, each reading its own envs' cached
/// policies.
#[test]
fn the_hypervla_actor_trains_end_to_end_and_resumes_exactly() {
    let runs = tempfile::tempdir().unwrap();
    let hyper = |name: &str, extra: &[&str]| {
        let mut args = tiny_args_with(runs.path(), name, 4, 2);
        args.extend(["--actor".into(), "hypervla".into()]);
        for set in extra {
            args.extend(["--set".into(), set.to_string()]);
        }
        args
    };
    let whole = vla_rl(&hyper("whole", &["ppo.iterations=2"]));
    assert!(whole.status.success(), "hypervla run failed:\n{}", text(&whole));
    assert!(text(&whole).contains("SFT of the hypervla actor"), "{}", text(&whole));
    let sft = read(runs.path().join("whole/sft/config.json"));
    assert!(sft.contains("\"model_type\": \"hypervla\"") && sft.contains("\"q99\""), "{sft}");
    let whole_metrics = read(runs.path().join("whole/metrics.jsonl"));
    assert_eq!(whole_metrics.lines().count(), 2, "{whole_metrics}");

    let first = vla_rl(&hyper("split", &["ppo.iterations=1"]));
    assert!(first.status.success(), "{}", text(&first));
    let mut rest = hyper("split", &["ppo.iterations=2"]);
    rest.push("--resume".into());
    let rest = vla_rl(&rest);
    assert!(rest.status.success(), "{}", text(&rest));
    assert!(text(&rest).contains("resuming from"), "{}", text(&rest));
    assert_eq!(read(runs.path().join("split/metrics.jsonl")), whole_metrics);
    assert_eq!(
        read(runs.path().join("split/eval_after.json")),
        read(runs.path().join("whole/eval_after.json"))
    );
}

/// `vision.steps` > 0: the vision stage trains before SFT and is cached in `<run>/vision`; an
/// SFT redone from the cached stage gives the same weights as the one that followed it in
/// the same process.
#[test]
fn the_vision_stage_runs_before_sft_and_its_cache_gives_the_same_sft() {
    let runs = tempfile::tempdir().unwrap();
    let args = common::with(
        tiny_args(runs.path(), "vision"),
        &["--set", "vision.steps=3", "--set", "vision.batch_size=4", "sft"],
    );
    let out = vla_rl(&args);
    let msg = text(&out);
    assert!(out.status.success(), "{msg}");
    assert!(msg.contains("vision stage: 3 steps on the 21 scene targets"), "{msg}");
    let run = runs.path().join("vision");
    let weights = |dir: &str| std::fs::read(run.join(dir).join("model.safetensors")).unwrap();
    let (vision, sft) = (weights("vision"), weights("sft"));
    assert_ne!(vision, sft, "SFT trained after the vision stage");
    std::fs::remove_dir_all(run.join("sft")).unwrap();
    let out = vla_rl(&args);
    let msg = text(&out);
    assert!(out.status.success() && msg.contains("vision stage:") && msg.contains("(cached)"), "{msg}");
    assert_eq!(weights("vision"), vision);
    assert!(weights("sft") == sft, "SFT from the cached vision stage differs");
}

/// The run arguments may stand before the subcommand, after it, or both: every `--set` applies
/// (clap's global arguments used to keep only the subcommand's, silently running the defaults'
/// run folder).
#[test]
fn run_arguments_before_and_after_the_subcommand_all_apply() {
    let args: Vec<String> =
        ["--set", "run_name=\"before\"", "--tasks", "tabletop_spatial", "config", "--set", "seed=7"]
            .map(String::from)
            .to_vec();
    let out = vla_rl(&args);
    assert!(out.status.success(), "{}", text(&out));
    let config = String::from_utf8_lossy(&out.stdout).into_owned();
    for line in ["run_name = \"before\"", "seed = 7", "tasks = \"tabletop_spatial\""] {
        assert!(config.lines().any(|l| l == line), "{line} missing from:\n{config}");
    }
}

/// With `sft.steps = 0` the main job's SFT policy is `model.init` itself: the job records no
/// demonstrations (on the sparse reward nothing reads them), and `eval --policy sft` in that
/// run folder evaluates `model.init` (and writes `eval-sft-t0.json`) rather than asking for an
/// SFT stage that the run never has.
#[test]
fn eval_of_the_sft_policy_follows_model_init_when_sft_is_skipped() {
    let runs = tempfile::tempdir().unwrap();
    let mut base = tiny_args(runs.path(), "base");
    base.push("sft".into());
    let out = vla_rl(&base);
    assert!(out.status.success(), "sft failed:\n{}", text(&out));
    let init = runs.path().join("base/sft");
    let mut args = tiny_args(runs.path(), "skipped");
    for set in ["sft.steps=0".to_string(), format!("model.init={:?}", init.to_str().unwrap())] {
        args.extend(["--set".into(), set]);
    }
    let out = vla_rl(&args);
    assert!(out.status.success(), "RL from model.init failed:\n{}", text(&out));
    assert!(text(&out).contains("demonstrations: none needed"), "{}", text(&out));
    assert!(!runs.path().join("skipped/demos").exists(), "demos recorded for RL that reads none");
    args.extend(["eval", "--policy", "sft"].map(String::from));
    let out = vla_rl(&args);
    assert!(out.status.success(), "eval --policy sft with sft.steps = 0 failed:\n{}", text(&out));
    assert!(runs.path().join("skipped/eval-sft-t0.json").is_file(), "{}", text(&out));
    // Without SFT steps to skip, a folder with no SFT policy is still an error that says so.
    let mut missing = tiny_args(runs.path(), "empty");
    missing.extend(["eval", "--policy", "sft"].map(String::from));
    let out = vla_rl(&missing);
    assert!(!out.status.success() && text(&out).contains("no SFT policy"), "{}", text(&out));
}

/// A sampled evaluation is a function of its episodes alone: each episode draws from its own
/// stream, so the same policy at T = 1 plays every held-out episode identically (actions,
/// frames, rewards) with 2 envs and with 4, though the batches it samples in differ.
#[test]
fn a_sampled_evaluation_plays_each_episode_the_same_with_any_number_of_envs() {
    let runs = tempfile::tempdir().unwrap();
    let episodes = |envs: usize| {
        let name = format!("envs{envs}");
        let mut args = tiny_args_with(runs.path(), &name, envs, 1);
        // The built-in tiny model's random weights: near-uniform tokens, every draw shows.
        for set in ["sft.steps=0", "eval.temperature=1.0", "eval.episodes_per_task=5"] {
            args.extend(["--set".into(), set.into()]);
        }
        let dir = runs.path().join(format!("episodes-{envs}"));
        args.extend(["eval".into(), "--policy".into(), "sft".into(), "--save-episodes".into()]);
        args.push(dir.to_str().unwrap().into());
        let out = vla_rl(&args);
        assert!(out.status.success(), "eval with {envs} envs failed:\n{}", text(&out));
        let task = dir.join("tabletop_goal/lift_blue_can");
        // The arrays, by name (the files' metadata is a hash map, written in any order).
        (0..5)
            .map(|e| {
                let mut arrays =
                    tch::Tensor::read_safetensors(task.join(format!("{e:04}.safetensors"))).unwrap();
                arrays.sort_by(|a, b| a.0.cmp(&b.0));
                arrays
            })
            .collect::<Vec<_>>()
    };
    let same = |a: &[(String, tch::Tensor)], b: &[(String, tch::Tensor)]| {
        a.len() == b.len()
            && a.iter().zip(b).all(|(x, y)| x.0 == y.0 && x.1.size() == y.1.size() && x.1.equal(&y.1))
    };
    let two = episodes(2);
    let four = episodes(4);
    assert!(!same(&two[0], &two[1]), "two episodes played alike: the test could not tell draws apart");
    for (e, (a, b)) in two.iter().zip(&four).enumerate() {
        assert!(same(a, b), "episode {e} differs between 2 and 4 envs");
    }
}

/// A run folder records the thread count it began with; a later process with another (whose
/// arithmetic differs) is warned, and the record stays the first's, until nothing in the folder
/// depends on it any more.
#[test]
fn a_run_folder_records_its_threads_and_warns_a_process_with_other_threads() {
    let runs = tempfile::tempdir().unwrap();
    let mut args = tiny_args(runs.path(), "threads");
    args.insert(0, "sft".into());
    let run = |threads: &str| common::command(&args).env("OMP_NUM_THREADS", threads).output().unwrap();
    let first = run("1");
    assert!(first.status.success(), "{}", text(&first));
    assert!(!text(&first).contains("warning"), "{}", text(&first));
    let record = read(runs.path().join("threads/machine.json"));
    let machine: serde_json::Value = serde_json::from_str(&record).unwrap();
    assert_eq!(machine["threads"], 1, "{record}");
    assert!(machine["cpu"].as_str().unwrap().contains("cores available"), "{record}");
    let other = run("2");
    assert!(other.status.success(), "{}", text(&other));
    assert!(text(&other).contains("began with 1 libtorch thread, this process has 2:"), "{}", text(&other));
    assert_eq!(read(runs.path().join("threads/machine.json")), record);
    // With the SFT policy deleted, what is left (demos, initial weights) does not depend on the
    // thread count: SFT is redone at two threads without a warning, and the record says two.
    std::fs::remove_dir_all(runs.path().join("threads/sft")).unwrap();
    let redone = run("2");
    assert!(redone.status.success(), "{}", text(&redone));
    assert!(!text(&redone).contains("warning"), "{}", text(&redone));
    let machine: serde_json::Value =
        serde_json::from_str(&read(runs.path().join("threads/machine.json"))).unwrap();
    assert_eq!(machine["threads"], 2);
}
