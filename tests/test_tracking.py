"""Tests of sim.tracking: the simulated Vicon (noise, occlusion, rate, latency, seeds, contract)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lpguide.calibration import ProbeCalibration, world_T_probetip
from lpguide.geometry import transforms as tf
from lpguide.hardware.protocols import PoseSource, iter_samples
from sim.tracking import (
    SimPoseSource,
    TrackingParams,
    occlusion_runs,
    sample_times,
    true_marker_positions,
)

CALIB = ProbeCalibration()
POSE = tf.random_transform(np.random.default_rng(7), 180.0, 800.0)


def moving_pose(t):
    """A probe turning and sliding in world: (4, 4) for a float, (N, 4, 4) for an array."""
    t = np.asarray(t, dtype=float)
    rv = np.stack([0.3 * np.sin(t), 0.2 * t, 0.1 * np.cos(2 * t)], axis=-1)
    from scipy.spatial.transform import Rotation

    T = np.broadcast_to(np.eye(4), t.shape + (4, 4)).copy()
    T[..., :3, :3] = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(t.shape + (3, 3))
    T[..., :3, 3] = np.stack([100 + 20 * t, 50 * np.sin(t), 900 - 5 * t], axis=-1)
    return POSE @ T


def static_pose(t):
    """The fixed pose POSE at every time."""
    return np.broadcast_to(POSE, np.shape(t) + (4, 4))


def test_zero_noise_reproduces_true_pose():
    """Without noise, world_T_probetip(markers) gives back the true pose to 1e-9."""
    src = SimPoseSource(moving_pose, CALIB, TrackingParams(marker_noise_mm=0.0), 0.0, 3.0)
    a = src.arrays()
    est = world_T_probetip(a["positions_mm"], CALIB)
    truth = moving_pose(src.true_times_s)
    assert np.abs(est - truth).max() < 1e-9
    assert np.allclose(src.true_world_T_probetip, truth, atol=1e-12)


def test_noise_std_matches_parameter():
    """Marker noise is zero-mean Gaussian with the set std per axis (within 10 %)."""
    src = SimPoseSource(static_pose, CALIB, TrackingParams(marker_noise_mm=0.4, seed=3), 0, 50)
    err = src.arrays()["positions_mm"] - src.true_markers_mm
    assert err.shape == (5001, 3, 3)
    std = err.reshape(-1, 3).std(axis=0)
    assert np.all(np.abs(std / 0.4 - 1.0) < 0.1)
    assert np.all(np.abs(err.reshape(-1, 3).mean(axis=0)) < 0.02)


def test_occlusion_fraction_runs_and_nan_rows():
    """Occluded fraction matches occlusion_rate, runs last ~mean_run, NaN rows exactly there."""
    p = TrackingParams(occlusion_rate=0.1, occlusion_mean_run=5.0, seed=11)
    src = SimPoseSource(static_pose, CALIB, p, 0.0, 200.0)
    a = src.arrays()
    occ = a["occluded"]
    assert abs(occ.mean() - 0.1) < 0.015
    assert np.array_equal(np.isnan(a["positions_mm"]).any(axis=2), occ)
    assert np.array_equal(np.isnan(a["positions_mm"]).all(axis=2), occ)
    edges = np.diff(np.concatenate([np.zeros((1, 3)), occ, np.zeros((1, 3))]).astype(int), axis=0)
    runs = [np.flatnonzero(edges[:, j] == -1) - np.flatnonzero(edges[:, j] == 1) for j in range(3)]
    assert abs(np.concatenate(runs).mean() / 5.0 - 1.0) < 0.15
    assert abs(src.describe()["occluded_fraction"] - occ.mean()) < 1e-12


def test_occlusion_runs_zero_rate_and_bounds():
    """A zero rate occludes nothing; an impossible rate for the run length is refused."""
    assert not occlusion_runs(np.random.default_rng(0), 100, 3, 0.0, 5.0).any()
    with pytest.raises(ValueError, match="occlusion_mean_run"):
        TrackingParams(occlusion_rate=0.8, occlusion_mean_run=2.0)
    with pytest.raises(ValueError, match="occlusion_rate"):
        TrackingParams(occlusion_rate=1.0)


def test_rate_timestamps_and_frame_numbers():
    """Samples come at rate_hz from t_start to t_end, frame numbers count from the offset."""
    p = TrackingParams(rate_hz=50.0, frame_number_offset=77)
    src = SimPoseSource(static_pose, CALIB, p, t_start=2.0, t_end=4.0)
    samples = list(iter_samples(src))
    assert len(samples) == len(src) == 101
    ts = np.array([s.timestamp_s for s in samples])
    assert np.allclose(ts, 2.0 + np.arange(101) / 50.0, atol=1e-12)
    assert [s.frame_number for s in samples] == list(range(77, 178))
    assert src.describe()["actual_rate_hz"] == pytest.approx(50.0)
    assert np.allclose(sample_times(0.0, 1.0, 100.0), np.arange(101) / 100.0)


def test_latency_shifts_timestamps_only():
    """latency_ms adds a constant offset to the timestamps; the samples themselves are unchanged."""
    a = SimPoseSource(moving_pose, CALIB, TrackingParams(seed=5), 0.0, 2.0).arrays()
    src = SimPoseSource(moving_pose, CALIB, TrackingParams(latency_ms=35.0, seed=5), 0.0, 2.0)
    b = src.arrays()
    assert np.allclose(b["timestamp_s"] - a["timestamp_s"], 0.035, atol=1e-12)
    assert np.allclose(b["timestamp_s"] - src.true_times_s, src.params.clock_offset_s)
    assert np.array_equal(a["positions_mm"], b["positions_mm"], equal_nan=True)
    d = src.describe()
    assert d["latency_ms"] == 35.0 and d["clock_offset_s"] == pytest.approx(0.035)


def test_same_seed_same_samples_different_seed_different():
    """The same seed reproduces every sample; another seed changes noise and occlusions."""
    p = dict(occlusion_rate=0.2, marker_noise_mm=0.2)
    def make(seed: int) -> dict:
        return SimPoseSource(moving_pose, CALIB, TrackingParams(seed=seed, **p), 0, 5).arrays()

    a, b, c = make(1), make(1), make(2)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True)
    assert not np.array_equal(a["occluded"], c["occluded"])
    assert not np.allclose(a["positions_mm"], c["positions_mm"], equal_nan=True)


def test_noise_stream_independent_of_occlusion_settings():
    """Changing the occlusion rate leaves the noise of the visible markers unchanged."""
    a = SimPoseSource(static_pose, CALIB, TrackingParams(seed=4), 0, 5)
    b = SimPoseSource(static_pose, CALIB, TrackingParams(seed=4, occlusion_rate=0.3), 0, 5)
    vis = ~b.arrays()["occluded"]
    assert np.array_equal(a.arrays()["positions_mm"][vis], b.arrays()["positions_mm"][vis])
    assert b.describe()["streams"] == {"noise": [0], "occlusion": [1], "reference_noise": [2],
                                       "reference_occlusion": [3]}


def test_pose_source_contract():
    """SimPoseSource keeps the written PoseSource contract (and its describe() is JSON-ready)."""
    p = TrackingParams(occlusion_rate=0.3, rigid_body="Probe", seed=9)
    src = SimPoseSource(moving_pose, CALIB, p, 0.0, 1.0)
    assert isinstance(src, PoseSource)
    try:
        from lpguide.hardware.contract import check_pose_source
    except ImportError:  # the contract module is optional; check the main rules inline
        samples = list(iter_samples(src))
        assert all(np.isnan(s.positions_mm[s.occluded]).all() for s in samples)
        assert np.all(np.diff([s.frame_number for s in samples]) > 0)
    else:
        samples = check_pose_source(src, 500)
        assert len(samples) == 101
    assert src.read() is None
    json.dumps(src.describe(), allow_nan=False)


def test_rigid_body_transform_nan_when_occluded():
    """The optional rigid body is the pose from the noisy markers, all-NaN when one is occluded."""
    p = TrackingParams(occlusion_rate=0.3, rigid_body="Probe", marker_noise_mm=0.0, seed=2)
    src = SimPoseSource(moving_pose, CALIB, p, 0.0, 2.0)
    for s, t in zip(iter_samples(src), src.true_times_s):
        T = s.transforms["Probe"]
        if s.occluded.any():
            assert np.isnan(T).all()
        else:
            assert np.abs(T - moving_pose(t)).max() < 1e-9


def test_true_marker_positions_and_scalar_pose_function():
    """true_marker_positions matches the source's truth; a scalar-only pose function also works."""
    def scalar_only(t):
        if np.ndim(t):
            raise TypeError("scalar only")
        return moving_pose(t)

    src = SimPoseSource(scalar_only, CALIB, TrackingParams(seed=1), 0.0, 0.5)
    ref = true_marker_positions(moving_pose, CALIB, src.true_times_s)
    assert np.allclose(src.true_markers_mm, ref, atol=1e-9)
    assert np.allclose(true_marker_positions(moving_pose(src.true_times_s), CALIB), ref)


def test_params_from_scenario():
    """tracking_params_from_scenario reads the scenario's tracking keys and master seed."""
    from sim.scenario import validate
    from sim.tracking import tracking_params_from_scenario

    scn = validate({"seed": 12, "tracking": {"latency_ms": 20, "occlusion_rate": 0.05}})
    p = tracking_params_from_scenario(scn, rigid_body="Probe")
    assert (p.latency_ms, p.occlusion_rate, p.rate_hz, p.seed) == (20.0, 0.05, 100.0, 12)
    assert p.marker_noise_mm == 0.15 and p.rigid_body == "Probe"
