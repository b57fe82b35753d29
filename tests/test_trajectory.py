"""Tests of sim.trajectory (probe sweeps on the skin) and sim.motion (the true world_T_mri(t))."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lpguide.calibration import ProbeCalibration, world_T_probetip
from lpguide.geometry import transforms as tf
from lpguide.geometry.raycast import MeshScene
from sim.motion import MotionParams, PatientMotion
from sim.tracking import SimPoseSource, TrackingParams
from sim.trajectory import (
    Trajectory,
    dynamic_sweep,
    registration_sweep,
    skin_contact_points,
    world_pose_fn,
)

COS_10 = np.cos(np.radians(10.0))


@pytest.fixture(scope="module")
def phantom(kyoto_coarse):
    return kyoto_coarse


@pytest.fixture(scope="module")
def reg(phantom):
    return registration_sweep(phantom, seed=1)


@pytest.fixture(scope="module")
def dyn(phantom):
    return dynamic_sweep(phantom, seed=1)


# --------------------------------------------------------------------------------------------------
# Sweeps


def test_landmark_captures_tagged_and_centred(phantom, reg):
    """Captures are tagged L1-L4 and sit on the skin within 3 mm of each alignment centre's x, z."""
    caps = reg.landmark_captures()
    assert list(caps) == ["L1", "L2", "L3", "L4"]
    for level, idx in caps.items():
        assert len(idx) == 2 and all(reg.tags[i] == f"landmark:{level}" for i in idx)
        lm = phantom.landmarks.alignment_centres[level]
        on_skin = skin_contact_points(phantom, lm[[0, 2]][None])[0]
        tips = reg.poses[idx, :3, 3]
        assert np.all(np.abs(tips[:, 0] - on_skin[0]) < 3.0)
        assert np.all(np.abs(tips[:, 2] - on_skin[2]) < 3.0)
        assert np.all(np.abs(tips[:, 1] - on_skin[1]) < 3.0)
    assert set(reg.tags) == {"sweep", "landmark:L1", "landmark:L2", "landmark:L3", "landmark:L4"}


def test_registration_sweep_horizontal_cranio_caudal(phantom, reg):
    """The registration sweep holds the array along mri x and runs from above L1 to below L5."""
    x_axis = reg.poses[:, :3, 0]
    assert np.all(x_axis[:, 0] > COS_10)
    z = reg.poses[:, 2, 3]
    tips = phantom.landmarks.spinous_tips
    assert z[0] > tips["L1"][2] and z[-1] < tips["L5"][2]
    assert np.all(np.diff(z) < 1.0)  # caudal, up to tremor while dwelling
    assert np.allclose(np.diff(reg.times_s), 2.0)  # 0.5 Hz frames
    step = -np.diff(z)[np.array(reg.tags[1:]) == "sweep"]
    assert step.max() < 4.0 + 1.5  # 2 mm/s at 0.5 Hz, plus tremor


def test_registration_sweep_can_come_back(phantom, reg):
    """With ``return_pass`` the sweep is the same way down, then back up to the start at the same
    speed without stops: every level seen twice, the times of its two visits averaging alike."""
    back = registration_sweep(phantom, seed=1, return_pass=True)
    n = len(reg.times_s)
    np.testing.assert_allclose(back.poses[:n, :3, 3], reg.poses[:n, :3, 3], atol=3.0)  # tremor redrawn
    assert back.tags[:n] == reg.tags and set(back.tags[n:]) == {"sweep"}
    z_nominal = back.params["nominal_centres_xz_mm"][:, 1]
    up = np.diff(z_nominal[n - 1:])
    assert np.all(up > 0) and up.max() <= 4.0 + 1e-9  # 2 mm/s at 0.5 Hz, the last step shortened
    assert z_nominal[-1] == pytest.approx(z_nominal[0])
    assert np.allclose(np.diff(back.times_s), 2.0) and back.params["return_pass"] is True
    # a level (L3's spinous tip) passed on the way down and on the way up, symmetric about the turn
    z3 = phantom.landmarks.spinous_tips["L3"][2]
    down = int(np.argmin(np.abs(z_nominal[:n] - z3)))
    upi = n + int(np.argmin(np.abs(z_nominal[n:] - z3)))
    turn = back.times_s[n - 1]
    assert abs((back.times_s[down] + back.times_s[upi]) / 2 - turn) < 12.0  # the dwell frames skew it


def test_dynamic_sweep_vertical_over_targets(phantom, dyn):
    """The dynamic sweep has 44 'dynamic' frames, array along the spine (the midline's direction
    made orthogonal to the beam: a lordotic spine's tips dip away from the skin), over L2/L3-L4/L5."""
    assert len(dyn) == 44 and set(dyn.tags) == {"dynamic"}
    d = phantom.landmarks.midline_direction / np.linalg.norm(phantom.landmarks.midline_direction)
    beam = dyn.poses[:, :3, 1]
    d = d - (beam @ d)[:, None] * beam
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.all(np.sum(dyn.poses[:, :3, 0] * d, axis=1) > COS_10)
    z = dyn.poses[:, 2, 3]
    t = phantom.landmarks.interspinous_targets
    assert z.max() > t["L2/L3"][2] and z.min() < t["L4/L5"][2]
    assert np.all(np.abs(dyn.poses[:, 0, 3]) < 6.0)  # over the midline, lateral jitter ~1 mm


