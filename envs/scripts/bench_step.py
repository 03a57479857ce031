"""Benchmark env.step (physics + one agent-view render) per image size, on one core.

    MUJOCO_GL=egl .venv/bin/python envs/scripts/bench_step.py [--sizes 64 128 224] [--steps 300]
"""
import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")      # llvmpipe rasteriser threads: one core

import numpy as np  # noqa: E402

import vla_rl_envs as V  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 224])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--task", default="tabletop_goal/put_red_cube_in_basket")
    ap.add_argument("--wrist", action="store_true")
    a = ap.parse_args()
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass
    for size in a.sizes:
        env = V.make(a.task, image_size=size, wrist_camera=a.wrist)
        ex = V.make_expert(a.task)
        env.reset(init_state=0)
        ex.reset(env)
        t_step = t_phys = t_rend = 0.0
        n = 0
        k = 0
        while n < a.steps:
            act = ex.act(env)
            t0 = time.perf_counter()
            _obs, _r, term, trunc, _ = env.step(act)
            t_step += time.perf_counter() - t0
            n += 1
            if term or trunc:
                k = (k + 1) % 50
                env.reset(init_state=k)
                ex.reset(env)
        # split: render alone
        t0 = time.perf_counter()
        for _ in range(100):
            env.render()
        t_rend = (time.perf_counter() - t0) / 100
        print(f"image {size:3d}: step+render {1e3 * t_step / n:.2f} ms/step  (render alone {1e3 * t_rend:.2f} ms, "
              f"physics+rest ~{1e3 * (t_step / n - t_rend * (2 if a.wrist else 1)):.2f} ms)")
        env.close()
    _ = np


if __name__ == "__main__":
    main()
