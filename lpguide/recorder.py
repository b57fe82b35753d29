"""Record a tracked-ultrasound session: frames and poses merged by time into a dataset.

Pairing rules (how a frame gets its pose):

- ``"latest"`` (the thesis' rule): the newest tracker sample whose timestamp is <= the frame's.
- ``"interpolate"``: each marker linearly interpolated at the frame's time between the two
  samples that bracket it (occluded if it is occluded in either); rigid-body ``transforms``, if
  the source gives them, by slerp of the rotation and lerp of the translation. A frame after the
  last sample of an ended pose stream falls back to "latest".

Frames that come before the first tracker sample are recorded with no pose (all markers
occluded) and counted in the summary.
"""

from __future__ import annotations

import datetime as _dt
import platform
import sys
import time
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lpguide.dataset import DatasetWriter, open_dataset
from lpguide.errors import LpguideError, UsageError
from lpguide.hardware.protocols import FrameSource, PoseSource
from lpguide.hardware.types import ScreenFrame, TrackerSample

__all__ = [
    "PAIRING_RULES",
    "average_markers",
    "format_inspection",
    "inspect_dataset",
    "inspect_plus",
    "interpolate_sample",
    "record",
    "software_versions",
]

PAIRING_RULES = {
    "latest": "the newest tracker sample with timestamp <= the frame's timestamp (thesis rule)",
    "interpolate": "markers linearly interpolated at the frame's timestamp between the bracketing "
    "tracker samples (occluded if occluded in either); transforms by slerp + lerp",
}


def software_versions() -> dict[str, str]:
    """Versions of Python, lpguide and the libraries that shape the recording."""
    import cv2

    import lpguide

    return {
        "lpguide": lpguide.__version__,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "platform": platform.platform(),
    }


# --------------------------------------------------------------------------------------------------
# Interpolation


