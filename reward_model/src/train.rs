//! Training and validating the RPRM on labelled frames (expert demos and policy rollouts).

use anyhow::{ensure, Result};
use dist::{check_batch_size, BatchShard, ProcessGroup};
use openvla::optim::AdamW;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Kind, Reduction, Tensor};

use crate::metrics::spearman;
use crate::model::Rprm;

/// One episode's frames with their progress targets.
pub struct LabelledEpisode {
    /// Where it came from (the episode file), for errors and plots.
    pub name: String,
    pub instruction: String,
    pub success: bool,
    /// uint8 [T, H, W, 3].
    pub images: Tensor,
    /// Progress label per step, in [0, 1].
    pub targets: Vec<f32>,
}

impl LabelledEpisode {
    pub fn len(&self) -> usize {
        self.targets.len()
    }
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }
}

/// `[rprm.train]`: where the RPRM starts, what it trains on, how long.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RprmTrainConfig {
    /// The VLM it starts from: `sft` (the run's SFT policy: its vision already knows these
    /// scenes), a built-in config name (random weights) or a checkpoint folder.
    pub init: String,
    /// LoRA rank on the LLM's linears (0: train the LLM's own weights).
    pub lora_rank: i64,
    pub lora_alpha: f64,
    /// Train the vision towers and projector too (false: frozen, patch embeddings computed once
    /// and, when they equal the policy's, shared with it during rollouts).
    pub train_vision: bool,
    /// Hidden width of the progress head's MLP.
    pub head_mlp_dim: i64,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Every k-th episode of each folder is held out for validation (whole episodes).
    pub val_every: usize,
    /// Episodes per task of the SFT policy recorded as training data (mostly failures: the
    /// negative examples that keep the model from rewarding busy-looking motion).
    pub rollout_episodes: usize,
    /// Their init states: random layouts of seed `rollout_seed + e`, apart from demos, RL and
    /// evaluation.
    pub rollout_seed: u64,
}

impl Default for RprmTrainConfig {
    /// As configs/default.toml.
    fn default() -> Self {
        Self {
            init: "sft".into(),
            lora_rank: 16,
            lora_alpha: 16.0,
            train_vision: false,
            head_mlp_dim: 128,
            steps: 1500,
            batch_size: 64,
            lr: 3e-4,
            val_every: 10,
            rollout_episodes: 300,
            rollout_seed: 2_000_000_000_000,
        }
    }
}

#[derive(Clone, Debug)]
pub struct TrainSettings {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
}

/// The frames of many episodes, flattened, with the vision part done once when it is frozen.
struct Frames {
    /// Patch embeddings [N, P, hidden] (frozen vision) or uint8 images [N, H, W, 3].
    inputs: Tensor,
    instructions: Vec<String>,
    targets: Tensor,
}

fn frames(rprm: &Rprm, episodes: &[LabelledEpisode]) -> Result<Frames> {
    let mut inputs = Vec::new();
    let mut instructions = Vec::new();
    let mut targets = Vec::new();
    for e in episodes {
        ensure!(
            e.images.size()[0] as usize == e.len(),
            "{}: {} images for {} labels",
            e.name,
            e.images.size()[0],
            e.len()
        );
        inputs.push(if rprm.vision_frozen() {
            rprm.patch_embeddings(&e.images)?
        } else {
            e.images.shallow_clone()
        });
        instructions.extend(std::iter::repeat_n(e.instruction.clone(), e.len()));
        targets.extend_from_slice(&e.targets);
    }
    ensure!(!targets.is_empty(), "no labelled frames to train the RPRM on");
    Ok(Frames {
        inputs: Tensor::cat(&inputs, 0),
        instructions,
        targets: Tensor::from_slice(&targets).to_device(rprm.device()),
    })
}

