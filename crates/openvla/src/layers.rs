//! Small building blocks shared by the towers and the LLM. Each creates its tensors under the
//! given `nn::Path` with the checkpoint's names (`weight`, `bias`), so a loaded checkpoint is a
//! walk over the VarStore's names.
use std::collections::BTreeMap;

use tch::nn::{self, Init};
use tch::Tensor;

/// Checkpoint name -> shape of every variable a module creates, from the dimensions alone
/// (nothing allocated): what a checkpoint's headers are checked against before the model is
/// built (`OpenVla::tensor_shapes`). Each module's `shapes` mirrors its `new`; a test compares
/// the two on several configs.
pub type Shapes = BTreeMap<String, Vec<i64>>;

/// Records `{path}.{name}` (the name `nn::Path::var` gives) with `shape`.
pub(crate) fn record(out: &mut Shapes, path: &str, name: &str, shape: &[i64]) {
    out.insert(format!("{path}.{name}"), shape.to_vec());
}

/// How fresh variables are filled: `Zeros` when a checkpoint will overwrite them (cheapest),
/// `Random` for `init_random` (normal(0, 0.02) weights as in HF `_init_weights`, zero biases).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightInit {
    Zeros,
    Random,
}

impl WeightInit {
    pub fn weight(self) -> Init {
        match self {
            WeightInit::Zeros => Init::Const(0.),
            WeightInit::Random => Init::Randn { mean: 0., stdev: 0.02 },
        }
    }
    pub fn zeros(self) -> Init {
        Init::Const(0.)
    }
    pub fn ones(self) -> Init {
        match self {
            WeightInit::Zeros => Init::Const(0.),
            WeightInit::Random => Init::Const(1.),
        }
    }
    pub fn constant(self, c: f64) -> Init {
        match self {
            WeightInit::Zeros => Init::Const(0.),
            WeightInit::Random => Init::Const(c),
        }
    }
}

#[derive(Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    /// Optional low-rank adapter (see `lora.rs`), added unless merged into `weight`.
    pub lora: Option<crate::lora::LoraAdapter>,
}

impl Linear {
    pub fn new(p: nn::Path, in_dim: i64, out_dim: i64, bias: bool, init: WeightInit) -> Linear {
        let weight = p.var("weight", &[out_dim, in_dim], init.weight());
        let bias = bias.then(|| p.var("bias", &[out_dim], init.zeros()));
        Linear { weight, bias, lora: None }
    }
    /// The shapes `new` creates under `p`.
    pub(crate) fn shapes(out: &mut Shapes, p: &str, in_dim: i64, out_dim: i64, bias: bool) {
        record(out, p, "weight", &[out_dim, in_dim]);
        if bias {
            record(out, p, "bias", &[out_dim]);
        }
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let y = x.linear(&self.weight, self.bias.as_ref());
        match &self.lora {
            Some(l) if !l.merged => y + l.delta(x, None),
            _ => y,
        }
    }
    /// Output rows [start, start+len) only (e.g. the action-token rows of lm_head).
    pub fn forward_rows(&self, x: &Tensor, start: i64, len: i64) -> Tensor {
        let y = x.linear(
            &self.weight.narrow(0, start, len),
            self.bias.as_ref().map(|b| b.narrow(0, start, len)).as_ref(),
        );
        match &self.lora {
            Some(l) if !l.merged => y + l.delta(x, Some((start, len))),
            _ => y,
        }
    }
}

#[derive(Debug)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(p: nn::Path, dim: i64, eps: f64, init: WeightInit) -> LayerNorm {
        LayerNorm {
            weight: p.var("weight", &[dim], init.ones()),
            bias: p.var("bias", &[dim], init.zeros()),
            eps,
        }
    }
    /// The shapes `new` creates under `p`.
    pub(crate) fn shapes(out: &mut Shapes, p: &str, dim: i64) {
        record(out, p, "weight", &[dim]);
        record(out, p, "bias", &[dim]);
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm(
            [*self.weight.size().last().unwrap()],
            Some(&self.weight),
            Some(&self.bias),
            self.eps,
            true,
        )
    }
}

/// Llama RMSNorm: statistics in f32, cast back before the weight (as HF `LlamaRMSNorm`).
#[derive(Debug)]
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn new(p: nn::Path, dim: i64, eps: f64, init: WeightInit) -> RmsNorm {
        RmsNorm { weight: p.var("weight", &[dim], init.ones()), eps }
    }
    /// The shapes `new` creates under `p`.
    pub(crate) fn shapes(out: &mut Shapes, p: &str, dim: i64) {
        record(out, p, "weight", &[dim]);
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let kind = x.kind();
        let xf = x.to_kind(tch::Kind::Float);
        let var = xf.pow_tensor_scalar(2).mean_dim(-1, true, tch::Kind::Float);
        let normed = (xf * (var + self.eps).rsqrt()).to_kind(kind);
        &self.weight * normed
    }
}

/// Exact (erf) GELU, as `nn.GELU()`.
pub fn gelu(x: &Tensor) -> Tensor {
    x.gelu("none")
}
