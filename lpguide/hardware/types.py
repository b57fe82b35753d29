"""What the sources deliver: screen frames and tracker samples (units and frames in the names)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ScreenFrame:
    """One captured frame.

    Attributes
    ----------
    image : (H, W, 3) uint8, BGR channel order (OpenCV's), the whole captured screen as the capture
        card delivers it (for the GE Logiq E9: the full monitor output; the B-mode region is cropped
        later by the pipeline). Replays of already-cropped data (PLUS files) deliver the B-mode
        image itself, still as (H, W, 3) uint8.
    timestamp_s : capture time, seconds, on the host's monotonic clock (``time.monotonic``) for
        live sources, or the recording's own clock for replays and the twin.
    index : the source's frame counter, starting at 0, +1 per delivered frame.
    """

    image: np.ndarray
    timestamp_s: float
    index: int


@dataclass(frozen=True)
class TrackerSample:
    """One tracker frame.

    Attributes
    ----------
    frame_number : the tracker's own frame number (Vicon ``GetFrameNumber``), increasing.
    timestamp_s : when the tracker measured it, seconds, on the same clock as the frames
        (receive time minus the reported latency for live sources).
    marker_names : names of the markers, fixed for a source (e.g. ``("P1", "P2", "P3")``).
    positions_mm : (M, 3) float64 marker positions in the ``world`` (tracker) frame, mm;
        NaN rows where occluded.
    occluded : (M,) bool.
    transforms : optional rigid bodies: name -> (4, 4) ``world_T_name`` (mm); all-NaN when the
        tracker reports it invalid. PLUS replays give e.g. ``{"Probe": ..., "Reference": ...}``.
    """

    frame_number: int
    timestamp_s: float
    marker_names: tuple[str, ...]
    positions_mm: np.ndarray
    occluded: np.ndarray
    transforms: dict[str, np.ndarray] = field(default_factory=dict)
