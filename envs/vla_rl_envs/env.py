"""TabletopEnv: one task of the tabletop suite on MuJoCo, rendered offscreen (EGL)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import atexit  # noqa: E402
import weakref  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from . import scene as S  # noqa: E402
from .tasks import LIFT_HEIGHT, Task, get_task, sample_layout  # noqa: E402

POS_SCALE = 0.02      # metres per control step at |action| = 1
ROT_SCALE = 0.1       # radians per control step at |action| = 1
WORKSPACE_LO = np.array([-0.25, -0.32, S.GRIP_TIP + 0.004])
WORKSPACE_HI = np.array([0.28, 0.32, 0.32])
RP_LIMIT = 0.5        # |roll|, |pitch| limit (rad) around the top-down pose
HOME = np.array([-0.08, 0.0, 0.18])
NUM_FIXED_INIT_STATES = 50
PROPRIO_DIM = 8
SETTLE_STEPS = 5      # physics substeps run after placing objects at reset
RANDOM_SEED_OFFSET = 1_000_003


def euler_to_quat(r, p, y):
    """Extrinsic x-y-z (roll about world x, then pitch about world y, then yaw about world z)."""
    cr, sr = np.cos(r / 2), np.sin(r / 2)
    cp, sp = np.cos(p / 2), np.sin(p / 2)
    cy, sy = np.cos(y / 2), np.sin(y / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_yaw(q):
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


_LIVE_ENVS = weakref.WeakSet()
_ATEXIT = []


def _close_all():  # free the EGL contexts before mujoco's own atexit hook terminates EGL
    for e in list(_LIVE_ENVS):
        e.close()


def check_action(action) -> np.ndarray:
    """A 7-D action as float64, or ValueError naming the shape or the non-finite values."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (7,):
        raise ValueError(f"action must have 7 values [dx,dy,dz,droll,dpitch,dyaw,gripper], got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = [f"action[{i}]={v}" for i, v in enumerate(a) if not np.isfinite(v)]
        raise ValueError(f"non-finite action value(s): {', '.join(bad)} (action={a.tolist()})")
    return a


class TabletopEnv:
    """See envs/README.md for observation, action and success conventions."""

    def __init__(self, task: str | Task, image_size: int = 128, wrist_camera: bool = False):
        self.task = task if isinstance(task, Task) else get_task(task)
        self.image_size = int(image_size)
        self.wrist_camera = bool(wrist_camera)
        self.name = self.task.name
        self.instruction = self.task.instruction
        self.max_steps = int(self.task.max_steps)
        xml = S.build_mjcf(self.task.objects, self.task.fixtures, self.image_size, self.wrist_camera)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._renderer = mujoco.Renderer(m, self.image_size, self.image_size)
        _LIVE_ENVS.add(self)
        if not _ATEXIT:  # registered after mujoco.egl's hook, so it runs before it
            atexit.register(_close_all)
            _ATEXIT.append(True)
        for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                  mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG):
            self._renderer.scene.flags[f] = 0
        self._cam_agent = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
        self._cam_wrist = (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")
                           if self.wrist_camera else -1)
        self._obj = {}
        for o in self.task.objects:
            bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, o.name)
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, o.name + "_joint")
            gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, o.name)
            self._obj[o.name] = (o, bid, m.jnt_qposadr[jid], m.jnt_dofadr[jid], gid)
        self._fix = {f: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f) for f in self.task.fixtures}
        self._finger_geoms = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
                              for n in ("finger_left", "finger_right")}
        jl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "finger_left")
        jr = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "finger_right")
        self._finger_qadr = np.array([m.jnt_qposadr[jl], m.jnt_qposadr[jr]])
        jh = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hand_joint")
        self._hand_qadr = m.jnt_qposadr[jh]
        self._hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._grip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grip")
        self._mocap_pos = np.zeros(3)
        self._rpy = np.zeros(3)
        self._grip_closed = False
        self._step = 0
        self.gripper_events: list[int] = []
        self.layout: dict = {}
        self.init_state = None
        self.seed = None
        self.reset(init_state=0)

    # ------------------------------------------------------------------------------------------
    def init_layout(self, init_state: int | None = 0, seed: int | None = None) -> dict:
        if init_state is not None:
            k = int(init_state)
            if not 0 <= k < NUM_FIXED_INIT_STATES:
                raise ValueError(f"init_state must be in 0..{NUM_FIXED_INIT_STATES - 1} or None, got {init_state}")
            rng = np.random.default_rng([self.task.seed, k])
        else:
            s = 0 if seed is None else int(seed)
            rng = np.random.default_rng([self.task.seed, RANDOM_SEED_OFFSET, s])
        return sample_layout(self.task, rng)

    def reset(self, init_state: int | None = 0, seed: int | None = None) -> dict:
        """init_state=k (0..49): fixed init state k; init_state=None: a random state from `seed`."""
        m, d = self.model, self.data
        layout = self.init_layout(init_state, seed)
        self.layout, self.init_state, self.seed = layout, init_state, seed
        mujoco.mj_resetData(m, d)
        for f, bid in self._fix.items():
            x, y = layout[f]
            m.body_pos[bid] = (x, y, 0.0)
        for name, (o, _bid, qa, _da, _gid) in self._obj.items():
            x, y, yaw = layout[name]
            d.qpos[qa:qa + 3] = (x, y, o.half_height + 0.0005)
            d.qpos[qa + 3:qa + 7] = euler_to_quat(0, 0, yaw)
        d.qpos[self._finger_qadr] = S.FINGER_OPEN
        d.ctrl[:] = S.FINGER_OPEN
        self._mocap_pos[:] = HOME
        self._rpy[:] = 0.0
        d.mocap_pos[0] = HOME
        d.mocap_quat[0] = euler_to_quat(0, 0, 0)
        d.qpos[self._hand_qadr:self._hand_qadr + 3] = HOME
        d.qpos[self._hand_qadr + 3:self._hand_qadr + 7] = d.mocap_quat[0]
        self._grip_closed = False
        self._step = 0
        self.gripper_events = []
        mujoco.mj_step(m, d, nstep=SETTLE_STEPS)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        return self._obs()

    def step(self, action):
        a = np.clip(check_action(action), -1.0, 1.0)
        m, d = self.model, self.data
        start = self._mocap_pos.copy()
        target = np.clip(start + a[:3] * POS_SCALE, WORKSPACE_LO, WORKSPACE_HI)
        self._rpy += a[3:6] * ROT_SCALE
        self._rpy[:2] = np.clip(self._rpy[:2], -RP_LIMIT, RP_LIMIT)
        self._rpy[2] = np.clip(self._rpy[2], -np.pi, np.pi)
        d.mocap_quat[0] = euler_to_quat(*self._rpy)
        if a[6] != 0.0:
            closed = bool(a[6] > 0.0)
            if closed != self._grip_closed:
                self.gripper_events.append(self._step)
            self._grip_closed = closed
        d.ctrl[:] = 0.0 if self._grip_closed else S.FINGER_OPEN
        k = S.MOCAP_INTERP
        for i in range(1, k + 1):
            d.mocap_pos[0] = start + (target - start) * (i / k)
            mujoco.mj_step(m, d)
        mujoco.mj_step(m, d, nstep=S.SUBSTEPS - k)
        self._mocap_pos[:] = target
        self._step += 1
        success = self.success()
        terminated = success
        truncated = (not terminated) and self._step >= self.max_steps
        info = {"success": success, "step": self._step, "gripper_closed": self._grip_closed,
                "gripper_events": list(self.gripper_events)}
        return self._obs(), (1.0 if success else 0.0), terminated, truncated, info

    # ------------------------------------------------------------------------------------------
    def render(self, camera: str = "agentview") -> np.ndarray:
        cam = self._cam_agent if camera == "agentview" else self._cam_wrist
        if cam < 0:
            raise ValueError(f"camera {camera!r} is not enabled")
        self._renderer.update_scene(self.data, camera=cam)
        return self._renderer.render()

    def proprio(self) -> np.ndarray:
        """[ee_x, ee_y, ee_z, roll, pitch, yaw, finger_left, finger_right] (float32): the measured
        grip point (between the fingertips), the hand's extrinsic x-y-z Euler angles relative to the
        top-down pose, and the two finger joint openings (0 = closed, 0.045 = open, metres)."""
        p = np.empty(PROPRIO_DIM, dtype=np.float32)
        p[:3] = self.data.site_xpos[self._grip_site]
        R = self.data.xmat[self._hand_body]
        p[3] = np.arctan2(R[7], R[8])
        p[4] = -np.arcsin(np.clip(R[6], -1.0, 1.0))
        p[5] = np.arctan2(R[3], R[0])
        p[6:8] = self.data.qpos[self._finger_qadr]
        return p

    def _obs(self) -> dict:
        obs = {"image": self.render("agentview"), "proprio": self.proprio()}
        if self.wrist_camera:
            obs["wrist_image"] = self.render("wrist")
        return obs

    @property
    def step_count(self) -> int:
        return self._step

    @property
    def gripper_closed(self) -> bool:
        return self._grip_closed

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        _o, _bid, qa, _da, _gid = self._obj[name]
        return self.data.qpos[qa:qa + 3].copy(), self.data.qpos[qa + 3:qa + 7].copy()

    def fixture_pos(self, name: str) -> np.ndarray:
        return self.model.body_pos[self._fix[name]].copy()

    def privileged_state(self) -> dict:
        """Exact simulator state for experts: object poses (pos xyz, quat wxyz), fixture positions,
        end-effector pose and gripper."""
        out = {}
        for name in self._obj:
            pos, quat = self.object_pose(name)
            out[f"{name}_pos"] = pos
            out[f"{name}_quat"] = quat
        for f in self._fix:
            out[f"{f}_pos"] = self.fixture_pos(f)
        out["ee_pos"] = self.data.site_xpos[self._grip_site].copy()
        out["ee_target_pos"] = self._mocap_pos.copy()
        out["ee_target_rpy"] = self._rpy.copy()
        out["finger_qpos"] = self.data.qpos[self._finger_qadr].copy()
        out["gripper_closed"] = np.array(self._grip_closed)
        return out

    def scene_state(self) -> tuple[list[str], np.ndarray]:
        """The scene's object and fixture positions as one float32 vector and its column names
        (`<object>.x|y|z` in the task's object order, then `<fixture>.x|y`): what a vision stage
        learns to read from the image (envs/README.md, "Demonstrations")."""
        names, values = [], []
        for name in self._obj:
            pos, _quat = self.object_pose(name)
            names += [f"{name}.{c}" for c in "xyz"]
            values += list(pos)
        for f in self._fix:
            names += [f"{f}.x", f"{f}.y"]
            values += list(self.fixture_pos(f)[:2])
        return names, np.asarray(values, dtype=np.float32)

    # --- success ---------------------------------------------------------------------------------
    def _touched_by_fingers(self) -> set[int]:
        d = self.data
        out = set()
        fg = self._finger_geoms
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 in fg:
                out.add(c.geom2)
            elif c.geom2 in fg:
                out.add(c.geom1)
        return out

    def goal_status(self) -> list[bool]:
        touched = None
        res = []
        for rel, name, ref in self.task.goals:
            o, _bid, qa, _da, gid = self._obj[name]
            pos = self.data.qpos[qa:qa + 3]
            bottom = pos[2] - o.half_height
            if rel == "lift":
                res.append(bool(bottom > LIFT_HEIGHT))
                continue
            if rel == "on":
                c = self.fixture_pos("plate")
                ok = np.hypot(pos[0] - c[0], pos[1] - c[1]) < S.PLATE_R - 0.01 and \
                    abs(bottom - 2 * S.PLATE_H) < 0.012
            elif rel == "in":
                c = self.fixture_pos("basket")
                ok = abs(pos[0] - c[0]) < S.BASKET_IN[0] and abs(pos[1] - c[1]) < S.BASKET_IN[1] and \
                    bottom < 0.03
            elif rel == "stack":
                o2, _b2, qa2, _d2, _g2 = self._obj[ref]
                p2 = self.data.qpos[qa2:qa2 + 3]
                ok = np.hypot(pos[0] - p2[0], pos[1] - p2[1]) < 0.02 and \
                    abs(bottom - (p2[2] + o2.half_height)) < 0.012
            elif rel == "left_of":
                c = self.fixture_pos("plate")
                ok = 0.10 <= pos[1] - c[1] <= 0.22 and abs(pos[0] - c[0]) < 0.07 and abs(bottom) < 0.012
            else:
                raise ValueError(rel)
            if ok:
                if touched is None:
                    touched = self._touched_by_fingers()
                ok = gid not in touched
            res.append(bool(ok))
        return res

    def success(self) -> bool:
        return all(self.goal_status())

    def close(self):
        r = getattr(self, "_renderer", None)
        if r is not None:
            try:
                r.close()
            except Exception:
                pass
            self._renderer = None

    def __del__(self):
        self.close()
