//! timm `VisionTransformer` as used by OpenVLA's two towers.
//!
//! DINOv2 (`vision_backbone.featurizer`): class + register tokens, `pos_embed` for patches only
//! (timm `no_embed_class`), LayerScale `ls{1,2}.scale_factor` (prismatic renames timm's `gamma`).
//! SigLIP (`vision_backbone.fused_featurizer`): no prefix tokens, no LayerScale. Both: pre-LN,
//! LayerNorm eps 1e-6, qkv bias, exact GELU. The feature is the output of the second-to-last
//! block with the prefix tokens dropped; the final `norm` and SigLIP's `attn_pool` exist only so
//! that the checkpoint's tensors have a home.
use anyhow::{ensure, Result};
use tch::nn;
use tch::Tensor;

use crate::config::VitDims;
use crate::layers::{gelu, record, LayerNorm, Linear, Shapes, WeightInit};

const LN_EPS: f64 = 1e-6;

#[derive(Debug)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: i64,
}

impl Attention {
    fn forward(&self, x: &Tensor) -> Tensor {
        let (b, n, c) = x.size3().unwrap();
        let hd = c / self.heads;
        // [B, N, 3, H, hd] -> [3, B, H, N, hd]
        let qkv = self.qkv.forward(x).reshape([b, n, 3, self.heads, hd]).permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let o = Tensor::scaled_dot_product_attention::<Tensor>(&q, &k, &v, None, 0.0, false, None, false);
        self.proj.forward(&o.transpose(1, 2).reshape([b, n, c]))
    }
}

#[derive(Debug)]
struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn new(p: nn::Path, w: i64, hidden: i64, init: WeightInit) -> Mlp {
        Mlp {
            fc1: Linear::new(&p / "fc1", w, hidden, true, init),
            fc2: Linear::new(&p / "fc2", hidden, w, true, init),
        }
    }
    fn shapes(out: &mut Shapes, p: &str, w: i64, hidden: i64) {
        Linear::shapes(out, &format!("{p}.fc1"), w, hidden, true);
        Linear::shapes(out, &format!("{p}.fc2"), hidden, w, true);
    }
    fn forward(&self, x: &Tensor) -> Tensor {
        self.fc2.forward(&gelu(&self.fc1.forward(x)))
    }
}

#[derive(Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Option<Tensor>,
}

impl Block {
    fn new(p: nn::Path, d: &VitDims, init: WeightInit) -> Block {
        let w = d.width;
        // DINOv2 ships LayerScale init 1e-5; random models use 0.1 so the tower is not ~identity.
        let ls =
            |name: &str| d.layer_scale.then(|| (&p / name).var("scale_factor", &[w], init.constant(0.1)));
        Block {
            norm1: LayerNorm::new(&p / "norm1", w, LN_EPS, init),
            attn: Attention {
                qkv: Linear::new(&p / "attn" / "qkv", w, 3 * w, true, init),
                proj: Linear::new(&p / "attn" / "proj", w, w, true, init),
                heads: d.heads,
            },
            ls1: ls("ls1"),
            norm2: LayerNorm::new(&p / "norm2", w, LN_EPS, init),
            mlp: Mlp::new(&p / "mlp", w, d.mlp_dim, init),
            ls2: ls("ls2"),
        }
    }
    fn shapes(out: &mut Shapes, p: &str, d: &VitDims) {
        let w = d.width;
        LayerNorm::shapes(out, &format!("{p}.norm1"), w);
        Linear::shapes(out, &format!("{p}.attn.qkv"), w, 3 * w, true);
        Linear::shapes(out, &format!("{p}.attn.proj"), w, w, true);
        if d.layer_scale {
            record(out, &format!("{p}.ls1"), "scale_factor", &[w]);
            record(out, &format!("{p}.ls2"), "scale_factor", &[w]);
        }
        LayerNorm::shapes(out, &format!("{p}.norm2"), w);
        Mlp::shapes(out, &format!("{p}.mlp"), w, d.mlp_dim);
    }
    fn forward(&self, x: &Tensor) -> Tensor {
        let scale = |y: Tensor, ls: &Option<Tensor>| match ls {
            Some(g) => y * g,
            None => y,
        };
        let x = x + scale(self.attn.forward(&self.norm1.forward(x)), &self.ls1);
        &x + scale(self.mlp.forward(&self.norm2.forward(&x)), &self.ls2)
    }
}

/// One ViT tower.
#[derive(Debug)]
pub struct VisionTransformer {
    pub dims: VitDims,
    patch_w: Tensor,
    patch_b: Tensor,
    cls_token: Option<Tensor>,
    reg_token: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
}

impl VisionTransformer {
    pub fn new(p: nn::Path, d: &VitDims, num_patches: i64, init: WeightInit) -> VisionTransformer {
        let w = d.width;
        let pe = &p / "patch_embed" / "proj";
        let patch_w = pe.var("weight", &[w, 3, d.patch_size, d.patch_size], init.weight());
        let patch_b = pe.var("bias", &[w], init.zeros());
        let cls_token = d.class_token.then(|| p.var("cls_token", &[1, 1, w], init.weight()));
        let reg_token =
            (d.num_registers > 0).then(|| p.var("reg_token", &[1, d.num_registers, w], init.weight()));
        let pos_embed = p.var("pos_embed", &[1, num_patches, w], init.weight());
        let blocks = (0..d.depth).map(|i| Block::new(&p / "blocks" / i, d, init)).collect();
        // Unused by the features but stored in the checkpoint.
        LayerNorm::new(&p / "norm", w, LN_EPS, init);
        if d.attn_pool {
            let ap = &p / "attn_pool";
            let _ = ap.var("latent", &[1, 1, w], init.weight());
            Linear::new(&ap / "q", w, w, true, init);
            Linear::new(&ap / "kv", w, 2 * w, true, init);
            Linear::new(&ap / "proj", w, w, true, init);
            LayerNorm::new(&ap / "norm", w, LN_EPS, init);
            Mlp::new(&ap / "mlp", w, d.mlp_dim, init);
        }
        VisionTransformer { dims: d.clone(), patch_w, patch_b, cls_token, reg_token, pos_embed, blocks }
    }

