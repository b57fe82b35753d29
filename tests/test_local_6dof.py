"""The 6-DoF local filter (Local6DofTracker) on an analytic bone surface with exact edges.

The surface is ``z = 5 sin(x / 7) cos(y / 9)`` mm (mri frame); each frame's image plane cuts it
and the cut's points become that frame's edge pixels, so the edges are exactly on the true
surface and every error comes from the estimate.
"""

import numpy as np
import pytest

from lpguide.geometry.transforms import apply, from_axis_angle, invert
from lpguide.registration import Local6DofConfig, Local6DofTracker

SPACING = (0.2, 0.2)


def _surface(n: int = 400):
    x, y = np.meshgrid(np.linspace(-40, 40, n), np.linspace(-40, 40, n))
    z = _height(x, y)
    gx = 5 / 7 * np.cos(x / 7) * np.cos(y / 9)
    gy = -5 / 9 * np.sin(x / 7) * np.sin(y / 9)
    nrm = np.stack([-gx, -gy, np.ones_like(z)], -1).reshape(-1, 3)
    return np.stack([x, y, z], -1).reshape(-1, 3), nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _image_poses(world_T_mri: np.ndarray, n: int) -> list[np.ndarray]:
    """Image planes standing on the surface (u along mri y, v down mri -z), at several x and
    turned by up to +-30 deg about the vertical, so that different frames see different slopes."""
    poses = []
    for k in range(n):
        x0 = -20 + 40 * (k % 5) / 4
        turn = from_axis_angle([0, 0, 1], (-30, 0, 30)[k % 3])
        P = np.eye(4)
        P[:3, 0] = [0, 1, 0]  # u
        P[:3, 1] = [0, 0, -1]  # v (depth)
        P[:3, 2] = np.cross(P[:3, 0], P[:3, 1])
        P[:3, 3] = [x0, -35, 20]
        poses.append(world_T_mri @ turn @ P)
    return poses


def _height(x, y):
    return 5 * np.sin(x / 7) * np.cos(y / 9)


