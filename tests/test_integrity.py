"""Integrity checks that do not trust the registration's fit: each one alone, against a registration
that fits well but is wrong (flip, mirror, lift off the skin, roll, one-level shift), and the
predicted error bound against Monte Carlo.

The scene: the ssm-mean phantom placed in a ``world`` by a known ``world_T_mri``, a transverse
registration sweep of probe poses on its skin, and the sweep's "ultrasound" bone points taken
from the MRI surface the probe can see (with 0.3 mm noise), so that every geometric fact is known.
"""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.calibration import ProbeCalibration, world_T_image
from lpguide.config import ErrorModel, IntegrityLimits
from lpguide.geometry.transforms import apply, from_axis_angle, invert, make_transform
from lpguide.integrity.anatomy import (
    FramePlausibility,
    check_registration,
    face_image_mm,
    targets_moved_mm,
)
from lpguide.integrity.bound import (
    calibration_covariance,
    filter_covariance,
    predicted_bound,
    predicted_covariances,
    quantile_norm,
    tracking_covariance,
)
from lpguide.integrity.consistency import edge_consistency
from lpguide.registration.alternatives import registration_alternatives
from lpguide.registration.surface import posterior_visible_cloud

pytestmark = pytest.mark.shared_data

WORLD_T_MRI = make_transform(from_axis_angle([0.3, 1.0, 0.2], 25.0)[:3, :3], [120.0, -40.0, 900.0])


def _image_pose(face_mri: np.ndarray, calib: ProbeCalibration, world_T_mri: np.ndarray,
                transverse: bool = True) -> np.ndarray:
    """world_T_image of a probe whose face centre sits at ``face_mri``, beam anterior (-y)."""
    x = np.array([1.0, 0, 0]) if transverse else np.array([0, 0, -1.0])  # along the array
    y = np.array([0, -1.0, 0])  # down the beam
    R = np.column_stack([x, y, np.cross(x, y)])
    origin = face_mri - R @ face_image_mm(calib)
    return world_T_mri @ make_transform(R, origin)


@pytest.fixture(scope="module")
def scene(ssm_mean):
    ph = ssm_mean
    calib = ProbeCalibration()
    bone = ph.bone_mesh()
    lm = ph.landmarks
    skin_v = np.asarray(ph.skin.vertices)
    poses = []
    for tip in lm.spinous_tips.values():
        tip = np.asarray(tip, float)
        near = skin_v[np.argmin(np.linalg.norm(skin_v[:, [0, 2]] - tip[[0, 2]], axis=1))]
        poses.append(_image_pose(np.array([tip[0], near[1], tip[2]]), calib, WORLD_T_MRI))
    pts, nrm = posterior_visible_cloud(bone, spacing_mm=1.0)
    rng = np.random.default_rng(3)
    # the sweep sees the posterior surface near the midline (the probe's 53 mm field)
    keep = np.abs(pts[:, 0] - np.mean([p[0] for p in lm.spinous_tips.values()])) < 25
    us = apply(WORLD_T_MRI, pts[keep]) + rng.normal(0, 0.3, (int(keep.sum()), 3))
    captures = {k: apply(WORLD_T_MRI, np.asarray(v, float)[None])[0] for k, v in lm.alignment_centres.items()}
    targets = np.array(list(lm.interspinous_targets.values()))
    return dict(ph=ph, calib=calib, poses=np.array(poses), us=us, visible=(pts, nrm), lm=lm,
                captures=captures, targets=targets,
                plaus=FramePlausibility(ph.skin, face_image_mm(calib), IntegrityLimits()))


def _about_targets(scene, R: np.ndarray) -> np.ndarray:
    """WORLD_T_MRI moved by rotation R (mri frame) about the targets' centroid."""
    c = scene["targets"].mean(0)
    return WORLD_T_MRI @ make_transform(t=c) @ R @ make_transform(t=-c)


def test_the_true_registration_is_plausible(scene):
    r = check_registration(WORLD_T_MRI, scene["poses"], scene["plaus"],
                           landmarks_us=scene["captures"], landmarks_mri=scene["lm"].alignment_centres)
    assert r.ok, r.problems
    assert r.details["probe_tilt_deg_median"] < 1 and r.details["skin_gap_mm_median"] < 2
    assert r.details["cranial_angle_deg"] < 1


