"""Baseline for `vla-rl bench decode`: the same OpenVLA checkpoint folder (as written by
`vla-rl init-model`) run with the stock Python stack a user would otherwise pick: timm
VisionTransformers for the two towers, the projector as torch modules, and transformers'
LlamaForCausalLM `generate` (greedy, use_cache=True, 7 new tokens over the full vocabulary).

Timed: vision towers + projector + multimodal embedding assembly + generate, per batch.
Inputs come from `--inputs FILE.safetensors ...` (pixel_values [B,C,S,S] f32, input_ids [B,T],
attention_mask [B,T], left padded; written by the Rust bench so both sides see identical data)
or, standalone, random inputs for `--batches`. `--device cuda --dtype bf16` runs the model on the
GPU in bf16 (the bench passes its own `--device`/`--dtype`). Prints one JSON object on stdout.

    .venv/bin/python benches/baseline/decode_hf.py CHECKPOINT_DIR --batches 1,16 --threads 2
"""

import argparse
import json
import os
import statistics
import sys
import time
from functools import partial

import timm
import torch
import torch.nn as nn
import transformers
from safetensors.torch import load_file
from timm.models.vision_transformer import VisionTransformer
from transformers import GenerationConfig, LlamaConfig, LlamaForCausalLM

# Dimensions of the timm ids the released config names only by id (as crates/openvla/src/config.rs).
KNOWN_TOWERS = {
    "vit_large_patch14_reg4_dinov2": dict(width=1024, depth=24, heads=16, mlp_dim=4096, patch_size=14,
                                          num_registers=4, class_token=True, layer_scale=True,
                                          attn_pool=False),
    "vit_so400m_patch14_siglip_224": dict(width=1152, depth=27, heads=16, mlp_dim=4304, patch_size=14,
                                          num_registers=0, class_token=False, layer_scale=False,
                                          attn_pool=True),
}


def tower_dims(cfg, i, key, alias):
    vc = cfg.get("vision_config") or {}
    d = vc.get(key) or vc.get(alias)
    if d is None:
        tid = cfg["timm_model_ids"][i].split(".")[0]
        if tid not in KNOWN_TOWERS:
            sys.exit(f"config.json: unknown timm id {tid!r} and no vision_config.{key}")
        d = KNOWN_TOWERS[tid]
    return d


def make_vit(d, img):
    cls = bool(d.get("class_token", False))
    pool = "map" if d.get("attn_pool", False) else ("token" if cls else "avg")
    return VisionTransformer(
        img_size=img, patch_size=d["patch_size"], embed_dim=d["width"], depth=d["depth"],
        num_heads=d["heads"],
        # timm takes int(width * ratio): the +0.5 makes that exactly mlp_dim (4304/1152 is not exact).
        mlp_ratio=(d["mlp_dim"] + 0.5) / d["width"], qkv_bias=True,
        init_values=0.1 if d.get("layer_scale", False) else None, class_token=cls,
        reg_tokens=d.get("num_registers", 0), no_embed_class=True, global_pool=pool, fc_norm=False,
        num_classes=0, act_layer=nn.GELU, norm_layer=partial(nn.LayerNorm, eps=1e-6), weight_init="skip",
    ).eval()


class Projector(nn.Module):
    def __init__(self, vis_dim, llm_dim):
        super().__init__()
        self.fc1 = nn.Linear(vis_dim, 4 * vis_dim)
        self.fc2 = nn.Linear(4 * vis_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x):
        return self.fc3(nn.functional.gelu(self.fc2(nn.functional.gelu(self.fc1(x)))))


class VisionBackbone(nn.Module):
    def __init__(self, featurizer, fused):
        super().__init__()
        self.featurizer = featurizer
        if fused is not None:
            self.fused_featurizer = fused


class OpenVLA(nn.Module):
    """Module paths equal to the checkpoint's tensor names (timm's LayerScale `gamma` aside)."""

    def __init__(self, cfg):
        super().__init__()
        img = cfg["image_sizes"][0]
        fused = cfg.get("use_fused_vision_backbone", True)
        dino = make_vit(tower_dims(cfg, 0, "featurizer", "dino"), img)
        sig = make_vit(tower_dims(cfg, 1, "fused_featurizer", "siglip"), img) if fused else None
        self.vision_backbone = VisionBackbone(dino, sig)
        t = cfg["text_config"]
        heads = t.get("num_attention_heads", 32)
        lcfg = LlamaConfig(
            vocab_size=t.get("vocab_size", 32000), hidden_size=t.get("hidden_size", 4096),
            intermediate_size=t.get("intermediate_size", 11008),
            num_hidden_layers=t.get("num_hidden_layers", 32),
            num_attention_heads=heads, num_key_value_heads=t.get("num_key_value_heads") or heads,
            rms_norm_eps=t.get("rms_norm_eps", 1e-6), rope_theta=t.get("rope_theta", 10000.0),
            max_position_embeddings=t.get("max_position_embeddings", 2048),
            tie_word_embeddings=t.get("tie_word_embeddings", False),
            attention_bias=t.get("attention_bias", False),
            bos_token_id=t.get("bos_token_id", 1), eos_token_id=t.get("eos_token_id", 2),
            pad_token_id=t.get("pad_token_id", cfg.get("pad_token_id", 32000)),
        )
        self.language_model = LlamaForCausalLM(lcfg).eval()
        vis_dim = dino.embed_dim + (sig.embed_dim if sig is not None else 0)
        self.projector = Projector(vis_dim, lcfg.hidden_size)
        self.towers = [dino] + ([sig] if sig is not None else [])
        # No EOS: exactly 7 tokens, and no EOS suppression either (that would change the argmax).
        self.gen = GenerationConfig(max_new_tokens=7, do_sample=False, use_cache=True, eos_token_id=None,
                                    pad_token_id=lcfg.pad_token_id, bos_token_id=lcfg.bos_token_id)


DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16}


def load(ckpt, device="cpu", dtype=torch.float32):
    with open(os.path.join(ckpt, "config.json")) as f:
        cfg = json.load(f)
    # Built on the device (a 7B model's random init is slow on a CPU) in the model's dtype, as
    # transformers' from_pretrained(torch_dtype=...) does: buffers made explicitly in f32 (RoPE's
    # inverse frequencies) stay f32, and a bf16 7B model never exists in f32.
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = OpenVLA(cfg)
    finally:
        torch.set_default_dtype(previous)
    index = os.path.join(ckpt, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
    else:
        files = ["model.safetensors"]
    sd = {}
    for fn in files:
        for k, v in load_file(os.path.join(ckpt, fn), device=str(device)).items():
            if k.startswith("vision_backbone.featurizer."):
                k = k.replace(".scale_factor", ".gamma")
            sd[k] = v.to(dtype)
    model.load_state_dict(sd, strict=True)
    return model.eval(), cfg


def features(vit, x):
    # timm's own modules; second-to-last block's output (as OpenVLA), prefix tokens dropped.
    x = vit.patch_embed(x)
    x = vit._pos_embed(x)
    x = vit.norm_pre(x)
    for blk in vit.blocks[: max(len(vit.blocks) - 1, 1)]:
        x = blk(x)
    return x[:, vit.num_prefix_tokens:]


def patch_embeddings(model, pv):
    """Projected patch embeddings [B, P, hidden] of pixel values [B, 6, S, S] (both towers)."""
    feats = [features(v, pv[:, 3 * i: 3 * i + 3]) for i, v in enumerate(model.towers)]
    return model.projector(torch.cat(feats, dim=2))


def multimodal_inputs(model, patches, ids, mask):
    """LLM input embeddings and attention mask with the patches inserted after each row's BOS:
    [pads, BOS, patches, rest] (left padding stays on the left)."""
    emb = model.language_model.get_input_embeddings()(ids)
    first = mask.long().argmax(1).tolist()
    ones = torch.ones(patches.shape[1], dtype=mask.dtype, device=mask.device)
    embeds = torch.stack([torch.cat([emb[i, : f + 1], patches[i], emb[i, f + 1:]])
                          for i, f in enumerate(first)])
    am = torch.stack([torch.cat([mask[i, : f + 1], ones, mask[i, f + 1:]]) for i, f in enumerate(first)])
    return embeds, am


@torch.inference_mode()
def predict(model, pv, ids, mask):
    """Greedy action tokens [B, 7]."""
    embeds, am = multimodal_inputs(model, patch_embeddings(model, pv), ids, mask)
    # With only inputs_embeds, generate returns just the new tokens.
    return model.language_model.generate(inputs_embeds=embeds, attention_mask=am.long(),
                                         generation_config=model.gen)


def random_inputs(cfg, b, seed):
    g = torch.Generator().manual_seed(seed)
    s = cfg["image_sizes"][0]
    c = 6 if cfg.get("use_fused_vision_backbone", True) else 3
    ids = torch.randint(3, 31744, (b, 20), generator=g)
    ids[:, 0] = 1
    return {"pixel_values": torch.randn(b, c, s, s, generator=g), "input_ids": ids,
            "attention_mask": torch.ones(b, 20, dtype=torch.bool)}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--inputs", nargs="*", default=[], help="safetensors input files (from the Rust bench)")
    p.add_argument("--batches", default="1,16,64", help="standalone: random inputs of these batch sizes")
    p.add_argument("--reps", type=int, default=3, help="timed runs per batch (after one warm-up)")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch default)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--dtype", default="f32", choices=sorted(DTYPES), help="the model's dtype")
    a = p.parse_args()
    device, dtype = torch.device(a.device), DTYPES[a.dtype]

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model, cfg = load(a.checkpoint, device, dtype)
    if a.inputs:
        cases = [(fn, load_file(fn)) for fn in a.inputs]
    else:
        cases = [(f"random-b{b}", random_inputs(cfg, int(b), i)) for i, b in enumerate(a.batches.split(","))]
    results = []
    for name, x in cases:
        pv = x["pixel_values"].to(device, dtype)
        ids, mask = x["input_ids"].to(device).long(), x["attention_mask"].to(device).bool()
        toks = predict(model, pv, ids, mask)
        assert toks.shape == (ids.shape[0], 7), f"generate returned {tuple(toks.shape)}"
        secs = []
        for _ in range(a.reps):
            t = time.perf_counter()
            predict(model, pv, ids, mask)
            sync()
            secs.append(time.perf_counter() - t)
        results.append({"inputs": name, "batch": ids.shape[0], "prompt_len": ids.shape[1], "seconds": secs,
                        "median_s": statistics.median(secs), "tokens": toks.tolist()})
    print(json.dumps({"torch": torch.__version__, "transformers": transformers.__version__,
                      "timm": timm.__version__, "threads": torch.get_num_threads(), "device": str(device),
                      "dtype": a.dtype, "results": results}))


if __name__ == "__main__":
    main()