def test_dynamic_sweep_can_interleave_transverse_frames(phantom, dyn):
    """transverse_every=3: frames 3, 6, ... turn the array across the spine at the same place;
    the others stay as without it."""
    tr = dynamic_sweep(phantom, seed=1, transverse_every=3)
    across = np.abs(tr.poses[:, :3, 0] @ np.array([1.0, 0.0, 0.0])) > COS_10
    assert np.array_equal(np.flatnonzero(across), np.arange(2, 44, 3))
    keep = ~across
    assert np.allclose(tr.poses[keep], dyn.poses[keep])
    assert np.allclose(tr.poses[:, :3, 3], dyn.poses[:, :3, 3], atol=3.0)  # same places on the skin


def test_tip_on_skin_and_beam_into_body(phantom, reg, dyn):
    """Every probe tip lies on the skin (< 1 mm) and its beam points anteriorly into the tissue."""
    skin = MeshScene(phantom.skin)
    tissue = MeshScene(phantom.tissue)
    for tr in (reg, dyn):
        tip, beam = tr.poses[:, :3, 3], tr.poses[:, :3, 1]
        assert skin.distance(tip).max() < 1.0
        assert np.all(-beam[:, 1] > COS_10)
        assert tissue.inside(tip + 5.0 * beam).all()
        assert not tissue.inside(tip - 5.0 * beam).any()
        R = tr.poses[:, :3, :3]
        assert np.allclose(np.cross(R[:, :, 0], R[:, :, 1]), R[:, :, 2], atol=1e-9)


def test_follow_skin_off_gives_straight_down_beam(phantom):
    """With follow_skin=False and no tilt or tremor, the beam is exactly -y and the array x."""
    tr = registration_sweep(phantom, follow_skin=False, tremor_mm=0, tremor_deg=0, tilt_deg=0)
    assert np.allclose(tr.poses[:, :3, 1], [0.0, -1.0, 0.0], atol=1e-12)
    assert np.allclose(tr.poses[:, :3, 0], [1.0, 0.0, 0.0], atol=1e-12)


def test_sweeps_seeded_and_recorded(phantom, reg):
    """The same seed gives the same sweep, another seed another; the draws are recorded."""
    again = registration_sweep(phantom, seed=1)
    other = registration_sweep(phantom, seed=2)
    assert np.array_equal(reg.poses, again.poses)
    assert not np.allclose(reg.poses, other.poses)
    assert reg.params["seed"] == 1
    assert np.asarray(reg.params["drawn"]["tremor_shift_xz_mm"]).shape == (len(reg), 2)
    assert np.array_equal(dynamic_sweep(phantom, 10, seed=3).poses,
                          dynamic_sweep(phantom, 10, seed=3).poses)


def test_missing_landmark_level_is_an_error(phantom):
    """A capture level without a landmark is refused with a message naming it."""
    with pytest.raises(ValueError, match="S1"):
        registration_sweep(phantom, landmark_levels=["L1", "S1"])


def test_trajectory_at_interpolates_and_roundtrips(reg):
    """at() hits the poses at their times, slerps between, holds the ends; JSON round trip."""
    assert np.allclose(reg.at(reg.times_s), reg.poses, atol=1e-9)
    t_mid = 0.5 * (reg.times_s[0] + reg.times_s[1])
    mid = reg.at(t_mid)
    assert np.allclose(mid[:3, 3], reg.poses[:2, :3, 3].mean(axis=0))
    a = tf.rotation_error_deg(reg.poses[0], mid)
    assert a == pytest.approx(0.5 * tf.rotation_error_deg(reg.poses[0], reg.poses[1]), abs=1e-6)
    assert np.allclose(reg.at(-100.0), reg.poses[0]) and np.allclose(reg.at(1e6), reg.poses[-1])
    back = Trajectory.from_dict(json.loads(json.dumps(reg.to_dict())))
    assert np.allclose(back.poses, reg.poses) and back.tags == reg.tags


def test_concatenate_shifts_later_parts(reg, dyn):
    """concatenate() starts each part gap_s after the previous one and keeps all tags."""
    both = Trajectory.concatenate([reg, dyn], gap_s=20.0)
    assert len(both) == len(reg) + len(dyn)
    assert both.times_s[len(reg)] == pytest.approx(reg.t_end_s + 20.0)
    assert both.indices("dynamic").tolist() == list(range(len(reg), len(both)))
    assert len(both.indices("landmark:")) == 8


# --------------------------------------------------------------------------------------------------
# Patient motion


def test_still_patient_is_constant():
    """Zero drift and breathing give the same world_T_mri at every time."""
    place = tf.random_transform(np.random.default_rng(0), 180.0, 500.0)
    m = PatientMotion(MotionParams(world_T_mri0=place))
    T = m.world_T_mri(np.linspace(0, 300, 50))
    assert m.is_static and np.allclose(T, place, atol=1e-12)
    assert np.allclose(PatientMotion().world_T_mri(3.0), np.eye(4))


