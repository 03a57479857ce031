import re

import numpy as np
import pytest

import vla_rl_envs as V
from vla_rl_envs.env import NUM_FIXED_INIT_STATES, PROPRIO_DIM

ALL = V.suites()["tabletop_40"]


def test_suites_and_task_info():
    s = V.suites()
    tabletop = {"tabletop_spatial", "tabletop_object", "tabletop_goal", "tabletop_long", "tabletop_40"}
    # LIBERO's suites join the registry once `make libero` has set it up.
    libero = {"libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90", "libero_40"}
    assert set(s) == (tabletop | libero if V.libero.available()[0] else tabletop)
    for name in ("tabletop_spatial", "tabletop_object", "tabletop_goal", "tabletop_long"):
        assert len(s[name]) == 10
        assert all(t.startswith(name + "/") for t in s[name])
    assert len(ALL) == 40 and len(set(ALL)) == 40
    assert sorted(ALL) == sorted(sum((s[k] for k in tabletop if k != "tabletop_40"), []))
    instr = set()
    for t in ALL:
        info = V.task_info(t)
        assert set(info) >= {"name", "suite", "instruction", "max_steps"}
        assert info["name"] == t and t.startswith(info["suite"] + "/")
        assert info["instruction"] == info["instruction"].lower() and len(info["instruction"]) > 10
        assert 20 <= info["max_steps"] <= 200
        instr.add(info["instruction"])
    assert len(instr) == 40


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError) as e:
        V.make("tabletop_goal/no_such_task")
    msg = str(e.value)
    assert "no_such_task" in msg and ALL[0] in msg and ALL[-1] in msg
    with pytest.raises(ValueError):
        V.task_info("nope")


@pytest.mark.parametrize("name", ALL)
def test_create_reset_deterministic_step(name):
    env = V.make(name, image_size=64)
    assert env.instruction == V.task_info(name)["instruction"] and env.max_steps == V.task_info(name)["max_steps"]
    o1 = env.reset(init_state=7)
    assert not env.success()
    p1 = env.privileged_state()
    img1 = o1["image"].tobytes()
    o1b = env.step(np.zeros(7, np.float32))[0]
    o2 = env.reset(init_state=7)
    assert o2["image"].tobytes() == img1, "same fixed init state must give identical image bytes"
    assert np.array_equal(o1["proprio"], o2["proprio"])
    for k, v in env.privileged_state().items():
        assert np.array_equal(v, p1[k]), k
    o3 = env.reset(init_state=8)
    assert o3["image"].tobytes() != img1, "different init states must differ"
    img = o2["image"]
    assert img.dtype == np.uint8 and img.shape == (64, 64, 3) and img.flags["C_CONTIGUOUS"]
    assert o2["proprio"].dtype == np.float32 and o2["proprio"].shape == (PROPRIO_DIM,)
    obs, r, term, trunc, info = env.step(np.array([0.5, -0.5, 0.2, 0, 0, 0.3, 1.0], np.float32))
    assert r == 0.0 and not term and not trunc and info["step"] == 1 and info["success"] is False
    assert obs["image"].shape == (64, 64, 3) and np.isfinite(obs["proprio"]).all()
    assert o1b["image"].shape == (64, 64, 3)
    env.close()


def test_render_quality_matches_the_default(monkeypatch):
    """The coarser built-in meshes (scene.RENDER_STACKS, for speed) render what MuJoCo's default
    quality renders, up to a few edge pixels, on every task."""
    from vla_rl_envs import scene as S
    ours = [V.make(name, image_size=64) for name in ALL]
    monkeypatch.setattr(S, "RENDER_STACKS", 16)  # MuJoCo's default numstacks
    reference = [V.make(name, image_size=64) for name in ALL]
    changed, total, diff = 0, 0, 0.0
    for k, (a, b) in enumerate(zip(ours, reference)):
        for init_state in (k % NUM_FIXED_INIT_STATES, (k + 17) % NUM_FIXED_INIT_STATES):
            x = a.reset(init_state=init_state)["image"].astype(np.int32)
            y = b.reset(init_state=init_state)["image"].astype(np.int32)
            d = np.abs(x - y)
            changed += int((d.max(axis=2) > 8).sum())
            total += d.shape[0] * d.shape[1]
            diff += float(d.mean())
        a.close()
        b.close()
    assert changed / total < 2e-3, f"{changed} of {total} pixels differ by more than 8 grey levels"
    assert diff / (2 * len(ALL)) < 0.05, f"mean |difference| {diff / (2 * len(ALL)):.3f} grey levels"


