//! The full OpenVLA model: vision backbone -> projector -> Llama, with the patch embeddings
//! inserted right after BOS: cat(emb[:, :1], patches, emb[:, 1:]), fully causal attention.
//!
//! Also the actor API used by RL: batched action sampling (prefill + cached decode steps) and
//! teacher-forced scoring of given action tokens (with gradients).
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::config::{ModelDims, OpenVlaConfig};
use crate::layers::{Shapes, WeightInit};
use crate::llama::{KvCache, Llama};
use crate::preprocess::PromptBatch;
use crate::projector::Projector;
use crate::vision::VisionBackbone;

#[derive(Debug)]
pub struct OpenVla {
    pub config: OpenVlaConfig,
    pub dims: ModelDims,
    pub vision_backbone: VisionBackbone,
    pub projector: Projector,
    pub language_model: Llama,
}

/// How action tokens are chosen.
#[derive(Debug, Clone)]
pub struct SampleOptions {
    /// <= 0: greedy (log-probs/entropy then refer to the temperature-1 distribution).
    pub temperature: f64,
    /// Softmax over the 256 action tokens only (default), or over the whole vocabulary.
    pub restrict_to_actions: bool,
    /// Tokens per action (7 for LIBERO: xyz, rpy, gripper).
    pub action_dim: i64,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions { temperature: 1.0, restrict_to_actions: true, action_dim: 7 }
    }
}

/// Result of `sample` / `score`. All [B, action_dim] except `hidden`.
#[derive(Debug)]
pub struct ActionOutput {
    /// Token ids (Int64).
    pub tokens: Tensor,
    /// log pi(token) under the temperature-scaled (and restricted, if so) distribution, f32.
    pub log_probs: Tensor,
    /// Entropy of that distribution, f32.
    pub entropy: Tensor,
    /// Final-normed LLM hidden state [B, hidden] at the position predicting the first action
    /// token (input for a value head), in the model's kind.
    pub hidden: Tensor,
}

/// Wall seconds spent in each stage of `sample_from_patches_timed`, added up over calls (what
/// `vla-rl bench rollout` breaks an env step into).
#[derive(Debug, Clone, Default)]
pub struct SampleTimings {
    /// Prompt embeddings, patch insertion after BOS, masks and positions.
    pub assemble: f64,
    /// The LLM over prompt + patches, filling the KV cache.
    pub prefill: f64,
    /// The cached LLM steps of action tokens 2..action_dim.
    pub decode: f64,
    /// Every token's `lm_head` rows, log-softmax, entropy and draw.
    pub sampling: f64,
}

/// Runs `f`, adding its wall time to `slot` when there is one. On CUDA it synchronises first,
/// so that the time is the stage's own and not the queue's; with `None` it only runs `f`.
pub fn time_stage<T>(slot: Option<&mut f64>, device: Device, f: impl FnOnce() -> T) -> T {
    let Some(slot) = slot else { return f() };
    let started = Instant::now();
    let out = f();
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
    *slot += started.elapsed().as_secs_f64();
    out
}

/// Multimodal LLM inputs.
pub struct MultimodalInputs {
    pub embeds: Tensor,
    /// [B, T+P] bool, true = real.
    pub mask: Tensor,
    /// [B, T+P] int64 RoPE positions (0 at each example's first real token).
    pub positions: Tensor,
}

impl OpenVla {
    /// Creates all variables under `root` with the checkpoint's names.
    pub fn new(root: &nn::Path, config: &OpenVlaConfig, init: WeightInit) -> Result<OpenVla> {
        let dims = config.dims()?;
        let vision_backbone = VisionBackbone::new(root / "vision_backbone", &dims, init);
        let projector =
            Projector::new(root / "projector", dims.vision_dim, config.text_config.hidden_size, init);
        let language_model = Llama::new(root / "language_model", &config.text_config, init);
        Ok(OpenVla { config: config.clone(), dims, vision_backbone, projector, language_model })
    }

