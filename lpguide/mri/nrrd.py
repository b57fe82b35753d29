"""NRRD volumes (``.nrrd``, and 3D Slicer's segmentations ``.seg.nrrd``): read into the ``mri`` frame.

NRRD (http://teem.sourceforge.net/nrrd/format.html) is a text header and the voxels: one
attached file, the data ``raw`` or ``gzip``-compressed, little- or big-endian. Its ``space``
(``left-posterior-superior`` or ``right-anterior-superior``, or their abbreviations) names the
frame of ``space directions`` (one vector per axis, mm per voxel) and ``space origin`` (the
centre of the first voxel); the ``mri`` frame is LPS, so an RAS file's x and y are negated. The
first axis listed is the fastest in the file, so the voxels reshape to ``[k, j, i]`` (this
project's :class:`~lpguide.mri.volume.Volume` order).

A Slicer segmentation is a label volume whose header names its segments
(``Segment0_Name:=L3``, ``Segment0_LabelValue:=1``, ``Segment0_Layer:=0``); overlapping
segments go to separate layers, the file's first axis (a ``list`` of the layers, no space
direction). :func:`read_segmentation` turns it into one label volume with the names.

Detached data (``data file:``) and the ``ascii``/``hex``/``bzip2`` encodings are refused with
the reason; so is any header that does not place the voxels in a patient frame.
"""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import numpy as np

from lpguide.errors import InputError
from lpguide.io_utils import atomic_write

__all__ = ["read_nrrd", "read_segmentation", "write_nrrd"]

_TYPES = {
    "signed char": "i1", "int8": "i1", "int8_t": "i1", "uchar": "u1", "unsigned char": "u1", "uint8": "u1",
    "uint8_t": "u1", "short": "i2", "short int": "i2", "signed short": "i2", "int16": "i2", "int16_t": "i2",
    "ushort": "u2", "unsigned short": "u2", "uint16": "u2", "uint16_t": "u2", "int": "i4", "signed int": "i4",
    "int32": "i4", "int32_t": "i4", "uint": "u4", "unsigned int": "u4", "uint32": "u4", "uint32_t": "u4",
    "longlong": "i8", "long long": "i8", "int64": "i8", "int64_t": "i8", "ulonglong": "u8", "uint64": "u8",
    "uint64_t": "u8", "float": "f4", "double": "f8",
}
_SPACES = {"left-posterior-superior": "LPS", "lps": "LPS", "right-anterior-superior": "RAS", "ras": "RAS"}
_VEC = re.compile(r"\(([^)]*)\)|none")


def _header(path: Path) -> tuple[dict, dict, int]:
    """(fields, key/value pairs, offset of the data) of an NRRD file."""
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read ({err.strerror})") from None
    if not raw.startswith(b"NRRD000"):
        raise InputError(path, "not an NRRD file (no NRRD000x magic)")
    end = raw.find(b"\n\n")
    if end < 0:
        raise InputError(path, "NRRD header has no end (no blank line before the data)")
    fields, pairs = {}, {}
    for line in raw[:end].decode("latin-1").splitlines()[1:]:
        if not line or line.startswith("#"):
            continue
        if ":=" in line:
            k, v = line.split(":=", 1)
            pairs[k.strip()] = v.strip()
        elif ": " in line:
            k, v = line.split(": ", 1)
            fields[k.strip().lower()] = v.strip()
        else:
            raise InputError(path, f"NRRD header line {line[:40]!r} is neither 'field: value' nor 'key:=value'")
    return fields, pairs, end + 2


def _vectors(text: str, path: Path, what: str) -> list[np.ndarray | None]:
    out = []
    for m in _VEC.finditer(text):
        if m.group(0) == "none":
            out.append(None)
            continue
        try:
            out.append(np.array([float(x) for x in m.group(1).split(",")]))
        except ValueError:
            raise InputError(path, f"NRRD {what} {m.group(0)!r} is not a vector of numbers") from None
    return out


