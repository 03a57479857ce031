import json
import os
import subprocess
import sys

import numpy as np
import pytest
from safetensors import safe_open

import vla_rl_envs as V
from vla_rl_envs.env import PROPRIO_DIM
from vla_rl_envs.record import load_episode, record

TASKS = ["tabletop_goal/lift_blue_can", "tabletop_spatial/pick_left_bowl_to_plate"]


def test_record_format_roundtrip(tmp_path):
    out = str(tmp_path / "demos")
    idx = record(TASKS, 2, out, image_size=64, seed=0, progress=False)
    with open(os.path.join(out, "index.json")) as f:
        index = json.load(f)
    assert index["episodes"] == idx and len(idx) == 4
    for e in idx:
        path = os.path.join(out, e["path"])
        suite, short = e["task"].split("/")
        assert e["path"].startswith(f"{suite}/{short}/") and e["path"].endswith(".safetensors")
        t, meta = load_episode(path)
        T = e["length"]
        assert t["images"].dtype == np.uint8 and t["images"].shape == (T, 64, 64, 3)
        assert t["actions"].dtype == np.float32 and t["actions"].shape == (T, 7)
        assert t["proprio"].dtype == np.float32 and t["proprio"].shape == (T, PROPRIO_DIM)
        assert t["rewards"].dtype == np.float32 and t["rewards"].shape == (T,)
        assert t["gripper_events"].dtype == np.int64
        for k in ("task", "suite", "instruction", "success", "init_state", "seed", "image_size"):
            assert k in meta
        assert meta["task"] == e["task"] and meta["suite"] == suite and meta["image_size"] == "64"
        assert meta["instruction"] == V.task_info(e["task"])["instruction"]
        assert meta["success"] == ("true" if e["success"] else "false")
        assert e["success"] and t["rewards"][-1] == 1.0 and t["rewards"][:-1].sum() == 0
        closed = t["actions"][:, 6] > 0
        prev = np.concatenate([[False], closed[:-1]])
        assert list(t["gripper_events"]) == list(np.nonzero(closed != prev)[0])
        # images[0] is the reset observation of that init state
        env = V.make(e["task"], image_size=64)
        obs = env.reset(init_state=int(meta["init_state"]))
        assert obs["image"].tobytes() == t["images"][0].tobytes()
        assert np.array_equal(obs["proprio"], t["proprio"][0])
        # velocity is derivable from proprio
        assert np.abs(np.diff(t["proprio"][:, :3], axis=0)).max() > 0.005
        with safe_open(path, "np") as f:
            assert set(f.keys()) == {"images", "actions", "executed_actions", "proprio", "gripper_events",
                                     "rewards", "scene_state"}
        # scene_state: the objects' and fixtures' positions of each observation, named columns
        names = meta["scene_state_names"].split(",")
        assert t["scene_state"].dtype == np.float32 and t["scene_state"].shape == (T, len(names))
        ps = env.privileged_state()
        for i, col in enumerate(names):
            body, axis = col.rsplit(".", 1)
            assert t["scene_state"][0, i] == np.float32(ps[f"{body}_pos"]["xyz".index(axis)]), col
        assert len(set(names)) == len(names) and all(n.rsplit(".", 1)[1] in "xyz" for n in names)
        assert t["executed_actions"].shape == (T, 7)


def test_noisy_demos_keep_the_experts_clean_labels(tmp_path):
    # DART-style: the episode follows the noisy actions, the labels are the expert's own.
    out = str(tmp_path / "noisy")
    idx = record(["tabletop_goal/lift_blue_can"], 1, out, image_size=32, seed=3, noise_std=0.2, progress=False)
    t, _ = load_episode(os.path.join(out, idx[0]["path"]))
    noise = t["executed_actions"][:, :6] - t["actions"][:, :6]
    assert np.abs(noise).max() > 0.1, "no execution noise recorded"
    assert np.array_equal(t["executed_actions"][:, 6], t["actions"][:, 6])  # the gripper is never noised
    # Replaying the executed actions from the same init state reproduces the recorded frames.
    env = V.make("tabletop_goal/lift_blue_can", image_size=32)
    env.reset(init_state=0)
    for k, a in enumerate(t["executed_actions"][:-1]):
        obs, *_ = env.step(a)
        assert obs["image"].tobytes() == t["images"][k + 1].tobytes(), f"step {k}"


