//! The actions of a base-policy step as a distribution: for RL, a Gaussian over the normalised
//! continuous dimensions (mean from the head, state-independent learned log σ) times a Bernoulli
//! gripper (the head's logit), so log π(a|s) trains the hypernetwork through the generated
//! weights. Temperature scales σ and the gripper logit's inverse; 0 is the deterministic action.

use tch::{Kind, Tensor};

const LOG_2PI: f64 = 1.837_877_066_409_345_3;

pub struct ActionDistribution {
    /// [B, A-1] normalised continuous means.
    pub mean: Tensor,
    /// log σ (temperature included).
    pub log_std: Tensor,
    /// [B] gripper logits (temperature included).
    pub gripper_logit: Tensor,
    temperature: f64,
}

impl ActionDistribution {
    /// `head` [B, chunk, A] (the first chunk step is acted on), `log_std`.
    pub fn new(head: &Tensor, log_std: &Tensor, temperature: f64) -> Self {
        let first = head.select(1, 0);
        let a = first.size()[1];
        let t = temperature.max(1e-6);
        Self {
            mean: first.narrow(1, 0, a - 1),
            log_std: log_std + t.ln(),
            gripper_logit: first.select(1, a - 1) / t,
            temperature,
        }
    }

    /// [B, A]: continuous samples, then the gripper as 0 (open) / 1 (close).
    pub fn sample(&self) -> Tensor {
        tch::no_grad(|| {
            if self.temperature <= 0.0 {
                let close = self.gripper_logit.gt(0.0).to_kind(Kind::Float).unsqueeze(1);
                return Tensor::cat(&[self.mean.shallow_clone(), close], 1);
            }
            let eps = self.mean.randn_like();
            let cont = &self.mean + eps * self.log_std.exp();
            let close = self.gripper_logit.sigmoid().bernoulli().unsqueeze(1);
            Tensor::cat(&[cont, close], 1)
        })
    }

    /// log π(a) [B] of actions laid out as `sample` gives them.
    pub fn log_prob(&self, actions: &Tensor) -> Tensor {
        let a = actions.size()[1];
        let cont = actions.narrow(1, 0, a - 1);
        let close = actions.select(1, a - 1);
        let z = (cont - &self.mean) * (-&self.log_std).exp();
        let gauss =
            (z.square() * -0.5 - &self.log_std - 0.5 * LOG_2PI).sum_dim_intlist(1, false, Kind::Float);
        // log σ(l) for 1, log σ(-l) for 0.
        let signed = &self.gripper_logit * (close * 2.0 - 1.0);
        gauss + signed.log_sigmoid()
    }

    /// H[π] [B].
    pub fn entropy(&self) -> Tensor {
        let b = self.mean.size()[0];
        let gauss = (&self.log_std + 0.5 * (LOG_2PI + 1.0)).sum(Kind::Float);
        let p = self.gripper_logit.sigmoid();
        let q: Tensor = 1.0 - &p;
        let bern = -(&p * self.gripper_logit.log_sigmoid() + q * (-&self.gripper_logit).log_sigmoid());
        bern + gauss.expand([b], false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_prob_matches_the_closed_forms_and_sampling_moments() {
        tch::manual_seed(0);
        let head = Tensor::from_slice(&[0.3f32, -0.2, 1.5]).view([1, 1, 3]);
        let log_std = Tensor::from_slice(&[-1.0f32, 0.0]);
        let d = ActionDistribution::new(&head, &log_std, 1.0);
        let a = Tensor::from_slice(&[0.5f32, 0.0, 1.0]).view([1, 3]);
        let lp = d.log_prob(&a).double_value(&[0]);
        let n = |x: f64, m: f64, s: f64| -0.5 * ((x - m) / s).powi(2) - s.ln() - 0.5 * LOG_2PI;
        let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
        let want = n(0.5, 0.3, (-1.0f64).exp()) + n(0.0, -0.2, 1.0) + sig(1.5).ln();
        assert!((lp - want).abs() < 1e-5, "{lp} vs {want}");
        let s = ActionDistribution::new(&head.expand([20000, 1, 3], false), &log_std, 1.0).sample();
        let mean = s.mean_dim(0, false, Kind::Float);
        let std = s.std_dim(0, true, false);
        assert!(
            (mean.double_value(&[0]) - 0.3).abs() < 0.01 && (std.double_value(&[0]) - 0.3679).abs() < 0.01
        );
        assert!((mean.double_value(&[2]) - sig(1.5)).abs() < 0.01, "gripper closes with σ(logit)");
        let greedy = ActionDistribution::new(&head, &log_std, 0.0).sample();
        assert_eq!(Vec::<f32>::try_from(greedy.view([-1])).unwrap(), [0.3, -0.2, 1.0]);
        // Entropy: Gaussian closed form + Bernoulli.
        let p = sig(1.5);
        let want = (-1.0 + 0.5 * (LOG_2PI + 1.0)) + 0.5 * (LOG_2PI + 1.0)
            - (p * p.ln() + (1.0 - p) * (1.0 - p).ln());
        assert!((d.entropy().double_value(&[0]) - want).abs() < 1e-5);
    }
}
