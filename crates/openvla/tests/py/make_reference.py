"""Reference OpenVLA at small random dimensions, from timm / transformers building blocks.

Writes an HF-layout checkpoint folder (OpenVLA tensor names; the key mapping lives only here)
and `ref.safetensors` with inputs and reference outputs:
  vision: DINOv2-reg4 and SigLIP timm ViTs, features of the second-to-last block;
  llm:    LlamaForCausalLM logits on plain token ids;
  full:   vision -> projector -> Llama composition with the [BOS, patches, rest] layout,
          its logits and 7 greedy tokens (full vocab and action-restricted), decoded actions.
Usage: make_reference.py OUT_DIR --kv-heads N [--seed S]
"""
import argparse
import json
import os
from functools import partial

import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import save_file
from timm.models.vision_transformer import VisionTransformer
from transformers import LlamaConfig, LlamaForCausalLM

p = argparse.ArgumentParser()
p.add_argument("out")
p.add_argument("--kv-heads", type=int, default=4)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--lora", help="also write a PEFT LoRA adapter (r=4, alpha=8) here and its logits")
args = p.parse_args()
torch.manual_seed(args.seed)
os.makedirs(args.out, exist_ok=True)

IMG, PATCH = 56, 14
DINO = dict(width=64, depth=3, heads=4, mlp_dim=256, patch_size=PATCH, num_registers=4,
            class_token=True, layer_scale=True, attn_pool=False)
SIG = dict(width=96, depth=3, heads=4, mlp_dim=384, patch_size=PATCH, num_registers=0,
           class_token=False, layer_scale=False, attn_pool=True)
H, INTER, LAYERS, HEADS, VOCAB = 64, 172, 2, 4, 32064

ln = partial(nn.LayerNorm, eps=1e-6)
dino = VisionTransformer(img_size=IMG, patch_size=PATCH, embed_dim=DINO["width"], depth=DINO["depth"],
                         num_heads=DINO["heads"], mlp_ratio=DINO["mlp_dim"] / DINO["width"], qkv_bias=True,
                         init_values=0.1, class_token=True, reg_tokens=4, no_embed_class=True,
                         num_classes=0, act_layer=nn.GELU, norm_layer=ln).eval()
sig = VisionTransformer(img_size=IMG, patch_size=PATCH, embed_dim=SIG["width"], depth=SIG["depth"],
                        num_heads=SIG["heads"], mlp_ratio=SIG["mlp_dim"] / SIG["width"], qkv_bias=True,
                        class_token=False, global_pool="map", num_classes=0, act_layer=nn.GELU,
                        norm_layer=ln).eval()
vis_dim = DINO["width"] + SIG["width"]


