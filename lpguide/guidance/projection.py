"""The safe regions in one image plane, each frame: precomputed path end points moved into the
image by ``inv(mri_T_image)``, the paths within ``slab_mm`` of the plane filled as fans (no ray
casting per frame), and the recommended path in the image and in the world."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from lpguide.geometry.transforms import (
    apply,
    apply_vectors,
    invert,
)
from lpguide.guidance.regions import SafeRegion, insertion_angles

#: Half-thickness of the slab around the image plane within which a path is drawn, mm.
SLAB_MM = 2.5


# --------------------------------------------------------------------------------------------------
# Which target a frame shows


def distance_to_view(points_image_mm: ArrayLike, extent_mm: ArrayLike) -> np.ndarray:
    """(K,) 3-D distance of each point (image frame: ``x`` along the array, ``y`` down the beam,
    ``z`` out of the plane, mm) to the image's field of view, the rectangle
    ``[0, extent_x] x [0, extent_y]`` of the plane (0 inside it)."""
    q = np.asarray(points_image_mm, float).reshape(-1, 3)
    ext = np.asarray(extent_mm, float)
    outside = np.clip(np.maximum(-q[:, :2], q[:, :2] - ext), 0.0, None)
    return np.hypot(np.hypot(outside[:, 0], outside[:, 1]), q[:, 2])


def nearest_target(targets_image_mm: ArrayLike, extent_mm: ArrayLike) -> int:
    """Index of the target nearest the image's field of view (:func:`distance_to_view`): the one
    a clinician aims at in it. In a transverse view the level in the plane wins; in a sagittal
    view, where every target lies near the plane, the one inside the image, not a level 80 mm
    beyond its edge."""
    return int(np.argmin(distance_to_view(targets_image_mm, extent_mm)))


# --------------------------------------------------------------------------------------------------
# Per frame: the region in one image plane


@dataclass
class ImagePath:
    """A needle path drawn in the image, pixels (u right, v down).

    Attributes
    ----------
    level : level name.
    entry_uv : (2,) skin entry, pixels.
    target_uv : (2,) target, pixels.
    cephalad_deg, left_deg : anatomical insertion angles of this path, deg.
    depth_mm : entry to target, mm.
    kind : ``"recommended"`` (the level's recommended path lies in the plane) or ``"in-plane"``
        (the centre of the widest in-plane safe fan, when the recommended path is out of plane).
    """

    level: str
    entry_uv: np.ndarray
    target_uv: np.ndarray
    cephalad_deg: float
    left_deg: float
    depth_mm: float
    kind: str = "recommended"


@dataclass
class ImageRegion:
    """One level's safe region in one image: filled mask and the path to draw (or None)."""

    mask: np.ndarray
    path: ImagePath | None = None
    n_in_plane: int = 0


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Start/stop (exclusive) index pairs of the runs of True in a 1-D bool array."""
    f = np.concatenate([[False], flags, [False]]).astype(np.int8)
    d = np.diff(f)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def project_region(
    region: SafeRegion,
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = SLAB_MM,
    max_gap_deg: float = 4.0,
    spare_mm: float = 0.0,
) -> ImageRegion:
    """The safe region cut by one image plane, rasterised; and the path to draw.

    A path (segment target -> skin entry) is *in plane* when both its ends lie within ``slab_mm``
    of the image plane (so all of it does). In-plane paths are sorted by their angle in the plane
    around the target; each run of consecutive safe ones (not interrupted by a blocked in-plane
    path nor by an angular gap over ``max_gap_deg``) is filled as a fan polygon
    ``[target, entries...]``.

    Parameters
    ----------
    region : the level's :class:`SafeRegion` (``mri`` frame).
    mri_T_image : (4, 4) image pose in ``mri`` (``inv(world_T_mri) @ world_T_image``), mm.
    spacing_mm : (su, sv) pixel spacing, mm per pixel; pixel (u, v) is at (u su, v sv, 0) mm.
    image_shape : (H, W[, C]) of the B-mode image.
    slab_mm : half-thickness of the slab around the image plane, mm.
    max_gap_deg : larger angular gaps between in-plane samples split the fan, deg.
    spare_mm : only paths keeping this much more clearance from bone than the region's own are
        drawn (the predicted error eroding the region, :meth:`SafeRegion.safe_with`), mm.

    Returns
    -------
    ImageRegion
        ``mask`` (H, W) bool; ``path`` the recommended path if in plane, else the centre of the
        widest in-plane safe fan (``kind="in-plane"``), else None.
    """
    h, w = int(image_shape[0]), int(image_shape[1])
    mask = np.zeros((h, w), np.uint8)  # 0 or 1 only: returned as a bool view of itself
    image_T_mri = invert(np.asarray(mri_T_image, float))
    R, t = image_T_mri[:3, :3], image_T_mri[:3, 3]
    tgt = R @ region.target + t
    region_safe = region.safe_with(spare_mm)
    if abs(tgt[2]) > slab_mm or not region_safe.any():
        return ImageRegion(mask.view(bool))
    z = region.ends @ R[2] + t[2]
    band = np.flatnonzero(np.abs(z) <= slab_mm)
    if len(band) == 0:
        return ImageRegion(mask.view(bool))
    xy = region.ends[band] @ R[:2].T + t[:2]  # image-frame mm
    theta = np.arctan2(xy[:, 1] - tgt[1], xy[:, 0] - tgt[0])
    order = np.argsort(theta)
    band, xy, theta = band[order], xy[order], theta[order]
    safe = region_safe[band]
    scale = 1.0 / np.asarray(spacing_mm, float)
    shift = 4
    to_px = lambda p: np.round(p * scale * (1 << shift)).astype(np.int32)  # noqa: E731
    tgt_px = to_px(tgt[:2])
    gap = np.radians(max_gap_deg)
    runs = []
    for a, b in _runs(safe):
        cut = np.flatnonzero(np.diff(theta[a:b]) > gap) + 1 + a
        bounds = np.concatenate([[a], cut, [b]])
        runs += list(zip(bounds[:-1], bounds[1:]))
    polys = [np.vstack([tgt_px, to_px(xy[a:b])]) for a, b in runs if b - a >= 2]
    if polys:
        cv2.fillPoly(mask, polys, 1, lineType=cv2.LINE_8, shift=shift)
    for a, b in runs:
        if b - a == 1:
            cv2.line(mask, tuple(tgt_px), tuple(to_px(xy[a])), 1, 2, cv2.LINE_8, shift)
    # the path to draw: only when something of the level shows in the image
    tgt_uv = tgt[:2] * scale
    if not mask.any() and not (0 <= tgt_uv[0] < w and 0 <= tgt_uv[1] < h):
        return ImageRegion(mask.view(bool), None, int(len(band)))
    ze = region.recommended_entry @ R[2] + t[2]
    path = None
    rec_ok = bool(region_safe[int(np.argmax(region.directions @ region.recommended_direction))])
    if abs(ze) <= slab_mm and rec_ok:
        path = ImagePath(region.level, (R[:2] @ region.recommended_entry + t[:2]) * scale,
                         tgt_uv, region.cephalad_deg, region.left_deg, region.depth_mm)
    elif runs:
        a, b = max(runs, key=lambda r: theta[r[1] - 1] - theta[r[0]])
        mid = 0.5 * (theta[a] + theta[b - 1])
        k = a + int(np.argmin(np.abs(theta[a:b] - mid)))
        ceph, left = insertion_angles(-region.directions[band[k]])
        path = ImagePath(region.level, xy[k] * scale, tgt_uv, float(ceph), float(left),
                         float(np.linalg.norm(region.ends[band[k]] - region.target)), "in-plane")
    return ImageRegion(mask.view(bool), path, int(len(band)))


def region_in_image(
    region: SafeRegion,
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = SLAB_MM,
) -> np.ndarray:
    """(H, W) bool mask of the level's safe region in the image (see :func:`project_region`)."""
    return project_region(region, mri_T_image, spacing_mm, image_shape, slab_mm).mask


def entry_in_image(
    region: SafeRegion,
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = SLAB_MM,
) -> np.ndarray | None:
    """(u, v) pixels of the recommended skin entry if it lies within ``slab_mm`` of the plane."""
    p = project_region(region, mri_T_image, spacing_mm, image_shape, slab_mm).path
    return p.entry_uv if p is not None and p.kind == "recommended" else None


def project_regions(
    regions: Mapping[str, SafeRegion],
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = SLAB_MM,
    spare_mm: float | Mapping[str, float] = 0.0,
) -> tuple[dict[str, np.ndarray], dict[str, ImagePath | None]]:
    """All levels for one frame: ``(masks, paths)`` dicts keyed by level (see :func:`project_region`);
    ``spare_mm`` one clearance for every level, or one per level (0 for a level it does not name)."""
    def spare(k: str) -> float:
        return float(spare_mm.get(k, 0.0)) if isinstance(spare_mm, Mapping) else float(spare_mm)

    out = {k: project_region(r, mri_T_image, spacing_mm, image_shape, slab_mm, spare_mm=spare(k))
           for k, r in regions.items()}
    return {k: v.mask for k, v in out.items()}, {k: v.path for k, v in out.items()}


@dataclass
class WorldPath:
    """The recommended path of a level in the world (tracker) frame, mm and deg.

    Attributes
    ----------
    level : level name.
    entry_world, target_world : (3,) mm.
    needle_world : (3,) unit needle direction (entry toward target), world.
    cephalad_deg, left_deg : anatomical angles (module docstring; the same as in ``mri``).
    in_plane_deg, out_of_plane_deg, off_beam_deg : the needle relative to the probe (probetip
        frame: from the beam +y toward +x, toward +z, and in total), deg; nan without a probe pose.
    """

    level: str
    entry_world: np.ndarray
    target_world: np.ndarray
    needle_world: np.ndarray
    cephalad_deg: float
    left_deg: float
    in_plane_deg: float = float("nan")
    out_of_plane_deg: float = float("nan")
    off_beam_deg: float = float("nan")


def path_in_world(region: SafeRegion, world_T_mri: ArrayLike,
                  world_T_probetip: ArrayLike | None = None) -> WorldPath:
    """Map a level's recommended path into the world; angles to the probe if its pose is given.

    Parameters
    ----------
    region : the level's :class:`SafeRegion` (``mri``).
    world_T_mri : (4, 4) the registration, mm.
    world_T_probetip : (4, 4) tracked probe pose, optional.
    """
    T = np.asarray(world_T_mri, float)
    n_mri = -region.recommended_direction
    n_w = apply_vectors(T, n_mri)
    out = WorldPath(region.level, apply(T, region.recommended_entry), apply(T, region.target),
                    n_w, region.cephalad_deg, region.left_deg)
    if world_T_probetip is not None:
        n_p = apply_vectors(invert(np.asarray(world_T_probetip, float)), n_w)
        out.in_plane_deg = float(np.degrees(np.arctan2(n_p[0], n_p[1])))
        out.out_of_plane_deg = float(np.degrees(np.arctan2(n_p[2], n_p[1])))
        out.off_beam_deg = float(np.degrees(np.arccos(np.clip(n_p[1], -1.0, 1.0))))
    return out
