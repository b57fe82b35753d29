"""The MRI bone surface as the registration sees it: the whole surface, or the part a probe on the
back can see (:func:`posterior_visible_cloud`), sampled into points with normals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d
import trimesh
from numpy.typing import ArrayLike

from lpguide.errors import UsageError
from lpguide.geometry.transforms import (
    apply,
    from_axis_angle,
)
from lpguide.mri.segment import mesh_to_point_cloud
from lpguide.registration.result import as_points


def _perpendicular_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to unit vector ``d``."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, d)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def posterior_visible_cloud(
    mesh: trimesh.Trimesh,
    spacing_mm: float = 1.0,
    direction: ArrayLike = (0.0, 1.0, 0.0),
    max_incidence_deg: float = 75.0,
    tilts_deg: Sequence[float] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """The part of the bone surface an ultrasound probe on the back can see (``mri`` frame, mm).

    Rays are cast from outside the mesh toward ``-direction`` on a square grid (``spacing_mm``)
    perpendicular to ``direction``; the first hit of each ray is kept if the surface faces the
    probe (angle between the outward normal and ``direction`` at most ``max_incidence_deg``).
    With ``tilts_deg``, the same is repeated for the direction tilted by each angle (degrees)
    about the two axes perpendicular to it (e.g. ``(-20, 20)`` for a probe rocked by +-20 deg), and
    the union is thinned to one point per ``spacing_mm`` voxel.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Bone surface in the ``mri`` frame (mm), outward normals.
    spacing_mm : float
        Ray grid spacing, mm.
    direction : (3,) array_like
        Direction toward the probe (default +y: posterior in DICOM LPS).
    max_incidence_deg : float
        Largest accepted angle between the surface normal and the ray back to the probe, deg.
    tilts_deg : sequence of float
        Extra tilt angles of the viewing direction, deg.

    Returns
    -------
    points : (N, 3) ndarray
        Visible surface points, ``mri`` frame, mm.
    normals : (N, 3) ndarray
        Unit outward surface normals at those points (facing the probe).

    The result is kept in the cache (:func:`lpguide.cache.cached`), keyed by the mesh's vertices
    and faces and the arguments.
    """
    if spacing_mm <= 0:
        raise UsageError(f"posterior_visible_cloud: spacing_mm must be > 0, got {spacing_mm}")
    from lpguide.cache import cached, load_arrays, mesh_digest, save_arrays

    args = (float(spacing_mm), np.asarray(direction, dtype=float).reshape(3), float(max_incidence_deg),
            tuple(float(t) for t in tilts_deg))

    def build(folder):
        pts, nrm = _visible_cloud(mesh, *args)
        save_arrays(folder / "cloud.npz", {"points": pts, "normals": nrm})

    # the same every time for a mesh (seconds on the full-resolution MRI surface): built once
    def load(folder):
        z = load_arrays(folder / "cloud.npz")
        return z["points"], z["normals"]

    got = cached("visible-cloud", {"mesh": mesh_digest(mesh), "args": args}, build, load,
                 code=("lpguide.registration.surface",))
    return got if got is not None else _visible_cloud(mesh, *args)


def _visible_cloud(mesh: trimesh.Trimesh, spacing_mm: float, direction: np.ndarray,
                   max_incidence_deg: float, tilts_deg: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    d0 = np.asarray(direction, dtype=float).reshape(3)
    d0 = d0 / np.linalg.norm(d0)
    verts = np.ascontiguousarray(mesh.vertices, np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)))
    centre = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    radius = 0.5 * float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0])) + 10.0
    a0, b0 = _perpendicular_basis(d0)
    dirs = [d0]
    for tilt in tilts_deg:
        if tilt == 0:
            continue
        for axis in (a0, b0):
            dirs.append(apply(from_axis_angle(axis, float(tilt)), d0[None, :])[0])
    cos_max = np.cos(np.radians(max_incidence_deg))
    pts_all, nrm_all = [], []
    g = np.arange(-radius, radius + 1e-9, spacing_mm)
    U, V = np.meshgrid(g, g, indexing="ij")
    for d in dirs:
        a, b = _perpendicular_basis(d)
        origins = centre + radius * d + U.reshape(-1, 1) * a + V.reshape(-1, 1) * b
        rays = np.hstack([origins, np.broadcast_to(-d, origins.shape)]).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
        t = ans["t_hit"].numpy().astype(float)
        n = ans["primitive_normals"].numpy().astype(float)
        hit = np.isfinite(t)
        n = n[hit]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        facing = n @ d >= cos_max
        p = origins[hit] - t[hit, None] * d
        pts_all.append(p[facing])
        nrm_all.append(n[facing])
    pts = np.concatenate(pts_all)
    nrm = np.concatenate(nrm_all)
    if len(dirs) > 1 and len(pts):
        keys = np.floor((pts - pts.min(axis=0)) / spacing_mm).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        first.sort()
        pts, nrm = pts[first], nrm[first]
    return pts, nrm


def mri_bone_cloud(
    mesh: trimesh.Trimesh, spacing_mm: float = 1.0, method: str = "uniform", seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals sampled on the whole bone surface (``mri`` frame, mm).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Bone surface, ``mri`` frame, mm.
    spacing_mm : float
        Mean point spacing, mm (``area / spacing_mm**2`` points).
    method : {"uniform", "poisson"}
        Sampling of :func:`lpguide.mri.segment.mesh_to_point_cloud` (Poisson-disk is evener but
        several times slower).
    seed : int
        Seed of Open3D's sampler (deterministic output).

    Returns
    -------
    points, normals : (N, 3) ndarrays, mm and unit vectors.
    """
    pcd = mesh_to_point_cloud(mesh, spacing_mm, method=method, seed=seed)
    return np.asarray(pcd.points, float).copy(), np.asarray(pcd.normals, float).copy()


def surface_cloud(
    mri: trimesh.Trimesh | tuple[np.ndarray, np.ndarray] | np.ndarray, kind: str, spacing_mm: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """MRI points/normals from a mesh (sampled as ``kind``) or pass a given cloud through."""
    if isinstance(mri, trimesh.Trimesh):
        if kind == "visible":
            return posterior_visible_cloud(mri, spacing_mm)
        return mri_bone_cloud(mri, spacing_mm)
    if isinstance(mri, tuple):
        pts = as_points(mri[0], "MRI cloud")
        nrm = None if mri[1] is None else np.asarray(mri[1], float).reshape(pts.shape)
        return pts, nrm
    return as_points(mri, "MRI cloud"), None