    /// Every variable `new` creates, name -> shape, from the config alone (validated first;
    /// nothing allocated): `checkpoint::load` compares the files' headers with it before it
    /// builds the model, so a config that disagrees with the weights costs no allocation.
    pub fn tensor_shapes(config: &OpenVlaConfig) -> Result<Shapes> {
        let dims = config.dims()?;
        let mut out = Shapes::new();
        VisionBackbone::shapes(&mut out, "vision_backbone", &dims);
        Projector::shapes(&mut out, "projector", dims.vision_dim, config.text_config.hidden_size);
        Llama::shapes(&mut out, "language_model", &config.text_config);
        Ok(out)
    }

    pub fn device(&self) -> Device {
        self.language_model.embed_tokens.device()
    }
    pub fn kind(&self) -> Kind {
        self.language_model.embed_tokens.kind()
    }

    /// True for the variables of the vision towers and the projector (checkpoint names): what
    /// "frozen vision" freezes, and what patch-embedding caches depend on.
    pub fn is_vision_variable(name: &str) -> bool {
        name.starts_with("vision_backbone.") || name.starts_with("projector.")
    }

    /// First action token id and count: ids [pad_token_id - n_bins, pad_token_id).
    pub fn action_token_range(&self) -> (i64, i64) {
        (self.config.tokenizer_vocab_size() - self.config.n_action_bins, self.config.n_action_bins)
    }

    /// [B,6,H,W] -> projected patch embeddings [B, P, hidden].
    pub fn patch_embeddings(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let pv = pixel_values.to_device(self.device()).to_kind(self.kind());
        Ok(self.projector.forward(&self.vision_backbone.forward(&pv)?))
    }

    /// Embeddings with patches inserted after each example's first real token (BOS), so left
    /// padding stays on the left: [pads, BOS, patches, rest].
    pub fn multimodal_inputs(
        &self,
        pixel_values: &Tensor,
        input_ids: &Tensor,
        attention_mask: &Tensor,
    ) -> Result<MultimodalInputs> {
        let pb = pixel_values.size().first().copied().unwrap_or(-1);
        let b = input_ids.size().first().copied().unwrap_or(-1);
        ensure!(pb == b, "pixel_values batch {pb} != prompt batch {b}");
        self.multimodal_inputs_from_patches(&self.patch_embeddings(pixel_values)?, input_ids, attention_mask)
    }

    /// As `multimodal_inputs`, from projected patch embeddings [B, P, hidden] computed before
    /// (`patch_embeddings`): with frozen vision, RL keeps them from the rollout for the update.
    pub fn multimodal_inputs_from_patches(
        &self,
        patches: &Tensor,
        input_ids: &Tensor,
        attention_mask: &Tensor,
    ) -> Result<MultimodalInputs> {
        self.assemble(patches, input_ids, attention_mask, 0)
    }

