import importlib.util
import os

import numpy as np

import vla_rl_envs as V
from vla_rl_envs.env import TabletopEnv

_spec = importlib.util.spec_from_file_location(
    "failure_modes", os.path.join(os.path.dirname(__file__), "..", "scripts", "failure_modes.py"))
failure_modes = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(failure_modes)

TASK = "tabletop_goal/lift_blue_can"


def _episode(freeze_at_close: bool, close: bool = True):
    """The expert's actions from init state 2; from its close command on either the expert's own
    (it lifts) or no motion with the gripper shut (a frozen policy)."""
    env, ex = V.make(TASK, image_size=32), V.make_expert(TASK)
    env.reset(init_state=2)
    ex.reset(env)
    actions, closed_at = [], None
    while len(actions) < env.max_steps:
        a = ex.act(env)
        if not close:
            a[6] = -1.0
        if closed_at is None and a[6] > 0:
            closed_at = len(actions)
        if freeze_at_close and closed_at is not None and len(actions) > closed_at:
            a = np.array([0, 0, 0, 0, 0, 0, 1], dtype=np.float32)
        actions.append(a)
        _o, _r, term, _t, _i = env.step(a)
        if term:
            break
    env.close()
    events = [] if closed_at is None else [closed_at]
    return {"actions": np.stack(actions), "gripper_events": np.asarray(events, dtype=np.int64)}


def test_failures_are_sorted_by_what_the_replay_shows():
    env = TabletopEnv(TASK, image_size=32)
    meta = {"init_state": "2"}

    def classify(episode, success=False):
        return failure_modes.classify(failure_modes.replay(env, episode, meta), episode, success)

    assert classify(_episode(freeze_at_close=True)) == "froze holding"
    assert classify(_episode(False, close=False)) == "never closed"
    moved_on = _episode(freeze_at_close=False)
    assert classify(moved_on) == "other"
    assert classify(moved_on, success=True) == "success"
    env.close()


def test_the_replay_measures_how_close_an_episode_came():
    env = TabletopEnv(TASK, image_size=32)
    meta = {"init_state": "2"}

    def measure(episode):
        return failure_modes.measure(failure_modes.replay(env, episode, meta))

    lifted = measure(_episode(freeze_at_close=False))
    assert lifted["close_distance_cm"] < 3.0 and lifted["max_lift_cm"] >= 8.0, lifted
    frozen = measure(_episode(freeze_at_close=True))
    assert frozen["close_distance_cm"] < 3.0 and frozen["max_lift_cm"] < 1.0, frozen
    never = measure(_episode(False, close=False))
    assert never["close_distance_cm"] is None and never["min_grip_distance_cm"] < 3.0, never
    env.close()
