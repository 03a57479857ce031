//! AdamW (Loshchilov & Hutter) over a VarStore, with its state in plain tensors so a checkpoint
//! can save and restore it exactly (tch's optimisers keep theirs inside libtorch, out of reach).
//!
//! Tall variables are updated row by row where gradients have ever arrived: the OpenVLA loss
//! takes the logits of the 256 action tokens only, so 31,808 of the LM head's 32,064 rows never
//! get a gradient, yet a dense sweep over them was most of the tiny model's optimiser time. A
//! row that never had a gradient has both moments zero, so the dense rule leaves it unchanged
//! too: the touched rows get the dense rule's elementwise update (the clipping norm sums the
//! same squares in another order).

use std::collections::BTreeMap;

use anyhow::{bail, Result};
use tch::{nn, Kind, Tensor};

/// Variables with at least this many rows are updated on their touched rows only.
pub const ROW_SPARSE_MIN_ROWS: i64 = 4096;

pub struct AdamW {
    /// Trainable variables by name, in name order (the order of every sweep below).
    params: Vec<(String, Tensor)>,
    /// First and second moments, allocated on a variable's first gradient.
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
    /// Tall variables: the rows whose gradient has ever been non-zero.
    rows: BTreeMap<String, TouchedRows>,
    /// `rows` already holds the present gradients' rows (clipping found them; scaling a
    /// gradient by a positive factor keeps its zeros), so `step` need not scan them again.
    rows_current: bool,
    /// Variables with at least this many rows (and two dimensions) are updated row-sparsely.
    row_sparse_min_rows: i64,
    pub steps: i64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    pub fn new(vs: &nn::VarStore, lr: f64, weight_decay: f64) -> Self {
        Self::over(&[vs], lr, weight_decay)
    }

    /// One optimiser over the variables of several stores (e.g. a model and an auxiliary head
    /// trained with it); their names must differ.
    pub fn over(stores: &[&nn::VarStore], lr: f64, weight_decay: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = stores.iter().flat_map(|vs| vs.variables()).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        assert!(params.windows(2).all(|w| w[0].0 != w[1].0), "AdamW::over: a variable name in two stores");
        Self {
            params,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
            rows: BTreeMap::new(),
            rows_current: false,
            row_sparse_min_rows: ROW_SPARSE_MIN_ROWS,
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

    /// Variables with at least `rows` rows are updated on their touched rows only (`i64::MAX`:
    /// every variable densely, the reference the row-sparse path is tested and benchmarked
    /// against).
    pub fn row_sparse_from(mut self, rows: i64) -> Self {
        self.row_sparse_min_rows = rows;
        self
    }

    fn is_row_sparse(&self, p: &Tensor) -> bool {
        p.dim() == 2 && p.size()[0] >= self.row_sparse_min_rows
    }

    /// The touched rows of a tall variable after adding those of its gradient `g`.
    fn touched_rows(&mut self, name: &str, g: &Tensor) -> Tensor {
        if self.rows_current {
            if let Some(entry) = self.rows.get(name) {
                return entry.index.shallow_clone();
            }
        }
        let now = g.ne(0.0).any_dim(1, false);
        let entry = self.rows.entry(name.to_string()).or_insert_with(|| TouchedRows::none(&now));
        entry.add(&now);
        entry.index.shallow_clone()
    }

    /// Variables that receive gradients (frozen ones, `requires_grad == false`, are skipped).
    fn with_grads(&self) -> impl Iterator<Item = (&String, &Tensor, Tensor)> {
        self.params.iter().filter(|(_, p)| p.requires_grad()).filter_map(|(n, p)| {
            let g = p.grad();
            g.defined().then_some((n, p, g))
        })
    }

    pub fn zero_grad(&mut self) {
        self.rows_current = false;
        for (_, p) in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.detach_();
                let _ = g.zero_();
            }
        }
    }

