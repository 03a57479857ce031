//! What a run records of each PPO iteration: TensorBoard scalars, and one line of
//! `metrics.jsonl` with the run's deterministic numbers (no timings), so two runs of one seed, or
//! a resumed run and an uninterrupted one, compare line by line.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};

use super::tensorboard::EventWriter;
use crate::rl::{IterationReport, PpoTrainer};

/// The iteration's TensorBoard scalars, at step = env steps so far.
pub fn log_iteration(log: &mut EventWriter, r: &IterationReport, step: i64) -> Result<()> {
    if r.lost_episodes > 0 {
        log.add_scalar("rollout/lost_episodes", r.lost_episodes as f32, step)?;
    }
    let u = &r.update;
    let mut scalars: BTreeMap<&str, f64> = BTreeMap::new();
    scalars.insert("rollout/success_rate", r.success_rate());
    scalars.insert("rollout/episodes", r.episodes.len() as f64);
    if !r.episodes.is_empty() {
        let n = r.episodes.len() as f64;
        scalars.insert(
            "rollout/episode_return",
            r.episodes.iter().map(|e| f64::from(e.total_reward)).sum::<f64>() / n,
        );
        scalars.insert(
            "rollout/episode_length",
            r.episodes.iter().map(|e| f64::from(e.length)).sum::<f64>() / n,
        );
    }
    scalars.insert("reward/total_per_step", r.reward_per_step);
    scalars.insert("reward/shaping_per_step", r.shaping_per_step);
    scalars.insert("reward/success_per_step", r.reward_per_step - r.shaping_per_step);
    if let Some((coef, seconds)) = r.shaping {
        scalars.insert("reward/coef", coef);
        scalars.insert("perf/rprm_seconds", seconds);
    }
    scalars.insert("perf/env_steps_per_s", r.env_steps_per_s());
    scalars.insert("perf/action_tokens_per_s", 7.0 * r.rows as f64 / r.rollout_seconds);
    scalars.insert("perf/update_samples_per_s", u.samples as f64 / u.seconds);
    scalars.insert("loss/policy", u.policy_loss);
    scalars.insert("loss/value", u.value_loss);
    scalars.insert("loss/entropy", u.entropy);
    scalars.insert("ppo/approx_kl", u.approx_kl);
    scalars.insert("ppo/clip_fraction", u.clip_fraction);
    scalars.insert("ppo/explained_variance", r.explained_variance);
    scalars.insert("ppo/grad_norm_actor", u.grad_norm);
    scalars.insert("ppo/epochs_run", u.epochs as f64);
    scalars.insert("ppo/samples_used", r.samples_used as f64);
    scalars.insert("ppo/skipped_updates", u.skipped as f64);
    scalars.insert("lr/actor", r.actor_lr);
    scalars.insert("lr/critic", r.critic_lr);
    for (name, value) in &scalars {
        log.add_scalar(name, *value as f32, step)?;
    }
    for (task, p) in &r.task_distribution {
        log.add_scalar(&format!("curriculum/{task}"), *p as f32, step)?;
    }
    for (task, p) in r.task_success() {
        log.add_scalar(&format!("rollout/success_rate/{task}"), p as f32, step)?;
    }
    log.flush()
}

/// Appends the iteration's line to `metrics.jsonl`.
pub fn append(path: &Path, r: &IterationReport, trainer: &PpoTrainer) -> Result<()> {
    use std::io::Write;
    let mut line = serde_json::json!({
        "iteration": trainer.iteration,
        "env_steps": trainer.env_steps,
        "episodes": r.episodes.len(),
        "success_rate": r.success_rate(),
        "policy_loss": r.update.policy_loss,
        "value_loss": r.update.value_loss,
        "approx_kl": r.update.approx_kl,
    });
    if r.shaping.is_some() {
        line["shaping_per_step"] = r.shaping_per_step.into();
    }
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    writeln!(f, "{line}").with_context(|| format!("appending to {}", path.display()))
}

/// Drops the lines of iterations after `iteration` (written after the checkpoint resumed from).
pub fn keep_up_to(path: &Path, iteration: usize) -> Result<()> {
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
