//! The RPRM stage of the main job and the `vla-rl rprm` commands: record the SFT policy's own
//! episodes (mostly failures: the negative examples), label demos and rollouts, train the
//! progress model, validate it on held-out whole episodes, save it as a checkpoint folder.
//! With several ranks the training is data-parallel (`build`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use dist::ProcessGroup;
use reward_model::labels::label_episode;
use reward_model::train::{images_tensor, train, validate, LabelledEpisode, TrainSettings, Validation};
use reward_model::Rprm;
use rollout::demos::{DemoEpisode, DemoIndex};
use rollout::VecEnv;
use tch::Device;

use crate::actors::Actor;
use crate::config::TrainConfig;
use crate::run::eval::{evaluate, Sampling, Shard};
use crate::run::record::EpisodeRecorder;

/// `<run>/rprm`: `rollouts/` (the policy's episodes), `model/` (the trained RPRM).
pub fn rprm_dir(config: &TrainConfig) -> PathBuf {
    config.run_dir().join("rprm")
}

/// The RPRM folder the reward uses: `reward.model`, or `<run>/rprm/model`.
pub fn model_dir(config: &TrainConfig) -> PathBuf {
    if config.reward.model.is_empty() {
        rprm_dir(config).join("model")
    } else {
        PathBuf::from(&config.reward.model)
    }
}

/// Records `rprm.train.rollout_episodes` episodes per task of `policy` (sampled at the RL
/// temperature) from init states no evaluation uses, into `out` in the demos format.
pub fn collect(
    config: &TrainConfig,
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    tasks: &[String],
    out: &Path,
) -> Result<()> {
    let t = &config.rprm.train;
    println!(
        "      recording {} policy episodes per task (temperature {}) into {}",
        t.rollout_episodes,
        config.ppo.temperature,
        out.display()
    );
    let mut recorder = EpisodeRecorder::new(out, env)?;
    let report = evaluate(
        policy,
        env,
        tasks,
        t.rollout_episodes,
        t.rollout_seed,
        // Each episode draws from its own stream, of the run's seed: not from what ran before
        // in this process (an SFT stage trained here, or loaded from disk).
        Sampling { temperature: config.ppo.temperature, salt: config.seed },
        Shard::ALL,
        Some(&mut recorder),
    )?;
    recorder.write_index()?;
    println!("      {} episodes, {:.1}% successful", report.overall.episodes, 100.0 * report.overall.rate);
    Ok(())
}

/// Every episode of a demos-format folder with its progress labels.
pub fn label_folder(config: &TrainConfig, dir: &Path) -> Result<Vec<LabelledEpisode>> {
    let index = DemoIndex::load(dir)?;
    let mut out = Vec::with_capacity(index.episodes.len());
    for entry in &index.episodes {
        let episode = DemoEpisode::load(dir, entry)?;
        let labels = label_episode(&episode, &config.rprm.labels)
            .with_context(|| format!("labelling {}", dir.join(&entry.path).display()))?;
        out.push(LabelledEpisode {
            name: dir.join(&entry.path).display().to_string(),
            instruction: episode.metadata.instruction.clone(),
            success: episode.metadata.success,
            images: images_tensor(&episode.images, episode.image_shape),
            targets: labels.progress,
        });
    }
    Ok(out)
}

/// The folders' episodes split into (train, held out): every `rprm.train.val_every`-th episode
/// of each folder is held out, whole.
pub fn labelled_episodes(
    config: &TrainConfig,
    dirs: &[PathBuf],
) -> Result<(Vec<LabelledEpisode>, Vec<LabelledEpisode>)> {
    let every = config.rprm.train.val_every.max(2);
    let (mut train_set, mut val_set) = (Vec::new(), Vec::new());
    for dir in dirs {
        for (k, episode) in label_folder(config, dir)?.into_iter().enumerate() {
            if k % every == every - 1 {
                val_set.push(episode);
            } else {
                train_set.push(episode);
            }
        }
    }
    Ok((train_set, val_set))
}

