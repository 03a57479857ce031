"""Adapter for the real LIBERO benchmark (libero 0.1.1 + robosuite 1.4.0), with the same interface
as the built-in tabletop suite so the Rust engine drives either one unchanged (envs/README.md,
"Real LIBERO"). LIBERO itself is installed outside git by `make libero` (scripts/setup_libero.sh).

    from vla_rl_envs import libero
    libero.available()                      # (True, where) or (False, "... run `make libero`")
    libero.suites()                         # libero_spatial/object/goal/10/90 + libero_40
    env = libero.make("libero_spatial/<bddl name>", image_size=224)
    obs = env.reset(init_state=0)           # then the 10 no-op settle steps
    obs, reward, terminated, truncated, info = env.step(action)

Importing this module is cheap and never imports LIBERO; the first call that needs it does.
Create environments in fresh processes (spawn/exec), never by forking one that already holds an
EGL context.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__all__ = ["available", "suites", "task_info", "make", "bddl_path", "init_states", "gym_id", "LiberoEnv",
           "LiberoGymEnv", "SUITE_NAMES", "MAX_STEPS", "NUM_SETTLE_STEPS", "SETTLE_ACTION", "PROPRIO_DIM", "FIX",
           "PROTOCOLS", "DEFAULT_PROTOCOL"]

FIX = "run `make libero`"
SUITE_NAMES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
#: Episode limits of the OpenVLA / VLA-RL LIBERO evaluation (policy steps, settle steps excluded).
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
             "libero_90": 400}
#: After every reset the objects settle for this many steps of SETTLE_ACTION (arm still, gripper open).
NUM_SETTLE_STEPS = 10
SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
PROPRIO_DIM = 8
#: How the agent-view frame becomes the policy's image (envs/README.md, "Evaluation protocol"):
#: "openvla" = OpenVLA's run_libero_eval.py (render 256, turn 180 degrees, JPEG round trip,
#: lanczos3 to image_size), "openvla_center_crop" = the same plus its 0.9-area center crop
#: (checkpoints fine-tuned with image augmentation), "native" = rendered at image_size, turned only.
PROTOCOLS = ("openvla", "openvla_center_crop", "native")
DEFAULT_PROTOCOL = "openvla"
_KNOWN_ASSETS = ("scenes/libero_kitchen_tabletop_base_style.xml",
                 "stable_scanned_objects/akita_black_bowl/akita_black_bowl.xml",
                 "textures/martin_novak_wood_table.png")


# --- locating the installation -------------------------------------------------------------------
def _locate() -> tuple[dict | None, str]:
    """Paths of the installation made by scripts/setup_libero.sh, or (None, what is missing)."""
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        return None, "the `libero` package is not importable"
    pkg = Path(list(spec.submodule_search_locations)[0])
    site = pkg.parent
    env_dir = site.parent
    paths = {"site": site, "env_dir": env_dir, "bench": pkg / "libero",
             "config_dir": env_dir / "config", "assets": pkg / "libero" / "assets"}
    if not (env_dir / ".complete").is_file():
        return None, f"the LIBERO install at {env_dir} is incomplete"
    for mod in ("robosuite", "bddl", "numba", "cv2", "simplejpeg"):
        if importlib.util.find_spec(mod) is None:
            return None, f"the `{mod}` package is not importable"
    if not (paths["config_dir"] / "config.yaml").is_file():
        return None, f"LIBERO's config {paths['config_dir'] / 'config.yaml'} is missing"
    assets = paths["assets"]
    if not (assets / ".complete").is_file() or not all((assets / p).is_file() for p in _KNOWN_ASSETS):
        return None, f"LIBERO's scene assets are missing at {assets}"
    return paths, str(env_dir)


def available() -> tuple[bool, str]:
    """(True, install folder) when LIBERO's packages, config and assets are in place; else
    (False, reason ending with the fix: "run `make libero`"). Imports nothing heavy."""
    paths, why = _locate()
    if paths is None:
        return False, f"LIBERO is not set up ({why}): {FIX}"
    return True, why


_PATHS: dict | None = None


def _ensure() -> dict:
    """Import LIBERO with its config pointed at ours (libero calls input() without one)."""
    global _PATHS
    if _PATHS is None:
        paths, why = _locate()
        if paths is None:
            raise RuntimeError(f"LIBERO is not set up ({why}): {FIX}")
        cfg = os.environ.get("LIBERO_CONFIG_PATH")
        if not cfg or not os.path.isfile(os.path.join(cfg, "config.yaml")):
            os.environ["LIBERO_CONFIG_PATH"] = str(paths["config_dir"])
        import libero.libero as ll
        ll._assets_path_cache = str(paths["assets"].resolve())  # never the model-hub download
        _PATHS = paths
    return _PATHS


# --- the task list (the benchmark's own task maps, cached per install) ------------------------------
_BENCH: dict = {}
_TASKS: dict[str, dict] | None = None
_TASKS_CACHE_VERSION = 1


def _benchmark(suite: str):
    """libero's Benchmark object of `suite` (imports torch: only to build the task cache)."""
    if suite not in _BENCH:
        _ensure()
        import contextlib
        import sys
        from libero.libero import benchmark
        with contextlib.redirect_stdout(sys.stderr):  # it prints "[info] using task orders ..."
            _BENCH[suite] = benchmark.get_benchmark_dict()[suite]()
    return _BENCH[suite]


