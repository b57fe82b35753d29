"""Read and write PLUS toolkit sequence files (tracked ultrasound), in pure numpy.

Two containers are supported, both as PLUS and 3D Slicer (Sequences extension) write them:

MetaImage (``.igs.mha``, ``.seq.mha``, ``.mha``/``.mhd``)
    A text header of ``Key = Value`` lines that ends with ``ElementDataFile = LOCAL`` (or the
    name of a detached data file), then the pixels of all frames, raw or zlib-compressed
    (``CompressedData = True``, ``CompressedDataSize`` bytes). ``DimSize = W H N``.
NRRD (``.seq.nrrd``, ``.igs.nrrd``)
    ``NRRD000x`` then ``field: value`` lines (``type``, ``dimension``, ``sizes``, ``kinds``,
    ``encoding: raw|gzip``, ``space``...) and ``key:=value`` lines for the sequence fields, a
    blank line, then the pixels.

In both, the per-frame fields are ``Seq_FrameNNNN_<Name>Transform`` (16 numbers, a row-major
4x4), ``Seq_FrameNNNN_<Name>TransformStatus`` (``OK`` or ``INVALID``), ``Seq_FrameNNNN_Timestamp``
(seconds) and ``Seq_FrameNNNN_ImageStatus``; the global ``UltrasoundImageOrientation`` (``MF``,
``UF``, ...; NRRD: ``ultrasound image orientation``) says which way the stored pixel axes run.

Frames and names
----------------
PLUS names a transform ``<From>To<To>``: ``ProbeToTracker`` maps Probe coordinates into Tracker
coordinates, i.e. it is ``tracker_T_probe`` in this project's ``a_T_b`` notation. Lengths are mm
(PLUS's convention), times are seconds on the recording's own clock.
"""

from __future__ import annotations

import bz2
import gzip
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from lpguide.errors import InputError
from lpguide.io_utils import atomic_write

__all__ = [
    "PlusSequence",
    "read_plus_sequence",
    "write_plus_sequence",
    "read_metaimage_header",
    "reorient_to_mf",
]

_FRAME_RE = re.compile(r"^Seq_Frame(\d+)_(.+)$", re.IGNORECASE)
_ORIENT_RE = re.compile(r"^(?:[MU][FN]|[FN][MU])[AD]?$")

_MET_TYPES: dict[str, str] = {
    "MET_UCHAR": "u1",
    "MET_CHAR": "i1",
    "MET_USHORT": "u2",
    "MET_SHORT": "i2",
    "MET_UINT": "u4",
    "MET_INT": "i4",
    "MET_ULONG_LONG": "u8",
    "MET_LONG_LONG": "i8",
    "MET_FLOAT": "f4",
    "MET_DOUBLE": "f8",
}

_NRRD_TYPES: dict[str, str] = {}
for _code, _names in {
    "i1": ("signed char", "int8", "int8_t"),
    "u1": ("uchar", "unsigned char", "uint8", "uint8_t"),
    "i2": ("short", "short int", "signed short", "signed short int", "int16", "int16_t"),
    "u2": ("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"),
    "i4": ("int", "signed int", "int32", "int32_t"),
    "u4": ("uint", "unsigned int", "uint32", "uint32_t"),
    "i8": ("longlong", "long long", "long long int", "signed long long",
           "signed long long int", "int64", "int64_t"),
    "u8": ("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"),
    "f4": ("float",),
    "f8": ("double",),
}.items():
    for _n in _names:
        _NRRD_TYPES[_n] = _code

_VECTOR_KINDS = {"vector", "covariant-vector", "normal", "rgb-color", "rgba-color", "3-color",
                 "4-color", "hsv-color", "xyz-color", "2-vector", "3-vector", "4-vector"}


