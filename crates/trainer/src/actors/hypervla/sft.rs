//! Behaviour cloning of the HyperVLA actor: MSE on the normalised continuous actions and BCE on
//! the gripper logit, for every step of the action chunk, each sample through the policy its
//! episode's context generates. With several ranks each takes its slice of every step's batch
//! (`dist::batch`); every sample has the same chunk of actions, so both means are means over
//! samples and the ranks' slice means combine by their sample counts.

use anyhow::Result;
use dist::{check_batch_size, BatchShard, ProcessGroup};
use rand::seq::index::sample;
use tch::{Kind, Tensor};

use super::HyperPolicy;
use crate::actors::SftLog;
use crate::augment::{draw_shifts, shift};
use crate::config::SftConfig;
use crate::demos::DemoSet;
use crate::run::sft_checkpoint::SftCheckpoints;

/// HyperVLA behaviour cloning; every variable trains (the frozen text table aside), the shared
/// ViT included. Returns the final loss (mean over the last 20 steps).
pub fn train(
    policy: &mut HyperPolicy,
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
    policy.set_action_stats(stats.clone());
    let c = policy.model().config.clone();
    let (a, chunk) = (c.action_dim, c.action_chunk);
    // Targets [N, 7]: normalised motion, gripper 1 = close.
    let raw = Vec::<f32>::try_from(demos.actions.flatten(0, -1))?;
    let targets: Vec<f32> = raw
        .chunks(7)
        .flat_map(|row| {
            let row64: Vec<f64> = row.iter().map(|&x| f64::from(x)).collect();
            let mut t: Vec<f32> = crate::demos::normalize(&row64, &stats).iter().map(|&x| x as f32).collect();
            t[6] = f32::from(row[6] > 0.0);
            t
        })
        .collect();
    let targets = Tensor::from_slice(&targets).view([-1, 7]);
    let device = policy.device();
    let mut state = checkpoints.start(&mut [&mut policy.checkpoint.vs], config, seed, group)?;
    for step in state.start..config.steps {
        let batch: Vec<usize> =
            sample(&mut state.rng, demos.len(), config.batch_size.min(demos.len())).into_vec();
        let shard = BatchShard::new(batch.len(), group.rank(), ranks);
        let idx = shard.take(&batch);
        let b = idx.len() as i64;
        let firsts: Vec<i64> = idx.iter().map(|&i| demos.episode_rows[i].0 as i64).collect();
        let rows: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
        // Each frame and its episode's first frame shifted by offsets of their own (drawn for
        // the whole batch on every rank), then one ViT pass over both.
        let offsets = draw_shifts(2 * batch.len(), config.random_shift_px, &mut state.rng);
        let (frame_offsets, first_offsets) = offsets.split_at(batch.len());
        let offsets = [shard.take(frame_offsets), shard.take(first_offsets)].concat();
        let images = demos.images.index_select(0, &Tensor::from_slice(&[rows.clone(), firsts].concat()));
        let images = shift(&images, &offsets);
        let (class, patches) = policy.frames(&images)?;
        let instructions: Vec<&str> =
            idx.iter().map(|&i| demos.instructions[demos.instruction_ids[i]].as_str()).collect();
        let weights = policy.generate(&instructions, &class.narrow(0, b, b))?;
        let head = policy.model().step(&weights, &patches.narrow(0, 0, b)).head;
        // Chunk step j's target is the episode's action j steps later (its last action past the end).
        let chunk_rows: Vec<i64> = (0..chunk)
            .flat_map(|j| idx.iter().map(move |&i| i as i64 + j))
            .zip((0..chunk).flat_map(|_| idx.iter()))
            .map(|(r, &i)| r.min(demos.episode_rows[i].1 as i64 - 1))
            .collect();
        let target = targets
            .index_select(0, &Tensor::from_slice(&chunk_rows))
            .view([chunk, b, 7])
            .transpose(0, 1)
            .to_device(device);
        let mse = (head.narrow(2, 0, a - 1) - target.narrow(2, 0, a - 1)).square().mean(Kind::Float);
        let bce = head.select(2, a - 1).binary_cross_entropy_with_logits::<Tensor>(
            &target.select(2, a - 1),
            None,
            None,
            tch::Reduction::Mean,
        );
        let loss = &mse + &bce;
        state.opt.zero_grad();
        shard.backward(&loss);
        group.mean_gradients(&[&policy.checkpoint.vs], "SFT")?;
        state.opt.clip_grad_norm(1.0);
        state.opt.lr = config.lr_at(step);
        state.opt.step();
        let mut scalars = [loss.double_value(&[]), mse.double_value(&[]), bce.double_value(&[])];
        group.global_means(&mut scalars, &shard)?;
        let [loss, mse, bce] = scalars;
        log(step, &[("sft/loss", loss), ("sft/action_mse", mse), ("sft/gripper_bce", bce)])?;
        state.tracker.step(loss);
        checkpoints.after_step(step + 1, config.steps, &[&policy.checkpoint.vs], &state)?;
    }
    Ok(state.tracker.finish())
}