    /// `multimodal_inputs_from_patches` for a sequence that `appended` action tokens will
    /// extend. Checks, before anything sequence-sized is allocated, that the prompt, the patches
    /// and those tokens fit `max_position_embeddings` (a 100 KB instruction would otherwise
    /// build a multi-GB attention mask) and, in the one device-to-host copy this already made,
    /// that every prompt id is an embedding row.
    fn assemble(
        &self,
        patches: &Tensor,
        input_ids: &Tensor,
        attention_mask: &Tensor,
        appended: i64,
    ) -> Result<MultimodalInputs> {
        let dev = self.device();
        let (b, t) = input_ids.size2().context("input_ids must be [B, T]")?;
        ensure!(b > 0 && t > 0, "empty prompt batch: input_ids are [{b}, {t}]");
        ensure!(
            attention_mask.size() == [b, t],
            "attention_mask {:?} does not match input_ids [{b}, {t}]",
            attention_mask.size()
        );
        let tc = &self.config.text_config;
        let hidden = tc.hidden_size;
        let (pb, p, ph) = patches.size3().context("patch embeddings must be [B, P, hidden]")?;
        ensure!(
            pb == b && ph == hidden,
            "patch embeddings [{pb}, {p}, {ph}] do not match the prompt batch {b} and hidden size {hidden}"
        );
        let positions = t + p + appended;
        ensure!(
            positions <= tc.max_position_embeddings,
            "prompt too long: {t} prompt tokens (padded) + {p} image patches + {appended} action tokens = \
             {positions} positions, more than text_config.max_position_embeddings = {}; shorten the \
             instruction",
            tc.max_position_embeddings
        );
        let ids = input_ids.to_device(dev);
        let mask = attention_mask.to_device(dev).to_kind(Kind::Bool);
        let patches = patches.to_device(dev).to_kind(self.kind());
        // Each row's first real position, then the smallest and largest id, in one copy (an id
        // outside the embedding would be a libtorch panic on the CPU, a device assert on a GPU).
        let ends = Tensor::stack(&[ids.min(), ids.max()], 0).to_kind(Kind::Int64);
        let host: Vec<i64> = Vec::try_from(
            Tensor::cat(&[mask.to_kind(Kind::Int64).argmax(1, false), ends], 0).to_device(Device::Cpu),
        )?;
        let (first, lo, hi) = (&host[..b as usize], host[b as usize], host[b as usize + 1]);
        ensure!(
            lo >= 0 && hi < tc.vocab_size,
            "prompt token ids span {lo}..={hi}, outside the embedding rows 0..{} (text_config.vocab_size): \
             does the tokenizer fit the checkpoint?",
            tc.vocab_size
        );
        let emb = self.language_model.embed(&ids);
        let ones = Tensor::ones([p], (Kind::Bool, dev));
        let mut es = Vec::with_capacity(b as usize);
        let mut ms = Vec::with_capacity(b as usize);
        for (i, &f) in first.iter().enumerate() {
            let (e, m) = (emb.get(i as i64), mask.get(i as i64));
            es.push(Tensor::cat(
                &[e.narrow(0, 0, f + 1), patches.get(i as i64), e.narrow(0, f + 1, t - f - 1)],
                0,
            ));
            ms.push(Tensor::cat(
                &[m.narrow(0, 0, f + 1), ones.shallow_clone(), m.narrow(0, f + 1, t - f - 1)],
                0,
            ));
        }
        let embeds = Tensor::stack(&es, 0);
        let mask = Tensor::stack(&ms, 0);
        let positions = positions_from_mask(&mask);
        Ok(MultimodalInputs { embeds, mask, positions })
    }

    /// Full-sequence f32 logits [B, T+P, vocab] (parity checks and debugging).
    pub fn forward(
        &self,
        pixel_values: &Tensor,
        input_ids: &Tensor,
        attention_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let ones;
        let mask = match attention_mask {
            Some(m) => m,
            None => {
                ones = input_ids.ones_like().to_kind(Kind::Bool);
                &ones
            }
        };
        let mm = self.multimodal_inputs(pixel_values, input_ids, mask)?;
        let h = self.language_model.forward_embeds(&mm.embeds, &mm.positions, &mm.mask, None);
        Ok(self.language_model.logits(&h))
    }

    fn head_logits(&self, h: &Tensor, opts: &SampleOptions) -> Tensor {
        if opts.restrict_to_actions {
            let (s, n) = self.action_token_range();
            self.language_model.logits_range(h, s, n)
        } else {
            self.language_model.logits(h)
        }
    }

    /// Samples `action_dim` tokens per example: prefill + (action_dim - 1) cached steps, no grad.
    pub fn sample(
        &self,
        pixel_values: &Tensor,
        prompts: &PromptBatch,
        opts: &SampleOptions,
    ) -> Result<ActionOutput> {
        let patches = tch::no_grad(|| self.patch_embeddings(pixel_values))?;
        self.sample_from_patches(&patches, prompts, opts)
    }

    /// `sample` from projected patch embeddings (`patch_embeddings`).
    pub fn sample_from_patches(
        &self,
        patches: &Tensor,
        prompts: &PromptBatch,
        opts: &SampleOptions,
    ) -> Result<ActionOutput> {
        self.sample_from_patches_timed(patches, prompts, opts, None)
    }

