"""Stand-ins for the rig's hardware: a UVC capture card and the Vicon DataStream SDK.

- :class:`FakeVideoCapture` behaves like ``cv2.VideoCapture`` on a V4L2 capture card: it accepts
  only some sizes and rates (so read-back differs from the request), produces frames on its own
  clock, queues at most ``queue_depth`` of them like the driver's buffers, and draws the frame
  counter into every image (readable back with :func:`frame_counter`).
- :class:`FakeViconSDK` behaves like the ``vicon_dssdk.ViconDataStream`` module: ``Client()``
  serves a scripted sequence of frames (with occlusions and repeated frame numbers) or, with
  ``forever=True``, an endless stream at ``rate_hz``.
- :class:`ListFrameSource` / :class:`ListPoseSource`: scripted FrameSource / PoseSource with
  given timestamps, for pairing tests.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Sequence

import cv2
import numpy as np

from lpguide.hardware.types import ScreenFrame, TrackerSample

# --------------------------------------------------------------------------------------------------
# Capture card


def draw_frame(k: int, width: int, height: int) -> np.ndarray:
    """A synthetic screen: a gradient, the counter ``k`` as text, and ``k`` coded in row 0."""
    img = np.empty((height, width, 3), np.uint8)
    img[..., 0] = (np.arange(width, dtype=np.uint16) * 255 // max(width - 1, 1))[None, :]
    img[..., 1] = (np.arange(height, dtype=np.uint16) * 255 // max(height - 1, 1))[:, None]
    img[..., 2] = k % 256
    cv2.putText(img, str(k), (2, height - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    img[0, :4, :] = np.frombuffer(int(k).to_bytes(4, "big"), np.uint8)[:, None]
    return img


def frame_counter(img: np.ndarray) -> int:
    """The counter :func:`draw_frame` coded into the image's first row."""
    return int.from_bytes(bytes(img[0, :4, 0].tolist()), "big")


class FakeVideoCapture:
    """A ``cv2.VideoCapture`` lookalike for a V4L2 capture card.

    Parameters
    ----------
    device, api
        As passed by :class:`~lpguide.hardware.uvc.UVCFrameSource`.
    devices : iterable, optional
        Devices that exist (default: any).
    sizes : sequence of (width, height)
        Sizes the card accepts; the first is its default.
    max_fps : float
        Highest rate the card accepts; the accepted rate is ``min(requested, max_fps)``.
    rate_hz : float, optional
        The rate frames are really produced at (default: the accepted rate).
    fail_after : int, optional
        ``grab()`` fails from this frame number on (cable pulled).
    buffersize_supported : bool
        Whether ``CAP_PROP_BUFFERSIZE`` can be set.
    queue_depth : int
        Frames the driver queues; older ones are dropped, the consumer gets the oldest queued.
    """

    def __init__(
        self,
        device,
        api=None,
        *,
        devices: Iterable | None = None,
        sizes: Sequence[tuple[int, int]] = ((64, 48),),
        max_fps: float = 1000.0,
        rate_hz: float | None = None,
        fail_after: int | None = None,
        buffersize_supported: bool = True,
        queue_depth: int = 4,
        log: list | None = None,
    ):
        self.device = device
        self.api = api
        self._opened = devices is None or device in set(devices)
        self.sizes = [tuple(s) for s in sizes]
        self.size = self.sizes[0]
        self.max_fps = float(max_fps)
        self.fps = min(30.0, self.max_fps)
        self.rate_hz = rate_hz
        self.fail_after = fail_after
        self.buffersize_supported = buffersize_supported
        self.buffersize = 4
        self.fourcc = 0
        self.queue_depth = queue_depth
        self.sets: list[tuple[int, float]] = []
        self.released = False
        self.n_grabbed = 0
        self._t0: float | None = None
        self._next = 0  # next camera frame number the driver will hand out
        self._current: int | None = None
        if log is not None:
            log.append(self)

    # VideoCapture API
    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return self._opened and not self.released

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            w = int(value)
            match = [s for s in self.sizes if s[0] == w]
            self.size = match[0] if match else self.size
            return bool(match)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            match = [s for s in self.sizes if s == (self.size[0], int(value))]
            return bool(match)
        if prop == cv2.CAP_PROP_FPS:
            self.fps = min(float(value), self.max_fps)
            return True
        if prop == cv2.CAP_PROP_FOURCC:
            self.fourcc = int(value)
            return True
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            if self.buffersize_supported:
                self.buffersize = int(value)
                return True
            return False
        return False

    def get(self, prop: int) -> float:
        return float(
            {
                cv2.CAP_PROP_FRAME_WIDTH: self.size[0],
                cv2.CAP_PROP_FRAME_HEIGHT: self.size[1],
                cv2.CAP_PROP_FPS: self.fps,
                cv2.CAP_PROP_FOURCC: self.fourcc,
                cv2.CAP_PROP_BUFFERSIZE: self.buffersize,
            }.get(prop, 0.0)
        )

    def grab(self) -> bool:
        if not self.isOpened():
            return False
        rate = self.rate_hz if self.rate_hz is not None else self.fps
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        produced = int((now - self._t0) * rate)  # frames 0 .. produced-1 exist
        oldest_kept = max(0, produced - self.queue_depth)
        k = max(self._next, oldest_kept)
        if k >= produced:  # wait for the camera to produce frame k
            time.sleep(max(0.0, self._t0 + (k + 1) / rate - now))
        if self.fail_after is not None and k >= self.fail_after:
            time.sleep(0.001)
            return False
        self._next = k + 1
        self._current = k
        self.n_grabbed += 1
        return True

    def retrieve(self):
        if self._current is None:
            return False, None
        return True, draw_frame(self._current, *self.size)

    def read(self):
        return self.retrieve() if self.grab() else (False, None)

    def release(self) -> None:
        self.released = True

    def latest_produced(self) -> int:
        """Camera frame number being produced right now (for staleness checks)."""
        rate = self.rate_hz if self.rate_hz is not None else self.fps
        return -1 if self._t0 is None else int((time.monotonic() - self._t0) * rate) - 1


