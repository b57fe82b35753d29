"""The per-frame refinement's compiled kernels (numba), each beside the numpy code it replaces
(tests check they agree): the in-plane step's (:mod:`lpguide.registration.in_plane`) and the
6-DoF filter's (:mod:`lpguide.registration.tracker6dof`).

The 2-D ICP of :func:`~lpguide.registration.in_plane.refine_in_plane` runs up to 30 iterations
per frame on a few hundred points; in numpy each iteration is some 40 small calls (a k-d tree
query, a sort, a 2 x 2 SVD), 2-7 ms a frame in all. Here the whole loop is one compiled call:

- the nearest MRI point of each ultrasound point is found on the MRI points sorted by ``x``
  (the virtual probe's rows are one per image column, so they come sorted): a binary search,
  then outwards while the ``x`` gap alone is shorter than the best distance so far. It gives
  the k-d tree's answer (the same squared distances, summed in the same order, and the same
  strict ``< max_corr_mm``; an exact tie may pick the other point);
- the rigid fit is the closed-form 2-D Kabsch angle ``atan2(H01 - H10, H00 + H11)`` (the
  rotation the SVD gives, to rounding).

The depth stretch's trimmed fit and jackknife (:func:`stretch_fit`) and the 6-DoF filter's
Gauss-Newton step (:func:`gauss_newton_step`) are compiled for the same reason: a few dozen
small numpy calls each, 0.5-2 ms a frame, where the arithmetic itself takes microseconds.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def _scan(xs, ys, x, y, j, step, best, arg):  # pragma: no cover - compiled
    """:func:`nearest_sorted`'s walk from ``j`` by ``step`` (-1 or 1) while the ``x`` gap alone is
    shorter than the best distance so far: returns the best ``(squared distance, index)``."""
    while 0 <= j < len(xs):
        dx = x - xs[j]
        if dx * dx >= best:
            break
        dy = y - ys[j]
        d2 = dx * dx + dy * dy
        if d2 < best:
            best, arg = d2, j
        j += step
    return best, arg


@numba.njit(cache=True)
def nearest_sorted(xs: np.ndarray, ys: np.ndarray, qx: np.ndarray, qy: np.ndarray,
                   max_dist: float, dist: np.ndarray, idx: np.ndarray) -> None:  # pragma: no cover - compiled
    """Nearest of the points ``(xs, ys)`` (sorted by ``xs``) to each query ``(qx, qy)``, within
    ``max_dist`` (strictly): writes ``dist`` (inf when none) and ``idx`` (``len(xs)`` when none),
    as :meth:`scipy.spatial.cKDTree.query` with ``distance_upper_bound``."""
    M = len(xs)
    for i in range(len(qx)):
        x, y = qx[i], qy[i]
        hi = np.searchsorted(xs, x)
        best, arg = _scan(xs, ys, x, y, hi - 1, -1, max_dist * max_dist, M)  # to the left
        best, arg = _scan(xs, ys, x, y, hi, 1, best, arg)  # to the right
        if arg < M:
            dist[i], idx[i] = np.sqrt(best), arg
        else:
            dist[i], idx[i] = np.inf, M


@numba.njit(cache=True)
def _pairs(xs, ys, us, D, max_corr, dist, idx):  # pragma: no cover - compiled
    """The nearest MRI point of each ultrasound point moved by ``D^-1`` (a rigid D moves the MRI
    points; the ultrasound points moving the other way give the same distances)."""
    n = us.shape[0]
    qx, qy = np.empty(n), np.empty(n)
    for i in range(n):  # R^T (u - t)
        ux, uy = us[i, 0] - D[0, 2], us[i, 1] - D[1, 2]
        qx[i] = D[0, 0] * ux + D[1, 0] * uy
        qy[i] = D[0, 1] * ux + D[1, 1] * uy
    nearest_sorted(xs, ys, qx, qy, max_corr, dist, idx)


@numba.njit(cache=True)
def icp_2d(us: np.ndarray, xs: np.ndarray, ys: np.ndarray, max_iter: int, max_corr: float,
           trim: float, min_pairs: int):  # pragma: no cover - compiled
    """The loop of :func:`~lpguide.registration.in_plane.refine_in_plane` on MRI points sorted by
    ``x``: returns ``(D (3, 3), msd_before, msd_after, n_pairs)``, ``n_pairs`` 0 when too few
    pairs (D the identity)."""
    D = np.eye(3)
    n = us.shape[0]
    dist, idx = np.empty(n), np.empty(n, np.int64)
    msd0, msd, n_kept = np.nan, np.nan, 0
    for _ in range(max_iter):
        _pairs(xs, ys, us, D, max_corr, dist, idx)
        ok = np.flatnonzero(np.isfinite(dist))
        if len(ok) < min_pairs:
            return np.eye(3), np.nan, np.nan, 0
        keep = ok[np.argsort(dist[ok])[: max(min_pairs, int(trim * len(ok)))]]
        m = len(keep)
        msd = 0.0
        for i in keep:
            msd += dist[i] * dist[i]
        msd /= m
        if np.isnan(msd0):
            msd0 = msd
        # the MRI points as D moves them, and their best rigid fit onto the ultrasound points
        mx, my = np.empty(m), np.empty(m)
        cmx = cmy = cux = cuy = 0.0
        for k in range(m):
            j = idx[keep[k]]
            mx[k] = D[0, 0] * xs[j] + D[0, 1] * ys[j] + D[0, 2]
            my[k] = D[1, 0] * xs[j] + D[1, 1] * ys[j] + D[1, 2]
            cmx += mx[k]
            cmy += my[k]
            cux += us[keep[k], 0]
            cuy += us[keep[k], 1]
        cmx, cmy, cux, cuy = cmx / m, cmy / m, cux / m, cuy / m
        h00 = h01 = h10 = h11 = 0.0
        for k in range(m):
            ax, ay = mx[k] - cmx, my[k] - cmy
            bx, by = us[keep[k], 0] - cux, us[keep[k], 1] - cuy
            h00 += ax * bx
            h01 += ax * by
            h10 += ay * bx
            h11 += ay * by
        a = np.arctan2(h01 - h10, h00 + h11)
        rc, rs = np.cos(a), np.sin(a)
        t0 = cux - (rc * cmx - rs * cmy)
        t1 = cuy - (rs * cmx + rc * cmy)
        step = np.array([[rc, -rs, t0], [rs, rc, t1], [0.0, 0.0, 1.0]])
        D = step @ D
        n_kept = m
        if np.hypot(t0, t1) < 1e-3 and abs(a) < 1e-5:  # 1 um, 0.6 mdeg
            break
    _pairs(xs, ys, us, D, max_corr, dist, idx)
    ok = np.flatnonzero(np.isfinite(dist))
    d = np.sort(dist[ok])[: max(min_pairs, int(trim * len(ok)))]
    after = msd
    if len(d):
        after = 0.0
        for v in d:
            after += v * v
        after /= len(d)
    return D, msd0, after, n_kept


def nearest(points: np.ndarray, queries: np.ndarray, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """``cKDTree(points).query(queries, distance_upper_bound=max_dist)`` for 2-D points, by
    :func:`nearest_sorted`: ``(dist (N,), idx (N,))``, inf and ``len(points)`` where no point is
    nearer than ``max_dist``. Faster than building a tree for the few hundred points of a frame."""
    pts = np.asarray(points, float).reshape(-1, 2)
    q = np.asarray(queries, float).reshape(-1, 2)
    order = np.argsort(pts[:, 0], kind="stable")
    dist, idx = np.empty(len(q)), np.empty(len(q), np.int64)
    nearest_sorted(np.ascontiguousarray(pts[order, 0]), np.ascontiguousarray(pts[order, 1]),
                   np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), float(max_dist), dist, idx)
    found = idx < len(pts)
    idx[found] = order[idx[found]]
    return dist, idx


@numba.njit(cache=True)
def _normal_equations(A: np.ndarray, r: np.ndarray, use: np.ndarray):  # pragma: no cover - compiled
    """``A[use].T @ A[use]`` and ``A[use].T @ r[use]``."""
    p = A.shape[1]
    AtA, Atr = np.zeros((p, p)), np.zeros(p)
    for i in range(len(r)):
        if use[i]:
            for a in range(p):
                Atr[a] += A[i, a] * r[i]
                for b in range(p):
                    AtA[a, b] += A[i, a] * A[i, b]
    return AtA, Atr


@numba.njit(cache=True)
def stretch_fit(A: np.ndarray, r: np.ndarray, mx: np.ndarray, trim: float, min_pairs: int,
                n_blocks: int):  # pragma: no cover - compiled
    """The trimmed least squares and the delete-a-block jackknife of
    :func:`~lpguide.registration.in_plane.depth_stretch` (its numpy reference:
    ``depth_stretch_numpy``): the rows ``A`` (n, 4) and residuals ``r`` (n,) of the pairs, their
    MRI points' ``x`` (n,) for the blocks. Returns ``(s, sigma_s)``."""
    n = len(r)
    use = np.ones(n, np.bool_)
    x = np.zeros(A.shape[1])
    for it in range(3):
        AtA, Atr = _normal_equations(A, r, use)
        if not np.isfinite(AtA).all() or np.linalg.cond(AtA) > 1e10:
            return np.nan, np.nan
        x = np.linalg.solve(AtA, Atr)
        if it == 2:
            break
        res = np.abs(r - A @ x)
        use = res <= np.quantile(res, trim)
        if use.sum() < min_pairs:
            return np.nan, np.nan
    kept = np.flatnonzero(use)
    order = kept[np.argsort(mx[kept], kind="mergesort")]
    # np.array_split's blocks: the first len % n_blocks one longer
    size, extra = len(order) // n_blocks, len(order) % n_blocks
    s_k = np.empty(n_blocks)
    start = 0
    for k in range(n_blocks):
        stop = start + size + (1 if k < extra else 0)
        rest = use.copy()
        rest[order[start:stop]] = False
        start = stop
        AtA_k, Atr_k = _normal_equations(A, r, rest)
        if rest.sum() < min_pairs or np.linalg.cond(AtA_k) > 1e10:
            return x[3], np.inf  # one stretch of the array holds all the depth spread
        s_k[k] = np.linalg.solve(AtA_k, Atr_k)[3]
    var = (n_blocks - 1) / n_blocks * np.sum((s_k - s_k.mean()) ** 2)
    return x[3], np.sqrt(var)


