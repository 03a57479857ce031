//! Behaviour cloning of the OpenVLA actor on demonstrations: cross-entropy on the 7 action
//! tokens (the negative log-likelihood of the expert's tokens under the temperature-1 policy).
//! With several ranks each takes its slice of every step's batch (`dist::batch`); every sample
//! has the same 7 tokens, so the mean over tokens is the mean over samples and the ranks'
//! slice means combine by their sample counts.
//!
//! With `sft.goal_position_coef` > 0 a linear head on the hidden state that predicts the first
//! action token (the critic's input) also regresses the positions of the objects the
//! instruction names (`DemoSet::goal_targets`, standardised), and that loss, weighted, joins
//! the cross-entropy. The head trains with the actor (one AdamW, one checkpoint) and is
//! dropped after SFT.
//!
//! With `sft.vision = "frozen"` the towers and projector are frozen and every demo frame is
//! encoded once, before the first step: a step then runs the LLM alone on its batch's kept
//! patch embeddings (what the PPO update does with a rollout's).

use anyhow::Result;
use dist::{check_batch_size, BatchShard, ProcessGroup};
use rand::seq::index::sample;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::Policy;
use crate::actors::SftLog;
use crate::augment::{draw_shifts, shift};
use crate::config::{SftConfig, SftVision};
use crate::demos::{DemoSet, StandardisedTargets};
use crate::run::sft_checkpoint::SftCheckpoints;

/// Trains the policy's weights on `demos`; returns the final loss (mean over the last 20 steps).
pub fn train(
    policy: &mut Policy,
    demos: &DemoSet,
    config: &SftConfig,
    seed: u64,
    log: SftLog<'_>,
    checkpoints: &SftCheckpoints,
    group: &ProcessGroup,
) -> Result<f64> {
    let ranks = group.world_size();
    if group.is_distributed() {
        check_batch_size("sft.batch_size", config.batch_size, demos.len(), ranks)?;
    }
    let stats = demos.action_stats();
    let tokens = demos.action_tokens(&stats, &policy.action_tokenizer)?;
    policy.set_action_stats(stats);
    let hidden = policy.checkpoint.model.config.text_config.hidden_size;
    // Before the optimiser is built: frozen variables get no moments and no updates. The
    // freeze is SFT's alone: the policy leaves as trainable as it came, so that RL in this
    // process (`ppo.train_vision`) trains what RL from the saved `sft/` would.
    let unfreeze_after = config.vision == SftVision::Frozen && !policy.vision_frozen();
    let encoded = match config.vision {
        SftVision::Train => None,
        SftVision::Frozen => {
            policy.freeze_vision();
            Some(encode_frames(policy, &demos.images)?)
        }
    };
    let mut goal = (config.goal_position_coef > 0.0)
        .then(|| GoalHead::new(demos, hidden, policy.device(), seed))
        .transpose()?;
    let mut trained: Vec<&mut nn::VarStore> =
        std::iter::once(&mut policy.checkpoint.vs).chain(goal.as_mut().map(|g| &mut g.vs)).collect();
    let mut state = checkpoints.start(&mut trained, config, seed, group)?;
    for step in state.start..config.steps {
        let batch: Vec<i64> = sample(&mut state.rng, demos.len(), config.batch_size.min(demos.len()))
            .iter()
            .map(|i| i as i64)
            .collect();
        let shard = BatchShard::new(batch.len(), group.rank(), ranks);
        let idx = shard.take(&batch);
        let idx_t = Tensor::from_slice(idx);
        let offsets = draw_shifts(batch.len(), config.random_shift_px, &mut state.rng);
        let instructions: Vec<&str> =
            idx.iter().map(|&i| demos.instructions[demos.instruction_ids[i as usize]].as_str()).collect();
        let targets = tokens.index_select(0, &idx_t);
        let acted = match &encoded {
            Some(patches) => {
                policy.score_patches(&patches.index_select(0, &idx_t), &instructions, &targets, 1.0)?
            }
            None => {
                let images = shift(&demos.images.index_select(0, &idx_t), shard.take(&offsets));
                policy.score(&images, &instructions, &targets, 1.0)?
            }
        };
        let loss = -acted.out.log_probs.mean(Kind::Float);
        let goal_loss = goal.as_ref().map(|g| g.loss(&acted.out.hidden, &idx_t));
        let total = match &goal_loss {
            Some(aux) => &loss + aux * config.goal_position_coef,
            None => loss.shallow_clone(),
        };
        state.opt.zero_grad();
        shard.backward(&total);
        let stores: Vec<&nn::VarStore> =
            std::iter::once(&policy.checkpoint.vs).chain(goal.as_ref().map(|g| &g.vs)).collect();
        group.mean_gradients(&stores, "SFT")?;
        state.opt.clip_grad_norm(1.0);
        state.opt.lr = config.lr_at(step);
        state.opt.step();
        // Fraction of the batch's tokens the greedy policy would get right: probability > 1/2
        // guarantees the argmax, so this is a lower bound that needs no extra forward pass.
        let confident = acted.out.log_probs.gt((0.5f64).ln()).to_kind(Kind::Float).mean(Kind::Float);
        let aux = goal_loss.as_ref().map_or(0.0, |l| l.double_value(&[]));
        let mut scalars = [loss.double_value(&[]), confident.double_value(&[]), aux];
        group.global_means(&mut scalars, &shard)?;
        let [loss, confident, aux] = scalars;
        let mut logged = vec![("sft/loss", loss), ("sft/confident_token_fraction", confident)];
        if goal.is_some() {
            logged.push(("sft/goal_position_loss", aux));
        }
        log(step, &logged)?;
        state.tracker.step(loss);
        checkpoints.after_step(step + 1, config.steps, &stores, &state)?;
    }
    if unfreeze_after {
        policy.unfreeze_vision();
    }
    Ok(state.tracker.finish())
}

