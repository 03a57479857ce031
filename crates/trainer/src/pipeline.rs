//! The main job: demonstrations -> SFT -> evaluation -> PPO -> evaluation, in one run folder.
//! Stages whose output is already in the run folder are not redone.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rollout::{tasks, OutOfRange, VecEnv, VecEnvConfig};
use tch::Device;

use crate::actor::{self, Actor};
use crate::checkpoint;
use crate::config::TrainConfig;
use crate::curriculum::{Curriculum, Pair};
use crate::demos::DemoSet;
use crate::eval::{evaluate, table, EvalReport};
use crate::record::EpisodeRecorder;
use crate::rl::{IterationSummary, PpoTrainer};
use crate::tensorboard::EventWriter;

/// How far `run` goes: each stage is also a subcommand (`vla-rl demos`, `vla-rl sft`); stages
/// whose output is in the run folder are reused, so running them one by one or all at once is
/// the same run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Until {
    Demos,
    Sft,
    All,
}

/// `resume`: continue the RL stage from the run folder's newest checkpoint (if any). Without
/// it, a run folder that already holds RL checkpoints is an error rather than overwritten.
pub fn run(config: &TrainConfig, resume: bool) -> Result<()> {
    run_until(config, resume, Until::All)
}

pub fn run_until(config: &TrainConfig, resume: bool, until: Until) -> Result<()> {
    let run_dir = config.run_dir();
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    std::fs::write(run_dir.join("config.toml"), toml::to_string_pretty(config)?)?;
    let started = Instant::now();
    let task_names = tasks::resolve(&config.tasks)?;
    let device = device_of(config)?;
    tch::manual_seed(config.seed as i64);
    let mut log = EventWriter::create(&run_dir.join("tb"))?;

    // 1. Demonstrations.
    let demo_dir =
        if config.demos.dir.is_empty() { run_dir.join("demos") } else { config.demos.dir.clone().into() };
    if !demo_dir.join("index.json").is_file() {
        println!(
            "[1/4] recording {} expert episodes per task into {}",
            config.demos.episodes_per_task,
            demo_dir.display()
        );
        tasks::record_demos(
            &task_names,
            config.demos.episodes_per_task,
            &demo_dir,
            config.env.image_size,
            config.seed,
            config.demos.noise_std,
            &config.demos.init_states,
        )?;
    } else {
        println!("[1/4] demonstrations: {} (cached)", demo_dir.display());
    }

    if until == Until::Demos {
        return Ok(());
    }

    // 2. SFT.
    let sft_dir = run_dir.join("sft");
    let mut policy: Box<dyn Actor> = if config.sft.steps > 0 && sft_dir.join("config.json").is_file() {
        println!("[2/4] SFT {} policy: {} (cached)", config.model.actor, sft_dir.display());
        actor::create(config, &sft_dir.to_string_lossy(), &run_dir, device)?
    } else {
        let mut policy = actor::create(config, actor::initial(config), &run_dir, device)?;
        if config.sft.steps > 0 {
            let demos = DemoSet::load(&demo_dir)?;
            println!(
                "[2/4] SFT of the {} actor on {} steps of {} demonstrations",
                policy.kind(),
                demos.len(),
                demos.episodes
            );
            let sft_started = Instant::now();
            let loss = policy.behaviour_cloning(&demos, &config.sft, config.seed, &mut log)?;
            println!("      final loss {loss:.3} ({:.0} s)", sft_started.elapsed().as_secs_f64());
            policy.save(&sft_dir)?;
        }
        policy
    };

    if until == Until::Sft {
        println!("SFT policy: {}", sft_dir.display());
        return Ok(());
    }

    // 3. Evaluation before RL, RL, evaluation after.
    let mut env = make_env(config, &task_names)?;
    println!(
        "[3/4] evaluating the SFT policy: {} episodes per task from random init states (seeds {}..)",
        config.eval.episodes_per_task, config.eval.seed
    );
    let before =
        evaluate_and_log(config, &mut *policy, &mut env, &task_names, &run_dir, &mut log, "eval_before", 0)?;
    println!(
        "      success {:.1}% [{:.1}, {:.1}]",
        100.0 * before.overall.rate,
        100.0 * before.overall.low,
        100.0 * before.overall.high
    );

    let candidates: Vec<Pair> = task_names
        .iter()
        .flat_map(|t| {
            let n = match config.ppo.random_init_states {
                0 => config.demos.train_init_states,
                n => n,
            };
            (0..n).map(move |k| (t.clone(), k))
        })
        .collect();
    // The dense reward's model, trained on demos and the SFT policy's own episodes (cached).
    let rprm_dir = if config.reward.kind()? != reward_model::shaping::Kind::Sparse {
        println!("[3/4] RPRM for reward.kind = {:?}", config.reward.kind);
        Some(crate::rprm::build(config, &mut *policy, &mut env, &task_names, &demo_dir, device)?)
    } else {
        None
    };
    policy.prepare_for_rl(&config.ppo, config.seed)?;
    let mut trainer = PpoTrainer::new(
        &*policy,
        config.ppo.clone(),
        Curriculum::new(config.curriculum),
        candidates,
        config.seed,
    )?;
    trainer.overlap = config.env.overlap;
    if let Some(dir) = rprm_dir {
        let rprm = reward_model::Rprm::load(&dir, device)?;
        trainer.shaper = Some(crate::rl::RewardShaper::new(config.reward.clone(), rprm, &*policy)?);
    }
    let checkpoints = run_dir.join("checkpoints");
    let metrics_path = run_dir.join("metrics.jsonl");
    match (checkpoint::latest(&checkpoints), resume) {
        (Some(dir), true) => {
            let loaded = policy.load_rl_checkpoint(&dir)?;
            trainer.restore(loaded)?;
            keep_metrics_up_to(&metrics_path, trainer.iteration)?;
            println!("      resuming from {} (iteration {})", dir.display(), trainer.iteration);
        }
        (Some(dir), false) => bail!(
            "{} already holds RL checkpoints (newest {}): pass --resume to continue that run, or \
             choose another run_name",
            run_dir.display(),
            dir.display()
        ),
        (None, _) => {
            let _ = std::fs::remove_file(&metrics_path);
        }
    }
    if trainer.iteration < config.ppo.iterations {
        println!(
            "[4/4] PPO: {} iterations of {} steps x {} envs",
            config.ppo.iterations,
            config.ppo.rollout_steps,
            env.num_envs()
        );
        let rl_started = Instant::now();
        while trainer.iteration < config.ppo.iterations {
            let it = trainer.iteration;
            let s = trainer.iterate(&mut *policy, &mut env, &mut log)?;
            append_metrics(&metrics_path, &s, trainer.iteration, trainer.env_steps)?;
            if trainer.iteration % config.ppo.checkpoint_every.max(1) == 0
                || trainer.iteration == config.ppo.iterations
            {
                checkpoint::save(
                    &checkpoints,
                    trainer.checkpoint_parts(&*policy),
                    config.ppo.keep_checkpoints,
                )?;
            }
            println!(
                "      it {:>3}/{} | env-steps {:>6} | success {:>5.1}% ({:>3} episodes) | {:>6.1} env-steps/s | policy {:+.4} value {:.4} kl {:.4} | {:.0} s",
                it + 1,
                config.ppo.iterations,
                trainer.env_steps,
                100.0 * s.success_rate,
                s.episodes,
                s.env_steps_per_s,
                s.policy_loss,
                s.value_loss,
                s.approx_kl,
                rl_started.elapsed().as_secs_f64()
            );
        }
    }
    let step = trainer.env_steps as i64;
    let after = evaluate_and_log(
        config,
        &mut *policy,
        &mut env,
        &task_names,
        &run_dir,
        &mut log,
        "eval_after",
        step,
    )?;
    let results = table(&before, &after);
    std::fs::write(run_dir.join("results.md"), &results)?;
    println!("\nSuccess on held-out init states (Wilson 95% intervals), SFT -> after RL:\n\n{results}");
    println!("run folder: {}  ({:.0} s in all)", run_dir.display(), started.elapsed().as_secs_f64());
    println!("TensorBoard: .venv/bin/python -m tensorboard.main --logdir {}", config.runs_dir.display());
    Ok(())
}

