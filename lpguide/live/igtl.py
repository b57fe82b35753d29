"""The live session to 3D Slicer (SlicerIGT's OpenIGTLinkIF) over OpenIGTLink, PLUS's way.

Messages (OpenIGTLink v1 headers; device names as PLUS and SlicerIGT use them), per frame:

=====================  ==========  ==========================================================
device                 type        content
=====================  ==========  ==========================================================
``Image``              IMAGE       the B-mode crop, uint8 gray, 1 x H x W; its matrix is
                                   ``ImageToReference`` with the pixel spacing (mm per pixel)
``Overlay``            IMAGE       the guidance overlay as drawn, RGB, same matrix
``ProbeToReference``   TRANSFORM   the probe tip's tracked pose
``ImageToReference``   TRANSFORM   the image's pose (pixel (0, 0) at its origin, mm)
``MriToReference``     TRANSFORM   the registration this frame used, from the MRI as 3D Slicer
                                   loads it (RAS) to the reference; absent before registration
``Status``             STRING      JSON: state, status (valid / withheld, as shown: withheld
                                   whenever a source is in trouble), reason, the predicted
                                   error bound (mm) when there is one, frame, latency (ms)
=====================  ==========  ==========================================================

and once per registration (and to each client as it connects):

- ``MriBone`` POLYDATA: the bone the guidance draws with, in the MRI's RAS frame (put it under
  ``MriToReference``);
- ``SafePaths`` POLYDATA: every bone-free needle path of every level, a line from the target to
  its skin entry, in the same frame.

``Reference`` is the tracker's frame (``world``), or the patient reference's when the session
tracks one. Transforms are sent as they are (3D Slicer's scene is RAS; the tracker's frame has
no anatomical axes, so its coordinates are shown as they come); the MRI is the exception: its
own frame is DICOM's LPS, and ``MriToReference = reference_T_mri @ diag(-1, -1, 1)`` so that
the volume and models 3D Slicer loads in RAS land where the pipeline put them. Images carry the
RAS flag, so OpenIGTLinkIF uses their matrix as it is, like the transforms.

The server is this module's own (a thread per client, each sent only the newest message of
each device, so a slow client never delays the pipeline or the others); the messages are packed
by pyigtl (``pip install pyigtl``), the Python OpenIGTLink library, imported when the server
starts, except the two images and the models (:class:`Packet`). The images are the bytes pyigtl
would send, with one copy of the pixels and a compiled CRC (1.2 ms a frame for both, against
pyigtl's 6.3 ms); the models are packed with numpy (pyigtl's packing walks the cells in Python,
and its CRC of a full-resolution bone, 49 MB, held every other thread for 190 ms). Tests receive
them with pyigtl's client.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import cv2
import numpy as np

from lpguide.errors import LpguideError, MissingDependencyError
from lpguide.live.crc64 import crc64

__all__ = ["DEFAULT_PORT", "IgtlServer", "LPS_TO_RAS", "Packet", "frame_messages", "image_packet", "model_messages"]

DEFAULT_PORT = 18944  # OpenIGTLink's registered port, PLUS's default
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])  # its own inverse


def _pyigtl():
    try:
        import pyigtl
    except ImportError:
        raise MissingDependencyError("OpenIGTLink needs pyigtl: pip install pyigtl") from None
    return pyigtl


def image_matrix(world_T_image: np.ndarray, spacing_mm) -> np.ndarray:
    """IJK (pixel column, row, slice) to reference, mm: the image's pose times its pixel spacing."""
    su, sv = (float(s) for s in spacing_mm)
    return np.asarray(world_T_image, float) @ np.diag([su, sv, 1.0, 1.0])


