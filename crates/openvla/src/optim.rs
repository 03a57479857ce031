//! AdamW (Loshchilov & Hutter) over a VarStore, with its state in plain tensors so a checkpoint
//! can save and restore it exactly (tch's optimisers keep theirs inside libtorch, out of reach).

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use tch::{nn, Kind, Tensor};

pub struct AdamW {
    /// Trainable variables by name, in name order (the order of every sweep below).
    params: Vec<(String, Tensor)>,
    /// First and second moments, allocated on a variable's first gradient.
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
    pub steps: i64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    pub fn new(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        Self {
            params,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
            steps: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        }
    }

    pub fn eps(mut self, eps: f64) -> Self {
        self.eps = eps;
        self
    }

    /// Variables that receive gradients (frozen ones, `requires_grad == false`, are skipped).
    fn with_grads(&self) -> impl Iterator<Item = (&String, &Tensor, Tensor)> {
        self.params.iter().filter(|(_, p)| p.requires_grad()).filter_map(|(n, p)| {
            let g = p.grad();
            g.defined().then_some((n, p, g))
        })
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_();
                let _ = g.zero_();
            }
        }
    }

    /// The global L2 norm of the gradients; scales them to at most `max` (if `max` > 0).
    pub fn clip_grad_norm(&self, max: f64) -> f64 {
        tch::no_grad(|| {
            let squares: Vec<Tensor> =
                self.with_grads().map(|(_, _, g)| g.square().sum(Kind::Double)).collect();
            if squares.is_empty() {
                return 0.0;
            }
            let norm = Tensor::stack(&squares, 0).sum(Kind::Double).sqrt().double_value(&[]);
            if max > 0.0 && norm > max {
                let scale = max / (norm + 1e-6);
                for (_, _, mut g) in self.with_grads() {
                    let _ = g.g_mul_scalar_(scale);
                }
            }
            norm
        })
    }

    pub fn step(&mut self) {
        self.steps += 1;
        let t = self.steps as f64;
        let (b1, b2) = (self.beta1, self.beta2);
        let bias2 = 1.0 - b2.powf(t);
        let step_size = self.lr / (1.0 - b1.powf(t));
        tch::no_grad(|| {
            let grads: Vec<(String, Tensor, Tensor)> =
                self.with_grads().map(|(n, p, g)| (n.clone(), p.shallow_clone(), g)).collect();
            for (name, mut p, g) in grads {
                let m = self.m.entry(name.clone()).or_insert_with(|| p.zeros_like());
                let _ = m.g_mul_scalar_(b1);
                let _ = m.g_add_(&(&g * (1.0 - b1)));
                let v = self.v.entry(name.clone()).or_insert_with(|| p.zeros_like());
                let _ = v.g_mul_scalar_(b2);
                let _ = v.g_add_(&(g.square() * (1.0 - b2)));
                let update = &self.m[&name] / ((&self.v[&name] / bias2).sqrt() + self.eps) * step_size;
                if self.weight_decay > 0.0 {
                    let _ = p.g_mul_scalar_(1.0 - self.lr * self.weight_decay);
                }
                let _ = p.g_sub_(&update);
            }
        });
    }

    /// The moments as named tensors (`m.<var>`, `v.<var>`) for a checkpoint; `steps` goes to JSON.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let m = self.m.iter().map(|(n, t)| (format!("m.{n}"), t.shallow_clone()));
        let v = self.v.iter().map(|(n, t)| (format!("v.{n}"), t.shallow_clone()));
        m.chain(v).collect()
    }

    /// Restores what `state_tensors` saved; a moment for an unknown variable is an error.
    pub fn load_state(&mut self, tensors: Vec<(String, Tensor)>, steps: i64) -> Result<()> {
        let known: BTreeMap<&str, &Tensor> = self.params.iter().map(|(n, p)| (n.as_str(), p)).collect();
        let (mut m, mut v) = (BTreeMap::new(), BTreeMap::new());
        for (key, t) in tensors {
            let (which, name) = key.split_once('.').unwrap_or(("", &key));
            let Some(p) = known.get(name) else { bail!("optimizer state `{key}`: no such variable") };
            if t.size() != p.size() {
                bail!("optimizer state `{key}`: shape {:?}, variable has {:?}", t.size(), p.size());
            }
            let t = t.to_device(p.device()).to_kind(p.kind());
            match which {
                "m" => m.insert(name.to_string(), t),
                "v" => v.insert(name.to_string(), t),
                _ => bail!("optimizer state `{key}`: expected an m. or v. prefix"),
            };
        }
        (self.m, self.v, self.steps) = (m, v, steps);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::Module, Device};

    /// Same trajectory as torch.optim.AdamW's update rule, written out in f64 for one scalar.
    #[test]
    fn matches_the_adamw_update_rule() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[1], nn::Init::Const(1.0));
        let mut opt = AdamW::new(&vs, 0.1, 0.01);
        let (mut p, mut m, mut v) = (1.0f64, 0.0f64, 0.0f64);
        for t in 1..=5 {
            opt.zero_grad();
            let loss = (&w * &w * 3.0).sum(Kind::Float); // grad = 6 w
            loss.backward();
            opt.step();
            let g = 6.0 * p;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            let (mh, vh) = (m / (1.0 - 0.9f64.powi(t)), v / (1.0 - 0.999f64.powi(t)));
            p = p * (1.0 - 0.1 * 0.01) - 0.1 * mh / (vh.sqrt() + 1e-8);
            let got = w.double_value(&[0]);
            assert!((got - p).abs() < 1e-5, "step {t}: {got} vs {p}");
        }
    }

    #[test]
    fn state_round_trip_continues_identically() {
        // Fixed weights, not the global RNG: other tests draw from it concurrently.
        let make = || {
            let vs = nn::VarStore::new(Device::Cpu);
            let mut lin = nn::linear(vs.root() / "lin", 3, 2, Default::default());
            tch::no_grad(|| {
                lin.ws.copy_(&Tensor::from_slice(&[0.3f32, -0.2, 0.1, 0.4, 0.25, -0.35]).view([2, 3]));
                lin.bs.as_mut().unwrap().copy_(&Tensor::from_slice(&[0.05f32, -0.1]));
            });
            (vs, lin)
        };
        let x = Tensor::from_slice(&[0.5f32, -1.0, 2.0]).view([1, 3]);
        let train = |lin: &nn::Linear, opt: &mut AdamW, n: usize| {
            for _ in 0..n {
                opt.zero_grad();
                lin.forward(&x).square().sum(Kind::Float).backward();
                opt.clip_grad_norm(1.0);
                opt.step();
            }
        };
        let (vs_a, lin_a) = make();
        let mut opt_a = AdamW::new(&vs_a, 0.05, 0.0);
        train(&lin_a, &mut opt_a, 6);

        let (vs_b, lin_b) = make();
        let mut opt_b = AdamW::new(&vs_b, 0.05, 0.0);
        train(&lin_b, &mut opt_b, 3);
        let saved: Vec<(String, Tensor)> =
            opt_b.state_tensors().into_iter().map(|(n, t)| (n, t.copy())).collect();
        let mut opt_c = AdamW::new(&vs_b, 0.05, 0.0);
        opt_c.load_state(saved, opt_b.steps).unwrap();
        train(&lin_b, &mut opt_c, 3);
        let diff = (&lin_a.ws - &lin_b.ws).abs().max().double_value(&[]);
        assert!(diff < 1e-7, "resumed optimiser diverged by {diff}");

        let bad = vec![("m.nope".to_string(), Tensor::zeros([1], (Kind::Float, Device::Cpu)))];
        assert!(opt_c.load_state(bad, 1).unwrap_err().to_string().contains("m.nope"));
    }
}