def test_a_flip_about_the_spine_is_impossible(scene):
    """Spinous processes away from the probe: the beam points posterior in the MRI."""
    T = _about_targets(scene, from_axis_angle([0, 0, 1], 180.0))
    r = check_registration(T, scene["poses"], scene["plaus"])
    assert any("flipped" in p for p in r.problems), r.problems


def test_a_spine_running_the_wrong_way_is_impossible(scene):
    """Turned 180 deg about the AP axis: the beam is fine, the cranial direction is not; caught
    from two landmark captures, or from the sweep's declared direction without them."""
    T = _about_targets(scene, from_axis_angle([0, 1, 0], 180.0))
    r = check_registration(T, scene["poses"], scene["plaus"], landmarks_us=scene["captures"],
                           landmarks_mri=scene["lm"].alignment_centres)
    assert r.problems and all("cranial" in p for p in r.problems), r.problems
    levels = list(scene["lm"].spinous_tips)
    r = check_registration(T, scene["poses"], scene["plaus"], landmarks_mri=scene["lm"].alignment_centres,
                           sweep={"from": levels[0], "to": levels[-1]})
    assert r.problems and "sweep" in r.problems[0]
    r = check_registration(WORLD_T_MRI, scene["poses"], scene["plaus"],
                           landmarks_mri=scene["lm"].alignment_centres, sweep={"from": levels[0], "to": levels[-1]})
    assert r.ok
    # no captures and no declared sweep: the check is said not to have been made
    r = check_registration(T, scene["poses"], scene["plaus"])
    assert r.ok and any("not checked" in w for w in r.warnings)


def test_a_registration_off_the_skin_is_impossible(scene):
    """Moved 20 mm anterior: the probe face would sit inside the body."""
    T = WORLD_T_MRI @ make_transform(t=[0, 20.0, 0])
    r = check_registration(T, scene["poses"], scene["plaus"])
    assert len(r.problems) == 1 and "skin" in r.problems[0]
    assert scene["plaus"].problem(T, scene["poses"][0]).startswith("implausible registration: the probe face")
    assert scene["plaus"].problem(WORLD_T_MRI, scene["poses"][0]) == ""


def test_the_alternatives_find_a_better_fit(scene):
    """A flipped or rolled registration that ICP left in a local minimum: its alternatives fit better."""
    kw = dict(landmarks_us=None, landmarks_mri=None)
    right = registration_alternatives(scene["us"], *scene["visible"], WORLD_T_MRI, scene["targets"],
                                      landmarks_us=scene["captures"], landmarks_mri=scene["lm"].alignment_centres)
    assert right.problem == "", right.to_dict()
    assert right.score > 0.9
    flipped = _about_targets(scene, from_axis_angle([0, 0, 1], 180.0))
    r = registration_alternatives(scene["us"], *scene["visible"], flipped, scene["targets"], **kw)
    assert "not the best fit" in r.problem and "flip" in r.problem, r.to_dict()
    # a 15 deg roll passes the anatomy checks (the beam is still over the back) ...
    rolled = _about_targets(scene, from_axis_angle([0, 0, 1], 15.0))
    assert check_registration(rolled, scene["poses"], scene["plaus"]).ok
    # ... but not the alternatives, though it barely moves the targets (it moves the bone)
    r = registration_alternatives(scene["us"], *scene["visible"], rolled, scene["targets"], **kw)
    assert "not the best fit" in r.problem and "roll" in r.problem, r.to_dict()
    shifted = WORLD_T_MRI @ make_transform(t=[0, 0, float(np.median(np.diff(np.sort(scene["targets"][:, 2]))))])
    r = registration_alternatives(scene["us"], *scene["visible"], shifted, scene["targets"], **kw)
    assert r.problem, r.to_dict()