def frame_messages(out, spacing_mm, *, latency_ms: float | None = None, timestamp: float | None = None,
                   extra_status: dict | None = None) -> list:
    """The per-frame messages (module docstring) of one :class:`~lpguide.live.session.LiveOutput`."""
    igtl = _pyigtl()
    ts = time.time() if timestamp is None else float(timestamp)
    msgs = []
    has_pose = out.world_T_image is not None and np.isfinite(out.world_T_image).all()
    M = image_matrix(out.world_T_image if has_pose else np.eye(4), spacing_mm)
    msgs.append(image_packet(out.bmode, M, ts, "Image"))
    msgs.append(image_packet(cv2.cvtColor(out.overlay, cv2.COLOR_BGR2RGB), M, ts, "Overlay"))
    if out.world_T_probe is not None and np.isfinite(out.world_T_probe).all():
        msgs.append(igtl.TransformMessage(np.asarray(out.world_T_probe, float), timestamp=ts,
                                          device_name="ProbeToReference"))
    if has_pose:
        msgs.append(igtl.TransformMessage(np.asarray(out.world_T_image, float), timestamp=ts,
                                          device_name="ImageToReference"))
    if out.world_T_mri is not None:
        msgs.append(igtl.TransformMessage(np.asarray(out.world_T_mri, float) @ LPS_TO_RAS, timestamp=ts,
                                          device_name="MriToReference"))
    # what the display shows: withheld, with the source's fault, whenever a source is in trouble
    status = {"state": out.state, "status": out.shown, "reason": out.source_problem or out.reason,
              "predicted_error_mm": None if out.predicted_error_mm is None else round(out.predicted_error_mm, 3),
              "frame": out.index, "pose": bool(has_pose),
              "latency_ms": None if latency_ms is None else round(float(latency_ms), 2), **(extra_status or {})}
    msgs.append(igtl.StringMessage(json.dumps(status), timestamp=ts, device_name="Status"))
    return msgs


def _timestamp_words(ts: float) -> tuple[int, int]:
    """OpenIGTLink's timestamp: whole seconds and the fraction of a second in units of 2**-32, as
    pyigtl (and the OpenIGTLink library) round it: each bit of the nanoseconds' binary fraction
    is set where what is left reaches half of the last bit's step, rounded up."""
    sec = int(ts)
    ns = int((ts - sec) * 10**9)
    base, mask, r = 10**9, 0x80000000, 0
    while mask:
        base = (base + 1) >> 1
        if ns >= base:
            r |= mask
            ns -= base
        mask >>= 1
    return sec, r


class Packet:
    """An OpenIGTLink v1 message packed here rather than by pyigtl: its type, device name,
    timestamp (s since 1970) and content as byte buffers, joined once under the 58-byte header
    with the compiled CRC of the content (:mod:`lpguide.live.crc64`). ``device_name`` and
    :meth:`pack`, as the server takes messages."""

    def __init__(self, kind: str, device_name: str, timestamp: float, parts: list):
        self.kind, self.device_name, self.timestamp, self.parts = kind, device_name, float(timestamp), parts

    def pack(self) -> bytes:
        crc = size = 0
        for part in self.parts:
            crc = crc64(part, crc)
            size += memoryview(part).nbytes
        sec, frac = _timestamp_words(self.timestamp)
        header = struct.pack(">H12s20sIIQQ", 1, self.kind.encode(), self.device_name.encode(), sec, frac,
                             size, crc)
        return b"".join((header, *self.parts))


def image_packet(image: np.ndarray, ijk_to_world: np.ndarray, timestamp: float, device_name: str) -> Packet:
    """The IMAGE message of a 2-D uint8 image (one slice; gray, or RGB as (H, W, 3)) with its
    IJK-to-reference matrix, RAS flag: the bytes pyigtl's ``ImageMessage(image[None], ...,
    world_coordinate_system="ras").pack()`` makes (tested), with one copy of the pixels instead
    of four."""
    img = np.ascontiguousarray(image, np.uint8)
    if img.ndim not in (2, 3):
        raise ValueError(f"image_packet: a 2-D gray or (H, W, C) image, got {img.shape}")
    M = np.asarray(ijk_to_world, np.float32)
    h, w = img.shape[:2]
    comps = 1 if img.ndim == 2 else img.shape[2]
    center = M.dot(np.array([(w - 1) / 2.0, (h - 1) / 2.0, 0.0, 1.0]))  # from float32 M, as pyigtl
    head = (struct.pack(">HBBBBHHH", 1, comps, 3, 2, 1, w, h, 1)  # version, uint8, little endian, RAS
            + struct.pack(">12f", *M[0:3, 0], *M[0:3, 1], *M[0:3, 2], *center[0:3])
            + struct.pack(">6H", 0, 0, 0, w, h, 1))
    return Packet("IMAGE", device_name, timestamp, [head, memoryview(img).cast("B")])


def _polydata(points: np.ndarray, cells: np.ndarray, n_cells: int, kind: str, device: str) -> Packet:
    """A POLYDATA message of points and one cell kind (``polygons`` or ``lines``), packed with
    numpy (pyigtl's own packing walks the cells in Python: seconds for a bone mesh)."""
    counts = [len(points), 0, 0, 0, 0, 0, 0, 0, 0, 0]
    slot = {"lines": 3, "polygons": 5}[kind]
    counts[slot], counts[slot + 1] = n_cells, 4 * len(cells)
    return Packet("POLYDATA", device, time.time(),
                  [np.array(counts, ">u4").tobytes(), np.ascontiguousarray(points, ">f4").tobytes(),
                   np.ascontiguousarray(cells, ">u4").tobytes()])


