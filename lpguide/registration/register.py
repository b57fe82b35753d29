"""Rigid registration of the ultrasound bone cloud (``world``) to the MRI bone surface (``mri``).

The result is always ``world_T_mri``: the 4x4 rigid transform that maps ``mri`` coordinates
(DICOM LPS, mm, +y posterior, +z superior) into ``world`` (tracker) coordinates, mm
(``p_world = world_T_mri @ p_mri``). It is the thesis' US_T_MRI, since the US cloud is built in
``world``.

Direction of the ICP: Open3D registers a *source* cloud onto a *target* cloud and returns
``target_T_source``. Here the source is the ultrasound cloud (``world``) and the target the MRI
cloud (``mri``), so Open3D returns ``mri_T_world`` and :func:`icp` returns its inverse. This way
Open3D's ``fitness`` is the fraction of *ultrasound* points that have an MRI point within the
correspondence distance, and point-to-plane uses the (exact, mesh-derived) MRI normals.

Three variants (see :func:`register`):

``"thesis"``
    Kabsch on the alignment-centre landmarks, then point-to-point ICP against the whole MRI bone
    surface (as in the thesis).
``"robust"``
    Landmark Kabsch (or, without usable landmarks, :func:`landmark_free_init`), the roll about the
    spine axis re-estimated with the sweep cloud (:func:`resolve_roll`), then multi-scale
    point-to-plane ICP with a Tukey kernel against the MRI surface restricted to what ultrasound
    sees (:func:`posterior_visible_cloud`). If the fitness stays below ``min_fitness`` the
    landmark-free initialisation is tried as well and the fitter result kept. Landmark captures
    that disagree with the result (e.g. a swapped level) are listed in
    ``history["landmark_outliers"]``.
``"landmark-free"``
    :func:`landmark_free_init` then the robust ICP; needs no landmark capture.

Note on the landmarks: the pairs given are whatever the captures measure (the pipeline's
``landmark_capture``: the probe's face on the skin with the MRI's skin above each alignment
centre, or the centroid of a capture's bone edges with the alignment centre itself). Either way
the four or five points lie almost on a line along the spine (they differ by a few mm of lordosis
only), so Kabsch fixes translation and the direction of the
spine axis well, but the roll about that axis poorly: with 2-3 mm capture noise it is off by tens
of degrees (even flipped by 180 deg). The thesis' point-to-point ICP converges only from about
+-45 deg of roll error and then fails with a low fitness. :func:`register_landmarks` reports the
conditioning (``history["roll_conditioning"]``, ``history["roll_weak"]``), and the robust variant
re-estimates the roll from the sweep cloud before the fine ICP.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import trimesh
from numpy.typing import ArrayLike

from lpguide.errors import LpguideError, UsageError
from lpguide.geometry.transforms import (
    apply,
)
from lpguide.landmarks import level_sort_key
from lpguide.registration.icp import icp
from lpguide.registration.initialisation import landmark_free_init, resolve_roll
from lpguide.registration.landmarks import register_landmarks
from lpguide.registration.result import RegistrationResult, as_points
from lpguide.registration.surface import surface_cloud

__all__ = ["VARIANTS", "landmark_residuals_mm", "register"]

VARIANTS = ("thesis", "robust", "landmark-free")
LANDMARK_OUTLIER_MM = 10.0  # a capture this far from its registered MRI landmark is suspect


# --------------------------------------------------------------------------------------------------
# The pipeline step


def landmark_residuals_mm(T: np.ndarray, lm_us: Mapping[str, ArrayLike] | None,
                          lm_mri: Mapping[str, ArrayLike] | None) -> dict[str, float]:
    """Distance (mm) per common level between the captured landmark and the mapped MRI one."""
    if not lm_us or not lm_mri:
        return {}
    common = sorted(set(lm_us) & set(lm_mri), key=level_sort_key)
    if not common:
        return {}
    P = np.array([np.asarray(lm_mri[k], float) for k in common])
    Q = np.array([np.asarray(lm_us[k], float) for k in common])
    return dict(zip(common, np.linalg.norm(apply(T, P) - Q, axis=1).tolist(), strict=True))


def register(
    us_world: ArrayLike,
    mri_mesh_or_cloud: trimesh.Trimesh | tuple[np.ndarray, np.ndarray | None] | np.ndarray,
    landmarks_us: Mapping[str, ArrayLike] | None = None,
    landmarks_mri: Mapping[str, ArrayLike] | None = None,
    variant: str = "robust",
    *,
    spacing_mm: float = 1.0,
    max_corr_mm: float = 3.0,
    min_fitness: float = 0.75,
) -> RegistrationResult:
    """Register the ultrasound sweep cloud to the MRI bone: ``world_T_mri``.

    Parameters
    ----------
    us_world : (N, 3) array_like
        Ultrasound bone points, ``world`` frame, mm.
    mri_mesh_or_cloud : trimesh.Trimesh or (points, normals) or (M, 3) array
        The MRI bone surface (``mri`` frame, mm). A mesh is sampled per variant: the whole
        surface (:func:`mri_bone_cloud`) for ``"thesis"``, the posterior-visible part
        (:func:`posterior_visible_cloud`) otherwise. A given cloud is used as it is.
    landmarks_us : dict level -> (3,), optional
        Alignment-centre captures, ``world`` frame, mm.
    landmarks_mri : dict level -> (3,), optional
        The same landmarks, ``mri`` frame, mm.
    variant : {"thesis", "robust", "landmark-free"}
        See the module docstring.
    spacing_mm : float
        Spacing of the MRI cloud sampled from a mesh, mm.
    max_corr_mm : float
        Final ICP correspondence distance, mm.
    min_fitness : float
        Robust variant: if the landmark-initialised result has a lower fitness, the landmark-free
        initialisation is tried too and the better result kept.

    Returns
    -------
    RegistrationResult
        ``history`` has each stage (``init``, ``roll``, ``icp``), ``landmark_residuals_mm``
        (per level, mm, distance between the capture and its MRI landmark mapped by the result)
        and ``landmark_outliers`` (levels farther than ``max(LANDMARK_OUTLIER_MM, 3 x median)``:
        likely mis-captured, e.g. a swapped level).

    Raises
    ------
    LpguideError
        The thesis variant without at least 3 common landmarks, or an unknown variant. (The
        robust variant falls back to the landmark-free initialisation instead, and records why
        in ``history["init_error"]``.)
    """
    t0 = time.monotonic()
    if variant not in VARIANTS:
        raise UsageError(f"register: variant must be one of {VARIANTS}, got {variant!r}")
    us = as_points(us_world, "ultrasound cloud")
    have_lm = bool(landmarks_us) and bool(landmarks_mri)
    hist: dict[str, Any] = {"variant": variant}

    if variant == "thesis":
        if not have_lm:
            raise LpguideError("the thesis registration needs landmark captures (landmarks_us "
                               "and landmarks_mri); use variant='landmark-free' without them")
        mp, mn = surface_cloud(mri_mesh_or_cloud, "whole", spacing_mm)
        init = register_landmarks(landmarks_us, landmarks_mri)  # type: ignore[arg-type]
        res = icp(us, mp, mn, init.world_T_mri, method="point-to-point", max_corr_mm=max_corr_mm)
        hist["init"] = {"method": init.method, "rmse_mm": init.inlier_rmse_mm, **init.history}
    else:
        mp, mn = surface_cloud(mri_mesh_or_cloud, "visible", spacing_mm)
        method = "point-to-plane" if mn is not None else "point-to-point"
        kern = "tukey" if mn is not None else None

        def fine(init_T: np.ndarray) -> RegistrationResult:
            return icp(us, mp, mn, init_T, method=method, robust_kernel=kern,
                       max_corr_mm=max_corr_mm)

        res = None
        init = None
        if variant == "robust" and have_lm:
            try:
                init = register_landmarks(landmarks_us, landmarks_mri)  # type: ignore[arg-type]
            except LpguideError as err:  # too few / degenerate landmarks: go landmark-free
                hist["init_error"] = str(err)
        if init is not None:
            hist["init"] = {"method": init.method, "rmse_mm": init.inlier_rmse_mm, **init.history}
            T = init.world_T_mri
            if init.history["roll_weak"]:
                roll = resolve_roll(us, mp, mn, T, init.history["axis_mri"],
                                    init.history["centroid_mri"])
                hist["roll"] = roll.history
                T = roll.world_T_mri
            res = fine(T)
        if res is None or res.fitness < min_fitness:
            lf = landmark_free_init(us, mp, mn)
            hist["landmark_free_init"] = {"method": lf.method, "fitness": lf.fitness}
            cand = fine(lf.world_T_mri)
            if res is None or cand.fitness > res.fitness:
                res = cand
    hist["icp"] = res.history
    resid = {k: round(v, 3) for k, v in landmark_residuals_mm(res.world_T_mri, landmarks_us, landmarks_mri).items()}
    hist["landmark_residuals_mm"] = resid
    if resid:
        limit = max(LANDMARK_OUTLIER_MM, 3.0 * float(np.median(list(resid.values()))))
        hist["landmark_outliers"] = [k for k, v in resid.items() if v > limit]
    return RegistrationResult(
        world_T_mri=res.world_T_mri, fitness=res.fitness, inlier_rmse_mm=res.inlier_rmse_mm,
        iterations=res.iterations, method=f"{variant}:{res.method}",
        seconds=time.monotonic() - t0, history=hist,
    )