def fake_capture_factory(**options) -> Callable[..., FakeVideoCapture]:
    """``capture_factory`` for UVCFrameSource making :class:`FakeVideoCapture` with options."""
    return functools.partial(FakeVideoCapture, **options)


# --------------------------------------------------------------------------------------------------
# Vicon DataStream SDK


class DataStreamException(Exception):
    """Like ``ViconDataStream.DataStreamException``."""


def marker_positions(k: int, n_markers: int = 3) -> np.ndarray:
    """Deterministic marker positions for tracker frame ``k``, mm: a slow drift of a triad."""
    base = np.array([[30.0, -40.0, 12.0], [-15.0, -52.0, 20.0], [2.0, -88.0, -14.0]])
    base = np.resize(base, (n_markers, 3))
    return base + np.array([0.5 * k, 0.1 * k, 1000.0])


def scripted_frames(
    n: int,
    markers: Sequence[str] = ("P1", "P2", "P3"),
    *,
    occluded: Iterable[tuple[int, str]] = (),
    repeats: Iterable[int] = (),
    latency_s: float = 0.004,
    first_number: int = 100,
) -> list[dict]:
    """A script for :class:`FakeViconSDK`: ``n`` distinct tracker frames.

    ``occluded``: (distinct frame i, marker) pairs reported occluded; ``repeats``: distinct frame
    indices that the server serves twice (the second time with the same frame number). Each entry
    is ``{"frame_number", "markers": {name: ((x, y, z), occluded)}, "latency_s"}``.
    """
    occ = set(occluded)
    rep = set(repeats)
    out = []
    for i in range(n):
        pos = marker_positions(i, len(markers))
        entry = {
            "frame_number": first_number + i,
            "markers": {
                name: ((0.0, 0.0, 0.0), True) if (i, name) in occ else (tuple(pos[j]), False)
                for j, name in enumerate(markers)
            },
            "latency_s": latency_s,
        }
        out.append(entry)
        if i in rep:
            out.append(entry)
    return out


