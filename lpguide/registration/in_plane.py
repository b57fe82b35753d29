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
    """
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
    return LocalResult(new, D, msd0, msd1, n, True)
