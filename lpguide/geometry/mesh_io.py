"""Reading meshes the project wrote, quickly: triangles as stored, vertices not merged.

:func:`trimesh.load` wraps a file in a scene and copies it (about 2 s for the 1.5 M-face bone
surface of the default MRI); trimesh's own STL parser alone reads it in 0.2 s. Ray casting, point
sampling and drawing need the triangles only, not merged vertices.
"""

from __future__ import annotations

from pathlib import Path

import trimesh

from lpguide.errors import InputError

__all__ = ["closed_part", "load_mesh", "write_stl"]


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """A mesh file as an unprocessed :class:`trimesh.Trimesh` (STL by trimesh's STL parser, other
    formats by :func:`trimesh.load`); a one-line :class:`InputError` when it cannot be read."""
    from trimesh.exchange.stl import load_stl

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such mesh file")
    try:
        if path.suffix.lower() == ".stl":
            with path.open("rb") as f:
                d = load_stl(f)
            return trimesh.Trimesh(vertices=d["vertices"], faces=d["faces"], process=False)
        return trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # a corrupt file: name it
        raise InputError(path, f"cannot read the mesh ({type(err).__name__}: {err})") from None


def closed_part(mesh: trimesh.Trimesh, where: str | Path) -> trimesh.Trimesh:
    """A copy of a bone part with its vertices merged, outward oriented and closed (small holes
    filled); a one-line :class:`InputError` naming ``where`` when it cannot be closed (ray casting
    inside/outside and the landmarks need a closed surface)."""
    import numpy as np

    m = trimesh.Trimesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces), process=True)
    m.merge_vertices()
    if not m.is_watertight:
        trimesh.repair.fill_holes(m)
    if not m.is_watertight:
        raise InputError(where, "the mesh is not closed (holes or non-manifold edges): a bone part must be "
                                "a closed surface")
    trimesh.repair.fix_normals(m)
    if m.volume < 0:
        m.invert()
    return m


def write_stl(mesh: trimesh.Trimesh, path: str | Path, space: str = "LPS", *,
              fsync: bool = True) -> Path:
    """A binary STL, written whole or not at all, whose 80-byte header says ``SPACE=LPS`` (how 3D
    Slicer marks a model's frame; the ``mri`` frame is LPS). ``fsync=False`` inside a folder that
    is itself written whole (:func:`lpguide.io_utils.atomic_output_dir`)."""
    import numpy as np

    from lpguide.geometry.mesh_kernels import stl_rows
    from lpguide.io_utils import atomic_write

    rows = stl_rows(mesh.vertices, mesh.faces)
    rec = np.zeros(len(rows), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"], rec["v"] = rows[:, :3], rows[:, 3:].reshape(-1, 3, 3)
    header = f"lpguide SPACE={space}".encode().ljust(80, b" ")

    def write(p: Path) -> None:
        with open(p, "wb") as f:
            f.write(header)
            f.write(np.uint32(len(rows)).tobytes())
            rec.tofile(f)

    return atomic_write(path, write, fsync=fsync)
