"""The sweep's halves registered on their own (lpguide.registration.repeatability): what their
difference measures, and what the pipeline's filter does with it."""

import numpy as np
import pytest

from lpguide.config import Local6DofConfig
from lpguide.geometry.transforms import apply, from_axis_angle, make_transform
from lpguide.registration import Local6DofTracker, posterior_visible_cloud
from lpguide.registration.repeatability import split_sweep

WORLD_T_MRI = make_transform(from_axis_angle([1, 0, 0], 90.0)[:3, :3], [5.0, -20.0, 900.0])


@pytest.fixture(scope="module")
def sweep(kyoto_coarse):
    """A cranio-caudal sweep of 24 frames, 2 s apart: the midline's visible bone in 24 slabs."""
    pts, nrm = posterior_visible_cloud(kyoto_coarse.bone_mesh(), spacing_mm=1.0)
    tips = np.array(list(kyoto_coarse.landmarks.spinous_tips.values()))
    near = np.abs(pts[:, 0] - tips[:, 0].mean()) < 25
    z = pts[near, 2]
    edges = np.linspace(z.max(), z.min(), 25)
    frames = [pts[near][(z <= a) & (z > b)] for a, b in zip(edges[:-1], edges[1:])]
    pivot = np.array(list(kyoto_coarse.landmarks.interspinous_targets.values())).mean(0)
    return dict(surface=(pts, nrm), frames=frames, times=2.0 * np.arange(24), pivot=pivot)


def _world(frames, motion=None, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k, f in enumerate(frames):
        p = apply(WORLD_T_MRI, f) + rng.normal(0, 0.3, f.shape)
        out.append(p if motion is None else apply(motion(k), p))
    return out


def test_a_still_patient_gives_a_small_difference(sweep):
    s = split_sweep(_world(sweep["frames"]), sweep["times"], *sweep["surface"], WORLD_T_MRI, sweep["pivot"])
    assert s is not None and s.seconds_apart == pytest.approx(24.0)
    assert np.degrees(np.linalg.norm(s.delta[:3])) < 0.3
    assert np.linalg.norm(s.delta[3:]) < 0.3


def test_a_patient_shifting_along_the_spine_mid_sweep_shows(sweep):
    """The second half taken 3 mm further caudal than the first (the patient slid on the table):
    no rigid fit of the whole explains both, and the halves disagree by the 3 mm along the spine."""
    caudal = WORLD_T_MRI[:3, :3] @ np.array([0.0, 0.0, -1.0])
    shift = make_transform(t=3.0 * caudal)
    s = split_sweep(_world(sweep["frames"], lambda k: shift if k >= 12 else np.eye(4)), sweep["times"],
                    *sweep["surface"], WORLD_T_MRI, sweep["pivot"])
    assert s.delta[3:] @ caudal == pytest.approx(3.0, abs=0.5)
    assert np.sqrt(np.diag(s.covariance)[3:]) @ np.abs(caudal) == pytest.approx(3.0, abs=0.5)


def test_too_few_points_give_no_measure(sweep):
    few = [f[:5] for f in _world(sweep["frames"])]
    assert split_sweep(few, sweep["times"], *sweep["surface"], WORLD_T_MRI, sweep["pivot"]) is None


def test_the_filter_takes_the_measured_prior_and_rate(sweep):
    """The measured difference widens the filter's prior and its motion model, never narrows them."""
    pts, nrm = sweep["surface"]
    extra = np.diag([np.radians(0.5) ** 2] * 3 + [1.0] * 3)
    rate = np.array([1e-8] * 3 + [0.04] * 3)  # 0.2 mm per sqrt(s), twice the default
    plain = Local6DofTracker(WORLD_T_MRI, pts, nrm, sweep["pivot"], registration_frames=50)
    wide = Local6DofTracker(WORLD_T_MRI, pts, nrm, sweep["pivot"], registration_frames=50,
                            prior_extra=extra, process_rate=rate)
    assert np.allclose(wide.P, plain.P + extra)
    c = Local6DofConfig()
    q = Local6DofTracker.process_covariance(c, 10.0, rate)
    assert q[3, 3] == pytest.approx(0.4) and q[0, 0] == pytest.approx(np.radians(c.process_deg_per_sqrt_s) ** 2 * 10)


def _drift(v_mm_s, dt_s=2.0):
    """The patient moving at a constant world velocity: frame k taken k * dt_s into it."""
    return lambda k: make_transform(t=np.asarray(v_mm_s, float) * dt_s * k)


def test_a_one_way_sweep_does_not_see_a_steady_drift_across_it(sweep):
    """A steady lateral drift during a one-way cranio-caudal sweep shears the spine: each half
    takes it for a turn, their translations hardly differ, and the split gives no velocity."""
    lateral = WORLD_T_MRI[:3, :3] @ np.array([1.0, 0.0, 0.0])
    s = split_sweep(_world(sweep["frames"], _drift(0.05 * lateral)), sweep["times"], *sweep["surface"],
                    WORLD_T_MRI, sweep["pivot"])
    assert not s.revisits and s.velocity is None
    assert s.span_mm > 0.4 * s.length_mm
    assert abs(s.delta[3:] @ lateral) < 0.5 * 0.05 * s.seconds_apart  # most of the 1.2 mm unseen


def test_a_sweep_that_comes_back_measures_the_drift_velocity(sweep):
    """Down the spine and back up: the halves are the two passes over the same levels, and their
    difference over their time apart is the patient's velocity (here 3 mm/min laterally)."""
    frames = list(sweep["frames"]) + list(sweep["frames"])[::-1]
    times = 2.0 * np.arange(len(frames))
    lateral = WORLD_T_MRI[:3, :3] @ np.array([1.0, 0.0, 0.0])
    v = 0.05 * lateral
    s = split_sweep(_world(frames, _drift(v)), times, *sweep["surface"], WORLD_T_MRI, sweep["pivot"])
    assert s.revisits and s.span_mm < 0.1 * s.length_mm
    assert s.velocity == pytest.approx(v, abs=0.01)
    still = split_sweep(_world(frames), times, *sweep["surface"], WORLD_T_MRI, sweep["pivot"])
    assert still.revisits and np.linalg.norm(still.velocity) < 0.01
    assert s.to_dict()["revisits"] is True
    assert s.to_dict()["velocity_mm_s"] == pytest.approx(v, abs=0.01)  # in registration.json
