"""Record scripted-expert demonstrations (format: envs/README.md, "Demonstrations").

    python -m vla_rl_envs.record --tasks tabletop_goal/put_red_cube_on_plate --episodes 10 --out demos
    python -m vla_rl_envs.record --tasks tabletop_spatial --episodes 50 --out demos   # a whole suite
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from .env import NUM_FIXED_INIT_STATES, TabletopEnv
from .expert import make_expert
from .tasks import get_task, suites


def _expand(tasks):
    s = suites()
    out = []
    for t in tasks:
        out.extend(s[t] if t in s else [get_task(t).name])
    return out


def record_episode(env: TabletopEnv, expert, init_state=None, seed=None):
    obs = env.reset(init_state=init_state, seed=seed)
    expert.reset(env)
    images, actions, executed, proprio, rewards, scene = [], [], [], [], [], []
    info = {"success": False}
    while True:
        a = expert.act(env)
        images.append(obs["image"])
        proprio.append(obs["proprio"])
        scene.append(env.scene_state()[1])
        actions.append(expert.clean_action)
        executed.append(a)
        obs, r, term, trunc, info = env.step(a)
        rewards.append(r)
        if term or trunc:
            break
    return {
        "images": np.ascontiguousarray(np.stack(images).astype(np.uint8)),
        "actions": np.stack(actions).astype(np.float32),
        "executed_actions": np.stack(executed).astype(np.float32),
        "proprio": np.stack(proprio).astype(np.float32),
        "gripper_events": np.asarray(env.gripper_events, dtype=np.int64),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "scene_state": np.stack(scene).astype(np.float32),
    }, bool(info["success"])


def record(tasks: list[str], episodes_per_task: int, out_dir: str, image_size: int = 128, seed: int = 0,
           noise_std: float = 0.0, init_states: str = "fixed", progress: bool = True,
           jitter_std: float = 0.0, gripper_noise: float = 0.0, noise_dims: str = "motion") -> list[dict]:
    """Writes out_dir/<suite>/<task_short>/<episode:04d>.safetensors and out_dir/index.json.
    init_states="fixed": episode e starts from fixed init state e % 50; "random": from a random
    state with seed (seed * 1_000_000 + e). Returns the index entries."""
    from safetensors.numpy import save_file
    from tqdm import tqdm

    if init_states not in ("fixed", "random"):
        raise ValueError(f"init_states must be 'fixed' or 'random', got {init_states!r}")
    names = _expand(tasks)
    index = []
    bar = tqdm(total=len(names) * episodes_per_task, disable=not progress, desc="recording", unit="ep")
    for ti, name in enumerate(names):
        task = get_task(name)
        env = TabletopEnv(task, image_size=image_size)
        expert = make_expert(name, noise_std=noise_std, seed=seed * 1000 + ti, jitter_std=jitter_std,
                             gripper_noise=gripper_noise, noise_dims=noise_dims)
        d = os.path.join(out_dir, task.suite, task.short)
        os.makedirs(d, exist_ok=True)
        for e in range(episodes_per_task):
            if init_states == "fixed":
                k, s = e % NUM_FIXED_INIT_STATES, None
            else:
                k, s = None, seed * 1_000_000 + e
            tensors, ok = record_episode(env, expert, init_state=k, seed=s)
            meta = {"task": task.name, "suite": task.suite, "instruction": task.instruction,
                    "success": "true" if ok else "false", "init_state": "random" if k is None else str(k),
                    "seed": "" if s is None else str(s), "image_size": str(image_size),
                    "noise_std": str(noise_std), "gripper_noise": str(gripper_noise), "noise_dims": noise_dims,
                    "scene_state_names": ",".join(env.scene_state()[0])}
            rel = os.path.join(task.suite, task.short, f"{e:04d}.safetensors")
            save_file(tensors, os.path.join(out_dir, rel), metadata=meta)
            index.append({"path": rel, "task": task.name, "length": int(len(tensors["actions"])), "success": ok})
            bar.update(1)
        env.close()
    bar.close()
    with open(os.path.join(out_dir, "index.json"), "w") as f:
        json.dump({"format": "vla_rl_envs.demos.v1", "episodes": index}, f, indent=1)
    return index


def load_episode(path: str) -> tuple[dict, dict]:
    """-> (tensors, metadata) of one recorded episode."""
    from safetensors import safe_open
    from safetensors.numpy import load_file

    with safe_open(path, "np") as f:
        meta = f.metadata()
    return load_file(path), meta


def main(argv=None):
    ap = argparse.ArgumentParser(description="record scripted-expert demonstrations")
    ap.add_argument("--tasks", nargs="+", required=True, help="task names or suite names")
    ap.add_argument("--episodes", type=int, required=True, help="episodes per task")
    ap.add_argument("--out", required=True)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-std", type=float, default=0.0)
    ap.add_argument("--jitter-std", type=float, default=0.0)
    ap.add_argument("--noise-dims", default="motion", choices=["motion", "translation"],
                    help="the motion dims --noise-std perturbs: all six, or the three translations")
    ap.add_argument("--gripper-noise", type=float, default=0.0,
                    help="per reaching step, the chance of a spurious close of 2-5 steps (labels stay open)")
    ap.add_argument("--init-states", choices=["fixed", "random"], default="fixed")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    idx = record(a.tasks, a.episodes, a.out, image_size=a.image_size, seed=a.seed, noise_std=a.noise_std,
                 init_states=a.init_states, progress=not a.no_progress, jitter_std=a.jitter_std,
                 gripper_noise=a.gripper_noise, noise_dims=a.noise_dims)
    n_ok = sum(e["success"] for e in idx)
    print(f"recorded {len(idx)} episodes ({n_ok} successful) into {a.out}")


if __name__ == "__main__":
    main()