def test_landmark_captures_rule_out_a_level_shift(scene):
    """With labelled captures a one-level shift moves the landmarks 30+ mm from where they were
    captured, so it is no rival; the report says so for every shift hypothesis."""
    r = registration_alternatives(scene["us"], *scene["visible"], WORLD_T_MRI, scene["targets"],
                                  landmarks_us=scene["captures"], landmarks_mri=scene["lm"].alignment_centres)
    shifts = [a for a in r.alternatives if a.name.startswith("shift")]
    assert len(shifts) == 2
    assert all(a.ruled_out_by_landmarks or a.separation_mm <= 2.0 for a in shifts)


def test_targets_moved():
    P = np.array([[0.0, 0, 0], [0, 0, 40]])
    assert targets_moved_mm(np.eye(4), make_transform(t=[3, 4, 0]), P) == pytest.approx(5.0)
    R = from_axis_angle([1, 0, 0], 90.0)
    assert targets_moved_mm(np.eye(4), R, P) == pytest.approx(40 * np.sqrt(2))


def test_edge_consistency():
    e = np.array([10, 10, 10, np.nan, 50, np.nan])
    m = np.array([10, 11, 30, 20, np.nan, np.nan])
    c = edge_consistency(e, m, row_spacing_mm=0.5, tol_mm=1.0)  # 1 mm = 2 rows
    assert (c.n_edges, c.n_bone) == (4, 4)
    assert c.explained_edges == pytest.approx(0.5) and c.explained_bone == pytest.approx(0.5)
    none = edge_consistency(np.full(4, np.nan), np.full(4, np.nan), 0.5, 1.0)
    assert np.isnan(none.explained_edges) and np.isnan(none.explained_bone)


# -- the predicted error ------------------------------------------------------------------------

def test_quantile_norm_matches_the_chi_distribution():
    """Isotropic sigma: |e| is chi with 3 dof, 95 % quantile 2.7955 sigma; one axis: 1.96 sigma."""
    assert quantile_norm(np.eye(3) * 4.0) == pytest.approx(2.7955 * 2.0, rel=0.03)
    assert quantile_norm(np.diag([1.0, 0, 0])) == pytest.approx(1.96, rel=0.03)
    assert quantile_norm(np.zeros((3, 3))) == 0.0


def test_quantile_norms_are_each_quantile_norm():
    """The frame's targets at once: each value exactly that of one matrix at a time, sampled,
    eigendecomposed and quantiled on its own (singular matrices too)."""
    from lpguide.integrity.bound import _Z, quantile_norms

    def one(c):
        w, V = np.linalg.eigh(0.5 * (c + c.T))
        return float(np.quantile(np.linalg.norm(_Z @ (V * np.sqrt(np.clip(w, 0.0, None))).T, axis=1), 0.95))

    rng = np.random.default_rng(4)
    covs = [a @ a.T for a in rng.standard_normal((20, 3, 3)) * rng.uniform(0.01, 5.0, (20, 1, 1))]
    covs += [np.diag([2.0, 0.0, 0.5]), np.zeros((3, 3))]
    got = quantile_norms(np.array(covs))
    assert got.shape == (22,) and np.array_equal(got, [one(c) for c in covs])
    assert [quantile_norm(c) for c in covs] == list(got)
    assert quantile_norms(np.zeros((0, 3, 3))).shape == (0,)


def test_tracking_covariance_matches_monte_carlo():
    """Marker noise through the cuff and the calibration to an image point: linear propagation
    against 4000 noisy triads."""
    calib = ProbeCalibration()
    wTp = make_transform(from_axis_angle([1, 2, 3], 40.0)[:3, :3], [10.0, 20.0, 30.0])
    markers = apply(wTp, calib.markers_probetip)
    q0 = np.array([20.0, 60.0, 0.0])  # an image point 60 mm deep
    x = apply(world_T_image(markers, calib), q0[None])[0]
    sigma = 0.3
    C = tracking_covariance(markers, calib, q0, sigma)
    rng = np.random.default_rng(0)
    errs = np.array([apply(invert(world_T_image(markers + rng.normal(0, sigma, (3, 3)), calib)), x[None])[0] - q0
                     for _ in range(4000)])
    C_mc = np.cov(errs.T)
    assert np.sqrt(np.trace(C)) == pytest.approx(np.sqrt(np.trace(C_mc)), rel=0.08)
    assert np.abs(C - C_mc).max() < 0.1 * np.abs(C_mc).max()
    # deeper points move more (the lever arm of the triad's rotation noise)
    deep = tracking_covariance(markers, calib, np.array([20.0, 120.0, 0.0]), sigma)
    assert np.trace(deep) > np.trace(C)


