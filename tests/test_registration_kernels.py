"""The per-frame refinement's compiled kernels (:mod:`lpguide.registration.kernels`) against the
numpy code they replace: the nearest-point search, the 2-D ICP, the depth stretch's fit and the
6-DoF filter's Gauss-Newton step."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from lpguide.registration.in_plane import (
    depth_stretch,
    depth_stretch_numpy,
    refine_in_plane,
    refine_in_plane_numpy,
)
from lpguide.registration.kernels import gauss_newton_step, gauss_newton_step_numpy, nearest


def test_nearest_equals_the_kd_tree():
    """The same distances and indices as ``cKDTree.query`` with ``distance_upper_bound``,
    unsorted points, none within reach and a single point included."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        P = rng.uniform(0, 20, (int(rng.integers(1, 300)), 2))
        Q = rng.uniform(-5, 25, (int(rng.integers(1, 300)), 2))
        bound = float(rng.choice([0.5, 2.0, 6.0, 100.0]))
        d0, i0 = cKDTree(P).query(Q, distance_upper_bound=bound)
        d1, i1 = nearest(P, Q, bound)
        np.testing.assert_array_equal(d1, d0)
        np.testing.assert_array_equal(i1, i0)


def _bone_line(n=360, su=0.144):
    """A virtual probe's rows: one per column, a bumpy surface with a shadowed gap."""
    x = np.arange(n) * su
    y = 20 + 3 * np.sin(x / 6) + 0.8 * np.sin(x / 1.7)
    keep = (x < 18) | (x > 26)
    return np.stack([x[keep], y[keep]], 1)


def _frame_edges(rng, mri, angle_deg, shift, noise=0.15, outliers=30):
    """Ultrasound edges: the MRI line moved rigidly, subsampled, noisy, with outliers."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    us = mri[rng.random(len(mri)) < 0.7] @ np.array([[c, -s], [s, c]]).T + shift
    us = us + rng.normal(0, noise, us.shape)
    return np.vstack([us, rng.uniform([0, 10], [50, 35], (outliers, 2))])


@pytest.mark.parametrize("seed", range(6))
def test_compiled_in_plane_refinement_equals_numpy(seed):
    """The compiled 2-D ICP and depth stretch give the numpy references' results (to rounding:
    the closed-form Kabsch angle and the sums' order), from small to large misalignments."""
    rng = np.random.default_rng(seed)
    mri = _bone_line()
    us = _frame_edges(rng, mri, rng.uniform(-4, 4), rng.uniform(-3, 3, 2))
    D1, a1, b1, n1 = refine_in_plane(us, mri)
    D0, a0, b0, n0 = refine_in_plane_numpy(us, mri)
    assert n1 == n0 > 0
    np.testing.assert_allclose(D1, D0, atol=1e-9)
    np.testing.assert_allclose([a1, b1], [a0, b0], rtol=1e-9)
    np.testing.assert_allclose(depth_stretch(us, mri, D1), depth_stretch_numpy(us, mri, D0), rtol=1e-7, atol=1e-12)
    # too few points: both refuse alike
    assert refine_in_plane(us[:5], mri)[3] == refine_in_plane_numpy(us[:5], mri)[3] == 0
    assert np.isnan(depth_stretch(us[:5], mri, np.eye(3))).all()


@pytest.mark.parametrize("seed", range(5))
def test_compiled_gauss_newton_step_equals_numpy(seed):
    """The 6-DoF filter's compiled step equals the numpy reference to rounding, with Huber
    weights in play (outliers) and a prior move already made."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(10, 600))
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(0, 20, 3)
    q = rng.normal(0, 30, (n, 3))
    normals = rng.normal(0, 1, (n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    p = q @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 1.5, (n, 3))
    args = (p, q, normals, T, rng.normal(0, 10, 3), 1.0, 1.0, 4, np.diag(rng.uniform(1e-5, 1e-1, 6)),
            np.linalg.inv(np.diag(rng.uniform(1e-4, 1, 6))), rng.normal(0, 1e-2, 6))
    step1, msd1, H1 = gauss_newton_step(*args)
    step0, msd0, H0 = gauss_newton_step_numpy(*args)
    np.testing.assert_allclose(step1, step0, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(msd1, msd0, rtol=1e-12)
    np.testing.assert_allclose(H1, H0, rtol=1e-9, atol=1e-9 * np.abs(H0).max())