/// Trains an RPRM from `init_dir` (a VLM checkpoint) on `dirs`, validates it, saves it to `out`.
/// With several ranks (`group`) every rank reads all of `dirs` and trains on its slice of each
/// batch (`reward_model::train::train`); only the rank given an `out` (rank 0) validates and
/// saves, and only it returns the validation.
pub fn train_rprm(
    config: &TrainConfig,
    init_dir: &Path,
    dirs: &[PathBuf],
    out: Option<&Path>,
    device: Device,
    group: &ProcessGroup,
) -> Result<Option<Validation>> {
    let t = &config.rprm.train;
    let (train_set, val_set) = labelled_episodes(config, dirs)?;
    if train_set.is_empty() || val_set.is_empty() {
        bail!(
            "the RPRM needs episodes to train and to hold out; {dirs:?} have {} + {}",
            train_set.len(),
            val_set.len()
        );
    }
    let count = |v: &[LabelledEpisode], s: bool| v.iter().filter(|e| e.success == s).count();
    println!(
        "      RPRM on {} episodes ({} successful, {} failed), {} held out ({} failed)",
        train_set.len(),
        count(&train_set, true),
        count(&train_set, false),
        val_set.len(),
        count(&val_set, false)
    );
    let mut rprm = Rprm::from_vlm(init_dir, device, t, config.seed)?;
    let settings = TrainSettings { steps: t.steps, batch_size: t.batch_size, lr: t.lr, seed: config.seed };
    let losses = train(&mut rprm, &train_set, &settings, group)?;
    let Some(out) = out else { return Ok(None) };
    let validation = validate(&mut rprm, &val_set)?;
    let tail = &losses[losses.len().saturating_sub(100)..];
    let meta = serde_json::json!({
        "init": init_dir.display().to_string(),
        "data": dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>(),
        "train": t,
        "labels": config.rprm.labels,
        "final_bce": tail.iter().sum::<f64>() / tail.len().max(1) as f64,
        "validation": {
            "spearman_label": validation.spearman_label,
            "spearman_time": validation.spearman_time,
            "failure_lower_fraction": validation.failure_lower_fraction,
            "mse": validation.mse,
        },
    });
    rprm.save(out, meta)?;
    print_validation(&validation);
    write_validation(&validation, &out.join("validation"))?;
    Ok(Some(validation))
}

pub fn print_validation(v: &Validation) {
    println!(
        "      held out: {} episodes, {} frames | Spearman vs label {:.3}, vs time {:.3} (per episode {:.3}) | MSE {:.4} | failed below successful at {} of steps",
        v.episodes,
        v.frames,
        v.spearman_label,
        v.spearman_time,
        v.spearman_time_per_episode,
        v.mse,
        v.failure_lower_fraction.map_or("- (no failed and successful episodes to compare)".into(), |f| format!("{:.0}%", 100.0 * f))
    );
}

/// The VLM an RPRM starts from: `rprm.train.init` = `sft` (the run's SFT policy, whose vision
/// already knows these scenes), a built-in config (random weights), or a checkpoint folder.
pub fn init_dir(config: &TrainConfig) -> Result<PathBuf> {
    let init = &config.rprm.train.init;
    if init == "sft" {
        anyhow::ensure!(
            config.model.actor == crate::config::ActorKind::Openvla,
            "rprm.train.init = \"sft\" starts the RPRM from the run's SFT OpenVLA, but model.actor is \
             \"{}\": set rprm.train.init to a built-in OpenVLA config (e.g. tiny) or a checkpoint folder",
            config.model.actor
        );
        let dir = config.run_dir().join("sft");
        anyhow::ensure!(
            dir.join("config.json").is_file(),
            "rprm.train.init = \"sft\" but {} holds no SFT policy (run `vla-rl sft` first)",
            dir.display()
        );
        return Ok(dir);
    }
    if Path::new(init).join("config.json").is_file() {
        return Ok(PathBuf::from(init));
    }
    let builtin = openvla::OpenVlaConfig::builtin(init).with_context(|| {
        format!("rprm.train.init = {init:?} is neither sft, a checkpoint folder nor a built-in config")
    })?;
    let dir = rprm_dir(config).join(format!("init-{init}"));
    if !dir.join("config.json").is_file() {
        openvla::checkpoint::init_random_with_seed(&builtin, &dir, config.seed as i64)?;
    }
    Ok(dir)
}

