"""What a landmark capture measures (``pipeline.landmark_capture``): the centre of the probe's face
on the skin (``skin-contact``, the default) or the centroid of the bone edges found in the capture
frames (``bone-centroid``, the thesis' way), and the MRI points each is matched to."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from lpguide.anatomy import skin_contact_points
from lpguide.calibration import ProbeCalibration
from lpguide.geometry.transforms import invert, make_transform
from lpguide.pipeline import _landmark_captures
from lpguide.pointcloud import FrameEdges, pixels_to_world
from sim.trajectory import registration_sweep


def test_the_skin_contact_point_is_the_skin_straight_posterior_of_each_point():
    skin = trimesh.creation.box(extents=(100.0, 80.0, 200.0))  # skin at y = +40 over the back
    got = skin_contact_points({"L3": [5.0, -10.0, 20.0], "L4": [0.0, 0.0, -30.0],
                               "out": [500.0, 0.0, 0.0]}, skin)
    assert set(got) == {"L3", "L4"}  # no skin above a point outside the body: left out
    np.testing.assert_allclose(got["L3"], [5.0, 40.0, 20.0], atol=1e-4)
    np.testing.assert_allclose(got["L4"], [0.0, 40.0, -30.0], atol=1e-4)
    assert skin_contact_points({}, skin) == {}


def test_the_twin_holds_the_probe_where_the_mri_skin_contact_points_are(kyoto_coarse):
    """The twin's capture poses (``mri_T_probetip``) put the face centre on the MRI's skin point
    above each alignment centre, up to the hand's tremor: the two definitions agree."""
    traj = registration_sweep(kyoto_coarse, seed=3)
    on_skin = skin_contact_points(kyoto_coarse.landmarks.alignment_centres, kyoto_coarse.skin)
    for level, idx in traj.landmark_captures().items():
        faces = traj.poses[idx][:, :3, 3]
        assert np.all(np.linalg.norm(faces - on_skin[level], axis=1) < 1.5), level


def _capture_frame(index, world_T_image, uv):
    pts = pixels_to_world(uv, world_T_image, CALIB.pixel_spacing_mm) if len(uv) else np.zeros((0, 3))
    return FrameEdges(index, uv, pts, world_T_image)


CALIB = ProbeCalibration()


def test_a_skin_contact_capture_needs_no_bone_and_ignores_what_the_detector_misses():
    """The probe over L3, the detector finding only the spinous tip near the top of the image
    (the laminae missed, as on tissue-like B-mode): the bone centroid moves up with the tip; the
    skin contact stays the face's centre, and needs no edges at all (L4)."""
    world_T_probetip = make_transform(t=[10.0, 20.0, 30.0])
    wTi = world_T_probetip @ CALIB.probetip_T_image
    su, sv = CALIB.pixel_spacing_mm
    w = CALIB.image_size_px[0]
    tip_only = np.array([[w / 2 + k, 20.0 / sv] for k in range(-10, 11)])  # 20 mm deep
    whole = np.vstack([tip_only, [[u, 55.0 / sv] for u in range(0, w, 8)]])  # + laminae, 55 mm
    proto = SimpleNamespace(landmark_frames={"L3": [0, 1], "L4": [2]})
    usable = np.ones(3, bool)
    reasons = ("", "", "")
    for kind in ("skin-contact", "bone-centroid"):
        seen = {0: _capture_frame(0, wTi, tip_only), 1: _capture_frame(1, wTi, tip_only),
                2: _capture_frame(2, wTi, np.zeros((0, 2)))}
        full = {**seen, 0: _capture_frame(0, wTi, whole), 1: _capture_frame(1, wTi, whole)}
        caps, warnings = _landmark_captures(proto, seen, usable, reasons, kind, CALIB.probetip_T_image)
        caps_full, _ = _landmark_captures(proto, full, usable, reasons, kind, CALIB.probetip_T_image)
        if kind == "skin-contact":
            np.testing.assert_allclose(caps["L3"], [10.0, 20.0, 30.0], atol=1e-9)
            np.testing.assert_allclose(caps["L4"], [10.0, 20.0, 30.0], atol=1e-9)
            np.testing.assert_allclose(caps_full["L3"], caps["L3"], atol=1e-9)
            assert warnings == []
        else:
            # the centroid follows the detected bone: 20 mm deep, or much deeper with the laminae
            depth = lambda p: float((invert(world_T_probetip) @ np.append(p, 1.0))[1])  # noqa: E731
            assert depth(caps["L3"]) == pytest.approx(20.0, abs=0.5)
            assert depth(caps_full["L3"]) > 35.0
            assert "L4" not in caps and "landmark capture L4 lost" in warnings[0]


def test_a_capture_without_a_usable_pose_is_lost_with_its_reason():
    proto = SimpleNamespace(landmark_frames={"L3": [0]})
    nan = np.full((4, 4), np.nan)
    caps, warnings = _landmark_captures(proto, {0: _capture_frame(0, nan, np.zeros((0, 2)))},
                                        np.zeros(1, bool), ("marker m2 occluded",), "skin-contact",
                                        CALIB.probetip_T_image)
    assert caps == {} and warnings[0].startswith("landmark capture L3 lost: none of its 1 frame(s) usable")


@pytest.mark.parametrize(("shift_mm", "refused"), [(3.0, False), (14.0, False), (40.0, True)])
def test_a_registration_far_from_the_landmark_captures_is_refused(monkeypatch, shift_mm, refused):
    """`integrity.max_landmark_rms_mm` (15 mm): the captures all `shift_mm` from their registered
    MRI points (a registration one level off puts them 35-60 mm away)."""
    import lpguide.pipeline as P
    from lpguide.config import IntegrityLimits, PipelineConfig

    clean = SimpleNamespace(problems=[], warnings=[], details={})
    monkeypatch.setattr(P, "check_registration", lambda *a, **k: clean)
    monkeypatch.setattr(P, "surface_offset_mm", lambda *a, **k: (0.0, None))
    mri = {"L1": [0.0, 80.0, 70.0], "L2": [0.0, 80.0, 35.0], "L3": [0.0, 80.0, 0.0], "L4": [0.0, 80.0, -35.0]}
    us = {k: np.add(v, [0.0, 0.0, shift_mm]) for k, v in mri.items()}  # world = mri here
    config = PipelineConfig(integrity=IntegrityLimits(alternatives=False))
    problems, _, anatomy, alt = P._verify_once(np.eye(4), np.zeros((0, 3)), (np.zeros((0, 3)), None), None,
                                               SimpleNamespace(interspinous_targets={}), us, mri, None, None,
                                               config)
    assert anatomy.details["landmark_rms_mm"] == pytest.approx(shift_mm)
    assert alt is None
    assert bool(problems) == refused
    if refused:
        assert problems[0].startswith("registration lies 40 mm (RMS) from the landmark captures (limit 15 mm)")