def _tasks_from_benchmark() -> dict[str, dict]:
    out = {}
    for suite in SUITE_NAMES:
        b = _benchmark(suite)
        for i in range(b.n_tasks):
            t = b.get_task(i)
            out[f"{suite}/{t.name}"] = {"suite": suite, "index": i, "language": t.language,
                                        "problem_folder": t.problem_folder, "bddl_file": t.bddl_file,
                                        "init_states_file": t.init_states_file}
    return out


def _tasks() -> dict[str, dict]:
    """Task name -> the benchmark's Task fields, in the benchmark's order. Listed once from
    libero.libero.benchmark (which imports torch, ~2 s) and cached as tasks.json in the install
    folder, so listing tasks and creating envs never import torch afterwards."""
    global _TASKS
    if _TASKS is None:
        import json
        paths = _ensure()
        cache = paths["env_dir"] / "tasks.json"
        try:
            data = json.loads(cache.read_text())
            if data.get("version") != _TASKS_CACHE_VERSION:
                raise ValueError("old cache")
            _TASKS = data["tasks"]
        except (OSError, ValueError, KeyError):
            _TASKS = _tasks_from_benchmark()
            tmp = cache.with_name(f"tasks.json.{os.getpid()}.tmp")
            try:
                tmp.write_text(json.dumps({"version": _TASKS_CACHE_VERSION, "tasks": _TASKS}, indent=1))
                os.replace(tmp, cache)
            except OSError:
                pass  # read-only install: list from the benchmark every time
    return _TASKS


def suites() -> dict[str, list[str]]:
    """Suite -> task names "<suite>/<bddl name>" in the benchmark's order; "libero_40" = the first
    four suites (spatial, object, goal, 10), each task keeping its own suite prefix."""
    t = _tasks()
    out = {s: [n for n, v in t.items() if v["suite"] == s] for s in SUITE_NAMES}
    out["libero_40"] = [n for s in SUITE_NAMES[:4] for n in out[s]]
    return out


def _lookup(name: str) -> dict:
    t = _tasks()
    if name in t:
        return t[name]
    import difflib
    suite = name.split("/", 1)[0]
    if suite in SUITE_NAMES:
        valid = [n for n, v in t.items() if v["suite"] == suite]
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown LIBERO task {name!r}{hint}; valid names in {suite}: {', '.join(valid)}")
    raise ValueError(f"unknown LIBERO task {name!r}; valid names are '<suite>/<bddl name>' with suite one of "
                     f"{', '.join(SUITE_NAMES)} (libero_40 = the first four), e.g. {next(iter(t))!r}; "
                     f"`vla-rl envs list` or vla_rl_envs.libero.suites() lists all {len(t)}")


def task_info(name: str) -> dict:
    """{"name", "suite", "instruction" (the benchmark's task language), "max_steps"}."""
    v = _lookup(name)
    return {"name": name, "suite": v["suite"], "instruction": v["language"], "max_steps": MAX_STEPS[v["suite"]]}


def make(name: str, image_size: int = 224, wrist_camera: bool = False, hard_reset: bool = True,
         protocol: str = DEFAULT_PROTOCOL) -> "LiberoEnv":
    """Unknown name -> ValueError listing the valid names. hard_reset, protocol: see LiberoEnv."""
    return LiberoEnv(name, image_size=image_size, wrist_camera=wrist_camera, hard_reset=hard_reset,
                     protocol=protocol)


def bddl_path(name: str) -> str:
    """The task's bddl file (for building libero's own OffScreenRenderEnv directly)."""
    v = _lookup(name)
    from libero.libero import get_libero_path
    return os.path.join(get_libero_path("bddl_files"), v["problem_folder"], v["bddl_file"])


