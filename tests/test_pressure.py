"""Probe pressure in the twin (sim/pressure.py): the probe pressed into the back, the patient pushed."""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.geometry.transforms import invert, make_transform
from sim.motion import MotionParams, PatientMotion
from sim.pressure import PressureParams, ProbePressure, PushedMotion
from sim.trajectory import Trajectory


def _path(n: int = 40) -> Trajectory:
    """A probe moving along mri z over 80 s, its beam (probetip +y) anterior (mri -y), tilted."""
    t = np.linspace(0.0, 80.0, n)
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    R = np.array([[1.0, 0, 0], [0, -c, s], [0, -s, -c]])  # columns: array +x, beam, elevation
    poses = np.stack([make_transform(R, [0.0, 40.0, -60.0 + 3.0 * ti]) for ti in t])
    return Trajectory(t, poses, ["dynamic"] * n, {"kind": "test"})


def test_the_indentation_has_its_mean_and_variation():
    p = ProbePressure(PressureParams(press_mm=3.0, variation_mm=1.0, seed=4))
    d = p.depth_mm(np.linspace(0.0, 3000.0, 30001))
    assert d.min() >= 0.0
    assert d.mean() == pytest.approx(3.0, abs=0.1) and d.std() == pytest.approx(1.0, abs=0.1)
    assert abs(float(p.depth_mm(10.0)) - float(p.depth_mm(10.1))) < 0.2  # slow: a force, not a tremor
    assert ProbePressure(PressureParams()).params.is_off


def test_the_tracked_probe_went_the_whole_press_into_the_undisturbed_patient():
    """World probe pose with the press = the unpressed one moved the press along its beam; the
    patient moved push_share of it along the beam; the probe sits the rest into the phantom."""
    traj = _path()
    motion = PatientMotion(MotionParams(world_T_mri0=make_transform(np.eye(3), [0, 0, 900.0]),
                                        drift_mm_per_min=2.0, seed=3))
    pressure = ProbePressure(PressureParams(press_mm=3.0, variation_mm=1.5, push_share=0.3, seed=1))
    pushed, pressed = PushedMotion(motion, pressure, traj), pressure.pressed(traj)
    t = traj.times_s
    d = pressure.depth_mm(t)
    beam = traj.poses[:, :3, 1]
    world_before = motion.world_T_mri(t) @ traj.poses
    world_after = pushed.world_T_mri(t) @ pressed.poses
    np.testing.assert_allclose(world_after[:, :3, :3], world_before[:, :3, :3], atol=1e-12)
    along = np.einsum("nij,nj->ni", world_before[:, :3, :3], np.tile([0.0, 1.0, 0.0], (len(t), 1)))
    np.testing.assert_allclose(world_after[:, :3, 3] - world_before[:, :3, 3], along * d[:, None], atol=1e-9)
    # the patient: pushed by 0.3 d along the beam (in its own frame)
    moved = np.einsum("nij,njk->nik", invert(motion.world_T_mri(t)), pushed.world_T_mri(t))
    np.testing.assert_allclose(moved[:, :3, 3], beam * (0.3 * d)[:, None], atol=1e-9)
    # the probe in the phantom: 0.7 d deeper along its beam
    np.testing.assert_allclose(pressed.poses[:, :3, 3] - traj.poses[:, :3, 3], beam * (0.7 * d)[:, None],
                               atol=1e-9)
    assert pushed.draw_params()["probe_pressure"]["push_share"] == 0.3


def test_a_scenario_without_pressure_is_untouched():
    """The default scenario builds no pressure: the session keeps PatientMotion and its path."""
    from sim.pressure import pressure_params_from_scenario
    from sim.scenario import validate

    s = validate({})
    assert pressure_params_from_scenario(s, 0).is_off
    s = validate({"protocol": {"probe_press_mm": 3.0}})
    p = pressure_params_from_scenario(s, 0)
    assert not p.is_off and p.push_share == 0.3
