"""Average the trained weights of RL checkpoints into a new checkpoint folder (docs/RESULTS.md,
"Checkpoint to checkpoint": does a weight mean of neighbouring checkpoints beat single ones?).

The output is a copy of the last checkpoint whose `policy.safetensors` holds the element-wise
mean of the inputs' (same names and shapes required); evaluate it with
`vla-rl eval --policy OUT`.

    .venv/bin/python scripts/average_checkpoints.py OUT CKPT [CKPT ...]
"""
import shutil
import sys
from pathlib import Path

from safetensors.torch import load_file, save_file


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out, inputs = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
    weights = [load_file(p / "policy.safetensors") for p in inputs]
    names = set(weights[0])
    for p, w in zip(inputs, weights):
        if set(w) != names or any(w[n].shape != weights[0][n].shape for n in names):
            sys.exit(f"{p}/policy.safetensors: names or shapes differ from {inputs[0]}'s")
    if out.exists():
        sys.exit(f"{out} exists: choose a new folder")
    shutil.copytree(inputs[-1], out)
    save_file({n: sum(w[n] for w in weights) / len(weights) for n in sorted(names)}, out / "policy.safetensors")
    print(f"{out}: mean of {len(inputs)} checkpoints' {len(names)} tensors")


if __name__ == "__main__":
    main()