    /// The global L2 norm of the gradients; scales them to at most `max` (if `max` > 0). Call it
    /// after the last backward of a step: the following `step` reuses the rows it found.
    pub fn clip_grad_norm(&mut self, max: f64) -> f64 {
        tch::no_grad(|| {
            // Tall variables by their touched rows: the others are exactly zero.
            let grads = self.grads_by_rows();
            let squares: Vec<Tensor> = grads
                .iter()
                .map(|(_, g, rows)| match rows {
                    Some(rows) => g.index_select(0, rows).square().sum(Kind::Double),
                    None => g.square().sum(Kind::Double),
                })
                .collect();
            if squares.is_empty() {
                return 0.0;
            }
            let norm = Tensor::stack(&squares, 0).sum(Kind::Double).sqrt().double_value(&[]);
            if max > 0.0 && norm > max {
                let scale = max / (norm + 1e-6);
                for (_, mut g, rows) in grads {
                    match rows {
                        Some(rows) => {
                            let scaled = g.index_select(0, &rows) * scale;
                            let _ = g.index_copy_(0, &rows, &scaled);
                        }
                        None => {
                            let _ = g.g_mul_scalar_(scale);
                        }
                    }
                }
            }
            norm
        })
    }

    /// Every gradient, with the touched rows of the tall variables' (updated from it).
    fn grads_by_rows(&mut self) -> Vec<(String, Tensor, Option<Tensor>)> {
        let grads: Vec<(String, Tensor, Tensor)> =
            self.with_grads().map(|(n, p, g)| (n.clone(), p.shallow_clone(), g)).collect();
        let grads = grads
            .into_iter()
            .map(|(name, p, g)| {
                let rows = self.is_row_sparse(&p).then(|| self.touched_rows(&name, &g));
                (name, g, rows)
            })
            .collect::<Vec<_>>();
        self.rows_current = true;
        grads
    }

    pub fn step(&mut self) {
        self.steps += 1;
        let t = self.steps as f64;
        let (b1, b2) = (self.beta1, self.beta2);
        let bias2 = 1.0 - b2.powf(t);
        let step_size = self.lr / (1.0 - b1.powf(t));
        let (lr, weight_decay, eps) = (self.lr, self.weight_decay, self.eps);
        tch::no_grad(|| {
            let grads: Vec<(String, Tensor, Tensor)> =
                self.with_grads().map(|(n, p, g)| (n.clone(), p.shallow_clone(), g)).collect();
            for (name, mut p, g) in grads {
                let rows = self.is_row_sparse(&p).then(|| self.touched_rows(&name, &g));
                let m = self.m.entry(name.clone()).or_insert_with(|| p.zeros_like());
                let v = self.v.entry(name.clone()).or_insert_with(|| p.zeros_like());
                if weight_decay > 0.0 {
                    let _ = p.g_mul_scalar_(1.0 - lr * weight_decay);
                }
                match rows {
                    // The same elementwise operations on the touched rows alone.
                    Some(rows) => {
                        let g = g.index_select(0, &rows);
                        let m_rows = m.index_select(0, &rows) * b1 + &g * (1.0 - b1);
                        let v_rows = v.index_select(0, &rows) * b2 + g.square() * (1.0 - b2);
                        let update = &m_rows / ((&v_rows / bias2).sqrt() + eps) * step_size;
                        let p_rows = p.index_select(0, &rows) - update;
                        let _ = m.index_copy_(0, &rows, &m_rows);
                        let _ = v.index_copy_(0, &rows, &v_rows);
                        let _ = p.index_copy_(0, &rows, &p_rows);
                    }
                    None => {
                        let _ = m.g_mul_scalar_(b1);
                        let _ = m.g_add_(&(&g * (1.0 - b1)));
                        let _ = v.g_mul_scalar_(b2);
                        let _ = v.g_add_(&(g.square() * (1.0 - b2)));
                        let update = &*m / ((&*v / bias2).sqrt() + eps) * step_size;
                        let _ = p.g_sub_(&update);
                    }
                }
            }
        });
        // Gradients added after this step (no zero_grad between) are scanned again.
        self.rows_current = false;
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
        // A row with both moments zero moves no more than an untouched one: the touched rows
        // are those with a non-zero moment.
        let mut rows = BTreeMap::new();
        for (name, p) in &self.params {
            if let (true, Some(m), Some(v)) = (self.is_row_sparse(p), m.get(name), v.get(name)) {
                let touched: Tensor = m.ne(0.0).logical_or(&v.ne(0.0)).any_dim(1, false);
                let mut entry = TouchedRows::none(&touched);
                entry.add(&touched);
                rows.insert(name.clone(), entry);
            }
        }
        (self.m, self.v, self.rows, self.steps) = (m, v, rows, steps);
        Ok(())
    }
}

