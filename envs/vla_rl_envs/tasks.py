"""The 40 tabletop tasks: scene contents, layout samplers, goals (success predicates), instructions.

A goal is a tuple (relation, object, reference):
  ("on", obj, "plate")      obj rests on the plate
  ("in", obj, "basket")     obj rests inside the basket
  ("stack", obj, other)     obj rests on top of the object `other`
  ("lift", obj, None)       obj's bottom is at least LIFT_HEIGHT above the table
  ("left_of", obj, "plate") obj rests on the table 10-22 cm to the left (+y) of the plate centre
A task succeeds when all its goals hold at the same time; "resting" goals also require that no finger
touches the object (the gripper has let go).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from .scene import BASKET_IN, BASKET_WALL, PLATE_R, ObjSpec

LIFT_HEIGHT = 0.08
BASKET_FOOT = float(np.hypot(BASKET_IN[0] + 2 * BASKET_WALL, BASKET_IN[1] + 2 * BASKET_WALL))
FIXTURE_FOOT = {"plate": PLATE_R, "basket": BASKET_FOOT}
X_RANGE = (-0.10, 0.16)
Y_RANGE = (-0.24, 0.24)
MARGIN = 0.025


@dataclass
class Task:
    suite: str
    short: str
    instruction: str
    objects: list[ObjSpec]
    fixtures: list[str]
    goals: list[tuple]
    layout: str = "free"                 # name of the layout sampler
    layout_args: dict = field(default_factory=dict)
    max_steps: int = 64

    @property
    def name(self) -> str:
        return f"{self.suite}/{self.short}"

    @property
    def seed(self) -> int:
        return zlib.crc32(self.name.encode())


# --- layout sampling -----------------------------------------------------------------------------
def _sample_yaw(rng, o: ObjSpec) -> float:
    if o.yaw_symmetry == 0.0:
        return 0.0
    return float(rng.uniform(-np.pi / 4, np.pi / 4))


def _free(placed, xy, r):
    for (p, pr) in placed:
        if np.hypot(xy[0] - p[0], xy[1] - p[1]) < r + pr + MARGIN:
            return False
    return True


def _in_range(xy, r, lo_x=X_RANGE[0], hi_x=X_RANGE[1], lo_y=Y_RANGE[0], hi_y=Y_RANGE[1]):
    return lo_x <= xy[0] <= hi_x and lo_y + r * 0.3 <= xy[1] <= hi_y - r * 0.3


def _place_fixtures(rng, fixtures, back=False):
    """Basket on one side (y = +-0.2..0.24), plate on the other side; back=True pushes both to
    the far side of the table (for the row of three bowls in front)."""
    out, placed = {}, []
    side = rng.choice([-1.0, 1.0])
    if "basket" in fixtures:
        xy = (rng.uniform(0.1, 0.14) if back else rng.uniform(0.0, 0.1), side * rng.uniform(0.2, 0.24))
        out["basket"] = xy
        placed.append((xy, BASKET_FOOT))
    if "plate" in fixtures:
        for _ in range(200):
            xy = (rng.uniform(0.08, 0.14) if back else rng.uniform(-0.04, 0.12), -side * rng.uniform(0.12, 0.22))
            if _free(placed, xy, PLATE_R):
                break
        out["plate"] = xy
        placed.append((xy, PLATE_R))
    return out, placed


def _place_free(rng, objs, placed, out):
    for o in objs:
        for _ in range(1000):
            xy = (rng.uniform(*X_RANGE), rng.uniform(-0.2, 0.2))
            if _free(placed, xy, o.footprint):
                break
        else:
            raise RuntimeError("layout sampling failed")
        out[o.name] = (xy[0], xy[1], _sample_yaw(rng, o))
        placed.append((xy, o.footprint))


def sample_layout(task: Task, rng: np.random.Generator) -> dict:
    """Returns {"plate": (x, y), "basket": (x, y), obj_name: (x, y, yaw), ...}."""
    for _ in range(200):
        fix, placed = _place_fixtures(rng, task.fixtures, back=task.layout == "row3")
        out = dict(fix)
        objs = list(task.objects)
        for rel, _name, ref in task.goals:   # keep the target region of "left_of" free
            if rel == "left_of":
                if fix[ref][1] > -0.1:   # the region left of the plate must lie on the table
                    placed.append(((0.0, 0.0), 10.0))
                placed.append(((fix[ref][0], fix[ref][1] + 0.155), 0.04))
        kind = task.layout
        ok = True
        if kind in ("pair_lr", "pair_fb", "row3"):
            group = [o for o in objs if o.kind == "bowl"]
            n = len(group)
            if kind == "row3":
                gap = rng.uniform(0.092, 0.105)
                cx, cy = rng.uniform(-0.09, -0.06), rng.uniform(-0.03, 0.03)
            else:
                gap = rng.uniform(0.1, 0.14)
                cx, cy = rng.uniform(-0.06, 0.1), rng.uniform(-0.06, 0.06)
            pts = []
            for k in range(n):
                off = (k - (n - 1) / 2) * gap
                j = rng.uniform(-0.012, 0.012, size=2) * (0.3 if kind == "row3" else 1.0)
                if kind == "pair_fb":
                    pts.append((cx + off + j[0], cy + j[1]))
                else:
                    pts.append((cx + j[0], cy + off + j[1]))
            for o, xy in zip(group, pts):
                if not (_free(placed, xy, o.footprint) and _in_range(xy, o.footprint)):
                    ok = False
                    break
                out[o.name] = (xy[0], xy[1], 0.0)
                placed.append((xy, o.footprint))
            rest = [o for o in objs if o not in group]
        elif kind == "near_plate":
            near, far = objs[0], objs[1]
            px, py = fix["plate"]
            ang = rng.uniform(0, 2 * np.pi)
            d = PLATE_R + near.footprint + 0.035
            xy = (px + d * np.cos(ang), py + d * np.sin(ang))
            if not (_free(placed, xy, near.footprint) and _in_range(xy, near.footprint)):
                continue
            out[near.name] = (xy[0], xy[1], 0.0)
            placed.append((xy, near.footprint))
            for _ in range(500):
                xy = (rng.uniform(*X_RANGE), rng.uniform(-0.2, 0.2))
                if _free(placed, xy, far.footprint) and np.hypot(xy[0] - px, xy[1] - py) > 0.25:
                    break
            else:
                continue
            out[far.name] = (xy[0], xy[1], 0.0)
            placed.append((xy, far.footprint))
            rest = objs[2:]
        else:
            rest = objs
        if not ok or any(r > 1.0 for _p, r in placed):
            continue
        try:
            _place_free(rng, rest, placed, out)
        except RuntimeError:
            continue
        return out
    raise RuntimeError(f"could not sample a layout for {task.name}")


# --- the task list -------------------------------------------------------------------------------
def _bowls(n):
    return [ObjSpec(f"bowl_{k}", "bowl", "black") for k in range(n)]


def _dest_phrase(ref):
    return {"plate": "on the plate", "basket": "in the basket"}[ref]


def _spatial() -> list[Task]:
    tasks = []
    # bowl_0 .. bowl_{n-1}: pair_lr orders them by increasing y (bowl_1 = left), pair_fb by
    # increasing x (bowl_0 = front, nearer the camera), row3 along y (bowl_1 = middle).
    for ref in ("plate", "basket"):
        for layout, names in (("pair_lr", ("right", "left")), ("pair_fb", ("front", "back"))):
            for idx, where in enumerate(names):
                tasks.append(Task(
                    "tabletop_spatial", f"pick_{where}_bowl_to_{ref}",
                    f"pick up the {where} black bowl and place it {_dest_phrase(ref)}",
                    _bowls(2), ["plate", "basket"], [(("on" if ref == "plate" else "in"), f"bowl_{idx}", ref)],
                    layout=layout))
    tasks.append(Task("tabletop_spatial", "pick_middle_bowl_to_plate",
                      "pick up the black bowl in the middle and place it on the plate",
                      _bowls(3), ["plate", "basket"], [("on", "bowl_1", "plate")], layout="row3"))
    tasks.append(Task("tabletop_spatial", "pick_bowl_next_to_plate_to_basket",
                      "pick up the black bowl next to the plate and place it in the basket",
                      _bowls(2), ["plate", "basket"], [("in", "bowl_0", "basket")], layout="near_plate"))
    return tasks


OBJECT_SET = [
    ObjSpec("red_cube", "cube", "red"), ObjSpec("green_cube", "cube", "green"),
    ObjSpec("blue_cube", "cube", "blue"), ObjSpec("yellow_can", "can", "yellow"),
    ObjSpec("orange_can", "can", "orange"), ObjSpec("cyan_can", "can", "cyan"),
    ObjSpec("purple_brick", "brick", "purple"), ObjSpec("pink_brick", "brick", "pink"),
    ObjSpec("white_block", "block", "white"), ObjSpec("brown_block", "block", "brown"),
]


def _object() -> list[Task]:
    tasks = []
    n = len(OBJECT_SET)
    for k, target in enumerate(OBJECT_SET):
        # the target plus three fixed distractors (different kinds where possible)
        distract = [OBJECT_SET[(k + s) % n] for s in (3, 5, 7)]
        tasks.append(Task("tabletop_object", f"pick_{target.name}_to_basket",
                          f"pick up the {target.label} and place it in the basket",
                          [target, *distract], ["basket"], [("in", target.name, "basket")]))
    return tasks


GOAL_OBJS = [ObjSpec("red_cube", "cube", "red"), ObjSpec("blue_can", "can", "blue"),
             ObjSpec("green_block", "block", "green")]


def _goal() -> list[Task]:
    t = []
    mk = lambda short, instr, goals: t.append(  # noqa: E731
        Task("tabletop_goal", short, instr, list(GOAL_OBJS), ["plate", "basket"], goals))
    for o in GOAL_OBJS:
        mk(f"put_{o.name}_on_plate", f"put the {o.label} on the plate", [("on", o.name, "plate")])
        mk(f"put_{o.name}_in_basket", f"put the {o.label} in the basket", [("in", o.name, "basket")])
    mk("stack_red_cube_on_green_block", "stack the red cube on top of the green block",
       [("stack", "red_cube", "green_block")])
    mk("lift_blue_can", "pick up the blue can and lift it", [("lift", "blue_can", None)])
    mk("lift_green_block", "pick up the green block and lift it", [("lift", "green_block", None)])
    for x in t:
        if x.short.startswith("lift_"):
            x.max_steps = 36
    mk("put_red_cube_left_of_plate", "put the red cube to the left of the plate",
       [("left_of", "red_cube", "plate")])
    return t


def _long() -> list[Task]:
    t = []
    label = {o.name: o.label for o in GOAL_OBJS}
    pairs = [("red_cube", "blue_can"), ("blue_can", "red_cube"), ("green_block", "red_cube"),
             ("red_cube", "green_block"), ("blue_can", "green_block"), ("green_block", "blue_can")]
    for a, b in pairs:
        t.append(Task("tabletop_long", f"{a}_on_plate_and_{b}_in_basket",
                      f"put the {label[a]} on the plate and put the {label[b]} in the basket",
                      list(GOAL_OBJS), ["plate", "basket"], [("on", a, "plate"), ("in", b, "basket")],
                      max_steps=144))
    for a, b in (("red_cube", "blue_can"), ("red_cube", "green_block"), ("blue_can", "green_block")):
        t.append(Task("tabletop_long", f"{a}_and_{b}_in_basket",
                      f"put both the {label[a]} and the {label[b]} in the basket",
                      list(GOAL_OBJS), ["plate", "basket"], [("in", a, "basket"), ("in", b, "basket")],
                      max_steps=144))
    t.append(Task("tabletop_long", "both_bowls_in_basket", "put both black bowls in the basket",
                  _bowls(2), ["plate", "basket"], [("in", "bowl_0", "basket"), ("in", "bowl_1", "basket")],
                  layout="pair_lr", max_steps=144))
    return t


SUITE_NAMES = ("tabletop_spatial", "tabletop_object", "tabletop_goal", "tabletop_long")
ALL_TASKS: list[Task] = _spatial() + _object() + _goal() + _long()
TASKS: dict[str, Task] = {t.name: t for t in ALL_TASKS}
assert len(TASKS) == 40, len(TASKS)


def suites() -> dict[str, list[str]]:
    out = {s: [t.name for t in ALL_TASKS if t.suite == s] for s in SUITE_NAMES}
    out["tabletop_40"] = [t.name for t in ALL_TASKS]
    return out


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid task names: {', '.join(TASKS)}")
    return TASKS[name]