def test_filter_and_calibration_covariances():
    """A pure rotation error about a pivot moves a point by omega x (p - pivot); a translation
    error by itself; the calibration's rotation acts about the probe face."""
    P6 = np.diag([0, 0, np.radians(1.0) ** 2, 0, 0, 0])  # 1 deg about z
    C = filter_covariance(P6, np.zeros(3), np.array([10.0, 0, 0]))
    assert C[1, 1] == pytest.approx((10 * np.radians(1.0)) ** 2) and C[0, 0] == pytest.approx(0)
    C = filter_covariance(np.diag([0, 0, 0, 1.0, 4.0, 9.0]), np.zeros(3), np.array([5.0, 5, 5]))
    assert np.allclose(C, np.diag([1.0, 4.0, 9.0]))
    face = np.array([26.5, 0, 0])
    assert np.allclose(calibration_covariance(face, face, 0.5, 3.0), 0.25 * np.eye(3))
    deep = calibration_covariance(face + [0, 50.0, 0], face, 0.0, 1.0)
    assert deep[0, 0] == pytest.approx((50 * np.radians(1.0)) ** 2) and deep[1, 1] == pytest.approx(0)


def test_predicted_bound_in_plane_refinement_keeps_only_the_out_of_plane_part():
    calib = ProbeCalibration()
    wTi = world_T_image(calib.markers_probetip, calib)
    T = np.eye(4)
    target = apply(wTi, np.array([[26.0, 50.0, 0.0]]))[0]
    P6 = np.diag([1e-5] * 3 + [1.0, 1.0, 1.0])
    model = ErrorModel(calibration_sigma_mm=0.5, calibration_sigma_deg=0.5, sound_speed_sigma=0.0)
    b_raw, C_raw = predicted_bound(P6, target, T, wTi, calib, target, face_image_mm(calib), model, 0.2, False)
    b_ref, C_ref = predicted_bound(P6, target, T, wTi, calib, target, face_image_mm(calib), model, 0.2, True)
    assert C_ref[2, 2] == pytest.approx(C_raw[2, 2])
    assert C_ref[0, 0] == pytest.approx(model.in_plane_sigma_mm**2)
    assert b_ref < b_raw
    assert b_raw == pytest.approx(quantile_norm(C_raw))


def test_the_in_plane_step_widens_the_in_plane_error_of_each_target_by_its_own_step():
    """A refinement that moved a target 2 mm in the plane says the filter and the frame's edges
    disagree by that much there: with the default share (0.5) its in-plane variance grows by
    (0.5 * 2)^2 per axis; a target the step did not move keeps the floor; out of the plane
    nothing changes."""
    calib = ProbeCalibration()
    wTi = world_T_image(calib.markers_probetip, calib)
    targets = apply(wTi, np.array([[26.0, 50.0, 0.0], [10.0, 60.0, 0.0]]))
    P6 = np.diag([1e-5] * 3 + [1.0, 1.0, 1.0])
    model = ErrorModel(calibration_sigma_mm=0.5, calibration_sigma_deg=0.5, sound_speed_sigma=0.0)
    args = (P6, targets[0], np.eye(4), wTi, calib, targets, face_image_mm(calib), model, 0.2, True)
    C0 = predicted_covariances(*args)
    C = predicted_covariances(*args, in_plane_step_mm=np.array([2.0, 0.0]))
    floor = model.in_plane_sigma_mm**2
    assert C[0, 0, 0] == pytest.approx(floor + 1.0) and C[0, 1, 1] == pytest.approx(floor + 1.0)
    assert C[1, 0, 0] == pytest.approx(floor) and np.allclose(C[:, 2, 2], C0[:, 2, 2])
    assert quantile_norm(C[0]) > quantile_norm(C0[0]) + 0.5
    # without the in-plane refinement the step is not known and is not used
    raw = args[:-1] + (False,)
    assert np.allclose(predicted_covariances(*raw, in_plane_step_mm=np.array([2.0, 0.0])),
                       predicted_covariances(*raw))


