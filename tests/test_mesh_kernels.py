"""The compiled mesh passes (lpguide/geometry/mesh_kernels.py), the STL writer built on them, and the
ray-casting scenes shared by triangles (MeshScene.shared)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lpguide.geometry.mesh_io import load_mesh, write_stl
from lpguide.geometry.mesh_kernels import stl_rows, triangle_digest
from lpguide.geometry.raycast import MeshScene


@pytest.fixture
def bumpy() -> trimesh.Trimesh:
    """A closed mesh with float64 vertices that float32 rounds, and one degenerate face."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=7.3)
    v = m.vertices * (1.0 + 0.05 * np.sin(3.0 * m.vertices[:, :1])) + [101.3, -42.7, 13.1]
    faces = np.vstack([m.faces, [[0, 0, 1]]])  # a zero-area face: its normal is zero
    return trimesh.Trimesh(v, faces, process=False)


def _numpy_rows(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The reference: corners gathered, the cross product and its norm in float64."""
    tri = np.asarray(v, np.float32)[f].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.hstack([n, tri.reshape(-1, 9)]).astype(np.float32)


def test_stl_rows_match_numpy(bumpy):
    got = stl_rows(bumpy.vertices, bumpy.faces)
    ref = _numpy_rows(bumpy.vertices, bumpy.faces)
    assert got.shape == (len(bumpy.faces), 12) and got.dtype == np.float32
    assert np.array_equal(got[:, 3:], ref[:, 3:])  # the corners exactly, as float32
    assert np.abs(got[:, :3] - ref[:, :3]).max() < 1e-6
    assert np.array_equal(got[-1, :3], np.zeros(3))  # the degenerate face
    assert stl_rows(np.zeros((0, 3)), np.zeros((0, 3), int)).shape == (0, 12)


def test_write_stl_round_trip_and_header(bumpy, tmp_path):
    for fsync in (True, False):
        path = write_stl(bumpy, tmp_path / f"m{fsync}.stl", fsync=fsync)
        data = path.read_bytes()
        assert data[:80].rstrip() == b"lpguide SPACE=LPS"
        assert int(np.frombuffer(data[80:84], "<u4")[0]) == len(bumpy.faces)
        assert len(data) == 84 + 50 * len(bumpy.faces)
        back = load_mesh(path)
        tri = np.asarray(bumpy.vertices, np.float32)[bumpy.faces]
        assert np.array_equal(np.asarray(back.vertices)[np.asarray(back.faces)], tri)
        # trimesh reads the same normals back (unit, outward, as it computes them itself)
        normals = trimesh.load(path, process=False).face_normals
        assert np.abs(normals[:-1] - bumpy.face_normals[:-1]).max() < 1e-5
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_triangle_digest_sees_triangles_not_layout(bumpy, tmp_path):
    d = triangle_digest(bumpy.vertices, bumpy.faces)
    # the same triangles with unshared vertices (an STL read back): the same digest
    back = load_mesh(write_stl(bumpy, tmp_path / "m.stl"))
    assert len(back.vertices) == 3 * len(bumpy.faces)
    assert triangle_digest(back.vertices, back.faces) == d
    # float64 detail below float32's precision is not seen (a scene holds float32 too)
    assert triangle_digest(np.asarray(bumpy.vertices, np.float32).astype(float), bumpy.faces) == d
    # one corner moved by one float32 step, the faces reordered, a face dropped: different
    v = np.array(bumpy.vertices, np.float32)
    v[17, 2] = np.nextafter(v[17, 2], np.float32(np.inf))
    assert triangle_digest(v, bumpy.faces) != d
    assert triangle_digest(bumpy.vertices, bumpy.faces[::-1]) != d
    assert triangle_digest(bumpy.vertices, bumpy.faces[:-1]) != d
    assert triangle_digest(bumpy.vertices, bumpy.faces[:, [1, 2, 0]]) != d  # a face's corners turned


def test_shared_scene_is_one_per_triangles(bumpy, tmp_path, monkeypatch):
    monkeypatch.setattr(MeshScene, "_shared", type(MeshScene._shared)())
    a = MeshScene.shared(bumpy)
    assert MeshScene.shared(load_mesh(write_stl(bumpy, tmp_path / "m.stl"))) is a
    # it casts like a scene of its own
    o, d = np.array([[101.3, -42.7, 40.0]]), np.array([0.0, 0.0, -1.0])
    assert np.allclose(a.first_hit(o, d)[0], MeshScene(bumpy).first_hit(o, d)[0])
    # other triangles or other labels: other scenes; the least recently used is dropped
    moved = bumpy.copy()
    moved.vertices = moved.vertices + [0.5, 0.0, 0.0]
    b = MeshScene.shared(moved)
    assert b is not a and MeshScene.shared({"bone": bumpy}) is not a
    assert len(MeshScene._shared) == MeshScene.SHARED_MAX == 2
    assert MeshScene.shared(moved) is b  # still kept
    assert MeshScene.shared(bumpy) is not a  # dropped, built again
