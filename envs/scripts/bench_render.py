"""Render cost of the agent-view camera over the 40 built-in tasks, at the env's mesh quality
(scene.RENDER_STACKS) and at MuJoCo's default (16 stacks), on one core, and how far the images
of the two differ.

    .venv/bin/python envs/scripts/bench_render.py [--size 64] [--renders 100] [--stacks 16 4 2]
"""
import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import vla_rl_envs as V  # noqa: E402
from vla_rl_envs import scene as S  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--renders", type=int, default=100, help="timed renders per task")
    ap.add_argument("--stacks", type=int, nargs="+", default=[16, S.RENDER_STACKS])
    a = ap.parse_args()
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass
    names = V.suites()["tabletop_40"]
    ours = S.RENDER_STACKS
    reference = {}
    for stacks in a.stacks:
        S.RENDER_STACKS = stacks
        times, diffs, changed, pixels = [], [], 0, 0
        for k, name in enumerate(names):
            env = V.make(name, image_size=a.size)
            img = env.reset(init_state=k % V.NUM_FIXED_INIT_STATES)["image"].astype(np.int32)
            ref = reference.setdefault(name, img)
            d = np.abs(img - ref)
            diffs.append(d.mean())
            changed += int((d.max(axis=2) > 8).sum())
            pixels += d.shape[0] * d.shape[1]
            env.render()
            t0 = time.perf_counter()
            for _ in range(a.renders):
                env.render()
            times.append((time.perf_counter() - t0) / a.renders)
            env.close()
        tag = " (the env's)" if stacks == ours else (" (MuJoCo's default)" if stacks == 16 else "")
        print(f"numstacks {stacks:2d}{tag}: {1e3 * np.mean(times):.3f} ms per {a.size} px render; "
              f"vs the first row: mean |diff| {np.mean(diffs):.4f} grey levels, "
              f"{changed}/{pixels} pixels off by > 8")
    S.RENDER_STACKS = ours
    # The floor of a frame: the same render with every geom hidden (group 5 is not drawn).
    env = V.make(names[0], image_size=a.size)
    env.model.geom_group[:] = 5
    env.render()
    t0 = time.perf_counter()
    for _ in range(a.renders):
        env.render()
    print(f"no geoms ({names[0]}): {1e3 * (time.perf_counter() - t0) / a.renders:.3f} ms per render")
    env.close()


if __name__ == "__main__":
    main()