def read_nrrd(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """An attached NRRD file: ``(array, mri_T_voxel, pairs)``; the array is indexed ``[k, j, i]``
    (a 4-D file with a non-spatial first axis: ``[k, j, i, c]``), ``mri_T_voxel`` maps ``(i, j, k)``
    to LPS mm, ``pairs`` are the header's ``key:=value`` lines."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    f, pairs, offset = _header(path)
    for need in ("type", "dimension", "sizes", "encoding"):
        if need not in f:
            raise InputError(path, f"NRRD header has no '{need}' field")
    if "data file" in f or "datafile" in f:
        raise InputError(path, "NRRD with detached data (a separate data file) is not supported: save it as "
                               "one .nrrd file")
    dtype = _TYPES.get(f["type"].lower())
    if dtype is None:
        raise InputError(path, f"NRRD type {f['type']!r} is not supported")
    try:
        sizes = [int(x) for x in f["sizes"].split()]
    except ValueError:
        raise InputError(path, f"NRRD sizes {f['sizes']!r} are not whole numbers") from None
    if len(sizes) != int(f["dimension"]):
        raise InputError(path, f"NRRD sizes {sizes} do not match dimension {f['dimension']}")
    enc = f["encoding"].lower()
    data = path.read_bytes()[offset:]
    if enc in ("gzip", "gz"):
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as err:
            raise InputError(path, f"NRRD gzip data is corrupt ({err.__class__.__name__})") from None
    elif enc != "raw":
        raise InputError(path, f"NRRD encoding {enc!r} is not supported (raw or gzip)")
    endian = "<" if f.get("endian", "little").lower() == "little" else ">"
    dt = np.dtype(endian + dtype) if dtype[1] != "1" else np.dtype(dtype)
    n = int(np.prod(sizes))
    if len(data) < n * dt.itemsize:
        raise InputError(path, f"NRRD data is truncated ({len(data)} of {n * dt.itemsize} bytes)")
    arr = np.frombuffer(data[: n * dt.itemsize], dt).reshape(sizes[::-1])
    space = _SPACES.get(f.get("space", "").lower())
    if space is None:
        raise InputError(path, f"NRRD space {f.get('space')!r} is not a patient frame (left-posterior-superior "
                               "or right-anterior-superior)")
    dirs = _vectors(f.get("space directions", ""), path, "space directions")
    if len(dirs) != len(sizes):
        raise InputError(path, f"NRRD has {len(dirs)} space directions for {len(sizes)} axes")
    spatial = [i for i, d in enumerate(dirs) if d is not None]
    if len(spatial) != 3 or any(len(dirs[i]) != 3 for i in spatial):
        raise InputError(path, "NRRD does not have three spatial axes of three components")
    if spatial != [len(sizes) - 3, len(sizes) - 2, len(sizes) - 1]:
        raise InputError(path, "NRRD's non-spatial axis must come first (as 3D Slicer writes it)")
    origin = _vectors(f.get("space origin", "(0,0,0)"), path, "space origin")
    if len(origin) != 1 or origin[0] is None or len(origin[0]) != 3:
        raise InputError(path, "NRRD space origin is not one vector of three numbers")
    T = np.eye(4)
    for c, i in enumerate(spatial):
        T[:3, c] = dirs[i]
    T[:3, 3] = origin[0]
    if space == "RAS":
        T[:2] *= -1.0
    if abs(np.linalg.det(T[:3, :3])) < 1e-12:
        raise InputError(path, "NRRD space directions are singular (no voxel size)")
    # the file's first axis is its fastest: a 4-D file's non-spatial axis is the array's last
    return np.ascontiguousarray(arr), T, pairs


def read_segmentation(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """A 3D Slicer segmentation (``.seg.nrrd``) as one label volume: ``(labels [k, j, i],
    mri_T_voxel, value -> segment name)``. Segments in layers (overlapping) are merged in order, a
    later one over an earlier where they overlap; values are renumbered 1..n when layers reuse them."""
    path = Path(path)
    arr, T, pairs = read_nrrd(path)
    segs = {}
    for k, v in pairs.items():
        m = re.match(r"Segment(\d+)_(Name|LabelValue|Layer)$", k)
        if m:
            segs.setdefault(int(m.group(1)), {})[m.group(2)] = v
    if not segs:
        raise InputError(path, "not a 3D Slicer segmentation (no Segment0_Name in the header)")
    layers = arr[..., None] if arr.ndim == 3 else arr
    out = np.zeros(layers.shape[:3], np.int32)
    names: dict[int, str] = {}
    for n, (_, seg) in enumerate(sorted(segs.items()), start=1):
        try:
            value = int(seg.get("LabelValue", "1"))
            layer = int(seg.get("Layer", "0"))
        except ValueError:
            raise InputError(path, f"segment {seg.get('Name', '?')!r}: LabelValue/Layer are not whole numbers") from None
        if not 0 <= layer < layers.shape[3]:
            raise InputError(path, f"segment {seg.get('Name', '?')!r} is in layer {layer}; the file has "
                                   f"{layers.shape[3]}")
        out[layers[..., layer] == value] = n
        names[n] = seg.get("Name", f"Segment_{n}")
    return out, T, names


def write_nrrd(path: str | Path, array_kji: np.ndarray, mri_T_voxel: np.ndarray, *, space: str = "LPS",
               pairs: dict | None = None, gzip_level: int | None = 1) -> Path:
    """An attached NRRD of a ``[k, j, i]`` array placed by ``mri_T_voxel`` (LPS), written in ``space``
    (``LPS`` or ``RAS``), gzip-compressed unless ``gzip_level`` is None."""
    a = np.ascontiguousarray(array_kji)
    T = np.asarray(mri_T_voxel, float).copy()
    if space == "RAS":
        T[:2] *= -1.0
    names = {"i1": "int8", "u1": "uint8", "i2": "int16", "u2": "uint16", "i4": "int32", "u4": "uint32",
             "i8": "int64", "u8": "uint64", "f4": "float", "f8": "double"}
    kind = a.dtype.str[1:]
    vec = lambda v: "(" + ",".join(repr(float(x)) for x in v) + ")"  # noqa: E731
    head = ["NRRD0004", f"type: {names[kind]}", "dimension: 3", f"space: {'left-posterior-superior' if space == 'LPS' else 'right-anterior-superior'}",
            f"sizes: {a.shape[2]} {a.shape[1]} {a.shape[0]}",
            "space directions: " + " ".join(vec(T[:3, c]) for c in range(3)), "kinds: domain domain domain",
            "endian: little",
            f"encoding: {'raw' if gzip_level is None else 'gzip'}", f"space origin: {vec(T[:3, 3])}"]
    head += [f"{k}:={v}" for k, v in (pairs or {}).items()]
    data = a.astype(a.dtype.newbyteorder("<")).tobytes()
    if gzip_level is not None:
        data = gzip.compress(data, compresslevel=gzip_level)
    return atomic_write(path, ("\n".join(head) + "\n\n").encode("latin-1") + data)
