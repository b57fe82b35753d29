"""Replay a PLUS sequence file (``.igs.mha``, ``.seq.nrrd``) as a frame source and a pose source.

The two sources read the same file independently and keep the contracts in
:mod:`lpguide.hardware.protocols`:

- :class:`PlusFrameSource` delivers each valid image as (H, W, 3) uint8 (gray replicated to
  three channels; colour images are converted RGB -> BGR), in PLUS's ``MF`` orientation (x toward
  the transducer's marked side, y deeper), which is what PLUS calibrations (``ImageToProbe``)
  assume. Timestamps are the file's, in seconds.
- :class:`PlusPoseSource` delivers one :class:`~lpguide.hardware.types.TrackerSample` per frame
  of the file (``frame_number`` = frame index), with no markers (M = 0) and
  ``transforms = {name: world_T_name}`` for every ``<Name>ToTracker`` transform of the file
  (PLUS's ``ProbeToTracker`` is ``tracker_T_probe``, and the tracker frame is ``world``), mm,
  all-NaN where the file says the transform is invalid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lpguide.errors import InputError
from lpguide.hardware.types import ScreenFrame, TrackerSample
from lpguide.plus.sequence import PlusSequence, read_plus_sequence, reorient_to_mf

__all__ = ["PlusFrameSource", "PlusPoseSource"]


def _load(path: str | Path) -> PlusSequence:
    seq = read_plus_sequence(path)
    if len(seq) == 0:
        raise InputError(seq.path or path, "the sequence has no frames")
    return seq


def _rate_hz(timestamps_s: np.ndarray) -> float | None:
    """Mean frame rate over the recording (Hz), or None for fewer than two frames."""
    if timestamps_s.size < 2 or timestamps_s[-1] <= timestamps_s[0]:
        return None
    return float((timestamps_s.size - 1) / (timestamps_s[-1] - timestamps_s[0]))


class PlusFrameSource:
    """Frames of a PLUS sequence file, as a :class:`~lpguide.hardware.protocols.FrameSource`.

    Frames whose ``ImageStatus`` is not ``OK`` are skipped (as PLUS does), so ``index`` counts
    the delivered frames 0, 1, 2...; ``file_index`` (in :meth:`describe`) maps them back.

    Parameters
    ----------
    path : str or Path
        The sequence file.

    Raises
    ------
    InputError
        Unreadable file, no valid frame, or image timestamps that do not strictly increase.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        seq = _load(self.path)
        keep = np.flatnonzero(seq.image_status)
        if keep.size == 0:
            raise InputError(self.path, "no frame has ImageStatus OK")
        ts = seq.timestamps_s[keep]
        bad = np.flatnonzero(np.diff(ts) <= 0)
        if bad.size:
            i = int(keep[bad[0] + 1])
            raise InputError(self.path, f"Seq_Frame{i:04d}_Timestamp does not increase "
                                        f"({ts[bad[0] + 1]!r} after {ts[bad[0]]!r})")
        imgs = reorient_to_mf(seq.images, seq.orientation)
        if imgs.dtype != np.uint8:
            raise InputError(self.path, f"images are {imgs.dtype}, a frame source needs uint8")
        if imgs.ndim == 4 and imgs.shape[3] not in (1, 3, 4):
            raise InputError(self.path, f"{imgs.shape[3]} channels per pixel are not supported")
        self._images = imgs
        self._keep = keep
        self._timestamps = ts
        self._orientation = seq.orientation
        self._next = 0
        self._closed = False

    def read(self) -> ScreenFrame | None:
        """The next valid frame ((H, W, 3) uint8, BGR), or None at the end or after close()."""
        if self._closed or self._next >= self._keep.size:
            return None
        k = self._next
        img = self._images[self._keep[k]]
        if img.ndim == 2:
            out = np.repeat(img[:, :, None], 3, axis=2)
        elif img.shape[2] == 1:
            out = np.repeat(img, 3, axis=2)
        else:  # PLUS stores RGB(A); OpenCV order is BGR
            out = np.ascontiguousarray(img[:, :, 2::-1])
        self._next += 1
        return ScreenFrame(image=out, timestamp_s=float(self._timestamps[k]), index=k)

    def describe(self) -> dict:
        """JSON-ready settings: kind, path, size_px [W, H], rate_hz, orientation, frame counts."""
        n, h, w = self._images.shape[:3]
        rate = _rate_hz(self._timestamps)
        return {
            "kind": "plus-replay",
            "path": str(self.path),
            "size_px": [int(w), int(h)],
            "requested_rate_hz": None,
            "actual_rate_hz": rate,
            "rate_hz": rate,
            "file_orientation": self._orientation,
            "delivered_orientation": "MF",
            "frames_in_file": int(n),
            "frames_valid": int(self._keep.size),
            "frames_delivered": int(self._next),
        }

    def close(self) -> None:
        """Release the frames (idempotent); read() returns None afterwards."""
        self._closed = True


class PlusPoseSource:
    """Tracking of a PLUS sequence file, as a :class:`~lpguide.hardware.protocols.PoseSource`.

    Parameters
    ----------
    path : str or Path
        The sequence file.
    marker_names : tuple of str
        Names reported in every sample. PLUS files hold rigid-body transforms, not markers,
        so the positions are all NaN and flagged occluded (default: no markers, M = 0).

    Raises
    ------
    InputError
        Unreadable file, or timestamps that decrease.
    """

    def __init__(self, path: str | Path, marker_names: tuple[str, ...] = ()) -> None:
        self.path = Path(path)
        seq = _load(self.path)
        bad = np.flatnonzero(np.diff(seq.timestamps_s) < 0)
        if bad.size:
            i = int(bad[0] + 1)
            raise InputError(self.path, f"Seq_Frame{i:04d}_Timestamp goes back in time")
        self._timestamps = seq.timestamps_s
        self._world_T = {
            name[: -len("ToTracker")]: T
            for name, T in seq.transforms.items()
            if name.endswith("ToTracker") and len(name) > len("ToTracker")
        }
        self.marker_names = tuple(marker_names)
        self._next = 0
        self._closed = False

    def read(self) -> TrackerSample | None:
        """The next sample (one per file frame), or None at the end or after close()."""
        if self._closed or self._next >= self._timestamps.size:
            return None
        i = self._next
        self._next += 1
        m = len(self.marker_names)
        return TrackerSample(
            frame_number=i,
            timestamp_s=float(self._timestamps[i]),
            marker_names=self.marker_names,
            positions_mm=np.full((m, 3), np.nan),
            occluded=np.ones(m, dtype=bool),
            transforms={name: T[i].copy() for name, T in self._world_T.items()},
        )

    def describe(self) -> dict:
        """JSON-ready settings: kind, path, rate_hz, marker_names, rigid bodies, sample counts."""
        rate = _rate_hz(self._timestamps)
        return {
            "kind": "plus-replay",
            "path": str(self.path),
            "requested_rate_hz": None,
            "actual_rate_hz": rate,
            "rate_hz": rate,
            "marker_names": list(self.marker_names),
            "rigid_bodies": sorted(self._world_T),
            "samples_in_file": int(self._timestamps.size),
            "samples_delivered": int(self._next),
        }

    def close(self) -> None:
        """Release the file's data (idempotent); read() returns None afterwards."""
        self._closed = True
