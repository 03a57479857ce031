"""Are two run folders the same run? Compares by content what a change must not alter:

- the demonstrations (every episode's tensors and metadata, and index.json),
- the SFT policy's weights,
- the held-out evaluation tables (eval_before.json, eval_after.json),
- metrics.jsonl, line by line over the iterations both folders have.

Usage (e.g. the default job run by the binaries before and after a refactor):
    .venv/bin/python scripts/compare_runs.py runs-before/default runs-after/default
Exits 1 if anything differs. Byte comparison of the safetensors files would not do: their
JSON headers may list keys in another order from run to run.
"""
import json
import pathlib
import sys

import numpy as np
from safetensors import safe_open


def tensors_equal(x, y):
    fx, fy = safe_open(str(x), "numpy"), safe_open(str(y), "numpy")
    if set(fx.keys()) != set(fy.keys()) or fx.metadata() != fy.metadata():
        return False
    return all(np.array_equal(fx.get_tensor(k), fy.get_tensor(k)) for k in fx.keys())


def main(a, b):
    ok = True

    def check(what, same):
        nonlocal ok
        print(f"{'same' if same else 'DIFFERENT'}: {what}")
        ok &= same

    demos = sorted((a / "demos").rglob("*.safetensors"))
    if demos:
        same = all((b / p.relative_to(a)).exists() and tensors_equal(p, b / p.relative_to(a)) for p in demos)
        index = (a / "demos/index.json").read_text() == (b / "demos/index.json").read_text()
        check(f"demos ({len(demos)} episodes) and index", same and index)
    if (a / "sft/model.safetensors").exists() and (b / "sft/model.safetensors").exists():
        check("SFT weights", tensors_equal(a / "sft/model.safetensors", b / "sft/model.safetensors"))
    for f in ["eval_before.json", "eval_after.json"]:
        if (a / f).exists() and (b / f).exists():
            table = lambda p: {k: v for k, v in json.loads(p.read_text()).items() if k in ("tasks", "overall")}
            check(f, table(a / f) == table(b / f))
    if (a / "metrics.jsonl").exists() and (b / "metrics.jsonl").exists():
        la, lb = (a / "metrics.jsonl").read_text().splitlines(), (b / "metrics.jsonl").read_text().splitlines()
        n = min(len(la), len(lb))
        check(f"metrics.jsonl, the first {n} iterations (of {len(la)} and {len(lb)})", la[:n] == lb[:n])
    return ok


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(0 if main(pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])) else 1)