pub fn make_env(config: &TrainConfig, task_names: &[String]) -> Result<VecEnv> {
    let mut env_config = VecEnvConfig::new(
        (0..config.env.num_envs).map(|i| task_names[i % task_names.len()].clone()).collect(),
        config.env.image_size,
        config.env.workers,
    );
    env_config.step_timeout = Duration::from_secs_f64(config.env.step_timeout_s);
    env_config.out_of_range = OutOfRange::Clip;
    VecEnv::new(env_config)
}

pub fn device_of(config: &TrainConfig) -> Result<Device> {
    Ok(match config.model.device.as_str() {
        "cpu" => Device::Cpu,
        "cuda" => Device::cuda_if_available(),
        other => anyhow::bail!("model.device = {other:?}: expected cpu or cuda"),
    })
}

/// `vla-rl eval`: the held-out evaluation of one policy of the run folder, at the config's
/// `eval` settings. `which`: `latest` (the newest RL checkpoint, else the SFT policy), `sft`, an
/// RL checkpoint folder (`.../checkpoints/iter-NNNNNN`) or a HF checkpoint folder. Writes
/// `eval-<label>-t<temperature>.json` into the run folder and prints the success table.
pub fn evaluate_command(config: &TrainConfig, which: &str, save_episodes: Option<&Path>) -> Result<()> {
    let run_dir = config.run_dir();
    let task_names = tasks::resolve(&config.tasks)?;
    let device = device_of(config)?;
    let sft_dir = run_dir.join("sft");
    let base = if sft_dir.join("config.json").is_file() {
        sft_dir.to_string_lossy().into_owned()
    } else {
        actor::initial(config).to_string()
    };
    // Which policy: the SFT checkpoint alone, or an RL checkpoint on top of it, or any HF folder.
    let (init, rl, label) = match which {
        "sft" => {
            anyhow::ensure!(
                sft_dir.join("config.json").is_file(),
                "{}: no SFT policy in this run folder (run the main job first)",
                sft_dir.display()
            );
            (base, None, "sft".to_string())
        }
        "latest" => match checkpoint::latest(&run_dir.join("checkpoints")) {
            Some(dir) => {
                let label = dir.file_name().unwrap_or_default().to_string_lossy().into_owned();
                (base, Some(dir), label)
            }
            None => (base, None, "sft".to_string()),
        },
        path => {
            let dir = Path::new(path);
            let label = dir.file_name().unwrap_or_default().to_string_lossy().into_owned();
            if dir.join("state.json").is_file() {
                (base, Some(dir.to_path_buf()), label)
            } else if dir.join("config.json").is_file() {
                (path.to_string(), None, label)
            } else {
                bail!(
                    "{path}: neither an RL checkpoint (state.json) nor a HF checkpoint folder \
                     (config.json); expected latest, sft or a folder"
                )
            }
        }
    };
    std::fs::create_dir_all(&run_dir)?;
    let mut policy = actor::create(config, &init, &run_dir, device)?;
    if let Some(dir) = rl {
        policy.prepare_for_rl(&config.ppo, config.seed)?;
        policy.load_rl_checkpoint(&dir)?;
    }
    let mut env = make_env(config, &task_names)?;
    let e = &config.eval;
    println!(
        "evaluating {label}: {} episodes per task, temperature {}, random init states (seeds {}..)",
        e.episodes_per_task, e.temperature, e.seed
    );
    let mut recorder = save_episodes.map(|dir| EpisodeRecorder::new(dir, &env)).transpose()?;
    let report = evaluate(
        &mut *policy,
        &mut env,
        &task_names,
        e.episodes_per_task,
        e.seed,
        e.temperature,
        recorder.as_mut(),
    )?;
    if let (Some(r), Some(dir)) = (recorder.as_mut(), save_episodes) {
        println!("episodes written: {} in {} (demos format)", r.write_index()?, dir.display());
    }
    let path = run_dir.join(format!("eval-{label}-t{}.json", e.temperature));
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)?;
    for (task, r) in report.tasks.iter().chain([(&"all".to_string(), &report.overall)]) {
        println!(
            "{task}: {:.1}% [{:.1}, {:.1}] ({}/{})",
            100.0 * r.rate,
            100.0 * r.low,
            100.0 * r.high,
            r.successes,
            r.episodes
        );
    }
    println!("written: {}", path.display());
    Ok(())
}