/// The rows of a tall variable whose gradient has ever been non-zero.
struct TouchedRows {
    /// bool [rows].
    mask: Tensor,
    /// int64 [touched]: the true entries of `mask`, ascending.
    index: Tensor,
}

impl TouchedRows {
    fn none(like: &Tensor) -> Self {
        Self { mask: like.zeros_like(), index: Tensor::zeros([0], (Kind::Int64, like.device())) }
    }

    fn add(&mut self, now: &Tensor) {
        // Most steps touch no new row: the index is rebuilt only when one appears.
        if now.logical_and(&self.mask.logical_not()).any().int64_value(&[]) != 0 {
            self.mask = self.mask.logical_or(now);
            self.index = self.mask.nonzero().squeeze_dim(1);
        }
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

    /// The row-sparse update of a tall variable is the dense one bit for bit: rows that get a
    /// gradient from the first step, one that first gets one later, clipping, weight decay, and
    /// a restart from saved state, which must find the touched rows again.
    #[test]
    fn row_sparse_updates_match_the_dense_rule_exactly() {
        let rows = ROW_SPARSE_MIN_ROWS + 7;
        let start: Vec<f32> = (0..rows * 3).map(|i| ((i * 37 % 101) as f32 - 50.0) / 100.0).collect();
        let make = || {
            let vs = nn::VarStore::new(Device::Cpu);
            let w = vs.root().var("head", &[rows, 3], nn::Init::Const(0.0));
            tch::no_grad(|| w.view([-1]).copy_(&Tensor::from_slice(&start)));
            (vs, w)
        };
        // Rows 10..14 from the start, row `rows - 1` from step 4 on.
        let train = |w: &Tensor, opt: &mut AdamW, steps: std::ops::Range<i64>| {
            for step in steps {
                opt.zero_grad();
                let mut loss = (w.narrow(0, 10, 4) * (step as f64 + 1.0)).square().sum(Kind::Float);
                if step >= 4 {
                    loss += w.narrow(0, rows - 1, 1).sum(Kind::Float) * 3.0;
                }
                loss.backward();
                // Not before every step: the late row first appears on an unclipped step, which
                // must find it without the rows that clipping finds (and `step` then reuses).
                if step % 3 != 1 {
                    opt.clip_grad_norm(2.0);
                }
                opt.step();
            }
        };
        let (dense_vs, dense_w) = make();
        let mut dense = AdamW::new(&dense_vs, 0.05, 0.01).row_sparse_from(i64::MAX);
        train(&dense_w, &mut dense, 0..8);

        let (sparse_vs, sparse_w) = make();
        let mut sparse = AdamW::new(&sparse_vs, 0.05, 0.01);
        train(&sparse_w, &mut sparse, 0..5);
        assert_eq!(sparse.rows["head"].index.size(), [5], "rows 10..14 and the last");
        let saved: Vec<(String, Tensor)> =
            sparse.state_tensors().into_iter().map(|(n, t)| (n, t.copy())).collect();
        let mut resumed = AdamW::new(&sparse_vs, 0.05, 0.01);
        resumed.load_state(saved, sparse.steps).unwrap();
        train(&sparse_w, &mut resumed, 5..8);

        assert!(sparse_w.equal(&dense_w), "row-sparse AdamW left the dense trajectory");
        let moved = sparse_w.view([-1]).ne_tensor(&Tensor::from_slice(&start)).view([rows, 3]);
        assert_eq!(moved.any_dim(1, false).sum(Kind::Int64).int64_value(&[]), rows, "decay moves every row");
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