def gauss_newton_step_numpy(p: np.ndarray, q_mri: np.ndarray, n_mri: np.ndarray, T: np.ndarray,
                            pivot: np.ndarray, var: float, huber: float, K: int, C_pose: np.ndarray,
                            P_inv: np.ndarray, total: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """One step of :meth:`~lpguide.registration.tracker6dof.Local6DofTracker.update` (numpy
    reference of :func:`gauss_newton_step`): the world points ``p`` (n, 3) matched to the MRI
    surface points ``q_mri`` and normals ``n_mri`` (n, 3), under the estimate ``T``; point to
    plane, Huber-weighted (``huber`` mm, each point's variance ``var``), the data's covariance
    counted ``K`` times (the window) plus ``C_pose``, fused with the prior (``P_inv``, the move
    ``total`` made so far). Returns ``(step (6,), mean squared residual, H (6, 6))``."""
    R = T[:3, :3]
    q = q_mri @ R.T + T[:3, 3]
    n = n_mri @ R.T
    r = np.einsum("ij,ij->i", n, p - q)
    J = np.hstack([np.cross(q - pivot, n), n])
    a = np.abs(r)
    w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
    Jw = J * (w / var)[:, None]
    H_data = Jw.T @ J + 1e-9 * np.eye(6)
    delta_data = np.linalg.solve(H_data, Jw.T @ r)  # the points' own answer from here
    # its covariance: reuse over the window, plus the tracking error common to a frame; poorly
    # constrained directions get a huge variance and so no weight
    H_eff = np.linalg.inv(K * np.linalg.inv(H_data) + C_pose)
    H = P_inv + H_eff
    step = np.linalg.solve(H, H_eff @ delta_data - P_inv @ total)
    return step, float(np.mean(r**2)), H


@numba.njit(cache=True)
def gauss_newton_step(p: np.ndarray, q_mri: np.ndarray, n_mri: np.ndarray, T: np.ndarray,
                      pivot: np.ndarray, var: float, huber: float, K: int, C_pose: np.ndarray,
                      P_inv: np.ndarray, total: np.ndarray):  # pragma: no cover - compiled
    """:func:`gauss_newton_step_numpy` compiled: the normal equations summed point by point."""
    H_data = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    sq = 0.0
    for i in range(p.shape[0]):
        q = np.empty(3)
        n = np.empty(3)
        for a in range(3):
            q[a] = T[a, 0] * q_mri[i, 0] + T[a, 1] * q_mri[i, 1] + T[a, 2] * q_mri[i, 2] + T[a, 3]
            n[a] = T[a, 0] * n_mri[i, 0] + T[a, 1] * n_mri[i, 1] + T[a, 2] * n_mri[i, 2]
        r = n[0] * (p[i, 0] - q[0]) + n[1] * (p[i, 1] - q[1]) + n[2] * (p[i, 2] - q[2])
        sq += r * r
        d0, d1, d2 = q[0] - pivot[0], q[1] - pivot[1], q[2] - pivot[2]
        J[0], J[1], J[2] = d1 * n[2] - d2 * n[1], d2 * n[0] - d0 * n[2], d0 * n[1] - d1 * n[0]
        J[3], J[4], J[5] = n[0], n[1], n[2]
        ar = abs(r)
        w = (1.0 if ar <= huber else huber / max(ar, 1e-12)) / var
        for a in range(6):
            g[a] += w * J[a] * r
            for b in range(6):
                H_data[a, b] += w * J[a] * J[b]
    for a in range(6):
        H_data[a, a] += 1e-9
    delta_data = np.linalg.solve(H_data, g)
    H_eff = np.linalg.inv(K * np.linalg.inv(H_data) + C_pose)
    H = P_inv + H_eff
    step = np.linalg.solve(H, H_eff @ delta_data - P_inv @ total)
    return step, sq / p.shape[0], H
