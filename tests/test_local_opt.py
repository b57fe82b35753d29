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


def _bone_profile(x_mm: np.ndarray) -> np.ndarray:
    """A sagittal bone line: two spinous processes (rounded tops) over a laminar floor, depth mm."""
    y = np.full_like(x_mm, 40.0)
    for c in (12.0, 38.0):
        y = np.minimum(y, 22.0 + 0.08 * (x_mm - c) ** 2)
    return y


@pytest.mark.parametrize("s_true", [-0.025, 0.0, 0.02])
def test_depth_stretch_is_measured(s_true):
    """The depth scale fitted beside the rigid motion recovers a known stretch of the edges in depth
    (about the probe face, with a fat layer's constant offset on top), and says when it cannot."""
    from lpguide.registration.in_plane import depth_stretch, refine_in_plane

    rng = np.random.default_rng(3)
    x = np.arange(0.0, 53.0, 0.1)
    mri = np.stack([x, _bone_profile(x)], 1)
    us = mri.copy()
    us[:, 1] = (1 + s_true) * mri[:, 1] + 0.9  # stretched about the face, plus the fat's offset
    us[:, 0] += 0.4  # and a small misregistration along the array
    us = us[::3] + rng.normal(0, 0.08, (len(us[::3]), 2))
    D, _, _, n = refine_in_plane(us, mri)
    assert n > 100
    s, sigma = depth_stretch(us, mri, D)
    assert abs(s - s_true) < 0.004, (s, s_true)
    assert 0 < sigma < 0.004
    # a flat floor alone holds no depth spread beyond what the translation takes: nothing measured
    flat = np.stack([x, np.full_like(x, 30.0)], 1)
    s_flat, sigma_flat = depth_stretch(flat + [0, 0.5], flat, np.eye(3))
    assert not np.isfinite(s_flat) or sigma_flat > abs(s_flat)


def test_measured_stretch_widens_the_bound_only_beyond_its_noise():
    """The speed-of-sound term grows with the stretch the frames' edges show, not with a stretch
    within its own standard error; the frames are pooled by their median, so one frame's wild
    fit (a shape the MRI does not share) neither widens nor hides it."""
    from lpguide.config import ErrorModel
    from lpguide.integrity.bound import pooled_stretch, predicted_covariances

    # no filter, tracking or calibration error: the speed of sound's term alone in the plane
    args = (np.zeros((6, 6)), np.zeros(3), np.eye(4), np.eye(4), None, np.array([[26.0, 55.0, 0.0]]),
            np.array([26.0, 0.0, 0.0]))

    def var(model, stretch):
        C = predicted_covariances(*args, model, 0.0, True, edge_centroid_mm=np.array([26.0, 25.0]),
                                  stretch=stretch)
        return C[0, 1, 1] - model.in_plane_sigma_mm**2

    m = ErrorModel(calibration_sigma_mm=0.0, calibration_sigma_deg=0.0)
    prior = var(m, None)
    assert prior == pytest.approx((0.01 * 30.0) ** 2)
    assert var(m, (0.004, 0.005)) == pytest.approx(prior)  # within its noise: the prior alone
    assert var(m, (-0.025, 0.005)) == pytest.approx((0.01**2 + 0.025**2 - 0.005**2) * 30.0**2)
    assert var(m, (np.nan, np.nan)) == pytest.approx(prior)

    rng = np.random.default_rng(0)
    slow = np.stack([rng.normal(-0.022, 0.002, 20), np.full(20, 0.001)], 1)
    s, se = pooled_stretch(slow)
    assert s == pytest.approx(-0.022, abs=0.0015) and 0 < se < 0.002
    wild = slow.copy()
    wild[::4, 0] = [-0.5, 0.24, -0.15, 0.3, 0.09]  # transverse frames' fits, not the speed of sound
    assert pooled_stretch(wild)[0] == pytest.approx(s, abs=0.003)
    right = np.stack([rng.normal(0.0, 0.002, 20), np.full(20, 0.001)], 1)
    right[::5, 0] = [0.08, -0.09, 0.07, -0.06]
    s0, se0 = pooled_stretch(right)
    assert abs(s0) < 0.003 and var(m, (s0, se0)) < 1.05 * prior
    assert np.isnan(pooled_stretch(slow[:2])[0])  # too few frames: the prior alone
    assert np.isnan(pooled_stretch(np.array([[0.5, 0.01]] * 5))[0])  # none plausible


@pytest.mark.parametrize("muscle_m_s, expected", [(1540.0, 0.0), (1580.0, 1540.0 / 1580.0 - 1)])
def test_the_twin_frames_stretch_is_measured(kyoto_coarse, muscle_m_s, expected):
    """On twin frames whose muscle is not at the scanner's 1540 m/s (under 15 mm of fat at
    1450 m/s), the depth scale fitted beside the frame's in-plane refinement, from the frame's
    own detected edges, reads the muscle's stretch (-2.5 % at 1580 m/s; 0 at 1540), the median
    over the sagittal frames of three levels within 0.6 points."""
    from lpguide.imaging import detect_edges

    ph = kyoto_coarse
    sim = UltrasoundSimulator(ph, UltrasoundParams(seed=0, fat_thickness_mm=15.0, fat_sound_speed_m_s=1450.0,
                                                   tissue_sound_speed_m_s=muscle_m_s))
    bone = MeshScene(ph.bones)
    s, sigma = [], []
    for level in ("L2/L3", "L3/L4", "L4/L5"):
        f = sim.simulate(probe_pose_over(ph, level, "vertical"))
        world_T_image = f.mri_T_probetip @ default_probetip_T_image(53.0)
        edges = detect_edges(f.bmode, f.pixel_spacing_mm)
        res = local_update(np.eye(4), world_T_image, edges.points_uv, bone,
                           f.pixel_spacing_mm, f.bmode.shape)
        assert res.updated and np.isfinite(res.stretch)
        s.append(res.stretch)
        sigma.append(res.stretch_sigma)
    assert abs(np.median(s) - expected) < 0.006, (s, expected)
    assert np.median(sigma) < 0.002, sigma  # each fit says how well it knows it


def test_the_sessions_stretch_is_reported_and_warned_of():
    """registration.json's ``depth_stretch``: the last pooled value, the speed of sound it implies,
    and a warning only when it exceeds both the prior and three of its standard errors."""
    from lpguide.config import ErrorModel
    from lpguide.pipeline import _stretch_summary

    n = 10
    checks = {"depth_stretch": np.full(n, -0.02), "depth_stretch_pooled": np.full(n, np.nan),
              "depth_stretch_pooled_sigma": np.full(n, np.nan)}
    assert _stretch_summary(checks, ErrorModel()) is None  # nothing pooled yet
    checks["depth_stretch_pooled"][3:] = np.linspace(-0.01, -0.021, n - 3)
    checks["depth_stretch_pooled_sigma"][3:] = 0.001
    out = _stretch_summary(checks, ErrorModel())
    assert out["pooled"] == pytest.approx(-0.021) and out["n_frames_measured"] == n
    assert out["speed_of_sound_m_s"] == pytest.approx(1540 / 0.979, abs=0.1)
    assert "compressed 2.1 % in depth" in out["warning"] and "1573 m/s" in out["warning"]
    assert not _stretch_summary(checks, ErrorModel(sound_speed_sigma=0.03))["warning"]  # within the prior
    checks["depth_stretch_pooled_sigma"][-1] = 0.008  # not measured well enough to say
    assert not _stretch_summary(checks, ErrorModel())["warning"]
