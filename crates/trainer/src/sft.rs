//! Behaviour cloning of the VLA on demonstrations: cross-entropy on the 7 action tokens
//! (the negative log-likelihood of the expert's tokens under the temperature-1 policy).

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Tensor};

use crate::config::SftConfig;
use crate::demos::DemoSet;
use crate::optim::AdamW;
use crate::policy::Policy;
use crate::tensorboard::EventWriter;

/// Trains the policy's weights on `demos`; returns the final loss (mean over the last 20 steps).
pub fn train(
    policy: &mut Policy,
    demos: &DemoSet,
    config: &SftConfig,
    seed: u64,
    log: &mut EventWriter,
) -> Result<f64> {
    policy.action_stats = demos.action_stats();
    let tokens = demos.action_tokens(&policy.action_stats, &policy.action_tokenizer)?;
    let mut opt = AdamW::new(&policy.checkpoint.vs, config.lr, config.weight_decay);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let bar = progress(config.steps as u64, "SFT");
    let mut recent = std::collections::VecDeque::new();
    for step in 0..config.steps {
        let idx: Vec<i64> = sample(&mut rng, demos.len(), config.batch_size.min(demos.len()))
            .iter()
            .map(|i| i as i64)
            .collect();
        let idx_t = Tensor::from_slice(&idx);
        let images = demos.images.index_select(0, &idx_t);
        let instructions: Vec<&str> =
            idx.iter().map(|&i| demos.instructions[demos.instruction_ids[i as usize]].as_str()).collect();
        let acted = policy.score(&images, &instructions, &tokens.index_select(0, &idx_t), 1.0)?;
        let loss = -acted.out.log_probs.mean(Kind::Float);
        opt.zero_grad();
        loss.backward();
        opt.clip_grad_norm(1.0);
        opt.step();
        let loss = loss.double_value(&[]);
        // Fraction of the batch's tokens the greedy policy would get right: probability > 1/2
        // guarantees the argmax, so this is a lower bound that needs no extra forward pass.
        let confident =
            acted.out.log_probs.gt((0.5f64).ln()).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
        log.add_scalar("sft/loss", loss as f32, step as i64)?;
        log.add_scalar("sft/confident_token_fraction", confident as f32, step as i64)?;
        recent.push_back(loss);
        if recent.len() > 20 {
            recent.pop_front();
        }
        bar.set_message(format!("loss {loss:.3}"));
        bar.inc(1);
    }
    bar.finish();
    log.flush()?;
    Ok(recent.iter().sum::<f64>() / recent.len().max(1) as f64)
}

pub fn progress(total: u64, stage: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{stage:>6} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}] {{msg}}"
        ))
        .expect("valid template"),
    );
    bar
}
