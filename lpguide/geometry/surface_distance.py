"""Distances between two triangle surfaces (same frame, mm): ASSD, 95th percentile, Hausdorff."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import trimesh

__all__ = ["surface_distances", "point_to_mesh_distance"]


def point_to_mesh_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Exact distance (mm) from each point (N, 3) to the nearest triangle of ``mesh``."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    q = o3d.core.Tensor(np.ascontiguousarray(points, np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def surface_distances(
    mesh_a: trimesh.Trimesh,
    mesh_b: trimesh.Trimesh,
    n_samples: int = 200_000,
    seed: int = 0,
) -> dict:
    """Symmetric surface distances between two meshes (same frame; lengths in mm).

    ``n_samples`` points are drawn area-uniformly on each surface (seeded); each point's exact
    distance to the nearest triangle of the other surface is computed (Open3D RaycastingScene).
    Both directions are pooled for the mean (ASSD) and the 95th percentile; the Hausdorff distance
    is the largest sampled distance (a lower bound of the true one, tight for dense sampling).

    Returns
    -------
    dict with ``assd_mm``, ``p95_mm``, ``hausdorff_mm``, ``a_to_b_mean_mm``, ``b_to_a_mean_mm``,
    ``a_to_b_p95_mm``, ``b_to_a_p95_mm`` and ``n_samples``. Kept in the cache
    (:func:`lpguide.cache.cached`), keyed by both meshes' vertices and faces, ``n_samples`` and
    ``seed``.
    """
    from lpguide.cache import cached, mesh_digest

    def build(folder):
        (folder / "distances.json").write_text(json.dumps(_distances(mesh_a, mesh_b, n_samples, seed)))

    # seconds on a full-resolution MRI surface, and the same every time for two meshes
    got = cached("surface-distances", {"a": mesh_digest(mesh_a), "b": mesh_digest(mesh_b),
                                       "n_samples": int(n_samples), "seed": int(seed)},
                 build, lambda folder: json.loads((folder / "distances.json").read_text()),
                 code=("lpguide.geometry.surface_distance",))
    return got if got is not None else _distances(mesh_a, mesh_b, n_samples, seed)


def _distances(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, n_samples: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    pa, _ = trimesh.sample.sample_surface(mesh_a, int(n_samples), seed=rng)
    pb, _ = trimesh.sample.sample_surface(mesh_b, int(n_samples), seed=rng)
    d_ab = point_to_mesh_distance(pa, mesh_b)
    d_ba = point_to_mesh_distance(pb, mesh_a)
    both = np.concatenate([d_ab, d_ba])
    return {
        "assd_mm": float(both.mean()),
        "p95_mm": float(np.percentile(both, 95)),
        "hausdorff_mm": float(both.max()),
        "a_to_b_mean_mm": float(d_ab.mean()),
        "b_to_a_mean_mm": float(d_ba.mean()),
        "a_to_b_p95_mm": float(np.percentile(d_ab, 95)),
        "b_to_a_p95_mm": float(np.percentile(d_ba, 95)),
        "n_samples": int(n_samples),
    }
