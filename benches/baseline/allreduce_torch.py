"""The baseline of `vla-rl bench allreduce`: the same all-reduces from plain Python.

Run under torchrun (the bench starts it: `torchrun --standalone --nproc-per-node W
benches/baseline/allreduce_torch.py --spec SPEC.json`). SPEC lists the cases, each a list of
tensor sizes (the gradients of one optimiser step), the bucket size and the repetitions. For each
case two timings, as the Rust side measures them:

- `flat`: `dist.all_reduce` of one contiguous float32 buffer of the case's total size;
- `bucketed`: the gradients packed into buckets of at most `bucket_bytes` with
  torch._utils._flatten_dense_tensors (as DDP's reducer did before gradient views), reduced,
  divided by the world size and copied back.

SPEC may name a `backend` (gloo, the default, or nccl) and a `device` (cpu, the default, or
cuda: rank k on GPU LOCAL_RANK; each timed call waits for the GPU). Before timing, an all-reduce
of known values is checked (`correct`). Rank 0 prints one JSON object on its last stdout line:
the median seconds per call.
"""

import argparse
import json
import os
import statistics
import time

import torch
import torch.distributed as dist
from torch._utils import _flatten_dense_tensors, _unflatten_dense_tensors


def buckets(sizes, bucket_bytes):
    out, current, current_bytes = [], [], 0
    for i, n in enumerate(sizes):
        if current and current_bytes + 4 * n > bucket_bytes:
            out.append(current)
            current, current_bytes = [], 0
        current.append(i)
        current_bytes += 4 * n
    if current:
        out.append(current)
    return out


def median_seconds(reps, f):
    f()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--spec", required=True)
    args = p.parse_args()
    spec = json.load(open(args.spec))
    backend, device = spec.get("backend", "gloo"), spec.get("device", "cpu")
    if device.startswith("cuda"):
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        device = torch.device("cuda", torch.cuda.current_device())

        def sync():
            torch.cuda.synchronize(device)
    else:
        device = torch.device(device)

        def sync():
            pass
    dist.init_process_group(backend, init_method="env://")
    world = dist.get_world_size()
    # Rank k contributes (k + 1) * [0, 1, ..., 999]: the sum is world (world + 1) / 2 times that.
    known = torch.arange(1000, dtype=torch.float32, device=device) * (dist.get_rank() + 1)
    dist.all_reduce(known)
    sync()
    expected = torch.arange(1000, dtype=torch.float32, device=device) * (world * (world + 1) / 2)
    correct = bool(torch.equal(known, expected))

    def timed(f):
        def run():
            f()
            sync()
        return run

    results = []
    for case in spec["cases"]:
        sizes = case["sizes"]
        total = sum(sizes)
        flat = torch.ones(total, dtype=torch.float32, device=device)
        flat_s = median_seconds(spec["reps"], timed(lambda: dist.all_reduce(flat)))
        grads = [torch.ones(n, dtype=torch.float32, device=device) for n in sizes]
        plan = buckets(sizes, spec["bucket_bytes"])

        def bucketed():
            for members in plan:
                ts = [grads[i] for i in members]
                buf = _flatten_dense_tensors(ts)
                dist.all_reduce(buf)
                buf.div_(world)
                for t, r in zip(ts, _unflatten_dense_tensors(buf, ts)):
                    t.copy_(r)

        bucketed_s = median_seconds(spec["reps"], timed(bucketed))
        results.append({"name": case["name"], "floats": total, "flat_s": flat_s, "bucketed_s": bucketed_s,
                        "buckets": len(plan)})
    if dist.get_rank() == 0:
        print(json.dumps({"torch": torch.__version__, "backend": backend, "device": str(device),
                          "world_size": world, "correct": correct, "results": results}))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
