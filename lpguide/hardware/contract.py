"""Executable form of the source contracts in :mod:`lpguide.hardware.protocols`.

``check_frame_source`` and ``check_pose_source`` read a few items from a freshly made source and
raise :class:`ContractViolation` (an ``AssertionError``, so pytest shows it as a failure) naming
the first rule broken. Every implementation (rig, replay, twin) is held to them in
``tests/test_source_contract.py``. They do not rely on ``assert`` statements, so they also work
under ``python -O``.
"""

from __future__ import annotations

import json

import numpy as np

from lpguide.hardware.protocols import FrameSource, PoseSource
from lpguide.hardware.types import ScreenFrame, TrackerSample

__all__ = ["ContractViolation", "check_frame_source", "check_pose_source"]


class ContractViolation(AssertionError):
    """A source broke its written contract; the message names the source kind and the rule."""


def _require(ok: bool, who: str, rule: str) -> None:
    if not ok:
        raise ContractViolation(f"{who}: {rule}")


def _check_describe(src: object, who: str) -> dict:
    d = src.describe()  # type: ignore[attr-defined]
    _require(isinstance(d, dict), who, f"describe() must return a dict, got {type(d).__name__}")
    try:
        json.dumps(d, allow_nan=True)
    except (TypeError, ValueError) as err:
        raise ContractViolation(f"{who}: describe() is not JSON-ready ({err})") from None
    _require(isinstance(d.get("kind"), str) and d["kind"], who, "describe() needs a 'kind' string")
    return d


def check_frame_source(src: FrameSource, n: int = 5, *, close: bool = True) -> list[ScreenFrame]:
    """Read up to ``n`` frames from a fresh ``src`` and check the FrameSource contract.

    Checks: the Protocol's methods exist; ``describe()`` is a JSON-ready dict with ``kind``;
    every frame is a ScreenFrame with a (H, W, 3) uint8 image of one shape for the whole stream,
    not sharing memory with an earlier frame; ``index`` is 0, 1, 2, ...; ``timestamp_s`` is a
    finite float that strictly increases; after ``None`` (end), ``read()`` keeps returning
    ``None``; ``close()`` may be called twice.

    Parameters
    ----------
    src : FrameSource
        A freshly constructed source (nothing read yet).
    n : int
        Frames to read; a finite source may end earlier (at least one frame is required).
    close : bool
        Close the source (twice) at the end.

    Returns
    -------
    list of ScreenFrame
        The frames read, for further checks by the caller.
    """
    who = f"frame source {type(src).__name__}"
    _require(isinstance(src, FrameSource), who, "lacks read/describe/close")
    _check_describe(src, who)
    frames: list[ScreenFrame] = []
    ended = False
    for _ in range(n):
        f = src.read()
        if f is None:
            ended = True
            break
        k = len(frames)
        _require(isinstance(f, ScreenFrame), who, f"read() returned {type(f).__name__}")
        img = f.image
        _require(isinstance(img, np.ndarray), who, f"frame {k}: image is not an ndarray")
        _require(img.dtype == np.uint8, who, f"frame {k}: dtype {img.dtype}, expected uint8")
        _require(
            img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 0 and img.shape[1] > 0,
            who,
            f"frame {k}: shape {img.shape}, expected (H, W, 3)",
        )
        _require(
            isinstance(f.index, (int, np.integer)) and f.index == k,
            who,
            f"frame {k}: index {f.index}, expected {k}",
        )
        _require(
            isinstance(f.timestamp_s, (float, np.floating)) and np.isfinite(f.timestamp_s),
            who,
            f"frame {k}: timestamp_s {f.timestamp_s!r} is not a finite float",
        )
        if frames:
            prev = frames[-1]
            _require(
                img.shape == frames[0].image.shape,
                who,
                f"frame {k}: shape {img.shape} differs from frame 0's {frames[0].image.shape}",
            )
            _require(
                f.timestamp_s > prev.timestamp_s,
                who,
                f"frame {k}: timestamp {f.timestamp_s!r} does not increase "
                f"(previous {prev.timestamp_s!r})",
            )
            _require(
                not any(np.shares_memory(img, p.image) for p in frames),
                who,
                f"frame {k}: image shares memory with an earlier frame (buffer reused)",
            )
        frames.append(f)
    _require(len(frames) > 0, who, "delivered no frame")
    if ended:
        _require(src.read() is None, who, "read() after the end must return None again")
    _check_describe(src, who)
    if close:
        src.close()
        src.close()
    return frames


