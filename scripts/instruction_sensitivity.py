"""Does a policy read its instruction? Greedy action tokens on the same demo frames under the
true instruction and under others (`vla-rl predict --actions-only`, one frame at a time).

    .venv/bin/python scripts/instruction_sensitivity.py --policy runs/goal-m/sft \
        --demos runs/goal-m/demos --task tabletop_goal/put_red_cube_on_plate \
        --other "put the red cube in the basket" --other "put the green block on the plate"

Prints, per other instruction, how many of the 7 tokens change on each frame and overall, and
the share of motion tokens in the two edge bins (where clipped labels land). Frames: steps
0, 4 and 8 of the task's first --episodes demos.
"""

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
from PIL import Image
from safetensors import safe_open
from safetensors.numpy import load_file

EDGE_TOKENS = (31744, 31999)  # the lowest and highest of the 256 action bins (vocab 32000)


def predict(exe, policy, image, instruction):
    out = subprocess.run(
        [exe, "predict", "--checkpoint", policy, "--image", image, "--instruction", instruction, "--actions-only"],
        capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    if out.returncode != 0:
        sys.exit(f"vla-rl predict failed on {image}:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])["tokens"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="an SFT policy folder (runs/<run>/sft)")
    ap.add_argument("--demos", required=True, help="a demonstrations folder")
    ap.add_argument("--task", required=True)
    ap.add_argument("--other", action="append", required=True, help="another instruction (repeatable)")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--exe", default="target/release/vla-rl")
    a = ap.parse_args()
    files = sorted(glob.glob(os.path.join(a.demos, a.task, "*.safetensors")))[: a.episodes]
    if not files:
        sys.exit(f"no demos of {a.task} under {a.demos}")
    with safe_open(files[0], "np") as f:
        instruction = f.metadata()["instruction"]
    with tempfile.TemporaryDirectory() as tmp:
        images = []
        for e, path in enumerate(files):
            frames = load_file(path)["images"]
            for t in (0, 4, 8):
                if t < len(frames):
                    images.append(os.path.join(tmp, f"{e:03d}-{t:02d}.png"))
                    Image.fromarray(frames[t]).save(images[-1])
        true = [predict(a.exe, a.policy, im, instruction) for im in images]
        print(f"{a.policy}: {len(images)} frames of {a.task} ({instruction!r})")
        edge = np.mean([t in EDGE_TOKENS for toks in true for t in toks[:6]])
        print(f"  motion tokens in the edge bins: {edge:.1%}")
        for other in a.other:
            toks = [predict(a.exe, a.policy, im, other) for im in images]
            changed = [sum(x != y for x, y in zip(p, q)) for p, q in zip(true, toks)]
            same = sum(c == 0 for c in changed)
            print(f"  {other!r}: tokens changed per frame {changed}; "
                  f"{sum(changed)}/{7 * len(images)} tokens, {same}/{len(images)} frames unchanged")


if __name__ == "__main__":
    main()
