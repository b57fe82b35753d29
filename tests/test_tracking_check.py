"""The tracking checks (lpguide.integrity.tracking): what a cuff and a clock allow, from the data alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from lpguide.calibration import ProbeCalibration, markers_in_world
from lpguide.dataset import Dataset
from lpguide.errors import InputError
from lpguide.geometry.transforms import make_transform
from lpguide.integrity.tracking import (
    TrackingGuard,
    TrackingLimits,
    check_dataset_tracking,
    reason_group,
    triad_distances,
)

CAL = ProbeCalibration()


def poses(n: int, seed: int = 0) -> np.ndarray:
    """A probe wandering over a table: random rotations, positions around (0, 0, 900) mm."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.uniform(-100, 100, (n, 3)) + [0, 0, 900]
    return np.stack([make_transform(r, p) for r, p in zip(R, t)])


def dataset(markers: np.ndarray, *, image_t=None, pose_t=None, tracker=None, occluded=None,
            session=None) -> Dataset:
    """A Dataset built in memory: one row per frame, 0.5 Hz frames, a 100 Hz tracker."""
    n = len(markers)
    image_t = np.arange(n) * 2.0 + 10.0 if image_t is None else np.asarray(image_t, float)
    pose_t = image_t - 0.004 if pose_t is None else np.asarray(pose_t, float)
    tracker = (np.round((pose_t - 10.0) * 100).astype(np.int64) + 1000 if tracker is None
               else np.asarray(tracker, np.int64))
    occ = np.zeros((n, 3), bool) if occluded is None else np.asarray(occluded, bool)
    pos = np.where(occ[..., None], np.nan, markers)
    return Dataset(path=Path("ds"), session=session or {}, marker_names=("P1", "P2", "P3"),
                   frame=np.arange(n), image_files=tuple(f"images/{i:06d}.png" for i in range(n)),
                   image_time_s=image_t, pose_time_s=pose_t, tracker_frame=tracker,
                   positions_mm=pos, occluded=occ)


def noisy_markers(n: int, sigma: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed + 1)
    return markers_in_world(poses(n, seed), CAL) + rng.normal(0, sigma, (n, 3, 3))


def test_triad_distances_known_answer():
    """The calibration's cuff: sides 47.3, 61.4 and 52.4 mm (m1-m2, m1-m3, m2-m3)."""
    np.testing.assert_allclose(triad_distances(CAL.markers_probetip), [47.25, 61.35, 52.35], atol=0.01)


def test_clean_tracking_passes_and_the_tolerance_follows_the_noise():
    """Vicon-like noise (0.15 mm) passes every frame; the derived tolerance is about 5 x the
    distance noise (sqrt(2) sigma), at least 1 mm; 1 mm marker noise raises it, capped at 5 mm."""
    for sigma, lo, hi in ((0.0, 1.0, 1.0), (0.15, 1.0, 1.3), (0.5, 3.0, 4.3), (1.0, 5.0, 5.0)):
        rep = check_dataset_tracking(dataset(noisy_markers(300, sigma)), CAL)
        assert lo <= rep.guard.tolerance_mm <= hi, (sigma, rep.guard.tolerance_mm)
        if sigma <= 0.5:
            assert rep.usable.all() and rep.warnings == []


def test_a_swap_in_every_frame_is_caught_and_named():
    """m1 <-> m2 swapped in every row: the noise estimate is not fooled, every frame fails, the
    message says which markers look swapped."""
    m = noisy_markers(50, 0.15)[:, [1, 0, 2]]
    rep = check_dataset_tracking(dataset(m), CAL)
    assert rep.guard.tolerance_mm < 1.5 and not rep.usable.any()
    assert "markers m1 and m2 look swapped" in rep.reasons[0]
    assert rep.groups() == {"tracking fault: marker geometry": 50}


@pytest.mark.parametrize("factor, words", [(1e-3, "look like metres"), (0.1, "look like centimetres"),
                                           (1 / 25.4, "look like inches"), (1.5, "1.50x the calibration")])
def test_units_are_refused_for_the_whole_dataset(factor, words):
    """A cuff 1000x, 10x or 25.4x too small, or 1.5x too big: one error naming poses.csv and the cause."""
    with pytest.raises(InputError, match=words) as e:
        check_dataset_tracking(dataset(noisy_markers(20, 0.15) * factor), CAL)
    assert "poses.csv" in str(e.value)


def test_time_offsets():
    """A pose older than one tracker period (+ slack) or newer than the image is a fault; the
    limit follows the measured tracker period and the stated latency."""
    m = noisy_markers(20, 0.1)
    t = np.arange(20) * 2.0 + 10.0
    pose_t = t - 0.004
    pose_t[5] -= 0.5  # a stall: the pose is 504 ms old
    pose_t[6] += 0.2  # from the future
    rep = check_dataset_tracking(dataset(m, image_t=t, pose_t=pose_t), CAL)
    assert rep.tracker_period_ms == pytest.approx(10.0, abs=0.01)
    assert rep.guard.offset_window_ms == pytest.approx((-2.0, 12.0))
    assert "504 ms older" in rep.reasons[5] and "196 ms newer" in rep.reasons[6]
    assert rep.usable.sum() == 18
    session = {"sources": {"poses": {"latency_ms": 600.0}}}
    rep = check_dataset_tracking(dataset(m, image_t=t, pose_t=pose_t, session=session), CAL)
    assert rep.usable.all()  # a stated latency widens the window
    rep = check_dataset_tracking(dataset(m, image_t=t, pose_t=pose_t),
                                 CAL, TrackingLimits(max_pose_offset_ms=1000.0))
    assert rep.reasons[5] == "" and rep.reasons[6] != ""