def check_pose_source(src: PoseSource, n: int = 5, *, close: bool = True) -> list[TrackerSample]:
    """Read up to ``n`` samples from a fresh ``src`` and check the PoseSource contract.

    Checks: the Protocol's methods exist; ``describe()`` is a JSON-ready dict with ``kind`` and
    ``marker_names`` (list of str, equal to the samples'; may be empty for a source that
    gives only ``transforms``, e.g. a PLUS replay); every sample is a TrackerSample with
    int ``frame_number`` strictly increasing, finite ``timestamp_s`` never decreasing, the same
    ``marker_names`` tuple, ``positions_mm`` (M, 3) float64 NaN exactly in the rows where
    ``occluded`` (M,) bool is True and finite elsewhere, and ``transforms`` a dict of (4, 4)
    arrays; after ``None``, ``read()`` keeps returning ``None``; ``close()`` may be called twice.

    Parameters
    ----------
    src : PoseSource
        A freshly constructed source.
    n : int
        Samples to read; a finite source may end earlier (at least one is required).
    close : bool
        Close the source (twice) at the end.

    Returns
    -------
    list of TrackerSample
    """
    who = f"pose source {type(src).__name__}"
    _require(isinstance(src, PoseSource), who, "lacks read/describe/close")
    d = _check_describe(src, who)
    names = d.get("marker_names")
    _require(
        isinstance(names, list) and all(isinstance(x, str) for x in names),
        who,
        "describe() needs 'marker_names', a list of str (empty for a transforms-only source)",
    )
    samples: list[TrackerSample] = []
    ended = False
    for _ in range(n):
        s = src.read()
        if s is None:
            ended = True
            break
        k = len(samples)
        _require(isinstance(s, TrackerSample), who, f"read() returned {type(s).__name__}")
        _require(
            isinstance(s.marker_names, tuple) and list(s.marker_names) == names,
            who,
            f"sample {k}: marker_names {s.marker_names!r} differ from describe()'s {names}",
        )
        m = len(names)
        p, occ = s.positions_mm, s.occluded
        _require(
            isinstance(p, np.ndarray) and p.shape == (m, 3) and p.dtype == np.float64,
            who,
            f"sample {k}: positions_mm must be ({m}, 3) float64",
        )
        _require(
            isinstance(occ, np.ndarray) and occ.shape == (m,) and occ.dtype == bool,
            who,
            f"sample {k}: occluded must be ({m},) bool",
        )
        nan_rows = np.isnan(p)
        _require(bool(np.all(nan_rows[occ])), who, f"sample {k}: occluded rows must be NaN")
        _require(
            bool(np.all(np.isfinite(p[~occ]))),
            who,
            f"sample {k}: visible rows must be finite (NaN only where occluded)",
        )
        _require(
            isinstance(s.frame_number, (int, np.integer)),
            who,
            f"sample {k}: frame_number is not an int",
        )
        _require(
            isinstance(s.timestamp_s, (float, np.floating)) and np.isfinite(s.timestamp_s),
            who,
            f"sample {k}: timestamp_s {s.timestamp_s!r} is not a finite float",
        )
        _require(
            isinstance(s.transforms, dict)
            and all(np.shape(T) == (4, 4) for T in s.transforms.values()),
            who,
            f"sample {k}: transforms must map names to (4, 4) arrays",
        )
        if samples:
            prev = samples[-1]
            _require(
                s.frame_number > prev.frame_number,
                who,
                f"sample {k}: frame_number {s.frame_number} does not increase "
                f"(previous {prev.frame_number})",
            )
            _require(
                s.timestamp_s >= prev.timestamp_s,
                who,
                f"sample {k}: timestamp {s.timestamp_s!r} goes back "
                f"(previous {prev.timestamp_s!r})",
            )
        samples.append(s)
    _require(len(samples) > 0, who, "delivered no sample")
    if ended:
        _require(src.read() is None, who, "read() after the end must return None again")
    _check_describe(src, who)
    if close:
        src.close()
        src.close()
    return samples