    /// The shapes `new` creates under `p`.
    pub fn shapes(out: &mut Shapes, p: &str, d: &VitDims, num_patches: i64) {
        let w = d.width;
        record(out, &format!("{p}.patch_embed.proj"), "weight", &[w, 3, d.patch_size, d.patch_size]);
        record(out, &format!("{p}.patch_embed.proj"), "bias", &[w]);
        if d.class_token {
            record(out, p, "cls_token", &[1, 1, w]);
        }
        if d.num_registers > 0 {
            record(out, p, "reg_token", &[1, d.num_registers, w]);
        }
        record(out, p, "pos_embed", &[1, num_patches, w]);
        for i in 0..d.depth {
            Block::shapes(out, &format!("{p}.blocks.{i}"), d);
        }
        LayerNorm::shapes(out, &format!("{p}.norm"), w);
        if d.attn_pool {
            let ap = format!("{p}.attn_pool");
            record(out, &ap, "latent", &[1, 1, w]);
            Linear::shapes(out, &format!("{ap}.q"), w, w, true);
            Linear::shapes(out, &format!("{ap}.kv"), w, 2 * w, true);
            Linear::shapes(out, &format!("{ap}.proj"), w, w, true);
            LayerNorm::shapes(out, &format!("{ap}.norm"), w);
            Mlp::shapes(out, &format!("{ap}.mlp"), w, d.mlp_dim);
        }
    }

    /// Patch features from the second-to-last block: [B,3,H,W] -> [B, num_patches, width].
    pub fn forward_features(&self, pixels: &Tensor) -> Result<Tensor> {
        let np = self.pos_embed.size()[1];
        Ok(self.forward_tokens(pixels)?.narrow(1, self.dims.num_prefix_tokens(), np))
    }

    /// All tokens from the second-to-last block, prefix (class, registers) first:
    /// [B,3,H,W] -> [B, prefix + num_patches, width]. HyperVLA reads the class token.
    pub fn forward_tokens(&self, pixels: &Tensor) -> Result<Tensor> {
        let size = pixels.size();
        let np = self.pos_embed.size()[1];
        let grid = (np as f64).sqrt() as i64;
        let side = grid * self.dims.patch_size;
        ensure!(
            size.len() == 4 && size[1] == 3 && size[2] == side && size[3] == side,
            "vision tower expects pixel values [B,3,{side},{side}], got {size:?}"
        );
        let b = size[0];
        let x = pixels.conv2d(&self.patch_w, Some(&self.patch_b), [self.dims.patch_size], [0], [1], 1);
        let mut x = x.flatten(2, 3).transpose(1, 2) + &self.pos_embed;
        let mut prefix = Vec::new();
        if let Some(c) = &self.cls_token {
            prefix.push(c.expand([b, -1, -1], false));
        }
        if let Some(r) = &self.reg_token {
            prefix.push(r.expand([b, -1, -1], false));
        }
        if !prefix.is_empty() {
            prefix.push(x);
            x = Tensor::cat(&prefix, 1);
        }
        let n_run = (self.blocks.len() as i64 - 1).max(1) as usize;
        for blk in &self.blocks[..n_run] {
            x = blk.forward(&x);
        }
        Ok(x)
    }
}

/// Both towers; pixel values are [B,6,H,W] (DINO channels 0-2, SigLIP 3-5) for the fused model.
#[derive(Debug)]
pub struct VisionBackbone {
    pub featurizer: VisionTransformer,
    pub fused_featurizer: Option<VisionTransformer>,
}

impl VisionBackbone {
    pub fn new(p: nn::Path, dims: &crate::config::ModelDims, init: WeightInit) -> VisionBackbone {
        VisionBackbone {
            featurizer: VisionTransformer::new(&p / "featurizer", &dims.featurizer, dims.num_patches, init),
            fused_featurizer: dims
                .fused_featurizer
                .as_ref()
                .map(|d| VisionTransformer::new(&p / "fused_featurizer", d, dims.num_patches, init)),
        }
    }

    /// The shapes `new` creates under `p`.
    pub fn shapes(out: &mut Shapes, p: &str, dims: &crate::config::ModelDims) {
        VisionTransformer::shapes(out, &format!("{p}.featurizer"), &dims.featurizer, dims.num_patches);
        if let Some(d) = &dims.fused_featurizer {
            VisionTransformer::shapes(out, &format!("{p}.fused_featurizer"), d, dims.num_patches);
        }
    }

    /// [B,6,H,W] (or [B,3,H,W] unfused) -> [B, num_patches, vision_dim], DINO channels first.
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let c = pixel_values.size().get(1).copied().unwrap_or(0);
        match &self.fused_featurizer {
            Some(f) => {
                ensure!(
                    c == 6,
                    "fused vision backbone expects pixel values [B,6,H,W], got {:?}",
                    pixel_values.size()
                );
                let a = self.featurizer.forward_features(&pixel_values.narrow(1, 0, 3))?;
                let b = f.forward_features(&pixel_values.narrow(1, 3, 3))?;
                Ok(Tensor::cat(&[a, b], 2))
            }
            None => self.featurizer.forward_features(pixel_values),
        }
    }
}