class FakeViconClient:
    """``ViconDataStream.Client`` lookalike over a :class:`FakeViconSDK`'s script."""

    def __init__(self, sdk: FakeViconSDK):
        self._sdk = sdk
        self._connected = False
        self._marker_data = False
        self._i = -1
        self._current: dict | None = None
        self._t0: float | None = None
        sdk.clients.append(self)

    def Connect(self, host: str) -> None:  # noqa: N802 (the SDK's names)
        if host not in self._sdk.reachable_hosts:
            raise DataStreamException("Connect failed: server not reachable")
        self._connected = True

    def IsConnected(self) -> bool:  # noqa: N802
        return self._connected

    def Disconnect(self) -> None:  # noqa: N802
        self._connected = False

    def EnableMarkerData(self) -> None:  # noqa: N802
        self._marker_data = True

    def GetFrame(self) -> None:  # noqa: N802
        if not self._connected:
            raise DataStreamException("NotConnected")
        sdk = self._sdk
        if sdk.forever:
            now = time.monotonic()
            if self._t0 is None:
                self._t0 = now
            k = int((now - self._t0) * sdk.rate_hz)
            if self._current is not None and k <= self._current["k"]:
                time.sleep(max(0.0, self._t0 + (self._current["k"] + 1) / sdk.rate_hz - now))
                k = self._current["k"] + 1
            pos = marker_positions(k, len(sdk.markers))
            self._current = {
                "k": k,
                "frame_number": k,
                "markers": {n: (tuple(pos[j]), False) for j, n in enumerate(sdk.markers)},
                "latency_s": sdk.latency_s,
            }
            return
        if self._i + 1 >= len(sdk.script):
            raise DataStreamException("NoFrame")
        self._i += 1
        self._current = sdk.script[self._i]

    def GetFrameNumber(self) -> int:  # noqa: N802
        if self._current is None:
            raise DataStreamException("NoFrame")
        return self._current["frame_number"]

    def GetLatencyTotal(self) -> float:  # noqa: N802
        if self._current is None:
            raise DataStreamException("NoFrame")
        return self._current["latency_s"]

    def GetFrameRate(self) -> float:  # noqa: N802
        return self._sdk.rate_hz

    def GetMarkerGlobalTranslation(self, subject: str, marker: str):  # noqa: N802
        if not self._marker_data:
            raise DataStreamException("NoFrame: marker data not enabled")
        if self._current is None:
            raise DataStreamException("NoFrame")
        if subject != self._sdk.subject and subject not in self._sdk.other_subjects:
            raise DataStreamException("InvalidSubjectName")
        if marker not in self._current["markers"]:
            raise DataStreamException("InvalidMarkerName")
        return self._current["markers"][marker]


class FakeViconSDK:
    """A stand-in for the ``vicon_dssdk.ViconDataStream`` module (``sdk_module=`` argument)."""

    DataStreamException = DataStreamException

    def __init__(
        self,
        script: list[dict] | None = None,
        *,
        reachable_hosts: Iterable[str] = ("localhost:801",),
        subject: str = "Probe",
        markers: Sequence[str] = ("P1", "P2", "P3"),
        forever: bool = False,
        rate_hz: float = 100.0,
        latency_s: float = 0.004,
        other_subjects: Iterable[str] = (),
    ):
        self.other_subjects = set(other_subjects)  # e.g. a patient reference's subject
        self.script = list(script or [])
        self.reachable_hosts = set(reachable_hosts)
        self.subject = subject
        self.markers = tuple(markers)
        self.forever = forever
        self.rate_hz = float(rate_hz)
        self.latency_s = float(latency_s)
        self.clients: list[FakeViconClient] = []

    def Client(self) -> FakeViconClient:  # noqa: N802 (the SDK's name)
        return FakeViconClient(self)


# --------------------------------------------------------------------------------------------------
# Scripted sources with chosen timestamps


class ListFrameSource:
    """FrameSource serving frames at the given timestamps (images from :func:`draw_frame`)."""

    def __init__(self, times_s: Sequence[float], size: tuple[int, int] = (32, 24)):
        self.times_s = [float(t) for t in times_s]
        self.size = size
        self._i = 0
        self.closed = 0

    def read(self) -> ScreenFrame | None:
        if self._i >= len(self.times_s):
            return None
        f = ScreenFrame(draw_frame(self._i, *self.size), self.times_s[self._i], self._i)
        self._i += 1
        return f

    def describe(self) -> dict:
        return {"kind": "list", "size_px": list(self.size), "n_frames": len(self.times_s)}

    def close(self) -> None:
        self.closed += 1


class ListPoseSource:
    """PoseSource serving the given samples."""

    def __init__(self, samples: Sequence[TrackerSample]):
        self.samples = list(samples)
        self._i = 0
        self.n_read = 0

    def read(self) -> TrackerSample | None:
        if self._i >= len(self.samples):
            return None
        self._i += 1
        self.n_read += 1
        return self.samples[self._i - 1]

    def describe(self) -> dict:
        names = list(self.samples[0].marker_names) if self.samples else ["P1", "P2", "P3"]
        return {"kind": "list", "marker_names": names}

    def close(self) -> None:
        pass


def make_sample(
    frame_number: int,
    t_s: float,
    positions_mm,
    occluded=None,
    names: Sequence[str] = ("P1", "P2", "P3"),
    transforms: dict | None = None,
) -> TrackerSample:
    """A TrackerSample with NaN rows where occluded."""
    p = np.array(positions_mm, dtype=float).reshape(len(names), 3)
    occ = np.zeros(len(names), bool) if occluded is None else np.asarray(occluded, bool)
    p[occ] = np.nan
    return TrackerSample(frame_number, float(t_s), tuple(names), p, occ, transforms or {})