def test_random_init_states_seeded():
    env = V.make("tabletop_goal/put_red_cube_on_plate", image_size=64)
    a = env.reset(init_state=None, seed=123)["image"].tobytes()
    b = env.reset(init_state=None, seed=123)["image"].tobytes()
    c = env.reset(init_state=None, seed=124)["image"].tobytes()
    fixed = {env.reset(init_state=k)["image"].tobytes() for k in range(NUM_FIXED_INIT_STATES)}
    assert a == b and a != c and a not in fixed and len(fixed) == NUM_FIXED_INIT_STATES
    with pytest.raises(ValueError):
        env.reset(init_state=NUM_FIXED_INIT_STATES)


def test_nan_action_and_clipping():
    env = V.make("tabletop_goal/lift_blue_can", image_size=64)
    env.reset(init_state=0)
    with pytest.raises(ValueError, match=r"(?i)nan"):
        env.step(np.array([0, np.nan, 0, 0, 0, 0, 0], np.float32))
    with pytest.raises(ValueError):
        env.step(np.zeros(6))
    p0 = env.proprio()
    env.step(np.array([5.0, 0, 0, 0, 0, 0, -1]))           # clipped to 1 -> 2 cm
    p1 = env.proprio()
    env.reset(init_state=0)
    env.step(np.array([1.0, 0, 0, 0, 0, 0, -1]))
    p2 = env.proprio()
    assert np.allclose(p1, p2, atol=1e-6)
    assert 0.012 < p1[0] - p0[0] < 0.025


def _project(env, pos):
    import mujoco
    m, d = env.model, env.data
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
    R = d.cam_xmat[cam].reshape(3, 3)
    v = R.T @ (np.asarray(pos) - d.cam_xpos[cam])
    h = env.image_size
    f = (h / 2) / np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    return h / 2 - f * v[1] / -v[2], h / 2 + f * v[0] / -v[2]      # (row, col)


def test_render_shows_objects_where_they_are():
    env = V.make("tabletop_goal/put_red_cube_on_plate", image_size=128)
    for k in range(3):
        img = env.reset(init_state=k)["image"].astype(int)
        red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
        assert red.sum() > 15, "the red cube must be visible"
        rows, cols = np.nonzero(red)
        pos, _ = env.object_pose("red_cube")
        r, c = _project(env, pos)
        assert abs(rows.mean() - r) < 8 and abs(cols.mean() - c) < 8
        blue = (img[..., 2] > 150) & (img[..., 0] < 80) & (img[..., 1] < 120)
        rows, cols = np.nonzero(blue)
        r, c = _project(env, env.object_pose("blue_can")[0])
        assert blue.sum() > 15 and abs(rows.mean() - r) < 10 and abs(cols.mean() - c) < 10
    # upright and not mirrored: farther objects are higher in the picture, +y ("left") is left
    env = V.make("tabletop_spatial/pick_left_bowl_to_plate", image_size=128)
    env.reset(init_state=0)
    rl, cl = _project(env, env.object_pose("bowl_1")[0])
    rr, cr = _project(env, env.object_pose("bowl_0")[0])
    assert cl < cr
    img = env.render().astype(int)
    for r, c in ((rl, cl), (rr, cr)):  # black bowls (with a lighter inner disc) around the projections
        win = img[int(r) - 4:int(r) + 5, int(c) - 4:int(c) + 5].max(axis=2)
        assert (win < 50).sum() >= 5
    far = img[max(0, int(rl) - 12), int(cl)].max()  # the table behind the bowl is bright
    assert far > 80
    rt, ct = _project(env, [0.25, 0, 0])
    rn, cn = _project(env, [-0.1, 0, 0])
    assert rt < rn


def test_wrist_camera():
    env = V.make("tabletop_goal/put_red_cube_on_plate", image_size=64, wrist_camera=True)
    obs = env.reset(init_state=0)
    assert obs["wrist_image"].shape == (64, 64, 3) and obs["wrist_image"].dtype == np.uint8
    assert obs["wrist_image"].tobytes() != obs["image"].tobytes()


