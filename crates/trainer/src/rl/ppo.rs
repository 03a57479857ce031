//! The PPO objective (Schulman et al. 2017), term by term, on one minibatch.
//!
//! Inputs are per-sample tensors [B]: log-probabilities of the taken actions under the current
//! policy (`logp`, with gradients) and under the rollout policy (`old_logp`, stored when the
//! action was sampled, never recomputed: recomputing them in the same pass is what made VLA-RL's
//! ratio always 1), advantages, value predictions now and at rollout time, returns and entropy.
//! For an action of 7 tokens, `logp` is the sum of its token log-probabilities.

use tch::{Kind, Tensor};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PpoConfig {
    /// Lower clip ε_low: the ratio is kept above 1 − ε_low for negative advantages.
    pub clip_low: f64,
    /// Upper clip ε_high (= ε_low for symmetric PPO; larger, as in VLA-RL's dev-ppo, favours
    /// exploration).
    pub clip_high: f64,
    /// Clip of the value prediction around its rollout value (`None`: unclipped loss).
    pub value_clip: Option<f64>,
    /// c1 in L = L_clip + c1 L_V − c2 H.
    pub value_coef: f64,
    /// c2 in L = L_clip + c1 L_V − c2 H.
    pub entropy_coef: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self { clip_low: 0.2, clip_high: 0.2, value_clip: Some(0.2), value_coef: 0.5, entropy_coef: 0.0 }
    }
}

/// One minibatch's losses (scalars with gradients) and diagnostics (plain numbers).
pub struct PpoLosses {
    /// −E[min(r A, clip(r, 1−ε_low, 1+ε_high) A)].
    pub policy_loss: Tensor,
    /// ½ E[max((V − R)², (V_clipped − R)²)] (or unclipped).
    pub value_loss: Tensor,
    /// E[H] of the policy (maximised through −c2 H).
    pub entropy: Tensor,
    /// policy_loss + c1 value_loss − c2 entropy.
    pub total: Tensor,
    /// E[(r − 1) − log r]: the low-variance approximate KL(old ‖ new) estimator (k3).
    pub approx_kl: f64,
    /// Fraction of samples whose ratio was clipped.
    pub clip_fraction: f64,
}

pub struct Minibatch<'a> {
    pub logp: &'a Tensor,
    pub old_logp: &'a Tensor,
    pub advantages: &'a Tensor,
    pub values: &'a Tensor,
    pub old_values: &'a Tensor,
    pub returns: &'a Tensor,
    pub entropy: &'a Tensor,
}

pub fn ppo_losses(batch: &Minibatch<'_>, config: &PpoConfig) -> PpoLosses {
    let log_ratio = batch.logp - batch.old_logp;
    let ratio = log_ratio.exp();
    let unclipped = &ratio * batch.advantages;
    let clipped = ratio.clamp(1.0 - config.clip_low, 1.0 + config.clip_high) * batch.advantages;
    let policy_loss = -unclipped.minimum(&clipped).mean(Kind::Float);

    let value_error = (batch.values - batch.returns).square();
    let value_loss = match config.value_clip {
        Some(clip) => {
            let v_clipped = batch.old_values + (batch.values - batch.old_values).clamp(-clip, clip);
            0.5 * value_error.maximum(&(v_clipped - batch.returns).square()).mean(Kind::Float)
        }
        None => 0.5 * value_error.mean(Kind::Float),
    };
    let entropy = batch.entropy.mean(Kind::Float);
    let total = &policy_loss + config.value_coef * &value_loss - config.entropy_coef * &entropy;

    let (approx_kl, clip_fraction) = tch::no_grad(|| {
        let kl = ((&ratio - 1.0) - &log_ratio).mean(Kind::Float).double_value(&[]);
        let outside = ratio.lt(1.0 - config.clip_low).logical_or(&ratio.gt(1.0 + config.clip_high));
        (kl, outside.to_kind(Kind::Float).mean(Kind::Float).double_value(&[]))
    });
    PpoLosses { policy_loss, value_loss, entropy, total, approx_kl, clip_fraction }
}