def test_the_speed_of_sound_widens_the_in_plane_error_with_the_distance_from_the_edges():
    """The image stretched in depth by an unknown speed of sound: a frame refined on edges 30 mm
    above a target leaves it off by ``sound_speed_sigma`` x 30 mm per in-plane axis, a target
    level with the edges' centroid is not moved, and out of the plane nothing changes; without
    edges the stretch counts along the beam from the probe face."""
    calib = ProbeCalibration()
    wTi = world_T_image(calib.markers_probetip, calib)
    targets = apply(wTi, np.array([[26.0, 50.0, 0.0], [26.0, 20.0, 0.0]]))
    P6 = np.diag([1e-5] * 3 + [1.0, 1.0, 1.0])
    off = ErrorModel(calibration_sigma_mm=0.5, calibration_sigma_deg=0.5, sound_speed_sigma=0.0)
    on = ErrorModel(calibration_sigma_mm=0.5, calibration_sigma_deg=0.5, sound_speed_sigma=0.02)
    edges = np.array([26.0, 20.0])

    def cov(model, refined, centroid):
        return predicted_covariances(P6, targets[0], np.eye(4), wTi, calib, targets, face_image_mm(calib),
                                     model, 0.2, refined, edge_centroid_mm=centroid)

    C0, C = cov(off, True, edges), cov(on, True, edges)
    add = (0.02 * 30.0) ** 2
    assert C[0, 0, 0] == pytest.approx(C0[0, 0, 0] + add) and C[0, 1, 1] == pytest.approx(C0[0, 1, 1] + add)
    assert np.allclose(C[1], C0[1]) and np.allclose(C[:, 2, 2], C0[:, 2, 2])
    C0, C = cov(off, False, None), cov(on, False, None)
    assert C[0, 1, 1] == pytest.approx(C0[0, 1, 1] + (0.02 * 50.0) ** 2)
    assert C[0, 0, 0] == pytest.approx(C0[0, 0, 0])


def test_a_fit_that_disagrees_with_the_labelled_captures_is_withheld(scene):
    """The sweep fits the registration perfectly, but the captures were labelled one level off
    (each level captured over its caudal neighbour): a one-level shift meets the captures far
    better, so the fit and the labels disagree and neither may be trusted."""
    lm = scene["lm"]
    levels = sorted(lm.alignment_centres, key=lambda k: -lm.alignment_centres[k][2])  # cranial first
    wrong = {a: scene["captures"][b] for a, b in zip(levels[:-1], levels[1:])}
    r = registration_alternatives(scene["us"], *scene["visible"], WORLD_T_MRI, scene["targets"],
                                  landmarks_us=wrong, landmarks_mri=lm.alignment_centres)
    assert "disagrees with the landmark captures" in r.problem and "shift" in r.problem, r.to_dict()
    assert r.better is None  # nothing fits better: it is not corrected, only withheld


def test_the_surface_offset_measures_how_far_outside_the_mri_bone_the_ultrasound_lies():
    """Points 0.5 mm above a plane facing +z lie +0.5 mm outside; 0.3 mm under it, -0.3 mm; points
    beyond the distance limit do not count; the registration's transform is applied first."""
    import numpy as np

    from lpguide.geometry.transforms import make_transform
    from lpguide.integrity.surface import surface_offset_mm

    g = np.stack(np.meshgrid(np.arange(-10.0, 10.5, 1.0), np.arange(-10.0, 10.5, 1.0)), -1).reshape(-1, 2)
    surface = np.column_stack([g, np.zeros(len(g))])
    normals = np.tile([0.0, 0.0, 1.0], (len(g), 1))
    T = make_transform(np.eye(3), [100.0, 0.0, 0.0])  # mri -> world: 100 mm along x
    for dz in (0.5, -0.3):
        cloud = np.column_stack([g * 0.9 + [100.0, 0.0], np.full(len(g), dz)])
        off, n = surface_offset_mm(cloud, surface, normals, T)
        assert off == pytest.approx(dz, abs=1e-9) and n == len(g)
    far = np.array([[100.0, 0.0, 5.0]])
    assert surface_offset_mm(far, surface, normals, T, max_mm=3.0)[1] == 0
