"""Bone-surface annotations of real B-mode frames, read and turned into per-column edges.

Real frames have no truth sidecar; the reference an edge detector is scored against there is a
person's annotation. An annotation file (JSON, format ``lpguide bone-surface annotation 1``; the
project's own is ``annotations/SpinePhantomFreehand.bone.json``, its procedure in
``annotations/README.md``) names the recording it was drawn on (path and SHA-256, so that it is
never applied to another file), and holds, per annotated frame, polylines in pixel coordinates
``(column u, row v)`` of the stored frame. Each polyline has a ``kind`` (``echo``: the proximal
boundary of a visible bone echo; ``shadow-apex``: no echo can be told from the tissue above, the
top of the bone's acoustic shadow) and a ``confidence`` (``clear`` or ``uncertain``).

:meth:`BoneAnnotation.rows` turns a frame's polylines into the per-column form the detectors
return (one fractional row per column, NaN where there is no bone), linearly interpolated between
the vertices, so that :func:`lpguide.imaging.scoring.edge_scores` scores a detector against it as
against the twin's truth. A frame listed with no polylines is a frame without bone; a frame not
listed is not annotated.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpguide.errors import InputError

__all__ = ["FORMAT", "KINDS", "CONFIDENCES", "Segment", "BoneAnnotation", "load_annotation"]

FORMAT = "lpguide bone-surface annotation 1"
KINDS = ("echo", "shadow-apex")
CONFIDENCES = ("clear", "uncertain")


@dataclass(frozen=True)
class Segment:
    """One annotated polyline: ``points`` (n, 2) float ``(u, v)`` px, columns increasing."""

    kind: str
    confidence: str
    points: np.ndarray


@dataclass(frozen=True)
class BoneAnnotation:
    """An annotation file: the recording it belongs to and the polylines of each annotated frame."""

    path: Path
    source_file: str  # relative to the shared data folder
    source_sha256: str
    image_size_px: tuple[int, int]  # (width, height)
    frames: dict[int, tuple[Segment, ...]]
    meta: dict

    @property
    def frame_indices(self) -> list[int]:
        return sorted(self.frames)

    def rows(self, frame: int, *, kinds: tuple[str, ...] = KINDS,
             confidences: tuple[str, ...] = CONFIDENCES) -> np.ndarray:
        """The annotated surface of ``frame`` per column, (W,) float rows, NaN where none.

        Only the polylines of the given ``kinds`` and ``confidences`` are drawn; where two
        overlap in a column, the shallower one is kept (the surface the beam meets first).
        """
        width = self.image_size_px[0]
        rows = np.full(width, np.nan)
        for seg in self.frames[frame]:
            if seg.kind not in kinds or seg.confidence not in confidences:
                continue
            u, v = seg.points[:, 0], seg.points[:, 1]
            cols = np.arange(int(np.ceil(u[0])), int(np.floor(u[-1])) + 1)
            vals = np.interp(cols, u, v)
            rows[cols] = np.fmin(rows[cols], vals)
        return rows


def _fail(path: Path, problem: str) -> InputError:
    return InputError(path, f"not a valid bone-surface annotation: {problem}")


def _segment(path: Path, frame: int, k: int, raw, size: tuple[int, int]) -> Segment:
    where = f"frame {frame} segment {k}"
    if not isinstance(raw, dict):
        raise _fail(path, f"{where} is not an object")
    kind, conf = raw.get("kind"), raw.get("confidence")
    if kind not in KINDS:
        raise _fail(path, f"{where} has kind {kind!r} (expected one of {', '.join(KINDS)})")
    if conf not in CONFIDENCES:
        raise _fail(path, f"{where} has confidence {conf!r} (expected one of "
                          f"{', '.join(CONFIDENCES)})")
    try:
        pts = np.asarray(raw.get("points"), float)
    except (TypeError, ValueError):
        raise _fail(path, f"{where} points are not numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise _fail(path, f"{where} needs at least two [u, v] points")
    if not np.isfinite(pts).all():
        raise _fail(path, f"{where} has a non-finite point")
    if np.any(np.diff(pts[:, 0]) <= 0):
        raise _fail(path, f"{where} columns must increase along the polyline (one row per column)")
    w, h = size
    if pts[:, 0].min() < 0 or pts[:, 0].max() > w - 1 or pts[:, 1].min() < 0 or pts[:, 1].max() > h - 1:
        raise _fail(path, f"{where} has a point outside the {w} x {h} image")
    return Segment(kind, conf, pts)


def load_annotation(path: str | Path) -> BoneAnnotation:
    """Read and check an annotation file; every problem is an :class:`InputError` naming it."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "no such annotation file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read it ({err.__class__.__name__})") from None
    except json.JSONDecodeError as err:
        raise _fail(path, f"not JSON (line {err.lineno}: {err.msg})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise _fail(path, f"its format is not {FORMAT!r}")
    src = doc.get("source")
    if not isinstance(src, dict) or not isinstance(src.get("file"), str) \
            or not isinstance(src.get("sha256"), str):
        raise _fail(path, "source.file and source.sha256 are required")
    try:
        w, h = (int(x) for x in src.get("image_size_px"))
    except (TypeError, ValueError):
        raise _fail(path, "source.image_size_px must be [width, height]") from None
    if w <= 0 or h <= 0:
        raise _fail(path, "source.image_size_px must be positive")
    frames: dict[int, tuple[Segment, ...]] = {}
    raw_frames = doc.get("frames")
    if not isinstance(raw_frames, list):
        raise _fail(path, "frames must be a list")
    for entry in raw_frames:
        if not isinstance(entry, dict) or not isinstance(entry.get("frame"), int) \
                or entry["frame"] < 0:
            raise _fail(path, "every frame needs a non-negative integer 'frame'")
        i = entry["frame"]
        if i in frames:
            raise _fail(path, f"frame {i} is listed twice")
        segs = entry.get("segments", [])
        if not isinstance(segs, list):
            raise _fail(path, f"frame {i} segments must be a list")
        frames[i] = tuple(_segment(path, i, k, s, (w, h)) for k, s in enumerate(segs))
    meta = {k: v for k, v in doc.items() if k not in ("frames",)}
    return BoneAnnotation(path, src["file"], src["sha256"].lower(), (w, h), frames, meta)
