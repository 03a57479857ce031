//! The vision stage: before behaviour cloning, the towers and the projector learn to read the
//! scene's state from the image. A head on the projected patch embeddings regresses every
//! demo frame's object and fixture positions and the gripper's pose and opening (the demos'
//! `scene_state` and `proprio`, which the simulator gives for free); the head is then dropped.
//! OpenVLA's towers arrive pretrained; the tiny model's start from random weights, and plain SFT
//! must learn where things are from the action labels alone.
//!
//! The head reads the patch embeddings flattened in patch order, so the embeddings need only
//! say what is at each patch and the head learns where each patch is: the LLM, which reads the
//! same embeddings at their positions, gets the same kind of features.

use anyhow::Result;
use dist::{check_batch_size, BatchShard, ProcessGroup};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::Policy;
use crate::actors::SftLog;
use crate::config::VisionStageConfig;
use crate::demos::{DemoSet, StandardisedTargets};
use crate::optim::AdamW;
use crate::progress::LossTracker;

/// Width of the head's hidden layer.
const HEAD_DIM: i64 = 256;
/// Target columns vary by at least this much (metres, radians) before they are standardised:
/// a constant column (the roll of a top-down gripper) is not blown up into noise.
const MIN_STD: f64 = 0.01;

/// Every this-many-th episode (the last of each block) is held out of the stage's batches, to
/// measure how well positions are read on layouts the stage never saw (SFT uses them all).
const HELD_OUT_EVERY: usize = 10;
/// At most this many held-out frames are scored (evenly spaced).
const HELD_OUT_FRAMES: usize = 512;

