"""Measure scripted-expert success on the fixed init states of every task.

    MUJOCO_GL=egl .venv/bin/python envs/scripts/expert_success.py [--states 50] [--tasks NAME ...]
        [--noise 0.0] [--noise-dims motion|translation] [--gripper-noise 0.0] [--jitter 0.0]
        [--workers 2] [--json out.json]
"""
import argparse
import json
import multiprocessing as mp
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def run_task(args):
    name, states, noise, jitter, noise_dims, gripper_noise = args
    import numpy as np
    import vla_rl_envs as V
    env = V.make(name, image_size=64)
    ex = V.make_expert(name, noise_std=noise, seed=0, jitter_std=jitter, noise_dims=noise_dims,
                       gripper_noise=gripper_noise)
    succ, lens = [], []
    for k in range(states):
        env.reset(init_state=k)
        ex.reset(env)
        info = {"success": False, "step": 0}
        while True:
            _obs, _r, term, trunc, info = env.step(ex.act(env))
            if term or trunc:
                break
        succ.append(bool(info["success"]))
        lens.append(int(info["step"]))
    env.close()
    ok = [n for s, n in zip(succ, lens) if s]
    return {"task": name, "success_rate": float(np.mean(succ)), "failures": [k for k, s in enumerate(succ) if not s],
            "mean_len": float(np.mean(ok)) if ok else None, "max_len": max(ok) if ok else None,
            "max_steps": env.max_steps}


def main():
    import vla_rl_envs as V
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=50)
    ap.add_argument("--tasks", nargs="*", default=None)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--noise-dims", default="motion", choices=["motion", "translation"])
    ap.add_argument("--gripper-noise", type=float, default=0.0)
    ap.add_argument("--jitter", type=float, default=0.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    tasks = a.tasks or V.suites()["tabletop_40"]
    t0 = time.time()
    with mp.get_context("spawn").Pool(a.workers) as pool:
        res = pool.map(run_task, [(t, a.states, a.noise, a.jitter, a.noise_dims, a.gripper_noise) for t in tasks], chunksize=1)
    by_suite = {}
    for r in res:
        print(f"{r['task']:70s} success {r['success_rate']:.2f}  len mean {r['mean_len']} max {r['max_len']} "
              f"(max_steps {r['max_steps']}) failures {r['failures']}")
        by_suite.setdefault(V.task_info(r["task"])["suite"], []).append(r["success_rate"])
    for s, v in by_suite.items():
        print(f"suite {s:20s} mean success {sum(v) / len(v):.3f}  min task {min(v):.2f}")
    allv = [r["success_rate"] for r in res]
    print(f"overall {sum(allv) / len(allv):.3f} over {len(res)} tasks x {a.states} states in {time.time() - t0:.0f}s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
