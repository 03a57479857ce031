"""Gymnasium wrapper over TabletopEnv. Ids: ``vla_rl_envs/<suite>-<task_short_name>-v0``, e.g.
``gymnasium.make("vla_rl_envs/tabletop_goal-put_red_cube_on_plate-v0", image_size=128)``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .env import PROPRIO_DIM, TabletopEnv
from .tasks import ALL_TASKS, get_task


def gym_id(name: str) -> str:
    t = get_task(name)
    return f"vla_rl_envs/{t.suite}-{t.short}-v0"


def observation_space(image_size: int, wrist_camera: bool) -> spaces.Dict:
    """The observation space every env of the package shares (built-in and LIBERO)."""
    img = spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
    d = {"image": img, "proprio": spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), dtype=np.float32)}
    if wrist_camera:
        d["wrist_image"] = spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
    return spaces.Dict(d)


class TabletopGymEnv(gym.Env):
    """reset(seed=s, options={"init_state": k}) -> fixed init state k (0..49); without options
    the init state is random from `seed`. Info carries "success", "step", "instruction"."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, task: str, image_size: int = 128, wrist_camera: bool = False, render_mode=None):
        self.env = TabletopEnv(get_task(task), image_size=image_size, wrist_camera=wrist_camera)
        self.render_mode = render_mode
        self.observation_space = observation_space(image_size, wrist_camera)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
        self.instruction = self.env.instruction
        self._rand = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if options.get("init_state") is not None:
            obs = self.env.reset(init_state=int(options["init_state"]))
        else:
            s = int(self.np_random.integers(0, 2**31 - 1))
            obs = self.env.reset(init_state=None, seed=s)
        return obs, {"success": False, "step": 0, "instruction": self.instruction}

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        info["instruction"] = self.instruction
        return obs, r, term, trunc, info

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


def register_gym_envs():
    for t in ALL_TASKS:
        gid = f"vla_rl_envs/{t.suite}-{t.short}-v0"
        if gid not in gym.registry:
            gym.register(id=gid, entry_point="vla_rl_envs.gym_env:TabletopGymEnv",
                         kwargs={"task": t.name}, max_episode_steps=None)
