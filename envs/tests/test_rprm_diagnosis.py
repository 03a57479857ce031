"""scripts/rprm_diagnosis.py: the group-advantage rule it mirrors and how it joins its inputs."""
import importlib.util
import json
import os

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "rprm_diagnosis", os.path.join(os.path.dirname(__file__), "..", "..", "scripts", "rprm_diagnosis.py"))
diag = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(diag)


def test_group_advantages_follow_the_trainers_rule():
    # As trainer::rl::advantages' a_std_floor_keeps_small_reward_differences_small.
    assert np.allclose(diag.group_advantages([1.0, 0.1], 0.0), [1.0, -1.0])
    assert np.allclose(diag.group_advantages([0.12, 0.1], 0.0), [1.0, -1.0])
    assert np.allclose(diag.group_advantages([0.12, 0.1], 0.3), [0.01 / 0.3, -0.01 / 0.3])
    assert np.allclose(diag.group_advantages([0.0] * 8, 0.3), 0.0), "a group that agrees carries nothing"
    one_of_eight = diag.group_advantages([1.0] + [0.0] * 7, 0.0)
    assert np.allclose(one_of_eight, diag.group_advantages([1.0] + [0.0] * 7, 0.3)), "sparse: the floor is below 0.33"


def test_a_success_ends_in_a_terminal_state_and_a_failure_keeps_its_last_progress():
    phi = np.array([0.1, 0.4, 0.6])
    assert diag.shaping_return({"class": "success", "phi": phi}, 0.5) == pytest.approx(-0.05)
    assert diag.shaping_return({"class": "froze empty", "phi": phi}, 0.5) == pytest.approx(0.25)


def _write(tmp_path, classes, success):
    report = {"per_episode": [{"name": f"runs/x/t/{i:04d}.safetensors", "success": s,
                               "predicted": [0.0, 0.5], "target": [0.0, 0.5]} for i, s in enumerate(success)]}
    modes = {"per_task": {}, "episodes": [{"path": f"t/{i:04d}.safetensors", "task": "t", "class": c}
                                          for i, c in enumerate(classes)]}
    (tmp_path / "r.json").write_text(json.dumps(report))
    (tmp_path / "m.json").write_text(json.dumps(modes))
    return str(tmp_path / "r.json"), str(tmp_path / "m.json")


def test_the_inputs_are_joined_by_episode_and_must_agree(tmp_path):
    r, m = _write(tmp_path, ["success", "other"], [True, False])
    assert [e["class"] for e in diag.load(r, m)] == ["success", "other"]
    r, m = _write(tmp_path, ["success", "other"], [True, True])
    with pytest.raises(SystemExit, match="0001.safetensors: success True"):
        diag.load(r, m)
