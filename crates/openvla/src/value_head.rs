//! Critic on the LLM hidden state that predicts the first action token (`ActionOutput::hidden`).
use tch::nn;
use tch::Tensor;

use crate::layers::{gelu, Linear, WeightInit};

/// `value_head.fc1` (hidden -> mlp_dim) -> GELU -> `value_head.fc2` (-> 1); with mlp_dim 0 a
/// single linear `value_head.fc2`.
#[derive(Debug)]
pub struct ValueHead {
    fc1: Option<Linear>,
    fc2: Linear,
}

impl ValueHead {
    /// `p` is the parent path (the head adds `value_head.*` under it). The output layer starts
    /// at zero so initial values are 0 (a neutral baseline for GAE).
    pub fn new(p: &nn::Path, hidden: i64, mlp_dim: i64) -> ValueHead {
        let p = p / "value_head";
        let fc1 = (mlp_dim > 0).then(|| Linear::new(&p / "fc1", hidden, mlp_dim, true, WeightInit::Random));
        let inner = if mlp_dim > 0 { mlp_dim } else { hidden };
        let fc2 = Linear::new(&p / "fc2", inner, 1, true, WeightInit::Zeros);
        ValueHead { fc1, fc2 }
    }

    /// [B, hidden] (any float kind) -> values [B] in the head's kind.
    pub fn forward(&self, hidden: &Tensor) -> Tensor {
        let x = hidden.to_kind(self.fc2.weight.kind());
        let x = match &self.fc1 {
            Some(f) => gelu(&f.forward(&x)),
            None => x,
        };
        self.fc2.forward(&x).squeeze_dim(-1)
    }
}