@dataclass
class PlusSequence:
    """A tracked ultrasound sequence as read from a PLUS file.

    Attributes
    ----------
    images : (N, H, W) or (N, H, W, C) ndarray
        The frames' pixels as stored in the file (uint8 for B-mode), row ``v`` down, column ``u``
        right; the direction of those axes relative to the transducer is ``orientation``
        (see :func:`reorient_to_mf`).
    timestamps_s : (N,) float64
        ``Seq_FrameNNNN_Timestamp``, seconds on the recording's clock.
    transforms : dict[str, (N, 4, 4) float64]
        PLUS name without the ``Transform`` suffix (``"ProbeToTracker"``) -> per-frame matrix,
        mm; ``"ProbeToTracker"`` is ``tracker_T_probe``. All-NaN where the status is not ``OK``
        or the frame lacks the field.
    statuses : dict[str, (N,) bool]
        Same keys as ``transforms``; True where ``<Name>TransformStatus`` is ``OK``.
    image_status : (N,) bool
        True where ``Seq_FrameNNNN_ImageStatus`` is ``OK`` (or absent).
    orientation : str
        ``UltrasoundImageOrientation`` (``"MF"`` if the file does not say).
    header : dict[str, str]
        Every global (non-frame) header field, in file order, values as text.
    path : Path or None
        The file read.
    spacing : tuple of float
        ``ElementSpacing`` / ``space directions`` of the pixel axes (PLUS writes a placeholder
        ``1 1 1``; the real mm/px is in the calibration, see :mod:`lpguide.plus.device_set`).
    frame_fields : dict[str, list of (str or None)]
        Other per-frame fields (e.g. ``FrameNumber``, ``UnfilteredTimestamp``), N values each.
    """

    images: np.ndarray
    timestamps_s: np.ndarray
    transforms: dict[str, np.ndarray]
    statuses: dict[str, np.ndarray]
    image_status: np.ndarray
    orientation: str
    header: dict[str, str]
    path: Path | None = None
    spacing: tuple[float, ...] = (1.0, 1.0, 1.0)
    frame_fields: dict[str, list[str | None]] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def size_px(self) -> tuple[int, int]:
        """``(W, H)`` of one frame, px."""
        return int(self.images.shape[2]), int(self.images.shape[1])

    def world_T(self, name: str) -> np.ndarray:
        """``tracker_T_name`` stack (N, 4, 4) for ``name`` (e.g. ``"Probe"`` -> ProbeToTracker)."""
        key = f"{name}ToTracker"
        if key not in self.transforms:
            known = ", ".join(sorted(self.transforms)) or "none"
            raise KeyError(f"no {key} transform in {self.path} (have: {known})")
        return self.transforms[key]


# --------------------------------------------------------------------------------------------------
# Header parsing


def _split_header_lines(data: bytes, path: Path, *, nrrd: bool) -> tuple[list[tuple[str, str, str]], int]:
    """Split a header into ``(key, sep, value)`` triples and return where the binary data starts.

    MetaImage: stop after the ``ElementDataFile`` line. NRRD: stop at the first empty line, or at
    the end of the file when a ``data file`` field says the pixels are elsewhere (``.nhdr``).
    """
    out: list[tuple[str, str, str]] = []
    pos = 0
    n = len(data)
    lineno = 0
    detached = False  # NRRD: a "data file" field means the header may end at EOF (.nhdr)
    while True:
        if pos >= n and nrrd and detached:
            return out, n
        if pos >= n:
            want = "a blank line before the pixel data" if nrrd else "ElementDataFile"
            raise InputError(path, f"header ends without {want} (truncated or not a sequence file)")
        nl = data.find(b"\n", pos, pos + 1_000_000)
        if nl < 0 and nrrd and detached:
            nl = n
        if nl < 0:
            raise InputError(path, f"header line {lineno + 1} does not end (truncated file?)")
        raw = data[pos:nl]
        pos = nl + 1
        lineno += 1
        line = raw.decode("latin-1").rstrip("\r")
        if nrrd:
            if lineno == 1:
                if not line.startswith("NRRD"):
                    raise InputError(path, "not a NRRD file (first line is not NRRD000x)")
                continue
            if line.strip() == "":
                return out, pos
            if line.startswith("#"):
                continue
            if ":=" in line:
                k, v = line.split(":=", 1)
                sep = ":="
            elif ": " in line:
                k, v = line.split(": ", 1)
                sep = ":"
            else:
                raise InputError(path, f"malformed header line {lineno}: {line[:60]!r}")
            out.append((k.strip(), sep, v.strip()))
            if k.strip().lower() in ("data file", "datafile") and sep == ":":
                detached = True
        else:
            if line.strip() == "":
                continue
            if "=" not in line:
                raise InputError(path, f"malformed header line {lineno}: {line[:60]!r} (no '=')")
            k, v = line.split("=", 1)
            k, v = k.strip(), v.strip()
            if not k:
                raise InputError(path, f"malformed header line {lineno}: {line[:60]!r} (no key)")
            out.append((k, "=", v))
            if k == "ElementDataFile":
                return out, pos


