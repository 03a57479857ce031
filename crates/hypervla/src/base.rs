//! The generated base policy: projection of the shared ViT's patch features, a small pre-LN
//! transformer over [patches..., action token] with learned positions, and a linear action head.
//! Its tensors are not variables: the hypernetwork writes one set per context, batched [B, ...],
//! and this forward runs each sample with its own set (batched matmuls).

use tch::{Kind, Tensor};

use crate::config::HyperVlaConfig;

const LN_EPS: f64 = 1e-6;

/// One generated tensor: its name (the head generating it is `hypernet.heads.<name>`), its shape
/// and how the ordinary (non-hyper) network would initialise it.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<i64>,
    pub init: OrdinaryInit,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OrdinaryInit {
    /// LeCun normal, std 1/sqrt(fan_in) (Flax `Dense`'s default kernel init).
    Lecun {
        fan_in: i64,
    },
    /// Normal(0, std) (learned positions).
    Normal {
        std: f64,
    },
    Zeros,
    /// LayerNorm scales.
    Ones,
}

impl OrdinaryInit {
    pub fn mean(self) -> f64 {
        if self == OrdinaryInit::Ones {
            1.0
        } else {
            0.0
        }
    }
    pub fn std(self) -> f64 {
        match self {
            OrdinaryInit::Lecun { fan_in } => 1.0 / (fan_in as f64).sqrt(),
            OrdinaryInit::Normal { std } => std,
            OrdinaryInit::Zeros | OrdinaryInit::Ones => 0.0,
        }
    }
}

impl TensorSpec {
    pub fn numel(&self) -> i64 {
        self.shape.iter().product()
    }
}

/// Every generated tensor, in the order the base forward reads them.
pub fn specs(c: &HyperVlaConfig) -> Vec<TensorSpec> {
    let (d, m, w) = (c.base.width, c.base.mlp_dim, c.vision.width);
    let mut out = Vec::new();
    fn push(out: &mut Vec<TensorSpec>, name: String, shape: Vec<i64>, init: OrdinaryInit) {
        out.push(TensorSpec { name, shape, init });
    }
    fn linear(out: &mut Vec<TensorSpec>, name: &str, i: i64, o: i64) {
        push(out, format!("{name}.weight"), vec![o, i], OrdinaryInit::Lecun { fan_in: i });
        push(out, format!("{name}.bias"), vec![o], OrdinaryInit::Zeros);
    }
    fn norm(out: &mut Vec<TensorSpec>, name: &str, d: i64) {
        push(out, format!("{name}.weight"), vec![d], OrdinaryInit::Ones);
        push(out, format!("{name}.bias"), vec![d], OrdinaryInit::Zeros);
    }
    linear(&mut out, "proj", w, d);
    // Positions of the patches and of the action token (which is otherwise zero).
    push(&mut out, "pos_embed".into(), vec![c.num_patches() + 1, d], OrdinaryInit::Normal { std: 0.02 });
    for i in 0..c.base.depth {
        let l = format!("layers.{i}");
        norm(&mut out, &format!("{l}.norm1"), d);
        linear(&mut out, &format!("{l}.attn.qkv"), d, 3 * d);
        linear(&mut out, &format!("{l}.attn.proj"), d, d);
        norm(&mut out, &format!("{l}.norm2"), d);
        linear(&mut out, &format!("{l}.mlp.fc1"), d, m);
        linear(&mut out, &format!("{l}.mlp.fc2"), m, d);
    }
    norm(&mut out, "norm", d);
    linear(&mut out, "action_head", d, c.head_outputs());
    out
}

/// What one step of the base policy gives.
pub struct BaseOutput {
    /// [B, chunk, action_dim]: normalised continuous means, then the gripper logit.
    pub head: Tensor,
    /// [B, width]: the action token's final hidden state (the critic reads it).
    pub hidden: Tensor,
}

/// The base forward, each sample with its own weights. `weights[k]` is spec k's tensor with a
/// leading batch dimension; `patches` are the ViT features [B, P, vision width].
pub fn forward(c: &HyperVlaConfig, weights: &[Tensor], patches: &Tensor) -> BaseOutput {
    let mut it = weights.iter();
    let mut next = || it.next().expect("one tensor per spec");
    let (b, p, _) = patches.size3().expect("patches [B, P, W]");
    let d = c.base.width;
    let (proj_w, proj_b) = (next(), next());
    let pos = next();
    let x = linear(patches, proj_w, proj_b) + pos.narrow(1, 0, p);
    let action = pos.narrow(1, p, 1);
    let mut x = Tensor::cat(&[x, action], 1);
    // Patches do not attend to the action token; it attends to everything.
    let t = p + 1;
    let to_action = Tensor::arange(t, (Kind::Int64, x.device())).eq(p).view([1, t]);
    let from_patch = Tensor::arange(t, (Kind::Int64, x.device())).lt(p).view([t, 1]);
    let allowed = to_action.logical_and(&from_patch).logical_not().view([1, 1, t, t]);
    let heads = c.base.heads;
    for _ in 0..c.base.depth {
        let (n1w, n1b, qkv_w, qkv_b, o_w, o_b) = (next(), next(), next(), next(), next(), next());
        let (n2w, n2b, f1w, f1b, f2w, f2b) = (next(), next(), next(), next(), next(), next());
        let h = layer_norm(&x, n1w, n1b);
        let qkv = linear(&h, qkv_w, qkv_b).reshape([b, t, 3, heads, d / heads]).permute([2, 0, 3, 1, 4]);
        let a = Tensor::scaled_dot_product_attention(
            &qkv.get(0),
            &qkv.get(1),
            &qkv.get(2),
            Some(&allowed),
            0.0,
            false,
            None,
            false,
        );
        x = &x + linear(&a.transpose(1, 2).reshape([b, t, d]), o_w, o_b);
        let h = layer_norm(&x, n2w, n2b);
        x = &x + linear(&linear(&h, f1w, f1b).gelu("none"), f2w, f2b);
    }
    let (nw, nb) = (next(), next());
    let hidden = layer_norm(&x.narrow(1, p, 1), nw, nb).squeeze_dim(1);
    let (hw, hb) = (next(), next());
    let head = linear(&hidden.unsqueeze(1), hw, hb).view([b, c.action_chunk, c.action_dim]);
    BaseOutput { head, hidden }
}

/// x [B, T, in] with per-sample W [B, out, in] and bias [B, out].
fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    x.matmul(&w.transpose(1, 2)) + b.unsqueeze(1)
}

fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    let d = *x.size().last().expect("rank ≥ 1");
    x.layer_norm([d], None::<&Tensor>, None::<&Tensor>, LN_EPS, true) * w.unsqueeze(1) + b.unsqueeze(1)
}
