//! Llama-2 decoder as in HF `modeling_llama.py`, under `language_model.*`.
//!
//! Positions and masks are explicit so left- or right-padded batches give the same result as
//! unpadded single examples; a per-layer KV cache serves the 6 cached decode steps.
use tch::nn;
use tch::{Kind, Tensor};

use crate::config::TextConfig;
use crate::layers::{record, Linear, RmsNorm, Shapes, WeightInit};

/// Per-layer cached keys/values, for inference (under `no_grad`: new positions are copied into
/// the buffers in place).
#[derive(Debug, Default)]
pub struct KvCache {
    pub layers: Vec<Option<LayerCache>>,
    /// Positions each layer's buffers leave free after the first forward, so that that many
    /// later single-token steps write in place instead of copying the whole cache.
    reserve: i64,
}

/// One layer's keys and values: buffers [B, kv_heads, capacity, head_dim], the first `len`
/// positions filled.
#[derive(Debug)]
pub struct LayerCache {
    k: Tensor,
    v: Tensor,
    len: i64,
}

impl LayerCache {
    /// Buffers holding `k`, `v` [B, kv_heads, t, head_dim] and `reserve` free positions.
    fn new(k: &Tensor, v: &Tensor, reserve: i64) -> LayerCache {
        LayerCache { k: with_room(k, reserve), v: with_room(v, reserve), len: k.size()[2] }
    }

    /// Appends [B, kv_heads, t, head_dim] keys and values; returns views of all cached ones.
    fn append(&mut self, k: &Tensor, v: &Tensor, reserve: i64) -> (Tensor, Tensor) {
        let t = k.size()[2];
        if self.len + t > self.k.size()[2] {
            // Out of room: one copy into buffers with `reserve` free positions again.
            let cat = |buf: &Tensor, new: &Tensor| Tensor::cat(&[&buf.narrow(2, 0, self.len), new], 2);
            *self = LayerCache::new(&cat(&self.k, k), &cat(&self.v, v), reserve);
        } else {
            self.k.narrow(2, self.len, t).copy_(k);
            self.v.narrow(2, self.len, t).copy_(v);
            self.len += t;
        }
        (self.k.narrow(2, 0, self.len), self.v.narrow(2, 0, self.len))
    }
}

/// `x` [B, H, t, D] followed by `reserve` zero positions along dim 2.
fn with_room(x: &Tensor, reserve: i64) -> Tensor {
    if reserve == 0 {
        return x.shallow_clone();
    }
    let s = x.size();
    Tensor::cat(&[x, &x.new_zeros([s[0], s[1], reserve, s[3]], (x.kind(), x.device()))], 2)
}

impl KvCache {
    pub fn new(n_layers: usize) -> KvCache {
        Self::with_reserve(n_layers, 0)
    }
    /// A cache whose buffers keep room for `reserve` more positions after the first forward
    /// (e.g. the 6 decode steps of an action): the KV-cached steps then copy one position per
    /// layer instead of the whole cache (concatenation), the largest cost of a decode step at
    /// B = 32 on CPU (docs/BENCHMARKS.md, "Profiling notes").
    pub fn with_reserve(n_layers: usize, reserve: i64) -> KvCache {
        KvCache { layers: (0..n_layers).map(|_| None).collect(), reserve: reserve.max(0) }
    }
    /// Number of cached positions.
    pub fn len(&self) -> i64 {
        self.layers.first().and_then(|l| l.as_ref()).map_or(0, |l| l.len)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The cached keys and values in `kind` (buffers and free room kept), for decoding with a
    /// model of another dtype than the one that filled the cache.
    pub fn to_kind(&mut self, kind: Kind) {
        for layer in self.layers.iter_mut().flatten() {
            layer.k = layer.k.to_kind(kind);
            layer.v = layer.v.to_kind(kind);
        }
    }
}

/// HF rotate_half convention: the two halves of head_dim are the (real, imaginary) pairs.
fn rotate_half(x: &Tensor) -> Tensor {
    let d = *x.size().last().unwrap();
    let x1 = x.narrow(-1, 0, d / 2);
    let x2 = x.narrow(-1, d / 2, d / 2);
    Tensor::cat(&[-x2, x1], -1)
}

/// RoPE's inverse frequencies theta^(-2i/head_dim), [head_dim / 2] f32, computed as HF does.
fn inv_freq(head_dim: i64, theta: f64, device: tch::Device) -> Tensor {
    let exponents = Tensor::arange_start_step(0, head_dim, 2, (Kind::Int64, device)).to_kind(Kind::Float)
        / head_dim as f64;
    Tensor::pow_scalar(theta, &exponents).reciprocal()
}

/// cos/sin [B, 1, T, head_dim] for integer positions [B, T]; computed in f32 like HF.
fn rope(position_ids: &Tensor, inv_freq: &Tensor, kind: Kind) -> (Tensor, Tensor) {
    let freqs = position_ids.to_kind(Kind::Float).unsqueeze(-1) * inv_freq.view([1, 1, -1]);
    let emb = Tensor::cat(&[&freqs, &freqs], -1).unsqueeze(1);
    (emb.cos().to_kind(kind), emb.sin().to_kind(kind))
}

#[derive(Debug)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    heads: i64,
    kv_heads: i64,
    head_dim: i64,
}

