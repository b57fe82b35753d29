"""The safe needle insertion region (the thesis' Algorithm 2), its image overlay and trust gate.

Per interspinous level, once, in the ``mri`` frame (DICOM LPS, mm: +x left, +y posterior,
+z superior):

1. sample unit directions ``d`` over the posterior cap (within ``max_angle_deg`` of +y) from the
   target;
2. cast each path ``target + s d`` against the bones and the skin (Embree, :class:`MeshScene`);
   a path is *safe* when no bone is met before the skin, by the central ray nor by a ring of
   ``n_offsets`` parallel rays at ``needle_radius_mm + margin_mm`` around it (a cylinder of
   clearance around the needle);
3. keep the largest inscribed cone of safe directions (half-angle and axis) and a recommended
   path: the cone axis, i.e. the safe direction farthest (in angle) from every blocked one and
   from the edge of the sampled cap.

Per frame, the precomputed path end points are moved into the image by ``inv(mri_T_image)`` and
the safe paths that lie within ``slab_mm`` of the image plane are filled as fans (no ray casting
per frame).

Insertion angles (degrees) describe the *needle* direction ``n`` (from the skin entry toward the
target, ``n = -d``), decomposed as ``n ~ (tan(left), -1, tan(cephalad))`` in ``mri``:

- ``cephalad_deg = atan2(n_z, -n_y)``: tilt in the sagittal plane from straight anterior (the
  direction opposite the posterior skin normal of a flat back); positive when the tip heads
  toward the head (+z), i.e. the entry point lies caudal of the target.
- ``left_deg = atan2(n_x, -n_y)``: tilt in the transverse (axial) plane; positive when the tip
  heads toward the patient's left (+x), i.e. the entry lies on the patient's right.

The same anatomical angles hold in the world after registration (they move with the anatomy).
Relative to a tracked probe (:func:`path_in_world`) the needle is also given in the probetip frame
(+y along the beam, +x along the array toward image right, +z elevation):
``in_plane_deg = atan2(n_x, n_y)`` (toward image right), ``out_of_plane_deg = atan2(n_z, n_y)``
and ``off_beam_deg``, the angle between the needle and the beam.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from lpguide.geometry.raycast import MeshScene, fibonacci_directions
from lpguide.geometry.transforms import (
    apply,
    apply_vectors,
    invert,
    rotation_error_deg,
)

__all__ = [
    "POSTERIOR",
    "SafeRegion",
    "ImagePath",
    "ImageRegion",
    "WorldPath",
    "GateThresholds",
    "GuidanceGate",
    "insertion_angles",
    "compute_safe_region",
    "precompute_safe_regions",
    "project_region",
    "region_in_image",
    "entry_in_image",
    "project_regions",
    "path_in_world",
    "banner_text",
    "draw_overlay",
]

POSTERIOR = np.array([0.0, 1.0, 0.0])
#: Length (mm) given to a path that never meets the skin (used only to place it in the image).
NO_SKIN_LENGTH_MM = 100.0
#: 22 G spinal needle, outer diameter 0.72 mm: radius rounded up, mm.
DEFAULT_NEEDLE_RADIUS_MM = 0.45
DEFAULT_MARGIN_MM = 1.0


# --------------------------------------------------------------------------------------------------
# Angles


def insertion_angles(needle_dir: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Cephalad and leftward tilt (deg) of needle directions given in the ``mri`` frame.

    Parameters
    ----------
    needle_dir : (3,) or (N, 3) array_like
        Needle directions, from the skin entry toward the target (anterior), ``mri`` frame.

    Returns
    -------
    cephalad_deg, left_deg : () or (N,) ndarray
        ``atan2(n_z, -n_y)`` and ``atan2(n_x, -n_y)`` in degrees (see the module docstring).
    """
    n = np.asarray(needle_dir, float)
    ceph = np.degrees(np.arctan2(n[..., 2], -n[..., 1]))
    left = np.degrees(np.arctan2(n[..., 0], -n[..., 1]))
    return ceph, left


