"""How a policy's failed episodes of the built-in suite fail: replays each episode saved by
`vla-rl eval --save-episodes DIR` (its executed actions, from its init state) and sorts it.

    MUJOCO_GL=egl .venv/bin/python envs/scripts/failure_modes.py DIR [--json out.json]

Classes, per episode, from the first time the gripper closes:
  success        the episode succeeded
  never closed   the gripper never closed
  froze holding  after closing, >= 80% of the remaining steps command no motion with the gripper
                 shut, and the grip point is within 3 cm of the task's (first) object
  froze empty    the same, the grip point away from the object (closed on nothing)
  other          anything else (moved on after closing, dropped, misplaced, ran out of time)
"""
import argparse
import json
import os
import sys
from collections import Counter
from dataclasses import dataclass
from typing import Optional

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
from safetensors import safe_open  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402

CLASSES = ["success", "never closed", "froze holding", "froze empty", "other"]


@dataclass
class Replay:
    """What one replay of an episode's actions from its init state shows (metres)."""
    near_at_first_close: Optional[bool]  # grip point within 3 cm of the object then (None: never closed)
    least: float         # the grip point's least distance to the task's (first) object
    at_close: Optional[float]  # that distance at the first close command (None: never closed)
    lift: float          # the most the object rose above where it started


def replay(env, tensors, meta):
    """Replays all of the episode's actions once; `classify` and `measure` both read the result."""
    _reset(env, meta)
    name = env.task.goals[0][1]
    z0 = env.object_pose(name)[0][2]
    events = [int(e) for e in tensors["gripper_events"]]
    first = events[0] if events else None
    events = set(events)
    near, least, at_close, lift = None, np.inf, None, 0.0
    for t, a in enumerate(tensors["actions"]):
        env.step(a)
        obj = env.object_pose(name)[0]
        ee = env.proprio()[:3]
        d = float(np.linalg.norm(ee - obj))
        least = min(least, d)
        if t == first:
            near = bool(np.hypot(*(ee[:2] - obj[:2])) < 0.03 and abs(ee[2] - obj[2]) < 0.03)
        if at_close is None and t in events and a[6] > 0:
            at_close = d
        lift = max(lift, float(obj[2] - z0))
    return Replay(near, least, at_close, lift)


def classify(replayed, tensors, success):
    """The episode's class (module docstring) from its replay and its actions."""
    if success:
        return "success"
    actions, events = tensors["actions"], tensors["gripper_events"]
    if len(events) == 0:
        return "never closed"
    rest = actions[int(events[0]) + 1:]
    still = (np.abs(rest[:, :3]).max(axis=1) < 0.05) & (rest[:, 6] > 0)
    if len(rest) == 0 or still.mean() < 0.8:
        return "other"
    return "froze holding" if replayed.near_at_first_close else "froze empty"


def _reset(env, meta):
    if meta.get("init_state", "random") == "random":
        env.reset(init_state=None, seed=int(meta["seed"]))
    else:
        env.reset(init_state=int(meta["init_state"]))


def measure(replayed):
    """How close an episode came (centimetres): the grip point's least distance to the task's
    (first) object, that distance when the gripper first closed (None if it never did), and the
    most the object rose above where it started."""
    cm = lambda x: None if x is None else round(100 * x, 2)  # noqa: E731
    return {"min_grip_distance_cm": cm(replayed.least), "close_distance_cm": cm(replayed.at_close),
            "max_lift_cm": cm(replayed.lift)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", help="a folder written by vla-rl eval --save-episodes")
    ap.add_argument("--json", help="also write the counts per task and each episode's class and "
                    "closest approach (`measure`) here")
    a = ap.parse_args(argv)
    from vla_rl_envs.env import TabletopEnv

    path = os.path.join(a.dir, "index.json")
    if not os.path.isfile(path):
        sys.exit(f"{path}: no index.json (expected a folder from vla-rl eval --save-episodes)")
    with open(path) as f:
        episodes = json.load(f)["episodes"]
    envs, per_task, classes = {}, {}, []
    for e in episodes:
        file = os.path.join(a.dir, e["path"])
        with safe_open(file, "np") as f:
            meta = f.metadata()
        task = meta["task"]
        if task not in envs:
            envs[task] = TabletopEnv(task, image_size=int(meta.get("image_size", 64)))
        tensors = load_file(file)
        replayed = replay(envs[task], tensors, meta)
        cls = classify(replayed, tensors, e["success"])
        per_task.setdefault(task, Counter())[cls] += 1
        classes.append({"path": e["path"], "task": task, "class": cls, **measure(replayed)})
    total = sum(per_task.values(), Counter())
    n = sum(total.values())
    print("| task | " + " | ".join(CLASSES) + " |")
    print("|---" * (len(CLASSES) + 1) + "|")
    for task, c in sorted(per_task.items()) + [("**all**", total)]:
        m = sum(c.values())
        print(f"| {task} | " + " | ".join(f"{c[k]}/{m}" for k in CLASSES) + " |")
    print(f"{n} episodes")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"per_task": {t: dict(c) for t, c in per_task.items()}, "episodes": classes}, f, indent=1)


if __name__ == "__main__":
    main()