/// The main job's RPRM stage (cached): the SFT policy's episodes, then the model. With several
/// ranks (`group`) rank 0 alone records the episodes, on its `env.num_envs / W` envs (the
/// others wait); then every rank trains on its slice of each batch, and rank 0 validates and
/// writes the model, which the others wait for.
pub fn build(
    config: &TrainConfig,
    policy: &mut dyn Actor,
    env: &mut VecEnv,
    tasks: &[String],
    demo_dir: &Path,
    device: Device,
    group: &ProcessGroup,
) -> Result<PathBuf> {
    let out = model_dir(config);
    if super::cached_on_every_rank(&out.join(reward_model::model::META_FILE), "an RPRM", group)? {
        println!("      RPRM: {} (cached)", out.display());
        return Ok(out);
    }
    anyhow::ensure!(
        config.reward.model.is_empty(),
        "reward.model = {:?}: not an RPRM folder (no {})",
        config.reward.model,
        reward_model::model::META_FILE
    );
    let rollouts = rprm_dir(config).join("rollouts");
    let main = group.world().is_main();
    // Rank 0 first: the rollouts, and the initial VLM a built-in config writes on first use.
    let init = if main {
        if !rollouts.join("index.json").is_file() {
            super::atomic::folder(&rollouts, |tmp| collect(config, policy, env, tasks, tmp))?;
        }
        Some(init_dir(config)?)
    } else {
        None
    };
    group.wait_for_stage("rank 0's RPRM rollouts")?;
    let init = match init {
        Some(init) => init,
        None => {
            anyhow::ensure!(
                rollouts.join("index.json").is_file(),
                "rank {} does not see {}, which rank 0 wrote: the run folder must be on a file system \
                 every node shares",
                group.rank(),
                rollouts.display()
            );
            init_dir(config)?
        }
    };
    let dirs = [demo_dir.to_path_buf(), rollouts.clone()];
    if main {
        super::atomic::folder(&out, |tmp| {
            train_rprm(config, &init, &dirs, Some(tmp), device, group).map(drop)
        })?;
    } else {
        train_rprm(config, &init, &dirs, None, device, group)?;
    }
    group.wait_for_stage("rank 0's writing of the RPRM")?;
    Ok(out)
}

/// `vla-rl rprm collect`: the run's SFT policy's episodes into `<run>/rprm/rollouts` (or `out`).
pub fn collect_command(config: &TrainConfig, out: Option<&Path>) -> Result<()> {
    let tasks = rollout::tasks::resolve(&config.tasks)?;
    let sft = config.run_dir().join("sft");
    anyhow::ensure!(
        sft.join("config.json").is_file(),
        "{}: no SFT policy (run `vla-rl sft` first)",
        sft.display()
    );
    let device = config.model.device.resolve()?;
    let mut policy = crate::actors::create(config, &sft.to_string_lossy(), &config.run_dir(), device)?;
    let mut env = crate::run::make_env(config, &tasks)?;
    let out = out.map_or_else(|| rprm_dir(config).join("rollouts"), Path::to_path_buf);
    collect(config, &mut *policy, &mut env, &tasks, &out)
}

