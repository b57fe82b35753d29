"""Registration of a synthetic ultrasound sweep (world) to the phantom's MRI bone (mri): world_T_mri."""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.errors import LpguideError
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import (
    apply,
    from_axis_angle,
    invert,
    make_transform,
    random_transform,
    transform_error,
)
from lpguide.registration import (
    icp,
    landmark_free_init,
    mri_bone_cloud,
    posterior_visible_cloud,
    register,
    register_landmarks,
)

POSTERIOR = np.array([0.0, 1.0, 0.0])


def synthetic_sweep(mesh, landmarks, rng, noise_mm=0.4, outlier_frac=0.1, frame_step_mm=2.0):
    """US bone points (mri frame, mm) a horizontal probe swept caudally over the midline sees.

    Frames every ``frame_step_mm`` along z (random phase), 0.5 mm lateral samples within the 53 mm
    footprint, first bone hit of beams cast anteriorly, in-plane incidence below 70 deg, Gaussian
    noise, plus ``outlier_frac`` uniform outliers (speckle) in the sweep's bounding box.
    """
    ac = np.array(list(landmarks.alignment_centres.values()))
    x0 = ac[:, 0].mean()
    zs = np.arange(ac[:, 2].min() - 15, ac[:, 2].max() + 15, frame_step_mm) + rng.uniform(0, 2)
    xs = np.arange(x0 - 26.5, x0 + 26.5, 0.5)
    X, Z = np.meshgrid(xs, zs)
    origins = np.stack([X, np.full(X.shape, mesh.bounds[1, 1] + 30.0), Z], axis=-1)
    t, _ = MeshScene(mesh).first_hit(origins.reshape(-1, 3), -POSTERIOR)
    t = t.reshape(X.shape)
    with np.errstate(invalid="ignore"):
        slope = np.abs(np.gradient(np.where(np.isfinite(t), t, 1e6), 0.5, axis=1))
    ok = np.isfinite(t) & (slope < np.tan(np.radians(70.0)))
    pts = origins[ok] - t[ok, None] * POSTERIOR
    pts = pts + rng.normal(0.0, noise_mm, pts.shape)
    lo, hi = pts.min(axis=0) - 5.0, pts.max(axis=0) + 5.0
    return np.vstack([pts, rng.uniform(lo, hi, (int(outlier_frac * len(pts)), 3))])


def tre_mm(est, truth, targets):
    """Distances (mm) between the interspinous targets mapped by the estimate and by the truth."""
    return np.linalg.norm(apply(est, targets) - apply(truth, targets), axis=1)


@pytest.fixture(scope="module")
def case(kyoto_coarse):
    """Kyoto phantom (1 mm mesh), true world_T_mri, sweep in world, noisy landmark captures."""
    ph = kyoto_coarse
    mesh, lm = ph.bone_mesh(), ph.landmarks
    rng = np.random.default_rng(0)
    T = random_transform(rng, 20.0, 50.0)
    T[:3, 3] += [0.0, 0.0, 900.0]
    us = apply(T, synthetic_sweep(mesh, lm, rng))
    lm_us = {k: apply(T, v) + rng.normal(0.0, 2.5, 3) for k, v in lm.alignment_centres.items()}
    return {
        "mesh": mesh, "lm": lm, "T": T, "us": us, "lm_us": lm_us, "rng": rng,
        "targets": np.array(list(lm.interspinous_targets.values())),
        "visible": posterior_visible_cloud(mesh), "whole": mri_bone_cloud(mesh),
    }


def test_posterior_visible_cloud_is_first_hit_facing_probe(case):
    """Visible points lie on the bone, face the probe and nothing is above them."""
    pts, nrm = case["visible"]
    scene = MeshScene(case["mesh"])
    assert len(pts) > 5000
    assert np.all(nrm @ POSTERIOR >= np.cos(np.radians(75.0)) - 1e-6)
    assert np.abs(scene.distance(pts)).max() < 0.05
    t, _ = scene.first_hit(pts + 0.05 * POSTERIOR, POSTERIOR)
    assert np.mean(np.isfinite(t)) < 0.01
    more, _ = posterior_visible_cloud(case["mesh"], tilts_deg=(-20, 20))
    assert len(more) > len(pts)


def test_landmarks_only_and_errors(case):
    """Kabsch is exact on exact landmarks; noisy captures leave a weak roll; too few levels raise."""
    lm, T = case["lm"], case["T"]
    exact = {k: apply(T, v) for k, v in lm.alignment_centres.items()}
    r = register_landmarks(exact, lm.alignment_centres)
    assert max(transform_error(r.world_T_mri, T)) < 1e-6
    r = register_landmarks(case["lm_us"], lm.alignment_centres)
    assert r.history["roll_weak"] and r.inlier_rmse_mm < 5.0
    # the real vertebrae's four centres lie closer to one line than the procedural ones' (second
    # singular value 1.4 against 2.3 mm) and 10-13 mm in front of the targets, so 2.5 mm capture
    # noise rolls the targets further: median 3.7-9.3 mm over four draws (procedural 1.4-3.6 mm)
    assert np.median(tre_mm(r.world_T_mri, T, case["targets"])) < 10.0
    with pytest.raises(LpguideError, match="L1"):
        register_landmarks({"L1": exact["L1"], "L2": exact["L2"]}, lm.alignment_centres)
    with pytest.raises(LpguideError, match="landmark"):
        register(case["us"], case["whole"], None, None, "thesis")


