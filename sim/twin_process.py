"""The twin's console and capture card in a process of their own, for live sessions.

On the rig the ultrasound console is another machine and the capture card a device: the frames
cost the pipeline's process nothing but their copy. The twin rendering in a thread of that
process is not like that: its physics took 11 ms a frame, most of it holding Python's GIL, and
at 30 frames/s it doubled the per-frame step's time in ``lpguide live`` (``lpguide bench --only
live``). :class:`TwinFrameProcess` renders the frames in a child process instead, a few ahead
of the reader (the twin's trajectory is known in advance, as a console's screen exists before
the card grabs it), into shared memory; :meth:`~TwinFrameProcess.read` copies the next one out.

The child builds the scenario's run again (:func:`sim.session.build_sim_run`: the same seeds,
so the same frames as the in-process source, bit for bit; tests compare them) and keeps no
per-frame truth (a live session never scores against it, and an hour of it would not fit in
memory).

The child is started with multiprocessing's ``spawn`` (the parent has threads, which ``fork``
would copy half-held): a script that makes a :class:`TwinFrameProcess` itself must keep its own
work under ``if __name__ == "__main__":``, as multiprocessing asks (``lpguide live`` and
notebooks need nothing).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from multiprocessing import shared_memory

import numpy as np

from lpguide.hardware.types import ScreenFrame

__all__ = ["TwinFrameProcess"]

_AHEAD = 3  # frames rendered ahead of the reader (shared-memory slots)


def _child(scenario: dict, shm_name: str, shape: tuple, free, ready) -> None:  # pragma: no cover - child
    """Render every frame of the scenario's run into the slots, in order: (slot, index, time)
    on ``ready`` per frame, None at the end, ("error", text) if it fails."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it closes us
    shm = None
    try:
        from sim.session import build_sim_run

        run = build_sim_run(scenario, show_progress=False)
        src = run.frames
        src.keep_truth = False
        shm = shared_memory.SharedMemory(name=shm_name)  # the parent made it and unlinks it
        slots = np.ndarray((_AHEAD, *shape), np.uint8, buffer=shm.buf)
        while True:
            f = src.read()
            if f is None:
                ready.put(None)
                return
            if f.image.shape != shape:
                raise RuntimeError(f"frame {f.index}: {f.image.shape}, the stream is {shape}")
            slot = _free_slot(free)
            if slot is None:  # the reader closed, or is gone
                return
            slots[slot] = f.image
            ready.put((slot, int(f.index), float(f.timestamp_s)))
    except Exception as err:  # the reader reports it (the live status: "video source failed")
        ready.put(("error", " ".join(f"{type(err).__name__}: {err}".split())))
    finally:
        if shm is not None:
            shm.close()


def _free_slot(free) -> int | None:  # pragma: no cover - child
    """The next slot the reader has released; None when it closed or its process is gone."""
    while True:
        try:
            return free.get(timeout=1.0)
        except queue.Empty:
            parent = mp.parent_process()
            if parent is not None and not parent.is_alive():
                return None


class TwinFrameProcess:
    """A :class:`~lpguide.hardware.protocols.FrameSource` giving ``source``'s frames, rendered by
    a child process (module docstring). ``source``: the twin's in-process frame source
    (:class:`sim.session.SimFrameSource`) of ``scenario`` (validated), for what it describes;
    its frames are never read here."""

    def __init__(self, scenario: dict, source, *, start_timeout_s: float = 300.0):
        self.source = source
        self.calibration = source.calibration
        W, H = source.layout.screen_size_px
        self.shape = (int(H), int(W), 3)
        self._timeout = float(start_timeout_s)
        self._shm = shared_memory.SharedMemory(create=True, size=_AHEAD * int(np.prod(self.shape)))
        self._slots = np.ndarray((_AHEAD, *self.shape), np.uint8, buffer=self._shm.buf)
        ctx = mp.get_context("spawn")  # the parent has threads (feeds, servers): never fork it
        self._free, self._ready = ctx.Queue(), ctx.Queue()
        for k in range(_AHEAD):
            self._free.put(k)
        self._proc = ctx.Process(target=_child, args=(scenario, self._shm.name, self.shape, self._free, self._ready),
                                 name="lpguide-twin", daemon=True)
        self._proc.start()
        self._done = self._closed = self._started = False

    def read(self) -> ScreenFrame | None:
        if self._done or self._closed:
            return None
        while True:  # the first frame waits for the child to build the run
            try:
                item = self._ready.get(timeout=1.0 if self._started else self._timeout)
                break
            except queue.Empty:
                if not self._proc.is_alive():
                    self._done = True
                    raise RuntimeError(f"the twin's process ended (exit code {self._proc.exitcode})") from None
                if not self._started:
                    self._done = True
                    raise RuntimeError(f"the twin's process gave no frame in {self._timeout:g} s") from None
        self._started = True
        if item is None:
            self._done = True
            return None
        if item[0] == "error":
            self._done = True
            raise RuntimeError(f"the twin's process failed: {item[1]}")
        slot, index, t = item
        image = self._slots[slot].copy()
        self._free.put(slot)
        return ScreenFrame(image=image, timestamp_s=t, index=index)

    def describe(self) -> dict:
        return {**self.source.describe(), "process": "rendered in a child process (sim.twin_process)"}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._free.put(None)
        except (OSError, ValueError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._slots = None
        self._shm.close()
        self._shm.unlink()
        self.source.close()