    /// `sample_from_patches`, adding each stage's wall time to `timings` when given (for
    /// benchmarks; with `None` nothing is measured).
    pub fn sample_from_patches_timed(
        &self,
        patches: &Tensor,
        prompts: &PromptBatch,
        opts: &SampleOptions,
        timings: Option<&mut SampleTimings>,
    ) -> Result<ActionOutput> {
        self.sample_from_patches_decoding_with(self, patches, prompts, opts, None, timings)
    }

    /// `sample_from_patches_timed` with the prefill run by this model and the cached decode
    /// steps and every token's action head by `decoder`, a model of the same config and
    /// weights, possibly in another dtype (`ppo.rollout_dtype = "mixed"`: bf16 towers and prefill,
    /// where AMX pays, and f32 single-token steps, which bf16 makes slower on CPU). The prefill's
    /// cache and hidden state are converted to the decoder's dtype. `uniforms` [B, action_dim]
    /// in (0, 1]: token k of row b is drawn by inverse CDF at `uniforms[b][k]` (the caller's
    /// random streams, e.g. one per episode); `None` draws from libtorch's generator. Greedy
    /// sampling reads neither.
    pub fn sample_from_patches_decoding_with(
        &self,
        decoder: &OpenVla,
        patches: &Tensor,
        prompts: &PromptBatch,
        opts: &SampleOptions,
        uniforms: Option<&Tensor>,
        mut timings: Option<&mut SampleTimings>,
    ) -> Result<ActionOutput> {
        let dev = self.device();
        // (Checked only for a second model: this runs once per env step.)
        if !std::ptr::eq(decoder, self) {
            ensure!(
                decoder.device() == dev,
                "the decoder is on {:?}, the prefill on {dev:?}",
                decoder.device()
            );
            ensure!(
                decoder.config == self.config,
                "the decoder's config differs from the prefill model's (it must hold the same weights)"
            );
        }
        ensure!(opts.action_dim > 0, "action_dim must be at least 1, got {}", opts.action_dim);
        let uniforms = match uniforms {
            Some(u) => {
                let b = prompts.input_ids.size()[0];
                ensure!(
                    u.size() == [b, opts.action_dim],
                    "uniforms of shape {:?} for a batch of {b} with action_dim {}: expected [{b}, {}]",
                    u.size(),
                    opts.action_dim,
                    opts.action_dim
                );
                Some(u.to_device(dev).to_kind(Kind::Float))
            }
            None => None,
        };
        tch::no_grad(|| {
            let mm = time_stage(timings.as_deref_mut().map(|t| &mut t.assemble), dev, || {
                self.assemble(patches, &prompts.input_ids, &prompts.attention_mask, opts.action_dim - 1)
            })?;
            let mut cache = KvCache::with_reserve(self.language_model.num_layers(), opts.action_dim - 1);
            let last = last_real_index(&mm.mask);
            let first_hidden = time_stage(timings.as_deref_mut().map(|t| &mut t.prefill), dev, || {
                let at = last.view([-1, 1]);
                self.language_model
                    .forward_embeds_at(&mm.embeds, &mm.positions, &mm.mask, Some(&mut cache), Some(&at))
                    .squeeze_dim(1)
            });
            if decoder.kind() != self.kind() {
                cache.to_kind(decoder.kind());
            }
            let first_hidden = first_hidden.to_kind(decoder.kind());
            let mut pos = mm.positions.gather(1, &last.view([-1, 1]), false);
            // The key mask of every decode step at once (the new tokens are real): each step
            // reads a prefix instead of concatenating a column onto the last step's mask.
            let (b, prompt_len) = mm.mask.size2()?;
            let decode_mask =
                Tensor::cat(&[&mm.mask, &Tensor::ones([b, opts.action_dim - 1], (Kind::Bool, dev))], 1);
            let mut cur = first_hidden.shallow_clone();
            let (mut toks, mut lps, mut ents, mut finite) = (vec![], vec![], vec![], vec![]);
            let offset = if opts.restrict_to_actions { self.action_token_range().0 } else { 0 };
            for step in 0..opts.action_dim {
                let (idx, lp, ent, ok) =
                    time_stage(timings.as_deref_mut().map(|t| &mut t.sampling), dev, || {
                        let u = uniforms.as_ref().map(|u| u.select(1, step));
                        choose(&decoder.head_logits(&cur, opts), opts.temperature, u.as_ref())
                    });
                let tok = &idx + offset;
                toks.push(tok.shallow_clone());
                lps.push(lp);
                ents.push(ent);
                finite.push(ok);
                if step + 1 == opts.action_dim {
                    break;
                }
                cur = time_stage(timings.as_deref_mut().map(|t| &mut t.decode), dev, || {
                    pos += 1;
                    let mask = decode_mask.narrow(1, 0, prompt_len + step + 1);
                    let emb = decoder.language_model.embed(&tok.view([-1, 1]));
                    decoder.language_model.forward_embeds(&emb, &pos, &mask, Some(&mut cache)).squeeze_dim(1)
                });
            }
            // One reduction and copy per call, not per step: on a GPU a check inside the loop
            // would wait for every step.
            let finite = Tensor::stack(&finite, 1);
            if finite.all().int64_value(&[]) == 0 {
                return Err(non_finite_logits(&finite, opts));
            }
            Ok(ActionOutput {
                tokens: Tensor::stack(&toks, 1),
                log_probs: Tensor::stack(&lps, 1),
                entropy: Tensor::stack(&ents, 1),
                hidden: first_hidden,
            })
        })
    }

