"""LIBERO demonstration files for tests, in both of LIBERO's HDF5 layouts, written with h5py from
the frames, states and actions of real LIBERO steps (libero_spatial task 0, init state 0).

    python envs/tests/libero_fixture.py OUT   # OUT/{libero_spatial,libero_spatial_no_noops}/<bddl>_demo.hdf5
                                              # and OUT/steps.npz (what the adapter observed)

The original layout is LIBERO's scripts/create_dataset.py (data.attrs problem_info, env_args,
bddl_file_name; data/demo_N/{actions, states, robot_states, rewards, dones, obs/...}); the
no-noops one OpenVLA's experiments/robot/libero/regenerate_libero_dataset.py (no attrs, demo
keys with gaps where failed replays were left out).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

# Arm motions, a still step, a grasp: the gripper command flips at step 3.
# Exact in float32 (the files store float64, the import float32).
ACTIONS = np.array([[0.375, 0.0, -0.25, 0.0, 0.0, 0.125, -1.0],
                    [0.25, 0.25, -0.125, 0.0625, 0.0, 0.0, -1.0],
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
                    [0.0, -0.25, 0.0, 0.0, 0.0, 0.0, 1.0],
                    [0.125, 0.0, 0.25, 0.0, -0.0625, 0.0, 1.0]], dtype=np.float64)
IMAGE_SIZE = 128  # LIBERO's original resolution


def record_steps():
    """The task name, and per step (before each action): the raw robosuite frames (upside down, as
    the files hold them), the adapter's observation image and proprio, and the raw state vectors."""
    from robosuite.utils.transform_utils import quat2axisangle

    from vla_rl_envs import libero
    name = libero.suites()["libero_spatial"][0]
    env = libero.make(name, image_size=IMAGE_SIZE, wrist_camera=True)
    try:
        obs = env.reset(init_state=0)
        rec = {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "image", "proprio", "joint_states",
                               "gripper_states", "ee_states", "states")}
        for a in ACTIONS:
            raw = env._raw
            rec["agentview_rgb"].append(raw["agentview_image"])
            rec["eye_in_hand_rgb"].append(raw["robot0_eye_in_hand_image"])
            rec["image"].append(obs["image"])
            rec["proprio"].append(obs["proprio"])
            rec["joint_states"].append(raw["robot0_joint_pos"])
            rec["gripper_states"].append(raw["robot0_gripper_qpos"])
            rec["ee_states"].append(np.hstack((raw["robot0_eef_pos"], quat2axisangle(raw["robot0_eef_quat"]))))
            rec["states"].append(env._env.get_sim_state())
            obs, *_ = env.step(a)
        bddl = libero.bddl_path(name)
    finally:
        env.close()
    return name, bddl, {k: np.stack(v) for k, v in rec.items()}


def _demo(grp, key, rec, rows):
    d = grp.create_group(key)
    obs = d.create_group("obs")
    for k in ("gripper_states", "joint_states", "ee_states"):
        obs.create_dataset(k, data=rec[k][rows])
    obs.create_dataset("ee_pos", data=rec["ee_states"][rows][:, :3])
    obs.create_dataset("ee_ori", data=rec["ee_states"][rows][:, 3:])
    obs.create_dataset("agentview_rgb", data=rec["agentview_rgb"][rows])
    obs.create_dataset("eye_in_hand_rgb", data=rec["eye_in_hand_rgb"][rows])
    d.create_dataset("actions", data=ACTIONS[rows])
    d.create_dataset("states", data=rec["states"][rows])
    d.create_dataset("robot_states", data=np.concatenate(
        [rec["gripper_states"][rows], rec["ee_states"][rows][:, :3]], axis=1))
    n = len(ACTIONS[rows])
    dones = np.zeros(n, dtype=np.uint8)
    dones[-1] = 1
    d.create_dataset("rewards", data=dones.copy())
    d.create_dataset("dones", data=dones)
    return d


#: The demos of each file: (key, rows of the recorded steps). The no-noops file keeps demo keys
#: with gaps (failed replays dropped) and one past demo_9, so numeric order differs from text order.
ORIGINAL = [("demo_0", slice(0, 5)), ("demo_1", slice(1, 5))]
NO_NOOPS = [("demo_0", slice(0, 5)), ("demo_2", slice(0, 3)), ("demo_10", slice(2, 5))]


def write(out: str) -> dict:
    """Writes both files and OUT/steps.npz; returns {"task", "original", "no_noops"} (file paths)."""
    import h5py

    name, bddl, rec = record_steps()
    short = name.split("/", 1)[1]
    paths = {"task": name}
    for variant, folder, demos in (("original", "libero_spatial", ORIGINAL),
                                   ("no_noops", "libero_spatial_no_noops", NO_NOOPS)):
        os.makedirs(os.path.join(out, folder), exist_ok=True)
        path = os.path.join(out, folder, f"{short}_demo.hdf5")
        with h5py.File(path, "w") as f:
            grp = f.create_group("data")
            if variant == "original":
                grp.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                        "domain_name": "robosuite",
                                                        "language_instruction": "pick up the black bowl"})
                grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
                grp.attrs["bddl_file_name"] = bddl
                grp.attrs["num_demos"] = len(demos)
            for key, rows in demos:
                d = _demo(grp, key, rec, rows)
                if variant == "original":
                    d.attrs["num_samples"] = len(ACTIONS[rows])
                    d.attrs["init_state"] = rec["states"][rows][0]
        paths[variant] = path
    # What `native` makes of the frames: the adapter's turn, before any resize.
    native = np.ascontiguousarray(rec["agentview_rgb"][:, ::-1, ::-1])
    np.savez(os.path.join(out, "steps.npz"), actions=ACTIONS.astype(np.float32), image=rec["image"],
             native=native, proprio=rec["proprio"])
    with open(os.path.join(out, "fixture.json"), "w") as f:
        json.dump(paths, f)
    return paths


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    print(json.dumps(write(sys.argv[1])))
