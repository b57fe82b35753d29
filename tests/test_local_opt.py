"""Per-frame local optimisation (thesis Algorithm 1): the in-plane error of the registration shrinks."""

import numpy as np
import pytest

from lpguide.calibration import default_probetip_T_image
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import apply, from_axis_angle, invert
from lpguide.imaging.masks import mask_iou, shadow_mask_from_rows
from lpguide.registration import local_update, virtual_probe_rows
from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over


@pytest.fixture(scope="module")
def setup(kyoto_coarse):
    ph = kyoto_coarse
    sim = UltrasoundSimulator(ph, UltrasoundParams(seed=0))
    return ph, sim, MeshScene(ph.bones)


def _in_plane(world_T_image, angle_deg, dx, dy):
    D = from_axis_angle([0, 0, 1], angle_deg)
    D[:2, 3] = [dx, dy]
    return world_T_image @ D @ invert(world_T_image)


@pytest.mark.parametrize("level", ["L2/L3", "L3/L4", "L4/L5"])
def test_in_plane_error_is_removed(setup, level):
    """A 2 deg, 2.5 mm in-plane registration error shrinks below 0.3 mm at the target from one frame's edges."""
    ph, sim, bone = setup
    f = sim.simulate(probe_pose_over(ph, level, "vertical"))
    world_T_image = f.mri_T_probetip @ default_probetip_T_image(53.0)  # world = mri: truth is identity
    v = f.bone_surface_px
    u = np.flatnonzero(np.isfinite(v))
    us_uv = np.stack([u, v[u]], 1)
    est = _in_plane(world_T_image, 2.0, 1.5, -2.0)
    target = ph.landmarks.interspinous_targets[level]
    before = np.linalg.norm(apply(est, target) - target)
    res = local_update(est, world_T_image, us_uv, bone, f.pixel_spacing_mm, f.bmode.shape)
    after = np.linalg.norm(apply(res.world_T_mri, target) - target)
    assert res.updated and before > 1.0
    assert after < 0.3, (before, after)
    assert res.msd_after_mm2 < res.msd_before_mm2


def test_iou_of_bone_masks_improves(setup):
    """The thesis' IoU (US vs MRI-slice bone masks) rises after the local update."""
    ph, sim, bone = setup
    f = sim.simulate(probe_pose_over(ph, "L3/L4", "vertical"))
    world_T_image = f.mri_T_probetip @ default_probetip_T_image(53.0)
    v = f.bone_surface_px
    u = np.flatnonzero(np.isfinite(v))
    est = _in_plane(world_T_image, -1.5, -2.0, 1.5)
    h = f.bmode.shape[0]
    us_mask = shadow_mask_from_rows(v, h)

    def iou(T):
        rows = virtual_probe_rows(bone, invert(T) @ world_T_image, f.pixel_spacing_mm, f.bmode.shape)
        return mask_iou(us_mask, shadow_mask_from_rows(rows, h))

    res = local_update(est, world_T_image, np.stack([u, v[u]], 1), bone, f.pixel_spacing_mm, f.bmode.shape)
    assert iou(res.world_T_mri) > iou(est) and iou(res.world_T_mri) > 0.95


def test_no_edges_leaves_registration_unchanged(setup):
    """A frame with no bone edges does not move the registration."""
    ph, sim, bone = setup
    f = sim.simulate(probe_pose_over(ph, "L3/L4", "vertical"))
    world_T_image = f.mri_T_probetip @ default_probetip_T_image(53.0)
    est = _in_plane(world_T_image, 1.0, 1.0, 1.0)
    res = local_update(est, world_T_image, np.zeros((0, 2)), bone, f.pixel_spacing_mm, f.bmode.shape)
    assert not res.updated and res.reason == "no bone edges"
    np.testing.assert_array_equal(res.world_T_mri, est)
