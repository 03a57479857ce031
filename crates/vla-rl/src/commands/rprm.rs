//! `vla-rl rprm ...`: the process reward model (reward_model/README.md).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use plot::{Panel, Series};
use reward_model::{label_episode, EpisodeLabels, LabelConfig};
use rollout::demos::{DemoEpisode, DemoIndex, IndexEntry};
use serde::Serialize;

/// `format` of labels.json.
pub const LABELS_FORMAT: &str = "vla_rl.rprm_labels.v1";

#[derive(Subcommand)]
pub enum RprmCommand {
    /// Pseudo-label every episode of a demo folder (the config's `[rprm.labels]`): writes
    /// OUT/labels.json and a figure of a few episodes, OUT/labels.png.
    Label(LabelArgs),
    /// Record the run's SFT policy's episodes (`rprm.train.rollout_episodes` per task, sampled
    /// at the RL temperature, layouts no evaluation uses) in the demos format: the RPRM's
    /// negative examples. Default OUT: <run>/rprm/rollouts.
    Collect {
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Train the RPRM (`[rprm.train]`) on demos-format folders (default: the run's demos and
    /// <run>/rprm/rollouts), validate it on held-out episodes, save it (default:
    /// <run>/rprm/model, with validation.json and validation.png).
    Train {
        /// A demos-format folder (repeatable).
        #[arg(long = "data", value_name = "DIR")]
        data: Vec<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Score every episode of demos-format folders with a trained RPRM: Spearman against labels
    /// and time, failed vs successful episodes (pass folders it did not train on).
    Eval {
        /// The RPRM folder (default: <run>/rprm/model).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long = "data", value_name = "DIR", required = true)]
        data: Vec<PathBuf>,
        /// Write the report (JSON) and a figure (PNG) with this path stem.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Args)]
pub struct LabelArgs {
    /// A demo folder (`vla_rl_envs.demos.v1`: index.json and one safetensors file per episode).
    #[arg(long)]
    demos: PathBuf,
    /// Output folder (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Episodes drawn in labels.png, one panel each: spread evenly over the index, with a failed
    /// episode and one with a keyframe among them when the folder has such episodes.
    #[arg(long, default_value_t = 4)]
    episodes_plot: usize,
}

pub fn run(command: RprmCommand, config: &trainer::config::TrainConfig) -> Result<()> {
    match command {
        RprmCommand::Label(args) => {
            let summary = label(&args.demos, &args.out, args.episodes_plot, &config.rprm.labels)?;
            println!("{summary}");
            Ok(())
        }
        RprmCommand::Collect { out } => trainer::run::rprm::collect_command(config, out.as_deref()),
        RprmCommand::Train { data, out } => trainer::run::rprm::train_command(config, &data, out.as_deref()),
        RprmCommand::Eval { model, data, out } => {
            let model = model.unwrap_or_else(|| trainer::run::rprm::model_dir(config));
            let v = trainer::run::rprm::eval_command(config, &model, &data)?;
            if let Some(stem) = out {
                trainer::run::rprm::write_validation(&v, &stem)?;
            }
            Ok(())
        }
    }
}

#[derive(Serialize)]
struct LabelsFile<'a> {
    format: &'static str,
    demos: String,
    config: &'a LabelConfig,
    episodes: Vec<EpisodeRecord<'a>>,
}

#[derive(Serialize)]
struct EpisodeRecord<'a> {
    /// Relative to the demo folder, as in its index.json.
    path: &'a str,
    task: &'a str,
    success: bool,
    length: usize,
    events: &'a [usize],
    keyframes: &'a [usize],
    progress: &'a [f32],
    milestone: &'a [f32],
    speed: &'a [f32],
    speed_threshold: f32,
}

/// Labels every episode of `demos` into `out`; returns the one-line summary.
fn label(demos: &Path, out: &Path, episodes_plot: usize, cfg: &LabelConfig) -> Result<String> {
    cfg.validate()?;
    let index = DemoIndex::load(demos)?;
    anyhow::ensure!(!index.episodes.is_empty(), "{}: index.json lists no episodes", demos.display());
    let labels: Vec<EpisodeLabels> = index
        .episodes
        .iter()
        .map(|entry| label_episode(&DemoEpisode::load(demos, entry)?, cfg))
        .collect::<Result<_>>()?;

    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let file = LabelsFile {
        format: LABELS_FORMAT,
        demos: demos.display().to_string(),
        config: cfg,
        episodes: index.episodes.iter().zip(&labels).map(|(e, l)| record(e, l)).collect(),
    };
    let json_path = out.join("labels.json");
    std::fs::write(&json_path, serde_json::to_string(&file)?)
        .with_context(|| format!("writing {}", json_path.display()))?;

    let png_path = out.join("labels.png");
    let shown = plotted(&index.episodes, &labels, episodes_plot);
    if shown.is_empty() {
        // No figure asked for: one from an earlier run would not match labels.json.
        let _ = std::fs::remove_file(&png_path);
    } else {
        let panels: Vec<Panel> = shown.iter().map(|&i| panel(&index.episodes[i], &labels[i])).collect();
        let title = format!("RPRM pseudo-labels: {}", demos.display());
        plot::write_png(&png_path, &title, &panels, 2)?;
    }

    let n = labels.len() as f64;
    let failed = index.episodes.iter().filter(|e| !e.success).count();
    let events = labels.iter().map(|l| l.events.len()).sum::<usize>() as f64 / n;
    let keyframes = labels.iter().map(|l| l.keyframes.len()).sum::<usize>() as f64 / n;
    let steps = labels.iter().map(|l| l.progress.len()).sum::<usize>() as f64 / n;
    Ok(format!(
        "labelled {} episodes ({failed} failed) of {}: {events:.2} events and {keyframes:.2} keyframes per \
         episode, {steps:.1} steps on average -> {}{}",
        labels.len(),
        demos.display(),
        json_path.display(),
        if shown.is_empty() { String::new() } else { format!(", {}", png_path.display()) },
    ))
}

fn record<'a>(entry: &'a IndexEntry, l: &'a EpisodeLabels) -> EpisodeRecord<'a> {
    EpisodeRecord {
        path: &entry.path,
        task: &entry.task,
        success: entry.success,
        length: l.progress.len(),
        events: &l.events,
        keyframes: &l.keyframes,
        progress: &l.progress,
        milestone: &l.milestone,
        speed: &l.speed,
        speed_threshold: l.speed_threshold,
    }
}

/// Up to `n` episode indices spread evenly over the index. When none of them failed or none has
/// a keyframe, the first episode that does replaces a pick from the end, so the figure shows
/// those cases too when the folder has them.
fn plotted(episodes: &[IndexEntry], labels: &[EpisodeLabels], n: usize) -> Vec<usize> {
    let n = n.min(episodes.len());
    let mut picks: Vec<usize> = (0..n).map(|k| k * episodes.len() / n).collect();
    let wanted: [&dyn Fn(usize) -> bool; 2] =
        [&|i| !episodes[i].success, &|i| !labels[i].keyframes.is_empty()];
    let mut replace = n;
    for want in wanted {
        if replace == 0 || picks.iter().any(|&i| want(i)) {
            continue;
        }
        if let Some(first) = (0..episodes.len()).find(|&i| want(i) && !picks.contains(&i)) {
            replace -= 1;
            picks[replace] = first;
        }
    }
    picks.sort_unstable();
    picks
}

fn panel(entry: &IndexEntry, l: &EpisodeLabels) -> Panel {
    let line = |values: &[f32]| -> Vec<(f64, f64)> {
        values.iter().enumerate().map(|(t, &v)| (t as f64, f64::from(v))).collect()
    };
    // A per-step state drawn as steps centred on its step: value t spans [t - 0.5, t + 0.5].
    let held = |values: &[f32]| -> Vec<(f64, f64)> {
        let mut points: Vec<(f64, f64)> =
            values.iter().enumerate().map(|(t, &v)| (t as f64 - 0.5, f64::from(v))).collect();
        points.push((values.len() as f64 - 0.5, f64::from(*values.last().expect("≥ 1 step"))));
        points
    };
    // Speed on the labels' [0, 1] scale: divided by the episode's top speed.
    let top = l.speed.iter().copied().fold(0.0f32, f32::max).max(1e-9);
    let speed: Vec<f32> = l.speed.iter().map(|s| s / top).collect();
    let threshold = f64::from(l.speed_threshold / top);
    let last = (l.progress.len() - 1) as f64;
    let gripper: Vec<f32> = l.gripper_closed.iter().map(|&c| if c { 1.0 } else { 0.0 }).collect();
    let on_progress = |ts: &[usize]| -> Vec<(f64, f64)> {
        ts.iter().map(|&t| (t as f64, f64::from(l.progress[t]))).collect()
    };
    // The binary label as dots on the top line where it is 1 (a second 0/1 step curve would
    // hide the gripper's).
    let milestone: Vec<(f64, f64)> =
        l.milestone.iter().enumerate().filter(|(_, &v)| v > 0.5).map(|(t, _)| (t as f64, 1.05)).collect();
    let name = entry.path.trim_end_matches(".safetensors");
    let outcome = if entry.success { "success" } else { "FAILED" };
    // Fixed colours: panels differ in which marker series they have.
    let mut panel = Panel::new(format!("{name} ({outcome})"), "step", "label / scaled value")
        .series(Series::line(format!("speed / {:.1} cm per step", top * 100.0), line(&speed)).colour(0))
        .series(Series::line("keyframe threshold", vec![(0.0, threshold), (last, threshold)]).colour(7))
        .series(Series::steps("gripper closed", held(&gripper)).colour(2))
        .series(Series::line("progress", line(&l.progress)).colour(3))
        .y_range(-0.05, 1.12);
    if !milestone.is_empty() {
        panel = panel.series(Series::markers("binary label = 1", milestone).colour(4));
    }
    if !l.events.is_empty() {
        panel = panel.series(Series::markers("gripper event", on_progress(&l.events)).colour(5));
    }
    if !l.keyframes.is_empty() {
        panel = panel.series(Series::markers("keyframe", on_progress(&l.keyframes)).colour(1));
    }
    panel
}

#[cfg(test)]
mod tests {
    use super::*;
    use rollout::demos::fixture::{write, Episode};

    /// Moves at 2 cm per step, stops at step 5, moves on, closes at step 9.
    fn grasp(task: &str, success: bool) -> Episode {
        let mut ep = Episode::still(task, 14, success);
        let mut x = 0.0f32;
        let mut proprio = Vec::new();
        for t in 0..14 {
            proprio.push([x, 0.0, 0.1, 0.0, 0.0, 0.0, 0.045, 0.045]);
            x += if t == 5 { 0.001 } else { 0.02 };
            ep.actions[t][6] = if t >= 9 { 1.0 } else { -1.0 };
        }
        ep.proprio = Some(proprio);
        ep.gripper_events = Some(vec![9]);
        ep
    }

    #[test]
    fn labels_a_folder_into_json_and_png() {
        let demos = tempfile::tempdir().unwrap();
        write(demos.path(), &[grasp("s/a", true), grasp("s/a", false), grasp("s/b", true)]).unwrap();
        let out = tempfile::tempdir().unwrap();
        let summary = label(demos.path(), out.path(), 2, &LabelConfig::default()).unwrap();
        assert!(summary.contains("labelled 3 episodes (1 failed)"), "{summary}");
        assert!(summary.contains("1.00 events and 1.00 keyframes per episode"), "{summary}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.path().join("labels.json")).unwrap()).unwrap();
        assert_eq!(json["format"], LABELS_FORMAT);
        assert_eq!(json["config"]["failure_scale"], 0.5);
        let episodes = json["episodes"].as_array().unwrap();
        assert_eq!(episodes.len(), 3);
        assert_eq!(episodes[1]["path"], "s/a/0001.safetensors");
        assert_eq!(
            (episodes[1]["success"].as_bool(), episodes[1]["length"].as_u64()),
            (Some(false), Some(14))
        );
        assert_eq!(episodes[0]["events"], serde_json::json!([9]));
        assert_eq!(episodes[0]["keyframes"], serde_json::json!([5]));
        assert_eq!(episodes[0]["progress"].as_array().unwrap().last().unwrap(), 1.0);
        assert!(episodes[1]["progress"].as_array().unwrap().last().unwrap().as_f64().unwrap() < 0.5);
        for key in ["progress", "milestone", "speed"] {
            assert_eq!(episodes[2][key].as_array().unwrap().len(), 14, "{key}");
        }
        let png = std::fs::read(out.path().join("labels.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn the_plot_spreads_over_the_index_and_shows_a_failure_and_a_keyframe() {
        let entry = |success| IndexEntry { path: "p".into(), task: "t".into(), length: 1, success };
        let labels = |keyframes: &[usize]| -> Vec<EpisodeLabels> {
            (0..8)
                .map(|i| EpisodeLabels {
                    progress: vec![0.0],
                    milestone: vec![0.0],
                    speed: vec![0.0],
                    speed_threshold: 0.0,
                    gripper_closed: vec![false],
                    events: vec![],
                    keyframes: if keyframes.contains(&i) { vec![0] } else { vec![] },
                })
                .collect()
        };
        let all_ok: Vec<IndexEntry> = (0..8).map(|_| entry(true)).collect();
        assert_eq!(plotted(&all_ok, &labels(&[]), 4), [0, 2, 4, 6]);
        assert_eq!(plotted(&all_ok, &labels(&[]), 20).len(), 8);
        assert_eq!(plotted(&all_ok, &labels(&[2]), 4), [0, 2, 4, 6], "2 has a keyframe already");
        assert_eq!(plotted(&all_ok, &labels(&[3, 5]), 4), [0, 2, 3, 4]);
        let mut one_failure = all_ok.clone();
        one_failure[7].success = false;
        assert_eq!(plotted(&one_failure, &labels(&[]), 4), [0, 2, 4, 7]);
        assert_eq!(plotted(&one_failure, &labels(&[5]), 4), [0, 2, 5, 7]);
        assert_eq!(plotted(&one_failure, &labels(&[5]), 1), [7]);
        assert_eq!(plotted(&one_failure, &labels(&[]), 0), Vec::<usize>::new());
    }

    #[test]
    fn a_bad_episode_stops_the_command_with_its_name() {
        let demos = tempfile::tempdir().unwrap();
        let mut bad = grasp("s/a", true);
        bad.gripper_events = Some(vec![8]);
        write(demos.path(), &[grasp("s/a", true), bad]).unwrap();
        let out = tempfile::tempdir().unwrap();
        let err = format!("{:#}", label(demos.path(), out.path(), 4, &LabelConfig::default()).unwrap_err());
        assert!(err.contains("s/a/0001.safetensors") && err.contains("gripper_events"), "{err}");
    }
}
