"""The twin's posture change (sim/posture.py): a flexed spine at the puncture, the MRI's neutral."""

import numpy as np
import pytest

from lpguide.geometry.transforms import apply, invert, rotation_error_deg
from sim.posture import flexed_phantom, flexion_transforms, joint_centres, reference_level


def test_reference_level_is_the_middle_lumbar_vertebra():
    assert reference_level(["L1", "L2", "L3", "L4", "L5", "S1"]) == "L3"
    assert reference_level(["L2", "L3", "L4"]) == "L3"


def test_each_joint_adds_the_flexion_and_the_reference_stays(kyoto_coarse):
    T = flexion_transforms(kyoto_coarse, 8.0)
    lv = kyoto_coarse.levels
    assert np.allclose(T["L3"], np.eye(4))
    for a, b in zip(lv[:-1], lv[1:]):
        assert rotation_error_deg(T[a], T[b]) == pytest.approx(8.0, abs=1e-6)
        # the joint's centre is where the two vertebrae still meet
        c = joint_centres(kyoto_coarse)[a, b]
        assert np.allclose(apply(T[a], c[None]), apply(T[b], c[None]), atol=1e-6)
    assert np.allclose(flexion_transforms(kyoto_coarse, 0.0)["L1"], np.eye(4))


def test_flexion_opens_the_interspinous_gaps(kyoto_coarse):
    """Flexion separates the spinous processes (every gap wider), the reference vertebra's own
    landmarks do not move, and each target moves half-way between its two vertebrae."""
    flexed, T = flexed_phantom(kyoto_coarse, 8.0)
    n, f = kyoto_coarse.landmarks, flexed.landmarks
    lv = [k for k in kyoto_coarse.levels if k in n.spinous_tips]
    for a, b in zip(lv[:-1], lv[1:]):
        d0 = np.linalg.norm(n.spinous_tips[a] - n.spinous_tips[b])
        d1 = np.linalg.norm(f.spinous_tips[a] - f.spinous_tips[b])
        assert d1 > d0 + 3.0, (a, b, d0, d1)
    assert np.allclose(f.spinous_tips["L3"], n.spinous_tips["L3"])
    for name, p in n.interspinous_targets.items():
        a, b = name.split("/")
        half = 0.5 * (apply(T[a], p[None]) + apply(T[b], p[None]))[0]
        assert np.linalg.norm(f.interspinous_targets[name] - half) < 0.5
    # the bones move with their transforms; the skin the probe rests on does not
    v0 = np.asarray(kyoto_coarse.bones["L5"].vertices)
    assert np.allclose(apply(invert(T["L5"]), np.asarray(flexed.bones["L5"].vertices)), v0, atol=1e-6)
    assert flexed.skin is kyoto_coarse.skin


def _flexed_sweep(phantom):
    """The spine flexed 8 deg per level, its midline's visible bone as a sweep's cloud in a
    world placed by ``W``, and the neutral MRI's visible surface: ``(flexed, W, us, pts, nrm)``."""
    from lpguide.geometry.transforms import from_axis_angle, make_transform
    from lpguide.registration import posterior_visible_cloud

    flexed, _ = flexed_phantom(phantom, 8.0)
    W = make_transform(from_axis_angle([0.2, 1.0, 0.1], 20.0)[:3, :3], [50.0, -30.0, 800.0])
    seen, _ = posterior_visible_cloud(flexed.bone_mesh(), spacing_mm=1.0)
    mid = np.mean([p[0] for p in phantom.landmarks.spinous_tips.values()])
    us = apply(W, seen[np.abs(seen[:, 0] - mid) < 25]) + np.random.default_rng(0).normal(0, 0.2, (1, 3))
    pts, nrm = posterior_visible_cloud(phantom.bone_mesh(), spacing_mm=1.0)
    return flexed, W, us, pts, nrm


def test_per_vertebra_registration_follows_the_flexed_spine(kyoto_coarse):
    """The sweep sees the spine flexed 8 deg per level; the rigid registration (right at L3)
    misses the outer levels by millimetres, the per-vertebra refinement brings every target
    back under 1 mm, and the targets farthest from L3 gain the most."""
    from lpguide.registration.per_vertebra import register_per_vertebra

    flexed, W, us, pts, nrm = _flexed_sweep(kyoto_coarse)
    lm, true = kyoto_coarse.landmarks, flexed.landmarks
    pv = register_per_vertebra(us, pts, nrm, W, lm.alignment_centres, lm.interspinous_targets)
    rigid, per_v = {}, {}
    for k, p in lm.interspinous_targets.items():
        t = apply(W, true.interspinous_targets[k][None])[0]
        rigid[k] = np.linalg.norm(apply(W, p[None])[0] - t)
        per_v[k] = np.linalg.norm(apply(pv.world_T_target[k], p[None])[0] - t)
    assert max(per_v.values()) < 1.0, per_v
    assert max(rigid.values()) > 5.0, rigid
    assert per_v["L1/L2"] < rigid["L1/L2"] - 3.0
    # the MRI deformed into the per-vertebra shape: its targets where the flexed ones are, its
    # bone on the flexed bone (what the guidance then draws with)
    bone_d, targets_d = pv.deform(kyoto_coarse.bone_mesh(), lm.interspinous_targets)
    for k, p in targets_d.items():
        assert np.linalg.norm(p - true.interspinous_targets[k]) < 1.0, k
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(flexed.bone_mesh().vertices)).query(np.asarray(bone_d.vertices)[::50])
    assert np.median(d) < 1.0
    assert pv.correction_mm(lm.interspinous_targets)["L1/L2"] > 5.0


def test_the_deformed_model_fits_the_flexed_sweep_better_than_the_rigid(kyoto_coarse):
    """What the gate checks under flexion: the fit of the model the guidance draws with. The
    rigid registration of a flexed sweep leaves much of it unexplained (31 % within 3 mm); the
    MRI deformed per vertebra explains nearly all of it (88 % on the real-shaped vertebrae, whose
    carved joints and rims a 3 mm inlier distance does not all reach; 90+ % on the procedural),
    with a smaller RMSE."""
    from lpguide.registration import posterior_visible_cloud
    from lpguide.registration.icp import fit_quality
    from lpguide.registration.per_vertebra import register_per_vertebra

    flexed, W, us, pts, nrm = _flexed_sweep(kyoto_coarse)
    lm = kyoto_coarse.landmarks
    pv = register_per_vertebra(us, pts, nrm, W, lm.alignment_centres, lm.interspinous_targets)
    rigid = fit_quality(us, pts, W, 3.0)
    deformed, _ = posterior_visible_cloud(pv.deform(kyoto_coarse.bone_mesh(), lm.interspinous_targets)[0],
                                          spacing_mm=1.0)
    articulated = fit_quality(us, deformed, W, 3.0)
    assert articulated[0] > 0.85 and articulated[0] > rigid[0] + 0.4, (rigid, articulated)
    assert articulated[1] < rigid[1]
