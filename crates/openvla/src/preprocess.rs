//! Inputs: images -> `pixel_values` [B,6,H,W] and instructions -> left-padded prompt ids.
use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{anyhow, ensure, Context, Result};
use serde_json::{json, Value};
use tch::{Device, Kind, Tensor};

/// bf16-rounded ImageNet statistics, as OpenVLA's DINO transform actually applies them.
pub const DINO_MEAN: [f64; 3] = [0.484375, 0.455078125, 0.40625];
pub const DINO_STD: [f64; 3] = [0.228515625, 0.2236328125, 0.224609375];
pub const SIGLIP_MEAN: [f64; 3] = [0.5, 0.5, 0.5];
pub const SIGLIP_STD: [f64; 3] = [0.5, 0.5, 0.5];

/// Llama's "▁" (SentencePiece space) id; appended to the prompt if it does not end with it.
pub const SPIECE_SPACE_ID: i64 = 29871;

/// RGB images [B,H,W,3] (uint8 or float in 0..255) -> f32 pixel values [B,6,S,S] (DINO
/// channels 0-2, SigLIP 3-5), or [B,3,S,S] with `fused = false` (DINO normalisation).
///
/// Non-square or other-size inputs are squashed to S x S with antialiased bicubic
/// interpolation (the reference uses PIL `resize(BICUBIC)`). For uint8 input this is libtorch's
/// uint8 antialias kernel on CPU, within one grey level of PIL (checked in the tests); float or GPU input is
/// resized in float and rounded, which can differ more near clipped edges. Native-size inputs
/// are exact.
pub fn preprocess_images(images: &Tensor, image_size: i64, fused: bool) -> Result<Tensor> {
    let size = images.size();
    ensure!(size.len() == 4 && size[3] == 3, "images must be [B,H,W,3] RGB, got {size:?}");
    let dev = images.device();
    let towers = if fused { 2 } else { 1 };
    let chw = images.permute([0, 3, 1, 2]);
    let x = if size[1] == image_size && size[2] == image_size {
        // Channels-first in uint8: the towers' copies below then move a quarter of the bytes.
        chw.contiguous()
    } else if images.kind() == Kind::Uint8 && dev == Device::Cpu {
        // (The uint8 antialias kernel exists on CPU only.)
        chw.contiguous()
            .internal_upsample_bicubic2d_aa([image_size, image_size], false, None, None)
            .to_kind(Kind::Float)
    } else {
        chw.to_kind(Kind::Float)
            .internal_upsample_bicubic2d_aa([image_size, image_size], false, None, None)
            .round()
            .clamp(0.0, 255.0)
    };
    let x = if towers == 2 { x.repeat([1, 2, 1, 1]) } else { x };
    let mut x = x.to_kind(Kind::Float);
    // (x / 255 - mean) / std as x * 1/(255 std) - mean/std, in place on the fresh float copy:
    // within 1e-6 of the two-step form, ~5x faster (out-of-place and addcmul broadcasts of
    // [1, C, 1, 1] are slow paths on CPU).
    let stats: &[([f64; 3], [f64; 3])] =
        if fused { &[(DINO_MEAN, DINO_STD), (SIGLIP_MEAN, SIGLIP_STD)] } else { &[(DINO_MEAN, DINO_STD)] };
    let scale: Vec<f32> = stats.iter().flat_map(|(_, std)| std.map(|s| (1.0 / (255.0 * s)) as f32)).collect();
    let shift: Vec<f32> =
        stats.iter().flat_map(|(mean, std)| [0, 1, 2].map(|c| (-mean[c] / std[c]) as f32)).collect();
    let channels = 3 * towers;
    let scale = Tensor::from_slice(&scale).to_device(dev).view([1, channels, 1, 1]);
    let shift = Tensor::from_slice(&shift).to_device(dev).view([1, channels, 1, 1]);
    let _ = x.g_mul_(&scale);
    let _ = x.g_add_(&shift);
    Ok(x)
}

/// The OpenVLA prompt for an instruction.
pub fn prompt_text(instruction: &str) -> String {
    format!("In: What action should the robot take to {}?\nOut:", instruction.to_lowercase())
}

/// Prompt ids by instruction, tokenized once: an RL batch repeats a few instructions at every
/// step.
#[derive(Debug, Default)]
pub struct PromptCache {
    ids: std::collections::HashMap<String, Vec<i64>>,
}