/// Every frame of `images` [N, H, W, 3] through the frozen towers and projector, in chunks:
/// [N, P, hidden] patch embeddings, as `Policy::score` computes them from the images.
pub fn encode_frames(policy: &Policy, images: &Tensor) -> Result<Tensor> {
    const CHUNK: i64 = 256;
    let n = images.size()[0];
    let model = &policy.checkpoint.model;
    let per_frame = model.dims.num_patches
        * model.config.text_config.hidden_size
        * model.kind().elt_size_in_bytes() as i64;
    fits_in_memory(n, per_frame, available_memory())?;
    let bar = crate::progress::progress(n as u64, "encode");
    // Written chunk by chunk into one tensor: concatenating the chunks at the end held the
    // encodings twice at its peak, where the memory check counts them once.
    let mut out: Option<Tensor> = None;
    for start in (0..n).step_by(CHUNK as usize) {
        let len = CHUNK.min(n - start);
        let chunk = policy.patch_embeddings(&images.narrow(0, start, len))?;
        let out = out.get_or_insert_with(|| {
            let mut shape = chunk.size();
            shape[0] = n;
            Tensor::empty(shape, (chunk.kind(), chunk.device()))
        });
        out.narrow(0, start, len).copy_(&chunk);
        bar.inc(len as u64);
    }
    bar.finish_and_clear();
    out.ok_or_else(|| anyhow::anyhow!("no frames to encode"))
}

/// Whether `frames` patch embeddings of `per_frame` bytes fit in half of `available` bytes
/// (the demos, the model and the steps' activations need the rest); `None`: not known, go on.
fn fits_in_memory(frames: i64, per_frame: i64, available: Option<u64>) -> Result<()> {
    let bytes = (frames * per_frame) as u64;
    let Some(available) = available else { return Ok(()) };
    anyhow::ensure!(
        bytes <= available / 2,
        "sft.vision = \"frozen\" keeps every demo frame's patch embeddings: {frames} frames x {per_frame} bytes \
         = {:.1} GB, more than half of the {:.1} GB of memory available (use fewer demos, or \
         sft.vision = \"train\", which encodes each batch anew)",
        bytes as f64 / 1e9,
        available as f64 / 1e9
    );
    Ok(())
}

