//! The PPO update: `epochs` passes over shuffled minibatches of the rollout's samples:
//! teacher-forced scoring of the stored actions (from the cached patch embeddings when vision
//! is frozen), the clipped surrogate + value loss − entropy bonus (`ppo.rs`), gradient
//! clipping; the actor is not stepped during the critic's warm-up; approx-KL early stop.
//!
//! With several ranks, `ppo.minibatch_size` is the global minibatch: every rank holds its own
//! samples, and an epoch has ceil(S / minibatch_size) minibatches for S samples over all
//! ranks, each rank splitting its own shuffled samples into that many near-equal chunks (one
//! may be empty). A rank's loss is scaled by n_k W / N (n_k its samples in the minibatch, N
//! all ranks'), so the mean of the ranks' gradients, all-reduced in flat buckets before
//! clipping, is the gradient of the global minibatch's mean loss: every rank takes the same
//! step a single process would on the union. A non-finite loss on any rank skips the step on
//! all of them (its flag travels with the gradients); the KL early stop and the logged means
//! are sample-weighted over the ranks.

use std::time::Instant;

use anyhow::{Context, Result};
use dist::{ProcessGroup, ReduceOp};
use rand::seq::SliceRandom;
use tch::{nn, Kind, Tensor};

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
    /// Samples scored, over all epochs (with several ranks: all ranks').
    pub samples: usize,
    pub seconds: f64,
    /// With several ranks: every rank's update samples (one epoch's).
    pub global_samples: Option<usize>,
    /// Σ n·(policy, value, entropy, kl, clip) and Σ n over minibatches of n samples: the
    /// sample-weighted means over ranks.
    weighted: [f64; 6],
}

impl UpdateStats {
    fn add(&mut self, l: &PpoLosses, n: usize) {
        let (policy, value, entropy) =
            (l.policy_loss.double_value(&[]), l.value_loss.double_value(&[]), l.entropy.double_value(&[]));
        self.policy_loss += policy;
        self.value_loss += value;
        self.entropy += entropy;
        self.approx_kl += l.approx_kl;
        self.clip_fraction += l.clip_fraction;
        self.minibatches += 1;
        let n = n as f64;
        for (w, x) in
            self.weighted.iter_mut().zip([policy, value, entropy, l.approx_kl, l.clip_fraction, 1.0])
        {
            *w += n * x;
        }
    }