def test_motion_rigid_and_breathing_periodic():
    """world_T_mri(t) is rigid; breathing alone repeats every period with the set amplitude."""
    m = PatientMotion(MotionParams(breathing_amplitude_mm=2.0, breathing_period_s=4.0, seed=3))
    t = np.linspace(0.0, 20.0, 401)
    T = m.world_T_mri(t)
    assert tf.is_rigid(T, atol=1e-9)
    assert np.allclose(m.world_T_mri(t + 4.0), T, atol=1e-9)
    disp = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1)
    assert disp.max() == pytest.approx(2.0, abs=1e-3)  # phase 0: t = 0 is the mean position
    d = np.asarray(m.draw_params()["breathing_direction_mri"])
    assert abs(d[1]) > 0.8  # mostly antero-posterior
    drifting = PatientMotion(MotionParams(drift_mm_per_min=3.0, drift_deg_per_min=2.0,
                                          breathing_amplitude_mm=1.5, seed=4))
    Td = drifting.world_T_mri(t)
    assert tf.is_rigid(Td, atol=1e-9)
    assert tf.rotation_error_deg(Td[0], drifting.world_T_mri(60.0)) == pytest.approx(2.0)


def test_drift_rate_and_direction():
    """A drift vector in mm/min moves the pivot by that much per minute."""
    m = PatientMotion(MotionParams(drift_mm_per_min=[6.0, 0.0, -3.0], drift_deg_per_min=1.0))
    assert np.allclose(m.world_T_mri(30.0)[:3, 3], [3.0, 0.0, -1.5])
    m2 = PatientMotion(MotionParams(drift_mm_per_min=5.0, seed=8))
    assert np.linalg.norm(m2.world_T_mri(120.0)[:3, 3]) == pytest.approx(10.0)


def test_motion_seeded_and_replayable():
    """Same seed -> same motion, other seed -> other; draw_params replays it exactly (via JSON)."""
    p = dict(placement_random_translation_mm=50.0, placement_random_rotation_deg=10.0,
             drift_mm_per_min=2.0, drift_deg_per_min=0.5, breathing_amplitude_mm=1.0,
             breathing_phase_deg=None)
    t = np.linspace(0, 100, 11)
    a, b = PatientMotion(MotionParams(seed=1, **p)), PatientMotion(MotionParams(seed=1, **p))
    c = PatientMotion(MotionParams(seed=2, **p))
    assert np.array_equal(a.world_T_mri(t), b.world_T_mri(t))
    assert not np.allclose(a.world_T_mri(t), c.world_T_mri(t))
    replay = PatientMotion.from_draw_params(json.loads(json.dumps(a.draw_params())))
    assert np.allclose(replay.world_T_mri(t), a.world_T_mri(t), atol=1e-12)
    shift = np.linalg.norm(a.world_T_mri0[:3, 3])
    assert 0.0 < shift <= 50.0
    assert 0.0 < tf.rotation_error_deg(a.world_T_mri0, np.eye(4)) <= 10.0


# --------------------------------------------------------------------------------------------------
# All together


def test_tracked_sweep_on_breathing_patient(phantom, dyn):
    """Noise-free tracking of a sweep on a moving patient gives world_T_mri @ mri_T_probetip."""
    motion = PatientMotion(MotionParams(breathing_amplitude_mm=2.0, drift_mm_per_min=1.0,
                                        world_T_mri0=tf.from_euler_deg([90, 0, 0], t=[0, 0, 900])))
    fn = world_pose_fn(dyn, motion)
    calib = ProbeCalibration()
    src = SimPoseSource(fn, calib, TrackingParams(marker_noise_mm=0.0), dyn.t_start_s, dyn.t_end_s)
    a = src.arrays()
    t = src.true_times_s
    expected = motion.world_T_mri(t) @ dyn.at(t)
    assert np.abs(world_T_probetip(a["positions_mm"], calib) - expected).max() < 1e-9
    assert np.allclose(fn(t[5]), expected[5])
    fixed = world_pose_fn(dyn, np.eye(4))
    assert np.allclose(fixed(t[:3]), dyn.at(t[:3]))


def test_motion_params_from_scenario():
    """motion_params_from_scenario places the patient as the scenario's placement section says."""
    from sim.motion import motion_params_from_scenario
    from sim.scenario import validate

    scn = validate({"seed": 5, "placement": {"translation_mm": [10, 20, 900],
                                             "rotation_deg": [90, 0, 0]},
                    "motion": {"breathing_amplitude_mm": 1.5}})
    m = PatientMotion(motion_params_from_scenario(scn))
    assert np.allclose(m.world_T_mri0, tf.from_euler_deg([90, 0, 0], t=[10, 20, 900]))
    assert m.draw_params()["breathing_amplitude_mm"] == 1.5 and m.draw_params()["seed"] == 5
