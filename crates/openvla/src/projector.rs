//! `projector.*` for `fused-gelu-mlp`: fc1 -> GELU -> fc2 -> GELU -> fc3.
use tch::nn;
use tch::Tensor;

use crate::layers::{gelu, Linear, Shapes, WeightInit};

#[derive(Debug)]
pub struct Projector {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl Projector {
    /// `vision_dim` -> 4*vision_dim -> `llm_dim` -> `llm_dim`, as prismatic's FusedMLPProjector.
    pub fn new(p: nn::Path, vision_dim: i64, llm_dim: i64, init: WeightInit) -> Projector {
        let h = 4 * vision_dim;
        Projector {
            fc1: Linear::new(&p / "fc1", vision_dim, h, true, init),
            fc2: Linear::new(&p / "fc2", h, llm_dim, true, init),
            fc3: Linear::new(&p / "fc3", llm_dim, llm_dim, true, init),
        }
    }
    /// The shapes `new` creates under `p`.
    pub fn shapes(out: &mut Shapes, p: &str, vision_dim: i64, llm_dim: i64) {
        let h = 4 * vision_dim;
        Linear::shapes(out, &format!("{p}.fc1"), vision_dim, h, true);
        Linear::shapes(out, &format!("{p}.fc2"), h, llm_dim, true);
        Linear::shapes(out, &format!("{p}.fc3"), llm_dim, llm_dim, true);
    }
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.fc3.forward(&gelu(&self.fc2.forward(&gelu(&self.fc1.forward(x)))))
    }
}