def test_icp_result_is_world_T_mri(case):
    """ICP from a perturbed start returns world_T_mri: it maps MRI points onto the world truth."""
    T, pts_n = case["T"], case["visible"]
    init = T @ from_axis_angle([1, 2, 3], 4.0, [3.0, -2.0, 4.0])
    r = icp(case["us"], *pts_n, init, method="point-to-plane", robust_kernel="tukey")
    p_mri = case["lm"].interspinous_targets["L3/L4"]
    assert np.linalg.norm(apply(r.world_T_mri, p_mri) - apply(T, p_mri)) < 0.5
    inliers = apply(invert(r.world_T_mri), case["us"])
    assert np.median(MeshScene(case["mesh"]).distance(inliers)) < 0.6
    assert 0.8 < r.fitness <= 0.92 and r.iterations > 0


def test_thesis_variant_recovers_transform(case):
    """Thesis (landmarks + point-to-point ICP on the whole bone) is within 1 deg / 1 mm from
    captures 1 mm off. (At the case's 2.5 mm its initial roll is often outside point-to-point ICP's
    reach on the real vertebrae: 3 of 4 draws ended 13-24 mm off; the robust variant's roll
    hypotheses recover them, ``test_robust_resolves_weak_roll_where_thesis_fails``.)"""
    T, lm = case["T"], case["lm"]
    rng = np.random.default_rng(1)
    lm_us = {k: apply(T, v) + rng.normal(0.0, 1.0, 3) for k, v in lm.alignment_centres.items()}
    r = register(case["us"], case["whole"], lm_us, lm.alignment_centres, "thesis")
    rot, trans = transform_error(r.world_T_mri, case["T"])
    assert rot < 1.0 and trans < 1.0
    assert tre_mm(r.world_T_mri, case["T"], case["targets"]).max() < 1.0


def test_robust_variant_at_least_as_good_with_outliers(case):
    """Robust (point-to-plane + Tukey, visible cloud) beats 0.5 mm TRE with 10% outliers."""
    lm_mri = case["lm"].alignment_centres
    thesis = register(case["us"], case["whole"], case["lm_us"], lm_mri, "thesis")
    robust = register(case["us"], case["visible"], case["lm_us"], lm_mri, "robust")
    e_t = tre_mm(thesis.world_T_mri, case["T"], case["targets"])
    e_r = tre_mm(robust.world_T_mri, case["T"], case["targets"])
    assert e_r.max() < 0.5 and np.median(e_r) <= np.median(e_t) + 0.05
    assert robust.history["landmark_outliers"] == []


def test_robust_resolves_weak_roll_where_thesis_fails(case):
    """Landmarks rolled 60 deg about the spine move < 6 mm: thesis ICP fails, robust recovers."""
    lm_mri, T = case["lm"].alignment_centres, case["T"]
    c = np.mean(list(lm_mri.values()), axis=0)
    roll = make_transform(t=c) @ from_axis_angle([0, 0, 1], 60.0) @ make_transform(t=-c)
    lm_us = {k: apply(T @ roll, v) for k, v in lm_mri.items()}
    shift = [np.linalg.norm(lm_us[k] - apply(T, v)) for k, v in lm_mri.items()]
    assert max(shift) < 6.0  # within what capture noise could do
    thesis = register(case["us"], case["whole"], lm_us, lm_mri, "thesis")
    robust = register(case["us"], case["visible"], lm_us, lm_mri, "robust")
    assert transform_error(thesis.world_T_mri, T)[0] > 5.0 and thesis.fitness < 0.85
    assert tre_mm(robust.world_T_mri, T, case["targets"]).max() < 0.5


def test_landmark_free_recovers_transform(case):
    """No landmarks: PCA/FPFH initialisation + robust ICP recovers world_T_mri."""
    r = register(case["us"], case["mesh"], None, None, "landmark-free")
    assert tre_mm(r.world_T_mri, case["T"], case["targets"]).max() < 0.5
    assert r.fitness > 0.85


def test_robust_falls_back_without_enough_landmarks(case):
    """Robust with two landmark levels goes landmark-free and says why."""
    lm_us = {k: case["lm_us"][k] for k in ("L1", "L2")}
    r = register(case["us"], case["visible"], lm_us, case["lm"].alignment_centres, "robust")
    assert "L1" in r.history["init_error"]
    assert tre_mm(r.world_T_mri, case["T"], case["targets"]).max() < 0.5


def test_swapped_landmark_detected(case):
    """Swapped L2/L3 captures: robust still registers and flags exactly those two levels."""
    lm_us = dict(case["lm_us"])
    lm_us["L2"], lm_us["L3"] = lm_us["L3"], lm_us["L2"]
    r = register(case["us"], case["visible"], lm_us, case["lm"].alignment_centres, "robust")
    assert tre_mm(r.world_T_mri, case["T"], case["targets"]).max() < 0.5
    assert r.history["landmark_outliers"] == ["L2", "L3"]


def test_deterministic(case):
    """The landmark-free initialisation and the robust registration repeat exactly."""
    a = landmark_free_init(case["us"], *case["visible"])
    b = landmark_free_init(case["us"], *case["visible"])
    assert a.history["best"] == b.history["best"]
    np.testing.assert_allclose(a.world_T_mri, b.world_T_mri, atol=1e-9)
    r1 = register(case["us"], case["visible"], case["lm_us"], case["lm"].alignment_centres)
    r2 = register(case["us"], case["visible"], case["lm_us"], case["lm"].alignment_centres)
    np.testing.assert_allclose(r1.world_T_mri, r2.world_T_mri, atol=1e-9)