def _edges(points_mri, world_T_mri, world_T_image):
    """Where the frame's plane cuts the surface, as pixels (u, v): per column u the depth v
    solving ``z = h(x, y)`` in mri (bisection; the surface is single-valued along the beam)."""
    u = np.arange(0, 300, 2.0)
    M = invert(world_T_mri) @ world_T_image

    def gap(v):
        p = apply(M, np.column_stack([u * SPACING[0], v * SPACING[1], np.zeros(len(u))]))
        return p[:, 2] - _height(p[:, 0], p[:, 1])  # > 0 above the surface

    lo, hi = np.zeros(len(u)), np.full(len(u), 300.0)
    ok = (gap(lo) > 0) & (gap(hi) < 0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = gap(mid) > 0
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    uv = np.column_stack([u, 0.5 * (lo + hi)])[ok]
    p = apply(M, np.column_stack([uv * SPACING, np.zeros(len(uv))]))
    return uv[(np.abs(p[:, 0]) < 39) & (np.abs(p[:, 1]) < 39)]


@pytest.fixture(scope="module")
def surface():
    return _surface()


def _pivot_error(T, T_true, pivot):
    return float(np.linalg.norm(apply(T, pivot[None]) - apply(T_true, pivot[None])))


def _tracker(T0, surface, **cfg):
    pts, nrm = surface
    config = Local6DofConfig(**{"prior_sigma_mm": 2.0, "prior_sigma_deg": 2.0,
                                "pose_sigma_mm": 0.05, "pose_sigma_deg": 0.02,
                                "process_mm_per_sqrt_s": 0.0, "process_deg_per_sqrt_s": 0.0,
                                "sigma_point_mm": 0.2, **cfg})
    return Local6DofTracker(T0, pts, nrm, np.zeros(3), config)


def test_converges_from_an_offset_registration(surface):
    """A 1.4 mm / 1 deg registration error shrinks to < 0.2 mm over 10 frames of exact edges."""
    pts, _ = surface
    T_true = from_axis_angle([1, 0, 0], 90.0)
    T_true[:3, 3] = [10, -20, 900]
    off = from_axis_angle([0.3, 1, 0.2], 1.0)
    off[:3, 3] = [1.0, -0.8, 0.5]
    T0 = T_true @ off
    tr = _tracker(T0, surface)
    e0 = _pivot_error(T0, T_true, np.zeros(3))
    for k, wTi in enumerate(_image_poses(T_true, 10)):
        r = tr.update(2.0 * k, wTi, _edges(pts, T_true, wTi), SPACING)
        assert r.updated, r.reason
    e1 = _pivot_error(tr.T, T_true, np.zeros(3))
    far = np.array([[30.0, 30.0, 0.0]])
    assert e0 > 1.3 and e1 < 0.2, (e0, e1)
    assert np.linalg.norm(apply(tr.T, far) - apply(T_true, far)) < 0.3


def test_stays_put_when_right(surface):
    """With the registration right and the edges exact, the estimate does not wander."""
    pts, _ = surface
    T_true = np.eye(4)
    tr = _tracker(T_true, surface)
    for k, wTi in enumerate(_image_poses(T_true, 8)):
        tr.update(2.0 * k, wTi, _edges(pts, T_true, wTi), SPACING)
    assert _pivot_error(tr.T, T_true, np.zeros(3)) < 0.02


def test_unseen_direction_stays_at_the_prior(surface):
    """A single plane cannot see motion along its own u axis where the cut is flat: with the
    edges of a flat stretch only, the estimate keeps the prior's value along it."""
    T_true = np.eye(4)
    tr = _tracker(T_true, surface)
    # a flat plane z = 0 sampled along u: it says nothing about u (nor about v's perpendicular)
    u = np.arange(100, 300, 2.0)
    wTi = _image_poses(T_true, 1)[0]
    flat = np.stack([u, np.full(len(u), 50.0)], 1)
    tr.q_mri = apply(invert(T_true) @ wTi, np.column_stack([flat * SPACING, np.zeros(len(u))]))
    tr.n_mri = np.tile(apply(invert(T_true) @ wTi, np.array([[0, 1.0, 0]]))
                       - apply(invert(T_true) @ wTi, np.zeros((1, 3))), (len(u), 1))
    from scipy.spatial import cKDTree

    tr.tree = cKDTree(tr.q_mri)
    shifted = flat + [15.0, 0.0]  # the same points 3 mm further along u: no information
    tr.update(0.0, wTi, shifted, SPACING)
    step = tr.T[:3, 3] - T_true[:3, 3]
    assert np.linalg.norm(step) < 0.05, step


def test_gate_rejects_jumps_and_reports_lost(surface):
    """Edges 20 mm off are rejected; three rejections in a row mark the tracker lost; a good
    frame afterwards is accepted and clears it."""
    pts, _ = surface
    T_true = np.eye(4)
    tr = _tracker(T_true, surface, prior_sigma_mm=0.3, prior_sigma_deg=0.3, max_corr_mm=30.0)
    poses = _image_poses(T_true, 5)
    for k in range(3):
        bad = _edges(pts, T_true, poses[k]) + [0.0, 100.0]  # 20 mm deeper
        r = tr.update(2.0 * k, poses[k], bad, SPACING)
        assert not r.updated and "rejected" in r.reason, r.reason
    assert tr.lost
    r = tr.update(8.0, poses[3], _edges(pts, T_true, poses[3]), SPACING)
    assert r.updated and not tr.lost, r.reason
    assert _pivot_error(tr.T, T_true, np.zeros(3)) < 0.05


def test_no_edges_leaves_the_estimate(surface):
    tr = _tracker(np.eye(4), surface)
    r = tr.update(0.0, np.eye(4), np.zeros((0, 2)), SPACING)
    assert not r.updated and r.reason == "no bone edges"
    np.testing.assert_array_equal(tr.T, np.eye(4))
