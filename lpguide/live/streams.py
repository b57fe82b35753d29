"""The live session's inputs: each source read in its own thread, the newest frame kept, faults seen.

- :class:`FrameFeed` reads a :class:`~lpguide.hardware.protocols.FrameSource` and keeps only the
  newest frame (queue depth 1): a frame the pipeline has not taken when the next one arrives is
  dropped and counted, never queued.
- :class:`PoseFeed` reads a :class:`~lpguide.hardware.protocols.PoseSource` into a short history
  and pairs a frame with the newest sample at or before its time (the recorder's ``latest``
  rule, :mod:`lpguide.recorder`, the patient reference's markers averaged as it does).
- :class:`SourceClock`: a replay or the twin runs on its own clock; paced, each item is delivered
  when the wall clock reaches its time (scaled by ``speed``), as a live device would deliver it.

Both feeds report their health in one line (:meth:`FrameFeed.problem`, :meth:`PoseFeed.problem`):
a source that gave nothing for ``stall_s`` (0.5 s; or three of its usual intervals when it is
slower, as a 0.5 frames/s capture is) has stalled, unless a paced source is only waiting for its
next item's time; one that raised has failed (and
is opened again every ``retry_s`` seconds when a way to open it was given), one that returned
``None`` has ended. A frame that is not an image of the stream's size is dropped as garbage and
reported for ``stall_s`` seconds. Times: ``time.monotonic()`` seconds (wall), the sources' own
clock (data).
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lpguide.hardware.protocols import FrameSource, PoseSource
from lpguide.hardware.types import ScreenFrame, TrackerSample
from lpguide.recorder import average_markers

__all__ = ["FrameFeed", "LiveFrame", "PoseFeed", "SourceClock"]


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


class SourceClock:
    """Pacing of a replay or the twin: an item of source time ``t`` is due at wall time
    ``t0_wall + (t - t0) / speed + held``, where ``(t0, t0_wall)`` is the first item asked about
    and ``held`` the time the clock was held. Shared by the frame and pose feeds of one session,
    so the two stay in step.

    :meth:`hold` stops the source's time (the twin's operator waiting for the registration
    before the dynamic sweep, as a user waits); :meth:`release` lets it run on."""

    def __init__(self, speed: float = 1.0):
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.speed = float(speed)
        self._origin: tuple[float, float] | None = None
        self._held_s = 0.0
        self._hold_since: float | None = None
        self._lock = threading.Lock()

    def hold(self) -> None:
        with self._lock:
            if self._hold_since is None:
                self._hold_since = time.monotonic()

    def release(self) -> None:
        with self._lock:
            if self._hold_since is not None:
                self._held_s += time.monotonic() - self._hold_since
                self._hold_since = None

    @property
    def held(self) -> bool:
        return self._hold_since is not None

    def due(self, t_source: float, *, sets_origin: bool = True) -> float | None:
        """The wall time (monotonic s) at which the item of source time ``t_source`` is due
        (as things stand: a hold moves it later); None while the clock has no origin and
        ``sets_origin`` is False (the poses wait for the first frame)."""
        with self._lock:
            if self._origin is None:
                if not sets_origin:
                    return None
                self._origin = (float(t_source), time.monotonic())
            t0, w0 = self._origin
            held = self._held_s + (0.0 if self._hold_since is None else time.monotonic() - self._hold_since)
        return w0 + held + (float(t_source) - t0) / self.speed

    def wait(self, t_source: float, stop: threading.Event, *, sets_origin: bool = True,
             early_s: float = 0.0) -> float:
        """Sleep until the item is due (or ``stop`` is set); returns the wall time it was due.
        The first item waited for with ``sets_origin`` starts the clock. ``early_s``: an item
        due within this is delivered at once (a fast stream, e.g. a replayed tracker played at
        many times its pace, is then delivered in small batches rather than one wake-up each)."""
        while True:
            due = self.due(t_source, sets_origin=sets_origin)
            if due is None:
                if stop.wait(0.01):
                    return time.monotonic()
                continue
            delay = due - time.monotonic() - early_s
            if (delay <= 0 and not self.held) or stop.is_set():
                return due
            stop.wait(min(max(delay, 0.0), 0.05) if self.held else min(delay, 0.25))


@dataclass(frozen=True)
class LiveFrame:
    """A frame as the feed delivered it."""

    frame: ScreenFrame
    t_capture_wall: float  # when it was captured (live) or delivered (paced), monotonic s
    seq: int  # the feed's own count of delivered frames


class _Feed(ABC):
    """A source read in a thread, with its health (shared by the frame and pose feeds); each
    feed says what a bad item is (:meth:`_check`) and what delivering one means (:meth:`_deliver`)."""

    what = "source"
    sets_origin = True  # a paced source's first item starts the shared clock
    early_s = 0.0  # a paced item due within this is delivered at once

    def __init__(self, source, *, clock: SourceClock | None = None, stall_s: float = 0.5,
                 reopen: Callable[[], object] | None = None, retry_s: float = 1.0):
        self.source, self.clock = source, clock
        self.stall_s, self.retry_s, self.reopen = float(stall_s), float(retry_s), reopen
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"lpguide-{self.what}", daemon=True)
        self._t_last = time.monotonic()  # the last item (or the start), wall
        self._error = ""  # the source's last failure ('' when none)
        self._garbage: tuple[float, str] | None = None  # (wall, what was wrong) of the last bad item
        self._waiting = False  # a paced item is waiting for its time
        self._pending_t = -np.inf  # the source time of the last item read (delivered or waiting)
        self._changed = threading.Condition(self._lock)
        self.ended = False
        self.n_read = self.n_bad = self.n_reconnects = 0
        self._gaps: deque[float] = deque(maxlen=20)  # the last wall intervals between items

    @property
    def dead(self) -> bool:
        """The source failed and there is no way to open it again."""
        return bool(self._error) and self.reopen is None

    @property
    def started(self) -> bool:
        return self._thread.is_alive() or self._stop.is_set() or self.ended

    def start(self):
        self._t_last = time.monotonic()
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop reading and close the source (twice is fine)."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        try:
            self.source.close()
        except Exception:  # a source that fails to close must not stop the session's end
            pass

    @property
    def stall_after_s(self) -> float:
        """How long without an item is a stall: ``stall_s``, or three of the source's usual
        intervals when it is slower than that (a 0.5 frames/s capture is not stalled between
        its frames)."""
        gaps = sorted(self._gaps)
        return max(self.stall_s, 3.0 * gaps[len(gaps) // 2]) if gaps else self.stall_s

    def problem(self, now: float | None = None) -> str:
        """What is wrong with the source now, in one line ('' when it delivers)."""
        now = time.monotonic() if now is None else now
        stall_after = self.stall_after_s
        with self._lock:
            error, garbage, t_last, waiting = self._error, self._garbage, self._t_last, self._waiting
        if error:
            return f"{self.what} failed: {error}" + ("; reconnecting" if self.reopen else "")
        if self.ended:
            return f"{self.what} ended"
        if garbage is not None and now - garbage[0] < max(stall_after, 1.0):
            return f"{self.what} gave garbage: {garbage[1]}"
        if now - t_last > stall_after and not waiting:
            return f"{self.what} stalled: nothing for {now - t_last:.1f} s"
        return ""

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = self.source.read()
            except Exception as err:  # the device was lost, the SDK failed, the file broke
                with self._lock:
                    self._error = _one_line(err)
                if self.reopen is None:
                    return
                self._reconnect()
                continue
            if item is None:
                with self._lock:
                    self.ended = True
                    self._changed.notify_all()
                return
            self.n_read += 1
            with self._lock:
                self._pending_t = float(item.timestamp_s)  # read, not yet delivered
                self._changed.notify_all()
            waited = False
            if self.clock is not None:  # waiting for an item's time is not a stall
                waited = True
                with self._lock:
                    self._waiting = True
                self.clock.wait(item.timestamp_s, self._stop, sets_origin=self.sets_origin,
                                early_s=self.early_s)
                with self._lock:
                    self._waiting, self._t_last = False, max(self._t_last, time.monotonic() - 1e-3)
            if self._stop.is_set():
                return
            bad = self._check(item)
            now = time.monotonic()
            with self._lock:
                if bad:
                    self.n_bad += 1
                    self._garbage = (now, bad)
                    continue
                if not waited:  # a paced source's gaps are its schedule, not its health
                    self._gaps.append(now - self._t_last)
                self._t_last = now
            self._deliver(item, now)

    def _reconnect(self) -> None:
        while not self._stop.wait(self.retry_s):
            try:
                self.source.close()
            except Exception:
                pass
            try:
                self.source = self.reopen()
            except Exception as err:
                with self._lock:
                    self._error = _one_line(err)
                continue
            with self._lock:
                self._error, self._t_last = "", time.monotonic()
            self.n_reconnects += 1
            return

    @abstractmethod
    def _check(self, item) -> str:
        """What is wrong with ``item`` ('' when it can be delivered)."""

    @abstractmethod
    def _deliver(self, item, t_wall: float) -> None:
        """Hand a good ``item`` on (``t_wall``: when it arrived, monotonic s)."""


class FrameFeed(_Feed):
    """The newest frame of a :class:`~lpguide.hardware.protocols.FrameSource` (queue depth 1).

    ``shape``: the (H, W) every frame must have (default: the first frame's); ``clock``: pace a
    replay or the twin (their frames' ``timestamp_s`` on the source's clock); a live device's
    frames carry their capture time on ``time.monotonic()`` and are not paced."""

    what = "video source"

    def __init__(self, source: FrameSource, *, shape: tuple[int, int] | None = None, **kw):
        super().__init__(source, **kw)
        self.shape = shape
        self._newest: LiveFrame | None = None
        self._ready = threading.Condition(self._lock)
        self.n_delivered = self.n_dropped = 0

    def _check(self, f: ScreenFrame) -> str:
        img = getattr(f, "image", None)
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            what = "no image" if not isinstance(img, np.ndarray) else f"{img.dtype} array of shape {img.shape}"
            return f"frame {getattr(f, 'index', '?')} is {what}, not an (H, W, 3) uint8 image"
        if self.shape is None:
            self.shape = img.shape[:2]
        if img.shape[:2] != tuple(self.shape):
            return (f"frame {f.index} is {img.shape[1]}x{img.shape[0]} px, the stream's frames are "
                    f"{self.shape[1]}x{self.shape[0]}")
        return ""

    def _deliver(self, f: ScreenFrame, t_wall: float) -> None:
        # a live device stamps its frames on the monotonic clock: that is the capture time
        ts = float(f.timestamp_s)
        t_cap = ts if self.clock is None and t_wall - 10.0 < ts <= t_wall else t_wall
        with self._ready:
            if self._newest is not None:
                self.n_dropped += 1
            self.n_delivered += 1
            self._newest = LiveFrame(f, t_cap, self.n_delivered)
            self._ready.notify_all()

    def get(self, timeout: float) -> LiveFrame | None:
        """The newest frame not yet taken, waiting up to ``timeout`` s (None: none came)."""
        with self._ready:
            if self._newest is None:
                self._ready.wait(timeout)
            f, self._newest = self._newest, None
            return f


class PoseFeed(_Feed):
    """The tracker samples of a :class:`~lpguide.hardware.protocols.PoseSource`, the last
    ``keep_s`` seconds of them, for pairing (:meth:`pair`)."""

    what = "tracker"
    sets_origin = False  # the frames start the clock; samples before wait for it
    early_s = 0.002  # samples come in 2 ms batches (pairing never takes one later than the frame)

    def __init__(self, source: PoseSource, *, keep_s: float = 30.0, reference_markers=(),
                 reference_window_s: float = 0.5, **kw):
        super().__init__(source, **kw)
        self.keep_s = float(keep_s)
        self._recent: deque[TrackerSample] = deque()
        self.marker_names: tuple[str, ...] | None = None
        self.reference_markers = tuple(reference_markers)
        self.reference_window_s = float(reference_window_s) if self.reference_markers else 0.0

    def _check(self, s: TrackerSample) -> str:
        pos = np.asarray(getattr(s, "positions_mm", None), float)
        names = tuple(getattr(s, "marker_names", ()))
        if self.marker_names is None:
            self.marker_names = names
        if names != self.marker_names or pos.shape != (len(names), 3):
            return f"tracker frame {getattr(s, 'frame_number', '?')} has markers {names} of shape {pos.shape}"
        return ""

    def _deliver(self, s: TrackerSample, t_wall: float) -> None:
        with self._lock:
            self._recent.append(s)
            newest = s.timestamp_s
            while self._recent and self._recent[0].timestamp_s < newest - self.keep_s:
                self._recent.popleft()
            self._changed.notify_all()

    def _settled(self, t: float) -> bool:
        """Every sample at or before ``t`` is in: a later one was read, or the source ended
        (called with the lock held)."""
        if self.ended or self._error or time.monotonic() - self._t_last > self.stall_s:  # (lock held)
            return True  # nothing more will come soon: pair with what there is
        if self.clock is not None:  # paced: the item read next is already known
            return self._pending_t > t
        return bool(self._recent) and self._recent[-1].timestamp_s > t

    def pair(self, t_frame_s: float, max_wait_s: float | None = None) -> tuple[TrackerSample | None, float | None]:
        """The newest sample with ``timestamp_s <= t_frame_s`` and its time (the recorder's
        ``latest`` rule), the patient reference's markers averaged over ``reference_window_s``;
        ``(None, None)`` when there is none.

        As the recorder does, it waits until a sample later than the frame has been read (then
        no earlier one can still come), up to ``max_wait_s``: default 50 ms for a paced source
        (its next item is read ahead of its time, so this is at once unless the feed lags), 20 ms
        for a live tracker (its next sample comes within a period; a late tracker then pairs
        the frame with an older sample, which the pipeline's time check sees)."""
        wait = (0.05 if self.clock is not None else 0.02) if max_wait_s is None else float(max_wait_s)
        deadline = time.monotonic() + wait
        with self._lock:
            while not self._settled(t_frame_s):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
            recent = list(self._recent)
        sample = next((r for r in reversed(recent) if r.timestamp_s <= t_frame_s), None)
        if sample is None:
            return None, None
        if self.reference_window_s > 0 and self.marker_names:
            idx = [self.marker_names.index(r) for r in self.reference_markers if r in self.marker_names]
            if idx:
                sample = average_markers(sample, recent, idx, float(sample.timestamp_s),
                                         self.reference_window_s)
        return sample, float(sample.timestamp_s)