impl Attention {
    /// Self-attention over `x` [B, T, H]. Keys and values come from every position (and join
    /// the cache); queries only from the positions `rows` [B, K] when given, so the output is
    /// [B, K, H] instead of [B, T, H].
    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: &Tensor,
        cache: Option<(&mut Option<LayerCache>, i64)>,
        rows: Option<&Tensor>,
    ) -> Tensor {
        let (b, t, _) = x.size3().unwrap();
        let shape = |y: Tensor, h: i64| {
            let t = y.size()[1];
            y.view([b, t, h, self.head_dim]).transpose(1, 2)
        };
        let (xq, cos_q, sin_q, mask) = match rows {
            None => (x.shallow_clone(), cos.shallow_clone(), sin.shallow_clone(), mask.shallow_clone()),
            Some(r) => {
                let along_t = |m: &Tensor| {
                    let s = m.size();
                    m.expand([b, s[1], t, s[3]], false).gather(
                        2,
                        &r.view([b, 1, -1, 1]).expand([b, s[1], -1, s[3]], false),
                        false,
                    )
                };
                (gather_rows(x, r), along_t(cos), along_t(sin), along_t(mask))
            }
        };
        let q = shape(self.q_proj.forward(&xq), self.heads);
        let k = shape(self.k_proj.forward(x), self.kv_heads);
        let v = shape(self.v_proj.forward(x), self.kv_heads);
        let q = &q * &cos_q + rotate_half(&q) * &sin_q;
        let k = &k * cos + rotate_half(&k) * sin;
        let (k, v) = match cache {
            None => (k, v),
            Some((slot, reserve)) => match slot {
                Some(layer) => layer.append(&k, &v, reserve),
                None => {
                    let layer = slot.insert(LayerCache::new(&k, &v, reserve));
                    (layer.k.narrow(2, 0, layer.len), layer.v.narrow(2, 0, layer.len))
                }
            },
        };
        // Grouped-query attention inside the kernel (`enable_gqa`): each K/V head serves
        // heads / kv_heads query heads without the repeat_interleave copies of K and V, the same
        // numbers and ~30% faster prefill attention on CPU (docs/BENCHMARKS.md, "Profiling notes").
        let gqa = self.heads != self.kv_heads;
        let o = Tensor::scaled_dot_product_attention(&q, &k, &v, Some(&mask), 0.0, false, None, gqa);
        let tq = o.size()[2];
        self.o_proj.forward(&o.transpose(1, 2).reshape([b, tq, self.heads * self.head_dim]))
    }
}

/// The rows `rows` [B, K] of `x` [B, T, H] -> [B, K, H].
fn gather_rows(x: &Tensor, rows: &Tensor) -> Tensor {
    let h = x.size()[2];
    x.gather(1, &rows.unsqueeze(-1).expand([-1, -1, h], false), false)
}

#[derive(Debug)]
struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

#[derive(Debug)]
struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: Attention,
    post_attention_layernorm: RmsNorm,
    mlp: Mlp,
}

#[derive(Debug)]
pub struct Llama {
    pub config: TextConfig,
    pub embed_tokens: Tensor,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    pub lm_head: Linear,
    /// RoPE's inverse frequencies (a constant of the config, not a checkpoint tensor): made
    /// once, not in every forward (a cached decode step is ~100 small ops; this was 5 of them).
    inv_freq: Tensor,
}

