"""The safe needle insertion region of each level (the thesis' Algorithm 2), computed once per MRI.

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
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from lpguide.geometry.raycast import MeshScene, fibonacci_directions

POSTERIOR = np.array([0.0, 1.0, 0.0])
#: Length (mm) given to a path that never meets the skin (used only to place it in the image).
NO_SKIN_LENGTH_MM = 100.0
#: 22 G spinal needle, outer diameter 0.72 mm: radius rounded up, mm.
DEFAULT_NEEDLE_RADIUS_MM = 0.45
DEFAULT_MARGIN_MM = 1.0
#: Extra clearances (beyond the needle radius + margin) each safe path is tested at, mm: a frame
#: whose predicted error bound is ``b`` draws only the paths that keep at least ``b`` more.
SPARE_STEPS_MM = (0.5, 1.0, 1.5, 2.0, 3.0)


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
    spare_mm : (N,) the largest extra clearance of :data:`SPARE_STEPS_MM` (0 if none) each safe
        path keeps from bone beyond ``clearance_mm``; -1 where the path is not safe, mm.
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
    spare_mm: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.spare_mm is None:  # regions saved before the spare clearance was measured
            self.spare_mm = np.where(np.asarray(self.safe, bool), 0.0, -1.0)

    def safe_with(self, spare_mm: float = 0.0) -> np.ndarray:
        """(N,) the paths safe with ``spare_mm`` more clearance than ``clearance_mm`` (a predicted
        error eroding the region)."""
        return self.safe if spare_mm <= 0 else self.safe & (self.spare_mm >= spare_mm - 1e-9)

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

    @property
    def reach_mm(self) -> float:
        """How far from its target the region reaches: its farthest safe path's skin end, mm (a
        plane farther than this, plus the slab, cannot show any of it)."""
        s = np.asarray(self.safe, bool)
        return float(np.max(np.linalg.norm(self.ends[s] - self.target, axis=1))) if s.any() else 0.0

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
    spare = np.where(safe, 0.0, -1.0)
    if n_offsets > 0:
        e1, e2 = _perpendicular_basis(dirs)
        ang = 2 * np.pi * np.arange(n_offsets) / n_offsets
        idx = np.flatnonzero(safe)
        for extra in SPARE_STEPS_MM:  # each step tests only the paths the previous one kept
            if len(idx) == 0:
                break
            r = clearance + extra
            ring = r * (np.cos(ang)[:, None, None] * e1[idx] + np.sin(ang)[:, None, None] * e2[idx])
            o = (target + ring).reshape(-1, 3)
            t_off, _ = bones.first_hit(o, np.tile(dirs[idx], (n_offsets, 1)))
            ok = ~(t_off.reshape(n_offsets, -1) < t_skin[idx]).any(axis=0)
            idx = idx[ok]
            spare[idx] = extra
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
        skin_angle_deg=skin_angle, spare_mm=spare,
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


def safe_regions_cached(bone: trimesh.Trimesh, skin: trimesh.Trimesh, targets: Mapping[str, ArrayLike],
                        bone_scene: MeshScene | None = None) -> dict[str, SafeRegion]:
    """``precompute_safe_regions(MeshScene(bone), MeshScene(skin), targets)``, built once per bone
    and skin surface and targets (:func:`lpguide.cache.cached`; seconds on a full-resolution
    MRI). ``bone_scene``: a scene of ``bone`` already built."""
    from lpguide.cache import array_digest, cached, mesh_digest

    def compute():
        return precompute_safe_regions(bone_scene or MeshScene(bone), MeshScene(skin), targets)

    key = {"bone": mesh_digest(bone), "skin": mesh_digest(skin), "levels": list(targets),
           "targets": array_digest(np.array([np.asarray(t, float) for t in targets.values()]))}
    got = cached("safe-regions", key, lambda d: save_regions(compute(), d / "regions.npz"),
                 lambda d: load_regions(d / "regions.npz"), code=("lpguide.guidance.regions",))
    return got if got is not None else compute()


_ARRAY_FIELDS = ("target", "directions", "safe", "t_skin", "t_bone", "ends", "axis", "cone_axis",
                 "recommended_direction", "recommended_entry", "spare_mm")
_NUMBER_FIELDS = ("clearance_mm", "max_angle_deg", "cone_half_angle_deg", "depth_mm",
                  "cephalad_deg", "left_deg", "skin_angle_deg")


def save_regions(regions: Mapping[str, SafeRegion], path) -> None:
    """Every level's region, exactly (``.npz``: ``<level>/<field>`` arrays), so that scoring and a
    live loop reuse them instead of casting the rays again."""
    arrays = {}
    for level, r in regions.items():
        for f in _ARRAY_FIELDS:
            arrays[f"{level}/{f}"] = np.asarray(getattr(r, f))
        arrays[f"{level}/numbers"] = np.array([getattr(r, f) for f in _NUMBER_FIELDS], float)
    np.savez_compressed(path, levels=np.array(list(regions), dtype=str), **arrays)


def load_regions(path) -> dict[str, SafeRegion]:
    """The regions :func:`save_regions` wrote."""
    with np.load(path) as z:
        out = {}
        for level in z["levels"].tolist():
            kw = {f: z[f"{level}/{f}"] for f in _ARRAY_FIELDS if f"{level}/{f}" in z.files}
            kw.update({f: float(v) for f, v in zip(_NUMBER_FIELDS, z[f"{level}/numbers"])})
            out[level] = SafeRegion(level=level, **kw)
    return out
