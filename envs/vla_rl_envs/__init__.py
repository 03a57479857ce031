"""vla-rl environments: the built-in procedurally generated MuJoCo tabletop suite and, once
`make libero` has set it up, the real LIBERO benchmark (vla_rl_envs.libero; see envs/README.md).

    import vla_rl_envs
    vla_rl_envs.suites()                       # suite -> task names ("tabletop_40" = all 40;
                                               # plus libero_* and libero_40 when set up)
    env = vla_rl_envs.make("tabletop_goal/put_red_cube_on_plate", image_size=128)
    obs = env.reset(init_state=0)
    obs, reward, terminated, truncated, info = env.step(action)
    expert = vla_rl_envs.make_expert(env.name); expert.reset(env); action = expert.act(env)
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# Mesa's llvmpipe (the software EGL renderer here) rasterises in one extra thread per core by
# default. A 64-128 px frame gains nothing from them, and they preempt whatever else runs on
# those cores (the policy, in a vectorised rollout): 0 rasterises in the rendering thread.
_os.environ.setdefault("LP_NUM_THREADS", "0")

from .tasks import get_task as _get_task, suites as _tabletop_suites  # noqa: E402
from .env import NUM_FIXED_INIT_STATES, PROPRIO_DIM, TabletopEnv  # noqa: E402
from .expert import ScriptedExpert, make_expert  # noqa: E402
from .gym_env import gym_id as _tabletop_gym_id, register_gym_envs  # noqa: E402
from . import libero  # noqa: E402  (cheap: imports LIBERO itself only when a LIBERO task is used)

__all__ = ["suites", "task_info", "make", "make_expert", "TabletopEnv", "ScriptedExpert", "gym_id",
           "register_gym_envs", "NUM_FIXED_INIT_STATES", "PROPRIO_DIM"]


def _is_libero(name: str) -> bool:
    return name.startswith("libero")


def _libero_ready() -> None:
    """Raises RuntimeError "LIBERO is not set up (...): run `make libero`" when it is not."""
    ok, why = libero.available()
    if not ok:
        raise RuntimeError(why)


def suites() -> dict[str, list[str]]:
    """Suite -> task names: the built-in tabletop suites, plus LIBERO's (libero_spatial,
    libero_object, libero_goal, libero_10, libero_90, libero_40) when `make libero` was run."""
    out = _tabletop_suites()
    if libero.available()[0]:
        out.update(libero.suites())
    return out


def task_info(name: str) -> dict:
    if _is_libero(name):
        _libero_ready()
        return libero.task_info(name)
    t = _get_task(name)
    return {"name": t.name, "suite": t.suite, "instruction": t.instruction, "max_steps": int(t.max_steps)}


def make(name: str, image_size: int = 128, wrist_camera: bool = False, libero_protocol: str | None = None):
    """Unknown name -> ValueError listing the valid task names; a LIBERO name without `make libero`
    -> RuntimeError saying so. Returns a TabletopEnv or a libero.LiberoEnv (same interface).
    libero_protocol: how a LIBERO task's frame becomes the image (libero.PROTOCOLS; None: "openvla");
    built-in tasks ignore it."""
    if _is_libero(name):
        _libero_ready()
        return libero.make(name, image_size=image_size, wrist_camera=wrist_camera,
                           protocol=libero_protocol or libero.DEFAULT_PROTOCOL)
    return TabletopEnv(_get_task(name), image_size=image_size, wrist_camera=wrist_camera)


def gym_id(name: str) -> str:
    """The gymnasium id of a task (LIBERO ids are registered on first use)."""
    if _is_libero(name):
        _libero_ready()
        return libero.gym_id(name)
    return _tabletop_gym_id(name)


register_gym_envs()
