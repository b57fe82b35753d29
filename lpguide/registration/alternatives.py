"""Is the registration the only one that fits? Alternative hypotheses, refined and scored alike.

The registration's own fitness and RMSE say how well *its* answer fits, not whether another
answer fits as well or better: a spine flipped 180 deg about its axis, rolled by 15-20 deg, or
shifted by one level along it can fit a sweep of look-alike vertebrae nearly as well. Here each
hypothesis (the registration moved by such a motion about the interspinous targets' centroid) is
refined by the same robust ICP (point-to-plane, Tukey, against the posterior-visible MRI surface)
and every candidate, the registration included, is scored the same way: the fraction of the
sweep's points within ``score_mm`` of the MRI surface. A candidate that ends *distinct* from the
registration (a target or a point of the sweep's bone moves more than ``min_separation_mm``) and is not ruled out by the
labelled landmark captures either

- fits **better** by more than ``margin``: the registration is not the best fit (a local
  minimum; the thesis variant's flips and rolls), or
- fits **as well** (within ``margin``): the registration is ambiguous.

Either way the display must not trust it. Nor when a distinct hypothesis meets the labelled
landmark captures far better (under ``landmark_tolerance_mm`` and half the registration's own
landmark RMS): then the sweep's fit and the labels disagree. Landmark captures name their level, so a hypothesis
that moves the captures' MRI landmarks more than ``max(landmark_tolerance_mm, 2 x the
registration's landmark RMS)`` from where they were captured is ruled out (that is what resolves
a one-level shift when the levels were labelled).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike

from lpguide.geometry.transforms import apply, from_axis_angle, invert, make_transform
from lpguide.registration.icp import icp, o3d_cloud
from lpguide.registration.register import landmark_residuals_mm

__all__ = ["Alternative", "AlternativesReport", "registration_alternatives"]


@dataclass(frozen=True)
class Alternative:
    """One hypothesis after its refinement."""

    name: str  # e.g. "roll +20 deg", "flip 180 deg", "shift +1 level"
    world_T_mri: np.ndarray
    score: float  # fraction of sweep points within score_mm of the MRI surface
    separation_mm: float  # largest displacement of a target or sweep point from the registration, mm
    landmark_rms_mm: float | None  # RMS capture-to-landmark distance, mm (None: no captures)
    ruled_out_by_landmarks: bool

    def to_dict(self) -> dict:
        return {"name": self.name, "score": round(self.score, 4),
                "separation_mm": round(self.separation_mm, 2),
                "landmark_rms_mm": None if self.landmark_rms_mm is None else round(self.landmark_rms_mm, 2),
                "ruled_out_by_landmarks": self.ruled_out_by_landmarks}


@dataclass
class AlternativesReport:
    """The registration's score, every alternative, and the verdict (``problem`` empty: unique)."""

    score: float
    landmark_rms_mm: float | None
    alternatives: list[Alternative] = field(default_factory=list)
    problem: str = ""
    better: Alternative | None = None  # the distinct, not ruled-out hypothesis that fits best, if better

    def to_dict(self) -> dict:
        return {"score": round(self.score, 4), "problem": self.problem,
                "landmark_rms_mm": None if self.landmark_rms_mm is None else round(self.landmark_rms_mm, 2),
                "alternatives": [a.to_dict() for a in self.alternatives]}


def _landmark_rms(T: np.ndarray, lm_us: Mapping | None, lm_mri: Mapping | None) -> float | None:
    """RMS distance (mm) of the captures from their registered MRI landmarks (None: < 2 common)."""
    d = list(landmark_residuals_mm(T, lm_us, lm_mri).values())
    return float(np.sqrt(np.mean(np.square(d)))) if len(d) >= 2 else None


def _spine_axis(targets: np.ndarray) -> np.ndarray:
    """Unit cranial direction of the targets' line (mri +z side)."""
    if len(targets) < 2:
        return np.array([0.0, 0.0, 1.0])
    c = targets - targets.mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    return axis if axis[2] >= 0 else -axis


