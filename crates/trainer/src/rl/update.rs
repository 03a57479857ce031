//! The PPO update: `epochs` passes over shuffled minibatches of the rollout's samples:
//! teacher-forced scoring of the stored actions (from the cached patch embeddings when vision
//! is frozen), the clipped surrogate + value loss − entropy bonus (`ppo.rs`), gradient
//! clipping; the actor is not stepped during the critic's warm-up; approx-KL early stop.

use std::time::Instant;

use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use tch::Tensor;

use super::ppo::{ppo_losses, Minibatch, PpoConfig, PpoLosses};
use super::rollout::Buffer;
use super::PpoTrainer;
use crate::actors::{Actor, Observation};

/// The update's means over its minibatches, and what it did.
#[derive(Default)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    /// The actor's gradient norm before clipping, at the last optimiser step.
    pub grad_norm: f64,
    minibatches: usize,
    pub epochs: usize,
    /// Minibatches skipped for a non-finite loss.
    pub skipped: usize,
    /// Samples scored, over all epochs.
    pub samples: usize,
    pub seconds: f64,
}

impl UpdateStats {
    fn add(&mut self, l: &PpoLosses) {
        self.policy_loss += l.policy_loss.double_value(&[]);
        self.value_loss += l.value_loss.double_value(&[]);
        self.entropy += l.entropy.double_value(&[]);
        self.approx_kl += l.approx_kl;
        self.clip_fraction += l.clip_fraction;
        self.minibatches += 1;
    }

    fn finish(&mut self, samples: usize, seconds: f64) {
        let m = self.minibatches.max(1) as f64;
        for x in [
            &mut self.policy_loss,
            &mut self.value_loss,
            &mut self.entropy,
            &mut self.approx_kl,
            &mut self.clip_fraction,
        ] {
            *x /= m;
        }
        self.samples = samples;
        self.seconds = seconds.max(1e-9);
    }
}

impl PpoTrainer {
    /// Steps the actor and the critic on the samples `sample_ids` (rows of `buffer`).
    pub(super) fn update(
        &mut self,
        policy: &mut dyn Actor,
        buffer: &Buffer,
        sample_ids: &[usize],
        advantages: &[f32],
        returns: &[f32],
    ) -> Result<UpdateStats> {
        let cfg = self.config.clone();
        let started = Instant::now();
        let samples = sample_ids.len();
        let device = policy.device();
        // Every acted row's observation and action (`buffer.stored_row` maps samples to rows).
        let observations = Observation::cat(&buffer.observations, device)?;
        let actions = Tensor::cat(&buffer.actions, 0).to_device(device);
        let ppo = PpoConfig {
            clip_low: cfg.clip_low,
            clip_high: cfg.clip_high,
            value_clip: (cfg.value_clip > 0.0).then_some(cfg.value_clip),
            value_coef: cfg.value_coef,
            entropy_coef: cfg.entropy_coef,
        };
        let warmup = self.iteration < cfg.critic_warmup_iterations;
        let mut stats = UpdateStats::default();
        let mut order: Vec<usize> = sample_ids.to_vec();
        'epochs: for _ in 0..cfg.epochs {
            stats.epochs += 1;
            order.shuffle(&mut self.rng);
            let mut epoch_kl = Vec::new();
            for (m, idx) in order.chunks(cfg.minibatch_size).enumerate() {
                let stored: Vec<i64> = idx
                    .iter()
                    .map(|&i| buffer.stored_row[i].map(|row| row as i64))
                    .collect::<Option<_>>()
                    .context("an update sample is an idle env's placeholder row")?;
                let rows = Tensor::from_slice(&stored).to_device(device);
                let instructions: Vec<&str> = idx.iter().map(|&i| buffer.instructions[i].as_str()).collect();
                let pick = |v: &[f32]| {
                    Tensor::from_slice(&idx.iter().map(|&i| v[i]).collect::<Vec<f32>>()).to_device(device)
                };
                let scored = policy.score(
                    &observations.select(&rows),
                    &instructions,
                    &actions.index_select(0, &rows),
                    cfg.temperature,
                )?;
                let (old_logp, adv, old_v, ret) =
                    (pick(&buffer.logp), pick(advantages), pick(&buffer.values), pick(returns));
                let losses = ppo_losses(
                    &Minibatch {
                        logp: &scored.logp,
                        old_logp: &old_logp,
                        advantages: &adv,
                        values: &scored.values,
                        old_values: &old_v,
                        returns: &ret,
                        entropy: &scored.entropy,
                    },
                    &ppo,
                );
                let total =
                    if warmup { cfg.value_coef * &losses.value_loss } else { losses.total.shallow_clone() };
                if !total.double_value(&[]).is_finite() {
                    eprintln!("[ppo] non-finite loss in minibatch {m}: update skipped");
                    stats.skipped += 1;
                    self.actor_opt.zero_grad();
                    self.critic_opt.zero_grad();
                    continue;
                }
                (total / cfg.grad_accum as f64).backward();
                stats.add(&losses);
                epoch_kl.push(losses.approx_kl);
                if (m + 1) % cfg.grad_accum == 0 || (m + 1) * cfg.minibatch_size >= samples {
                    if !warmup {
                        stats.grad_norm = self.actor_opt.clip_grad_norm(cfg.max_grad_norm);
                        self.actor_opt.step();
                    }
                    self.critic_opt.clip_grad_norm(cfg.max_grad_norm);
                    self.critic_opt.step();
                    self.actor_opt.zero_grad();
                    self.critic_opt.zero_grad();
                }
            }
            let kl = epoch_kl.iter().sum::<f64>() / epoch_kl.len().max(1) as f64;
            if cfg.target_kl > 0.0 && kl > cfg.target_kl && !warmup {
                break 'epochs;
            }
        }
        stats.finish(samples * stats.epochs, started.elapsed().as_secs_f64());
        Ok(stats)
    }
}
