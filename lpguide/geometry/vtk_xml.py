"""XML VTK polygon files (``.vtp``, ``VTKFile type="PolyData"``), as VTK's ``vtkXMLPolyDataWriter``
and 3D Slicer write them.

Every data mode VTK writes: ``ascii``; ``binary`` (base64 inline); ``appended`` (after the
``_`` of the ``AppendedData`` element, raw or base64), each uncompressed or compressed with
``vtkZLibDataCompressor``; ``header_type`` ``UInt32`` (VTK's default for file version 0.1) or
``UInt64``; little- or big-endian. A binary array is preceded by a header: its byte count, or,
compressed, ``[number of blocks, block size, last block's size, each block's compressed size]``;
compressed inline data has its header base64-encoded apart from the blocks. Pieces are
concatenated; polygons are fanned into triangles and strips unrolled; vertices, lines and
point or cell data are not read. 3D Slicer records a model's frame in a field-data string array
``SPACE`` (``LPS`` or ``RAS``), which is returned. Checked against files written by VTK 9.7 (``tests/data/vtk``).
"""

from __future__ import annotations

import base64
import binascii
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np

from lpguide.errors import InputError

__all__ = ["read_vtp"]

_TYPES = {"Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
          "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8"}


def _b64len(nbytes: int) -> int:
    return -(-nbytes // 3) * 4


class _Reader:
    def __init__(self, path: Path, root: ET.Element, appended: bytes | None, appended_encoding: str | None):
        self.path = path
        self.order = "<" if root.get("byte_order", "LittleEndian") == "LittleEndian" else ">"
        header = root.get("header_type", "UInt32")
        if header not in ("UInt32", "UInt64"):
            raise InputError(path, f"VTK header_type {header!r} (expected UInt32 or UInt64)")
        self.header = np.dtype(self.order + _TYPES[header])
        compressor = root.get("compressor")
        if compressor not in (None, "", "vtkZLibDataCompressor"):
            raise InputError(path, f"VTK compressor {compressor!r} is not supported (zlib only)")
        self.zlib = bool(compressor)
        self.appended, self.appended_encoding = appended, appended_encoding

    def _blocks(self, head: np.ndarray, data: bytes) -> bytes:
        """The data of a compressed array: ``head`` = [n blocks, block size, last size, sizes...]."""
        n = int(head[0])
        sizes = head[3 : 3 + n].astype(np.int64)
        out, pos = [], 0
        for s in sizes:
            try:
                out.append(zlib.decompress(data[pos : pos + int(s)]))
            except zlib.error as err:
                raise InputError(self.path, f"VTK compressed data is corrupt ({err})") from None
            pos += int(s)
        return b"".join(out)

    def _b64_head(self, text: str) -> tuple[np.ndarray, int]:
        """A compressed array's header, base64-encoded apart from its blocks at the start of
        ``text``: ``(header values, its length in base64 characters)``."""
        hs = self.header.itemsize
        nb = int(np.frombuffer(base64.b64decode(text[: _b64len(3 * hs)])[:hs], self.header)[0])
        hlen = _b64len((3 + nb) * hs)
        return np.frombuffer(base64.b64decode(text[:hlen])[: (3 + nb) * hs], self.header), hlen

    def _binary(self, text: str) -> bytes:
        """An inline base64 array's bytes."""
        text = "".join(text.split())
        hs = self.header.itemsize
        try:
            if not self.zlib:
                raw = base64.b64decode(text)
                n = int(np.frombuffer(raw[:hs], self.header)[0])
                return raw[hs : hs + n]
            head, hlen = self._b64_head(text)
            return self._blocks(head, base64.b64decode(text[hlen:]))
        except (binascii.Error, ValueError, IndexError):
            raise InputError(self.path, "VTK binary data is not valid base64 of a VTK array") from None

    def _appended(self, offset: int) -> bytes:
        """An appended array's bytes, at ``offset`` after the ``_``."""
        if self.appended is None:
            raise InputError(self.path, "VTK array is 'appended' but the file has no AppendedData")
        hs = self.header.itemsize
        a = self.appended
        try:
            if self.appended_encoding == "base64":
                text = a[offset:].decode("ascii")
                if not self.zlib:
                    n = int(np.frombuffer(base64.b64decode(text[: _b64len(hs)])[:hs], self.header)[0])
                    raw = base64.b64decode(text[: _b64len(hs + n)])
                    if len(raw) >= hs + n:  # header and data encoded together
                        return raw[hs : hs + n]
                    return base64.b64decode(text[_b64len(hs) : _b64len(hs) + _b64len(n)])[:n]
                head, hlen = self._b64_head(text)
                total = int(head[3 : 3 + int(head[0])].sum())
                return self._blocks(head, base64.b64decode(text[hlen : hlen + _b64len(total)]))
            if not self.zlib:
                n = int(np.frombuffer(a[offset : offset + hs], self.header)[0])
                return a[offset + hs : offset + hs + n]
            nb = int(np.frombuffer(a[offset : offset + hs], self.header)[0])
            head = np.frombuffer(a[offset : offset + (3 + nb) * hs], self.header)
            start = offset + (3 + nb) * hs
            return self._blocks(head, a[start : start + int(head[3 : 3 + nb].sum())])
        except (binascii.Error, ValueError, IndexError, UnicodeDecodeError):
            raise InputError(self.path, f"VTK appended data at offset {offset} is not a VTK array") from None

    def strings(self, da: ET.Element) -> list[str]:
        """A ``String`` array's values (null-terminated; ASCII format lists their character codes)."""
        fmt = da.get("format", "ascii")
        if fmt == "ascii":
            try:
                raw = bytes(int(x) for x in (da.text or "").split())
            except ValueError:
                raise InputError(self.path, f"VTK string array {da.get('Name')!r} is not character codes") from None
        else:
            raw = self._binary(da.text or "") if fmt == "binary" else self._appended(int(da.get("offset", "0")))
        return [t.decode("latin-1") for t in raw.split(b"\0") if t]

    def array(self, da: ET.Element) -> np.ndarray:
        kind = da.get("type")
        if kind not in _TYPES:
            raise InputError(self.path, f"VTK DataArray type {kind!r} is not supported")
        fmt = da.get("format", "ascii")
        if fmt == "ascii":
            try:
                return np.asarray((da.text or "").split(), _TYPES[kind])
            except ValueError:
                raise InputError(self.path, f"VTK DataArray {da.get('Name')!r} holds a value that is not a number") from None
        raw = self._binary(da.text or "") if fmt == "binary" else self._appended(int(da.get("offset", "0")))
        dt = np.dtype(self.order + _TYPES[kind])
        if len(raw) % dt.itemsize:
            raise InputError(self.path, f"VTK DataArray {da.get('Name')!r} is truncated")
        return np.frombuffer(raw, dt).astype(np.float64 if dt.kind == "f" else np.int64)


def _cells(r: _Reader, section: ET.Element | None) -> list[np.ndarray]:
    if section is None:
        return []
    arrays = {da.get("Name"): da for da in section.findall("DataArray")}
    if "connectivity" not in arrays or "offsets" not in arrays:
        return []
    conn, ends = r.array(arrays["connectivity"]), r.array(arrays["offsets"])
    starts = np.concatenate([[0], ends[:-1]])
    if len(ends) and ends[-1] > len(conn):
        raise InputError(r.path, "VTK cell offsets run past the connectivity")
    return [conn[a:b] for a, b in zip(starts, ends)]


def read_vtp(path: str | Path) -> tuple[np.ndarray, np.ndarray, str | None]:
    """``(vertices (N, 3), triangles (M, 3), space)`` of an XML VTK polydata file, ``space`` the
    coordinate system 3D Slicer records in a field-data string array ``SPACE`` (``"LPS"``,
    ``"RAS"``; None without one); a one-line :class:`InputError` naming the file when it is not one
    this reads."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read ({err.strerror})") from None
    appended, encoding = None, None
    i = raw.find(b"<AppendedData")
    if i >= 0:  # raw binary cannot go through the XML parser: cut it out first
        j = raw.find(b">", i)
        tag = raw[i : j + 1].decode("latin-1")
        encoding = "base64" if 'encoding="base64"' in tag else "raw"
        start = raw.find(b"_", j) + 1
        end = raw.rfind(b"</AppendedData>")
        if start <= 0 or end < start:
            raise InputError(path, "VTK AppendedData has no '_' start or no end")
        appended = raw[start:end]
        raw = raw[:i] + b"<AppendedData/>" + raw[end + len(b"</AppendedData>") :]
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as err:
        raise InputError(path, f"not a readable XML VTK file ({err})") from None
    if root.tag != "VTKFile" or root.get("type") != "PolyData":
        raise InputError(path, f"not an XML VTK polydata file (VTKFile type {root.get('type')!r})")
    r = _Reader(path, root, appended, encoding)
    space = None
    for da in root.iterfind("PolyData/FieldData/*"):
        if da.get("Name") == "SPACE" and da.get("type") == "String":
            values = r.strings(da)
            space = values[0].strip().upper() if values else None
    verts, tris, base = [], [], 0
    for piece in root.iterfind("PolyData/Piece"):
        da = piece.find("Points/DataArray")
        if da is None:
            continue
        pts = r.array(da).reshape(-1, 3)
        for c in _cells(r, piece.find("Polys")):
            if len(c) >= 3:
                tris.append(np.stack([np.full(len(c) - 2, c[0]), c[1:-1], c[2:]], 1) + base)
        for c in _cells(r, piece.find("Strips")):
            for k in range(len(c) - 2):
                tri = [c[k], c[k + 1], c[k + 2]] if k % 2 == 0 else [c[k + 1], c[k], c[k + 2]]
                tris.append(np.asarray([tri]) + base)
        verts.append(pts)
        base += len(pts)
    if not verts or not tris:
        raise InputError(path, "the VTK file holds no triangles")
    v = np.concatenate(verts)
    f = np.concatenate(tris).astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(path, f"VTK cells refer to point {int(f.max())} of {len(v)}")
    return v, f, space