    /// The LLM's hidden state at each example's last real prompt position, [B, hidden], with
    /// gradients: the state that predicts the first action token, which heads on the VLM (the
    /// reward model's progress head) read.
    pub fn prompt_hidden_from_patches(&self, patches: &Tensor, prompts: &PromptBatch) -> Result<Tensor> {
        let mm = self.multimodal_inputs_from_patches(patches, &prompts.input_ids, &prompts.attention_mask)?;
        let at = last_real_index(&mm.mask).view([-1, 1]);
        let h = self.language_model.forward_embeds_at(&mm.embeds, &mm.positions, &mm.mask, None, Some(&at));
        Ok(h.squeeze_dim(1))
    }

    /// Teacher-forced log-probs/entropy of given action tokens [B, action_dim] (with gradients).
    pub fn score(
        &self,
        pixel_values: &Tensor,
        prompts: &PromptBatch,
        tokens: &Tensor,
        opts: &SampleOptions,
    ) -> Result<ActionOutput> {
        self.score_from_patches(&self.patch_embeddings(pixel_values)?, prompts, tokens, opts)
    }

    /// `score` from projected patch embeddings: no vision forward (or backward) at all.
    pub fn score_from_patches(
        &self,
        patches: &Tensor,
        prompts: &PromptBatch,
        tokens: &Tensor,
        opts: &SampleOptions,
    ) -> Result<ActionOutput> {
        let dev = self.device();
        let (b, a) = tokens.size2().context("action tokens must be [B, action_dim]")?;
        ensure!(a == opts.action_dim, "action tokens have {a} columns, action_dim is {}", opts.action_dim);
        ensure!(a > 0, "action_dim must be at least 1, got {a}");
        let tokens = tokens.to_device(dev).to_kind(Kind::Int64);
        let (start, n) = if opts.restrict_to_actions {
            self.action_token_range()
        } else {
            (0, self.config.text_config.vocab_size)
        };
        let i = &tokens - start;
        let bad = i.lt(0).logical_or(&i.ge(n)).any().int64_value(&[]);
        if bad != 0 {
            bail!(
                "score: tokens outside the {} [{start}, {})",
                if opts.restrict_to_actions { "action range (restrict_to_actions)" } else { "vocabulary" },
                start + n
            );
        }
        let idx = if opts.restrict_to_actions { i } else { tokens.shallow_clone() };
        let mm = self.assemble(patches, &prompts.input_ids, &prompts.attention_mask, a - 1)?;
        let l = mm.embeds.size()[1];
        let last = last_real_index(&mm.mask);
        let prev = tokens.narrow(1, 0, a - 1);
        let embeds = Tensor::cat(&[&mm.embeds, &self.language_model.embed(&prev)], 1);
        let mask = Tensor::cat(&[&mm.mask, &prev.ones_like().to_kind(Kind::Bool)], 1);
        let positions = positions_from_mask(&mask);
        // Predicting positions: last real prompt position, then each appended action token.
        let tail =
            Tensor::arange_start(l, l + a - 1, (Kind::Int64, dev)).view([1, -1]).expand([b, -1], false);
        let at = Tensor::cat(&[last.view([-1, 1]), tail], 1);
        let hs = self.language_model.forward_embeds_at(&embeds, &positions, &mask, None, Some(&at));
        let logits = self.head_logits(&hs, opts);
        let (logp, ent) = log_softmax_entropy(&logits, opts.temperature);
        let log_probs = logp.gather(2, &idx.unsqueeze(-1), false).squeeze_dim(-1);
        Ok(ActionOutput { tokens, log_probs, entropy: ent, hidden: hs.select(1, 0) })
    }
}

