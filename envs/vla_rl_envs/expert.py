"""Scripted experts: a waypoint state machine over the privileged state, one pick-and-place (or
pick-and-lift) per goal of the task: approach -> descend -> grasp -> lift -> move -> lower -> release
-> retreat."""

from __future__ import annotations

import numpy as np

from . import scene as S
from .env import POS_SCALE, ROT_SCALE, TabletopEnv, quat_yaw
from .tasks import get_task

HOVER = 0.045          # approach height above the grasp point
CARRY_BOTTOM = 0.075   # object bottom height while carrying (clears basket walls and objects)
PLACE_GAP = 0.008      # object bottom above the support surface when released
# Grasp and release wait on what the camera shows, the fingers' opening, not on a step counter: a
# policy that sees one frame cannot count steps, and a timed wait gives two identical frames two
# labels (hold still, lift), which made SFT policies freeze with the object in their fingers.
FINGERS_SHUT = 0.8     # grasp done once both fingers are below this fraction of fully open
FINGERS_OPEN = 0.8     # release done once both are above it
MAX_WAIT_STEPS = 6     # fallback when the fingers are blocked
BASKET_SLOTS = (-0.042, 0.042)   # x offsets inside the basket for the 1st / 2nd object
# Gripper noise (DART for the gripper): while reaching, a spurious close of a few steps. The labels
# stay the expert's (open), so the demos show what to do with the fingers shut on nothing away from
# the object: open them and go on. Without it, a policy that closes early has never seen that
# state and freezes there ("froze empty" in envs/scripts/failure_modes.py).
SPURIOUS_CLOSE_STEPS = (2, 5)    # its length, uniform on [2, 5] steps
SPURIOUS_CLOSE_MIN_DIST = 0.06   # only while the grip point is this far (horizontally) from the object
# Which motion dims `noise_std` perturbs. At noise 0.05 a rotation error is 0.3 degrees, invisible
# at 64 px, yet the label corrects it: "motion" makes the three rotation labels noise the
# policy cannot predict; "translation" leaves the rotation exact (labels 0 but for yaw alignment).
NOISE_DIMS = {"motion": np.ones(6), "translation": np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])}


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class ScriptedExpert:
    def __init__(self, task: str, noise_std: float = 0.0, seed: int = 0, jitter_std: float = 0.0,
                 gripper_noise: float = 0.0, noise_dims: str = "motion"):
        if noise_dims not in NOISE_DIMS:
            raise ValueError(f"noise_dims must be one of {sorted(NOISE_DIMS)}, got {noise_dims!r}")
        self.task = get_task(task)
        self.noise_std = float(noise_std)
        self.noise_dims = NOISE_DIMS[noise_dims]
        self.gripper_noise = float(gripper_noise)   # per reaching step: chance a spurious close starts
        self.spurious_close = 0                      # steps left of the current one
        self.jitter_std = float(jitter_std)
        self.rng = np.random.default_rng(seed)
        self.goal_idx = 0
        self.phase = "approach"
        self.count = 0
        self.done = False

    def reset(self, env: TabletopEnv):
        self.goal_idx = 0
        self.phase = "approach"
        self.count = 0
        self.done = False
        self.spurious_close = 0
        self._basket_used = 0
        self._start_goal(env)

    def _jit(self, n=2):
        if self.jitter_std <= 0:
            return np.zeros(n)
        return np.clip(self.rng.normal(0, self.jitter_std, n), -2 * self.jitter_std, 2 * self.jitter_std)

    def _start_goal(self, env):
        if self.goal_idx >= len(self.task.goals):
            self.done = True
            return
        rel, name, ref = self.task.goals[self.goal_idx]
        self.obj = env._obj[name][0]
        self.rel, self.name, self.ref = rel, name, ref
        self.grasp_jit = self._jit()
        self.place_jit = self._jit()
        self.phase = "approach"
        self.count = 0
        pos, quat = env.object_pose(name)
        sym = self.obj.yaw_symmetry
        cur = env._rpy[2]
        if sym > 0:
            yaw = quat_yaw(quat)
            k = np.round((cur - yaw) / sym)
            self.yaw_target = float(yaw + k * sym)
        else:
            self.yaw_target = float(cur)
        if rel == "in":
            self.slot = BASKET_SLOTS[self._basket_used % 2] if self._n_basket() > 1 else 0.0
            self._basket_used += 1

    def _n_basket(self):
        return sum(1 for g in self.task.goals if g[0] == "in")

    def _carry_bottom(self, env):
        """Object-bottom height while carrying: clears the basket walls and every other object."""
        h = CARRY_BOTTOM
        for name, (o, *_rest) in env._obj.items():
            if name != self.name:
                h = max(h, env.object_pose(name)[0][2] + o.half_height + 0.02)
        return h

    def _grasp_z(self, env, pos):
        return max(pos[2], S.GRIP_TIP + 0.006)

    def _dest(self, env):
        """(x, y, support surface z) for the current goal."""
        if self.rel == "on":
            c = env.fixture_pos("plate")
            return c[0], c[1], 2 * S.PLATE_H
        if self.rel == "in":
            c = env.fixture_pos("basket")
            return c[0] + self.slot, c[1], 0.006
        if self.rel == "stack":
            p, _ = env.object_pose(self.ref)
            o2 = env._obj[self.ref][0]
            return p[0], p[1], p[2] + o2.half_height
        if self.rel == "left_of":
            c = env.fixture_pos("plate")
            return c[0], c[1] + 0.155, 0.0
        raise ValueError(self.rel)

    @staticmethod
    def _fingers(env: TabletopEnv, opening: bool = False) -> float:
        """The wider (closing) or narrower (opening) of the two finger openings, metres."""
        f = env.proprio()[6:8]
        return float(f.min() if opening else f.max())

    def act(self, env: TabletopEnv) -> np.ndarray:
        ee = env._mocap_pos.copy()
        yaw = env._rpy[2]
        grip = -1.0
        target = ee.copy()
        yaw_t = self.yaw_target if not self.done else yaw
        if self.done:
            target = ee
            grip = -1.0
        else:
            pos, _ = env.object_pose(self.name)
            ph = self.phase
            if ph == "approach":
                gz = self._grasp_z(env, pos)
                target = np.array([pos[0] + self.grasp_jit[0], pos[1] + self.grasp_jit[1], gz + HOVER])
                # descend inside a 45-degree cone around the object so the fingers never sweep low
                # across the table (never climb above the current height either)
                dist = np.linalg.norm(target[:2] - ee[:2])
                target[2] = max(target[2], min(ee[2], target[2] + max(0.0, dist - 0.04)))
                if dist > 0.02:  # while travelling, keep the fingertips above nearby objects
                    for other, (o2, *_r) in env._obj.items():
                        if other == self.name:
                            continue
                        p2 = env.object_pose(other)[0]
                        if np.hypot(*(p2[:2] - ee[:2])) < S.FINGER_OPEN + 0.012 + o2.footprint + 0.015:
                            target[2] = max(target[2], p2[2] + o2.half_height + S.GRIP_TIP + 0.015)
                # (descend only with open fingers: after a spurious close they are still opening)
                if dist < 0.004 and abs(target[2] - ee[2]) < 0.01 \
                        and abs(_wrap(yaw_t - yaw)) < 0.03 \
                        and self._fingers(env, opening=True) > FINGERS_OPEN * S.FINGER_OPEN:
                    self.phase = "descend"
            if self.phase == "descend":
                gz = self._grasp_z(env, pos)
                target = np.array([pos[0] + self.grasp_jit[0], pos[1] + self.grasp_jit[1], gz])
                if abs(ee[2] - gz) < 0.002:
                    self.phase, self.count = "grasp", 0
            if self.phase == "grasp":
                target, grip = ee, 1.0
                self.count += 1
                if self._fingers(env) < FINGERS_SHUT * S.FINGER_OPEN or self.count > MAX_WAIT_STEPS:
                    self.phase = "lift"
                    self.offset = pos[:2] - ee[:2]
                    self.dz = pos[2] - self.obj.half_height - ee[2]   # object bottom relative to grip
            if self.phase == "lift":
                grip = 1.0
                carry_z = self._carry_bottom(env) - self.dz
                if self.rel == "lift":
                    carry_z = S.GRIP_TIP + 0.15
                target = np.array([ee[0], ee[1], carry_z])
                if self.rel != "lift" and (pos[2] - self.obj.half_height) > 0.03:
                    self.phase = "move"
            if self.phase == "move":
                grip = 1.0
                dx, dy, _ = self._dest(env)
                off = pos[:2] - ee[:2]
                carry_z = self._carry_bottom(env) - (pos[2] - self.obj.half_height - ee[2])
                target = np.array([dx - off[0] + self.place_jit[0], dy - off[1] + self.place_jit[1], carry_z])
                if np.linalg.norm(target[:2] - ee[:2]) < 0.004:
                    self.phase, self.count = "lower", 0
            if self.phase == "lower":
                grip = 1.0
                dx, dy, sz = self._dest(env)
                off = pos[:2] - ee[:2]
                bottom = pos[2] - self.obj.half_height
                tz = ee[2] + (sz + PLACE_GAP - bottom)
                target = np.array([dx - off[0] + self.place_jit[0], dy - off[1] + self.place_jit[1], tz])
                self.count += 1
                if abs(tz - ee[2]) < 0.003 or self.count > 8:   # reached, or blocked: let go
                    self.phase, self.count = "release", 0
            if self.phase == "release":
                target, grip = ee, -1.0
                self.count += 1
                if self._fingers(env, opening=True) > FINGERS_OPEN * S.FINGER_OPEN or self.count > MAX_WAIT_STEPS:
                    self.phase = "retreat"
                    top = pos[2] + self.obj.half_height
                    self.retreat_z = max(ee[2] + 0.03, top + S.GRIP_TIP + 0.03)
            if self.phase == "retreat":
                target = np.array([ee[0], ee[1], self.retreat_z])
                grip = -1.0
                if ee[2] >= self.retreat_z - 0.002:
                    self.goal_idx += 1
                    self._start_goal(env)
                    if self.done:
                        target = ee
        a = np.zeros(7)
        a[:3] = np.clip((target - ee) / POS_SCALE, -1, 1)
        a[5] = np.clip(_wrap(yaw_t - yaw) / ROT_SCALE, -1, 1)
        a[3:5] = np.clip(-env._rpy[:2] / ROT_SCALE, -1, 1)
        a[6] = grip
        # The noise-free intent, kept as the demonstration label (DART: act noisily to visit
        # off-path states, label each with what the expert would do there).
        self.clean_action = a.astype(np.float32)
        if self.noise_std > 0:
            a[:6] += self.rng.normal(0, self.noise_std, 6) * self.noise_dims
        a[:6] = np.clip(a[:6], -1, 1)
        a[6] = grip
        if self.gripper_noise > 0:
            # Only well away from the object: the fingers must be open again when they reach it
            # (shut fingers pressed onto the object's top cannot open).
            far = not self.done and self.phase == "approach" \
                and np.hypot(*(env.object_pose(self.name)[0][:2] - ee[:2])) > SPURIOUS_CLOSE_MIN_DIST
            if not far:
                self.spurious_close = 0
            elif self.spurious_close == 0 and self.rng.random() < self.gripper_noise:
                self.spurious_close = int(self.rng.integers(SPURIOUS_CLOSE_STEPS[0], SPURIOUS_CLOSE_STEPS[1] + 1))
            if self.spurious_close > 0:
                a[6] = 1.0
                self.spurious_close -= 1
        return a.astype(np.float32)


def make_expert(name: str, noise_std: float = 0.0, seed: int = 0, jitter_std: float = 0.0,
                gripper_noise: float = 0.0, noise_dims: str = "motion") -> ScriptedExpert:
    return ScriptedExpert(name, noise_std=noise_std, seed=seed, jitter_std=jitter_std,
                          gripper_noise=gripper_noise, noise_dims=noise_dims)
