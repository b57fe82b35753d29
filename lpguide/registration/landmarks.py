"""The thesis' initial alignment: Kabsch on the alignment-centre landmarks (and how well it fixes
the roll about the spine's axis)."""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

from lpguide.errors import LpguideError
from lpguide.geometry.transforms import (
    DegenerateGeometryError,
    apply,
    kabsch,
)
from lpguide.landmarks import level_sort_key
from lpguide.registration.result import RegistrationResult

ROLL_WEAK_RATIO = 0.15  # landmark spread across / along the spine below this: roll weakly fixed


# --------------------------------------------------------------------------------------------------
# Landmarks


def register_landmarks(
    us_points_world: Mapping[str, ArrayLike], mri_points: Mapping[str, ArrayLike]
) -> RegistrationResult:
    """Kabsch fit of landmark pairs: the thesis' initial alignment.

    Parameters
    ----------
    us_points_world : dict level -> (3,)
        Landmarks captured with the tracked probe, ``world`` frame, mm (e.g. the alignment
        centres of L1-L4).
    mri_points : dict level -> (3,)
        The same landmarks in the ``mri`` frame, mm.

    Returns
    -------
    RegistrationResult
        ``world_T_mri`` from the levels both dicts have; ``inlier_rmse_mm`` is the RMS landmark
        residual, ``history`` holds ``levels``, ``residuals_mm`` per level and
        ``roll_conditioning`` (second / first singular value of the centred MRI landmarks; below
        ``ROLL_WEAK_RATIO`` the points are almost collinear and the roll about their line is
        weakly determined, ``history["roll_weak"]`` is then True and ``history["axis_mri"]`` is
        that line's direction).

    Raises
    ------
    LpguideError
        Fewer than 3 common levels, or the common landmarks are collinear.
    """
    t0 = time.monotonic()
    common = sorted(set(us_points_world) & set(mri_points), key=level_sort_key)
    if len(common) < 3:
        raise LpguideError(
            f"landmark registration needs at least 3 levels captured in both ultrasound and MRI; "
            f"common levels: {common or 'none'} (ultrasound: {sorted(us_points_world)}, "
            f"MRI: {sorted(mri_points)})"
        )
    P = np.array([np.asarray(mri_points[k], float).reshape(3) for k in common])
    Q = np.array([np.asarray(us_points_world[k], float).reshape(3) for k in common])
    try:
        T = kabsch(P, Q)
    except DegenerateGeometryError as err:
        raise LpguideError(f"landmarks {common} cannot define a rigid fit: {err}") from None
    res = np.linalg.norm(apply(T, P) - Q, axis=1)
    _, s, vt = np.linalg.svd(P - P.mean(axis=0))
    ratio = float(s[1] / s[0])
    return RegistrationResult(
        world_T_mri=T,
        fitness=float("nan"),
        inlier_rmse_mm=float(np.sqrt(np.mean(res**2))),
        iterations=0,
        method="landmarks",
        seconds=time.monotonic() - t0,
        history={
            "levels": common,
            "residuals_mm": dict(zip(common, res.round(3).tolist(), strict=True)),
            "roll_conditioning": ratio,
            "roll_weak": ratio < ROLL_WEAK_RATIO,
            "axis_mri": vt[0],
            "centroid_mri": P.mean(axis=0),
        },
    )