/// 1 − Var[R − V] / Var[R]: how much of the returns' variance the critic explains (1 is perfect,
/// ≤ 0 means no better than a constant).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let var = |x: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = x.collect();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n
    };
    let var_returns = var(&mut returns.iter().map(|&r| r as f64));
    if var_returns == 0.0 {
        return f64::NAN;
    }
    let var_residual = var(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64));
    1.0 - var_residual / var_returns
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(values: &[f32]) -> Tensor {
        Tensor::from_slice(values)
    }

    #[test]
    fn the_ratio_uses_the_stored_old_logp_and_clipping_acts() {
        // Ratios: e^0.5 ≈ 1.65 (clipped at 1.2 for A > 0), e^-0.5 ≈ 0.61 (clipped at 0.8 for
        // A < 0), 1.0 (inside).
        let logp = t(&[0.0, 0.0, 0.0]).set_requires_grad(true);
        let old = t(&[-0.5, 0.5, 0.0]);
        let adv = t(&[1.0, -1.0, 2.0]);
        let zeros = t(&[0.0, 0.0, 0.0]);
        let batch = Minibatch {
            logp: &logp,
            old_logp: &old,
            advantages: &adv,
            values: &zeros,
            old_values: &zeros,
            returns: &zeros,
            entropy: &zeros,
        };
        let out = ppo_losses(&batch, &PpoConfig::default());
        let expected = -(1.2 * 1.0 - 0.8 * 1.0 + 1.0 * 2.0) / 3.0;
        assert!((out.policy_loss.double_value(&[]) - expected).abs() < 1e-6);
        assert!((out.clip_fraction - 2.0 / 3.0).abs() < 1e-6);
        // Clipped samples pass no gradient; the unclipped one passes A/3.
        out.policy_loss.backward();
        let g: Vec<f32> = Vec::try_from(logp.grad()).unwrap();
        assert!(g[0].abs() < 1e-7 && g[1].abs() < 1e-7 && (g[2] + 2.0 / 3.0).abs() < 1e-6, "{g:?}");
        // k3 estimator of KL on these ratios.
        let r: [f64; 3] = [0.5f64.exp(), (-0.5f64).exp(), 1.0];
        let kl: f64 = r.iter().map(|r| (r - 1.0) - r.ln()).sum::<f64>() / 3.0;
        assert!((out.approx_kl - kl).abs() < 1e-6);
    }

    #[test]
    fn asymmetric_clip_and_value_clipping() {
        let logp = t(&[0.3]);
        let old = t(&[0.0]);
        let adv = t(&[1.0]);
        let v = t(&[1.0]);
        let v_old = t(&[0.0]);
        let ret = t(&[2.0]);
        let ent = t(&[0.7]);
        let batch = Minibatch {
            logp: &logp,
            old_logp: &old,
            advantages: &adv,
            values: &v,
            old_values: &v_old,
            returns: &ret,
            entropy: &ent,
        };
        let config = PpoConfig { clip_high: 0.4, entropy_coef: 0.1, ..Default::default() };
        let out = ppo_losses(&batch, &config);
        // e^0.3 = 1.35 < 1.4: not clipped by the wider upper bound.
        assert!((out.policy_loss.double_value(&[]) + 0.3f64.exp()).abs() < 1e-6);
        // V clipped to 0.2: max((1-2)², (0.2-2)²)/2 = 1.62.
        assert!((out.value_loss.double_value(&[]) - 1.62).abs() < 1e-6);
        let total = -0.3f64.exp() + 0.5 * 1.62 - 0.1 * 0.7;
        assert!((out.total.double_value(&[]) - total).abs() < 1e-6);
    }

    #[test]
    fn explained_variance_is_one_for_a_perfect_critic_and_zero_for_a_constant() {
        let returns = [1.0, 2.0, 3.0, 4.0];
        assert!((explained_variance(&returns, &returns) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[2.5; 4], &returns).abs() < 1e-12);
    }
}
