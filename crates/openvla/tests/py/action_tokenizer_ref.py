"""Python port of OpenVLA's ActionTokenizer + un-normalisation + LIBERO gripper (numpy).

Reads {"values": [...], "tokens": [...], "stats": {q01,q99,mask?}, "actions": [[7]...]} from
argv[1], writes {"encoded", "decoded", "unnormalized", "gripper"} to argv[2] (floats as u64 bits).
"""
import json
import sys

import numpy as np

inp = json.load(open(sys.argv[1]))


class ActionTokenizer:
    def __init__(self, vocab_size=32000, bins=256, min_action=-1, max_action=1):
        self.vocab_size = vocab_size
        self.min_action, self.max_action = min_action, max_action
        self.bins = np.linspace(min_action, max_action, bins)
        self.bin_centers = (self.bins[:-1] + self.bins[1:]) / 2.0

    def encode_ids(self, action):
        action = np.clip(action, a_min=float(self.min_action), a_max=float(self.max_action))
        discretized = np.digitize(action, self.bins)
        return self.vocab_size - discretized

    def decode(self, ids):
        discretized = self.vocab_size - ids
        discretized = np.clip(discretized - 1, a_min=0, a_max=self.bin_centers.shape[0] - 1)
        return self.bin_centers[discretized]


tok = ActionTokenizer()
enc = tok.encode_ids(np.array(inp["values"], dtype=np.float64))
dec = tok.decode(np.array(inp["tokens"], dtype=np.int64))

st = inp["stats"]
q01, q99 = np.array(st["q01"]), np.array(st["q99"])
mask = np.array(st["mask"]) if "mask" in st else np.ones_like(q01, dtype=bool)
acts = np.array(inp["actions"], dtype=np.float64)
unnorm = np.where(mask, 0.5 * (acts + 1) * (q99 - q01) + q01, acts)

g = acts.copy()
g[..., -1] = 2 * (g[..., -1] - 0.0) / (1.0 - 0.0) - 1
g[..., -1] = np.sign(g[..., -1])
g[..., -1] = g[..., -1] * -1.0

# Floats as their IEEE bit patterns: exact, whatever the JSON float parser does.
def bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64).tolist()


json.dump({"encoded": enc.tolist(), "decoded": bits(dec), "unnormalized": bits(unnorm), "gripper": bits(g)},
          open(sys.argv[2], "w"))