def test_occlusion_and_missing_poses_are_no_pose():
    m = noisy_markers(10, 0.1)
    occ = np.zeros((10, 3), bool)
    occ[3, 1] = True
    rep = check_dataset_tracking(dataset(m, occluded=occ), CAL)
    assert rep.reasons[3] == "no pose: marker m2 occluded"
    assert reason_group(rep.reasons[3]).startswith("no pose")
    g = TrackingGuard.for_calibration(CAL)
    assert g.check(m[0], None, 1.0, None).startswith("no pose")


def test_marker_count_is_checked():
    ds = dataset(noisy_markers(5, 0.1))
    object.__setattr__(ds, "marker_names", ("P1", "P2"))
    with pytest.raises(InputError, match="marker_names has 2 entries"):
        check_dataset_tracking(ds, CAL)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(0, 2), mm=st.floats(2.0, 40.0),
       u=st.floats(-1, 1), v=st.floats(-1, 1), w=st.floats(-1, 1))
def test_rigid_motion_passes_and_a_moved_marker_is_caught_when_it_changes_a_side(seed, k, mm, u, v, w):
    """Any rigid pose of the cuff passes; one marker moved by ``mm`` fails exactly when that
    changes a marker distance by more than the tolerance (the check sees distances only)."""
    pose = poses(1, seed)[0]
    m = markers_in_world(pose, CAL)
    g = TrackingGuard.for_calibration(CAL, tolerance_mm=1.0)
    assert g.check(m, None, 1.0, 0.996) == ""
    d = np.array([u, v, w])
    if np.linalg.norm(d) < 1e-3:
        return
    moved = m.copy()
    moved[k] += mm * d / np.linalg.norm(d)
    change = np.abs(triad_distances(moved) - triad_distances(m)).max()
    reason = g.check(moved, None, 1.0, 0.996)
    if change > 1.0 + 1e-9:
        assert reason.startswith("tracking fault: marker distance")
    else:
        assert reason == ""


def test_per_frame_api_withholds_a_faulty_pose_and_leaves_the_estimate():
    """DynamicGuidance.frame_markers (the live loop's step) runs the same check: a frame with a
    moved marker is withheld with the reason and does not move the registration."""
    import trimesh

    from lpguide.pipeline import DynamicGuidance, PipelineConfig

    bone = trimesh.creation.box((40, 20, 40))
    skin = trimesh.creation.box((200, 1, 200))
    guide = DynamicGuidance(np.eye(4), 0.9, 1.0, bone, skin, {}, CAL,
                            PipelineConfig(local_optimisation="off"))
    img = np.zeros(CAL.image_size_px[::-1], np.uint8)
    m = markers_in_world(poses(1)[0], CAL)
    ok = guide.frame_markers(img, m, None, 10.0, 9.996)
    assert not ok.reason.startswith("tracking fault")
    bad = m.copy()
    bad[0] += [15.0, 0, 0]
    f = guide.frame_markers(img, bad, None, 12.0, 11.996)
    assert f.status == "withheld" and f.reason.startswith("tracking fault: marker distance")
    np.testing.assert_array_equal(f.world_T_mri_frame, np.eye(4))
    late = guide.frame_markers(img, m, None, 14.0, 13.5)
    assert late.reason.startswith("tracking fault: pose 500 ms older")


def test_a_targets_own_sigma_joins_its_predicted_error():
    """A level given an extra error (e.g. the per-vertebra deformation's move) gets exactly that
    variance added on every axis of its predicted covariance; the other levels do not."""
    import trimesh

    from lpguide.pipeline import DynamicGuidance, PipelineConfig

    bone = trimesh.creation.box((40, 20, 40))
    skin = trimesh.creation.box((200, 1, 200))
    wTi = poses(1)[0]
    # two targets 30 mm down the beam, in the image plane
    targets = {lv: (wTi @ np.array([x, 30.0, 0.0, 1.0]))[:3] for lv, x in (("L3/L4", 15.0), ("L4/L5", 25.0))}
    cfg = PipelineConfig(local_optimisation="off")
    out = []
    for sigma in (None, {"L3/L4": 1.5}):
        guide = DynamicGuidance(np.eye(4), 0.9, 1.0, bone, skin, targets, CAL, cfg, t_registration_s=0.0,
                                target_sigma_mm=sigma)
        out.append(guide.predicted_errors(np.eye(4), wTi, 1.0, False))
    (b0, C0, _), (b1, C1, _) = out
    np.testing.assert_allclose(C1[0] - C0[0], 1.5**2 * np.eye(3), atol=1e-9)
    np.testing.assert_allclose(C1[1], C0[1])
    assert b1[0] > b0[0] + 2.0 and b1[1] == b0[1]