# --------------------------------------------------------------------------------------------------
# Precomputation (once per level)


@dataclass
class SafeRegion:
    """Bone-free straight needle paths from one interspinous target to the skin, ``mri``, mm.

    Attributes
    ----------
    level : level name, e.g. ``"L3/L4"``.
    target : (3,) target inside the dural sac, mm.
    directions : (N, 3) all sampled unit path directions, from the target toward the skin.
    safe : (N,) True where the path reaches the skin with ``clearance_mm`` from every bone.
    t_skin : (N,) distance from the target to the skin along each direction, mm (inf if none).
    t_bone : (N,) distance to the first bone hit of the central ray, mm (inf if none).
    ends : (N, 3) path end points: the skin entry (or ``NO_SKIN_LENGTH_MM`` out if none), mm.
    clearance_mm : needle radius + margin used for the safety test, mm.
    max_angle_deg : half-angle of the sampled cap around ``axis``, deg.
    axis : (3,) axis of the sampled cap (+y, posterior).
    cone_half_angle_deg : half-angle of the largest cone of safe directions inside the cap, deg.
    cone_axis : (3,) unit axis of that cone (target toward skin).
    recommended_direction : (3,) unit path direction of the recommended path (the cone axis).
    recommended_entry : (3,) its skin entry point, mm.
    depth_mm : skin entry to target along the recommended path, mm.
    cephalad_deg, left_deg : insertion angles of the recommended needle (module docstring), deg.
    skin_angle_deg : angle between the recommended needle and the inward skin normal at the
        entry, deg (nan without a skin mesh normal).
    """

    level: str
    target: np.ndarray
    directions: np.ndarray
    safe: np.ndarray
    t_skin: np.ndarray
    t_bone: np.ndarray
    ends: np.ndarray
    clearance_mm: float
    max_angle_deg: float
    axis: np.ndarray
    cone_half_angle_deg: float
    cone_axis: np.ndarray
    recommended_direction: np.ndarray
    recommended_entry: np.ndarray
    depth_mm: float
    cephalad_deg: float
    left_deg: float
    skin_angle_deg: float = float("nan")

    @property
    def safe_directions(self) -> np.ndarray:
        """(M, 3) the safe unit directions (target toward skin)."""
        return self.directions[self.safe]

    @property
    def safe_entries(self) -> np.ndarray:
        """(M, 3) skin entry points of the safe paths, mm."""
        return self.ends[self.safe]

    @property
    def safe_fraction(self) -> float:
        """Fraction of the sampled directions that are safe."""
        return float(self.safe.mean()) if len(self.safe) else 0.0

    @property
    def empty(self) -> bool:
        """True when no safe path was found."""
        return not bool(self.safe.any())

    def summary(self) -> dict:
        """JSON-ready numbers (mm, deg) of the level, ``mri`` frame."""
        r = lambda v: [round(float(x), 3) for x in v]  # noqa: E731
        return {
            "level": self.level,
            "target_mri_mm": r(self.target),
            "safe_fraction": round(self.safe_fraction, 4),
            "clearance_mm": self.clearance_mm,
            "cone_half_angle_deg": round(self.cone_half_angle_deg, 2),
            "cone_axis_mri": r(self.cone_axis),
            "entry_mri_mm": r(self.recommended_entry),
            "depth_mm": round(self.depth_mm, 2),
            "cephalad_deg": round(self.cephalad_deg, 2),
            "left_deg": round(self.left_deg, 2),
            "skin_angle_deg": round(self.skin_angle_deg, 2),
        }


