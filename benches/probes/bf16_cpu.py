"""Is bf16 worth it on this CPU? f32 vs bf16 in PyTorch, one intra-op thread: plain matmuls of
growing size, then a `tiny`-shaped Llama prefill and ViT tower at batch 16 (random weights; the
shapes of vla-rl's built-in `tiny` config). docs/BENCHMARKS.md, "Profiling notes", cites it.

    .venv/bin/python benches/probes/bf16_cpu.py
"""
import time

import torch
import timm
from transformers import LlamaConfig, LlamaModel


def bench(f, reps=20):
    for _ in range(3):
        f()
    t = time.perf_counter()
    for _ in range(reps):
        f()
    return (time.perf_counter() - t) / reps


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    print("matmul M x K x N: f32 / bf16 GFLOP/s, speed-up")
    for m, k, n in [(512, 64, 64), (1536, 128, 344), (2048, 512, 512)]:
        rates = []
        for dt in (torch.float32, torch.bfloat16):
            a, b = torch.randn(m, k, dtype=dt), torch.randn(k, n, dtype=dt)
            rates.append(2 * m * k * n / bench(lambda: a @ b, 50) / 1e9)
        print(f"  {m}x{k}x{n}: {rates[0]:.0f} / {rates[1]:.0f}, {rates[1] / rates[0]:.2f}x")
    cfg = LlamaConfig(hidden_size=128, intermediate_size=344, num_hidden_layers=2, num_attention_heads=4,
                      num_key_value_heads=2, vocab_size=32064)
    llm = LlamaModel(cfg).eval()
    vit = timm.models.vision_transformer.VisionTransformer(
        img_size=64, patch_size=8, embed_dim=64, depth=2, num_heads=4, mlp_ratio=4, num_classes=0,
        reg_tokens=4, class_token=True).eval()
    x, img = torch.randn(16, 95, 128), torch.randn(16, 3, 64, 64)
    print("tiny-shaped modules, batch 16: f32 / bf16 ms, speed-up")
    with torch.no_grad():
        for name, mod, inp, call in [("Llama prefill (95 tokens)", llm, x, lambda m, i: m(inputs_embeds=i)),
                                     ("ViT tower (64 patches)", vit, img, lambda m, i: m.forward_features(i))]:
            ms = []
            for dt in (torch.float32, torch.bfloat16):
                m, i = mod.to(dt), inp.to(dt)
                ms.append(1e3 * bench(lambda: call(m, i)))
            print(f"  {name}: {ms[0]:.2f} / {ms[1]:.2f}, {ms[0] / ms[1]:.2f}x")


if __name__ == "__main__":
    main()