/// `MemAvailable` of /proc/meminfo in bytes (None where there is none: not Linux).
fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The goal-position loss's head and targets.
struct GoalHead {
    vs: nn::VarStore,
    head: nn::Linear,
    /// Standardised targets [N, 5] (0 where missing) and their weights (1 present, 0 missing).
    targets: Tensor,
    weight: Tensor,
}

/// Target columns vary by at least this much (metres) before they are standardised.
const GOAL_MIN_STD: f64 = 0.01;

impl GoalHead {
    fn new(demos: &DemoSet, hidden: i64, device: Device, seed: u64) -> Result<Self> {
        let goal = demos.goal_targets().map_err(|e| anyhow::anyhow!("sft.goal_position_coef > 0: {e:#}"))?;
        let StandardisedTargets { values: targets, weight, .. } =
            StandardisedTargets::new(&goal.values, GOAL_MIN_STD);
        // Seeded here, so a resumed run's head starts as the uninterrupted run's did.
        tch::manual_seed((seed ^ 0x676f_616c) as i64);
        let vs = nn::VarStore::new(device);
        let head = nn::linear(vs.root() / "sft_goal_head", hidden, 5, Default::default());
        Ok(Self { vs, head, targets: targets.to_device(device), weight: weight.to_device(device) })
    }

