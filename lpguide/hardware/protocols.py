"""The written contracts every frame and pose source keeps (rig, replay and twin alike).

``tests/test_source_contract.py`` holds each implementation to these rules.

FrameSource
    ``read()`` returns the next :class:`~lpguide.hardware.types.ScreenFrame` (blocking for live
    sources) or ``None`` at the end of the stream. Every frame of one source has the same shape
    (H, W, 3) and dtype uint8; ``index`` counts 0, 1, 2, ... over delivered frames; ``timestamp_s``
    strictly increases. A frame is never delivered twice. ``describe()`` returns a JSON-ready dict
    (kind, size in px, rate in Hz as requested and as read back, device or path).
PoseSource
    ``read()`` returns the next :class:`~lpguide.hardware.types.TrackerSample` in time order or
    ``None`` at the end. ``frame_number`` strictly increases; ``timestamp_s`` never decreases;
    ``marker_names`` is the same tuple for every sample; ``positions_mm`` is (M, 3) float64 in mm
    with NaN exactly in the rows where ``occluded`` is True (no sample is dropped for occlusion:
    an occluded marker is reported as occluded). ``describe()`` as above (kind, rate, markers).
Both
    ``close()`` releases the device or file and may be called twice. Missing hardware or SDKs
    raise :class:`~lpguide.errors.MissingDependencyError` or :class:`~lpguide.errors.LpguideError`
    at construction, with a one-line message saying what is missing.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from lpguide.hardware.types import ScreenFrame, TrackerSample


@runtime_checkable
class FrameSource(Protocol):
    """A source of screen frames (capture card, recorded dataset, PLUS file, the twin)."""

    def read(self) -> ScreenFrame | None: ...

    def describe(self) -> dict: ...

    def close(self) -> None: ...


@runtime_checkable
class PoseSource(Protocol):
    """A source of tracker samples (Vicon, recorded dataset, PLUS file, the twin)."""

    def read(self) -> TrackerSample | None: ...

    def describe(self) -> dict: ...

    def close(self) -> None: ...


def iter_frames(source: FrameSource) -> Iterator[ScreenFrame]:
    """Iterate a frame source to its end."""
    while (f := source.read()) is not None:
        yield f


def iter_samples(source: PoseSource) -> Iterator[TrackerSample]:
    """Iterate a pose source to its end."""
    while (s := source.read()) is not None:
        yield s