def read_metaimage_header(path: str | Path) -> dict[str, str]:
    """The global header fields of a MetaImage file (``.mha``/``.mhd``), values as text.

    Frame fields (``Seq_Frame...``) are left out. Useful for a volume's ``Offset``,
    ``ElementSpacing``, ``DimSize`` and ``TransformMatrix`` without reading its pixels.

    Raises
    ------
    InputError
        The file is missing or its header is malformed.
    """
    path = Path(path)
    data = _read_header_bytes(path)
    lines, _ = _split_header_lines(data, path, nrrd=False)
    return {k: v for k, _, v in lines if not _FRAME_RE.match(k)}


def _read_header_bytes(path: Path, chunk: int = 1 << 20) -> bytes:
    """The file's first bytes, up to and including its ``ElementDataFile`` line (or all of it)."""
    if not path.is_file():
        raise InputError(path, "file not found" if not path.exists() else "not a file")
    buf = bytearray()
    try:
        with path.open("rb") as f:
            while block := f.read(chunk):
                buf += block
                i = buf.find(b"ElementDataFile", max(0, len(buf) - len(block) - 16))
                if i >= 0 and buf.find(b"\n", i) >= 0:
                    break
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e
    return bytes(buf)


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise InputError(path, "file not found" if not path.exists() else "not a file")
    try:
        with path.open("rb") as f:
            return f.read()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from e


def _ints(path: Path, key: str, value: str, count: int | None = None) -> list[int]:
    try:
        vals = [int(x) for x in value.split()]
    except ValueError:
        raise InputError(path, f"{key} = {value!r} is not a list of integers") from None
    if count is not None and len(vals) != count:
        raise InputError(path, f"{key} = {value!r} should have {count} values")
    if any(v < 0 for v in vals):
        raise InputError(path, f"{key} = {value!r} has a negative size")
    return vals


def _floats(path: Path, key: str, value: str, count: int | None = None) -> np.ndarray:
    try:
        vals = np.array([float(x) for x in value.split()], dtype=float)
    except ValueError:
        raise InputError(path, f"{key} = {value[:60]!r} is not a list of numbers") from None
    if count is not None and vals.size != count:
        raise InputError(path, f"{key} has {vals.size} numbers, expected {count}")
    return vals


# --------------------------------------------------------------------------------------------------
# Frame fields -> arrays


def _collect_frames(
    path: Path, lines: list[tuple[str, str, str]], n_frames: int
) -> tuple[dict[str, str], dict[str, dict[int, str]]]:
    """Split header lines into global fields and ``{field name: {frame: value}}``."""
    glob: dict[str, str] = {}
    frames: dict[str, dict[int, str]] = {}
    for k, _, v in lines:
        m = _FRAME_RE.match(k)
        if m is None:
            glob[k] = v
            continue
        idx = int(m.group(1))
        if idx >= n_frames:
            raise InputError(path, f"{k}: frame {idx} is beyond the {n_frames} frames in the data")
        frames.setdefault(m.group(2), {})[idx] = v
    return glob, frames


def _frame_arrays(path: Path, frames: dict[str, dict[int, str]], n: int):
    """Timestamps, transforms, statuses, image status and other fields from the frame fields."""
    # Timestamps
    ts_field = next((k for k in frames if k.lower() == "timestamp"), None)
    if ts_field is None and n > 0:
        raise InputError(path, "no Seq_FrameNNNN_Timestamp fields")
    timestamps = np.full(n, np.nan)
    for i, v in (frames.get(ts_field, {}) if ts_field else {}).items():
        try:
            timestamps[i] = float(v)
        except ValueError:
            raise InputError(path, f"Seq_Frame{i:04d}_Timestamp = {v!r} is not a number") from None
    missing = np.flatnonzero(~np.isfinite(timestamps))
    if missing.size:
        raise InputError(path, f"Seq_Frame{missing[0]:04d}_Timestamp is missing or not finite")

    # Transforms and their statuses
    transforms: dict[str, np.ndarray] = {}
    statuses: dict[str, np.ndarray] = {}
    names = [k[: -len("Transform")] for k in frames if k.endswith("Transform") and len(k) > 9]
    for name in names:
        vals = frames[f"{name}Transform"]
        stat = frames.get(f"{name}TransformStatus", {})
        T = np.full((n, 4, 4), np.nan)
        ok = np.zeros(n, dtype=bool)
        for i, v in vals.items():
            key = f"Seq_Frame{i:04d}_{name}Transform"
            M = _floats(path, key, v, 16).reshape(4, 4)
            s = stat.get(i, "OK").strip().upper()
            if s not in ("OK", "INVALID", "OUT_OF_VIEW", "MISSING", "UNKNOWN", "DISABLED"):
                raise InputError(path, f"{key}Status = {s!r} is not OK or INVALID")
            if s == "OK":
                if not np.all(np.isfinite(M)):
                    raise InputError(path, f"{key} has status OK but is not finite")
                T[i] = M
                ok[i] = True
        transforms[name] = T
        statuses[name] = ok

    # Image status
    is_field = next((k for k in frames if k.lower() == "imagestatus"), None)
    image_ok = np.ones(n, dtype=bool)
    for i, v in (frames.get(is_field, {}) if is_field else {}).items():
        image_ok[i] = v.strip().upper() == "OK"

    used = {f"{nm}Transform" for nm in names} | {f"{nm}TransformStatus" for nm in names}
    used |= {ts_field, is_field}
    other = {k: [d.get(i) for i in range(n)] for k, d in frames.items() if k not in used}
    return timestamps, transforms, statuses, image_ok, other


