//! The actions of a base-policy step as a distribution: for RL, a Gaussian over the normalised
//! continuous dimensions (mean from the head, state-independent learned log σ) times a Bernoulli
//! gripper (the head's logit), so log π(a|s) trains the hypernetwork through the generated
//! weights. Temperature scales σ and the gripper logit's inverse; 0 is the deterministic action.
//!
//! Exploration noise may be correlated in time (`with_noise_state`): the continuous action is
//! a = μ(s) + σ n_t with n_t = ρ n_{t-1} + sqrt(1 - ρ²) η_t, η_t ~ N(0, 1), an AR(1) process
//! whose every step is still N(0, 1). The rollout stores each step's n_{t-1} with its
//! observation and the update scores a ~ N(μ + σ ρ n_{t-1}, σ² (1 - ρ²)) given it: the policy
//! is Markov in (s, n_{t-1}), and the update treats the stored noise state as given (as gSDE
//! treats its per-episode noise matrix). White noise (ρ = 0) moves the arm by a random walk that
//! mostly cancels over an episode; correlated noise explores in directions held for ~1/(1-ρ)
//! steps, as gSDE (Raffin et al. 2021) and coloured noise (Eberhard et al. 2023) do for
//! continuous control.

use tch::{Kind, Tensor};

const LOG_2PI: f64 = 1.837_877_066_409_345_3;

pub struct ActionDistribution {
    /// [B, A-1] normalised continuous means given the noise state (μ + σ ρ n_{t-1}).
    pub mean: Tensor,
    /// log σ of a step given the noise state (temperature and sqrt(1 - ρ²) included).
    pub log_std: Tensor,
    /// [B] gripper logits (temperature included).
    pub gripper_logit: Tensor,
    /// [B, A-1] the policy's own mean μ (the deterministic action).
    policy_mean: Tensor,
    /// log σ of the marginal (temperature included): n_t = (a - μ) / σ.
    marginal_log_std: Tensor,
    temperature: f64,
}

impl ActionDistribution {
    /// `head` [B, chunk, A] (the first chunk step is acted on), `log_std`; white noise.
    pub fn new(head: &Tensor, log_std: &Tensor, temperature: f64) -> Self {
        Self::with_noise_state(head, log_std, temperature, None, 0.0)
    }

    /// With the previous step's standardised noise `previous` [B, A-1] (None: zeros) and its
    /// correlation `rho` in [0, 1).
    pub fn with_noise_state(
        head: &Tensor,
        log_std: &Tensor,
        temperature: f64,
        previous: Option<&Tensor>,
        rho: f64,
    ) -> Self {
        assert!((0.0..1.0).contains(&rho), "noise correlation {rho} outside [0, 1)");
        let first = head.select(1, 0);
        let a = first.size()[1];
        let t = temperature.max(1e-6);
        let policy_mean = first.narrow(1, 0, a - 1);
        let marginal_log_std = log_std + t.ln();
        // White noise: the conditional is the marginal (no extra ops per env step).
        let (mean, log_std) = match previous {
            Some(n) if rho > 0.0 => (
                &policy_mean + marginal_log_std.exp() * n * rho,
                &marginal_log_std + 0.5 * (1.0 - rho * rho).ln(),
            ),
            _ => (policy_mean.shallow_clone(), marginal_log_std.shallow_clone()),
        };
        Self {
            mean,
            log_std,
            gripper_logit: first.select(1, a - 1) / t,
            policy_mean,
            marginal_log_std,
            temperature,
        }
    }

    /// [B, A]: continuous samples, then the gripper as 0 (open) / 1 (close).
    pub fn sample(&self) -> Tensor {
        tch::no_grad(|| {
            if self.temperature <= 0.0 {
                let close = self.gripper_logit.gt(0.0).to_kind(Kind::Float).unsqueeze(1);
                return Tensor::cat(&[self.policy_mean.shallow_clone(), close], 1);
            }
            let eps = self.mean.randn_like();
            let cont = &self.mean + eps * self.log_std.exp();
            let close = self.gripper_logit.sigmoid().bernoulli().unsqueeze(1);
            Tensor::cat(&[cont, close], 1)
        })
    }

    /// `sample` at given draws (one stream per row, e.g. an evaluation's episode's): `normals`
    /// [B, A-1] standard normal, `uniforms` [B] in (0, 1], the gripper closing where u < σ(logit).
    /// The same distribution as `sample`, a function of the row's draws alone.
    pub fn sample_at(&self, normals: &Tensor, uniforms: &Tensor) -> Tensor {
        tch::no_grad(|| {
            if self.temperature <= 0.0 {
                return self.sample();
            }
            let cont = &self.mean + normals.to_kind(Kind::Float) * self.log_std.exp();
            let p = self.gripper_logit.sigmoid();
            let close =
                uniforms.view([-1]).to_kind(Kind::Float).lt_tensor(&p).to_kind(Kind::Float).unsqueeze(1);
            Tensor::cat(&[cont, close], 1)
        })
    }

