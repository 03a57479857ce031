//! Behaviour cloning of the OpenVLA actor on demonstrations: cross-entropy on the 7 action
//! tokens (the negative log-likelihood of the expert's tokens under the temperature-1 policy).
//! With several ranks each takes its slice of every step's batch (`dist::batch`); every sample
//! has the same 7 tokens, so the mean over tokens is the mean over samples and the ranks'
//! slice means combine by their sample counts.

use anyhow::Result;
use dist::{check_batch_size, BatchShard, ProcessGroup};
use rand::seq::index::sample;
use tch::{Kind, Tensor};

use super::Policy;
use crate::actors::SftLog;
use crate::augment::{draw_shifts, shift};
use crate::config::SftConfig;
use crate::demos::DemoSet;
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
    let mut state = checkpoints.start(&mut policy.checkpoint.vs, config, seed, group)?;
    for step in state.start..config.steps {
        let batch: Vec<i64> = sample(&mut state.rng, demos.len(), config.batch_size.min(demos.len()))
            .iter()
            .map(|i| i as i64)
            .collect();
        let shard = BatchShard::new(batch.len(), group.rank(), ranks);
        let idx = shard.take(&batch);
        let idx_t = Tensor::from_slice(idx);
        let offsets = draw_shifts(batch.len(), config.random_shift_px, &mut state.rng);
        let images = shift(&demos.images.index_select(0, &idx_t), shard.take(&offsets));
        let instructions: Vec<&str> =
            idx.iter().map(|&i| demos.instructions[demos.instruction_ids[i as usize]].as_str()).collect();
        let acted = policy.score(&images, &instructions, &tokens.index_select(0, &idx_t), 1.0)?;
        let loss = -acted.out.log_probs.mean(Kind::Float);
        state.opt.zero_grad();
        shard.backward(&loss);
        group.mean_gradients(&[&policy.checkpoint.vs], "SFT")?;
        state.opt.clip_grad_norm(1.0);
        state.opt.lr = config.lr_at(step);
        state.opt.step();
        // Fraction of the batch's tokens the greedy policy would get right: probability > 1/2
        // guarantees the argmax, so this is a lower bound that needs no extra forward pass.
        let confident = acted.out.log_probs.gt((0.5f64).ln()).to_kind(Kind::Float).mean(Kind::Float);
        let mut scalars = [loss.double_value(&[]), confident.double_value(&[])];
        group.global_means(&mut scalars, &shard)?;
        let [loss, confident] = scalars;
        log(step, &[("sft/loss", loss), ("sft/confident_token_fraction", confident)])?;
        state.tracker.step(loss);
        checkpoints.after_step(step + 1, config.steps, &policy.checkpoint.vs, &state)?;
    }
    Ok(state.tracker.finish())
}