class _InitStateUnpickler:
    """The .pruned_init files are torch zip archives whose pickle holds one plain numpy array (no
    tensor storage); read them without torch, allowing only numpy's array reconstruction."""
    ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")}

    @classmethod
    def load(cls, path: str):
        import io
        import pickle
        import zipfile

        class U(pickle.Unpickler):
            def find_class(self, module, name):
                if (module, name) not in cls.ALLOWED:
                    raise pickle.UnpicklingError(f"{module}.{name}")
                if module.startswith("numpy") and module.endswith("multiarray"):
                    try:  # the same function under numpy 2 (numpy._core) and 1 (numpy.core)
                        from numpy._core import multiarray
                    except ImportError:
                        from numpy.core import multiarray
                    return getattr(multiarray, name)
                return super().find_class(module, name)

            def persistent_load(self, pid):
                raise pickle.UnpicklingError("holds a tensor storage")

        with zipfile.ZipFile(path) as z:
            [member] = [n for n in z.namelist() if n.endswith("/data.pkl")]
            return U(io.BytesIO(z.read(member))).load()


def init_states(name: str) -> np.ndarray:
    """The benchmark's own init states of the task (float64 [50, state_dim]), read from the same
    file as libero's Benchmark.get_task_init_states (torch.load there; torch only as a fallback here)."""
    v = _lookup(name)
    from libero.libero import get_libero_path
    path = os.path.join(get_libero_path("init_states"), v["problem_folder"], v["init_states_file"])
    try:
        states = _InitStateUnpickler.load(path)
    except Exception:  # noqa: BLE001 - any other layout: libero's own loader
        import torch
        states = torch.load(path, weights_only=False)
    return np.asarray(states, dtype=np.float64)


# --- the environment -----------------------------------------------------------------------------
class LiberoEnv:
    """One LIBERO task in libero's OffScreenRenderEnv (OSC_POSE controller, 20 Hz, Panda).

    Actions: float [7] in LIBERO's convention: [dx, dy, dz, droll, dpitch, dyaw] end-effector deltas
    in [-1, 1] (the controller clips and scales them) and gripper -1 = open, +1 = close.

    hard_reset=True (default, what libero and OpenVLA's evaluation use) rebuilds the model on every
    reset (~2.8 s). hard_reset=False keeps model and renderer (~0.5 s) and gives the same first
    episode, but later episodes drift from a hard reset by a few pixel levels after the settle steps
    (solver warm-start and controller state carry over), so it is opt-in.

    protocol (one of PROTOCOLS): "openvla" (default) renders at 256 and gives the image OpenVLA's
    LIBERO evaluation feeds the policy, at image_size (224 is OpenVLA's); "openvla_center_crop"
    adds its center crop; "native" renders at image_size and only turns the frame.
    """

    def __init__(self, name: str, image_size: int = 224, wrist_camera: bool = False,
                 hard_reset: bool = True, protocol: str = DEFAULT_PROTOCOL):
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        v = _lookup(name)
        suite = v["suite"]
        _ensure()
        from libero.libero.envs import OffScreenRenderEnv

        self.name, self.suite, self.task_index = name, suite, int(v["index"])
        self.instruction = v["language"]
        self.max_steps = MAX_STEPS[suite]
        self.image_size = int(image_size)
        self.wrist_camera = bool(wrist_camera)
        self.protocol = protocol
        from . import openvla_image
        render = self.image_size if protocol == "native" else openvla_image.RENDER_SIZE
        self._init_states = init_states(name)
        cams = ["agentview"] + (["robot0_eye_in_hand"] if wrist_camera else [])
        # ignore_done=True: robosuite's own horizon would raise; episode limits are ours (truncated).
        self._env = OffScreenRenderEnv(bddl_file_name=bddl_path(name), camera_names=cams,
                                       camera_heights=render, camera_widths=render,
                                       hard_reset=bool(hard_reset), ignore_done=True)
        self.hard_reset = bool(hard_reset)
        self._step = 0
        self._raw = None
        self.init_state: int | None = None

    @property
    def num_init_states(self) -> int:
        return int(len(self._init_states))

    def reset(self, init_state: int | None = 0, seed: int | None = None) -> dict:
        """init_state=k: the benchmark's k-th init state; None: one drawn from `seed`. Then the
        10 no-op settle steps (not counted in `step`)."""
        n = self.num_init_states
        if init_state is None:
            k = int(np.random.default_rng(seed).integers(n))
        else:
            k = int(init_state)
            if not 0 <= k < n:
                raise ValueError(f"init_state must be in 0..{n - 1} (or None), got {init_state}")
        self.init_state = k
        # libero's reset samples a placement from numpy's global RNG, and the init state does not
        # cover all of what is drawn (the picture right after set_init_state depends on it), so
        # seed it as OpenVLA's evaluation does (env.seed(0) = np.random.seed(0)) before every reset:
        # the same init state then always gives the same scene, that of a first episode upstream.
        self._env.seed(0)
        self._env.reset()
        raw = self._env.set_init_state(self._init_states[k])
        settle = np.asarray(SETTLE_ACTION, dtype=np.float64)
        for _ in range(NUM_SETTLE_STEPS):
            raw, _r, _d, _i = self._env.step(settle)
        self._raw = raw
        self._step = 0
        return self._obs(raw)

    def step(self, action):
        from .env import check_action
        a = check_action(action)
        if self._raw is None:
            raise RuntimeError("call reset() before step()")
        raw, _r, done, _i = self._env.step(a)
        self._raw = raw
        self._step += 1
        success = bool(done)  # libero's step returns done = its own _check_success() (the bddl goal)
        truncated = (not success) and self._step >= self.max_steps
        info = {"success": success, "step": self._step}
        return self._obs(raw), (1.0 if success else 0.0), success, truncated, info

    def success(self) -> bool:
        return bool(self._env.check_success())

    @property
    def step_count(self) -> int:
        return self._step

    def _image(self, img: np.ndarray) -> np.ndarray:
        if self.protocol == "native":
            return np.ascontiguousarray(img[::-1, ::-1])  # upright, as OpenVLA's LIBERO path turns it
        from .openvla_image import libero_image
        return libero_image(img, size=self.image_size, crop=self.protocol == "openvla_center_crop")

    def _obs(self, raw: dict) -> dict:
        from robosuite.utils.transform_utils import quat2axisangle
        p = np.empty(PROPRIO_DIM, dtype=np.float32)
        p[:3] = raw["robot0_eef_pos"]
        p[3:6] = quat2axisangle(np.asarray(raw["robot0_eef_quat"], dtype=np.float64))  # xyzw
        p[6:8] = raw["robot0_gripper_qpos"]
        obs = {"image": self._image(raw["agentview_image"]), "proprio": p}
        if self.wrist_camera:
            obs["wrist_image"] = self._image(raw["robot0_eye_in_hand_image"])
        return obs

    def close(self):
        env, self._env = getattr(self, "_env", None), None
        if env is not None:
            env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- gymnasium -----------------------------------------------------------------------------------
