//! The hypernetwork: a transformer context encoder over [context token, first-image token,
//! instruction tokens] whose context token output e is mapped by one linear head per base-policy
//! tensor to that tensor's values.

use openvla::layers::{gelu, LayerNorm, Linear, WeightInit};
use tch::{nn, Kind, Tensor};

use crate::base::TensorSpec;
use crate::config::{HyperVlaConfig, TransformerDims};

const LN_EPS: f64 = 1e-6;

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: i64,
}

impl Block {
    fn new(p: &nn::Path, d: &TransformerDims, init: WeightInit) -> Self {
        let w = d.width;
        Self {
            norm1: LayerNorm::new(p / "norm1", w, LN_EPS, init),
            qkv: Linear::new(p / "attn" / "qkv", w, 3 * w, true, init),
            proj: Linear::new(p / "attn" / "proj", w, w, true, init),
            norm2: LayerNorm::new(p / "norm2", w, LN_EPS, init),
            fc1: Linear::new(p / "mlp" / "fc1", w, d.mlp_dim, true, init),
            fc2: Linear::new(p / "mlp" / "fc2", d.mlp_dim, w, true, init),
            heads: d.heads,
        }
    }

    /// `keep` [B, 1, 1, T] bool: keys that take part (padding is masked out).
    fn forward(&self, x: &Tensor, keep: &Tensor) -> Tensor {
        let (b, t, w) = x.size3().expect("[B, T, W]");
        let qkv = self
            .qkv
            .forward(&self.norm1.forward(x))
            .reshape([b, t, 3, self.heads, w / self.heads])
            .permute([2, 0, 3, 1, 4]);
        let a = Tensor::scaled_dot_product_attention(
            &qkv.get(0),
            &qkv.get(1),
            &qkv.get(2),
            Some(keep),
            0.0,
            false,
            None,
            false,
        );
        let x = x + self.proj.forward(&a.transpose(1, 2).reshape([b, t, w]));
        &x + self.fc2.forward(&gelu(&self.fc1.forward(&self.norm2.forward(&x))))
    }
}

pub struct HyperNetwork {
    /// Frozen token embeddings of the instruction (`text_embed.weight`).
    pub text_embed: Tensor,
    text_proj: Linear,
    image_proj: Linear,
    context_token: Tensor,
    /// Learned positions: context token, image token, then the text tokens.
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    /// One head per generated tensor, in `base::specs` order.
    heads: Vec<Linear>,
    context_norm: bool,
    width: i64,
}

impl HyperNetwork {
    pub fn new(p: &nn::Path, c: &HyperVlaConfig, specs: &[TensorSpec], init: WeightInit) -> Self {
        let h = c.context.width;
        let text_embed = (p / "text_embed").var(
            "weight",
            &[c.text_vocab_size, c.text_dim],
            match init {
                WeightInit::Zeros => nn::Init::Const(0.0),
                WeightInit::Random => nn::Init::Randn { mean: 0.0, stdev: 1.0 },
            },
        );
        let heads = specs
            .iter()
            .map(|s| {
                let mut hp = p / "heads";
                for part in s.name.split('.') {
                    hp = &hp / part;
                }
                head(&hp, h, s, c.bias_hyper_init, init)
            })
            .collect();
        Self {
            text_embed,
            text_proj: Linear::new(p / "text_proj", c.text_dim, h, true, init),
            image_proj: Linear::new(p / "image_proj", c.vision.width, h, true, init),
            context_token: p.var("context_token", &[1, 1, h], init.weight()),
            pos_embed: p.var("pos_embed", &[1, c.max_text_tokens + 2, h], init.weight()),
            blocks: (0..c.context.depth).map(|i| Block::new(&(p / "blocks" / i), &c.context, init)).collect(),
            norm: LayerNorm::new(p / "norm", h, LN_EPS, init),
            heads,
            context_norm: c.context_norm,
            width: h,
        }
    }

    /// The context e [B, width] of (instruction ids [B, T] with `text_mask` [B, T] true on real
    /// tokens, first-image class token [B, vision width]). With `context_norm`,
    /// e = LN(h) / sqrt(width) (unit norm); without, e is the encoder's (layer-normed) output.
    pub fn context(&self, text_ids: &Tensor, text_mask: &Tensor, image_token: &Tensor) -> Tensor {
        let (b, t) = text_ids.size2().expect("text ids [B, T]");
        let text = self
            .text_proj
            .forward(&self.text_embed.index_select(0, &text_ids.flatten(0, 1)).view([b, t, -1]));
        let image = self.image_proj.forward(image_token).unsqueeze(1);
        let ctx = self.context_token.expand([b, 1, self.width], false);
        let x = Tensor::cat(&[ctx, image, text], 1) + self.pos_embed.narrow(1, 0, t + 2);
        let always = Tensor::ones([b, 2], (Kind::Bool, text_mask.device()));
        let keep = Tensor::cat(&[always, text_mask.to_kind(Kind::Bool)], 1).view([b, 1, 1, t + 2]);
        let mut x = x;
        for block in &self.blocks {
            x = block.forward(&x, &keep);
        }
        let h = self.norm.forward(&x.select(1, 0));
        if self.context_norm {
            h.layer_norm([self.width], None::<&Tensor>, None::<&Tensor>, LN_EPS, true)
                / (self.width as f64).sqrt()
        } else {
            h
        }
    }

    /// The base policy's tensors for each context: one [B, shape...] tensor per spec.
    pub fn generate(&self, context: &Tensor, specs: &[TensorSpec]) -> Vec<Tensor> {
        let b = context.size()[0];
        self.heads
            .iter()
            .zip(specs)
            .map(|(head, s)| {
                let mut shape = vec![b];
                shape.extend(&s.shape);
                head.forward(context).view(shape.as_slice())
            })
            .collect()
    }
}

/// A head Linear(width -> numel). Bias hyper-init: zero weights and the ordinary init as the
/// bias, so every context starts from the same ordinary policy. Otherwise (hyperfan-style):
/// weights ~ N(0, std²), so that a unit-norm context gives the tensor its ordinary std, and the
/// bias is the ordinary mean.
fn head(p: &nn::Path, width: i64, spec: &TensorSpec, bias_hyper_init: bool, init: WeightInit) -> Linear {
    let n = spec.numel();
    let lin = Linear::new(p.clone(), width, n, true, WeightInit::Zeros);
    if init == WeightInit::Random {
        tch::no_grad(|| {
            let (mean, std) = (spec.init.mean(), spec.init.std());
            let bias = lin.bias.as_ref().expect("heads have biases");
            let mut bias = bias.shallow_clone();
            if bias_hyper_init {
                bias.copy_(&(Tensor::randn([n], (Kind::Float, bias.device())) * std + mean));
            } else {
                let mut w = lin.weight.shallow_clone();
                w.copy_(&(Tensor::randn([n, width], (Kind::Float, w.device())) * std));
                let _ = bias.fill_(mean);
            }
        });
    }
    lin
}