def test_translation_noise_leaves_the_rotation_labels_exact(tmp_path):
    # noise_dims="translation": the three rotation dims are executed as labelled, and with no
    # rotation noise to correct, roll and pitch labels are exactly 0.
    out = str(tmp_path / "transl")
    idx = record(["tabletop_goal/lift_blue_can"], 2, out, image_size=32, seed=3, noise_std=0.2,
                 noise_dims="translation", init_states="random", progress=False)
    for e in idx:
        t, meta = load_episode(os.path.join(out, e["path"]))
        assert meta["noise_dims"] == "translation"
        noise = t["executed_actions"][:, :6] - t["actions"][:, :6]
        assert np.abs(noise[:, :3]).max() > 0.1 and np.all(noise[:, 3:] == 0)
        assert np.all(t["actions"][:, 3:5] == 0)
    with pytest.raises(ValueError, match="translation"):
        V.make_expert("tabletop_goal/lift_blue_can", noise_dims="rotation")


def test_gripper_noise_closes_while_reaching_and_the_labels_stay_open(tmp_path):
    # Spurious closes are executed (the fingers shut on nothing) while the labels say open, so the
    # demos hold the recovery; they happen only before the expert's own grasp, and the episodes
    # still succeed.
    from vla_rl_envs.scene import FINGER_OPEN
    name = "tabletop_goal/lift_blue_can"
    out = str(tmp_path / "grip")
    idx = record([name], 6, out, image_size=32, seed=1, noise_std=0.05, gripper_noise=0.2,
                 init_states="random", progress=False)
    assert sum(e["success"] for e in idx) >= 5, idx
    spurious = 0
    for e in idx:
        t, meta = load_episode(os.path.join(out, e["path"]))
        assert meta["gripper_noise"] == "0.2"
        label, executed = t["actions"][:, 6], t["executed_actions"][:, 6]
        grasp = int(np.argmax(label > 0))          # the expert's first close
        assert label[grasp] > 0 and np.all(label[:grasp] < 0)
        flips = np.flatnonzero(executed != label)
        assert np.all(flips < grasp), (e["path"], flips, grasp)
        assert np.all(executed[flips] > 0)          # only closes, never a spurious open
        spurious += len(flips)
        # The recorded events are the executed gripper's (the RPRM labeller checks them).
        closed = executed > 0
        assert list(t["gripper_events"]) == list(np.flatnonzero(closed != np.r_[False, closed[:-1]]))
        if len(flips) >= 3:   # a long enough close shows shut fingers away from the object
            assert t["proprio"][flips[0] + 1: grasp, 6:8].min() < 0.9 * FINGER_OPEN
    assert spurious > 0, "no spurious close in 6 episodes at 0.2 per step"
    # Off by default: the executed gripper is the label's.
    idx = record([name], 1, str(tmp_path / "plain"), image_size=32, seed=1, progress=False)
    t, _ = load_episode(os.path.join(str(tmp_path / "plain"), idx[0]["path"]))
    assert np.array_equal(t["executed_actions"][:, 6], t["actions"][:, 6])


def test_record_cli(tmp_path):
    out = str(tmp_path / "cli")
    r = subprocess.run([sys.executable, "-m", "vla_rl_envs.record", "--tasks", "tabletop_goal/lift_green_block",
                        "--episodes", "1", "--out", out, "--image-size", "64", "--init-states", "random",
                        "--no-progress"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    with open(os.path.join(out, "index.json")) as f:
        idx = json.load(f)["episodes"]
    assert len(idx) == 1 and os.path.exists(os.path.join(out, idx[0]["path"]))
    _t, meta = load_episode(os.path.join(out, idx[0]["path"]))
    assert meta["init_state"] == "random" and meta["seed"] == "0"
