"""The real-LIBERO adapter against libero's own OffScreenRenderEnv (same bddl, init state, actions).

Skipped (reason: "run `make libero`") only when LIBERO is not set up. ~95 s on 2 cores.
    MUJOCO_GL=egl .venv/bin/python -m pytest envs/tests/test_libero.py -q
"""

import importlib.util

import gymnasium as gym
import numpy as np
import pytest

import vla_rl_envs as V
from vla_rl_envs import libero
from vla_rl_envs.tasks import suites as tabletop_suites

SIZE = 128  # image size for the tests (the adapter's default is 224)
# libero_spatial is checked with the default protocol (OpenVLA's image: rendered at 256, then
# openvla_image.libero_image, whose steps test_openvla_image.py checks), the others with "native"
# (rendered at SIZE, turned only: pixel for pixel libero's own frame).
PROTOCOL = {suite: "openvla" if suite == "libero_spatial" else "native" for suite in libero.SUITE_NAMES}
# A few fixed actions in LIBERO's convention: arm deltas, gripper -1 open / +1 close. Exact in
# float32, which is what the Rust worker sends (the reference gets the same values as float64).
ACTIONS = np.array([
    [0.25, 0.0, -0.25, 0.0, 0.0, 0.125, -1.0],
    [0.0, 0.375, 0.0, 0.125, 0.0, 0.0, -1.0],
    [-0.25, 0.0, 0.25, 0.0, -0.125, 0.0, 1.0],
    [0.5, -0.5, -0.5, 0.0, 0.0, -0.25, 1.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
], dtype=np.float32)


@pytest.fixture(scope="module")
def ready():
    ok, why = libero.available()
    if not ok:
        pytest.skip(why)  # "LIBERO is not set up (...): run `make libero`"
    return True


def _hide_libero(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "libero" else real(n, *a))


def test_not_set_up_says_which_command_fixes_it(monkeypatch):
    """Without `make libero`: the registry is the built-in suite alone, and LIBERO names fail
    with the fix (runs whether or not LIBERO is set up)."""
    _hide_libero(monkeypatch)
    ok, why = libero.available()
    assert ok is False and why.endswith("run `make libero`") and "libero" in why
    assert V.suites() == tabletop_suites()
    for call in (lambda: V.make("libero_spatial/anything"), lambda: V.task_info("libero_10/anything"),
                 lambda: V.gym_id("libero_goal/anything")):
        with pytest.raises(RuntimeError, match="make libero"):
            call()
    assert V.task_info(V.suites()["tabletop_40"][0])["suite"].startswith("tabletop")


def test_available_when_set_up(ready):
    ok, where = libero.available()
    assert ok is True and isinstance(where, str) and where


def test_suites_and_task_info(ready):
    s = libero.suites()
    assert {k: len(v) for k, v in s.items()} == {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10,
                                                  "libero_10": 10, "libero_90": 90, "libero_40": 40}
    assert s["libero_40"] == s["libero_spatial"] + s["libero_object"] + s["libero_goal"] + s["libero_10"]
    # The registry serves both suites; the built-in one is unchanged.
    reg = V.suites()
    assert {k: reg[k] for k in tabletop_suites()} == tabletop_suites()
    assert {k: reg[k] for k in s} == s
    for suite, steps in libero.MAX_STEPS.items():
        name = s[suite][0]
        assert name.startswith(suite + "/")
        info = V.task_info(name)
        assert info == libero.task_info(name)
        assert info["name"] == name and info["suite"] == suite and info["max_steps"] == steps
        assert isinstance(info["instruction"], str) and info["instruction"]
    assert V.gym_id(s["libero_spatial"][0]) in gym.registry


def test_task_list_and_init_states_are_the_benchmarks(ready):
    """The cached task list and the torch-free init-state reader equal libero's Benchmark."""
    from libero.libero import benchmark
    assert libero._tasks() == libero._tasks_from_benchmark()
    bench = benchmark.get_benchmark_dict()
    for suite in libero.SUITE_NAMES:
        b = bench[suite]()
        for i in (0, b.n_tasks - 1):
            t = b.get_task(i)
            name = f"{suite}/{t.name}"
            assert libero.task_info(name)["instruction"] == t.language
            assert libero.bddl_path(name) == b.get_task_bddl_file_path(i)
            ref = np.asarray(b.get_task_init_states(i))
            got = libero.init_states(name)
            assert got.dtype == np.float64 and np.array_equal(got, ref) and len(got) == 50


def test_gym_wrapper_builds_the_simulator_lazily(ready):
    """gymnasium.make must not create the simulator (AsyncVectorEnv makes a throwaway env in the
    parent before forking, and a forked EGL context deadlocks the workers)."""
    name = libero.suites()["libero_object"][0]
    env = gym.make(V.gym_id(name), image_size=64)
    assert env.unwrapped.env is None
    assert env.observation_space["image"].shape == (64, 64, 3) and env.action_space.shape == (7,)
    assert env.unwrapped.instruction == libero.task_info(name)["instruction"]
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.zeros(7, np.float32))
    env.close()


def test_unknown_task_lists_valid_names(ready):
    s = libero.suites()
    with pytest.raises(ValueError) as e:
        V.make("libero_spatial/no_such_task")
    msg = str(e.value)
    assert "libero_spatial/no_such_task" in msg and all(n in msg for n in s["libero_spatial"])
    with pytest.raises(ValueError) as e:
        V.task_info("libero_nope/put_the_bowl_on_the_stove")
    for suite in libero.SUITE_NAMES:
        assert suite in str(e.value)
    with pytest.raises(ValueError):
        libero.task_info("tabletop_goal/put_red_cube_on_plate")


