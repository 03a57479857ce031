"""Baseline a user would otherwise pick: gymnasium's AsyncVectorEnv over the same built-in tasks,
random actions, same measurement as `vla-rl envs bench`.

    .venv/bin/python benches/baseline/envs_async.py --tasks tabletop_40 --envs 8 --steps 200
"""

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import vla_rl_envs  # noqa: E402  (registers the gymnasium ids)


def make_thunk(task: str, image_size: int):
    def thunk():
        import vla_rl_envs as _  # noqa: F401  (registration in the subprocess)
        return gym.make(vla_rl_envs.gym_id(task), image_size=image_size)

    return thunk


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default="tabletop_40")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    # AsyncVectorEnv builds one env in the parent to read the spaces; forked children then
    # inherit its EGL/MuJoCo rendering state and hang (the vector-env hangs users report), so
    # the baseline uses "spawn", as one must with EGL.
    p.add_argument("--context", default="spawn", choices=["spawn", "forkserver", "fork"])
    a = p.parse_args()
    names = vla_rl_envs.suites()[a.tasks] if a.tasks in vla_rl_envs.suites() else a.tasks.split(",")
    tasks = [names[i % len(names)] for i in range(a.envs)]
    t = time.perf_counter()
    env = gym.vector.AsyncVectorEnv([make_thunk(task, a.image_size) for task in tasks], context=a.context)
    env.reset(seed=a.seed)
    print(f"{a.envs} envs in {a.envs} processes ready in {time.perf_counter() - t:.1f} s", flush=True)
    rng = np.random.default_rng(a.seed)
    latencies = []
    t0 = time.perf_counter()
    for _ in range(a.steps):
        actions = rng.uniform(-1, 1, size=(a.envs, 7)).astype(np.float32)
        t = time.perf_counter()
        env.step(actions)
        latencies.append(time.perf_counter() - t)
    total = time.perf_counter() - t0
    env.close()
    lat = np.sort(np.array(latencies)) * 1e3
    print(
        f"AsyncVectorEnv: {a.envs} envs, {a.image_size}x{a.image_size} images: "
        f"{a.envs * a.steps / total:.1f} env-steps/s; batch step p50 {np.percentile(lat, 50):.2f} ms, "
        f"p99 {np.percentile(lat, 99):.2f} ms"
    )


if __name__ == "__main__":
    main()
