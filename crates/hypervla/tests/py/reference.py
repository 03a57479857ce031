"""PyTorch reference for HyperVLA's hypernetwork and generated base policy, built from
torch.nn.TransformerEncoderLayer (pre-LN, GELU) with the checkpoint's weights.

    python reference.py DIR    # reads DIR/model.safetensors, DIR/config.json, DIR/inputs.safetensors
                               # writes DIR/ref.safetensors: context, head, hidden
"""

import json
import math
import sys

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

EPS = 1e-6


def encoder_layer(width, heads, mlp, get):
    """A torch pre-LN encoder layer holding `get(name)`'s tensors (timm-style names)."""
    layer = torch.nn.TransformerEncoderLayer(
        width, heads, mlp, dropout=0.0, activation="gelu", batch_first=True, norm_first=True, layer_norm_eps=EPS
    )
    with torch.no_grad():
        layer.self_attn.in_proj_weight.copy_(get("attn.qkv.weight"))
        layer.self_attn.in_proj_bias.copy_(get("attn.qkv.bias"))
        layer.self_attn.out_proj.weight.copy_(get("attn.proj.weight"))
        layer.self_attn.out_proj.bias.copy_(get("attn.proj.bias"))
        layer.linear1.weight.copy_(get("mlp.fc1.weight"))
        layer.linear1.bias.copy_(get("mlp.fc1.bias"))
        layer.linear2.weight.copy_(get("mlp.fc2.weight"))
        layer.linear2.bias.copy_(get("mlp.fc2.bias"))
        for n in ("norm1", "norm2"):
            getattr(layer, n).weight.copy_(get(f"{n}.weight"))
            getattr(layer, n).bias.copy_(get(f"{n}.bias"))
    return layer.train()  # training mode with dropout 0: the plain (non fast-path) maths


def main():
    d = sys.argv[1]
    w = load_file(f"{d}/model.safetensors")
    x = load_file(f"{d}/inputs.safetensors")
    c = json.load(open(f"{d}/config.json"))
    ctx, base = c["context"], c["base"]
    hn = lambda n: w[f"hypernet.{n}"]

    # Context encoder over [context token, image token, text tokens].
    ids, mask, image = x["text_ids"], x["text_mask"].bool(), x["image_token"]
    b, t = ids.shape
    text = F.linear(hn("text_embed.weight")[ids], hn("text_proj.weight"), hn("text_proj.bias"))
    img = F.linear(image, hn("image_proj.weight"), hn("image_proj.bias"))[:, None]
    tok = hn("context_token").expand(b, 1, -1)
    h = torch.cat([tok, img, text], 1) + hn("pos_embed")[:, : t + 2]
    pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool), ~mask], 1)
    for i in range(ctx["depth"]):
        layer = encoder_layer(ctx["width"], ctx["heads"], ctx["mlp_dim"], lambda n: hn(f"blocks.{i}.{n}"))
        h = layer(h, src_key_padding_mask=pad)
    h = F.layer_norm(h[:, 0], (ctx["width"],), hn("norm.weight"), hn("norm.bias"), EPS)
    e = F.layer_norm(h, (ctx["width"],), eps=EPS) / math.sqrt(ctx["width"]) if c["context_norm"] else h

    # Generated tensors, then each sample's base policy on its own.
    names = sorted({k[len("hypernet.heads."):-len(".weight")] for k in w if k.startswith("hypernet.heads.") and k.endswith(".weight")})
    gen = [{n: F.linear(e[s], hn(f"heads.{n}.weight"), hn(f"heads.{n}.bias")) for n in names} for s in range(b)]
    patches = x["patches"]
    p = patches.shape[1]
    dw = base["width"]
    heads_out, hiddens = [], []
    for s in range(b):
        g = gen[s]
        shape = lambda n, *dims: g[n].view(*dims)
        proj = F.linear(patches[s], shape("proj.weight", dw, -1), g["proj.bias"])
        pos = shape("pos_embed", p + 1, dw)
        z = torch.cat([proj + pos[:p], pos[p:]], 0)[None]
        blocked = torch.zeros(p + 1, p + 1, dtype=torch.bool)
        blocked[:p, p] = True  # patches do not attend to the action token
        for i in range(base["depth"]):
            def get(n, i=i):
                v = g[f"layers.{i}.{n}"]
                if n == "attn.qkv.weight":
                    return v.view(3 * dw, dw)
                if n == "attn.proj.weight":
                    return v.view(dw, dw)
                if n == "mlp.fc1.weight":
                    return v.view(base["mlp_dim"], dw)
                if n == "mlp.fc2.weight":
                    return v.view(dw, base["mlp_dim"])
                return v
            z = encoder_layer(dw, base["heads"], base["mlp_dim"], get)(z, src_mask=blocked)
        hidden = F.layer_norm(z[0, p], (dw,), g["norm.weight"], g["norm.bias"], EPS)
        hiddens.append(hidden)
        heads_out.append(F.linear(hidden, shape("action_head.weight", -1, dw), g["action_head.bias"]))
    save_file(
        {"context": e.contiguous(), "head": torch.stack(heads_out).contiguous(), "hidden": torch.stack(hiddens).contiguous()},
        f"{d}/ref.safetensors",
    )


if __name__ == "__main__":
    with torch.no_grad():
        main()