# --------------------------------------------------------------------------------------------------
# Readers


def read_plus_sequence(path: str | Path) -> PlusSequence:
    """Read a PLUS sequence file (``.igs.mha``, ``.seq.mha``, ``.mhd``, ``.seq.nrrd``, ``.nhdr``).

    Parameters
    ----------
    path : str or Path
        The file. The container is told by the first bytes (``NRRD`` or MetaImage text).

    Returns
    -------
    PlusSequence
        Images as stored (see :attr:`PlusSequence.orientation`), timestamps in s, transforms in
        mm (``<A>To<B>`` = ``b_T_a``, NaN where invalid).

    Raises
    ------
    InputError
        Missing file, malformed header line, bad or inconsistent sizes, unknown element type,
        truncated or corrupt pixel data; the message names the file and the key or frame.
    """
    path = Path(path)
    data = _read_bytes(path)
    if data[:4] == b"NRRD":
        return _read_nrrd(path, data)
    return _read_mha(path, data)


def _decompress(path: Path, blob: bytes, expected: int, how: str) -> bytes:
    try:
        if how == "zlib":
            d = zlib.decompressobj()
            out = d.decompress(blob, expected + 1)
            if len(out) < expected and not d.eof:
                raise InputError(path, f"compressed pixel data is truncated ({len(out)} of "
                                       f"{expected} bytes recovered)")
        elif how == "gzip":
            out = gzip.decompress(blob)
        elif how == "bzip2":
            out = bz2.decompress(blob)
        else:  # pragma: no cover - callers pass a known codec
            raise ValueError(how)
    except (zlib.error, OSError, EOFError, ValueError) as e:
        raise InputError(path, f"compressed pixel data is corrupt or truncated ({e})") from None
    return out