/// Trains the policy's vision towers and projector on `demos`' scene targets; returns the
/// final loss (standardised mean squared error, mean over the last 20 steps).
pub fn train(
    policy: &mut Policy,
    demos: &DemoSet,
    config: &VisionStageConfig,
    seed: u64,
    log: SftLog<'_>,
    group: &ProcessGroup,
) -> Result<f64> {
    let targets = demos.scene.as_ref().map_err(|why| anyhow::anyhow!("vision stage: {why}"))?;
    let ranks = group.world_size();
    let (train_rows, held_out) = split_rows(demos);
    if group.is_distributed() {
        check_batch_size("vision.batch_size", config.batch_size, train_rows.len(), ranks)?;
    }
    let device = policy.device();
    let StandardisedTargets { values: standardised, weight, std } =
        StandardisedTargets::new(&targets.values, MIN_STD);
    let position_columns =
        Tensor::from_slice(&targets.names.iter().map(|n| is_position(n)).collect::<Vec<bool>>());
    let position = (&weight * position_columns.to_kind(Kind::Float)).to_device(device);
    let (standardised, weight, std) =
        (standardised.to_device(device), weight.to_device(device), std.to_device(device));

    let probe = policy.patch_embeddings(&demos.images.narrow(0, 0, 1))?;
    let (patches, hidden) = (probe.size()[1], probe.size()[2]);
    // Seeded here, so a resumed run's head starts as the uninterrupted run's did.
    tch::manual_seed((seed ^ 0x7669_7369_6f6e) as i64);
    let head_vs = nn::VarStore::new(device);
    let head = nn::seq()
        .add(nn::linear(head_vs.root() / "fc1", patches * hidden, HEAD_DIM, Default::default()))
        .add_fn(|x| x.gelu("none"))
        .add(nn::linear(head_vs.root() / "fc2", HEAD_DIM, targets.names.len() as i64, Default::default()));
    // The LLM gets no gradient here, so AdamW over the whole store moves the vision weights only.
    let mut opt = AdamW::new(&policy.checkpoint.vs, config.lr, 0.0);
    let mut head_opt = AdamW::new(&head_vs, config.lr, 0.0);
    let error_cm = |policy: &Policy, rows: &Tensor| -> Result<f64> {
        let predicted = tch::no_grad(|| -> Result<Tensor> {
            let embeddings = policy.patch_embeddings(&demos.images.index_select(0, rows))?;
            Ok(head.forward(&embeddings.flatten(1, 2)))
        })?;
        let rows = rows.to_device(device);
        let p = position.index_select(0, &rows);
        let metres = (predicted - standardised.index_select(0, &rows)).square() * std.square() * &p;
        Ok((metres.sum(Kind::Float) / p.sum(Kind::Float).clamp_min(1.0)).double_value(&[]).sqrt() * 100.0)
    };
    let every = config.steps.div_ceil(10).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7669_7369_6f6e);
    let mut tracker = LossTracker::new(config.steps);
    for step in 0..config.steps {
        let batch: Vec<i64> = sample(&mut rng, train_rows.len(), config.batch_size.min(train_rows.len()))
            .iter()
            .map(|i| train_rows[i])
            .collect();
        let shard = BatchShard::new(batch.len(), group.rank(), ranks);
        let idx = Tensor::from_slice(shard.take(&batch));
        let pixels = policy.pixel_values(&demos.images.index_select(0, &idx))?;
        let embeddings = policy.checkpoint.model.patch_embeddings(&pixels)?;
        let predicted = head.forward(&embeddings.flatten(1, 2));
        let idx = idx.to_device(device);
        let (target, w) = (standardised.index_select(0, &idx), weight.index_select(0, &idx));
        let squared = (predicted - target).square() * &w;
        // Each sample's mean over its present columns, then the batch mean: every rank's slice
        // mean combines by its sample count (`BatchShard`).
        let per_sample = squared.sum_dim_intlist(1, false, Kind::Float)
            / w.sum_dim_intlist(1, false, Kind::Float).clamp_min(1.0);
        let loss = per_sample.mean(Kind::Float);
        opt.zero_grad();
        head_opt.zero_grad();
        shard.backward(&loss);
        group.mean_gradients(&[&policy.checkpoint.vs, &head_vs], "the vision stage")?;
        opt.clip_grad_norm(1.0);
        head_opt.clip_grad_norm(1.0);
        opt.step();
        head_opt.step();
        // Position error in centimetres (root mean square over present position columns).
        let p = position.index_select(0, &idx);
        let metres = squared.detach() * std.square() * &p;
        let cm2 = metres.sum(Kind::Float) / p.sum(Kind::Float).clamp_min(1.0) * 1e4;
        let mut scalars = [loss.double_value(&[]), cm2.double_value(&[])];
        group.global_means(&mut scalars, &shard)?;
        let [loss, cm2] = scalars;
        let mut logged = vec![("vision/loss", loss), ("vision/position_rmse_cm", cm2.sqrt())];
        if let Some(rows) = held_out.as_ref().filter(|_| (step + 1) % every == 0 || step + 1 == config.steps)
        {
            logged.push(("vision/heldout_position_rmse_cm", error_cm(policy, rows)?));
        }
        log(step, &logged)?;
        tracker.step(loss);
    }
    Ok(tracker.finish())
}

/// The stage's training rows and its held-out frames (`None` below `HELD_OUT_EVERY` episodes):
/// episode k is held out when k % HELD_OUT_EVERY is the last of its block.
fn split_rows(demos: &DemoSet) -> (Vec<i64>, Option<Tensor>) {
    let mut episode = 0;
    let mut last_start = None;
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for (row, &(start, _)) in demos.episode_rows.iter().enumerate() {
        if last_start.is_some_and(|s| s != start) {
            episode += 1;
        }
        last_start = Some(start);
        let hold = demos.episodes >= HELD_OUT_EVERY && episode % HELD_OUT_EVERY == HELD_OUT_EVERY - 1;
        if hold { &mut held } else { &mut train }.push(row as i64);
    }
    if held.is_empty() {
        return (train, None);
    }
    let stride = held.len().div_ceil(HELD_OUT_FRAMES);
    let held: Vec<i64> = held.into_iter().step_by(stride).collect();
    (train, Some(Tensor::from_slice(&held)))
}