    /// With several ranks: the means over every rank's samples.
    fn finish_global(&mut self, group: &ProcessGroup, global_samples: usize, seconds: f64) -> Result<()> {
        let mut w = self.weighted;
        group.all_reduce_f64(&mut w, ReduceOp::Sum)?;
        let n = w[5].max(1.0);
        self.policy_loss = w[0] / n;
        self.value_loss = w[1] / n;
        self.entropy = w[2] / n;
        self.approx_kl = w[3] / n;
        self.clip_fraction = w[4] / n;
        self.samples = global_samples * self.epochs;
        self.global_samples = Some(global_samples);
        self.seconds = seconds.max(1e-9);
        Ok(())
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

/// With several ranks: how many update samples every rank holds, and so the minibatches of an
/// epoch (module docs).
struct Shards {
    counts: Vec<usize>,
    rank: usize,
    minibatches: usize,
}

impl Shards {
    fn new(group: &ProcessGroup, local: usize, minibatch_size: usize) -> Result<Self> {
        let mut counts = vec![0.0; group.world_size()];
        counts[group.rank()] = local as f64;
        group.all_reduce_f64(&mut counts, ReduceOp::Sum)?;
        let counts: Vec<usize> = counts.into_iter().map(|c| c as usize).collect();
        let total: usize = counts.iter().sum();
        Ok(Self { minibatches: total.div_ceil(minibatch_size), counts, rank: group.rank() })
    }

    fn total(&self) -> usize {
        self.counts.iter().sum()
    }

    /// Samples of rank `k` in minibatch `m`: count / M each, and the remainders dealt one by
    /// one over the minibatches, rank after rank, so that the global minibatches differ by at
    /// most one sample (none is empty: M ≤ S).
    fn chunk(&self, k: usize, m: usize) -> usize {
        let big_m = self.minibatches;
        let offset = self.counts[..k].iter().map(|c| c % big_m).sum::<usize>() % big_m;
        let count = self.counts[k];
        count / big_m + usize::from((m + big_m - offset) % big_m < count % big_m)
    }

    /// This rank's chunks of `order`, each with its loss scale n_k W / N.
    fn split<'a>(&self, order: &'a [usize]) -> Vec<(&'a [usize], Option<f64>)> {
        let w = self.counts.len() as f64;
        let mut start = 0;
        (0..self.minibatches)
            .map(|m| {
                let n = self.chunk(self.rank, m);
                let all: usize = (0..self.counts.len()).map(|k| self.chunk(k, m)).sum();
                let chunk = &order[start..start + n];
                start += n;
                (chunk, Some(n as f64 * w / all.max(1) as f64))
            })
            .collect()
    }
}

/// The variables of `vs` that train, in name order (the same list on every rank).
fn trained_variables(vs: &nn::VarStore) -> Vec<Tensor> {
    let mut vars: Vec<(String, Tensor)> =
        vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter().map(|(_, t)| t).collect()
}

/// Gives every variable a gradient (zeros where none has flowed yet), so every rank reduces
/// the same tensors even when its minibatch left some variable out (or was empty).
fn define_grads(vars: &[Tensor]) {
    let missing: Vec<Tensor> =
        vars.iter().filter(|p| !p.grad().defined()).map(|p| p.sum(Kind::Float) * 0.0).collect();
    if !missing.is_empty() {
        Tensor::stack(&missing, 0).sum(Kind::Float).backward();
    }
}

impl PpoTrainer {
    /// Steps the actor and the critic on the samples `sample_ids` (rows of `buffer`); with
    /// several ranks, on every rank's samples together (module docs).
    pub fn update(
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
        let group = self.group.clone();
        let shards = if group.is_distributed() {
            Some(Shards::new(&group, samples, cfg.minibatch_size)?)
        } else {
            None
        };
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
        // With several ranks, what is all-reduced at each step: the critic's gradients, and
        // the actor's unless it is warming up (it is not stepped then).
        let reduced: Vec<Tensor> = match shards {
            None => Vec::new(),
            Some(_) => {
                let mut vars = trained_variables(policy.critic_vs());
                if !warmup {
                    vars.extend(trained_variables(policy.actor_vs()));
                }
                define_grads(&vars);
                vars
            }
        };
        let mut stats = UpdateStats::default();
        let mut order: Vec<usize> = sample_ids.to_vec();
        // With several ranks: a rank's loss in this optimiser step was not finite.
        let mut bad = false;
        'epochs: for _ in 0..cfg.epochs {
            stats.epochs += 1;
            order.shuffle(&mut self.rng);
            let mut epoch_kl = Vec::new();
            let mut weighted_kl = [0.0f64; 2];
            let minibatches: Vec<(&[usize], Option<f64>)> = match &shards {
                None => order.chunks(cfg.minibatch_size).map(|c| (c, None)).collect(),
                Some(s) => s.split(&order),
            };
            let last = minibatches.len();
            for (m, &(idx, scale)) in minibatches.iter().enumerate() {
                if !idx.is_empty() {
                    let stored: Vec<i64> = idx
                        .iter()
                        .map(|&i| buffer.stored_row[i].map(|row| row as i64))
                        .collect::<Option<_>>()
                        .context("an update sample is an idle env's placeholder row")?;
                    let rows = Tensor::from_slice(&stored).to_device(device);
                    let instructions: Vec<&str> =
                        idx.iter().map(|&i| buffer.instructions[i].as_str()).collect();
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
                    let total = if warmup {
                        cfg.value_coef * &losses.value_loss
                    } else {
                        losses.total.shallow_clone()
                    };
                    if !total.double_value(&[]).is_finite() {
                        eprintln!("[ppo] non-finite loss in minibatch {m}: update skipped");
                        if shards.is_some() {
                            // The step is skipped on every rank, after the all-reduce says so.
                            bad = true;
                        } else {
                            stats.skipped += 1;
                            self.actor_opt.zero_grad();
                            self.critic_opt.zero_grad();
                            continue;
                        }
                    } else {
                        let total = match scale {
                            Some(scale) => total * scale,
                            None => total,
                        };
                        (total / cfg.grad_accum as f64).backward();
                        stats.add(&losses, idx.len());
                        epoch_kl.push(losses.approx_kl);
                        weighted_kl[0] += losses.approx_kl * idx.len() as f64;
                        weighted_kl[1] += idx.len() as f64;
                    }
                }
                if (m + 1) % cfg.grad_accum == 0 || m + 1 == last {
                    if shards.is_some() {
                        let flag = Tensor::from(f32::from(u8::from(bad))).to_device(device);
                        let mut all: Vec<Tensor> = reduced.iter().map(|p| p.grad()).collect();
                        all.push(flag.shallow_clone());
                        group.all_reduce_mean(&all).context("all-reducing the PPO gradients")?;
                        bad = false;
                        if flag.double_value(&[]) > 0.0 {
                            stats.skipped += 1;
                            self.actor_opt.zero_grad();
                            self.critic_opt.zero_grad();
                            continue;
                        }
                    }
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
            let kl = if shards.is_some() {
                group.all_reduce_f64(&mut weighted_kl, ReduceOp::Sum)?;
                weighted_kl[0] / weighted_kl[1].max(1.0)
            } else {
                epoch_kl.iter().sum::<f64>() / epoch_kl.len().max(1) as f64
            };
            if cfg.target_kl > 0.0 && kl > cfg.target_kl && !warmup {
                break 'epochs;
            }
        }
        match &shards {
            Some(s) => stats.finish_global(&group, s.total(), started.elapsed().as_secs_f64())?,
            None => stats.finish(samples * stats.epochs, started.elapsed().as_secs_f64()),
        }
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::Shards;

    #[test]
    fn shards_deal_every_sample_once_into_balanced_minibatches() {
        for (counts, mb) in [(vec![10, 6], 16), (vec![1, 1], 1), (vec![7, 0, 5], 4), (vec![3, 3], 2)] {
            let total: usize = counts.iter().sum();
            let minibatches = total.div_ceil(mb);
            let shards = |rank| Shards { counts: counts.clone(), rank, minibatches };
            let mut sizes = vec![0; minibatches];
            for k in 0..counts.len() {
                let order: Vec<usize> = (0..counts[k]).collect();
                let split = shards(k).split(&order);
                assert_eq!(split.len(), minibatches);
                let mut seen: Vec<usize> = split.iter().flat_map(|(c, _)| c.iter().copied()).collect();
                seen.sort();
                assert_eq!(seen, order, "rank {k} of {counts:?}: every sample once");
                for (m, (c, _)) in split.iter().enumerate() {
                    sizes[m] += c.len();
                }
            }
            let (lo, hi) = (*sizes.iter().min().unwrap(), *sizes.iter().max().unwrap());
            assert!(lo >= 1 && hi - lo <= 1 && hi <= mb, "{counts:?} mb {mb}: minibatches {sizes:?}");
            // The scales n_k W / N average to 1 over the ranks: the mean of the gradients is the
            // global minibatch's.
            for m in 0..minibatches {
                let w = counts.len() as f64;
                let mean: f64 = (0..counts.len())
                    .map(|k| shards(k).split(&(0..counts[k]).collect::<Vec<_>>())[m].1.unwrap())
                    .sum::<f64>()
                    / w;
                assert!((mean - 1.0).abs() < 1e-12, "{counts:?} minibatch {m}: {mean}");
            }
        }
    }
}
