"""The rig's error sources the twin injects (issue 12, part 4): where the operator holds the probe
for a landmark capture, and the error of the landmarks marked on the MRI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lpguide.landmarks import Landmarks
from sim.trajectory import registration_sweep


@pytest.fixture(scope="module")
def phantom(kyoto_coarse):
    return kyoto_coarse


def test_a_landmark_capture_offset_moves_each_capture_that_far_along_the_skin(phantom):
    plain = registration_sweep(phantom, seed=3)
    off = registration_sweep(phantom, seed=3, landmark_offset_mm=4.0)
    recorded = off.params["landmark_offsets_xz_mm"]
    assert set(recorded) == set(off.landmark_captures()) == {"L1", "L2", "L3", "L4"}
    dirs = []
    for level, idx in off.landmark_captures().items():
        d = np.asarray(recorded[level])
        assert np.linalg.norm(d) == pytest.approx(4.0, abs=1e-3)  # recorded to 0.1 um
        dirs.append(d / 4.0)
        centre = phantom.landmarks.alignment_centres[level][[0, 2]]
        tips = off.poses[idx][:, :3, 3][:, [0, 2]]
        # the probe sits at the displaced centre, up to the hand's tremor (0.3 mm per axis)
        assert np.all(np.linalg.norm(tips - (centre + d), axis=1) < 1.5), level
        assert np.all(np.linalg.norm(tips - centre, axis=1) > 2.5), level
    assert np.std(np.array(dirs), axis=0).max() > 0.1  # each capture its own direction
    assert plain.params["landmark_offset_mm"] == 0.0
    assert all(np.allclose(v, 0.0) for v in plain.params["landmark_offsets_xz_mm"].values())
    again = registration_sweep(phantom, seed=3, landmark_offset_mm=4.0)
    assert np.array_equal(again.poses, off.poses)


def test_the_planning_landmarks_carry_their_error_and_the_truth_keeps_the_true_ones(phantom, tmp_path):
    from sim.session import mark_planning_landmarks

    path = tmp_path / "landmarks.json"
    phantom.landmarks.save(path)
    true = Landmarks.load(path)
    mark_planning_landmarks(path, 0.0, 5, tmp_path / "none.json")
    assert not (tmp_path / "none.json").exists() and Landmarks.load(path).to_dict() == true.to_dict()
    mark_planning_landmarks(path, 2.0, 5, tmp_path / "err.json")
    marked = Landmarks.load(path)
    d = []
    for kind in ("spinous_tips", "alignment_centres", "interspinous_targets"):
        a, b = getattr(true, kind), getattr(marked, kind)
        assert set(a) == set(b)
        d += [np.asarray(b[k]) - np.asarray(a[k]) for k in a]
    d = np.array(d)
    assert len(d) >= 14 and 1.0 < np.sqrt(np.mean(np.sum(d**2, axis=1))) < 3.2  # RMS ~2 mm
    assert np.allclose(marked.midline_points, true.midline_points)
    rec = json.loads((tmp_path / "err.json").read_text())
    assert rec["landmark_error_mm"] == 2.0
    got = np.asarray(rec["planning_minus_true_mm"]["interspinous_targets"]["L3/L4"])
    want = marked.interspinous_targets["L3/L4"] - true.interspinous_targets["L3/L4"]
    assert np.allclose(got, want, atol=1e-3)


def test_the_error_budget_keys_are_validated():
    from lpguide.errors import UsageError
    from sim.scenario import validate

    s = validate({"mri": {"landmark_error_mm": 2.0}, "protocol": {"landmark_capture_offset_mm": 4.0}})
    assert s["mri"]["landmark_error_mm"] == 2.0 and s["protocol"]["landmark_capture_offset_mm"] == 4.0
    for bad in ({"mri": {"landmark_error_mm": -1}}, {"protocol": {"landmark_capture_offset_mm": "far"}}):
        with pytest.raises(UsageError):
            validate(bad)


def test_realistic_is_the_same_in_its_three_places():
    """scenarios/realistic.yaml, the error budget's `all` case and the safety matrix's `realistic`
    case name the same error sources with the same values (they are kept by hand in three files)."""
    import yaml

    from lpguide.paths import REPO_ROOT

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    realistic = flat(yaml.safe_load((REPO_ROOT / "scenarios" / "realistic.yaml").read_text()))
    budget = yaml.safe_load((REPO_ROOT / "sweeps" / "error_budget.yaml").read_text())["cases"]["all"]
    safety = yaml.safe_load((REPO_ROOT / "sweeps" / "safety.yaml").read_text())["cases"]["realistic"]
    assert realistic == budget == safety