/// Columns in metres: `<body>.x|y|z`, the end effector's included (not its angles or fingers).
fn is_position(name: &str) -> bool {
    name.rsplit_once('.').is_some_and(|(_, axis)| matches!(axis, "x" | "y" | "z"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demos::SceneTargets;
    use openvla::OpenVla;
    use tch::Device;

    /// Frames with one bright 8x8 square at a random place; the targets are its centre (as
    /// `cube.x`, `cube.y`) and a column absent from half the frames (NaN: masked out).
    fn square_demos(n: i64) -> DemoSet {
        tch::manual_seed(5);
        let images = Tensor::zeros([n, 64, 64, 3], (Kind::Uint8, Device::Cpu));
        let corners = Tensor::randint(56, [n, 2], (Kind::Int64, Device::Cpu));
        let mut values = Vec::new();
        for i in 0..n {
            let (r, c) = (corners.int64_value(&[i, 0]), corners.int64_value(&[i, 1]));
            let _ = images.get(i).narrow(0, r, 8).narrow(1, c, 8).fill_(255);
            let other = if i % 2 == 0 { 0.05 } else { f32::NAN };
            values.extend([(r + 4) as f32 / 64.0 * 0.3, (c + 4) as f32 / 64.0 * 0.3, other]);
        }
        let samples = n as usize;
        DemoSet {
            images,
            actions: Tensor::zeros([n, 7], (Kind::Float, Device::Cpu)),
            instruction_ids: vec![0; samples],
            instructions: vec!["find the square".into()],
            episodes: 1,
            episode_rows: vec![(0, samples); samples],
            scene: Ok(SceneTargets {
                names: vec!["cube.x".into(), "cube.y".into(), "plate.x".into()],
                values: Tensor::from_slice(&values).view([n, 3]),
            }),
        }
    }

    /// The stage learns where the square is (it can fail: a head that ignores the image, or
    /// gradients that never reach the towers, stay at the variance), moves the towers and the
    /// projector, and leaves the LLM exactly as it was.
    #[test]
    fn learns_positions_moves_the_towers_only() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = Policy::create("tiny", dir.path(), 32, Device::Cpu, 3).unwrap();
        let before: Vec<(String, Tensor)> =
            policy.checkpoint.vs.variables().into_iter().map(|(n, t)| (n, t.copy())).collect();
        let demos = square_demos(96);
        let config = VisionStageConfig { steps: 60, batch_size: 16, lr: 1e-3 };
        let mut losses = Vec::new();
        let mut log = |_step: usize, scalars: &[(&str, f64)]| -> Result<()> {
            losses.push(scalars[0].1);
            Ok(())
        };
        train(&mut policy, &demos, &config, 0, &mut log, &ProcessGroup::single()).unwrap();
        let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
        let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
        assert!(last < 0.5 * first, "loss {first:.3} -> {last:.3}");
        eprintln!("vision stage on squares: loss {first:.3} -> {last:.3}");
        let after = policy.checkpoint.vs.variables();
        for (name, t) in before.iter().filter(|(n, _)| !OpenVla::is_vision_variable(n)) {
            assert!(after[name].equal(t), "{name} moved");
        }
        let moved =
            before.iter().filter(|(n, t)| OpenVla::is_vision_variable(n) && !after[n].equal(t)).count();
        assert!(moved > 10, "only {moved} vision tensors moved");
    }

    #[test]
    fn every_tenth_episode_is_held_out() {
        let mut demos = square_demos(40);
        demos.episode_rows = (0..40).map(|r| (r / 2 * 2, r / 2 * 2 + 2)).collect();
        demos.episodes = 20;
        let (train, held) = split_rows(&demos);
        assert_eq!(Vec::<i64>::try_from(held.unwrap()).unwrap(), [18, 19, 38, 39]);
        assert_eq!(train.len(), 36);
        demos.episodes = 9;
        demos.episode_rows.truncate(18);
        assert!(split_rows(&demos).1.is_none(), "fewer than 10 episodes: none held out");
    }

    #[test]
    fn demos_without_targets_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut policy = Policy::create("tiny", dir.path(), 32, Device::Cpu, 3).unwrap();
        let mut demos = square_demos(4);
        demos.scene = Err("demos/a/0000.safetensors has no `scene_state`".into());
        let config = VisionStageConfig { steps: 1, batch_size: 2, lr: 1e-3 };
        let err =
            train(&mut policy, &demos, &config, 0, &mut |_, _| Ok(()), &ProcessGroup::single()).unwrap_err();
        assert!(format!("{err:#}").contains("demos/a/0000.safetensors has no `scene_state`"), "{err:#}");
    }
}
