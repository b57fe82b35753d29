"""Per-frame local optimisation of the registration (the thesis' Algorithm 1), in the image plane.

For a dynamic frame with tracked pose ``world_T_image`` and the current ``world_T_mri``:

1. *Virtual probe*: cut the MRI bone model along the image plane: for every scan line (image
   column) cast a ray down the beam from the transducer face and keep the first bone hit, giving
   the MRI's bone surface row per column (and below it the MRI slice's bone-and-shadow mask).
2. Find the bone edges in the ultrasound frame (any detector of :mod:`lpguide.imaging`).
3. Minimise the mean squared distance between the two edge sets (thesis Eq. 3.6) over the rigid
   motions of the image plane (rotation about the image normal, two translations): a 2-D ICP with
   trimmed nearest-neighbour correspondences, each step a closed-form 2-D Kabsch fit.
4. Move the MRI model by that in-plane motion:
   ``world_T_mri <- world_T_image @ D @ image_T_world @ world_T_mri``. A frame without bone edges
   (or with too few matches) leaves ``world_T_mri`` unchanged.

In-plane motion keeps the plane, so the model's cut moves rigidly with it and the rays need not be
cast again during the iterations. Coordinates inside are image-plane millimetres
``(u * su, v * sv)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import invert
from lpguide.registration.kernels import icp_2d, nearest, stretch_fit


@dataclass
class LocalResult:
    """Outcome of one frame's local optimisation."""

    world_T_mri: np.ndarray
    image_D: np.ndarray  # (4, 4) in-plane motion applied, image-mm frame
    msd_before_mm2: float
    msd_after_mm2: float
    n_pairs: int
    updated: bool
    reason: str = ""
    # the image's stretch in depth against the MRI that the frame's edges show (relative; -0.02: the
    # image 2 % shorter in depth than the anatomy) and its standard error (:func:`depth_stretch`);
    # NaN when not fitted
    stretch: float = np.nan
    stretch_sigma: float = np.nan


def virtual_probe_rows(bone: MeshScene, mri_T_image: np.ndarray, spacing_mm: tuple[float, float],
                       image_shape: tuple[int, int], column_step: int = 1) -> np.ndarray:
    """First MRI bone surface row (fractional, px) per image column; NaN where the line misses bone.

    ``mri_T_image`` maps image-plane mm ``(u * su, v * sv, 0)`` into the mri frame.
    """
    h, w = image_shape
    su, sv = spacing_mm
    cols = np.arange(0, w, column_step)
    origins_img = np.stack([cols * su, np.zeros(len(cols)), np.zeros(len(cols))], 1)
    R, t = mri_T_image[:3, :3], mri_T_image[:3, 3]
    origins = origins_img @ R.T + t
    beam = R[:, 1] / np.linalg.norm(R[:, 1])
    dist, _ = bone.first_hit(origins, beam)
    rows = np.full(w, np.nan)
    ok = dist <= h * sv
    rows[cols[ok]] = dist[ok] / sv
    return rows