def model_messages(bone, regions: dict) -> list:
    """``MriBone`` (triangles) and ``SafePaths`` (lines) in the MRI's RAS frame (module docstring)."""
    flip = np.array([-1.0, -1.0, 1.0])
    pts = np.asarray(bone.vertices, float) * flip
    faces = np.asarray(bone.faces, np.uint32)
    polys = np.column_stack([np.full(len(faces), 3, np.uint32), faces]).ravel()
    msgs = [_polydata(pts, polys, len(faces), "polygons", "MriBone")]
    seg_pts, n = [], 0
    for r in regions.values():
        ends = np.asarray(r.ends, float)[np.asarray(r.safe, bool)]
        if len(ends):
            tgt = np.repeat(np.asarray(r.target, float)[None], len(ends), axis=0)
            seg_pts.append(np.stack([tgt, ends], axis=1).reshape(-1, 3) * flip)
            n += len(ends)
    if n:
        k = np.arange(n, dtype=np.uint32) * 2
        lines = np.column_stack([np.full(n, 2, np.uint32), k, k + 1]).ravel()
        msgs.append(_polydata(np.vstack(seg_pts), lines, n, "lines", "SafePaths"))
    return msgs


class _Client:
    """One connected client: the newest packed message of each device, sent by its own thread."""

    def __init__(self, sock: socket.socket, addr, on_close):
        self.sock, self.addr, self._on_close = sock, addr, on_close
        self._pending: dict[str, bytes] = {}
        self._order: list[str] = []
        self._cv = threading.Condition()
        self._closed = False
        self.n_sent = self.n_superseded = 0
        threading.Thread(target=self._send_loop, name="igtl-send", daemon=True).start()
        threading.Thread(target=self._drain, name="igtl-recv", daemon=True).start()

    def post(self, device: str, data: bytes) -> None:
        with self._cv:
            if device in self._pending:
                self.n_superseded += 1
            else:
                self._order.append(device)
            self._pending[device] = data
            self._cv.notify()

    def _send_loop(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._closed:
                    self._cv.wait(0.5)
                if self._closed:
                    return
                device = self._order.pop(0)
                data = self._pending.pop(device)
            try:
                self.sock.sendall(data)
                self.n_sent += 1
            except OSError:
                self.close()
                return

    def _drain(self) -> None:
        """Read and drop what the client sends (Slicer may send its own messages): a client that
        is never read from would fill the socket and stall."""
        try:
            while self.sock.recv(65536):
                pass
        except OSError:
            pass
        self.close()

    def close(self) -> None:
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._cv.notify_all()
        try:
            self.sock.close()
        except OSError:
            pass
        self._on_close(self)


class IgtlServer:
    """An OpenIGTLink server: :meth:`publish` sends a frame's messages to every client.

    ``host``: ``127.0.0.1`` by default (this machine only); ``0.0.0.0`` for a Slicer on
    another machine. Port 0 picks a free port (:attr:`port` tells which).
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1"):
        _pyigtl()
        crc64(b"")  # load the compiled CRC now, not on the first frame (0.3 s)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((host, int(port)))
        except OSError as err:
            self._sock.close()
            raise LpguideError(f"--igtl-port {port}: cannot listen on {host}:{port} ({err.strerror})") from None
        self._sock.listen(4)
        self.host, self.port = host, self._sock.getsockname()[1]
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._models: list[tuple[str, bytes]] = []  # sent to every client as it connects
        self._stop = threading.Event()
        self.n_frames = 0
        threading.Thread(target=self._accept, name="igtl-accept", daemon=True).start()

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def _accept(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, addr = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(conn, addr, self._remove)
            with self._lock:
                self._clients.append(c)
                models = list(self._models)
            for device, data in models:
                c.post(device, data)

    def _remove(self, c: _Client) -> None:
        with self._lock:
            if c in self._clients:
                self._clients.remove(c)

    def send(self, messages) -> None:
        """Pack each message once and post it to every client (newest per device)."""
        packed = [(m.device_name, m.pack()) for m in messages]
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            for device, data in packed:
                c.post(device, data)

    def set_models(self, messages) -> None:
        """Messages every client gets now and on connecting (the registered models)."""
        packed = [(m.device_name, m.pack()) for m in messages]
        with self._lock:
            self._models = packed
            clients = list(self._clients)
        for c in clients:
            for device, data in packed:
                c.post(device, data)

    def close(self) -> None:
        self._stop.set()
        try:
            self._sock.close()
        except OSError:
            pass
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.close()
