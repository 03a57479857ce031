"""Importing LIBERO's demonstration files (vla_rl_envs.libero_demos) from files in both of
LIBERO's HDF5 layouts, written with h5py from real LIBERO steps (libero_fixture.py): the
imported episodes are what the adapter observed at those steps (images, proprio), with the
files' actions. Skipped (reason: "run `make libero`") when LIBERO is not set up.
    MUJOCO_GL=egl .venv/bin/python -m pytest envs/tests/test_libero_demos.py -q
"""

import json
import os

import h5py
import numpy as np
import pytest
from PIL import Image

from vla_rl_envs import libero
from vla_rl_envs import libero_demos as LD
from vla_rl_envs import openvla_image as OI
from vla_rl_envs.record import load_episode

import libero_fixture as F


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    ok, why = libero.available()
    if not ok:
        pytest.skip(why)
    out = tmp_path_factory.mktemp("libero_hdf5")
    paths = F.write(str(out))
    steps = dict(np.load(out / "steps.npz"))
    return out, paths, steps


def test_both_layouts_import_as_the_adapter_observed_them(files, tmp_path):
    out, paths, steps = files
    name = paths["task"]
    index = LD.import_files([paths["original"], os.path.dirname(paths["no_noops"])], str(tmp_path),
                            image_size=F.IMAGE_SIZE, progress=False)
    # Files in order, demos in numeric order (demo_2 before demo_10), numbered per task.
    rows = [r for _, r in F.ORIGINAL + F.NO_NOOPS]
    assert [e["length"] for e in index] == [len(F.ACTIONS[r]) for r in rows]
    assert [e["path"] for e in index] == [f"libero_spatial/{name.split('/')[1]}/{k:04d}.safetensors"
                                          for k in range(5)]
    assert all(e["task"] == name and e["success"] for e in index)
    with open(tmp_path / "index.json") as f:
        assert json.load(f) == {"format": "vla_rl_envs.demos.v1", "episodes": index}
    sources = [f"{os.path.basename(paths[v])}:data/{k}" for v, demos in (("original", F.ORIGINAL),
                                                                          ("no_noops", F.NO_NOOPS))
               for k, _ in demos]
    for entry, r, source in zip(index, rows, sources):
        t, meta = load_episode(str(tmp_path / entry["path"]))
        assert meta["task"] == name and meta["suite"] == "libero_spatial" and meta["success"] == "true"
        assert meta["instruction"] == libero.task_info(name)["instruction"]
        assert meta["source"] == source
        # The frames are the adapter's observations at those steps, pixel for pixel (upright).
        np.testing.assert_array_equal(t["images"], steps["image"][r])
        np.testing.assert_array_equal(t["actions"], steps["actions"][r])
        np.testing.assert_array_equal(t["executed_actions"], steps["actions"][r])
        np.testing.assert_allclose(t["proprio"], steps["proprio"][r], rtol=0, atol=1e-6)
        # The gripper command flips to closed at step 3 of the recorded steps.
        want = [3 - r.start] if r.start <= 3 < r.stop else []
        assert t["gripper_events"].tolist() == want
        assert t["rewards"].tolist() == [0.0] * (len(t["actions"]) - 1) + [1.0]


def test_frames_are_resized_after_the_flip(files, tmp_path):
    out, paths, steps = files
    # `native`: turned, then PIL's Lanczos to the run's size.
    LD.import_files([paths["no_noops"]], str(tmp_path), image_size=64, progress=False, protocol="native")
    t, meta = load_episode(str(tmp_path / f"{paths['task']}/0000.safetensors"))
    want = np.stack([np.asarray(Image.fromarray(f).resize((64, 64), Image.LANCZOS)) for f in steps["native"]])
    np.testing.assert_array_equal(t["images"], want)
    assert (meta["image_size"], meta["libero_protocol"]) == ("64", "native")
    # OpenVLA's protocol (the default): its evaluation's pipeline on the file's frames.
    with h5py.File(paths["no_noops"], "r") as f:
        raw = f["data/demo_0/obs/agentview_rgb"][()]
    LD.import_files([paths["no_noops"]], str(tmp_path / "ov"), image_size=64, progress=False)
    t, meta = load_episode(str(tmp_path / f"ov/{paths['task']}/0000.safetensors"))
    np.testing.assert_array_equal(t["images"], np.stack([OI.libero_image(f, 64) for f in raw]))
    assert meta["libero_protocol"] == "openvla"


def test_bad_files_are_named(files, tmp_path):
    out, paths, _ = files
    bad = tmp_path / "not_a_libero_task_demo.hdf5"
    with h5py.File(bad, "w") as f:
        f.create_group("data")
    with pytest.raises(ValueError, match="no LIBERO task is named 'not_a_libero_task'"):
        LD.import_files([bad], str(tmp_path / "o1"), progress=False)
    broken = tmp_path / "libero_spatial" / os.path.basename(paths["original"])
    broken.parent.mkdir()
    with h5py.File(paths["original"]) as src, h5py.File(broken, "w") as f:
        src.copy("data", f)
        del f["data/demo_1/obs/agentview_rgb"]
    with pytest.raises(ValueError, match="data/demo_1: no dataset 'obs/agentview_rgb'"):
        LD.import_files([broken], str(tmp_path / "o2"), progress=False)
    with pytest.raises(ValueError, match="no such file or folder"):
        LD.import_files([tmp_path / "missing"], str(tmp_path / "o3"), progress=False)
