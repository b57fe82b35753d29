"""Legacy VTK polygon files (``.vtk``, ``DATASET POLYDATA``), the format 3D Slicer saves models in.

Both layouts of the cells: VTK 4.x (``POLYGONS n size`` followed by ``k i0 ... ik-1`` per cell)
and VTK 5.1, which VTK 9 and recent Slicer write (``POLYGONS n_offsets n_connectivity`` followed
by ``OFFSETS`` and ``CONNECTIVITY`` arrays); ASCII or BINARY (big-endian, as the format defines).
Polygons are fanned into triangles and triangle strips unrolled; vertices and lines are skipped;
point and cell data are not read. Slicer marks the file's frame with ``SPACE=LPS`` or
``SPACE=RAS`` in the header's title line (read by the caller, like the other mesh formats).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lpguide.errors import InputError

__all__ = ["read_vtk_polydata"]

_TYPES = {"float": ">f4", "double": ">f8", "int": ">i4", "unsigned_int": ">u4", "long": ">i8",
          "unsigned_long": ">u8", "vtktypeint64": ">i8", "vtktypeint32": ">i4", "short": ">i2",
          "unsigned_short": ">u2", "char": ">i1", "unsigned_char": ">u1"}


class _Cursor:
    def __init__(self, data: bytes, binary: bool, path: Path):
        self.data, self.pos, self.binary, self.path = data, 0, binary, path
        self._tokens: list[str] = []

    def line(self) -> str | None:
        """The next non-empty line (ASCII keywords), or None at the end."""
        while self.pos < len(self.data):
            end = self.data.find(b"\n", self.pos)
            end = len(self.data) if end < 0 else end
            text = self.data[self.pos : end].decode("latin-1").strip()
            self.pos = end + 1
            if text:
                return text
        return None

    def values(self, n: int, kind: str) -> np.ndarray:
        """``n`` numbers of ``kind`` (a VTK type name) at the cursor."""
        if kind not in _TYPES:
            raise InputError(self.path, f"VTK data type {kind!r} is not supported")
        if self.binary:
            dt = np.dtype(_TYPES[kind])
            nbytes = n * dt.itemsize
            if self.pos + nbytes > len(self.data):
                raise InputError(self.path, "the VTK file is truncated")
            out = np.frombuffer(self.data[self.pos : self.pos + nbytes], dt).astype(np.float64 if dt.kind == "f" else np.int64)
            self.pos += nbytes
            return out
        vals: list[str] = []
        while len(vals) < n:
            text = self.line()
            if text is None:
                raise InputError(self.path, "the VTK file is truncated")
            vals.extend(text.split())
        if len(vals) != n:
            raise InputError(self.path, "VTK data does not end at a line's end where its count says")
        try:
            return np.asarray(vals, np.float64 if kind in ("float", "double") else np.int64)
        except ValueError:
            raise InputError(self.path, f"VTK {kind} data holds a value that is not a number") from None


def _cells_4x(cur: _Cursor, n: int, size: int) -> list[np.ndarray]:
    flat = cur.values(size, "int")
    cells, i = [], 0
    for _ in range(n):
        if i >= len(flat):
            raise InputError(cur.path, "VTK cell list is shorter than its count")
        k = int(flat[i])
        cells.append(flat[i + 1 : i + 1 + k])
        i += 1 + k
    return cells


def _cells_51(cur: _Cursor, n_offsets: int, n_conn: int) -> list[np.ndarray]:
    head = cur.line() or ""
    if not head.upper().startswith("OFFSETS"):
        raise InputError(cur.path, f"VTK 5 cells: expected OFFSETS, got {head[:30]!r}")
    offsets = cur.values(n_offsets, head.split()[1] if len(head.split()) > 1 else "vtktypeint64")
    head = cur.line() or ""
    if not head.upper().startswith("CONNECTIVITY"):
        raise InputError(cur.path, f"VTK 5 cells: expected CONNECTIVITY, got {head[:30]!r}")
    conn = cur.values(n_conn, head.split()[1] if len(head.split()) > 1 else "vtktypeint64")
    return [conn[offsets[i] : offsets[i + 1]] for i in range(n_offsets - 1)]


def read_vtk_polydata(path: str | Path) -> tuple[np.ndarray, np.ndarray, str]:
    """``(vertices (N, 3), triangles (M, 3), title)`` of a legacy VTK polydata file; a one-line
    :class:`InputError` naming it when it is not one this reads."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read ({err.strerror})") from None
    cur = _Cursor(data, False, path)
    version = cur.line() or ""
    if not version.lower().startswith("# vtk datafile version"):
        raise InputError(path, "not a legacy VTK file (no '# vtk DataFile Version' line)")
    v51 = version.split()[-1].startswith("5")
    title = cur.line() or ""
    fmt = (cur.line() or "").upper()
    if fmt not in ("ASCII", "BINARY"):
        raise InputError(path, f"VTK format {fmt!r} (expected ASCII or BINARY)")
    cur.binary = fmt == "BINARY"
    kind = (cur.line() or "").upper()
    if kind != "DATASET POLYDATA":
        raise InputError(path, f"{kind.title() or 'no dataset'} is not a surface (expected DATASET POLYDATA)")
    points, tris = None, []
    while (text := cur.line()) is not None:
        word = text.split()
        key = word[0].upper()
        if key == "POINTS":
            points = cur.values(3 * int(word[1]), word[2].lower()).reshape(-1, 3)
        elif key in ("POLYGONS", "TRIANGLE_STRIPS", "VERTICES", "LINES"):
            a, b = int(word[1]), int(word[2])
            cells = _cells_51(cur, a, b) if v51 else _cells_4x(cur, a, b)
            if key == "POLYGONS":
                tris += [np.stack([np.full(len(c) - 2, c[0]), c[1:-1], c[2:]], 1) for c in cells if len(c) >= 3]
            elif key == "TRIANGLE_STRIPS":
                for c in cells:
                    for i in range(len(c) - 2):  # every other triangle of a strip turns the other way
                        tris.append(np.array([[c[i], c[i + 1], c[i + 2]] if i % 2 == 0 else [c[i + 1], c[i], c[i + 2]]]))
        elif key in ("POINT_DATA", "CELL_DATA"):
            break
        elif key in ("METADATA", "FIELD", "INFORMATION", "NAME", "DATA"):
            continue  # metadata blocks before the cells (VTK 9): lines of names, skipped
        else:
            raise InputError(path, f"VTK section {key!r} is not one this reads")
    if points is None or not tris:
        raise InputError(path, "the VTK file holds no triangles")
    faces = np.concatenate(tris).astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(points):
        raise InputError(path, f"VTK cells refer to point {int(faces.max())} of {len(points)}")
    return points, faces, title
