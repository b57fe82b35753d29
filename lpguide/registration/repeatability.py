"""How far the registration can be trusted, measured from the sweep itself: the first and the second
half of the sweep (in time) registered on their own.

The registration's fit says nothing about errors that every point shares, and the prior that
:meth:`lpguide.registration.Local6DofTracker.prior_covariance` assumes (the tracking noise
averaged over the sweep's frames) is far smaller than what moves a real registration: the
patient breathing and shifting during the minute or two of the sweep, the spine's shape changing.

The two halves are refined independently from the registration by the same robust ICP. Their
difference ``delta`` (a rotation about the pivot and a translation of the pivot, ``world``) is the
registration's repeatability (each half's own error, from its edges and its part of the spine),
plus whatever motion during the sweep a rigid fit of each half cannot absorb: motion along the
spine (the sweep's direction), breathing, a change of posture. It is a measured scale of the
registration's error, so ``diag(delta**2)`` joins the registration's prior covariance (one
standard deviation per component), and ``delta**2 / seconds_apart`` is the least random-walk
rate the filter's motion model allows for.

What a one-way sweep cannot see: a steady drift *across* the sweep's direction (lateral or
antero-posterior) shears the cloud of a cranio-caudal sweep into a spine that is turned, which
both halves and the whole fit take for a real yaw or pitch (time and place along the spine go
together). A sweep that comes back over the same levels (``protocol.registration_return`` in the
twin) separates them: its halves are its two passes, each over the whole spine, so they differ
by the drift itself, and ``delta / seconds_apart`` is the patient's velocity during the sweep in
every direction (:attr:`SplitSweep.revisits`, :attr:`SplitSweep.velocity`). A half with too few
points gives no measure (``None``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from lpguide.geometry.transforms import apply, invert
from lpguide.registration.icp import icp

__all__ = ["SplitSweep", "split_sweep"]


@dataclass(frozen=True)
class SplitSweep:
    """The sweep's halves registered on their own.

    Attributes
    ----------
    world_T_mri_first, world_T_mri_second : (4, 4) each half's registration.
    delta : (6,) second relative to first: rotation (rad, rotation vector, ``world``) about the
        pivot, then the pivot's translation (mm, ``world``).
    seconds_apart : the halves' mean frame times apart, s.
    points : (first, second) points in each half.
    span_mm : how far apart the halves' point clouds are centred, mm (``world``).
    length_mm : the whole sweep's extent along the line through the halves' centres (or its
        longest axis), mm.
    """

    world_T_mri_first: np.ndarray
    world_T_mri_second: np.ndarray
    delta: np.ndarray
    seconds_apart: float
    points: tuple[int, int]
    span_mm: float = float("nan")
    length_mm: float = float("nan")

    @property
    def revisits(self) -> bool:
        """The halves cover the same stretch of spine (centred within a quarter of the sweep's
        length of each other): a sweep that came back, whose halves differ by the motion."""
        return bool(self.span_mm <= 0.25 * self.length_mm)

    @property
    def velocity(self) -> np.ndarray | None:
        """(3,) the pivot's velocity during the sweep, mm/s (``world``), when the halves revisit;
        None for a one-way sweep (its halves' difference is not a velocity)."""
        if not self.revisits or not self.seconds_apart > 0:
            return None
        return np.asarray(self.delta[3:], float) / self.seconds_apart

    @property
    def covariance(self) -> np.ndarray:
        """(6, 6) ``diag(delta**2)``: the registration's error scale it measures (module docstring)."""
        return np.diag(np.asarray(self.delta, float) ** 2)

    def to_dict(self) -> dict:
        return {"rotation_deg": np.round(np.degrees(self.delta[:3]), 3).tolist(),
                "translation_mm": np.round(self.delta[3:], 3).tolist(),
                "seconds_apart": round(self.seconds_apart, 2), "points": list(self.points),
                "span_mm": round(self.span_mm, 2), "length_mm": round(self.length_mm, 2),
                "revisits": self.revisits,
                "velocity_mm_s": None if self.velocity is None else np.round(self.velocity, 4).tolist()}


def split_sweep(points_by_frame: Sequence[np.ndarray], times_s: Sequence[float], mri_points: np.ndarray,
                mri_normals: np.ndarray, world_T_mri: np.ndarray, pivot_mri: np.ndarray, *,
                max_corr_mm: float = 3.0, min_points: int = 300) -> SplitSweep | None:
    """Register the sweep's first and second halves (by frame time) on their own (module docstring).

    Parameters
    ----------
    points_by_frame : each sweep frame's bone points, ``world`` mm (empty for unusable frames).
    times_s : each frame's time, s.
    mri_points, mri_normals : the posterior-visible MRI surface and normals (``mri``).
    world_T_mri : the registration both halves start from.
    pivot_mri : the point rotations are taken about (the targets' centre), ``mri``.
    min_points : fewer points in a half: no measure (None).
    """
    t = np.asarray(times_s, float)
    keep = [k for k, p in enumerate(points_by_frame) if len(p)]
    if len(keep) < 4:
        return None
    keep = sorted(keep, key=lambda k: t[k])
    halves = (keep[: len(keep) // 2], keep[len(keep) // 2:])
    clouds = [np.vstack([np.asarray(points_by_frame[k], float) for k in h]) for h in halves]
    if min(len(c) for c in clouds) < min_points:
        return None
    T0 = np.asarray(world_T_mri, float)
    fits = [icp(c, mri_points, mri_normals, T0, method="point-to-plane", robust_kernel="tukey",
                max_corr_mm=max_corr_mm).world_T_mri for c in clouds]
    pivot = np.asarray(pivot_mri, float).reshape(1, 3)
    rel = fits[1] @ invert(fits[0])  # world motion from the first half's answer to the second's
    omega = Rotation.from_matrix(rel[:3, :3]).as_rotvec()
    dt = float(np.mean(t[halves[1]]) - np.mean(t[halves[0]]))
    delta = np.concatenate([omega, (apply(fits[1], pivot) - apply(fits[0], pivot))[0]])
    centres = [c.mean(0) for c in clouds]
    span = centres[1] - centres[0]
    allp = np.vstack(clouds)
    axis = span / np.linalg.norm(span) if np.linalg.norm(span) > 1e-6 else \
        np.linalg.svd(allp - allp.mean(0), full_matrices=False)[2][0]
    along = allp @ axis
    return SplitSweep(fits[0], fits[1], delta, dt, (len(clouds[0]), len(clouds[1])),
                      float(np.linalg.norm(span)), float(np.ptp(along)))