/// `vla-rl rprm train`: an RPRM on the given demo-format folders (default: the run's demos and
/// `<run>/rprm/rollouts`), saved to `out` (default: `<run>/rprm/model`).
pub fn train_command(config: &TrainConfig, data: &[PathBuf], out: Option<&Path>) -> Result<()> {
    let data: Vec<PathBuf> = if data.is_empty() {
        let demos = if config.demos.dir.is_empty() {
            config.run_dir().join("demos")
        } else {
            config.demos.dir.clone().into()
        };
        vec![demos, rprm_dir(config).join("rollouts")]
    } else {
        data.to_vec()
    };
    for d in &data {
        anyhow::ensure!(
            d.join("index.json").is_file(),
            "{}: no index.json (not a demos-format folder)",
            d.display()
        );
    }
    let out = out.map_or_else(|| model_dir(config), Path::to_path_buf);
    let device = config.model.device.resolve()?;
    train_rprm(config, &init_dir(config)?, &data, Some(&out), device, &ProcessGroup::single())?;
    println!("RPRM: {}", out.display());
    Ok(())
}

/// `vla-rl rprm eval`: a trained RPRM on every episode of the given folders (none held out
/// here: pass folders it did not train on).
pub fn eval_command(config: &TrainConfig, model: &Path, data: &[PathBuf]) -> Result<Validation> {
    let device = config.model.device.resolve()?;
    let mut rprm = Rprm::load(model, device)?;
    let mut episodes = Vec::new();
    for dir in data {
        episodes.extend(label_folder(config, dir)?);
    }
    let v = validate(&mut rprm, &episodes)?;
    print_validation(&v);
    Ok(v)
}

/// `<stem>.json` (the whole report) and `<stem>.png`: predicted vs labelled progress of a few
/// held-out episodes (successful and failed), and the mean prediction per step of each kind.
pub fn write_validation(v: &Validation, stem: &Path) -> Result<()> {
    use plot::{Panel, Series, Style};
    let json = stem.with_extension("json");
    std::fs::write(&json, serde_json::to_string_pretty(v)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let curve =
        |ys: &[f32]| ys.iter().enumerate().map(|(t, &y)| (t as f64, f64::from(y))).collect::<Vec<_>>();
    let mut panels = Vec::new();
    let pick = |success: bool| v.per_episode.iter().filter(move |e| e.success == success).take(2);
    for e in pick(true).chain(pick(false)) {
        let name = Path::new(&e.name).iter().rev().take(2).collect::<Vec<_>>();
        let title = format!(
            "{} {}/{}",
            if e.success { "success" } else { "failure" },
            name.get(1).map_or("".into(), |s| s.to_string_lossy()),
            name.first().map_or("".into(), |s| s.to_string_lossy())
        );
        panels.push(
            Panel::new(title, "step", "progress")
                .series(Series::new("label", curve(&e.target), Style::Line).colour(0))
                .series(Series::new("RPRM", curve(&e.predicted), Style::Line).colour(1))
                .y_range(0.0, 1.05),
        );
    }
    let means = |ys: &[f64]| ys.iter().enumerate().map(|(t, &y)| (t as f64, y)).collect::<Vec<_>>();
    let mut summary = Panel::new(
        format!(
            "mean prediction per step (Spearman vs label {:.2}, vs time {:.2})",
            v.spearman_label, v.spearman_time
        ),
        "step",
        "predicted progress",
    )
    .y_range(0.0, 1.05);
    if !v.mean_by_step_success.is_empty() {
        summary =
            summary.series(Series::new("successful", means(&v.mean_by_step_success), Style::Line).colour(2));
    }
    if !v.mean_by_step_failure.is_empty() {
        summary =
            summary.series(Series::new("failed", means(&v.mean_by_step_failure), Style::Line).colour(3));
    }
    panels.push(summary);
    let png = stem.with_extension("png");
    plot::write_png(&png, "RPRM on held-out episodes", &panels, 2)?;
    println!("      {} and {}", json.display(), png.display());
    Ok(())
}