def gym_id(name: str) -> str:
    """The gymnasium id of a LIBERO task (``vla_rl_envs/<suite>-<bddl name>-v0``), registered on
    first use, so ``gymnasium.make(libero.gym_id(name), image_size=224)`` works in any process."""
    v = _lookup(name)
    gid = f"vla_rl_envs/{v['suite']}-{name.split('/', 1)[1]}-v0"
    if gid not in gym.registry:
        gym.register(id=gid, entry_point="vla_rl_envs.libero:LiberoGymEnv", kwargs={"task": name},
                     max_episode_steps=None)
    return gid


class LiberoGymEnv(gym.Env):
    """reset(seed=s, options={"init_state": k}) -> the benchmark's init state k; without
    options the init state is drawn from `seed`. Info carries "success", "step", "instruction".

    The simulator (and its EGL context) is created on the first reset, not in __init__:
    gymnasium's AsyncVectorEnv builds a throwaway env in the parent just to read the spaces and
    then forks the workers, and a forked EGL/llvmpipe context deadlocks them."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str, image_size: int = 224, wrist_camera: bool = False,
                 hard_reset: bool = True, protocol: str = DEFAULT_PROTOCOL, render_mode=None):
        info = task_info(task)  # validates the name without building anything
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        self._kwargs = {"image_size": int(image_size), "wrist_camera": bool(wrist_camera),
                        "hard_reset": bool(hard_reset), "protocol": protocol}
        self.task, self.env = task, None
        self.render_mode = render_mode
        from .gym_env import observation_space
        self.observation_space = observation_space(image_size, wrist_camera)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
        self.instruction = info["instruction"]
        self.max_steps = info["max_steps"]
        self._last = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self.env is None:
            self.env = LiberoEnv(self.task, **self._kwargs)
        options = options or {}
        if options.get("init_state") is not None:
            obs = self.env.reset(init_state=int(options["init_state"]))
        else:
            obs = self.env.reset(init_state=None, seed=int(self.np_random.integers(0, 2**31 - 1)))
        self._last = obs
        return obs, {"success": False, "step": 0, "instruction": self.instruction}

    def step(self, action):
        if self.env is None:
            raise RuntimeError("call reset() before step()")
        obs, r, term, trunc, info = self.env.step(action)
        self._last = obs
        info["instruction"] = self.instruction
        return obs, r, term, trunc, info

    def render(self):
        return None if self._last is None else self._last["image"]

    def close(self):
        env, self.env = self.env, None
        if env is not None:
            env.close()
