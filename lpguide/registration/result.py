"""The result every registration step returns, and the input check they share."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from lpguide.errors import UsageError


@dataclass
class RegistrationResult:
    """Outcome of one registration step.

    Attributes
    ----------
    world_T_mri : (4, 4) ndarray
        Maps ``mri`` coordinates (mm) into ``world`` coordinates (mm).
    fitness : float
        Fraction of ultrasound points with an MRI point within the final correspondence distance
        (Open3D's definition, source = ultrasound cloud); ``nan`` for landmark-only results.
    inlier_rmse_mm : float
        RMS distance (mm) of those inlier correspondences (landmark-only: RMS landmark residual).
    iterations : int
        ICP iterations run in total, over all scales (0 for a closed-form fit). Open3D's legacy
        ICP does not report its count, so it runs in calls of ``ICP_CHUNK`` (10) iterations and
        the count is exact to within 10 per scale.
    method : str
        What produced the result, e.g. ``"landmarks"``, ``"point-to-plane+tukey"``.
    seconds : float
        Wall-clock time spent (monotonic clock), s.
    history : dict
        Extra diagnostics: per-stage results, landmark residuals (mm), candidates tried.
    """

    world_T_mri: np.ndarray
    fitness: float
    inlier_rmse_mm: float
    iterations: int
    method: str
    seconds: float
    history: dict[str, Any] = field(default_factory=dict)


def as_points(points: ArrayLike, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise UsageError(f"{name} must have shape (N, 3), got {p.shape}")
    if len(p) < 3:
        raise UsageError(f"{name} has {len(p)} points; registration needs at least 3")
    if not np.all(np.isfinite(p)):
        raise UsageError(f"{name} contains NaN or inf")
    return p