/// The held-out evaluation (the same episodes before and after RL), written to `<tag>.json`
/// and TensorBoard.
#[allow(clippy::too_many_arguments)]
fn evaluate_and_log(
    config: &TrainConfig,
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    tasks: &[String],
    run_dir: &Path,
    log: &mut EventWriter,
    tag: &str,
    step: i64,
) -> Result<EvalReport> {
    let e = &config.eval;
    let report = evaluate(policy, env, tasks, e.episodes_per_task, e.seed, e.temperature, None)?;
    write_eval(&run_dir.join(format!("{tag}.json")), &report, log, tag, step)?;
    Ok(report)
}

fn write_eval(path: &Path, report: &EvalReport, log: &mut EventWriter, tag: &str, step: i64) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(report)?)?;
    log.add_scalar(&format!("{tag}/success_rate"), report.overall.rate as f32, step)?;
    // A strip of up to 16 frames of the first episode, side by side.
    if let Some(first) = report.frames.first() {
        let side = ((first.len() / 3) as f64).sqrt() as usize;
        let frames: Vec<&Vec<u8>> =
            report.frames.iter().step_by(report.frames.len().div_ceil(16).max(1)).collect();
        let width = side * frames.len();
        let mut strip = vec![0u8; side * width * 3];
        for (k, f) in frames.iter().enumerate() {
            for row in 0..side {
                let dst = (row * width + k * side) * 3;
                strip[dst..dst + side * 3].copy_from_slice(&f[row * side * 3..(row + 1) * side * 3]);
            }
        }
        log.add_image(&format!("{tag}/frames"), &strip, side as u32, width as u32, step)?;
    }
    log.flush()
}

/// One JSON line per iteration: the run's deterministic numbers (no timings), so two runs of one
/// seed, or a resumed run and an uninterrupted one, can be compared line by line.
fn append_metrics(path: &Path, s: &IterationSummary, iteration: usize, env_steps: u64) -> Result<()> {
    use std::io::Write;
    let line = serde_json::json!({
        "iteration": iteration,
        "env_steps": env_steps,
        "episodes": s.episodes,
        "success_rate": s.success_rate,
        "policy_loss": s.policy_loss,
        "value_loss": s.value_loss,
        "approx_kl": s.approx_kl,
    });
    let mut line = line;
    if let Some(shaping) = s.shaping_per_step {
        line["shaping_per_step"] = shaping.into();
    }
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    writeln!(f, "{line}").with_context(|| format!("appending to {}", path.display()))
}

/// Drops the lines of iterations after `iteration` (written after the checkpoint resumed from).
fn keep_metrics_up_to(path: &Path, iteration: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["iteration"].as_u64())
                .is_some_and(|i| i as usize <= iteration)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(path, kept).with_context(|| format!("rewriting {}", path.display()))
}
