"""Tracking integrity: is a frame's tracked pose fit to place its image?

Every frame's pose comes from three cuff markers and a time stamp. Before the pipeline uses a
frame (in the registration cloud, as a landmark capture, or for guidance) this module checks what
must hold whatever the probe does, from the recorded data alone (never from the twin's truth):

Units (whole dataset)
    The cuff is rigid and its size is known: the three pairwise distances of the calibration's
    ``markers_probetip``. When the median measured size differs from it by more than 20 %, the
    dataset is refused with the likely cause (1000x smaller: positions in metres; 10x:
    centimetres; 25.4x: inches; otherwise the wrong calibration for this cuff).
Marker geometry (each frame)
    The frame's three marker distances must match the calibration's within a tolerance: a
    swapped (mislabelled) marker, a ghost or reflection, a marker knocked on its post or a loose
    cuff all change them. The tolerance is ``5 x`` the distance noise, at least 1 mm and at most
    5 mm, the noise being estimated from the data as the robust spread (MAD) of the
    frame-to-frame changes of the distances, which a constant fault (a swap in every frame) does
    not inflate. A swap is named when a relabelling of the markers fits.
Time (each frame)
    ``image_time_s - pose_time_s``. With the thesis' "latest" pairing the pose is at most one
    tracker period older than the image (0 when interpolated). Allowed:
    ``[-(latency + slack), period + latency + slack]``: the tracker period measured from the
    tracker frame numbers and pose times, the stated latency (``session.json``
    ``sources.poses.latency_ms``, else 0) and 2 ms of clock slack. A stale pose (a tracker stall,
    a pose shifted by a row, two clocks apart) or one from the future is a fault.
Visibility (each frame)
    A frame without a pose, or with an occluded marker, has no pose.

A frame that fails is a *tracking fault*: it gives no ultrasound points, no landmark capture and
no guidance (withheld, with the reason).

What the tracking alone cannot show, and this module does not claim to catch: a marker moved
perpendicular to the marker plane changes the distances only to second order (about
``d**2 / (2 L)`` for a move ``d`` and a side ``L``: 15 mm over a 50 mm side changes them by about
2 mm, 7 mm by only 0.5 mm); a pose exchanged for another *valid* pose whose time stamp was left
right (e.g. the marker columns shifted by a row but not ``pose_time_s``); a wrong probe
calibration. Those need the image-to-MRI consistency checks of the guidance's integrity monitor.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lpguide.calibration import ProbeCalibration
from lpguide.config import TrackingLimits
from lpguide.errors import InputError

__all__ = [
    "TrackingGuard",
    "TrackingLimits",
    "TrackingReport",
    "check_dataset_tracking",
    "reason_group",
    "triad_distances",
]

PAIRS = ((0, 1), (0, 2), (1, 2))
PAIR_NAMES = ("m1-m2", "m1-m3", "m2-m3")

#: Scale factors of common unit mistakes: measured cuff size / true cuff size.
UNIT_MISTAKES = {"metres": 1e-3, "centimetres": 0.1, "inches": 1 / 25.4, "micrometres": 1e3}

FAULT = "tracking fault"
NO_POSE = "no pose"


def triad_distances(markers: np.ndarray) -> np.ndarray:
    """The three pairwise distances (m1-m2, m1-m3, m2-m3), mm, of (..., 3, 3) marker positions."""
    m = np.asarray(markers, float)
    return np.stack([np.linalg.norm(m[..., a, :] - m[..., b, :], axis=-1) for a, b in PAIRS], -1)


def _swap_hint(d: np.ndarray, ref: np.ndarray, tol: float) -> str:
    """Names a relabelling of the markers that explains the distances ``d``, or ''."""
    for perm in itertools.permutations(range(3)):
        if perm == (0, 1, 2):
            continue
        # marker k of the frame is really marker perm[k]: distance of the pair (a, b) as measured
        # is the true distance of (perm[a], perm[b])
        dp = np.array([ref[PAIRS.index(tuple(sorted((perm[a], perm[b]))))] for a, b in PAIRS])
        if np.all(np.abs(d - dp) <= tol):
            moved = [k for k in range(3) if perm[k] != k]
            if len(moved) == 2:
                return f" (markers m{moved[0] + 1} and m{moved[1] + 1} look swapped)"
            return " (the marker labels look rotated)"
    return ""


@dataclass
class TrackingGuard:
    """The per-frame tracking check with its limits fixed (from a dataset or a sweep).

    Parameters
    ----------
    reference_mm : (3,) the calibration's marker distances m1-m2, m1-m3, m2-m3, mm.
    tolerance_mm : allowed deviation of each distance, mm.
    offset_window_ms : (lo, hi) allowed ``image_time - pose_time``, ms (hi = inf: unchecked).
    """

    reference_mm: np.ndarray
    tolerance_mm: float = 1.0
    offset_window_ms: tuple[float, float] = (-2.0, 12.0)

    @classmethod
    def for_calibration(cls, calib: ProbeCalibration, tolerance_mm: float = 1.0,
                        offset_window_ms: tuple[float, float] = (-2.0, 12.0)) -> TrackingGuard:
        """A guard for ``calib``'s cuff (default limits: 1 mm, a 100 Hz tracker, no latency)."""
        return cls(triad_distances(calib.markers_probetip), float(tolerance_mm),
                   (float(offset_window_ms[0]), float(offset_window_ms[1])))

    def check(self, markers_mm: np.ndarray, occluded: np.ndarray | None, image_time_s: float,
              pose_time_s: float | None) -> str:
        """Why this frame's pose cannot be used, or '' when it can.

        Parameters
        ----------
        markers_mm : (3, 3) markers m1, m2, m3 in ``world``, mm (NaN where occluded).
        occluded : (3,) bool, or None.
        image_time_s, pose_time_s : the frame's and its pose's time stamps, s (pose None or NaN:
            the frame has no pose).
        """
        if pose_time_s is None or not math.isfinite(float(pose_time_s)):
            return f"{NO_POSE} (no tracker sample for this frame)"
        m = np.asarray(markers_mm, float).reshape(-1, 3)
        occ = (np.zeros(len(m), bool) if occluded is None else np.asarray(occluded, bool).reshape(-1))
        occ = occ | ~np.isfinite(m).all(axis=1)
        if occ.any():
            return f"{NO_POSE}: marker {', '.join(f'm{k + 1}' for k in np.flatnonzero(occ))} occluded"
        if len(m) != 3:
            return f"{FAULT}: {len(m)} markers, the cuff has 3"
        d = triad_distances(m)
        err = np.abs(d - self.reference_mm)
        k = int(np.argmax(err))
        if err[k] > self.tolerance_mm:
            return (f"{FAULT}: marker distance {PAIR_NAMES[k]} {d[k]:.1f} mm, calibration "
                    f"{self.reference_mm[k]:.1f} mm (tolerance {self.tolerance_mm:.1f} mm)"
                    + _swap_hint(d, self.reference_mm, self.tolerance_mm))
        off = (float(image_time_s) - float(pose_time_s)) * 1e3
        lo, hi = self.offset_window_ms
        if off > hi:
            return f"{FAULT}: pose {off:.0f} ms older than the image (limit {hi:.0f} ms)"
        if off < lo:
            return f"{FAULT}: pose {-off:.0f} ms newer than the image (limit {-lo:.0f} ms)"
        return ""