def _pixels(path: Path, buf: bytes, expected: int, dtype: np.dtype, what: str) -> np.ndarray:
    if len(buf) < expected:
        raise InputError(path, f"pixel data has {len(buf)} bytes, expected {expected} ({what})")
    return np.frombuffer(buf, dtype=dtype, count=expected // dtype.itemsize)


def _read_mha(path: Path, data: bytes) -> PlusSequence:
    lines, start = _split_header_lines(data, path, nrrd=False)
    hdr = {k: v for k, _, v in lines if not _FRAME_RE.match(k)}
    for key in ("NDims", "DimSize", "ElementType"):
        if key not in hdr:
            raise InputError(path, f"header has no {key}")
    ndims = _ints(path, "NDims", hdr["NDims"], 1)[0]
    if ndims not in (2, 3, 4):
        raise InputError(path, f"NDims = {ndims} is not 2, 3 or 4")
    dims = _ints(path, "DimSize", hdr["DimSize"], ndims)
    if ndims == 4:
        if dims[2] != 1:
            raise InputError(path, f"DimSize = {hdr['DimSize']}: 3-D frames are not supported")
        dims = [dims[0], dims[1], dims[3]]
    elif ndims == 2:
        dims = [dims[0], dims[1], 1]
    W, H, N = dims
    etype = hdr["ElementType"].strip().upper()
    if etype not in _MET_TYPES:
        raise InputError(path, f"ElementType = {hdr['ElementType']} is not supported")
    msb = hdr.get("BinaryDataByteOrderMSB", hdr.get("ElementByteOrderMSB", "False"))
    dtype = np.dtype(_MET_TYPES[etype]).newbyteorder(">" if msb.lower() == "true" else "<")
    nch = _ints(path, "ElementNumberOfChannels", hdr.get("ElementNumberOfChannels", "1"), 1)[0]
    if nch < 1:
        raise InputError(path, "ElementNumberOfChannels must be at least 1")
    expected = W * H * N * nch * dtype.itemsize

    datafile = hdr.get("ElementDataFile", "LOCAL")
    if datafile.upper() == "LOCAL":
        blob = data[start:]
    else:
        blob = _read_bytes(path.parent / datafile)

    compressed = hdr.get("CompressedData", "False").lower() == "true"
    if compressed:
        if "CompressedDataSize" in hdr:
            csize = _ints(path, "CompressedDataSize", hdr["CompressedDataSize"], 1)[0]
            if len(blob) < csize:
                raise InputError(path, f"pixel data is truncated: {len(blob)} bytes after the "
                                       f"header, CompressedDataSize = {csize}")
            blob = blob[:csize]
        buf = _decompress(path, blob, expected, "zlib")
    else:
        buf = blob
    what = f"DimSize {W} {H} {N}, {nch} channel(s), {etype}"
    flat = _pixels(path, buf, expected, dtype, what)
    images = flat.reshape((N, H, W, nch) if nch > 1 else (N, H, W))
    images = images.astype(dtype.newbyteorder("="), copy=False)

    spacing = tuple(float(x) for x in _floats(path, "ElementSpacing",
                                              hdr.get("ElementSpacing", "1 1 1")))
    _, frames = _collect_frames(path, lines, N)
    ts, T, st, img_ok, other = _frame_arrays(path, frames, N)
    orientation = hdr.get("UltrasoundImageOrientation", "MF").strip() or "MF"
    return PlusSequence(images, ts, T, st, img_ok, orientation, hdr, path, spacing, other)


def _nrrd_key(k: str) -> str:
    """Normalise a NRRD key for lookups: lower case, no spaces or underscores."""
    return re.sub(r"[\s_]", "", k.lower())


def _read_nrrd(path: Path, data: bytes) -> PlusSequence:
    lines, start = _split_header_lines(data, path, nrrd=True)
    std = {k.lower(): v for k, sep, v in lines if sep == ":"}
    kv = {_nrrd_key(k): v for k, sep, v in lines if sep == ":=" and not _FRAME_RE.match(k)}
    hdr = {k: v for k, _, v in lines if not _FRAME_RE.match(k)}
    for key in ("type", "dimension", "sizes", "encoding"):
        if key not in std:
            raise InputError(path, f"header has no '{key}' field")
    ndim = _ints(path, "dimension", std["dimension"], 1)[0]
    sizes = _ints(path, "sizes", std["sizes"], ndim)
    if "kinds" in std:
        kinds = [k.lower() for k in std["kinds"].split()]
        if len(kinds) != ndim:
            raise InputError(path, f"kinds = {std['kinds']!r} should have {ndim} entries")
    else:
        kinds = {2: ["domain", "domain"], 3: ["domain", "domain", "list"],
                 4: ["domain", "domain", "domain", "list"]}.get(ndim)
        if kinds is None:
            raise InputError(path, f"no 'kinds' field and dimension = {ndim} is ambiguous")
    ttype = std["type"].strip().lower()
    if ttype not in _NRRD_TYPES:
        raise InputError(path, f"type = {std['type']} is not supported")
    big = std.get("endian", "little").strip().lower() == "big"
    dtype = np.dtype(_NRRD_TYPES[ttype]).newbyteorder(">" if big else "<")

    dom = [i for i, k in enumerate(kinds) if k == "domain"]
    lst = [i for i, k in enumerate(kinds) if k in ("list", "time")]
    vec = [i for i, k in enumerate(kinds) if k in _VECTOR_KINDS]
    if len(dom) not in (2, 3) or len(lst) > 1 or len(vec) > 1 or \
            len(dom) + len(lst) + len(vec) != ndim:
        raise InputError(path, f"kinds = {std.get('kinds', ' '.join(kinds))!r} is not a "
                               "2-D image sequence")
    if len(dom) == 3 and sizes[dom[2]] != 1:
        raise InputError(path, f"sizes = {std['sizes']}: 3-D frames are not supported")
    W, H = sizes[dom[0]], sizes[dom[1]]
    N = sizes[lst[0]] if lst else 1
    C = sizes[vec[0]] if vec else 1
    expected = int(np.prod(sizes)) * dtype.itemsize

    if "data file" in std or "datafile" in std:
        blob = _read_bytes(path.parent / std.get("data file", std.get("datafile", "")).strip())
    else:
        blob = data[start:]
    enc = std["encoding"].strip().lower()
    if enc == "raw":
        buf = blob
    elif enc in ("gz", "gzip"):
        buf = _decompress(path, blob, expected, "gzip")
    elif enc in ("bz2", "bzip2"):
        buf = _decompress(path, blob, expected, "bzip2")
    else:
        raise InputError(path, f"encoding = {std['encoding']} is not supported (raw, gzip, bzip2)")
    flat = _pixels(path, buf, expected, dtype, f"sizes {std['sizes']}, type {ttype}")
    arr = flat.reshape(sizes[::-1])  # NRRD axis 0 is the fastest: array axis ndim-1-k
    order = [ndim - 1 - a for a in (lst + dom[::-1] + vec)]
    arr = np.transpose(arr, order)
    if not lst:
        arr = arr[None]
    if len(dom) == 3:
        arr = arr[:, 0]
    images = np.ascontiguousarray(arr.reshape((N, H, W, C) if C > 1 else (N, H, W)))
    images = images.astype(dtype.newbyteorder("="), copy=False)

    spacing = _nrrd_spacing(std.get("space directions"), dom)
    _, frames = _collect_frames(path, lines, N)
    ts, T, st, img_ok, other = _frame_arrays(path, frames, N)
    orientation = (kv.get("ultrasoundimageorientation") or "MF").strip() or "MF"
    return PlusSequence(images, ts, T, st, img_ok, orientation, hdr, path, spacing, other)


def _nrrd_spacing(value: str | None, dom: list[int]) -> tuple[float, ...]:
    """Lengths of the domain axes' ``space directions`` vectors (1.0 where absent)."""
    if not value:
        return tuple(1.0 for _ in dom)
    tokens = re.findall(r"\([^)]*\)|none", value)
    out = []
    for a in dom:
        if a < len(tokens) and tokens[a] != "none":
            try:
                v = np.array([float(x) for x in tokens[a].strip("()").split(",")])
                out.append(float(np.linalg.norm(v)))
                continue
            except ValueError:
                pass
        out.append(1.0)
    return tuple(out)


# --------------------------------------------------------------------------------------------------
# Orientation


def reorient_to_mf(images: np.ndarray, orientation: str) -> np.ndarray:
    """Flip/transpose stored frames into PLUS's ``MF`` orientation (what its calibrations assume).

    ``MF``: columns (x) run toward the transducer's marked side, rows (y) run far (deeper).
    The first letter of ``orientation`` is the direction of x in the file (``M``/``U`` marked /
    unmarked, ``F``/``N`` far / near), the second that of y; a trailing ``A``/``D`` (3-D slice
    order) is ignored.

    Parameters
    ----------
    images : (N, H, W) or (N, H, W, C) ndarray
    orientation : str
        E.g. ``"MF"``, ``"UF"``, ``"MN"``, ``"UN"``, ``"FM"``...

    Returns
    -------
    (N, H', W'[, C]) ndarray
        A view where possible; transposed orientations (``FM``...) swap H and W.
    """
    o = orientation.strip().upper()
    if not _ORIENT_RE.match(o):
        raise ValueError(f"unknown ultrasound image orientation {orientation!r}")
    out = images
    a, b = o[0], o[1]
    if a in "FN":  # x runs along depth: swap the pixel axes
        out = np.swapaxes(out, 1, 2)
        a, b = b, a
    if a == "U":
        out = out[:, :, ::-1]
    if b == "N":
        out = out[:, ::-1, :]
    return out


# --------------------------------------------------------------------------------------------------
# Writer


def _fmt(v: float) -> str:
    """Shortest text that reads back as the same float64 (``1`` rather than ``1.0``)."""
    s = repr(float(v))
    return s[:-2] if s.endswith(".0") else s


def _frame_lines(
    timestamps: np.ndarray, transforms: dict[str, np.ndarray], image_ok: np.ndarray, sep: str
) -> list[str]:
    out = []
    eye = np.eye(4)
    for i in range(len(timestamps)):
        p = f"Seq_Frame{i:04d}_"
        for name, T in transforms.items():
            M = T[i]
            ok = bool(np.all(np.isfinite(M)))
            vals = M if ok else eye
            out.append(f"{p}{name}Transform{sep}" + " ".join(_fmt(x) for x in vals.reshape(-1)))
            out.append(f"{p}{name}TransformStatus{sep}{'OK' if ok else 'INVALID'}")
        out.append(f"{p}Timestamp{sep}{_fmt(timestamps[i])}")
        out.append(f"{p}ImageStatus{sep}{'OK' if image_ok[i] else 'INVALID'}")
    return out


def write_plus_sequence(
    path: str | Path,
    images: ArrayLike,
    timestamps_s: ArrayLike,
    transforms: dict[str, ArrayLike] | None = None,
    orientation: str = "MF",
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
    compress: bool = True,
    *,
    image_status: ArrayLike | None = None,
    image_type: str = "BRIGHTNESS",
    writer_tag: str | None = None,
) -> Path:
    """Write a tracked sequence as PLUS does: ``.mha``/``.igs.mha`` MetaImage or ``.nrrd`` NRRD.

    The MetaImage header follows the layout of the files PLUS writes (``ObjectType``, ``NDims``,
    ``AnatomicalOrientation``, ``BinaryData``, ..., ``UltrasoundImageOrientation``, the frame
    fields, ``ElementDataFile = LOCAL``), so PLUS and 3D Slicer's Sequences extension open it;
    the pixel block is also a plain 3-D MetaImage volume (W x H x N) for ITK.

    Parameters
    ----------
    path : str or Path
        Output file; a name ending in ``.nrrd`` gives NRRD (``.seq.nrrd``), anything else
        MetaImage (``.igs.mha`` recommended).
    images : (N, H, W) or (N, H, W, C) array_like, uint8
        Frames, stored as given (in ``orientation``).
    timestamps_s : (N,) array_like
        Seconds, written as ``Seq_FrameNNNN_Timestamp``.
    transforms : dict[str, (N, 4, 4) array_like], optional
        PLUS names without the ``Transform`` suffix, e.g. ``{"ProbeToTracker": tracker_T_probe}``
        (mm). A frame whose matrix has any NaN is written as identity with status ``INVALID``.
    orientation : str
        ``UltrasoundImageOrientation`` (``MF``, ``UF``, ``MN``, ``UN``, ...).
    spacing : (3,) floats
        ``ElementSpacing`` of the pixel axes and frame axis (PLUS writes ``1 1 1``).
    compress : bool
        zlib (MetaImage) or gzip (NRRD) compression of the pixels.
    image_status : (N,) bool array_like, optional
        False marks a frame's image INVALID (default: all OK).
    image_type : str
        ``UltrasoundImageType`` (``BRIGHTNESS``, ``RGB_COLOR``...).
    writer_tag : str, optional
        Written as the custom global field ``lpguideWriter`` (MetaImage; PLUS and Slicer keep
        unknown fields as custom fields) or ``lpguide writer`` (NRRD), so that lpguide can tell
        its own files from others before replacing one (:func:`written_by_lpguide`).

    Returns
    -------
    Path
        The file written (replaced atomically).
    """
    path = Path(path)
    img = np.asarray(images)
    if img.ndim not in (3, 4):
        raise ValueError(f"images must be (N, H, W) or (N, H, W, C), got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"images must be uint8 (MET_UCHAR), got {img.dtype}")
    N, H, W = img.shape[:3]
    C = img.shape[3] if img.ndim == 4 else 1
    ts = np.asarray(timestamps_s, dtype=float).reshape(-1)
    if ts.shape != (N,) or not np.all(np.isfinite(ts)):
        raise ValueError(f"timestamps_s must be {N} finite numbers, got shape {ts.shape}")
    tf: dict[str, np.ndarray] = {}
    for name, T in (transforms or {}).items():
        T = np.asarray(T, dtype=float)
        if T.shape != (N, 4, 4):
            raise ValueError(f"transform {name!r} must have shape ({N}, 4, 4), got {T.shape}")
        if not re.fullmatch(r"[A-Za-z0-9]+", name):
            raise ValueError(f"transform name {name!r} must be alphanumeric, e.g. ProbeToTracker")
        tf[name] = T
    o = orientation.strip().upper()
    if not _ORIENT_RE.match(o):
        raise ValueError(f"unknown ultrasound image orientation {orientation!r}")
    sp = [float(s) for s in spacing]
    if len(sp) != 3 or not all(np.isfinite(sp)) or min(sp) <= 0:
        raise ValueError(f"spacing must be 3 positive numbers, got {spacing}")
    ok = np.ones(N, bool) if image_status is None else np.asarray(image_status, bool).reshape(N)

    raw = np.ascontiguousarray(img).tobytes()
    nrrd = path.name.lower().endswith(".nrrd")
    if nrrd:
        blob = gzip.compress(raw, compresslevel=6) if compress else raw
        head = _nrrd_header(N, H, W, C, sp, o, image_type, compress, ts)
        if writer_tag:
            head.append(f"{_NRRD_TAG}:={writer_tag}")
        head += _frame_lines(ts, tf, ok, ":=") + [""]
    else:
        blob = zlib.compress(raw, 6) if compress else raw
        head = _mha_header(N, H, W, C, sp, o, image_type, compress, len(blob))
        if writer_tag:
            head.append(f"{_MHA_TAG} = {writer_tag}")
        head += _frame_lines(ts, tf, ok, " = ") + ["ElementDataFile = LOCAL"]
    text = ("\n".join(head) + "\n").encode("latin-1")
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, text + blob)


_MHA_TAG = "lpguideWriter"
_NRRD_TAG = "lpguide writer"


def written_by_lpguide(path: str | Path) -> bool:
    """True when ``path`` is a sequence file lpguide wrote with a ``writer_tag`` (its header says so)."""
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    end = head.find(b"ElementDataFile")
    head = head if end < 0 else head[:end]
    return (f"\n{_MHA_TAG} = ".encode() in head) or (f"\n{_NRRD_TAG}:=".encode() in head)


def _mha_header(N, H, W, C, sp, orientation, image_type, compress, csize) -> list[str]:
    """Global MetaImage lines in the order PLUS writes them (as in the shared ``.igs.mha``)."""
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        "AnatomicalOrientation = RAI",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        "CenterOfRotation = 0 0 0",
        f"CompressedData = {'True' if compress else 'False'}",
    ]
    if compress:
        lines.append(f"CompressedDataSize = {csize}")
    lines += [
        f"DimSize = {W} {H} {N}",
        "Kinds = domain domain list",
        f"ElementNumberOfChannels = {C}",
        "ElementSpacing = " + " ".join(_fmt(s) for s in sp),
        "ElementType = MET_UCHAR",
        "Offset = 0 0 0",
        "TransformMatrix = 1 0 0 0 1 0 0 0 1",
        f"UltrasoundImageOrientation = {orientation}",
        f"UltrasoundImageType = {image_type}",
    ]
    return lines