def _perpendicular_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (N, 3) perpendicular to each unit direction in ``d`` and to each other."""
    ref = np.where(np.abs(d[:, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    e1 = np.cross(d, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(d, e1)


def _largest_cone(dirs: np.ndarray, safe: np.ndarray, axis: np.ndarray,
                  max_angle_deg: float) -> tuple[float, int]:
    """Largest inscribed cone of safe directions inside the cap (as :func:`anatomy.free_cone`).

    The half-angle at a safe direction is its angle to the nearest blocked direction, bounded by
    its angle to the cap's edge. Returns (half-angle deg, index of the axis in ``dirs``); (0, -1)
    if nothing is safe.
    """
    if not safe.any():
        return 0.0, -1
    cand = dirs[safe]
    half = np.radians(max_angle_deg) - np.arccos(np.clip(cand @ axis, -1.0, 1.0))
    if (~safe).any():
        chord, _ = cKDTree(dirs[~safe]).query(cand, k=1)
        half = np.minimum(half, 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0)))
    best = int(np.argmax(half))
    return float(np.degrees(max(half[best], 0.0))), int(np.flatnonzero(safe)[best])


def _skin_normals(skin: trimesh.Trimesh | None, points: np.ndarray) -> np.ndarray:
    """Outward skin normals (N, 3) at points on the skin: the nearest vertex's normal."""
    if skin is None:
        return np.full_like(points, np.nan)
    _, idx = cKDTree(skin.vertices).query(points, k=1)
    return np.asarray(skin.vertex_normals)[idx]


def compute_safe_region(
    bones: MeshScene,
    skin: MeshScene,
    target: ArrayLike,
    level: str = "",
    *,
    skin_mesh: trimesh.Trimesh | None = None,
    axis: ArrayLike = POSTERIOR,
    max_angle_deg: float = 60.0,
    n_dirs: int = 20000,
    needle_radius_mm: float = DEFAULT_NEEDLE_RADIUS_MM,
    margin_mm: float = DEFAULT_MARGIN_MM,
    n_offsets: int = 8,
) -> SafeRegion:
    """Safe region of one target: which straight paths to the skin keep clear of bone.

    Parameters
    ----------
    bones : ray-casting scene of the vertebrae, ``mri`` frame, mm.
    skin : ray-casting scene of the (posterior) skin surface, ``mri`` frame, mm.
    target : (3,) target point, ``mri`` frame, mm.
    level : level name stored in the result.
    skin_mesh : the skin mesh, for the skin normal at the entry (optional).
    axis : axis of the sampled cap (default +y, posterior).
    max_angle_deg : the cap's half-angle, deg.
    n_dirs : number of sampled directions (Fibonacci spiral over the cap).
    needle_radius_mm, margin_mm : a path is safe when every point within
        ``needle_radius_mm + margin_mm`` of its axis is bone-free up to the skin (tested with
        ``n_offsets`` parallel rays on that circle and the central ray). 0 tests the axis only.
    n_offsets : rays on the clearance circle.

    Returns
    -------
    SafeRegion
    """
    target = np.asarray(target, float).reshape(3)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    dirs = fibonacci_directions(n_dirs, axis, max_angle_deg)
    origins = np.broadcast_to(target, dirs.shape)
    t_bone, _ = bones.first_hit(origins, dirs)
    t_skin, _ = skin.first_hit(origins, dirs)
    safe = np.isfinite(t_skin) & ~(t_bone < t_skin)
    clearance = float(needle_radius_mm + margin_mm)
    if clearance > 0 and n_offsets > 0:
        e1, e2 = _perpendicular_basis(dirs)
        ang = 2 * np.pi * np.arange(n_offsets) / n_offsets
        ring = clearance * (np.cos(ang)[:, None, None] * e1 + np.sin(ang)[:, None, None] * e2)
        idx = np.flatnonzero(safe)  # only paths the central ray passed can still be safe
        o = (target + ring[:, idx]).reshape(-1, 3)
        t_off, _ = bones.first_hit(o, np.tile(dirs[idx], (n_offsets, 1)))
        hit = (t_off.reshape(n_offsets, -1) < t_skin[idx]).any(axis=0)
        safe[idx[hit]] = False
    length = np.where(np.isfinite(t_skin), t_skin, NO_SKIN_LENGTH_MM)
    ends = target + dirs * length[:, None]
    half, k = _largest_cone(dirs, safe, axis, max_angle_deg)
    if k < 0:  # nothing safe: report the cap axis, flagged by an empty region
        k = int(np.argmax(dirs @ axis))
    cone_axis = dirs[k].copy()
    rec_dir = dirs[k].copy()
    entry = ends[k].copy()
    ceph, left = insertion_angles(-rec_dir)
    normal = _skin_normals(skin_mesh, entry[None])[0]
    skin_angle = float(np.degrees(np.arccos(np.clip(-normal @ -rec_dir, -1.0, 1.0))))
    return SafeRegion(
        level=level, target=target, directions=dirs, safe=safe, t_skin=t_skin, t_bone=t_bone,
        ends=ends, clearance_mm=clearance if n_offsets > 0 else 0.0,
        max_angle_deg=float(max_angle_deg), axis=axis, cone_half_angle_deg=half,
        cone_axis=cone_axis, recommended_direction=rec_dir, recommended_entry=entry,
        depth_mm=float(length[k]), cephalad_deg=float(ceph), left_deg=float(left),
        skin_angle_deg=skin_angle,
    )