    /// The standardised noise n_t = (a - μ) / σ of actions laid out as `sample` gives them
    /// [B, A-1]: the next step's noise state.
    pub fn noise_state(&self, actions: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let a = actions.size()[1];
            (actions.narrow(1, 0, a - 1) - &self.policy_mean) * (-&self.marginal_log_std).exp()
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

    /// At given draws: the continuous part is μ + σ z exactly, the gripper closes where u < σ(l)
    /// (so with the probability σ(l)), and greedy reads no draws.
    #[test]
    fn sampling_at_given_draws_is_the_same_distribution() {
        let head = Tensor::from_slice(&[0.3f32, -0.2, 1.5]).view([1, 1, 3]).expand([4, 1, 3], false);
        let log_std = Tensor::from_slice(&[-1.0f32, 0.0]);
        let d = ActionDistribution::new(&head, &log_std, 1.0);
        let z = Tensor::from_slice(&[1.0f32, 0.0, -2.0, 0.5, 0.0, 0.0, 3.0, -1.0]).view([4, 2]);
        let p = 1.0 / (1.0 + (-1.5f32).exp());
        let u = Tensor::from_slice(&[1e-6f32, p - 1e-4, p + 1e-4, 1.0]);
        let a = d.sample_at(&z, &u);
        let got: Vec<f32> = Vec::try_from(a.view([-1])).unwrap();
        let sd = (-1.0f32).exp();
        let want = [0.3 + sd, -0.2, 1.0, 0.3 - 2.0 * sd, 0.3, 1.0, 0.3, -0.2, 0.0, 0.3 + 3.0 * sd, -1.2, 0.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
        let greedy = ActionDistribution::new(&head, &log_std, 0.0).sample_at(&z, &u);
        assert!(greedy.equal(&ActionDistribution::new(&head, &log_std, 0.0).sample()));
    }

    /// Correlated noise: the chain of noise states is AR(1) with correlation ρ and unit
    /// marginal, the actions have the marginal σ, the log-density is the conditional one, and
    /// greedy actions ignore the noise state.
    #[test]
    fn correlated_noise_is_an_ar1_chain_with_the_marginal_std() {
        tch::manual_seed(1);
        let (rho, b, steps) = (0.8, 4000, 30);
        let head = Tensor::from_slice(&[0.3f32, -0.2, 1.5]).view([1, 1, 3]).expand([b, 1, 3], false);
        let log_std = Tensor::from_slice(&[-1.0f32, 0.0]);
        let mut noise = Tensor::randn([b, 2], (Kind::Float, tch::Device::Cpu));
        let (mut prev_sum, mut lag_sum, mut sq_sum, mut act_sq) = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..steps {
            let d = ActionDistribution::with_noise_state(&head, &log_std, 1.0, Some(&noise), rho);
            let a = d.sample();
            let next = d.noise_state(&a);
            lag_sum += (&next * &noise).mean(Kind::Float).double_value(&[]);
            prev_sum += noise.square().mean(Kind::Float).double_value(&[]);
            sq_sum += next.square().mean(Kind::Float).double_value(&[]);
            act_sq += (a.select(1, 0) - 0.3).square().mean(Kind::Float).double_value(&[]);
            noise = next;
        }
        let n = steps as f64;
        assert!((sq_sum / n - 1.0).abs() < 0.03, "marginal variance {}", sq_sum / n);
        assert!((lag_sum / prev_sum - rho).abs() < 0.02, "lag-1 correlation {}", lag_sum / prev_sum);
        let sd = (act_sq / n).sqrt();
        assert!((sd - (-1.0f64).exp()).abs() < 0.01, "action std {sd}");

        let prev = Tensor::from_slice(&[1.0f32, -2.0]).view([1, 2]);
        let one = head.narrow(0, 0, 1);
        let d = ActionDistribution::with_noise_state(&one, &log_std, 1.0, Some(&prev), rho);
        let a = Tensor::from_slice(&[0.5f32, 0.0, 1.0]).view([1, 3]);
        let c = (1.0 - rho * rho).sqrt();
        let norm = |x: f64, m: f64, s: f64| -0.5 * ((x - m) / s).powi(2) - s.ln() - 0.5 * LOG_2PI;
        let s0 = (-1.0f64).exp();
        let want =
            norm(0.5, 0.3 + s0 * rho, s0 * c) + norm(0.0, -0.2 - 2.0 * rho, c) - (1.0 + (-1.5f64).exp()).ln();
        let lp = d.log_prob(&a).double_value(&[0]);
        assert!((lp - want).abs() < 1e-4, "{lp} vs {want}");
        let greedy = ActionDistribution::with_noise_state(&one, &log_std, 0.0, Some(&prev), rho).sample();
        assert_eq!(Vec::<f32>::try_from(greedy.view([-1])).unwrap(), [0.3, -0.2, 1.0]);
    }
}
