"""vla-rl environments: the built-in procedurally generated MuJoCo tabletop suite (see envs/README.md).

    import vla_rl_envs
    vla_rl_envs.suites()                       # suite -> task names ("tabletop_40" = all 40)
    env = vla_rl_envs.make("tabletop_goal/put_red_cube_on_plate", image_size=128)
    obs = env.reset(init_state=0)
    obs, reward, terminated, truncated, info = env.step(action)
    expert = vla_rl_envs.make_expert(env.name); expert.reset(env); action = expert.act(env)
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from .tasks import get_task as _get_task, suites  # noqa: E402
from .env import NUM_FIXED_INIT_STATES, PROPRIO_DIM, TabletopEnv  # noqa: E402
from .expert import ScriptedExpert, make_expert  # noqa: E402
from .gym_env import gym_id, register_gym_envs  # noqa: E402

__all__ = ["suites", "task_info", "make", "make_expert", "TabletopEnv", "ScriptedExpert", "gym_id",
           "register_gym_envs", "NUM_FIXED_INIT_STATES", "PROPRIO_DIM"]


def task_info(name: str) -> dict:
    t = _get_task(name)
    return {"name": t.name, "suite": t.suite, "instruction": t.instruction, "max_steps": int(t.max_steps)}


def make(name: str, image_size: int = 128, wrist_camera: bool = False) -> TabletopEnv:
    """Unknown name -> ValueError listing the valid task names."""
    return TabletopEnv(_get_task(name), image_size=image_size, wrist_camera=wrist_camera)


register_gym_envs()