class Projector(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(vis_dim, 4 * vis_dim)
        self.fc2 = nn.Linear(4 * vis_dim, H)
        self.fc3 = nn.Linear(H, H)

    def forward(self, x):
        return self.fc3(nn.functional.gelu(self.fc2(nn.functional.gelu(self.fc1(x)))))


proj = Projector().eval()
lcfg = LlamaConfig(vocab_size=VOCAB, hidden_size=H, intermediate_size=INTER, num_hidden_layers=LAYERS,
                   num_attention_heads=HEADS, num_key_value_heads=args.kv_heads, rms_norm_eps=1e-6,
                   rope_theta=10000.0, max_position_embeddings=2048, tie_word_embeddings=False,
                   attention_bias=False, bos_token_id=1, eos_token_id=2, pad_token_id=32000)
lcfg._attn_implementation = "eager"
llm = LlamaForCausalLM(lcfg).eval()

# Non-trivial values everywhere (biases, norms, LayerScale), so every tensor's loading matters.
with torch.no_grad():
    for m in (dino, sig, proj, llm):
        for prm in m.parameters():
            prm.add_(0.05 * torch.randn_like(prm))

sd = {}
for k, v in dino.state_dict().items():
    sd["vision_backbone.featurizer." + k.replace(".gamma", ".scale_factor")] = v
for k, v in sig.state_dict().items():
    sd["vision_backbone.fused_featurizer." + k] = v
for k, v in proj.state_dict().items():
    sd["projector." + k] = v
for k, v in llm.state_dict().items():
    sd["language_model." + k] = v
save_file({k: v.contiguous() for k, v in sd.items()}, os.path.join(args.out, "model.safetensors"),
          metadata={"format": "pt"})

config = {
    "model_type": "openvla", "vision_backbone_id": "dinosiglip-test", "llm_backbone_id": "llama2-test",
    "arch_specifier": "no-align+fused-gelu-mlp", "image_resize_strategy": "resize-naive",
    "image_sizes": [IMG, IMG], "timm_model_ids": ["test_dinov2_reg4", "test_siglip"],
    "use_fused_vision_backbone": True, "n_action_bins": 256, "pad_token_id": 32000, "pad_to_multiple_of": 64,
    "text_config": {"model_type": "llama", "hidden_size": H, "intermediate_size": INTER,
                    "num_hidden_layers": LAYERS, "num_attention_heads": HEADS,
                    "num_key_value_heads": args.kv_heads, "rms_norm_eps": 1e-6, "rope_theta": 10000.0,
                    "vocab_size": VOCAB, "max_position_embeddings": 2048, "pad_token_id": 32000},
    "vision_config": {"featurizer": DINO, "fused_featurizer": SIG},
    "norm_stats": {"bridge_orig": {"action": {
        "mask": [True] * 6 + [False],
        "q01": [-0.02872725307941437, -0.04170349963009357, -0.026093858778476715, -0.08092105075716972,
                -0.09288699507713317, -0.20718276381492615, 0.0],
        "q99": [0.028309678435325586, 0.040855254605412394, 0.040161586627364146, 0.08192047759890528,
                0.07792850524187081, 0.20382574498653397, 1.0]}}},
}
with open(os.path.join(args.out, "config.json"), "w") as f:
    json.dump(config, f, indent=2)


def features(vit, x):
    # timm's own modules; the feature is the second-to-last block's output, prefix dropped.
    x = vit.patch_embed(x)
    x = vit._pos_embed(x)
    x = vit.norm_pre(x)
    for blk in vit.blocks[:-1]:
        x = blk(x)
    return x[:, vit.num_prefix_tokens:]


B, T = 2, 9
with torch.no_grad():
    pv = torch.randn(B, 6, IMG, IMG)
    ids = torch.randint(3, 32000, (B, T))
    ids[:, 0] = 1
    fd = features(dino, pv[:, :3])
    fs = features(sig, pv[:, 3:])
    # Cross-check the manual loop against timm's forward_intermediates.
    alt = dino.forward_intermediates(pv[:, :3], indices=[DINO["depth"] - 2], norm=False,
                                     output_fmt="NLC", intermediates_only=True)[0]
    assert torch.allclose(alt, fd, atol=1e-6), "forward_intermediates disagrees"
    llm_logits = llm(input_ids=ids).logits

    patches = proj(torch.cat([fd, fs], dim=2))

    def full_logits(seq_ids):
        emb = llm.model.embed_tokens(seq_ids)
        mm = torch.cat([emb[:, :1], patches, emb[:, 1:]], dim=1)
        return llm(inputs_embeds=mm).logits

    logits = full_logits(ids)

    def greedy(restrict):
        seq = ids.clone()
        out = []
        for _ in range(7):
            last = full_logits(seq)[:, -1]
            if restrict:
                tok = last[:, 31744:32000].argmax(-1) + 31744
            else:
                tok = last.argmax(-1)
            out.append(tok)
            seq = torch.cat([seq, tok[:, None]], dim=1)
        return torch.stack(out, 1)

    greedy_full = greedy(False)
    greedy_act = greedy(True)

# Reference ActionTokenizer decode (numpy) of the restricted greedy tokens.
bins = np.linspace(-1, 1, 256)
centers = (bins[:-1] + bins[1:]) / 2.0
d = np.clip(32000 - greedy_act.numpy() - 1, 0, centers.shape[0] - 1)
actions = centers[d]

save_file({
    "pixel_values": pv, "input_ids": ids, "dino_features": fd.contiguous(), "siglip_features": fs.contiguous(),
    "llm_logits": llm_logits.contiguous(), "logits": logits.contiguous(), "greedy_full": greedy_full,
    "greedy_actions": greedy_act, "decoded_actions": torch.from_numpy(actions),
}, os.path.join(args.out, "ref.safetensors"))
if args.lora:
    from peft import LoraConfig, get_peft_model_state_dict, inject_adapter_in_model

    class Wrapped(nn.Module):
        # Same module paths as OpenVLA, so adapter keys are language_model.model.layers...
        def __init__(self, llm):
            super().__init__()
            self.language_model = llm

    lc = LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, init_lora_weights="gaussian",
                    target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"])
    w = inject_adapter_in_model(lc, Wrapped(llm))
    with torch.no_grad():
        for n, prm in w.named_parameters():
            if "lora_B" in n:
                prm.normal_(0.0, 0.05)
    sd = get_peft_model_state_dict(w)
    os.makedirs(args.lora, exist_ok=True)
    save_file({"base_model.model." + k: v.contiguous() for k, v in sd.items()},
              os.path.join(args.lora, "adapter_model.safetensors"), metadata={"format": "pt"})
    lc.save_pretrained(args.lora)
    w.eval()
    with torch.no_grad():
        lora_logits = full_logits(ids)
    save_file({"lora_logits": lora_logits.contiguous()}, os.path.join(args.lora, "ref.safetensors"))
print("ok", args.out)