def _kabsch_2d(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (2, 2) and translation (2,) that best map ``src`` onto ``dst`` (least squares)."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, d]) @ U.T
    return R, cd - R @ cs


def refine_in_plane(us_mm: np.ndarray, mri_mm: np.ndarray, *, max_iter: int = 30,
                    max_corr_mm: float = 6.0, trim: float = 0.9,
                    min_pairs: int = 10) -> tuple[np.ndarray, float, float, int]:
    """2-D rigid motion moving the MRI edge points onto the ultrasound edge points.

    Parameters
    ----------
    us_mm, mri_mm : (N, 2), (M, 2) edge points in image-plane mm.
    max_corr_mm : largest correspondence distance considered.
    trim : fraction of the closest correspondences kept each iteration (robust to outliers).

    Returns
    -------
    D : (3, 3) homogeneous 2-D transform (mri edges -> us edges), image-plane mm.
    msd_before, msd_after : mean squared distance (mm^2) of the kept pairs, before and after.
    n_pairs : number of pairs used at the end (0: not enough overlap; D is the identity).

    The loop runs compiled (:func:`~lpguide.registration.kernels.icp_2d`, about 0.1 ms
    a frame); :func:`refine_in_plane_numpy` is the same in numpy, kept as the readable reference.
    """
    us = np.ascontiguousarray(us_mm, float).reshape(-1, 2)
    mri = np.asarray(mri_mm, float).reshape(-1, 2)
    if len(us) < min_pairs or len(mri) < min_pairs:
        return np.eye(3), np.nan, np.nan, 0
    order = np.argsort(mri[:, 0], kind="stable")  # the virtual probe's rows come sorted already
    xs, ys = np.ascontiguousarray(mri[order, 0]), np.ascontiguousarray(mri[order, 1])
    D, msd0, msd1, n = icp_2d(us, xs, ys, int(max_iter), float(max_corr_mm), float(trim), int(min_pairs))
    return D, float(msd0), float(msd1), int(n)


def refine_in_plane_numpy(us_mm: np.ndarray, mri_mm: np.ndarray, *, max_iter: int = 30,
                          max_corr_mm: float = 6.0, trim: float = 0.9,
                          min_pairs: int = 10) -> tuple[np.ndarray, float, float, int]:
    """:func:`refine_in_plane` in numpy (the reference the compiled loop is tested against): a
    k-d tree of the MRI points, each step a 2-D Kabsch fit by SVD."""
    D = np.eye(3)
    if len(us_mm) < min_pairs or len(mri_mm) < min_pairs:
        return D, np.nan, np.nan, 0
    # a rigid D moves the MRI points; equivalently the ultrasound points move by D^-1 against a
    # tree of the MRI points built once (distances are the same)
    tree = cKDTree(mri_mm)

    def pairs(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Di = np.linalg.inv(D)
        return tree.query(us_mm @ Di[:2, :2].T + Di[:2, 2], distance_upper_bound=max_corr_mm)

    msd0 = None
    msd = np.nan
    n = 0
    for _ in range(max_iter):
        dist, idx = pairs(D)
        ok = np.isfinite(dist)
        if ok.sum() < min_pairs:
            return np.eye(3), np.nan, np.nan, 0
        keep = np.flatnonzero(ok)
        keep = keep[np.argsort(dist[keep])[: max(min_pairs, int(trim * len(keep)))]]
        msd = float(np.mean(dist[keep] ** 2))
        if msd0 is None:
            msd0 = msd
        moved = mri_mm[idx[keep]] @ D[:2, :2].T + D[:2, 2]
        R, t = _kabsch_2d(moved, us_mm[keep])
        step = np.eye(3)
        step[:2, :2], step[:2, 2] = R, t
        D = step @ D
        n = len(keep)
        if np.hypot(*t) < 1e-3 and abs(np.arctan2(R[1, 0], R[0, 0])) < 1e-5:  # 1 um, 0.6 mdeg
            break
    dist, _ = pairs(D)
    ok = np.isfinite(dist)
    d = np.sort(dist[ok])[: max(min_pairs, int(trim * ok.sum()))]
    return D, float(msd0), float(np.mean(d**2)) if len(d) else msd, n


#: blocks of the delete-a-block jackknife of :func:`depth_stretch`'s standard error
_STRETCH_BLOCKS = 8


def _normals_2d(pts_mm: np.ndarray, max_gap_mm: float = 1.5) -> np.ndarray:
    """Unit normals (N, 2) of a polyline ordered along the image (the virtual probe's rows, by
    column), from each point's two neighbours; NaN where a neighbour is missing or farther than
    ``max_gap_mm`` (the edge of a shadow, where the line jumps to another surface)."""
    n = np.full(pts_mm.shape, np.nan)
    if len(pts_mm) < 3:
        return n
    prev, nxt = pts_mm[:-2], pts_mm[2:]
    ok = (np.linalg.norm(pts_mm[1:-1] - prev, axis=1) <= max_gap_mm) & \
         (np.linalg.norm(nxt - pts_mm[1:-1], axis=1) <= max_gap_mm)
    t = nxt - prev
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    n[1:-1][ok] = np.stack([-t[ok, 1], t[ok, 0]], 1)
    return n


def depth_stretch(us_mm: np.ndarray, mri_mm: np.ndarray, D: np.ndarray, *, max_corr_mm: float = 6.0,
                  trim: float = 0.9, min_pairs: int = 10, **_) -> tuple[float, float]:
    """The stretch in depth of the ultrasound edges against the MRI's, measured at the rigid fit.

    The scanner converts echo time to depth at 1540 m/s; tissue of another mean speed stretches
    the image in depth by the ratio, which a rigid fit cannot take up. With the rigid fit ``D``
    (:func:`refine_in_plane`) converged, its correspondences (every pair within ``max_corr_mm``)
    are fitted once more, linearised and point to line (along the MRI line's normal ``n``, which is
    what a nearest-point match measures), and trimmed to the best ``trim`` by this fit's own
    residuals, with a depth scale beside the in-plane motion:
    ``n . (u - m) ~ n . (-w (m_y - c_y) + t_x, w (m_x - c_x) + t_y + s (m_y - c_y))`` for each
    ultrasound point ``u`` and the moved MRI point ``m`` it matched (``c`` their centroid).
    ``mri_mm`` is ordered along the image (by column, as :func:`virtual_probe_rows` gives it), for
    the normals. ``s`` is seen only where the edges span depths; the scale about the probe face and
    about the centroid differ by a translation, which takes up a constant offset (a fat layer's)
    as well.

    Returns ``(s, sigma_s)``, relative: the fitted stretch and its standard error (a jackknife over
    stretches of the array; inf when one stretch holds all the depth spread). NaN, NaN with fewer
    than ``min_pairs`` pairs or no spread in depth.

    The fit runs compiled (:func:`~lpguide.registration.kernels.stretch_fit`);
    :func:`depth_stretch_numpy` is the same in numpy, kept as the readable reference.
    """
    pairs = _stretch_pairs(us_mm, mri_mm, D, max_corr_mm, min_pairs)
    if pairs is None:
        return np.nan, np.nan
    A, r, mx = pairs
    s, sigma = stretch_fit(A, r, mx, float(trim), int(min_pairs), _STRETCH_BLOCKS)
    return float(s), float(sigma)


def _stretch_pairs(us_mm: np.ndarray, mri_mm: np.ndarray, D: np.ndarray, max_corr_mm: float,
                   min_pairs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`depth_stretch`'s pairs: the rows ``A`` (n, 4) of the linearised model, the
    residuals ``r`` (n,) along the normals and the moved MRI points' ``x`` (n,); None with fewer
    than ``min_pairs``."""
    Di = np.linalg.inv(D)
    dist, idx = nearest(mri_mm, us_mm @ Di[:2, :2].T + Di[:2, 2], max_corr_mm)
    normals = _normals_2d(mri_mm)
    keep = np.flatnonzero(np.isfinite(dist))
    keep = keep[np.isfinite(normals[idx[keep], 0])]
    if len(keep) < min_pairs:
        return None
    m = mri_mm[idx[keep]] @ D[:2, :2].T + D[:2, 2]
    nrm = normals[idx[keep]] @ D[:2, :2].T
    c = m.mean(axis=0)
    dx, dy = m[:, 0] - c[0], m[:, 1] - c[1]
    # unknowns: w (rad), t_x, t_y (mm), s; one row per pair, along its normal
    A = np.stack([-nrm[:, 0] * dy + nrm[:, 1] * dx, nrm[:, 0], nrm[:, 1], nrm[:, 1] * dy], 1)
    r = np.sum(nrm * (us_mm[keep] - m), axis=1)
    return A, r, m[:, 0]


def depth_stretch_numpy(us_mm: np.ndarray, mri_mm: np.ndarray, D: np.ndarray, *, max_corr_mm: float = 6.0,
                        trim: float = 0.9, min_pairs: int = 10, **_) -> tuple[float, float]:
    """:func:`depth_stretch` in numpy (the reference the compiled fit is tested against)."""
    pairs = _stretch_pairs(us_mm, mri_mm, D, max_corr_mm, min_pairs)
    if pairs is None:
        return np.nan, np.nan
    A, r, mx = pairs
    # trimmed by this model's own residuals, not by the rigid fit's distances (which are largest
    # exactly where the stretch shows most): fit all, drop the worst ``1 - trim``, fit again
    use = np.ones(len(r), bool)
    for it in range(3):
        AtA = A[use].T @ A[use]
        if not np.isfinite(AtA).all() or np.linalg.cond(AtA) > 1e10:
            return np.nan, np.nan
        x = np.linalg.solve(AtA, A[use].T @ r[use])
        if it == 2:
            break
        res = np.abs(r - A @ x)
        use = res <= np.quantile(res, trim)
        if use.sum() < min_pairs:
            return np.nan, np.nan
    # its standard error by a delete-a-block jackknife over stretches of the array: an edge's
    # errors run along the surface over a speckle's length, so the pairs are far from independent
    # and the residuals alone would claim a precision the frame does not have
    blocks = np.array_split(np.flatnonzero(use)[np.argsort(mx[use], kind="stable")], _STRETCH_BLOCKS)
    s_k = []
    for b in blocks:
        rest = use.copy()
        rest[b] = False
        AtA_k = A[rest].T @ A[rest]
        if rest.sum() < min_pairs or np.linalg.cond(AtA_k) > 1e10:
            return float(x[3]), np.inf  # one stretch of the array holds all the depth spread
        s_k.append(np.linalg.solve(AtA_k, A[rest].T @ r[rest])[3])
    s_k = np.asarray(s_k)
    var = (len(s_k) - 1) / len(s_k) * float(np.sum((s_k - s_k.mean()) ** 2))
    return float(x[3]), float(np.sqrt(var))


def local_update(world_T_mri: np.ndarray, world_T_image: np.ndarray, us_uv_px: np.ndarray,
                 bone: MeshScene, spacing_mm: tuple[float, float], image_shape: tuple[int, int],
                 *, max_step_mm: float = 10.0, max_step_deg: float = 10.0, **kw) -> LocalResult:
    """One frame of Algorithm 1: refine ``world_T_mri`` in the image plane from the frame's edges."""
    su, sv = spacing_mm
    if len(us_uv_px) == 0:
        return LocalResult(world_T_mri, np.eye(4), np.nan, np.nan, 0, False, "no bone edges")
    mri_T_image = invert(world_T_mri) @ world_T_image
    rows = virtual_probe_rows(bone, mri_T_image, spacing_mm, image_shape)
    cols = np.flatnonzero(np.isfinite(rows))
    if len(cols) == 0:
        return LocalResult(world_T_mri, np.eye(4), np.nan, np.nan, 0, False, "no MRI bone in the plane")
    mri_mm = np.stack([cols * su, rows[cols] * sv], 1)
    us_mm = np.asarray(us_uv_px, float) * [su, sv]
    D2, msd0, msd1, n = refine_in_plane(us_mm, mri_mm, **kw)
    if n == 0:
        return LocalResult(world_T_mri, np.eye(4), msd0, msd1, 0, False, "too few edge matches")
    step_mm = float(np.hypot(*D2[:2, 2]))
    step_deg = float(np.degrees(abs(np.arctan2(D2[1, 0], D2[0, 0]))))
    if step_mm > max_step_mm or step_deg > max_step_deg:
        return LocalResult(world_T_mri, np.eye(4), msd0, msd1, n, False,
                           f"step too large ({step_mm:.1f} mm, {step_deg:.1f} deg)")
    D = np.eye(4)
    D[:2, :2], D[:2, 3] = D2[:2, :2], D2[:2, 2]
    new = world_T_image @ D @ invert(world_T_image) @ world_T_mri
    stretch, stretch_sigma = depth_stretch(us_mm, mri_mm, D2, **kw)
    return LocalResult(new, D, msd0, msd1, n, True, stretch=stretch, stretch_sigma=stretch_sigma)