/// RoPE positions: 0 at the first real token, counting real tokens only.
pub fn positions_from_mask(mask: &Tensor) -> Tensor {
    (mask.to_kind(Kind::Int64).cumsum(1, Kind::Int64) - 1).clamp_min(0)
}

/// Index of the last real position of each row of a [B, T] mask -> [B] int64.
fn last_real_index(mask: &Tensor) -> Tensor {
    let t = mask.size()[1];
    (t - 1) - mask.to_kind(Kind::Int64).flip([1]).argmax(1, false)
}

fn log_softmax_entropy(logits: &Tensor, temperature: f64) -> (Tensor, Tensor) {
    let (logp, _, ent) = distribution(logits, temperature);
    (logp, ent)
}

/// log softmax(logits / T) in f32, its probabilities and its entropy (T <= 0 counts as 1; at
/// T = 1 the division, exact anyway, is skipped).
fn distribution(logits: &Tensor, temperature: f64) -> (Tensor, Tensor, Tensor) {
    let tau = if temperature > 0.0 { temperature } else { 1.0 };
    let logp = if tau == 1.0 {
        logits.log_softmax(-1, Kind::Float)
    } else {
        (logits / tau).log_softmax(-1, Kind::Float)
    };
    let probs = logp.exp();
    let ent = -(&probs * &logp).sum_dim_intlist(-1, false, Kind::Float);
    (logp, probs, ent)
}

/// Picks an index per row of [B, V] logits: greedy (temperature <= 0) or a temperature sample.
/// Also returns, per row, whether its log-probabilities are finite (NaN/inf logits, or a
/// temperature so small that the scaled logits overflow, make them NaN): such a row is drawn
/// from uniform weights instead, since `multinomial` rejects NaN on the CPU and asserts on the
/// GPU, and the caller turns the flags into an error once all steps are done. Rows that are
/// finite are drawn exactly as before. `uniforms` [B] in (0, 1]: each row's draw, by inverse
/// CDF; `None`: libtorch's generator.
fn choose(logits: &Tensor, temperature: f64, uniforms: Option<&Tensor>) -> (Tensor, Tensor, Tensor, Tensor) {
    let (logp, probs, ent) = distribution(logits, temperature);
    let finite = logp.isfinite().all_dim(-1, false);
    let idx = if temperature > 0.0 {
        let weights = probs.where_scalarother(&finite.unsqueeze(-1), 1.0);
        match uniforms {
            Some(u) => inverse_cdf(&weights, u),
            None => weights.multinomial(1, true).squeeze_dim(1),
        }
    } else {
        logits.argmax(-1, false)
    };
    let lp = logp.gather(1, &idx.view([-1, 1]), false).squeeze_dim(1);
    (idx, lp, ent, finite)
}

/// Per row of non-negative `weights` [B, V], the index drawn at `u` [B] in (0, 1]: the first
/// whose cumulative weight reaches u times the row's total (weightless indices are never
/// drawn), so a uniform u draws index i with probability weight i / total, as `multinomial`.
fn inverse_cdf(weights: &Tensor, u: &Tensor) -> Tensor {
    let cdf = weights.cumsum(-1, Kind::Float);
    let v = cdf.size()[1];
    let at = u.view([-1, 1]) * cdf.narrow(1, v - 1, 1);
    // Rounding can leave u x total above the last cumulative weight: clamp into the row.
    cdf.lt_tensor(&at).sum_dim_intlist(-1, false, Kind::Int64).clamp_max(v - 1)
}