def _nrrd_header(N, H, W, C, sp, orientation, image_type, compress, timestamps) -> list[str]:
    """NRRD lines: a 3-D image (one slice) plus a list axis, as PLUS and Slicer read it."""
    vec = C > 1
    sizes = ([str(C)] if vec else []) + [str(W), str(H), "1", str(N)]
    kinds = (["vector"] if vec else []) + ["domain", "domain", "domain", "list"]
    dirs = (["none"] if vec else []) + [
        f"({_fmt(sp[0])},0,0)", f"(0,{_fmt(sp[1])},0)", f"(0,0,{_fmt(sp[2])})", "none"]
    return [
        "NRRD0004",
        "# Complete NRRD file format specification at:",
        "# http://teem.sourceforge.net/nrrd/format.html",
        "# Written by lpguide (PLUS sequence layout)",
        "type: uint8",
        f"dimension: {len(sizes)}",
        "space: left-posterior-superior",
        "sizes: " + " ".join(sizes),
        "space directions: " + " ".join(dirs),
        "kinds: " + " ".join(kinds),
        "endian: little",
        f"encoding: {'gzip' if compress else 'raw'}",
        "space origin: (0,0,0)",
        f"ultrasound image orientation:={orientation}",
        f"ultrasound image type:={image_type}",
        # Slicer's volume-sequence fields: the list axis is indexed by the frame timestamps (s)
        f"axis {len(sizes) - 1} index type:=numeric",
        f"axis {len(sizes) - 1} index values:=" + " ".join(_fmt(t) for t in timestamps),
    ]
