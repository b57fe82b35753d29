"""Ray casting against labelled triangle meshes (Open3D RaycastingScene / Embree).

One small wrapper so the rest of the code speaks numpy and labels, not Open3D tensors.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
import open3d as o3d
import trimesh


class MeshScene:
    """A ray-casting scene of one or more labelled, watertight meshes (same frame, mm).

    Parameters
    ----------
    meshes : label -> mesh. Labels are returned by :meth:`first_hit` as indices into
        :attr:`labels`.
    """

    def __init__(self, meshes: dict[str, trimesh.Trimesh] | trimesh.Trimesh):
        if isinstance(meshes, trimesh.Trimesh):
            meshes = {"mesh": meshes}
        self.labels: list[str] = list(meshes)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._geom_to_label = {}
        for i, (_, m) in enumerate(meshes.items()):
            gid = self._scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(m.vertices, np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(m.faces, np.uint32)),
            )
            self._geom_to_label[int(gid)] = i

    #: scenes :meth:`shared` keeps (least recently used dropped first): a run needs two, the MRI
    #: bone (guidance, scoring, report) and the true bone (scoring); about 250 MB each at full resolution
    SHARED_MAX = 2
    _shared: OrderedDict[tuple, MeshScene] = OrderedDict()
    _shared_lock = threading.Lock()

    @classmethod
    def shared(cls, meshes: dict[str, trimesh.Trimesh] | trimesh.Trimesh) -> MeshScene:
        """A built scene of these meshes, the same object for every caller in this process that
        asks for the same triangles (:func:`lpguide.geometry.mesh_kernels.triangle_digest`: the
        corners as float32, the precision a scene holds, so a mesh and its copy read back from
        an STL share one). Building the acceleration structure of the full-resolution MRI bone
        takes 1.7-2.2 s, and a run's guidance, scoring and report cast against the same bone. A
        scene is read-only after it is built, so sharing it is safe, also between threads."""
        from lpguide.geometry.mesh_kernels import triangle_digest

        if isinstance(meshes, trimesh.Trimesh):
            meshes = {"mesh": meshes}
        key = tuple((label, triangle_digest(m.vertices, m.faces)) for label, m in meshes.items())
        with cls._shared_lock:
            scene = cls._shared.get(key)
            if scene is not None:
                cls._shared.move_to_end(key)
                return scene
        scene = cls(meshes).build()  # outside the lock: another thread may build the same once more
        with cls._shared_lock:
            cls._shared[key] = scene
            cls._shared.move_to_end(key)
            while len(cls._shared) > cls.SHARED_MAX:
                cls._shared.popitem(last=False)
        return scene

    def build(self) -> MeshScene:
        """Build the acceleration structure now (Embree builds it at the first query: 1-2 s for
        the 2.2 M triangles of the full-resolution MRI bone), e.g. before a live loop's first
        frame. Returns the scene."""
        self.first_hit(np.zeros((1, 3)), np.array([0.0, 0.0, 1.0]))
        return self

    @staticmethod
    def _rays(origins: np.ndarray, directions: np.ndarray) -> o3d.core.Tensor:
        o, d = np.broadcast_arrays(np.asarray(origins, float), np.asarray(directions, float))
        return o3d.core.Tensor(np.ascontiguousarray(np.hstack([o.reshape(-1, 3), d.reshape(-1, 3)]), np.float32))

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance along each ray to the first surface (inf if none) and the hit label index (-1).

        ``directions`` should be unit vectors for the distance to be in mm.
        """
        ans = self._scene.cast_rays(self._rays(origins, directions))
        t = ans["t_hit"].numpy().astype(float)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        lut = np.full(max(self._geom_to_label, default=0) + 2, -1)
        for g, i in self._geom_to_label.items():
            lut[g] = i
        label = np.where(np.isfinite(t), lut[np.clip(gid, 0, len(lut) - 1)], -1)
        return t, label

    def all_hits(self, origins: np.ndarray, directions: np.ndarray) -> list[np.ndarray]:
        """For each ray, the sorted distances of all its surface crossings."""
        rays = self._rays(origins, directions)
        ans = self._scene.list_intersections(rays)
        splits = ans["ray_splits"].numpy()
        t = ans["t_hit"].numpy().astype(float)
        return [np.sort(t[splits[i] : splits[i + 1]]) for i in range(len(splits) - 1)]

    def signed_distance(self, points: np.ndarray, nsamples: int = 3) -> np.ndarray:
        """Signed distance (mm) to the nearest surface, negative inside a mesh."""
        p = o3d.core.Tensor(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), np.float32))
        return self._scene.compute_signed_distance(p, nsamples=nsamples).numpy().astype(float)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (mm) to the nearest surface."""
        p = o3d.core.Tensor(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), np.float32))
        return self._scene.compute_distance(p).numpy().astype(float)

    def inside(self, points: np.ndarray, nsamples: int = 3) -> np.ndarray:
        """True where a point lies inside any of the (watertight) meshes."""
        p = o3d.core.Tensor(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), np.float32))
        return self._scene.compute_occupancy(p, nsamples=nsamples).numpy() > 0.5


def fibonacci_directions(n: int, axis: np.ndarray, max_angle_deg: float) -> np.ndarray:
    """About ``n`` unit vectors spread evenly over the spherical cap around ``axis``.

    Returns (n, 3) unit vectors within ``max_angle_deg`` of ``axis``.
    """
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    cos_max = np.cos(np.radians(max_angle_deg))
    i = np.arange(n) + 0.5
    cos_t = 1.0 - (1.0 - cos_max) * i / n
    phi = np.pi * (1 + 5**0.5) * i
    sin_t = np.sqrt(1 - cos_t**2)
    local = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)
    # rotation taking +z onto axis
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis)
    s, c = np.linalg.norm(v), float(z @ axis)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)
    return local @ R.T