/// The error for non-finite logits, from the sampler's [B, action_dim] flags: the first token
/// position at fault and its batch rows.
fn non_finite_logits(finite: &Tensor, opts: &SampleOptions) -> anyhow::Error {
    let (b, a) = finite.size2().unwrap_or((0, 0));
    let ok: Vec<i64> =
        Vec::try_from(finite.to_kind(Kind::Int64).flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default();
    let bad = |row: i64, step: i64| ok.get((row * a + step) as usize) == Some(&0);
    let step = (0..a).find(|&s| (0..b).any(|r| bad(r, s))).unwrap_or(0);
    let rows: Vec<i64> = (0..b).filter(|&r| bad(r, step)).collect();
    let at =
        if step == 0 { "the prefill's last position".to_string() } else { format!("decode step {step}") };
    anyhow::anyhow!(
        "sampling: the logits of action token {} of {a} ({at}) are not finite (NaN or inf) in batch \
         row(s) {rows:?}: the model's weights or its inputs (pixel values, patch embeddings) hold \
         NaN/inf, or temperature {:?} overflows them",
        step + 1,
        opts.temperature
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drawn(weights: &[f32], u: &[f32]) -> Vec<i64> {
        let w = Tensor::from_slice(weights).view([1, -1]).expand([u.len() as i64, -1], false);
        Vec::try_from(inverse_cdf(&w, &Tensor::from_slice(u))).unwrap()
    }

    #[test]
    fn inverse_cdf_draws_where_the_cumulative_weight_reaches_u() {
        // Cumulative weights 0, 1, 1, 4 of 4: u x 4 in (0, 1] -> 1, (1, 4] -> 3; the weightless
        // indices 0 and 2 are never drawn, u = 1 draws the last weighted index.
        let w = [0.0, 1.0, 0.0, 3.0];
        assert_eq!(drawn(&w, &[1e-9, 0.25, 0.2501, 0.9, 1.0]), [1, 1, 3, 3, 3]);
        // Rounding past the last cumulative weight stays in the row.
        assert_eq!(drawn(&[0.5, 0.5], &[1.0 + 1e-6]), [1]);
    }

    #[test]
    fn choose_at_uniforms_follows_the_temperature_distribution() {
        let logits = Tensor::from_slice(&[0.0f32, 1.0, -1.0, 2.0, 0.5]).view([1, 5]);
        let n = 40_000i64;
        let batch = logits.expand([n, 5], false).contiguous();
        for temperature in [1.0, 1.6] {
            let probs: Vec<f32> =
                Vec::try_from((&logits / temperature).softmax(-1, Kind::Float).view([-1])).unwrap();
            // Evenly spaced uniforms in (0, 1]: the draws' frequencies are the CDF's steps.
            let u = Tensor::arange_start(1, n + 1, (Kind::Float, Device::Cpu)) / n as f64;
            let (idx, lp, _, finite) = choose(&batch, temperature, Some(&u));
            assert_eq!(finite.all().int64_value(&[]), 1);
            let counts: Vec<i64> = Vec::try_from(idx.bincount::<Tensor>(None, 5)).unwrap();
            for (k, (&c, &p)) in counts.iter().zip(&probs).enumerate() {
                let f = c as f64 / n as f64;
                assert!((f - p as f64).abs() < 1e-3, "T={temperature} token {k}: {f} drawn, p = {p}");
            }
            // The log-probability is the drawn token's.
            let first = idx.int64_value(&[0]) as usize;
            assert!((lp.double_value(&[0]) - (probs[first] as f64).ln()).abs() < 1e-5);
        }
        // Greedy reads no uniforms.
        let (idx, ..) = choose(&logits, 0.0, Some(&Tensor::from_slice(&[0.01f32])));
        assert_eq!(idx.int64_value(&[0]), 3);
    }
}