def reason_group(reason: str) -> str:
    """A short group name for a frame's reason (for counts): the text before its numbers."""
    if not reason:
        return "ok"
    if reason.startswith(FAULT):
        if "marker distance" in reason:
            return "tracking fault: marker geometry"
        if "ms older" in reason or "ms newer" in reason:
            return "tracking fault: pose time"
        return FAULT
    if reason.startswith(NO_POSE):
        return "no pose (occluded marker or no tracker sample)"
    head = reason.split(":")[0]
    cut = next((i for i, c in enumerate(head) if c.isdigit()), len(head))
    return head[:cut].strip() or reason


@dataclass
class TrackingReport:
    """The tracking checks of a whole dataset: one reason per row ('' = usable) and the limits."""

    reasons: tuple[str, ...]
    guard: TrackingGuard
    scale: float | None
    distance_noise_mm: float | None
    tracker_period_ms: float | None
    stated_latency_ms: float
    warnings: list[str] = field(default_factory=list)

    @property
    def usable(self) -> np.ndarray:
        """(N,) bool: the row's pose passed every check."""
        return np.array([r == "" for r in self.reasons], bool)

    def groups(self, rows=None) -> dict[str, int]:
        """Counts of the failing rows (all, or ``rows``) by :func:`reason_group`."""
        idx = range(len(self.reasons)) if rows is None else rows
        return dict(Counter(reason_group(self.reasons[i]) for i in idx if self.reasons[i]))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (limits used, counts by reason)."""
        return {
            "marker_tolerance_mm": round(self.guard.tolerance_mm, 3),
            "marker_distance_noise_mm": None if self.distance_noise_mm is None
            else round(self.distance_noise_mm, 4),
            "cuff_scale": None if self.scale is None else round(self.scale, 5),
            "tracker_period_ms": None if self.tracker_period_ms is None
            else round(self.tracker_period_ms, 3),
            "stated_latency_ms": self.stated_latency_ms,
            "pose_offset_window_ms": [round(x, 3) if math.isfinite(x) else None
                                      for x in self.guard.offset_window_ms],
            "n_frames": len(self.reasons),
            "n_frames_usable": int(self.usable.sum()),
            "faults": self.groups(),
        }


def _robust_noise(residual: np.ndarray) -> float | None:
    """Distance noise (mm) from the MAD of frame-to-frame changes of (T, 3) distance residuals."""
    if len(residual) < 6:
        return None
    dr = np.diff(residual, axis=0).ravel()
    mad = float(np.median(np.abs(dr - np.median(dr))))
    return 1.4826 * mad / math.sqrt(2.0)


def _tracker_period_ms(ds, rows: np.ndarray | None = None) -> float | None:
    """Median pose-time step per tracker frame number, ms (the cameras' period), over ``rows``
    ((N,) bool; default all)."""
    posed = np.flatnonzero((ds.tracker_frame >= 0) & (True if rows is None else rows))
    if len(posed) < 2:
        return None
    tf = ds.tracker_frame[posed].astype(float)
    pt = ds.pose_time_s[posed]
    dtf, dpt = np.diff(tf), np.diff(pt)
    ok = (dtf > 0) & np.isfinite(dpt) & (dpt > 0)
    if not ok.any():
        return None
    return float(np.median(dpt[ok] / dtf[ok]) * 1e3)


def _stated(ds, key: str) -> float | None:
    poses = ((ds.session.get("sources") or {}).get("poses") or {})
    v = poses.get(key) if isinstance(poses, dict) else None
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def _units_error(scale: float, ref: np.ndarray, measured: np.ndarray, where) -> InputError:
    ratio = {name: abs(math.log(scale / f)) for name, f in UNIT_MISTAKES.items()}
    name, dist = min(ratio.items(), key=lambda kv: kv[1])
    shown = "/".join(f"{x:.3g}" for x in measured)
    cal = "/".join(f"{x:.1f}" for x in ref)
    if dist < math.log(1.2):
        return InputError(where, f"the probe cuff measures {shown} (m1-m2/m1-m3/m2-m3) against "
                                 f"{cal} mm in the calibration: marker positions look like {name}; "
                                 "poses.csv must be in mm")
    return InputError(where, f"the probe cuff measures {shown} mm (m1-m2/m1-m3/m2-m3), "
                             f"{scale:.2f}x the calibration's {cal} mm: wrong units, or the "
                             "calibration's markers_probetip is not this cuff's")


def marker_tolerance(noise_mm: float | None, limits: TrackingLimits) -> float:
    """The tolerance on a triad's marker distances, mm: ``limits.marker_tolerance_mm`` when set,
    else ``noise_factor`` x the measured distance noise within [min, max]."""
    if limits.marker_tolerance_mm is not None:
        return float(limits.marker_tolerance_mm)
    return float(np.clip(limits.noise_factor * (noise_mm or 0.0), limits.min_marker_tolerance_mm,
                         limits.max_marker_tolerance_mm))


def check_dataset_tracking(ds, calib: ProbeCalibration, limits: TrackingLimits | None = None,
                           measure_rows=None) -> TrackingReport:
    """Check every row's tracked pose of a :class:`~lpguide.dataset.Dataset`.

    The tracker's noise and period, which set the limits, are measured on ``measure_rows``
    (default: every row). :func:`lpguide.pipeline.process` measures them on the registration
    sweep, as a live session can (it has seen nothing later when it registers), so that a
    recorded live session processed again gets the limits it had live.

    Raises
    ------
    InputError
        The session does not have three markers, or the cuff's size is off by a units factor
        (``poses.csv`` named, with the likely cause).
    """
    limits = limits or TrackingLimits()
    session_json = ds.path / "session.json"
    csv = ds.path / "poses.csv"
    if len(ds.marker_names) != 3:
        raise InputError(session_json, f"marker_names has {len(ds.marker_names)} entries "
                                       f"({', '.join(ds.marker_names) or 'none'}); the probe cuff "
                                       "has 3 markers (calibration markers_probetip)")
    ref = triad_distances(calib.markers_probetip)
    vis = ds.has_pose & ~ds.occluded.any(axis=1) & np.isfinite(ds.positions_mm).all(axis=(1, 2))
    d = triad_distances(ds.positions_mm[vis]) if vis.any() else np.zeros((0, 3))
    scale = None
    if len(d):
        scale = float(np.median(d.sum(axis=1)) / ref.sum())
        if abs(math.log(scale)) > math.log(1.0 + limits.max_scale_error):
            raise _units_error(scale, ref, np.median(d, axis=0), csv)
    rows = np.zeros(len(ds), bool)
    rows[np.arange(len(ds)) if measure_rows is None else np.asarray(measure_rows, int)] = True
    vis_m = vis & rows
    d_m = triad_distances(ds.positions_mm[vis_m]) if vis_m.any() else np.zeros((0, 3))
    noise = _robust_noise(d_m - ref) if len(d_m) else None
    tol = marker_tolerance(noise, limits)
    warnings: list[str] = []
    period = _tracker_period_ms(ds, rows)
    if period is None:
        rate = _stated(ds, "rate_hz")
        period = 1e3 / rate if rate else None
    latency = abs(_stated(ds, "latency_ms") or 0.0)
    slack = limits.clock_slack_ms
    if limits.max_pose_offset_ms is not None:
        hi = float(limits.max_pose_offset_ms)
    elif period is not None:
        hi = period + latency + slack
    else:
        hi = math.inf
        warnings.append("tracker period unknown (fewer than 2 tracker samples): frame-to-pose "
                        "time offsets were not checked")
    guard = TrackingGuard(ref, tol, (-(latency + slack), hi))
    reasons = tuple(
        guard.check(ds.positions_mm[i], ds.occluded[i], float(ds.image_time_s[i]),
                    float(ds.pose_time_s[i]) if ds.has_pose[i] else None)
        for i in range(len(ds))
    )
    report = TrackingReport(reasons, guard, scale, noise, period, latency, warnings)
    faults = {k: v for k, v in report.groups().items() if k.startswith(FAULT)}
    if faults:
        first = next(r for r in reasons if r.startswith(FAULT))
        warnings.append(f"{sum(faults.values())} of {len(ds)} frames fail the tracking checks "
                        f"({', '.join(f'{v} {k}' for k, v in faults.items())}; first: {first}); "
                        "they are not used")
    return report