def _run_expert(env, ex, k):
    env.reset(init_state=k)
    ex.reset(env)
    acts, info = [], {}
    while True:
        a = ex.act(env)
        assert a.dtype == np.float32 and a.shape == (7,)
        acts.append(a)
        _o, r, term, trunc, info = env.step(a)
        if term or trunc:
            return info, np.array(acts), r


def test_experts_succeed_on_a_sample():
    results = []
    for i, name in enumerate(ALL):
        env = V.make(name, image_size=64)
        ex = V.make_expert(name)
        for k in ((i * 7) % 50, (i * 13 + 3) % 50):
            info, acts, r = _run_expert(env, ex, k)
            results.append(info["success"])
            if info["success"]:
                assert r == 1.0 and info["step"] <= env.max_steps
                # gripper events = steps where the commanded gripper flips (starts open)
                closed = acts[:, 6] > 0
                prev = np.concatenate([[False], closed[:-1]])
                assert info["gripper_events"] == list(np.nonzero(closed != prev)[0])
                assert len(info["gripper_events"]) >= 1
        env.close()
    assert np.mean(results) >= 0.95, f"{np.mean(results):.3f}"


def test_expert_waits_on_the_fingers_not_on_a_counter():
    # A one-frame policy cannot count steps: the expert must not label two frames that look the
    # same (gripper shut around the object, arm still) once "hold still" and once "lift". So
    # the first observation after the close command whose fingers are shut is already a lift,
    # and the first after the open command whose fingers are open already retreats.
    from vla_rl_envs.scene import FINGER_OPEN
    for name in ("tabletop_goal/lift_blue_can", "tabletop_goal/put_red_cube_on_plate"):
        env = V.make(name, image_size=32)
        ex = V.make_expert(name)
        for k in range(3):
            env.reset(init_state=k)
            ex.reset(env)
            frames = []
            while True:
                a = ex.act(env)
                frames.append((env.proprio()[6:8].copy(), a.copy()))
                _o, _r, term, trunc, _info = env.step(a)
                if term or trunc:
                    break
            assert term, f"{name} init state {k} failed"
            closing = [t for t in range(1, len(frames)) if frames[t][1][6] > 0 and frames[t - 1][1][6] <= 0]
            assert closing, name
            t = closing[0] + 1
            while frames[t][0].max() >= 0.8 * FINGER_OPEN:   # fingers still open: hold still
                assert np.all(frames[t][1][:3] == 0), (name, k, t, frames[t])
                t += 1
            assert frames[t][1][2] > 0, f"{name} {k}: fingers shut at step {t}, yet no lift: {frames[t]}"
            opening = [t for t in range(1, len(frames)) if frames[t][1][6] < 0 and frames[t - 1][1][6] > 0]
            for t in opening:
                if t + 1 < len(frames) and frames[t + 1][0].min() > 0.8 * FINGER_OPEN:
                    assert frames[t + 1][1][2] > 0, f"{name} {k}: fingers open at {t + 1}, no retreat"
        env.close()


def test_noisy_expert_mostly_succeeds():
    name = "tabletop_object/pick_red_cube_to_basket"
    env = V.make(name, image_size=64)
    ex = V.make_expert(name, noise_std=0.1, seed=1, jitter_std=0.003)
    res = [_run_expert(env, ex, k)[0]["success"] for k in range(6)]
    assert np.mean(res) >= 0.8


def test_gymnasium_registration():
    import gymnasium as gym
    gid = V.gym_id("tabletop_goal/put_red_cube_on_plate")
    assert re.fullmatch(r"vla_rl_envs/tabletop_goal-put_red_cube_on_plate-v0", gid)
    env = gym.make(gid, image_size=64)
    obs, info = env.reset(seed=0, options={"init_state": 3})
    assert env.observation_space.contains(obs)
    obs2, r, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs2) and "success" in info
    direct = V.make("tabletop_goal/put_red_cube_on_plate", image_size=64).reset(init_state=3)
    assert direct["image"].tobytes() == obs["image"].tobytes()
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    assert a["image"].tobytes() == b["image"].tobytes()
    env.close()
    assert sum(1 for k in gym.registry if k.startswith("vla_rl_envs/")) == 40


def test_success_false_at_every_fixed_init_state():
    for name in ALL:
        env = V.make(name, image_size=64)
        for k in range(NUM_FIXED_INIT_STATES):
            env.reset(init_state=k)
            assert not any(env.goal_status()), (name, k)
        env.close()