def _reference(name, protocol):
    """libero's own environment driven the way OpenVLA's LIBERO evaluation drives it
    (run_libero_eval.py: env.seed(0), reset, set_init_state, 10 wait steps; get_libero_image)."""
    from libero.libero.envs import OffScreenRenderEnv
    from vla_rl_envs.openvla_image import libero_image
    render = SIZE if protocol == "native" else 256

    def image(frame):
        turned = frame[::-1, ::-1].copy()
        return turned if protocol == "native" else libero_image(frame, SIZE, crop=protocol == "openvla_center_crop")

    env = OffScreenRenderEnv(bddl_file_name=libero.bddl_path(name), camera_names=["agentview"],
                             camera_heights=render, camera_widths=render)
    env.seed(0)
    env.reset()
    obs = env.set_init_state(libero.init_states(name)[0])
    for _ in range(libero.NUM_SETTLE_STEPS):
        obs, _r, _d, _i = env.step(list(libero.SETTLE_ACTION))
    images, dones = [image(obs["agentview_image"])], []
    eef = [obs["robot0_eef_pos"].copy()]
    for a in ACTIONS:
        obs, _r, done, _i = env.step(a.astype(np.float64))
        images.append(image(obs["agentview_image"]))
        eef.append(obs["robot0_eef_pos"].copy())
        assert bool(done) == bool(env.check_success())
        dones.append(bool(done))
    env.close()
    return images, dones, eef


@pytest.mark.parametrize("suite", list(libero.SUITE_NAMES))
def test_matches_libero_offscreen_env(ready, suite):
    name = libero.suites()[suite][0]
    # Through the registry, as the Rust worker makes it (libero_protocol=None: the default, openvla).
    protocol = PROTOCOL[suite]
    env = V.make(name, image_size=SIZE, libero_protocol=None if protocol == "openvla" else protocol)
    assert env.protocol == protocol
    assert isinstance(env, libero.LiberoEnv)
    assert env.name == name and env.max_steps == libero.MAX_STEPS[suite]
    assert env.instruction == libero.task_info(name)["instruction"]
    obs = env.reset(init_state=0, seed=3)  # the worker passes both; a fixed init state ignores seed
    images, successes, eef = [obs["image"]], [], [obs["proprio"][:3]]
    for t, a in enumerate(ACTIONS):
        obs, reward, terminated, truncated, info = env.step(a)
        assert info["step"] == t + 1 and reward == float(info["success"]) and terminated == info["success"]
        assert info["success"] == env.success() == bool(env._env.check_success())  # libero's own check
        assert truncated is False
        images.append(obs["image"])
        eef.append(obs["proprio"][:3])
        successes.append(info["success"])
    for im in images:
        assert im.shape == (SIZE, SIZE, 3) and im.dtype == np.uint8 and im.flags["C_CONTIGUOUS"]
    p = obs["proprio"]
    assert p.shape == (libero.PROPRIO_DIM,) and p.dtype == np.float32 and np.all(np.isfinite(p))
    assert "wrist_image" not in obs
    if suite == "libero_spatial":
        # A second reset of the same env gives the same picture (and the reference env, made fresh,
        # equals the first), i.e. reset(init_state=0) is reproducible.
        again = env.reset(init_state=0)["image"]
        assert np.array_equal(again, images[0])
        # init_state=None draws the state from the seed, deterministically.
        env.reset(init_state=None, seed=7)
        k = env.init_state
        env.reset(init_state=None, seed=7)
        assert env.init_state == k and 0 <= k < env.num_init_states
    env.close()

    ref_images, ref_dones, ref_eef = _reference(name, protocol)
    assert successes == ref_dones
    for t, (a, b) in enumerate(zip(images, ref_images)):
        d = np.abs(a.astype(int) - b.astype(int))
        # Same simulator, renderer, scene and image pipeline: the pixels are identical.
        assert d.max() == 0, f"{name} step {t}: max {d.max()}, differing {(d > 0).mean():.4f}"
    np.testing.assert_allclose(np.array(eef), np.array(ref_eef), atol=1e-5)
    # Not a blank frame: the scene is there.
    assert images[-1].std() > 10


def test_success_is_the_benchmarks_goal_check(ready):
    """Put the scene in a state where the bddl goal holds (libero_goal: the middle drawer open,
    i.e. its joint below -0.14) and check that the flag, reward and termination follow libero's
    check; then the episode limit: truncated exactly at max_steps without success."""
    name = "libero_goal/open_the_middle_drawer_of_the_cabinet"
    env = V.make(name, image_size=64)
    env.reset(init_state=0)
    noop = np.array(libero.SETTLE_ACTION, dtype=np.float32)
    _, reward, terminated, truncated, info = env.step(noop)
    assert (reward, terminated, truncated, info["success"]) == (0.0, False, False, False)
    sim = env._env.sim
    addr = sim.model.get_joint_qpos_addr("wooden_cabinet_1_middle_level")
    sim.data.qpos[addr] = -0.15
    sim.forward()
    _, reward, terminated, truncated, info = env.step(noop)
    assert env._env.check_success() is True
    assert (reward, terminated, truncated, info["success"]) == (1.0, True, False, True)
    # Closed again: no success; the step counter hits max_steps -> truncated (not terminated).
    sim.data.qpos[addr] = 0.0
    sim.forward()
    env._step = env.max_steps - 1
    _, reward, terminated, truncated, info = env.step(noop)
    assert (reward, terminated, truncated, info["success"]) == (0.0, False, True, False)
    assert info["step"] == env.max_steps
    env.close()
