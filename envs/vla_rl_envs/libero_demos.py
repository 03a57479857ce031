"""Import LIBERO's own demonstration files (HDF5) into the demonstrations format
(envs/README.md, "Demonstrations"; "Real LIBERO", "Importing LIBERO's demonstrations").

    python -m vla_rl_envs.libero_demos --out demos/libero_spatial --image-size 224 \
        LIBERO/libero/datasets/libero_spatial_no_noops

Both variants are read: LIBERO's originals (scripts/create_dataset.py: `data.attrs` with
`problem_info`, 128 px images) and OpenVLA's no-noops regeneration
(experiments/robot/libero/regenerate_libero_dataset.py: 256 px, no-op steps and failed replays
left out, no attrs). Each file is `<bddl name>_demo.hdf5` with `data/demo_N/actions` [T, 7] and
`data/demo_N/obs/{agentview_rgb, eye_in_hand_rgb, ee_states, gripper_states, joint_states}`.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from . import libero

__all__ = ["import_files", "task_of_file", "to_observation_image", "gripper_events"]


def _files(paths) -> list[Path]:
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.hdf5"))
            if not found:
                raise ValueError(f"{p}: no .hdf5 files in this folder")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise ValueError(f"{p}: no such file or folder")
    return out


def task_of_file(path: Path, data_attrs=None) -> str:
    """The task name "<suite>/<bddl name>" of a LIBERO demo file, from its name
    `<bddl name>_demo.hdf5` (both variants are named so); when several suites have that bddl name,
    the folder's name (`libero_spatial`, `libero_spatial_no_noops`) or the file's
    `bddl_file_name` attribute says which."""
    stem = path.stem[:-len("_demo")] if path.stem.endswith("_demo") else path.stem
    tasks = libero.suites()
    matches = [n for s in libero.SUITE_NAMES for n in tasks[s] if n.split("/", 1)[1] == stem]
    if len(matches) > 1:
        hints = [path.parent.name]
        if data_attrs is not None and "bddl_file_name" in data_attrs:
            hints.append(Path(str(data_attrs["bddl_file_name"])).parent.name)
        for hint in hints:
            pick = [m for m in matches if hint == m.split("/")[0] or hint.startswith(m.split("/")[0] + "_")]
            if len(pick) == 1:
                return pick[0]
        raise ValueError(f"{path}: the bddl name {stem!r} is in several suites ({', '.join(matches)}); "
                         f"put the file in a folder named after its suite (e.g. {matches[0].split('/')[0]})")
    if not matches:
        raise ValueError(f"{path}: no LIBERO task is named {stem!r} (LIBERO's demo files are "
                         f"'<bddl name>_demo.hdf5'); `vla-rl envs list` lists the tasks")
    return matches[0]


def to_observation_image(frames: np.ndarray, image_size: int, protocol: str = "openvla") -> np.ndarray:
    """HDF5 frames [T, H, W, 3] (as robosuite renders them, upside down) -> the images the
    adapter gives the policy under `protocol` (`libero.PROTOCOLS`), so SFT trains on what RL and
    evaluation show: "openvla" (default) and "openvla_center_crop" turn, JPEG-round-trip and
    lanczos3-resize each frame as OpenVLA's evaluation does (`openvla_image.libero_image`, the
    crop too with the latter); "native" turns it [::-1, ::-1] and resizes with PIL's Lanczos
    where the size differs."""
    if protocol not in ("openvla", "openvla_center_crop", "native"):
        raise ValueError(f"protocol {protocol!r}: expected openvla, openvla_center_crop or native")
    if protocol != "native":
        from .openvla_image import libero_image
        crop = protocol == "openvla_center_crop"
        return np.stack([libero_image(f, image_size, crop=crop) for f in frames])
    from PIL import Image
    flipped = np.ascontiguousarray(frames[:, ::-1, ::-1])
    if flipped.shape[1:3] == (image_size, image_size):
        return flipped
    return np.stack([np.asarray(Image.fromarray(f).resize((image_size, image_size), Image.LANCZOS))
                     for f in flipped]).astype(np.uint8)


def gripper_events(actions: np.ndarray) -> np.ndarray:
    """Steps t where action t flips the commanded gripper (> 0 closes, < 0 opens, 0 keeps; open at
    the start), as the envs report `gripper_events`."""
    closed, events = False, []
    for t, g in enumerate(actions[:, 6]):
        if g != 0.0 and bool(g > 0.0) != closed:
            closed = bool(g > 0.0)
            events.append(t)
    return np.asarray(events, dtype=np.int64)


def _episode(demo, where: str, image_size: int, protocol: str) -> tuple[dict, bool]:
    def need(name):
        if name not in demo:
            raise ValueError(f"{where}: no dataset {name!r} (LIBERO's layout has data/demo_N/actions and "
                             f"data/demo_N/obs/agentview_rgb)")
        return demo[name][()]
    actions = np.asarray(need("actions"), dtype=np.float32)
    frames = np.asarray(need("obs/agentview_rgb"))
    if actions.ndim != 2 or actions.shape[1] != 7 or len(actions) == 0:
        raise ValueError(f"{where}: actions have shape {actions.shape}, expected [T, 7] with T >= 1")
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3 or len(frames) != len(actions):
        raise ValueError(f"{where}: obs/agentview_rgb is {frames.dtype} {frames.shape}, expected uint8 "
                         f"[{len(actions)}, H, W, 3] (one frame per action)")
    if not np.all(np.isfinite(actions)):
        raise ValueError(f"{where}: non-finite actions")
    # LIBERO pairs frame t with action t in both variants (its own robomimic loader and OpenVLA's
    # RLDS conversion read them so); the original's frame is the one after the action
    # (create_dataset.py records the observation env.step returns), which is kept as it is.
    out = {"images": to_observation_image(frames, image_size, protocol), "actions": actions,
           "executed_actions": actions.copy(), "gripper_events": gripper_events(actions)}
    obs = demo["obs"]
    if "ee_states" in obs:
        ee = np.asarray(obs["ee_states"][()], dtype=np.float32)
    elif "ee_pos" in obs and "ee_ori" in obs:
        ee = np.concatenate([obs["ee_pos"][()], obs["ee_ori"][()]], axis=1).astype(np.float32)
    else:
        ee = None
    if ee is not None and "gripper_states" in obs:
        # [eef xyz, axis-angle, the two finger joints]: the adapter's proprio layout.
        proprio = np.concatenate([ee, np.asarray(obs["gripper_states"][()], dtype=np.float32)], axis=1)
        if proprio.shape == (len(actions), 8):
            out["proprio"] = np.ascontiguousarray(proprio)
    success = bool(demo["dones"][()][-1]) if "dones" in demo else True
    if "rewards" in demo and len(demo["rewards"]) == len(actions):
        out["rewards"] = np.asarray(demo["rewards"][()], dtype=np.float32)
    else:
        out["rewards"] = np.zeros(len(actions), dtype=np.float32)
        out["rewards"][-1] = 1.0 if success else 0.0
    return out, success


def import_files(paths, out_dir: str, image_size: int = 224, progress: bool = True,
                 protocol: str = "openvla") -> list[dict]:
    """Converts LIBERO demo files (or folders of them) into `out_dir` in the demonstrations format:
    `out_dir/<suite>/<bddl name>/<episode:04d>.safetensors` and `out_dir/index.json`, episodes
    numbered per task in file order then `demo_N` order, frames as the adapter shows them under
    `protocol` (`to_observation_image`). Returns the index entries."""
    import h5py
    from safetensors.numpy import save_file
    from tqdm import tqdm

    image_size = int(image_size)
    if not 8 <= image_size <= 1024:
        raise ValueError(f"image_size must be in 8..1024, got {image_size}")
    files = _files(paths)
    index, counts = [], {}
    bar = tqdm(total=len(files), disable=not progress, desc="importing", unit="file")
    for path in files:
        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise ValueError(f"{path}: not an HDF5 file ({e})") from None
        with f:
            if "data" not in f:
                raise ValueError(f"{path}: no group 'data' (LIBERO's layout: data/demo_N/...)")
            data = f["data"]
            name = task_of_file(path, data.attrs)
            info = libero.task_info(name)
            suite, short = name.split("/", 1)
            demos = sorted((k for k in data.keys() if k.startswith("demo_") and k[5:].isdigit()),
                           key=lambda k: int(k[5:]))
            if not demos:
                raise ValueError(f"{path}: no data/demo_N groups")
            folder = os.path.join(out_dir, suite, short)
            os.makedirs(folder, exist_ok=True)
            for key in demos:
                tensors, ok = _episode(data[key], f"{path}: data/{key}", image_size, protocol)
                e = counts.get(name, 0)
                counts[name] = e + 1
                meta = {"task": name, "suite": suite, "instruction": info["instruction"],
                        "success": "true" if ok else "false", "init_state": "demo", "seed": "",
                        "image_size": str(image_size), "libero_protocol": protocol, "noise_std": "0", "source": f"{path.name}:data/{key}"}
                rel = os.path.join(suite, short, f"{e:04d}.safetensors")
                save_file(tensors, os.path.join(out_dir, rel), metadata=meta)
                index.append({"path": rel, "task": name, "length": int(len(tensors["actions"])), "success": ok})
        bar.update(1)
    bar.close()
    with open(os.path.join(out_dir, "index.json"), "w") as f:
        json.dump({"format": "vla_rl_envs.demos.v1", "episodes": index}, f, indent=1)
    return index


def main(argv=None):
    ap = argparse.ArgumentParser(description="import LIBERO demonstration files (HDF5) as demonstrations")
    ap.add_argument("paths", nargs="+", help="LIBERO *_demo.hdf5 files or folders of them")
    ap.add_argument("--out", required=True)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--libero-protocol", default="openvla", choices=["openvla", "openvla_center_crop", "native"])
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    idx = import_files(a.paths, a.out, image_size=a.image_size, progress=not a.no_progress,
                       protocol=a.libero_protocol)
    print(f"imported {len(idx)} episodes ({sum(e['success'] for e in idx)} successful) into {a.out}")


if __name__ == "__main__":
    main()
