"""ICP of the ultrasound cloud (source, ``world``) onto the MRI cloud (target, ``mri``) with Open3D:
point-to-point or point-to-plane, optional robust kernel, multi-scale; returns ``world_T_mri``."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike

from lpguide.errors import UsageError
from lpguide.geometry.transforms import (
    invert,
)
from lpguide.registration.result import RegistrationResult, as_points

_reg = o3d.pipelines.registration


# --------------------------------------------------------------------------------------------------
# ICP


def o3d_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, float)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, float))
    return pcd


def fit_quality(us_world: ArrayLike, mri_points: ArrayLike, world_T_mri: ArrayLike,
                max_corr_mm: float) -> tuple[float, float]:
    """``(fitness, inlier RMSE mm)`` of ``world_T_mri`` as :func:`icp` reports them (Open3D's: the
    fraction of ultrasound points with an MRI point within ``max_corr_mm``, and their RMS)."""
    ev = _reg.evaluate_registration(o3d_cloud(as_points(us_world, "us_world")),
                                    o3d_cloud(as_points(mri_points, "mri_points")),
                                    float(max_corr_mm), invert(np.asarray(world_T_mri, float)))
    return float(ev.fitness), float(ev.inlier_rmse)


def _kernel(name: str | None, k: float) -> Any:
    if name is None:
        return None
    if name == "tukey":
        return _reg.TukeyLoss(k=float(k))
    if name == "huber":
        return _reg.HuberLoss(k=float(k))
    raise UsageError(f"robust_kernel must be 'tukey', 'huber' or None, got {name!r}")


ICP_CHUNK = 10  # iterations per Open3D call (its legacy result does not report its count)


def icp_core(
    src: o3d.geometry.PointCloud,
    tgt: o3d.geometry.PointCloud,
    mri_T_world: np.ndarray,
    method: str,
    schedule: Sequence[float],
    robust_kernel: str | None,
    kernel_k_mm: float | None,
    max_iter: int,
    tol: float = 1e-6,
) -> tuple[np.ndarray, float, float, int, list[dict]]:
    """Legacy ``registration_icp`` over a correspondence schedule (mm); source US, target MRI.

    Each scale runs in calls of ``ICP_CHUNK`` iterations until a call moves the transform by less
    than ``tol`` (rotation entries and mm) or ``max_iter`` is reached, so the iteration count is
    known to within ``ICP_CHUNK``. Returns ``(mri_T_world, fitness, inlier_rmse_mm, iterations,
    per-stage history)``; fitness / rmse are Open3D's at the last scale's distance.
    """
    history = []
    its = 0
    T = np.asarray(mri_T_world, float)
    fit = rmse = float("nan")
    for d in schedule:
        if method == "point-to-point":
            est = _reg.TransformationEstimationPointToPoint(False)
        else:
            kern = _kernel(robust_kernel, kernel_k_mm if kernel_k_mm is not None else d)
            est = (_reg.TransformationEstimationPointToPlane(kern) if kern is not None
                   else _reg.TransformationEstimationPointToPlane())
        stage_its = 0
        while stage_its < max_iter:
            n = min(ICP_CHUNK, int(max_iter) - stage_its)
            crit = _reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                               max_iteration=n)
            r = _reg.registration_icp(src, tgt, float(d), T, est, crit)
            T_new = np.asarray(r.transformation, float).copy()
            stage_its += n
            moved = float(np.abs(T_new - T).max())
            T = T_new
            fit, rmse = float(r.fitness), float(r.inlier_rmse)
            if moved < tol:
                break
        its += stage_its
        history.append({"max_corr_mm": float(d), "fitness": fit, "inlier_rmse_mm": rmse,
                        "iterations": stage_its})
    return T, fit, rmse, its, history


def icp(
    us_world: ArrayLike,
    mri_points: ArrayLike,
    mri_normals: ArrayLike | None,
    init_world_T_mri: ArrayLike,
    *,
    method: str = "point-to-point",
    max_corr_mm: float = 3.0,
    robust_kernel: str | None = None,
    kernel_k_mm: float | None = None,
    max_iter: int = 60,
    multiscale: bool = True,
    schedule_mm: Sequence[float] | None = None,
) -> RegistrationResult:
    """Refine ``world_T_mri`` by ICP of the ultrasound cloud onto the MRI cloud (Open3D).

    Source = ultrasound cloud (``world``), target = MRI cloud (``mri``); Open3D's estimate
    ``mri_T_world`` is inverted so the result is ``world_T_mri``.

    Parameters
    ----------
    us_world : (N, 3) array_like
        Ultrasound bone points, ``world`` frame, mm.
    mri_points : (M, 3) array_like
        MRI bone points, ``mri`` frame, mm.
    mri_normals : (M, 3) array_like or None
        Unit outward normals of the MRI points; required for point-to-plane.
    init_world_T_mri : (4, 4) array_like
        Initial estimate (maps ``mri`` into ``world``).
    method : {"point-to-point", "point-to-plane"}
    max_corr_mm : float
        Final maximum correspondence distance, mm.
    robust_kernel : {"tukey", "huber", None}
        M-estimator of point-to-plane (Open3D's point-to-point takes no kernel).
    kernel_k_mm : float, optional
        Kernel scale, mm (default: the current correspondence distance).
    max_iter : int
        Iteration limit per scale.
    multiscale : bool
        Coarse to fine: correspondence distances ``4, 2, 1 x max_corr_mm`` (or ``schedule_mm``).
    schedule_mm : sequence of float, optional
        Explicit correspondence-distance schedule, mm (overrides ``multiscale``).

    Returns
    -------
    RegistrationResult
        ``fitness`` and ``inlier_rmse_mm`` at the final correspondence distance.
    """
    t0 = time.monotonic()
    if method not in ("point-to-point", "point-to-plane"):
        raise UsageError(f"icp: method must be 'point-to-point' or 'point-to-plane', got {method!r}")
    if method == "point-to-point" and robust_kernel is not None:
        raise UsageError("icp: Open3D's point-to-point ICP takes no robust kernel; "
                         "use method='point-to-plane' or robust_kernel=None")
    us = as_points(us_world, "ultrasound cloud")
    mp = as_points(mri_points, "MRI cloud")
    nrm = None
    if mri_normals is not None:
        nrm = np.asarray(mri_normals, float).reshape(mp.shape)
    elif method == "point-to-plane":
        raise UsageError("icp: point-to-plane needs the MRI normals")
    if schedule_mm is None:
        schedule_mm = [4 * max_corr_mm, 2 * max_corr_mm, max_corr_mm] if multiscale else [max_corr_mm]
    T, fit, rmse, its, hist = icp_core(o3d_cloud(us), o3d_cloud(mp, nrm), invert(init_world_T_mri),
                                        method, schedule_mm, robust_kernel, kernel_k_mm, max_iter)
    tag = method + (f"+{robust_kernel}" if robust_kernel else "")
    return RegistrationResult(
        world_T_mri=invert(T),
        fitness=fit,
        inlier_rmse_mm=rmse,
        iterations=its,
        method=tag,
        seconds=time.monotonic() - t0,
        history={"stages": hist},
    )