def precompute_safe_regions(
    bones: Mapping[str, trimesh.Trimesh] | MeshScene,
    skin: trimesh.Trimesh | MeshScene,
    targets: Mapping[str, ArrayLike],
    **kwargs,
) -> dict[str, SafeRegion]:
    """Safe regions of every interspinous target, ``mri`` frame (once per MRI).

    Parameters
    ----------
    bones : vertebra meshes (label -> watertight mesh) or a ready :class:`MeshScene`, mm.
    skin : the skin surface (mesh or scene), mm.
    targets : level -> (3,) target, ``mri`` mm (``Landmarks.interspinous_targets``).
    **kwargs : passed to :func:`compute_safe_region` (``max_angle_deg``, ``n_dirs``,
        ``needle_radius_mm``, ``margin_mm``, ``n_offsets``, ``axis``).

    Returns
    -------
    dict level -> SafeRegion, in the order of ``targets``.
    """
    bone_scene = bones if isinstance(bones, MeshScene) else MeshScene(dict(bones))
    skin_mesh = skin if isinstance(skin, trimesh.Trimesh) else None
    skin_scene = skin if isinstance(skin, MeshScene) else MeshScene(skin)
    return {
        k: compute_safe_region(bone_scene, skin_scene, t, k, skin_mesh=skin_mesh, **kwargs)
        for k, t in targets.items()
    }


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
    slab_mm: float = 2.5,
    max_gap_deg: float = 4.0,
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

    Returns
    -------
    ImageRegion
        ``mask`` (H, W) bool; ``path`` the recommended path if in plane, else the centre of the
        widest in-plane safe fan (``kind="in-plane"``), else None.
    """
    h, w = int(image_shape[0]), int(image_shape[1])
    mask = np.zeros((h, w), np.uint8)
    image_T_mri = invert(np.asarray(mri_T_image, float))
    R, t = image_T_mri[:3, :3], image_T_mri[:3, 3]
    tgt = R @ region.target + t
    if abs(tgt[2]) > slab_mm or region.empty:
        return ImageRegion(mask.astype(bool))
    z = region.ends @ R[2] + t[2]
    band = np.flatnonzero(np.abs(z) <= slab_mm)
    if len(band) == 0:
        return ImageRegion(mask.astype(bool))
    xy = region.ends[band] @ R[:2].T + t[:2]  # image-frame mm
    theta = np.arctan2(xy[:, 1] - tgt[1], xy[:, 0] - tgt[0])
    order = np.argsort(theta)
    band, xy, theta = band[order], xy[order], theta[order]
    safe = region.safe[band]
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
        return ImageRegion(mask.astype(bool), None, int(len(band)))
    ze = region.recommended_entry @ R[2] + t[2]
    path = None
    if abs(ze) <= slab_mm:
        path = ImagePath(region.level, (R[:2] @ region.recommended_entry + t[:2]) * scale,
                         tgt_uv, region.cephalad_deg, region.left_deg, region.depth_mm)
    elif runs:
        a, b = max(runs, key=lambda r: theta[r[1] - 1] - theta[r[0]])
        mid = 0.5 * (theta[a] + theta[b - 1])
        k = a + int(np.argmin(np.abs(theta[a:b] - mid)))
        ceph, left = insertion_angles(-region.directions[band[k]])
        path = ImagePath(region.level, xy[k] * scale, tgt_uv, float(ceph), float(left),
                         float(np.linalg.norm(region.ends[band[k]] - region.target)), "in-plane")
    return ImageRegion(mask.astype(bool), path, int(len(band)))


def region_in_image(
    region: SafeRegion,
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = 2.5,
) -> np.ndarray:
    """(H, W) bool mask of the level's safe region in the image (see :func:`project_region`)."""
    return project_region(region, mri_T_image, spacing_mm, image_shape, slab_mm).mask