def registration_alternatives(
    us_world: ArrayLike, mri_points: ArrayLike, mri_normals: ArrayLike, world_T_mri: ArrayLike,
    targets_mri: ArrayLike, *, landmarks_us: Mapping | None = None, landmarks_mri: Mapping | None = None,
    rolls_deg: tuple[float, ...] = (-20.0, 20.0, 180.0), level_shifts: tuple[int, ...] = (-1, 1),
    max_corr_mm: float = 3.0, score_mm: float = 2.0, margin: float = 0.05,
    min_separation_mm: float = 2.0, landmark_tolerance_mm: float = 10.0,
) -> AlternativesReport:
    """Refine and score the alternative hypotheses of a registration (module docstring).

    Parameters
    ----------
    us_world : (N, 3) the sweep's bone points, ``world``, mm.
    mri_points, mri_normals : (M, 3) the posterior-visible MRI surface and its normals, ``mri``.
    world_T_mri : the registration.
    targets_mri : (K, 3) the interspinous targets, ``mri`` (pivot, spine axis, level spacing and
        the separation are measured at them).
    rolls_deg : rotations about the spine axis tried, deg (180: the flip).
    level_shifts : shifts along the spine by whole levels (the targets' median spacing).
    """
    us = np.asarray(us_world, float)
    P = np.asarray(targets_mri, float).reshape(-1, 3)
    T0 = np.asarray(world_T_mri, float)
    tgt = o3d_cloud(np.asarray(mri_points, float), np.asarray(mri_normals, float))
    src = o3d_cloud(us)

    def score(T: np.ndarray) -> float:
        ev = o3d.pipelines.registration.evaluate_registration(src, tgt, score_mm, invert(T))
        return float(ev.fitness)

    base_score = score(T0)
    base_lm = _landmark_rms(T0, landmarks_us, landmarks_mri)
    lm_limit = None if base_lm is None else max(landmark_tolerance_mm, 2.0 * base_lm)
    pivot = P.mean(0) if len(P) else us.mean(0)
    axis = _spine_axis(P)
    spacing = float(np.median(np.abs(np.diff(P @ axis)))) if len(P) >= 2 else 35.0
    hyps = [(f"roll {r:+g} deg" if abs(r) < 180 else "flip 180 deg",
             make_transform(t=pivot) @ from_axis_angle(axis, r) @ make_transform(t=-pivot))
            for r in rolls_deg]
    hyps += [(f"shift {k:+d} level", make_transform(t=k * spacing * axis)) for k in level_shifts]
    us_fit = np.asarray(src.voxel_down_sample(1.5).points, float)  # the refinement needs fewer points
    # where two answers are compared: the targets and the sweep's bone (a roll about the spine
    # axis barely moves the targets, but it moves the bone the needle must miss)
    probe = np.vstack([P, apply(invert(T0), us_fit)])
    out = []
    for name, M in hyps:
        res = icp(us_fit, mri_points, mri_normals, T0 @ M, method="point-to-plane", robust_kernel="tukey",
                  max_corr_mm=max_corr_mm)
        T = res.world_T_mri
        sep = float(np.max(np.linalg.norm(apply(T, probe) - apply(T0, probe), axis=1)))
        lm = _landmark_rms(T, landmarks_us, landmarks_mri)
        out.append(Alternative(name, T, score(T), sep, lm, lm_limit is not None and lm > lm_limit))
    report = AlternativesReport(base_score, base_lm, out)
    rivals = [a for a in out if a.separation_mm > min_separation_mm and not a.ruled_out_by_landmarks]
    better = [a for a in rivals if a.score > base_score + margin]
    close = [a for a in rivals if abs(a.score - base_score) <= margin]
    if better:
        a = report.better = max(better, key=lambda a: a.score)
        report.problem = (f"registration is not the best fit: the hypothesis '{a.name}' fits better "
                          f"({a.score:.2f} vs {base_score:.2f} of the sweep within {score_mm:g} mm, "
                          f"{a.separation_mm:.0f} mm apart)")
    elif close:
        a = max(close, key=lambda a: a.score)
        report.problem = (f"registration is ambiguous: the hypothesis '{a.name}' fits as well "
                          f"({a.score:.2f} vs {base_score:.2f}, {a.separation_mm:.0f} mm apart)")
    elif base_lm is not None:
        # the captures name their levels: a distinct answer that meets them far better than the
        # registration does means the sweep's fit and the labels disagree (e.g. one level off
        # when the spine does not fit one rigid shape), whichever fits the sweep better
        agree = [a for a in rivals if a.landmark_rms_mm is not None
                 and a.landmark_rms_mm < min(landmark_tolerance_mm, 0.5 * base_lm)]
        if agree:
            a = min(agree, key=lambda a: a.landmark_rms_mm)
            report.problem = (f"registration disagrees with the landmark captures: it lies {base_lm:.0f} mm "
                              f"(RMS) from them, the hypothesis '{a.name}' {a.landmark_rms_mm:.0f} mm "
                              f"(fits {a.score:.2f} vs {base_score:.2f})")
    return report
