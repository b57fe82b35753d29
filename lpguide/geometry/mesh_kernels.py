"""Compiled (numba) passes over a mesh's faces, each in place of numpy's gathers and temporaries.

- :func:`stl_rows`: each face's unit normal and corners, as a binary STL record holds them. numpy's
  version (the corners gathered, two differences, a cross product, a norm) takes 1.5 s for the
  2.2 M faces of the default MRI's bone surface; this pass 0.1 s (tests check the two agree).
- :func:`triangle_digest`: a 128-bit digest of the triangles' float32 corners in face order, the
  same for a mesh and for its copy read back from an STL (whose vertices are not shared between
  faces): what a ray-casting scene is built from (:meth:`lpguide.geometry.raycast.MeshScene.shared`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["stl_rows", "triangle_digest"]


@numba.njit(cache=True, nogil=True)
def _stl_rows(v, f, out):  # pragma: no cover - compiled
    for i in range(f.shape[0]):
        a, b, c = f[i, 0], f[i, 1], f[i, 2]
        ux = float(v[b, 0]) - v[a, 0]
        uy = float(v[b, 1]) - v[a, 1]
        uz = float(v[b, 2]) - v[a, 2]
        wx = float(v[c, 0]) - v[a, 0]
        wy = float(v[c, 1]) - v[a, 1]
        wz = float(v[c, 2]) - v[a, 2]
        nx = uy * wz - uz * wy
        ny = uz * wx - ux * wz
        nz = ux * wy - uy * wx
        n = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
        out[i, 0] = nx / n
        out[i, 1] = ny / n
        out[i, 2] = nz / n
        for k in range(3):
            out[i, 3 + k] = v[a, k]
            out[i, 6 + k] = v[b, k]
            out[i, 9 + k] = v[c, k]


def stl_rows(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 12) float32: each face's unit normal (computed in float64 from the float32 corners, a
    degenerate face's is zero) and its three corners, as a binary STL record holds them."""
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.int64)
    out = np.empty((len(f), 12), np.float32)
    if len(f):
        _stl_rows(v, f, out)
    return out


_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)


@numba.njit(cache=True, nogil=True)
def _digest(bits, f):  # pragma: no cover - compiled
    """Two independent 64-bit multiply-rotate hashes of the corners' bit patterns, face by face."""
    h1 = np.uint64(0x243F6A8885A308D3)
    h2 = np.uint64(0x13198A2E03707344)
    for i in range(f.shape[0]):
        for k in range(3):
            for j in range(3):
                u = np.uint64(bits[f[i, k], j])
                h1 = (h1 ^ u) * _M1
                h1 ^= h1 >> np.uint64(29)
                h2 = (h2 + u * _M2) * _M3
                h2 = (h2 << np.uint64(31)) | (h2 >> np.uint64(33))
    return h1, h2


def triangle_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """A 128-bit hex digest of the triangles (their corners rounded to float32, in face order,
    with the face count): equal for two meshes whose triangles a float32 scene cannot tell apart,
    however their vertices are shared. Not cryptographic: a key for one process's own meshes."""
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.int64)
    h1, h2 = _digest(v.view(np.uint32), f) if len(f) else (0, 0)
    return f"{int(h1):016x}{int(h2):016x}-{len(f)}"