impl PromptCache {
    /// The left-padded prompt batch of `instructions`.
    pub fn batch<S: AsRef<str>>(
        &mut self,
        tokenizer: &PromptTokenizer,
        instructions: &[S],
        device: Device,
    ) -> Result<PromptBatch> {
        let mut ids = Vec::with_capacity(instructions.len());
        for instruction in instructions {
            let instruction = instruction.as_ref();
            if !self.ids.contains_key(instruction) {
                self.ids.insert(instruction.to_string(), tokenizer.encode(instruction)?);
            }
            ids.push(self.ids[instruction].clone());
        }
        Ok(PromptBatch::from_ids(&ids, tokenizer.pad_id, device))
    }
}

/// Left-padded prompt ids [B,T] (Int64) and mask [B,T] (Bool, true = real).
#[derive(Debug)]
pub struct PromptBatch {
    pub input_ids: Tensor,
    pub attention_mask: Tensor,
}

impl PromptBatch {
    /// Left-pads unpadded id lists with `pad_id`.
    pub fn from_ids(ids: &[Vec<i64>], pad_id: i64, device: Device) -> PromptBatch {
        let t = ids.iter().map(Vec::len).max().unwrap_or(0);
        let mut flat = Vec::with_capacity(ids.len() * t);
        let mut mask = Vec::with_capacity(ids.len() * t);
        for row in ids {
            let pad = t - row.len();
            flat.extend(std::iter::repeat_n(pad_id, pad).chain(row.iter().copied()));
            mask.extend(std::iter::repeat_n(false, pad).chain(std::iter::repeat_n(true, row.len())));
        }
        let b = ids.len() as i64;
        PromptBatch {
            input_ids: Tensor::from_slice(&flat).view([b, t as i64]).to_device(device),
            attention_mask: Tensor::from_slice(&mask).view([b, t as i64]).to_device(device),
        }
    }
}

/// `tokenizer.json` wrapper producing OpenVLA prompt ids.
pub struct PromptTokenizer {
    pub tokenizer: tokenizers::Tokenizer,
    pub bos_id: i64,
    pub pad_id: i64,
}

impl PromptTokenizer {
    pub fn from_file(path: impl AsRef<Path>) -> Result<PromptTokenizer> {
        let path = path.as_ref();
        let s = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_json_str(&s).with_context(|| format!("loading tokenizer {}", path.display()))
    }

    pub fn from_json_str(json: &str) -> Result<PromptTokenizer> {
        let tokenizer: tokenizers::Tokenizer =
            json.parse().map_err(|e| anyhow!("invalid tokenizer.json: {e}"))?;
        let id = |t: &str| tokenizer.token_to_id(t).map(i64::from);
        let bos_id = id("<s>").unwrap_or(1);
        let pad_id = id("<PAD>").unwrap_or(32000);
        Ok(PromptTokenizer { tokenizer, bos_id, pad_id })
    }

    /// Ids of `prompt_text(instruction)`: BOS first, no EOS, 29871 appended unless last.
    pub fn encode(&self, instruction: &str) -> Result<Vec<i64>> {
        let text = prompt_text(instruction);
        let enc =
            self.tokenizer.encode(text.as_str(), true).map_err(|e| anyhow!("tokenizing {text:?}: {e}"))?;
        let mut ids: Vec<i64> = enc.get_ids().iter().map(|&i| i as i64).collect();
        if ids.first() != Some(&self.bos_id) {
            ids.insert(0, self.bos_id);
        }
        if ids.last() != Some(&SPIECE_SPACE_ID) {
            ids.push(SPIECE_SPACE_ID);
        }
        Ok(ids)
    }

    pub fn encode_batch<S: AsRef<str>>(&self, instructions: &[S], device: Device) -> Result<PromptBatch> {
        let ids = instructions.iter().map(|s| self.encode(s.as_ref())).collect::<Result<Vec<_>>>()?;
        Ok(PromptBatch::from_ids(&ids, self.pad_id, device))
    }
}

/// Words the local tokenizer knows as whole pieces: the prompt template and LIBERO-style
/// instruction vocabulary. Anything else falls back to characters / bytes.
const WORDS: &str = "in what action should the robot take to out pick up place put it on into onto of and \
    a an at from left right front back top bottom middle center near next between black white red yellow \
    green blue brown bowl plate mug cup basket box tray stove burner cabinet drawer door microwave \
    shelf caddy rack wine bottle ketchup cream cheese butter milk orange juice tomato sauce alphabet soup \
    salad dressing bbq chocolate pudding book frying pan moka pot pots turn open close push pull lift \
    move slide stack both them its first second third sink faucet table counter ramekin cookie wooden \
    flat porcelain towel grasp reach";

