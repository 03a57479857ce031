"""Procedural MJCF for the tabletop suite: a table, static fixtures (plate, basket), free objects
built from primitives, a mocap-driven parallel gripper, an agent-view and a wrist camera.

World frame: the table top is the plane z = 0; +x points away from the agent-view camera ("back"),
+y points to the camera's left ("left"). All lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --- object catalogue -------------------------------------------------------------------------
# kind -> (shape, size, yaw symmetry (rad, 0 = round), footprint radius, half height)
KINDS = {
    "cube": ("box", (0.02, 0.02, 0.02), np.pi / 2),
    "block": ("box", (0.028, 0.028, 0.02), np.pi / 2),
    "brick": ("box", (0.045, 0.018, 0.022), np.pi),
    "can": ("cylinder", (0.02, 0.035), 0.0),
    "bowl": ("cylinder", (0.03, 0.022), 0.0),
}

COLORS = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.10, 0.70, 0.15),
    "blue": (0.10, 0.25, 0.90),
    "yellow": (0.95, 0.85, 0.10),
    "orange": (0.98, 0.50, 0.05),
    "purple": (0.55, 0.15, 0.75),
    "pink": (0.98, 0.45, 0.70),
    "cyan": (0.05, 0.80, 0.85),
    "white": (0.92, 0.92, 0.92),
    "black": (0.08, 0.08, 0.08),
    "brown": (0.50, 0.30, 0.12),
}

TABLE_COLOR = (0.62, 0.52, 0.40)
PLATE_R, PLATE_H = 0.07, 0.006            # radius, half height (top at z = 2 * PLATE_H)
BASKET_IN = (0.085, 0.07)                  # inner half extents (x, y)
BASKET_WALL, BASKET_H = 0.006, 0.05       # wall half thickness, wall height
FINGER_OPEN = 0.045                        # finger joint range [0, FINGER_OPEN]: inner face offset from centre
FINGER_HALF = (0.01, 0.006, 0.03)          # finger box half sizes (x, y thickness, z length)
GRIP_TIP = 0.012                           # fingertip distance below the grip point
TIMESTEP = 0.004
WELD_SOLREF = 0.008                        # weld time constant (>= 2 timesteps)
# Stacks of MuJoCo's built-in cylinder/sphere meshes (default 16). llvmpipe rasterises on the
# CPU, so vertex count is most of a 64 px frame's cost: 4 stacks halve the render time of the
# 40 tasks (0.58 -> 0.32 ms, envs/scripts/bench_render.py) while the images stay within a few
# pixels of the default's (envs/tests/test_envs.py::test_render_quality_matches_the_default).
RENDER_STACKS = 4
MOCAP_INTERP = 5                           # substeps over which the mocap target moves to its new pose
SUBSTEPS = 10                              # physics steps per control step (control at 25 Hz)


@dataclass(frozen=True)
class ObjSpec:
    name: str     # body name, e.g. "red_cube" or "bowl_1"
    kind: str
    color: str

    @property
    def shape(self):
        return KINDS[self.kind][0]

    @property
    def size(self):
        return KINDS[self.kind][1]

    @property
    def half_height(self) -> float:
        s = self.size
        return s[2] if self.shape == "box" else s[1]

    @property
    def footprint(self) -> float:
        s = self.size
        return float(np.hypot(s[0], s[1])) if self.shape == "box" else s[0]

    @property
    def yaw_symmetry(self) -> float:
        return KINDS[self.kind][2]

    @property
    def label(self) -> str:
        return f"{self.color} {self.kind}"


def look_at(pos, target):
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    f = target - pos
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def _rgba(c, a=1.0):
    return f"{c[0]:.3f} {c[1]:.3f} {c[2]:.3f} {a:.3f}"


def _object_xml(o: ObjSpec) -> str:
    rgba = _rgba(COLORS[o.color])
    common = f'rgba="{rgba}" friction="1.2 0.01 0.001" condim="4" solref="0.01 1" solimp="0.95 0.99 0.001"'
    if o.shape == "box":
        sx, sy, sz = o.size
        geoms = f'<geom name="{o.name}" type="box" size="{sx} {sy} {sz}" mass="0.06" {common}/>'
    else:
        r, h = o.size
        geoms = f'<geom name="{o.name}" type="cylinder" size="{r} {h}" mass="0.06" {common}/>'
        if o.kind == "bowl":  # a darker inner disc on top so it reads as a bowl
            inner = _rgba(np.asarray(COLORS[o.color]) * 0.4 + 0.35)
            geoms += (f'<geom type="cylinder" size="{r * 0.72} 0.001" pos="0 0 {h}" rgba="{inner}" '
                      f'contype="0" conaffinity="0" mass="0"/>')
    z = o.half_height
    return (f'<body name="{o.name}" pos="0 0 {z}"><freejoint name="{o.name}_joint"/>{geoms}</body>')


def _fixture_xml(kind: str) -> str:
    if kind == "plate":
        return (f'<body name="plate" pos="0 0 0">'
                f'<geom name="plate" type="cylinder" size="{PLATE_R} {PLATE_H}" pos="0 0 {PLATE_H}" '
                f'rgba="0.95 0.95 0.97 1" friction="1 0.01 0.001"/>'
                f'<geom type="cylinder" size="{PLATE_R * 0.8} 0.0005" pos="0 0 {2 * PLATE_H}" '
                f'rgba="0.80 0.82 0.88 1" contype="0" conaffinity="0"/></body>')
    if kind == "basket":
        ix, iy = BASKET_IN
        w, h = BASKET_WALL, BASKET_H / 2
        rgba = 'rgba="0.55 0.35 0.18 1"'
        walls = [
            (0, iy + w, ix + 2 * w, w), (0, -(iy + w), ix + 2 * w, w),
            (ix + w, 0, w, iy), (-(ix + w), 0, w, iy),
        ]
        g = f'<geom name="basket_floor" type="box" size="{ix} {iy} 0.003" pos="0 0 0.003" rgba="0.45 0.28 0.14 1"/>'
        for k, (x, y, sx, sy) in enumerate(walls):
            g += f'<geom name="basket_wall{k}" type="box" size="{sx} {sy} {h}" pos="{x} {y} {h}" {rgba}/>'
        return f'<body name="basket" pos="0 0 0">{g}</body>'
    raise ValueError(kind)


def build_mjcf(objects: list[ObjSpec], fixtures: list[str], image_size: int, wrist_camera: bool) -> str:
    fx, fy, fz = FINGER_HALF
    size = max(int(image_size), 64)
    fingers = ""
    for side, sgn in (("left", 1), ("right", -1)):
        fingers += (
            f'<body name="finger_{side}" pos="0 0 0" gravcomp="1">'
            f'<joint name="finger_{side}" type="slide" axis="0 {sgn} 0" range="0 {FINGER_OPEN}" damping="8" armature="0.01"/>'
            f'<geom name="finger_{side}" type="box" size="{fx} {fy} {fz}" pos="0 {sgn * fy} {fz - GRIP_TIP}" '
            f'mass="0.03" rgba="0.25 0.25 0.28 1" friction="1.6 0.02 0.002" condim="4" '
            f'solref="0.01 1" solimp="0.95 0.99 0.001"/></body>')
    wrist = (f'<camera name="wrist" pos="0.05 0 0.07" xyaxes="{look_at((0.05, 0, 0.07), (0, 0, -0.03))}" fovy="80"/>'
             if wrist_camera else "")
    cam_pos, cam_target = (-0.52, 0.0, 0.62), (0.06, 0.0, 0.0)
    xml = f"""<mujoco model="tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="5">
    <flag warmstart="enable"/>
  </option>
  <size memory="4M"/>
  <visual>
    <global offwidth="{size}" offheight="{size}"/>
    <quality offsamples="0" shadowsize="0" numstacks="{RENDER_STACKS}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0.05 0.05 0.05"/>
  </visual>
  <default><geom solref="0.005 1"/></default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="table" type="box" size="0.45 0.5 0.02" pos="0.05 0 -0.02" rgba="{_rgba(TABLE_COLOR)}" friction="1 0.01 0.001"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
    <camera name="agentview" pos="{' '.join(map(str, cam_pos))}" xyaxes="{look_at(cam_pos, cam_target)}" fovy="50"/>
    {''.join(_fixture_xml(f) for f in fixtures)}
    {''.join(_object_xml(o) for o in objects)}
    <body name="hand_target" mocap="true" pos="-0.1 0 0.2"/>
    <body name="hand" pos="-0.1 0 0.2" gravcomp="1">
      <freejoint name="hand_joint"/>
      <geom name="palm" type="box" size="0.02 0.06 0.012" pos="0 0 {2 * fz - GRIP_TIP + 0.012}" mass="0.3" rgba="0.3 0.3 0.33 1" contype="0" conaffinity="0"/>
      <geom name="wrist_link" type="cylinder" size="0.018 0.04" pos="0 0 {2 * fz - GRIP_TIP + 0.064}" mass="0.1" rgba="0.75 0.75 0.78 1" contype="0" conaffinity="0"/>
      <site name="grip" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
      {wrist}
      {fingers}
    </body>
  </worldbody>
  <equality><weld name="hand_weld" body1="hand" body2="hand_target" solref="{WELD_SOLREF} 1" solimp="0.95 0.99 0.001"/></equality>
  <contact><exclude body1="finger_left" body2="finger_right"/></contact>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="250" ctrlrange="0 {FINGER_OPEN}" forcerange="-12 12"/>
    <position name="finger_right" joint="finger_right" kp="250" ctrlrange="0 {FINGER_OPEN}" forcerange="-12 12"/>
  </actuator>
</mujoco>"""
    return xml