/// Trains with binary cross-entropy on the soft progress labels; returns the loss per step.
/// With several ranks (`group`) every rank holds all the frames, draws each step's batch as one
/// process does and trains on its slice of it (`dist::batch`: one BCE per frame, so the slice
/// means combine by their frame counts), the gradients averaged over the ranks before
/// clipping: every rank takes one process's steps and returns the whole batches' losses.
pub fn train(
    rprm: &mut Rprm,
    episodes: &[LabelledEpisode],
    settings: &TrainSettings,
    group: &ProcessGroup,
) -> Result<Vec<f64>> {
    let data = frames(rprm, episodes)?;
    let n = data.instructions.len();
    let ranks = group.world_size();
    if group.is_distributed() {
        check_batch_size("rprm.train.batch_size", settings.batch_size, n, ranks)?;
    }
    let mut opts: Vec<AdamW> =
        rprm.trained_stores().into_iter().map(|vs| AdamW::new(vs, settings.lr, 0.0)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    tch::manual_seed(settings.seed as i64);
    let mut order: Vec<usize> = (0..n).collect();
    let mut cursor = n;
    let bar = indicatif::ProgressBar::new(settings.steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "  rprm {bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    let mut losses = Vec::with_capacity(settings.steps);
    for step in 0..settings.steps {
        if cursor + settings.batch_size > n {
            order.shuffle(&mut rng);
            cursor = 0;
        }
        let batch: Vec<i64> =
            order[cursor..(cursor + settings.batch_size).min(n)].iter().map(|&i| i as i64).collect();
        cursor += settings.batch_size;
        let shard = BatchShard::new(batch.len(), group.rank(), ranks);
        let idx = shard.take(&batch);
        let rows = Tensor::from_slice(idx).to_device(rprm.device());
        let instr: Vec<&str> = idx.iter().map(|&i| data.instructions[i as usize].as_str()).collect();
        let inputs = data.inputs.index_select(0, &rows.to_device(data.inputs.device()));
        let patches = if rprm.vision_frozen() { inputs } else { rprm.patch_embeddings_with_grad(&inputs)? };
        let logits = rprm.logits_from_patches(&patches, &instr)?;
        let target = data.targets.index_select(0, &rows);
        let loss = logits.binary_cross_entropy_with_logits::<Tensor>(&target, None, None, Reduction::Mean);
        let mut value = loss.double_value(&[]);
        // With several ranks: the batch's mean loss, and whether any rank's was not finite
        // (then every rank skips the step).
        let mut finite = value.is_finite();
        if group.is_distributed() {
            let mut global = [value, f64::from(u8::from(!finite))];
            group.global_means(&mut global, &shard)?;
            (value, finite) = (global[0], global[1] == 0.0);
        }
        if !finite {
            eprintln!("[rprm] non-finite loss at step {step}: update skipped");
            opts.iter_mut().for_each(AdamW::zero_grad);
            continue;
        }
        shard.backward(&loss);
        group.mean_gradients(&rprm.trained_stores(), "the RPRM")?;
        for opt in opts.iter_mut() {
            opt.clip_grad_norm(1.0);
            opt.step();
            opt.zero_grad();
        }
        losses.push(value);
        if step % 20 == 0 {
            let recent = &losses[losses.len().saturating_sub(50)..];
            bar.set_message(format!("bce {:.4}", recent.iter().sum::<f64>() / recent.len() as f64));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(losses)
}

/// How well predicted progress follows the labels on held-out episodes.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Validation {
    pub episodes: usize,
    pub frames: usize,
    /// Spearman's rank correlation, pooled over the frames of the successful episodes: predicted
    /// progress vs the pseudo-label, and vs normalised time t / (T - 1).
    pub spearman_label: f64,
    pub spearman_time: f64,
    /// Mean of the per-episode Spearman correlations with time (successful episodes).
    pub spearman_time_per_episode: f64,
    pub mse: f64,
    /// Mean predicted progress per step over successful and over failed episodes.
    pub mean_by_step_success: Vec<f64>,
    pub mean_by_step_failure: Vec<f64>,
    /// Among the steps where both exist: the fraction where failed episodes score lower (None
    /// without both kinds of episode).
    pub failure_lower_fraction: Option<f64>,
    pub per_episode: Vec<EpisodeScore>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct EpisodeScore {
    pub name: String,
    pub success: bool,
    pub predicted: Vec<f32>,
    pub target: Vec<f32>,
}

pub fn validate(rprm: &mut Rprm, episodes: &[LabelledEpisode]) -> Result<Validation> {
    let mut report = Validation { episodes: episodes.len(), ..Default::default() };
    let (mut pred_s, mut label_s, mut time_s) = (Vec::new(), Vec::new(), Vec::new());
    // (sum, count) of the predictions at each step, over successful and over failed episodes.
    let mut sums_s: Vec<(f64, usize)> = Vec::new();
    let mut sums_f: Vec<(f64, usize)> = Vec::new();
    let (mut se, mut per_ep_rho) = (0.0, Vec::new());
    for e in episodes {
        let instr = vec![e.instruction.as_str(); e.len()];
        let predicted = rprm.score(&e.images, &instr)?;
        let len = e.len();
        let time: Vec<f64> = (0..len).map(|t| t as f64 / (len.max(2) - 1) as f64).collect();
        for (p, y) in predicted.iter().zip(&e.targets) {
            se += f64::from(p - y).powi(2);
        }
        let sums = if e.success { &mut sums_s } else { &mut sums_f };
        for (t, &p) in predicted.iter().enumerate() {
            if sums.len() <= t {
                sums.push((0.0, 0));
            }
            sums[t].0 += f64::from(p);
            sums[t].1 += 1;
        }
        if e.success {
            let p64: Vec<f64> = predicted.iter().map(|&p| f64::from(p)).collect();
            if len > 2 {
                per_ep_rho.push(spearman(&p64, &time));
            }
            pred_s.extend(p64);
            label_s.extend(e.targets.iter().map(|&y| f64::from(y)));
            time_s.extend(time);
        }
        report.frames += len;
        report.per_episode.push(EpisodeScore {
            name: e.name.clone(),
            success: e.success,
            predicted,
            target: e.targets.clone(),
        });
    }
    report.mse = se / report.frames.max(1) as f64;
    report.spearman_label = spearman(&pred_s, &label_s);
    report.spearman_time = spearman(&pred_s, &time_s);
    report.spearman_time_per_episode = per_ep_rho.iter().sum::<f64>() / per_ep_rho.len().max(1) as f64;
    let mean = |v: &[(f64, usize)]| v.iter().map(|(s, c)| s / *c as f64).collect::<Vec<f64>>();
    report.mean_by_step_success = mean(&sums_s);
    report.mean_by_step_failure = mean(&sums_f);
    let both: Vec<(f64, f64)> =
        report.mean_by_step_success.iter().zip(&report.mean_by_step_failure).map(|(&s, &f)| (s, f)).collect();
    report.failure_lower_fraction =
        (!both.is_empty()).then(|| both.iter().filter(|(s, f)| f < s).count() as f64 / both.len() as f64);
    Ok(report)
}

/// Frames as uint8 images [T, H, W, 3] from raw bytes (the demos reader's layout).
pub fn images_tensor(bytes: &[u8], dims: [usize; 4]) -> Tensor {
    let shape: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
    Tensor::from_slice(bytes).view(shape.as_slice()).to_kind(Kind::Uint8)
}