impl Llama {
    /// `p` is the `language_model` path: creates `model.*` and `lm_head.weight`.
    pub fn new(p: nn::Path, c: &TextConfig, init: WeightInit) -> Llama {
        let (h, i) = (c.hidden_size, c.intermediate_size);
        let hd = c.head_dim();
        let m = &p / "model";
        let embed_tokens = (&m / "embed_tokens").var("weight", &[c.vocab_size, h], init.weight());
        let layers = (0..c.num_hidden_layers)
            .map(|l| {
                let lp = &m / "layers" / l;
                let a = &lp / "self_attn";
                let f = &lp / "mlp";
                let bias = c.attention_bias;
                DecoderLayer {
                    input_layernorm: RmsNorm::new(&lp / "input_layernorm", h, c.rms_norm_eps, init),
                    self_attn: Attention {
                        q_proj: Linear::new(&a / "q_proj", h, c.num_attention_heads * hd, bias, init),
                        k_proj: Linear::new(&a / "k_proj", h, c.kv_heads() * hd, bias, init),
                        v_proj: Linear::new(&a / "v_proj", h, c.kv_heads() * hd, bias, init),
                        o_proj: Linear::new(&a / "o_proj", c.num_attention_heads * hd, h, bias, init),
                        heads: c.num_attention_heads,
                        kv_heads: c.kv_heads(),
                        head_dim: hd,
                    },
                    post_attention_layernorm: RmsNorm::new(
                        &lp / "post_attention_layernorm",
                        h,
                        c.rms_norm_eps,
                        init,
                    ),
                    mlp: Mlp {
                        gate_proj: Linear::new(&f / "gate_proj", h, i, false, init),
                        up_proj: Linear::new(&f / "up_proj", h, i, false, init),
                        down_proj: Linear::new(&f / "down_proj", i, h, false, init),
                    },
                }
            })
            .collect();
        let norm = RmsNorm::new(&m / "norm", h, c.rms_norm_eps, init);
        let lm_head = if c.tie_word_embeddings {
            Linear { weight: embed_tokens.shallow_clone(), bias: None, lora: None }
        } else {
            Linear::new(&p / "lm_head", h, c.vocab_size, false, init)
        };
        let inv_freq = inv_freq(hd, c.rope_theta, p.device());
        Llama { config: c.clone(), embed_tokens, layers, norm, lm_head, inv_freq }
    }

    /// The shapes `new` creates under `p` (the `language_model` path).
    pub fn shapes(out: &mut Shapes, p: &str, c: &TextConfig) {
        let (h, i, hd) = (c.hidden_size, c.intermediate_size, c.head_dim());
        let (q, kv) = (c.num_attention_heads * hd, c.kv_heads() * hd);
        let m = format!("{p}.model");
        record(out, &format!("{m}.embed_tokens"), "weight", &[c.vocab_size, h]);
        for l in 0..c.num_hidden_layers {
            let lp = format!("{m}.layers.{l}");
            RmsNorm::shapes(out, &format!("{lp}.input_layernorm"), h);
            for (name, i_dim, o_dim) in
                [("q_proj", h, q), ("k_proj", h, kv), ("v_proj", h, kv), ("o_proj", q, h)]
            {
                Linear::shapes(out, &format!("{lp}.self_attn.{name}"), i_dim, o_dim, c.attention_bias);
            }
            RmsNorm::shapes(out, &format!("{lp}.post_attention_layernorm"), h);
            Linear::shapes(out, &format!("{lp}.mlp.gate_proj"), h, i, false);
            Linear::shapes(out, &format!("{lp}.mlp.up_proj"), h, i, false);
            Linear::shapes(out, &format!("{lp}.mlp.down_proj"), i, h, false);
        }
        RmsNorm::shapes(out, &format!("{m}.norm"), h);
        if !c.tie_word_embeddings {
            Linear::shapes(out, &format!("{p}.lm_head"), h, c.vocab_size, false);
        }
    }

    pub fn embed(&self, ids: &Tensor) -> Tensor {
        Tensor::embedding(&self.embed_tokens, ids, -1, false, false)
    }

