"""Where the vision towers' time goes: torch.profiler over both towers + the projector of an
OpenVLA checkpoint folder (loaded as benches/baseline/decode_hf.py does), batch 16, one
intra-op thread, in bf16 or f32. docs/BENCHMARKS.md, "Profiling notes", cites it.

    target/release/vla-rl init-model --config tiny --out /tmp/tiny
    .venv/bin/python benches/probes/profile_towers.py /tmp/tiny [--dtype bf16|f32] [--batch 16]
"""
import argparse
import os
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "baseline"))
from decode_hf import load, patch_embeddings  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint")
    ap.add_argument("--dtype", choices=["bf16", "f32"], default="bf16")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--reps", type=int, default=20)
    a = ap.parse_args()
    torch.set_num_threads(1)
    dtype = torch.bfloat16 if a.dtype == "bf16" else torch.float32
    model, cfg = load(a.checkpoint)
    model = model.to(dtype)
    size = cfg["image_sizes"][0]
    pv = torch.randn(a.batch, 6, size, size, dtype=dtype)
    with torch.inference_mode():
        for _ in range(5):
            patch_embeddings(model, pv)
        t0 = time.perf_counter()
        for _ in range(a.reps):
            patch_embeddings(model, pv)
        ms = 1e3 * (time.perf_counter() - t0) / a.reps
        print(f"towers + projector, batch {a.batch}, {a.dtype}: {ms:.2f} ms per call "
              f"({1e3 * ms / a.batch:.0f} us per image)")
        with profile(activities=[ProfilerActivity.CPU]) as p:
            for _ in range(a.reps):
                patch_embeddings(model, pv)
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


if __name__ == "__main__":
    main()