def entry_in_image(
    region: SafeRegion,
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = 2.5,
) -> np.ndarray | None:
    """(u, v) pixels of the recommended skin entry if it lies within ``slab_mm`` of the plane."""
    p = project_region(region, mri_T_image, spacing_mm, image_shape, slab_mm).path
    return p.entry_uv if p is not None and p.kind == "recommended" else None


def project_regions(
    regions: Mapping[str, SafeRegion],
    mri_T_image: ArrayLike,
    spacing_mm: tuple[float, float],
    image_shape: tuple[int, ...],
    slab_mm: float = 2.5,
) -> tuple[dict[str, np.ndarray], dict[str, ImagePath | None]]:
    """All levels for one frame: ``(masks, paths)`` dicts keyed by level (see :func:`project_region`)."""
    out = {k: project_region(r, mri_T_image, spacing_mm, image_shape, slab_mm)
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


# --------------------------------------------------------------------------------------------------
# Drawing

#: Colours, BGR.
GREEN = (0, 200, 0)
RED = (0, 0, 210)
YELLOW = (0, 230, 255)
WHITE = (255, 255, 255)


def banner_text(reason: str) -> str:
    """The withheld banner: ``"NOT REGISTERED — guidance withheld: <reason>"``."""
    return f"NOT REGISTERED \u2014 guidance withheld: {reason}"


_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _ascii(text: str) -> str:
    """Hershey fonts draw ASCII only: the em dash becomes '-'."""
    return text.replace("\u2014", "-").encode("ascii", "replace").decode()


def _wrap(text: str, width_px: int, scale: float) -> list[str]:
    """Greedy word wrap of ``text`` to lines at most ``width_px`` wide (a long word stays whole)."""
    lines: list[str] = []
    for word in _ascii(text).split():
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(trial, _FONT, scale, 1)[0][0] <= width_px:
            lines[-1] = trial
        else:
            lines.append(word)
    return lines or [""]


def _put(img: np.ndarray, text: str, org: tuple[int, int], scale: float, colour) -> None:
    cv2.putText(img, _ascii(text), org, _FONT, scale, colour, 1, cv2.LINE_AA)


def draw_overlay(
    bmode: np.ndarray,
    masks: Mapping[str, np.ndarray] | None,
    entries: Mapping[str, ImagePath | None] | None,
    status: str,
    reason: str = "",
    alpha: float = 0.35,
) -> np.ndarray:
    """The guidance overlay on a B-mode frame (BGR uint8).

    ``status == "valid"``: each level's safe region blended translucent green with an outline,
    the path (entry dot, needle line to the target) in yellow and a text line per level with its
    angles. Any other status (``"withheld"``): no region, path or angle at all, only a plain red
    banner :func:`banner_text` across the top: a stale or unverified region never looks valid.

    Parameters
    ----------
    bmode : (H, W) gray or (H, W, 3) BGR image, uint8.
    masks : level -> (H, W) bool from :func:`region_in_image` (ignored when withheld).
    entries : level -> :class:`ImagePath` or None (ignored when withheld).
    status : ``"valid"`` or ``"withheld"``.
    reason : why guidance is withheld (shown in the banner).
    alpha : opacity of the green fill.
    """
    img = np.asarray(bmode)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
    h, w = out.shape[:2]
    scale = max(0.35, min(1.0, w / 900.0))
    line_h = int(round(30 * scale)) + 6
    if status != "valid":
        lines = _wrap(banner_text(reason or "registration not verified"), w - 12, scale)
        cv2.rectangle(out, (0, 0), (w - 1, line_h * len(lines) + 8), RED, thickness=-1)
        for i, text in enumerate(lines):
            _put(out, text, (6, line_h * (i + 1) - 2), scale, WHITE)
        return out
    masks = masks or {}
    entries = entries or {}
    union = np.zeros((h, w), bool)
    for m in masks.values():
        if m is not None and m.shape == (h, w):
            union |= m
    if union.any():
        u8 = union.astype(np.uint8)
        green = np.empty_like(out)
        green[:] = GREEN
        cv2.copyTo(cv2.addWeighted(out, 1 - alpha, green, alpha, 0.0), u8, out)
        contours, _ = cv2.findContours(u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, GREEN, 1, cv2.LINE_AA)
    texts = []
    for level in sorted(set(masks) | set(entries)):
        p = entries.get(level)
        if p is not None:
            e = tuple(int(round(c)) for c in p.entry_uv)
            tg = tuple(int(round(c)) for c in p.target_uv)
            cv2.line(out, e, tg, YELLOW, 2, cv2.LINE_AA)
            cv2.circle(out, e, 5, YELLOW, -1, cv2.LINE_AA)
            cv2.drawMarker(out, tg, YELLOW, cv2.MARKER_CROSS, 12, 2)
            tag = "" if p.kind == "recommended" else " in-plane"
            texts.append(f"{level}{tag}: ceph {p.cephalad_deg:+.0f} left {p.left_deg:+.0f} deg, "
                         f"{p.depth_mm:.0f} mm")
        elif masks.get(level) is not None and masks[level].any():
            texts.append(f"{level}: safe region")
    y = line_h  # text last, on a dark backdrop, so that no drawing hides it
    for line in (ln for text in texts for ln in _wrap(text, w - 12, scale)):
        (tw, th), base = cv2.getTextSize(line, _FONT, scale, 1)
        cv2.rectangle(out, (3, y - th - 3), (min(w - 1, 9 + tw), y + base), (0, 0, 0), -1)
        _put(out, line, (6, y), scale, GREEN)
        y += line_h
    return out


# --------------------------------------------------------------------------------------------------
# Trust


@dataclass
class GateThresholds:
    """When guidance is withheld (every limit inclusive of the good side).

    Attributes
    ----------
    min_fitness : registration fitness (inlier fraction) below this withholds.
    max_rmse_mm : inlier RMSE above this withholds, mm.
    max_frames_without_bone : more consecutive frames without bone edges withhold.
    max_seconds_without_bone : longer without a frame with bone edges withholds, s.
    max_jump_mm : a larger frame-to-frame move of the reference points under ``world_T_mri``, mm.
    max_jump_deg : a larger frame-to-frame rotation of ``world_T_mri``, deg.
    recover_frames : consecutive good frames (with bone edges) needed to show guidance again.
    """

    min_fitness: float = 0.5
    max_rmse_mm: float = 2.0
    max_frames_without_bone: int = 10
    max_seconds_without_bone: float = 1.0
    max_jump_mm: float = 5.0
    max_jump_deg: float = 5.0
    recover_frames: int = 5


@dataclass
class GuidanceGate:
    """Per-frame trust logic: is the registration good enough to draw the safe region?

    Starts withheld; becomes valid after ``recover_frames`` consecutive good frames; any bad
    frame withholds at once, and the count starts again (hysteresis). A *good* frame has a
    registration with fitness and RMSE within limits, bone edges in the frame, and no jump.
    Frames without bone edges do not withhold while they last no longer than the limits, but do
    not count toward recovery.

    Parameters
    ----------
    thresholds : the limits.
    ref_points_mri : (K, 3) points (e.g. the targets), ``mri`` mm, whose displacement measures
        the translation jump (default: the ``mri`` origin).
    """

    thresholds: GateThresholds = field(default_factory=GateThresholds)
    ref_points_mri: np.ndarray | None = None
    status: str = field(default="withheld", init=False)
    reason: str = field(default="awaiting registration", init=False)
    _good_run: int = field(default=0, init=False, repr=False)
    _prev_T: np.ndarray | None = field(default=None, init=False, repr=False)
    _last_bone_t: float | None = field(default=None, init=False, repr=False)
    _frames_without_bone: int = field(default=0, init=False, repr=False)

    def reset(self) -> None:
        """Back to the initial, withheld state."""
        self.status, self.reason = "withheld", "awaiting registration"
        self._good_run, self._prev_T = 0, None
        self._last_bone_t, self._frames_without_bone = None, 0

    def jump(self, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
        """(translation mm, rotation deg) between two ``world_T_mri`` at the reference points."""
        p = (np.zeros((1, 3)) if self.ref_points_mri is None
             else np.asarray(self.ref_points_mri, float).reshape(-1, 3))
        mm = float(np.linalg.norm(apply(a, p) - apply(b, p), axis=1).max())
        return mm, float(rotation_error_deg(a, b))

    def _problem(self, t_s, world_T_mri, fitness, rmse_mm, has_bone_edges) -> str:
        th = self.thresholds
        if has_bone_edges:
            self._last_bone_t, self._frames_without_bone = t_s, 0
        else:
            self._frames_without_bone += 1
        T = None if world_T_mri is None else np.asarray(world_T_mri, float)
        prev, self._prev_T = self._prev_T, T
        if T is None or not np.all(np.isfinite(T)):
            self._prev_T = None
            return "no registration"
        if not np.isfinite(fitness) or fitness < th.min_fitness:
            return f"registration fitness {fitness:.2f} < {th.min_fitness:.2f}"
        if not np.isfinite(rmse_mm) or rmse_mm > th.max_rmse_mm:
            return f"inlier RMSE {rmse_mm:.2f} mm > {th.max_rmse_mm:.2f} mm"
        if self._last_bone_t is None:
            return "no bone edges seen yet"
        if self._frames_without_bone > th.max_frames_without_bone:
            return f"no bone edges for {self._frames_without_bone} frames"
        if t_s - self._last_bone_t > th.max_seconds_without_bone:
            return f"no bone edges for {t_s - self._last_bone_t:.1f} s"
        if prev is not None:
            mm, deg = self.jump(prev, T)
            if mm > th.max_jump_mm or deg > th.max_jump_deg:
                return f"registration jumped {mm:.1f} mm / {deg:.1f} deg"
        return ""

    def update(self, t_s: float, world_T_mri: ArrayLike | None, fitness: float, rmse_mm: float,
               has_bone_edges: bool, local_problem: str = "") -> tuple[str, str]:
        """Feed one frame; returns ``(status, reason)``, status ``"valid"`` or ``"withheld"``.

        Parameters
        ----------
        t_s : frame time, s (monotonic clock).
        world_T_mri : (4, 4) this frame's registration, or None when there is none.
        fitness : registration fitness in [0, 1] (inlier fraction).
        rmse_mm : inlier RMSE, mm.
        has_bone_edges : whether bone edges were found in this frame.
        local_problem : non-empty when the per-frame refinement distrusts the registration
            (e.g. its updates keep being rejected); withholds like any other problem.
        """
        problem = self._problem(float(t_s), world_T_mri, float(fitness), float(rmse_mm),
                                bool(has_bone_edges))
        problem = local_problem or problem
        k = self.thresholds.recover_frames
        if problem:
            self._good_run = 0
            self.status, self.reason = "withheld", problem
        elif has_bone_edges:
            self._good_run += 1
            if self.status != "valid":
                if self._good_run >= k:
                    self.status, self.reason = "valid", ""
                else:
                    self.reason = f"verifying registration: {self._good_run}/{k} good frames"
        elif self.status != "valid":
            self.reason = f"verifying registration: {self._good_run}/{k} good frames"
        return self.status, self.reason