    /// Mean squared error over the batch's present targets (missing ones count as zero error,
    /// so the mean over a rank's slice combines over ranks as the cross-entropy does).
    fn loss(&self, hidden: &Tensor, rows: &Tensor) -> Tensor {
        let rows = rows.to_device(self.targets.device());
        let predicted = self.head.forward(&hidden.to_kind(Kind::Float));
        let error =
            (predicted - self.targets.index_select(0, &rows)).square() * self.weight.index_select(0, &rows);
        error.mean(Kind::Float)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::demos::SceneTargets;
    use crate::run::sft_checkpoint::SftFingerprint;
    use openvla::OpenVla;

    /// Frames of a cube and a plate at places spread over the image (no draws from the global
    /// generator, which tests running beside this one share); "put the red cube on the plate"
    /// names both.
    fn cube_and_plate(n: i64) -> DemoSet {
        let images = Tensor::zeros([n, 64, 64, 3], (Kind::Uint8, Device::Cpu));
        let mut values = Vec::new();
        for i in 0..n {
            let at = [(i * 37) % 56, (i * 23 + 11) % 56, (i * 41 + 29) % 56, (i * 13 + 5) % 56];
            let _ = images.get(i).narrow(0, at[0], 8).narrow(1, at[1], 8).fill_(255);
            let _ = images.get(i).narrow(0, at[2], 8).narrow(1, at[3], 8).narrow(2, 0, 1).fill_(128);
            let m = |k: usize| (at[k] + 4) as f32 / 64.0 * 0.3;
            values.extend([m(0), m(1), 0.02, m(2), m(3)]);
        }
        let samples = n as usize;
        let actions: Vec<f32> = (0..n * 7).map(|k| ((k * 29 % 200) as f32 - 100.0) / 100.0).collect();
        DemoSet {
            images,
            actions: Tensor::from_slice(&actions).view([n, 7]),
            instruction_ids: vec![0; samples],
            instructions: vec!["put the red cube on the plate".into()],
            episodes: 1,
            episode_rows: vec![(0, samples); samples],
            scene: Ok(SceneTargets {
                names: ["red_cube.x", "red_cube.y", "red_cube.z", "plate.x", "plate.y"]
                    .map(String::from)
                    .to_vec(),
                values: Tensor::from_slice(&values).view([n, 5]),
            }),
        }
    }

    /// Kept encodings that would take more than half the free memory are refused before any
    /// is computed, with the sizes and the way out; unknown memory does not stop a run.
    #[test]
    fn kept_encodings_must_fit_in_half_the_free_memory() {
        // OpenVLA-7B's 256 patches x 4096 f32 (4 MiB a frame), 80,000 frames, 24 GB free.
        let err = format!("{:#}", fits_in_memory(80_000, 256 * 4096 * 4, Some(24_000_000_000)).unwrap_err());
        assert!(
            err.contains("80000 frames") && err.contains("335.5 GB") && err.contains("sft.vision"),
            "{err}"
        );
        // The tiny model's 64 x 128 f32 fit.
        fits_in_memory(80_000, 64 * 128 * 4, Some(24_000_000_000)).unwrap();
        fits_in_memory(80_000, 256 * 4096 * 4, None).unwrap();
    }

    /// The actor's variables by name, as plain numbers.
    fn weights(p: &Policy) -> Vec<(String, Vec<f32>)> {
        let mut v: Vec<_> = p
            .checkpoint
            .vs
            .variables()
            .into_iter()
            .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The kept encodings are each frame's patch embeddings, in order, across the chunks they
    /// are computed in (300 frames: a chunk of 256, then 44).
    #[test]
    fn kept_encodings_are_each_frames_patch_embeddings_across_chunks() {
        let demos = cube_and_plate(300);
        let scratch = tempfile::tempdir().unwrap();
        let policy = Policy::create("tiny", scratch.path(), 32, Device::Cpu, 4).unwrap();
        let kept = encode_frames(&policy, &demos.images).unwrap();
        assert_eq!(kept.size()[0], 300);
        for i in [0, 255, 256, 299] {
            let alone = policy.patch_embeddings(&demos.images.narrow(0, i, 1)).unwrap();
            assert!(kept.narrow(0, i, 1).allclose(&alone, 1e-5, 1e-6, false), "frame {i}");
        }
    }

    /// Frozen-vision SFT trains on the frames' encodings kept from before the first step: its
    /// first loss is the image path's (same weights, same batch), its towers and projector end
    /// as they began while the LLM moves, and a killed run continues exactly.
    #[test]
    fn frozen_vision_sft_trains_the_llm_on_kept_encodings_and_resumes_exactly() {
        let demos = cube_and_plate(64);
        let mut config = TrainConfig::load(None, &[]).unwrap().sft;
        (config.steps, config.batch_size, config.lr) = (12, 16, 1e-3);
        let group = ProcessGroup::single();
        let scratch = tempfile::tempdir().unwrap();
        let run = |vision: SftVision, checkpoints: &SftCheckpoints, stop_at: usize| {
            let config = SftConfig { vision, ..config.clone() };
            let mut policy = Policy::create("tiny", scratch.path(), 32, Device::Cpu, 4).unwrap();
            let mut losses = Vec::new();
            let mut log = |step: usize, scalars: &[(&str, f64)]| -> Result<()> {
                anyhow::ensure!(step < stop_at, "killed");
                losses.extend(scalars.iter().filter(|(k, _)| *k == "sft/loss").map(|s| s.1));
                Ok(())
            };
            let finished = train(&mut policy, &demos, &config, 4, &mut log, checkpoints, &group).is_ok();
            (policy, losses, finished)
        };
        let initial = weights(&Policy::create("tiny", scratch.path(), 32, Device::Cpu, 4).unwrap());
        let (trained, trained_losses, _) = run(SftVision::Train, &SftCheckpoints::none(), usize::MAX);
        let (frozen, frozen_losses, _) = run(SftVision::Frozen, &SftCheckpoints::none(), usize::MAX);
        assert!(
            (trained_losses[0] - frozen_losses[0]).abs() < 1e-5,
            "first losses {} (images) and {} (kept encodings)",
            trained_losses[0],
            frozen_losses[0]
        );
        // Which variables moved: (vision, LLM and the rest) counts.
        let moved = |p: &Policy| {
            initial.iter().zip(&weights(p)).filter(|((_, before), (_, after))| before != after).fold(
                (0, 0),
                |(vision, other), ((name, _), _)| {
                    if OpenVla::is_vision_variable(name) {
                        (vision + 1, other)
                    } else {
                        (vision, other + 1)
                    }
                },
            )
        };
        let (frozen_vision, frozen_other) = moved(&frozen);
        let (trained_vision, _) = moved(&trained);
        assert_eq!(frozen_vision, 0, "frozen SFT moved vision variables");
        assert!(trained_vision > 0, "the image path trained no vision variable: the check could not fail");
        assert!(frozen_other > 0, "frozen SFT trained nothing");
        assert!(!frozen.vision_frozen(), "frozen SFT left the towers frozen for what follows it");

        let config = SftConfig { vision: SftVision::Frozen, ..config.clone() };
        let fingerprint = SftFingerprint::new("openvla", "tiny", 4, demos.identity(), &config);
        let checkpoints = SftCheckpoints::new(scratch.path().join("sft-checkpoint"), 5, fingerprint, true);
        assert!(!run(SftVision::Frozen, &checkpoints, 7).2, "the run was not killed");
        let (resumed, _, finished) = run(SftVision::Frozen, &checkpoints, usize::MAX);
        assert!(
            finished && weights(&resumed) == weights(&frozen),
            "the resumed SFT left the uninterrupted one"
        );
    }

    /// With the goal-position loss the SFT logs it every step and trains its head (a loss that
    /// reached no variable would leave the head's first-step error in place); a run stopped
    /// after its checkpoint and rerun ends with the uninterrupted run's weights, the head's
    /// included in the checkpoint. (That the hidden state learns the positions is measured on
    /// the two lifts, docs/log/2026-12-18.md: the loss fell from ~1 to 0.023 over 4000 steps; 60
    /// steps here are too few to assert it.)
    #[test]
    fn the_goal_position_loss_trains_and_resumes_exactly() {
        let demos = cube_and_plate(64);
        let mut config = TrainConfig::load(None, &[]).unwrap().sft;
        (config.steps, config.batch_size, config.lr, config.goal_position_coef) = (60, 16, 1e-3, 1.0);
        let group = ProcessGroup::single();
        let scratch = tempfile::tempdir().unwrap();
        let mut whole = Policy::create("tiny", scratch.path(), 32, Device::Cpu, 4).unwrap();
        let mut goal_losses = Vec::new();
        let mut log = |_: usize, scalars: &[(&str, f64)]| -> Result<()> {
            goal_losses.extend(scalars.iter().filter(|(k, _)| *k == "sft/goal_position_loss").map(|s| s.1));
            Ok(())
        };
        train(&mut whole, &demos, &config, 4, &mut log, &SftCheckpoints::none(), &group).unwrap();
        assert_eq!(goal_losses.len(), 60);
        // Medians: at lr 1e-3 single steps spike (0.63 to 3.3 at step 57 on an AMD EPYC, whose
        // float rounding differs from the Xeon's), and a mean of the last ten can catch one.
        let median = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let (first, last) = (median(&goal_losses[..5]), median(&goal_losses[40..]));
        assert!(last < 0.5 * first, "the goal-position head did not train: {goal_losses:?}");

        let dir = scratch.path().join("sft-checkpoint");
        let fingerprint = SftFingerprint::new("openvla", "tiny", 4, demos.identity(), &config);
        let checkpoints = SftCheckpoints::new(dir.clone(), 25, fingerprint, true);
        let mut killed = Policy::create("tiny", scratch.path(), 32, Device::Cpu, 4).unwrap();
        let mut stop = |step: usize, _: &[(&str, f64)]| -> Result<()> {
            anyhow::ensure!(step < 30, "killed");
            Ok(())
        };
        assert!(train(&mut killed, &demos, &config, 4, &mut stop, &checkpoints, &group).is_err());
        let saved = Tensor::read_safetensors(dir.join("weights.safetensors")).unwrap();
        assert!(
            saved.iter().any(|(n, _)| n.starts_with("sft_goal_head.")),
            "the head is not in the checkpoint"
        );
        let mut resumed = Policy::create("tiny", scratch.path(), 32, Device::Cpu, 4).unwrap();
        train(&mut resumed, &demos, &config, 4, &mut |_, _| Ok(()), &checkpoints, &group).unwrap();
        assert!(weights(&resumed) == weights(&whole), "the resumed SFT left the uninterrupted one");
    }
}
