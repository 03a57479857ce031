"""The baseline of `vla-rl bench allreduce`: the same all-reduces from plain Python.

Run under torchrun (the bench starts it: `torchrun --standalone --nproc-per-node W
benches/baseline/allreduce_torch.py --spec SPEC.json`). SPEC lists the cases, each a list of
tensor sizes (the gradients of one optimiser step), the bucket size and the repetitions. For each
case two timings, as the Rust side measures them:

- `flat`: `dist.all_reduce` of one contiguous float32 buffer of the case's total size;
- `bucketed`: the gradients packed into buckets of at most `bucket_bytes` with
  torch._utils._flatten_dense_tensors (as DDP's reducer did before gradient views), reduced,
  divided by the world size and copied back.

Rank 0 prints one JSON object on its last stdout line: the median seconds per call.
"""

import argparse
import json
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
    dist.init_process_group("gloo", init_method="env://")
    world = dist.get_world_size()
    results = []
    for case in spec["cases"]:
        sizes = case["sizes"]
        total = sum(sizes)
        flat = torch.ones(total, dtype=torch.float32)
        flat_s = median_seconds(spec["reps"], lambda: dist.all_reduce(flat))
        grads = [torch.ones(n, dtype=torch.float32) for n in sizes]
        plan = buckets(sizes, spec["bucket_bytes"])

        def bucketed():
            for members in plan:
                ts = [grads[i] for i in members]
                buf = _flatten_dense_tensors(ts)
                dist.all_reduce(buf)
                buf.div_(world)
                for t, r in zip(ts, _unflatten_dense_tensors(buf, ts)):
                    t.copy_(r)

        bucketed_s = median_seconds(spec["reps"], bucketed)
        results.append({"name": case["name"], "flat_s": flat_s, "bucketed_s": bucketed_s, "buckets": len(plan)})
    if dist.get_rank() == 0:
        print(json.dumps({"torch": torch.__version__, "world_size": world, "results": results}))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