    /// Runs the decoder over `embeds` [B,T,H] at `position_ids` [B,T]. `key_mask` [B, past+T]
    /// (bool, true = real token) covers the cached and new positions. Returns the final-normed
    /// hidden states [B,T,H]; the cache, if given, is extended by T.
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        position_ids: &Tensor,
        key_mask: &Tensor,
        cache: Option<&mut KvCache>,
    ) -> Tensor {
        self.forward_embeds_at(embeds, position_ids, key_mask, cache, None)
    }

    /// `forward_embeds` returning only the hidden states at `outputs` [B, K] (indices into T):
    /// [B, K, H]. The last layer then computes queries, attention output and MLP for those K
    /// positions alone (every position still gives its keys and values to the attention and the
    /// cache): a prefill that needs one position's state skips most of its last layer, which for
    /// `tiny`'s 2 layers is ~40% of the prefill (docs/BENCHMARKS.md, "Profiling notes").
    pub fn forward_embeds_at(
        &self,
        embeds: &Tensor,
        position_ids: &Tensor,
        key_mask: &Tensor,
        mut cache: Option<&mut KvCache>,
        outputs: Option<&Tensor>,
    ) -> Tensor {
        let (b, t, _) = embeds.size3().unwrap();
        let past = cache.as_ref().map_or(0, |c| c.len());
        let dev = embeds.device();
        let (cos, sin) = rope(position_ids, &self.inv_freq, embeds.kind());
        // Query i (absolute past+i) sees key j <= past+i that is real; always itself, so padded
        // query rows stay finite (their outputs are never used).
        let key_real = key_mask.to_kind(Kind::Bool).view([b, 1, 1, past + t]);
        let mask = if t == 1 {
            // A cached decode step: every key is at or before the query, which is the last.
            key_real.logical_or(&Tensor::arange(past + 1, (Kind::Int64, dev)).eq(past).view([
                1,
                1,
                1,
                past + 1,
            ]))
        } else {
            let qi = Tensor::arange_start(past, past + t, (Kind::Int64, dev)).view([t, 1]);
            let kj = Tensor::arange(past + t, (Kind::Int64, dev)).view([1, past + t]);
            let causal = kj.le_tensor(&qi);
            let diag = kj.eq_tensor(&qi);
            causal.view([1, 1, t, past + t]).logical_and(&key_real).logical_or(&diag.view([
                1,
                1,
                t,
                past + t,
            ]))
        };
        let n_layers = self.layers.len();
        let mut x = embeds.shallow_clone();
        for (li, layer) in self.layers.iter().enumerate() {
            let slot = cache.as_mut().map(|c| (&mut c.layers[li], c.reserve));
            let rows = if li + 1 == n_layers { outputs } else { None };
            let h =
                layer.self_attn.forward(&layer.input_layernorm.forward(&x), &cos, &sin, &mask, slot, rows);
            // Out of place on purpose: `+=` would overwrite a tensor autograd saved for backward.
            x = match rows {
                Some(r) => gather_rows(&x, r) + h,
                None => &x + h,
            };
            let y = layer.post_attention_layernorm.forward(&x);
            let m = &layer.mlp;
            let f = m.down_proj.forward(&(m.gate_proj.forward(&y).silu() * m.up_proj.forward(&y)));
            x = &x + f;
        }
        match (outputs, n_layers) {
            // No layers: the embeddings themselves.
            (Some(r), 0) => self.norm.forward(&gather_rows(&x, r)),
            _ => self.norm.forward(&x),
        }
    }

    /// f32 logits of (already normed) hidden states [..., H] -> [..., vocab].
    pub fn logits(&self, hidden: &Tensor) -> Tensor {
        self.lm_head.forward(hidden).to_kind(Kind::Float)
    }

    /// Logits restricted to a contiguous id range (only those rows of lm_head are multiplied).
    pub fn logits_range(&self, hidden: &Tensor, start: i64, len: i64) -> Tensor {
        self.lm_head.forward_rows(hidden, start, len).to_kind(Kind::Float)
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Every linear layer with its full checkpoint module name (`language_model.model.layers.0.
    /// self_attn.q_proj`, ..., `language_model.lm_head`), for LoRA.
    pub fn linears_mut(&mut self) -> Vec<(String, &mut Linear)> {
        let mut out = Vec::new();
        for (i, l) in self.layers.iter_mut().enumerate() {
            let pre = format!("language_model.model.layers.{i}");
            let a = &mut l.self_attn;
            out.push((format!("{pre}.self_attn.q_proj"), &mut a.q_proj));
            out.push((format!("{pre}.self_attn.k_proj"), &mut a.k_proj));
            out.push((format!("{pre}.self_attn.v_proj"), &mut a.v_proj));
            out.push((format!("{pre}.self_attn.o_proj"), &mut a.o_proj));
            let m = &mut l.mlp;
            out.push((format!("{pre}.mlp.gate_proj"), &mut m.gate_proj));
            out.push((format!("{pre}.mlp.up_proj"), &mut m.up_proj));
            out.push((format!("{pre}.mlp.down_proj"), &mut m.down_proj));
        }
        out.push(("language_model.lm_head".to_string(), &mut self.lm_head));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device};

    /// Asking for some positions only (the last layer then works on those rows alone) gives the
    /// same hidden states as the full forward at those positions, for left-padded rows and
    /// through the cache, and the cache holds every position's keys and values, so the decode
    /// steps after such a prefill agree too.
    #[test]
    fn selected_outputs_match_the_full_forward_and_fill_the_whole_cache() {
        tch::manual_seed(6);
        let config = crate::config::OpenVlaConfig::builtin("tiny").unwrap().text_config;
        let vs = nn::VarStore::new(Device::Cpu);
        let llama = Llama::new(vs.root() / "language_model", &config, WeightInit::Random);
        let (b, t) = (3, 9);
        let embeds = Tensor::randn([b, t + 1, config.hidden_size], (Kind::Float, Device::Cpu));
        // Row 1 left-padded by 3, row 2 by 1.
        let mask = Tensor::ones([b, t + 1], (Kind::Bool, Device::Cpu));
        let _ = mask.get(1).narrow(0, 0, 3).fill_(0);
        let _ = mask.get(2).narrow(0, 0, 1).fill_(0);
        let positions = crate::openvla::positions_from_mask(&mask);
        let prompt = |x: &Tensor| x.narrow(1, 0, t);
        let full = tch::no_grad(|| llama.forward_embeds(&embeds, &positions, &mask, None));
        let rows = Tensor::from_slice(&[8i64, 2, 8, 0, 5, 7]).view([b, 2]);
        let picked = full.gather(1, &rows.unsqueeze(-1).expand([-1, -1, config.hidden_size], false), false);
        let at = tch::no_grad(|| llama.forward_embeds_at(&embeds, &positions, &mask, None, Some(&rows)));
        assert_eq!(at.size(), [b, 2, config.hidden_size]);
        let diff = (&at - &picked).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "selected rows differ from the full forward by {diff}");

        // Prefill of the first t positions keeping only the last, then one cached step.
        let mut cache = KvCache::with_reserve(llama.num_layers(), 1);
        let last = Tensor::full([b, 1], t - 1, (Kind::Int64, Device::Cpu));
        let pre = tch::no_grad(|| {
            llama.forward_embeds_at(
                &prompt(&embeds),
                &prompt(&positions),
                &prompt(&mask),
                Some(&mut cache),
                Some(&last),
            )
        });
        assert_eq!(cache.len(), t);
        let step = tch::no_grad(|| {
            llama.forward_embeds(&embeds.narrow(1, t, 1), &positions.narrow(1, t, 1), &mask, Some(&mut cache))
        });
        let want = Tensor::cat(&[full.narrow(1, t - 1, 2)], 1);
        let got = Tensor::cat(&[pre, step], 1);
        let diff = (&got - &want).abs().max().double_value(&[]);
        assert!(
            diff < 1e-5,
            "prefill at the last position + cached step differ from the full forward by {diff}"
        );
    }

    /// Decoding token by token through the cache gives the hidden states of one forward over the
    /// whole sequence, whether the new positions fit in the reserved room (written in place) or
    /// not (the buffers grow), and the GQA path is exercised (4 query heads, 2 KV heads).
    #[test]
    fn cached_steps_match_a_full_forward_in_place_and_when_the_cache_grows() {
        tch::manual_seed(5);
        let config = crate::config::OpenVlaConfig::builtin("tiny").unwrap().text_config;
        assert_ne!(config.num_attention_heads, config.kv_heads(), "tiny must use GQA");
        let vs = nn::VarStore::new(Device::Cpu);
        let llama = Llama::new(vs.root() / "language_model", &config, WeightInit::Random);
        let (b, prompt, steps) = (3, 5, 6);
        let total = prompt + steps;
        let embeds = Tensor::randn([b, total, config.hidden_size], (Kind::Float, Device::Cpu));
        let mask = Tensor::ones([b, total], (Kind::Bool, Device::Cpu));
        let positions = Tensor::arange(total, (Kind::Int64, Device::Cpu)).view([1, -1]).expand([b, -1], true);
        let full = tch::no_grad(|| llama.forward_embeds(&embeds, &positions, &mask, None));
        // Room for 2 of the 6 steps: the third step grows the buffers.
        for reserve in [steps, 2, 0] {
            let mut cache = KvCache::with_reserve(llama.num_layers(), reserve);
            let mut outs = vec![tch::no_grad(|| {
                llama.forward_embeds(
                    &embeds.narrow(1, 0, prompt),
                    &positions.narrow(1, 0, prompt),
                    &mask.narrow(1, 0, prompt),
                    Some(&mut cache),
                )
            })];
            for s in prompt..total {
                outs.push(tch::no_grad(|| {
                    llama.forward_embeds(
                        &embeds.narrow(1, s, 1),
                        &positions.narrow(1, s, 1),
                        &mask.narrow(1, 0, s + 1),
                        Some(&mut cache),
                    )
                }));
            }
            assert_eq!(cache.len(), total);
            let stepped = Tensor::cat(&outs, 1);
            let diff = (&stepped - &full).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "reserve {reserve}: cached steps differ from the full forward by {diff}");
        }
    }
}