def _interp_transform(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Rigid ``a`` -> ``b`` at fraction ``w``: slerp of the rotation, lerp of the translation."""
    from scipy.spatial.transform import Rotation, Slerp

    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return np.full((4, 4), np.nan)
    rots = Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0]
    out[:3, 3] = (1.0 - w) * a[:3, 3] + w * b[:3, 3]
    return out


def interpolate_sample(a: TrackerSample, b: TrackerSample, t_s: float) -> TrackerSample:
    """The pose at time ``t_s`` between samples ``a`` and ``b`` (``a.timestamp_s <= t_s <=
    b.timestamp_s``).

    Markers are lerped (occluded if occluded in either sample); transforms present in both are
    slerped/lerped (all-NaN if either is invalid). ``frame_number`` is ``a``'s and
    ``timestamp_s`` is ``t_s``.
    """
    span = b.timestamp_s - a.timestamp_s
    w = 0.0 if span <= 0 else float(np.clip((t_s - a.timestamp_s) / span, 0.0, 1.0))
    occ = np.asarray(a.occluded, bool) | np.asarray(b.occluded, bool)
    pos = (1.0 - w) * np.asarray(a.positions_mm, float) + w * np.asarray(b.positions_mm, float)
    pos[occ] = np.nan
    transforms = {
        name: _interp_transform(Ta, b.transforms[name], w)
        for name, Ta in a.transforms.items()
        if name in b.transforms
    }
    return TrackerSample(
        frame_number=a.frame_number,
        timestamp_s=float(t_s),
        marker_names=a.marker_names,
        positions_mm=pos,
        occluded=occ,
        transforms=transforms,
    )


# --------------------------------------------------------------------------------------------------
# Recording


class _PoseMerger:
    """Pulls pose samples until one is later than the frame; keeps the bracketing pair."""

    def __init__(self, poses: PoseSource, first: TrackerSample | None, keep_s: float = 0.0):
        self._poses = poses
        self.prev: TrackerSample | None = None  # newest sample with t <= frame time
        self.next: TrackerSample | None = first  # first sample with t > frame time (if pulled)
        self.done = first is None
        self.n_read = 0 if first is None else 1
        self.keep_s = float(keep_s)  # the samples of the last keep_s seconds are kept in recent
        self.recent: deque[TrackerSample] = deque()

    def advance_to(self, t_s: float) -> None:
        while True:
            if self.next is None and not self.done:
                self.next = self._poses.read()
                if self.next is None:
                    self.done = True
                else:
                    self.n_read += 1
            if self.next is not None and self.next.timestamp_s <= t_s:
                self.prev, self.next = self.next, None
                if self.keep_s > 0:
                    self.recent.append(self.prev)
                    while self.recent and self.recent[0].timestamp_s < self.prev.timestamp_s - self.keep_s:
                        self.recent.popleft()
                continue
            return

    def averaged(self, sample: TrackerSample, idx: list[int], t_s: float) -> TrackerSample:
        """:func:`average_markers` over the samples kept (the last ``keep_s`` seconds)."""
        return average_markers(sample, self.recent, idx, t_s, self.keep_s)


def average_markers(sample: TrackerSample, recent, idx: list[int], t_s: float, keep_s: float) -> TrackerSample:
    """``sample`` with the markers ``idx`` replaced by their mean over the samples of ``recent``
    in the last ``keep_s`` seconds up to ``t_s`` (each marker over the samples that saw it;
    occluded when none did): the patient reference's markers, as :func:`record` and a live
    session (:mod:`lpguide.live`) pair them."""
    win = [r for r in recent if t_s - keep_s <= r.timestamp_s <= t_s] or [sample]
    pos = np.array(sample.positions_mm, float)
    occ = np.array(sample.occluded, bool)
    stack = np.stack([np.asarray(r.positions_mm, float)[idx] for r in win])
    seen = ~np.stack([np.asarray(r.occluded, bool)[idx] for r in win]) & np.isfinite(stack).all(axis=2)
    n = seen.sum(axis=0)
    mean = np.where(seen[..., None], stack, 0.0).sum(axis=0) / np.maximum(n, 1)[:, None]
    pos[idx] = np.where((n > 0)[:, None], mean, np.nan)
    occ[idx] = n == 0
    return TrackerSample(frame_number=sample.frame_number, timestamp_s=sample.timestamp_s,
                         marker_names=sample.marker_names, positions_mm=pos, occluded=occ,
                         transforms=sample.transforms)


def _session_dict(
    frames: FrameSource,
    poses: PoseSource,
    marker_names: tuple[str, ...],
    pairing: str,
    session: Mapping[str, Any] | None,
) -> dict:
    d: dict[str, Any] = {
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "clock": "time.monotonic() of the recording host, s (live); the source's clock (replay)",
        "units": {"length": "mm", "time": "s"},
        "frames_of_reference": {"positions": "world (tracker)"},
        "marker_names": list(marker_names),
        "pairing": {"rule": pairing, "description": PAIRING_RULES[pairing]},
        "sources": {"frames": frames.describe(), "poses": poses.describe()},
        "software": software_versions(),
        "settings": {},
        "calibration": None,
    }
    ref = d["sources"]["poses"].get("reference_markers")
    if ref:  # a patient reference among the markers (lpguide.integrity.reference)
        d["reference_markers"] = list(ref)
    for k, v in (session or {}).items():
        if k == "calibration" and hasattr(v, "to_dict"):
            v = v.to_dict()
        d[k] = v
    return d


def record(
    frames: FrameSource,
    poses: PoseSource,
    out: str | Path,
    *,
    pairing: str = "latest",
    max_frames: int | None = None,
    session: Mapping[str, Any] | None = None,
    png_compression: int = 1,
    fsync: bool = True,
    encode_workers: int = 0,
    reference_window_s: float = 0.5,
) -> dict:
    """Record frames and their poses into a new dataset folder.

    Frames are read one by one; for each, pose samples are pulled until one is later than the
    frame, and the frame is paired by ``pairing`` (see the module docstring). Each frame is
    committed (PNG + CSV row) before the next is read. The sources are not closed.

    Parameters
    ----------
    frames : FrameSource
    poses : PoseSource
    out : str or Path
        New dataset folder (must not already hold a dataset).
    pairing : {"latest", "interpolate"}
    max_frames : int, optional
        Stop after this many frames; default: until the frame source ends (or Ctrl-C).
    session : mapping, optional
        Extra ``session.json`` content, e.g. ``{"settings": {...}, "calibration":
        ProbeCalibration}``; its keys override the defaults.
    png_compression, fsync, encode_workers
        Passed to :class:`~lpguide.dataset.DatasetWriter`; ``encode_workers > 0`` encodes PNGs
        in background threads, needed to keep up with 1080p screens at 30 Hz (one core encodes
        a 1080p PNG in ~50-100 ms).
    reference_window_s : float
        When the pose source has a patient reference (``describe()["reference_markers"]``), each
        row's reference markers are their mean over the tracker samples of this many seconds up
        to the frame's pose (the patient moves slowly against the tracker's rate, so averaging
        cuts the noise that the reference's small size levers onto the targets); the probe's
        markers stay one sample (the probe moves). ``session.json["reference_averaging_s"]``.

    Returns
    -------
    dict
        ``path``, ``pairing``, ``n_frames``, ``n_frames_without_pose`` (before the first tracker
        sample), ``n_frames_not_bracketed`` (interpolate only: after the pose stream ended, paired
        by "latest"), ``n_pose_samples_read``, ``duration_s`` (first to last frame time),
        ``wall_time_s``, ``stopped_by`` ("end of frames", "max_frames" or "interrupt"). Also
        stored in ``session.json`` under ``"summary"``.

    Raises
    ------
    UsageError
        Unknown ``pairing``.
    LpguideError
        From the sources (device lost, timeout) or the writer; frames committed so far stay.

    Notes
    -----
    Ctrl-C (KeyboardInterrupt) ends the recording cleanly and returns the summary.
    """
    if pairing not in PAIRING_RULES:
        raise UsageError(f"pairing must be one of {sorted(PAIRING_RULES)}, got {pairing!r}")
    described = poses.describe().get("marker_names")
    first = poses.read()
    if first is not None:
        marker_names = tuple(first.marker_names)
    elif described is not None:
        marker_names = tuple(described)
    else:
        kind = poses.describe().get("kind", type(poses).__name__)
        raise LpguideError(
            f"pose source {kind}: gave no sample and does not describe its marker_names"
        )
    ref_names = poses.describe().get("reference_markers") or []
    ref_idx = [marker_names.index(r) for r in ref_names if r in marker_names]
    window = float(reference_window_s) if ref_idx else 0.0
    merger = _PoseMerger(poses, first, keep_s=window)
    session_d = _session_dict(frames, poses, marker_names, pairing, session)
    if ref_idx:
        session_d["reference_averaging_s"] = window
    writer = DatasetWriter(
        out,
        marker_names,
        session_d,
        png_compression=png_compression,
        fsync=fsync,
        encode_workers=encode_workers,
    )
    n = n_no_pose = n_not_bracketed = 0
    t_first = t_last = None
    stopped_by = "end of frames"
    wall0 = time.monotonic()
    try:
        while max_frames is None or n < max_frames:
            f: ScreenFrame | None = frames.read()
            if f is None:
                break
            merger.advance_to(f.timestamp_s)
            prev, nxt = merger.prev, merger.next
            if prev is None:
                sample, pose_time = None, None
                n_no_pose += 1
            elif pairing == "latest" or prev.timestamp_s == f.timestamp_s:
                sample, pose_time = prev, prev.timestamp_s
            elif nxt is None:
                sample, pose_time = prev, prev.timestamp_s
                n_not_bracketed += 1
            else:
                sample = interpolate_sample(prev, nxt, f.timestamp_s)
                pose_time = f.timestamp_s
            if sample is not None and ref_idx and window > 0:
                sample = merger.averaged(sample, ref_idx, float(pose_time))
            writer.append(f, sample, pose_time)
            n += 1
            t_first = f.timestamp_s if t_first is None else t_first
            t_last = f.timestamp_s
        else:
            stopped_by = "max_frames"
    except KeyboardInterrupt:
        stopped_by = "interrupt"
    except BaseException as err:  # keep what was committed, say why it stopped, re-raise
        writer.close({"n_frames": n, "stopped_by": f"error: {' '.join(str(err).split())}"})
        raise
    summary = {
        "path": str(out),
        "pairing": pairing,
        "encode_workers": encode_workers,
        "n_frames": n,
        "n_frames_without_pose": n_no_pose,
        "n_frames_not_bracketed": n_not_bracketed,
        "n_pose_samples_read": merger.n_read,
        "duration_s": 0.0 if t_first is None else float(t_last - t_first),
        "wall_time_s": time.monotonic() - wall0,
        "stopped_by": stopped_by,
    }
    try:
        summary["sources_after"] = {"frames": frames.describe(), "poses": poses.describe()}
    except Exception:  # a source that cannot describe itself after a failure
        pass
    writer.close(summary)
    return summary


# --------------------------------------------------------------------------------------------------
# Inspection


def _gaps(t: np.ndarray, ids: np.ndarray) -> tuple[float | None, list[dict]]:
    """Median interval (s) and intervals longer than 1.5x it, as ``{after, interval_s}``."""
    if len(t) < 2:
        return None, []
    d = np.diff(t)
    med = float(np.median(d))
    big = np.flatnonzero(d > 1.5 * med) if med > 0 else np.array([], dtype=int)
    return med, [{"after": int(ids[i]), "interval_s": float(d[i])} for i in big]


def _tracking_check(ds) -> tuple[dict | None, list[str]]:
    """The pipeline's tracking checks on every row (None when the session has no calibration)."""
    from lpguide.integrity import check_dataset_tracking
    from lpguide.session import session_calibration

    if not ds.session.get("calibration"):
        return None, ["no calibration in session.json: the cuff geometry was not checked"]
    from lpguide.integrity.reference import patient_reference

    try:
        ref = patient_reference(ds)
        report = check_dataset_tracking(ds if ref is None else ref.probe_dataset(ds), session_calibration(ds))
    except LpguideError as err:  # units or marker count: say it, as process would refuse it
        return None, [str(err)]
    out = report.to_dict()
    if ref is not None:
        out["n_frames_usable"] = sum(1 for r in ref.merge_reasons(report.reasons) if not r)
        out["patient_reference"] = ref.to_dict()
    return out, list(report.warnings)


def inspect_plus(path: str | Path) -> dict:
    """Summarise a PLUS sequence file (``.igs.mha``, ``.seq.mha``, ``.seq.nrrd``) like a dataset.

    Returns
    -------
    dict
        ``kind`` ("plus"), ``path``, ``n_frames``, ``size_px`` (W, H), ``channels``,
        ``orientation``, ``duration_s``, ``frame_rate_hz`` (1 / median interval), ``frame_gaps``
        (intervals > 1.5x the median), ``timestamps_s`` (first, last), ``timestamps_increasing``,
        ``image_status`` (``ok``, ``invalid`` counts), ``transforms`` (name -> ``ok``,
        ``invalid`` counts), ``warnings``.
    """
    from lpguide.plus.sequence import read_plus_sequence

    seq = read_plus_sequence(path)
    n = len(seq)
    t = np.asarray(seq.timestamps_s, float)
    med, gaps = _gaps(t, np.arange(n))
    warnings = []
    increasing = bool(np.all(np.diff(t) > 0)) if n > 1 else True
    if not increasing:
        warnings.append("timestamps do not increase")
    transforms = {}
    for name, ok in sorted(seq.statuses.items()):
        transforms[name] = {"ok": int(np.sum(ok)), "invalid": int(n - np.sum(ok))}
        if n and not np.any(ok):
            warnings.append(f"{name}Transform is INVALID in every frame")
    if not transforms:
        warnings.append("no transforms: the frames cannot be placed in 3D")
    return {
        "kind": "plus",
        "path": str(seq.path),
        "n_frames": n,
        "size_px": list(seq.size_px),
        "channels": int(seq.images.shape[3]) if seq.images.ndim == 4 else 1,
        "orientation": seq.orientation,
        "duration_s": float(t[-1] - t[0]) if n else 0.0,
        "frame_rate_hz": None if not med else 1.0 / med,
        "frame_gaps": gaps,
        "timestamps_s": [float(t[0]), float(t[-1])] if n else [],
        "timestamps_increasing": increasing,
        "image_status": {"ok": int(seq.image_status.sum()), "invalid": int(n - seq.image_status.sum())},
        "transforms": transforms,
        "warnings": warnings,
    }


def inspect_dataset(path: str | Path) -> dict:
    """Summarise a recorded dataset: counts, rates, gaps, occlusions, frame-pose offsets.

    Returns
    -------
    dict
        ``path``, ``n_frames``, ``n_frames_with_pose``, ``n_frames_without_pose``,
        ``n_tracker_frames`` (distinct tracker samples used), ``duration_s``,
        ``frame_rate_hz`` (1 / median frame interval), ``pose_rate_hz`` (1 / median interval
        between distinct tracker samples, by their pose times), ``tracker_rate_hz`` (tracker
        frame numbers per second over the recording, the cameras' rate), ``frame_gaps`` and
        ``pose_gaps`` (intervals > 1.5x the median: ``{"after": frame / tracker frame number,
        "interval_s"}``), ``occlusion_fraction`` (marker name -> fraction of frames with a pose
        in which it is occluded), ``offset_ms`` (``image_time - pose_time`` over frames with a
        pose: ``mean``, ``max``, ``min``, ms), ``pairing``, ``warnings``.
    """
    ds = open_dataset(path)
    tracking, tracking_warnings = _tracking_check(ds)
    posed = ds.has_pose
    n = len(ds)
    t = ds.image_time_s
    frame_med, frame_gaps = _gaps(t, ds.frame)

    tf = ds.tracker_frame[posed]
    pt = ds.pose_time_s[posed]
    uniq, first = np.unique(tf, return_index=True) if tf.size else (tf, np.array([], int))
    pose_med, pose_gaps = _gaps(pt[first], uniq)
    tracker_rate = None
    if tf.size >= 2 and pt[-1] > pt[0] and tf[-1] > tf[0]:
        tracker_rate = float((tf[-1] - tf[0]) / (pt[-1] - pt[0]))

    occ = ds.occluded[posed]
    occlusion = {
        name: (float(occ[:, i].mean()) if occ.shape[0] else None)
        for i, name in enumerate(ds.marker_names)
    }
    off = (t[posed] - pt) * 1e3
    offset = (
        {"mean": float(off.mean()), "max": float(off.max()), "min": float(off.min())}
        if off.size
        else {"mean": None, "max": None, "min": None}
    )
    pairing = ds.session.get("pairing", {})
    return {
        "kind": "dataset",
        "path": str(ds.path),
        "n_frames": n,
        "n_frames_with_pose": int(posed.sum()),
        "n_frames_without_pose": int(n - posed.sum()),
        "n_tracker_frames": int(uniq.size),
        "duration_s": float(t[-1] - t[0]) if n else 0.0,
        "frame_rate_hz": None if not frame_med else 1.0 / frame_med,
        "pose_rate_hz": None if not pose_med else 1.0 / pose_med,
        "tracker_rate_hz": tracker_rate,
        "frame_gaps": frame_gaps,
        "pose_gaps": pose_gaps,
        "occlusion_fraction": occlusion,
        "offset_ms": offset,
        "pairing": pairing.get("rule") if isinstance(pairing, dict) else pairing,
        "tracking_check": tracking,
        "warnings": list(ds.warnings) + tracking_warnings,
    }


def format_inspection(d: Mapping[str, Any]) -> str:
    """A readable table of :func:`inspect_dataset`'s result."""

    def num(x: Any, fmt: str = ".2f", unit: str = "") -> str:
        return "-" if x is None else f"{x:{fmt}}{unit}"

    def gaps(g: list[dict], what: str) -> str:
        if not g:
            return "none"
        worst = max(x["interval_s"] for x in g)
        return f"{len(g)} (longest {worst * 1e3:.1f} ms, first after {what} {g[0]['after']})"

    if d.get("kind") == "plus":
        return _format_rows(_plus_rows(d, num, gaps))
    off = d["offset_ms"]
    rows = [
        ("dataset", d["path"]),
        ("pairing", str(d.get("pairing") or "-")),
        ("frames", f"{d['n_frames']} ({d['n_frames_without_pose']} without pose)"),
        ("tracker samples used", str(d["n_tracker_frames"])),
        ("duration", num(d["duration_s"], ".2f", " s")),
        ("frame rate", num(d["frame_rate_hz"], ".2f", " Hz")),
        ("pose rate", num(d["pose_rate_hz"], ".2f", " Hz")),
        ("tracker rate", num(d["tracker_rate_hz"], ".2f", " Hz")),
        ("frame gaps > 1.5x median", gaps(d["frame_gaps"], "frame")),
        ("pose gaps > 1.5x median", gaps(d["pose_gaps"], "tracker frame")),
        (
            "image - pose time",
            f"mean {num(off['mean'], '.2f')} ms, min {num(off['min'], '.2f')} ms, "
            f"max {num(off['max'], '.2f')} ms",
        ),
    ]
    rows += [
        (f"occluded {name}", "-" if frac is None else f"{100 * frac:.1f} %")
        for name, frac in d["occlusion_fraction"].items()
    ]
    tc = d.get("tracking_check")
    if tc:
        faults = ", ".join(f"{v} {k}" for k, v in tc["faults"].items()) or "none"
        lo, hi = tc["pose_offset_window_ms"]
        rows += [
            ("tracking check", f"{tc['n_frames_usable']} of {tc['n_frames']} frames usable; faults: {faults}"),
            ("  marker tolerance", f"{tc['marker_tolerance_mm']:.2f} mm (distance noise "
                                   f"{num(tc['marker_distance_noise_mm'], '.3f', ' mm')})"),
            ("  pose offset window", f"{num(lo, '.1f')} to {num(hi, '.1f')} ms (tracker period "
                                     f"{num(tc['tracker_period_ms'], '.2f', ' ms')})"),
        ]
        ref = tc.get("patient_reference")
        if ref:
            rows += [("  patient reference", f"{', '.join(ref['markers'])}: sides "
                                             f"{'/'.join(f'{x:.1f}' for x in ref['distances_mm'])} mm, "
                                             f"{ref['n_frames_unusable']} frames unusable")]
    rows += [("warning", w) for w in d.get("warnings", [])]
    return _format_rows(rows)


def _plus_rows(d: Mapping[str, Any], num, gaps) -> list[tuple[str, str]]:
    st = d["image_status"]
    ts = d["timestamps_s"]
    rows = [
        ("PLUS sequence", d["path"]),
        ("frames", f"{d['n_frames']} ({st['invalid']} with an INVALID image)"),
        ("image size", f"{d['size_px'][0]} x {d['size_px'][1]} px, {d['channels']} channel(s), "
                       f"orientation {d['orientation']}"),
        ("timestamps", "-" if not ts else f"{ts[0]:.3f} to {ts[1]:.3f} s"
                       + ("" if d["timestamps_increasing"] else " (NOT increasing)")),
        ("duration", num(d["duration_s"], ".2f", " s")),
        ("frame rate", num(d["frame_rate_hz"], ".2f", " Hz")),
        ("frame gaps > 1.5x median", gaps(d["frame_gaps"], "frame")),
    ]
    rows += [(f"{name}Transform", f"{c['ok']} OK, {c['invalid']} INVALID")
             for name, c in d["transforms"].items()]
    rows += [("warning", w) for w in d.get("warnings", [])]
    return rows


def _format_rows(rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)