/// A Llama-2-style `tokenizer.json` built locally (no hub access): SentencePiece-BPE layout with
/// byte fallback, `<unk>`=0, `<s>`=1, `</s>`=2, `<0x00>`..`<0xFF>`=3..258, "▁"=29871, `<PAD>`=32000
/// as an added token; normalizer prepends "▁" and maps spaces to "▁" (the legacy Llama
/// tokenizer.json). Pieces are single ASCII characters plus the prefixes of `WORDS` (with and
/// without "▁"), each reached by a left-to-right chain of merges; the other ids up to 32000 are
/// unreachable `<extra_N>` placeholders, so action tokens 31744..31999 exist but are never produced
/// from text. Deterministic: the same file every call.
pub fn build_tokenizer_json() -> String {
    let space = "\u{2581}";
    let mut vocab: BTreeMap<String, i64> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    let mut merges: Vec<(String, String)> = Vec::new();
    let push = |tok: String, order: &mut Vec<String>| {
        if !order.contains(&tok) {
            order.push(tok);
        }
    };
    for c in (0x21u8..0x7f).map(|b| (b as char).to_string()) {
        push(c, &mut order);
    }
    let mut words: Vec<String> = Vec::new();
    for w in WORDS.split_whitespace() {
        let mut cap = w.to_string();
        cap[..1].make_ascii_uppercase();
        for v in [format!("{space}{w}"), w.to_string(), format!("{space}{cap}"), cap] {
            if !words.contains(&v) {
                words.push(v);
            }
        }
    }
    let mut seen_merge = std::collections::HashSet::new();
    for w in &words {
        let chars: Vec<String> = w.chars().map(|c| c.to_string()).collect();
        let mut acc = chars[0].clone();
        for c in &chars[1..] {
            let next = format!("{acc}{c}");
            if seen_merge.insert((acc.clone(), c.clone())) {
                merges.push((acc.clone(), c.clone()));
            }
            push(next.clone(), &mut order);
            acc = next;
        }
    }
    vocab.insert("<unk>".into(), 0);
    vocab.insert("<s>".into(), 1);
    vocab.insert("</s>".into(), 2);
    for b in 0..256 {
        vocab.insert(format!("<0x{b:02X}>"), 3 + b);
    }
    vocab.insert(space.to_string(), SPIECE_SPACE_ID);
    let mut next = 259;
    for tok in order {
        if next == SPIECE_SPACE_ID {
            next += 1;
        }
        vocab.insert(tok, next);
        next += 1;
    }
    while next < 32000 {
        if next != SPIECE_SPACE_ID {
            vocab.insert(format!("<extra_{next}>"), next);
        }
        next += 1;
    }
    let added = |id: i64, content: &str| {
        json!({"id": id, "content": content, "single_word": false, "lstrip": false, "rstrip": false,
               "normalized": false, "special": true})
    };
    let vocab_json: serde_json::Map<String, Value> = vocab.into_iter().map(|(k, v)| (k, json!(v))).collect();
    let merges_json: Vec<Value> = merges.into_iter().map(|(a, b)| json!([a, b])).collect();
    let tok = json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [added(0, "<unk>"), added(1, "<s>"), added(2, "</s>"), added(32000, "<PAD>")],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "Prepend", "prepend": space},
            {"type": "Replace", "pattern": {"String": " "}, "content": space}]},
        "pre_tokenizer": null,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "<s>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                     {"SpecialToken": {"id": "<s>", "type_id": 1}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {"<s>": {"id": "<s>", "ids": [1], "tokens": ["<s>"]}}
        },
        "decoder": {"type": "Sequence", "decoders": [
            {"type": "Replace", "pattern": {"String": space}, "content": " "},
            {"type": "ByteFallback"}, {"type": "Fuse"},
            {"type": "Strip", "content": " ", "start": 1, "stop": 0}]},
        "model": {"type": "BPE", "dropout": null, "unk_token": "<unk>", "continuing_subword_prefix": null,
                  "end_of_word_suffix": null, "fuse_unk": true, "byte_fallback": true, "ignore_merges": false,
                  "vocab": vocab_json, "merges": merges_json}
    });
    serde_json::to_string(&tok).expect("tokenizer json")
}
