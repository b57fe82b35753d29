"""The GE Logiq E9 screen, grabbed through a USB (UVC) capture card with OpenCV.

The capture card is a UVC device (``/dev/videoN`` on Linux, opened through V4L2). V4L2 queues
several buffers, so a consumer that reads slower than the card delivers would otherwise get
frames that are seconds old. :class:`UVCFrameSource` therefore runs a reader thread that grabs
every frame as it arrives, stamps it with ``time.monotonic()`` at grab time and keeps only the
newest; :meth:`UVCFrameSource.read` returns the newest frame not yet delivered.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from lpguide.errors import LpguideError
from lpguide.hardware.types import ScreenFrame

__all__ = ["UVCFrameSource"]

#: Consecutive failed grabs after which the reader thread declares the device lost.
_MAX_FAILED_GRABS = 50


def _fourcc_str(value: float) -> str:
    """Decode OpenCV's ``CAP_PROP_FOURCC`` float into its four characters ('' when unknown)."""
    code = int(value) if np.isfinite(value) else 0
    if code <= 0:
        return ""
    chars = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return chars if chars.isprintable() else ""


class UVCFrameSource:
    """Frame source for a UVC capture card (the GE Logiq E9's screen), newest frame only.

    Parameters
    ----------
    device : int or str
        OpenCV device index (``2`` for ``/dev/video2``) or a device path.
    width, height : int
        Requested capture size, pixels (the card's output of the console's monitor signal).
    fps : float
        Requested frame rate, Hz.
    backend : int, optional
        OpenCV capture API (``cv2.CAP_*``); default ``cv2.CAP_V4L2`` on Linux, ``cv2.CAP_ANY``
        elsewhere.
    capture_factory : callable
        ``capture_factory(device, backend)`` returns a ``cv2.VideoCapture``-like object (tests
        inject a fake).
    read_timeout_s : float
        How long :meth:`read` waits for a new frame before giving up, seconds.
    fourcc : str
        Requested pixel format; MJPG lets USB 2/3 cards reach 1080p at 30 Hz.

    Raises
    ------
    LpguideError
        The device does not exist or cannot be opened (one line naming the device).

    Notes
    -----
    The device may accept a different size or rate than requested; :meth:`describe` reports
    both, and the size of the frames actually delivered. Frames are (H, W, 3) uint8 BGR.
    """

    def __init__(
        self,
        device: int | str,
        width: int = 1920,
        height: int = 1080,
        fps: float = 30,
        *,
        backend: int | None = None,
        capture_factory: Callable[..., Any] = cv2.VideoCapture,
        read_timeout_s: float = 2.0,
        fourcc: str = "MJPG",
    ):
        self.device = device
        self._name = f"capture device {device}"
        if backend is None:
            backend = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
        self._backend = int(backend)
        self._requested = {"size_px": [int(width), int(height)], "rate_hz": float(fps)}
        self._requested_fourcc = fourcc
        self._read_timeout_s = float(read_timeout_s)

        try:
            cap = capture_factory(device, self._backend)
        except Exception as err:  # OpenCV raises cv2.error for some bad arguments
            raise LpguideError(f"{self._name}: cannot open ({_one_line(err)})") from None
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise LpguideError(
                f"{self._name}: cannot open (no such device, busy in another program, "
                "or no permission; check `v4l2-ctl --list-devices`)"
            )
        self._cap = cap
        if fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        cap.set(cv2.CAP_PROP_FPS, float(fps))
        self._buffersize_supported = bool(cap.set(cv2.CAP_PROP_BUFFERSIZE, 1))
        self._actual = {
            "size_px": [
                _int_prop(cap, cv2.CAP_PROP_FRAME_WIDTH),
                _int_prop(cap, cv2.CAP_PROP_FRAME_HEIGHT),
            ],
            "rate_hz": float(cap.get(cv2.CAP_PROP_FPS)),
            "fourcc": _fourcc_str(cap.get(cv2.CAP_PROP_FOURCC)),
            "buffer_size": _int_prop(cap, cv2.CAP_PROP_BUFFERSIZE),
        }

        self._cond = threading.Condition()
        self._latest: tuple[np.ndarray, float, int] | None = None  # image, time_s, grab number
        self._grabbed = 0
        self._delivered_grab = -1
        self._n_delivered = 0
        self._last_time_s = -np.inf
        self._frame_shape: tuple[int, ...] | None = None
        self._error: str | None = None
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(
            target=self._reader, name=f"uvc-reader-{device}", daemon=True
        )
        self._thread.start()

    # ---- reader thread

    def _reader(self) -> None:
        try:
            self._read_loop()
        finally:  # released here, never while a grab may still be running in this thread
            self._cap.release()

    def _read_loop(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                ok = self._cap.grab()
                t = time.monotonic()
                img = self._cap.retrieve()[1] if ok else None
            except Exception as err:  # a driver error ends the stream
                self._fail(f"{self._name}: capture failed ({_one_line(err)})")
                return
            if img is None or getattr(img, "size", 0) == 0:
                failures += 1
                if failures >= _MAX_FAILED_GRABS:
                    self._fail(
                        f"{self._name}: stopped delivering frames "
                        f"({failures} failed grabs; unplugged or no signal?)"
                    )
                    return
                time.sleep(0.005)
                continue
            failures = 0
            img = _as_bgr(img)
            with self._cond:
                self._latest = (img, t, self._grabbed)
                self._grabbed += 1
                self._cond.notify_all()

    def _fail(self, message: str) -> None:
        with self._cond:
            self._error = message
            self._cond.notify_all()

    # ---- FrameSource

    def read(self) -> ScreenFrame:
        """Wait for the newest frame not yet delivered and return it.

        Returns
        -------
        ScreenFrame
            (H, W, 3) uint8 BGR screen image, ``timestamp_s`` = ``time.monotonic()`` when the
            frame was grabbed, ``index`` = number of frames delivered before it. Frames that
            arrived while the caller was busy are skipped (only the newest is kept).

        Raises
        ------
        LpguideError
            No new frame within ``read_timeout_s``, the device stopped delivering, or the source
            is closed.
        """
        if self._closed:
            raise LpguideError(f"{self._name}: read after close")
        with self._cond:
            ready = self._cond.wait_for(
                lambda: (
                    (self._latest is not None and self._latest[2] > self._delivered_grab)
                    or self._error is not None
                ),
                timeout=self._read_timeout_s,
            )
            if self._latest is not None and self._latest[2] > self._delivered_grab:
                img, t, grab = self._latest
            elif self._error is not None:
                raise LpguideError(self._error)
            else:
                assert not ready
                raise LpguideError(
                    f"{self._name}: no new frame within {self._read_timeout_s:g} s "
                    "(no signal from the console?)"
                )
            self._delivered_grab = grab
        if self._frame_shape is None:
            self._frame_shape = img.shape
        elif img.shape != self._frame_shape:
            raise LpguideError(
                f"{self._name}: frame size changed from {self._frame_shape[1]}x"
                f"{self._frame_shape[0]} to {img.shape[1]}x{img.shape[0]} px mid-stream"
            )
        if t <= self._last_time_s:  # identical clock readings: keep timestamps strictly increasing
            t = float(np.nextafter(self._last_time_s, np.inf))
        self._last_time_s = t
        frame = ScreenFrame(image=img, timestamp_s=float(t), index=self._n_delivered)
        self._n_delivered += 1
        return frame

    def describe(self) -> dict:
        """Settings as requested and as the device accepted them (JSON-ready).

        Keys: ``kind`` ("uvc"), ``device``, ``backend``, ``requested_size_px`` /
        ``actual_size_px`` ([width, height], px; actual as read back, 0 if the driver does not
        say), ``frame_size_px`` (of the frames delivered so far, or None), ``requested_rate_hz`` /
        ``actual_rate_hz`` (Hz), ``requested_fourcc`` / ``actual_fourcc``, ``buffer_size``,
        ``buffer_size_supported``, ``frames_delivered``, ``frames_grabbed``.
        """
        shape = self._frame_shape
        return {
            "kind": "uvc",
            "device": self.device,
            "backend": self._backend_name(),
            "requested_size_px": list(self._requested["size_px"]),
            "actual_size_px": list(self._actual["size_px"]),
            "frame_size_px": None if shape is None else [int(shape[1]), int(shape[0])],
            "requested_rate_hz": self._requested["rate_hz"],
            "actual_rate_hz": self._actual["rate_hz"],
            "requested_fourcc": self._requested_fourcc,
            "actual_fourcc": self._actual["fourcc"],
            "buffer_size": self._actual["buffer_size"],
            "buffer_size_supported": self._buffersize_supported,
            "frames_delivered": self._n_delivered,
            "frames_grabbed": self._grabbed,
        }

    def _backend_name(self) -> str:
        if self._backend == cv2.CAP_ANY:
            return "ANY"
        try:
            return str(cv2.videoio_registry.getBackendName(self._backend))
        except cv2.error:
            return str(self._backend)

    def close(self) -> None:
        """Stop the reader thread and release the device; safe to call twice.

        Waits up to 1 s for the reader thread's current grab to return.
        """
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        # The reader thread releases the device when its current grab returns; a device that
        # hangs in grab is left to it (daemon thread) rather than released under its feet.
        self._thread.join(timeout=1.0)

    def __enter__(self) -> UVCFrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def _int_prop(cap: Any, prop: int) -> int:
    """A capture property as an int (0 when the driver reports nothing usable)."""
    v = float(cap.get(prop))
    return int(v) if np.isfinite(v) else 0


def _as_bgr(img: np.ndarray) -> np.ndarray:
    """Frames as (H, W, 3) uint8 BGR (some cards deliver grey or BGRA)."""
    img = np.asarray(img)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text or type(err).__name__
