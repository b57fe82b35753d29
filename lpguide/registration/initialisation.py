"""Initial alignments beyond the landmarks: the roll about the spine's axis re-estimated from the
sweep cloud (:func:`resolve_roll`), and an initialisation from the clouds' shapes alone
(:func:`landmark_free_init`)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike

from lpguide.geometry.transforms import (
    from_axis_angle,
    invert,
    make_transform,
)
from lpguide.registration.icp import icp_core, o3d_cloud
from lpguide.registration.result import RegistrationResult, as_points

_reg = o3d.pipelines.registration


def _quick_score(
    src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud, world_T_mri: np.ndarray,
    normals: bool, schedule: Sequence[float] = (12.0, 6.0, 3.0), iters: int = 15,
) -> tuple[np.ndarray, float, float]:
    """Short ICP from ``world_T_mri``; returns (refined world_T_mri, fitness at 2 mm, rmse)."""
    method = "point-to-plane" if normals else "point-to-point"
    kern = "tukey" if normals else None
    T, _, _, _, _ = icp_core(src, tgt, invert(world_T_mri), method, schedule, kern, None, iters)
    ev = _reg.evaluate_registration(src, tgt, 2.0, T)
    return invert(T), float(ev.fitness), float(ev.inlier_rmse)


def _downsample(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    return np.asarray(o3d_cloud(points).voxel_down_sample(voxel_mm).points, float)


def resolve_roll(
    us_world: ArrayLike,
    mri_points: ArrayLike,
    mri_normals: ArrayLike | None,
    init_world_T_mri: ArrayLike,
    axis_mri: ArrayLike,
    centre_mri: ArrayLike,
    rolls_deg: Sequence[float] = tuple(range(-180, 180, 30)),
) -> RegistrationResult:
    """Re-estimate the roll about the spine axis that landmarks leave weakly determined.

    Candidates ``init_world_T_mri @ Rot(axis_mri, roll)`` (the rotation about the line through
    ``centre_mri`` along ``axis_mri``, ``mri`` frame, mm) are each refined by a short ICP of a
    downsampled sweep cloud; the one with the highest fitness (2 mm) wins.

    Parameters
    ----------
    us_world : (N, 3) array_like
        Ultrasound bone points, ``world`` frame, mm.
    mri_points, mri_normals : (M, 3) array_like
        MRI cloud, ``mri`` frame, mm, and its unit normals (or None: point-to-point scoring).
    init_world_T_mri : (4, 4) array_like
        Initial estimate (e.g. the landmark Kabsch), maps ``mri`` into ``world``.
    axis_mri : (3,) array_like
        Roll axis direction in ``mri`` (the landmarks' principal direction).
    centre_mri : (3,) array_like
        A point on the roll axis, ``mri`` frame, mm (the landmarks' centroid).
    rolls_deg : sequence of float
        Roll angles tried, deg (default every 30 deg around the full circle: a nearly collinear
        landmark set can even flip the roll).

    Returns
    -------
    RegistrationResult
        The best candidate's short-ICP ``world_T_mri``, fitness and rmse at 2 mm; ``history``
        lists every candidate's roll (deg) and fitness.
    """
    t0 = time.monotonic()
    us = _downsample(as_points(us_world, "ultrasound cloud"), 3.0)
    mp = as_points(mri_points, "MRI cloud")
    nrm = None if mri_normals is None else np.asarray(mri_normals, float).reshape(mp.shape)
    src, tgt = o3d_cloud(us), o3d_cloud(mp, nrm)
    c = np.asarray(centre_mri, float).reshape(3)
    best = None
    cands = []
    for roll in rolls_deg:
        R = from_axis_angle(axis_mri, float(roll))
        about = make_transform(t=c) @ R @ make_transform(t=-c)
        T, fit, rmse = _quick_score(src, tgt, np.asarray(init_world_T_mri, float) @ about,
                                    nrm is not None)
        cands.append({"roll_deg": float(roll), "fitness": fit, "rmse_mm": rmse})
        if best is None or (fit, -rmse) > (best[1], -best[2]):
            best = (T, fit, rmse)
    assert best is not None
    return RegistrationResult(best[0], best[1], best[2], 0, "roll-search",
                              time.monotonic() - t0, {"candidates": cands})


# --------------------------------------------------------------------------------------------------
# Landmark-free initialisation


def _pca(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, principal axes (columns, descending variance, right-handed) and std devs."""
    c = points.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((points - c).T))
    order = np.argsort(w)[::-1]
    v = v[:, order]
    if np.linalg.det(v) < 0:
        v[:, 2] *= -1
    return c, v, np.sqrt(np.maximum(w[order], 0))


def _fpfh(points: np.ndarray, voxel: float) -> tuple[o3d.geometry.PointCloud, Any]:
    pcd = o3d_cloud(points).voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    feat = _reg.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return pcd, feat


def landmark_free_init(
    us_world: ArrayLike,
    mri_points: ArrayLike,
    mri_normals: ArrayLike | None = None,
    *,
    shifts_mm: Sequence[float] = tuple(range(-60, 61, 15)),
    use_fpfh: bool = True,
    fpfh_voxel_mm: float = 4.0,
    top_k: int = 12,
    seed: int = 0,
) -> RegistrationResult:
    """Initial ``world_T_mri`` without landmark captures, from the clouds' shapes alone.

    1. PCA: centroid and principal axes of the sweep cloud (``world``) and the MRI cloud
       (``mri``; the posterior-visible cloud is best). Axis 1 is the spine, axes 2 and 3 lateral
       and antero-posterior; because the sweep is narrower than the MRI cloud the order of axes 2
       and 3 is tried both ways, and each ordering with the 4 proper sign flips (8 rotations).
    2. The sweep may cover only part of the MRI spine, so each rotation is also tried shifted
       along the spine axis by ``shifts_mm`` (mm).
    3. Every candidate is pre-scored by the fraction of (downsampled) sweep points within 6 mm
       of the MRI cloud; the ``top_k`` best are refined by a short ICP and scored by the
       fraction within 2 mm (ties: lower rmse).
    4. Optionally (``use_fpfh``) FPFH features + RANSAC (Open3D, seeded) give one more
       candidate, refined and scored the same way. The best candidate wins.

    Parameters
    ----------
    us_world : (N, 3) array_like
        Ultrasound bone points, ``world`` frame, mm.
    mri_points : (M, 3) array_like
        MRI bone points, ``mri`` frame, mm.
    mri_normals : (M, 3) array_like, optional
        Their outward normals (enables point-to-plane scoring ICP).
    shifts_mm : sequence of float
        Offsets along the spine axis tried for each rotation, mm.
    use_fpfh : bool
        Also try FPFH + RANSAC global registration.
    fpfh_voxel_mm : float
        Voxel size of the FPFH clouds, mm.
    top_k : int
        Number of pre-scored candidates refined by ICP.
    seed : int
        Seed of Open3D's random generator (RANSAC).

    Returns
    -------
    RegistrationResult
        ``world_T_mri`` of the best candidate after its short ICP; ``fitness`` / rmse at 2 mm;
        ``history["candidates"]`` has every candidate's label and score.
    """
    t0 = time.monotonic()
    us = as_points(us_world, "ultrasound cloud")
    mp = as_points(mri_points, "MRI cloud")
    nrm = None if mri_normals is None else np.asarray(mri_normals, float).reshape(mp.shape)
    us_ds = _downsample(us, 3.0)
    src, tgt = o3d_cloud(us_ds), o3d_cloud(mp, nrm)
    cu, Vu, su = _pca(us)
    cm, Vm, _ = _pca(mp)
    # MRI cloud restricted to the lateral band the sweep covers, for a fair centroid.
    half_width = 2.0 * su[1] if su[1] > su[2] else 2.0 * su[2]
    lat = np.abs((mp - cm) @ Vm[:, 1]) <= max(half_width, 10.0)
    cm_band = mp[lat].mean(axis=0) if lat.sum() >= 10 else cm
    cands: list[tuple[str, np.ndarray]] = []
    flips = [np.diag(f) for f in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    swap = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # proper rotation swapping axes 2, 3
    for sw_name, S in (("", np.eye(3)), ("swap23,", swap)):
        for F in flips:
            # world axes Vu map mri axes Vm @ S @ F: R maps mri -> world
            R = Vu @ (Vm @ S @ F).T
            for sh in shifts_mm:
                c_mri = cm_band + sh * Vm[:, 0]
                T = make_transform(R, cu - R @ c_mri)
                cands.append((f"pca:{sw_name}flip{np.diag(F).astype(int).tolist()},shift{sh:g}", T))
    if use_fpfh:
        o3d.utility.random.seed(int(seed))
        s_pcd, s_feat = _fpfh(us, fpfh_voxel_mm)
        t_pcd, t_feat = _fpfh(mp, fpfh_voxel_mm)
        dist = 1.5 * fpfh_voxel_mm
        ransac = _reg.registration_ransac_based_on_feature_matching(
            s_pcd, t_pcd, s_feat, t_feat, True, dist,
            _reg.TransformationEstimationPointToPoint(False), 3,
            [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             _reg.CorrespondenceCheckerBasedOnDistance(dist)],
            _reg.RANSACConvergenceCriteria(100000, 0.999))
        cands.append(("fpfh-ransac", invert(np.asarray(ransac.transformation, float))))
    # cheap pre-score (no ICP): fraction of sweep points within 6 mm; refine the top_k only
    pre = np.array([_reg.evaluate_registration(src, tgt, 6.0, invert(T)).fitness for _, T in cands])
    keep = np.argsort(-pre, kind="stable")[: max(1, int(top_k))]
    if use_fpfh:
        # the RANSAC candidate last, whatever its pre-score: Open3D's RANSAC is not repeatable
        # under multithreading even seeded (isl-org/Open3D#7475), so it must not decide the
        # order in which the repeatable PCA candidates are tried
        keep = np.append(keep[keep != len(cands) - 1], len(cands) - 1)
    best = None
    scored = []
    for i in keep:
        label, T = cands[int(i)]
        Tr, fit, rmse = _quick_score(src, tgt, T, nrm is not None)
        scored.append({"candidate": label, "fitness": round(fit, 4), "rmse_mm": round(rmse, 3)})
        # a later candidate must fit better by more than rounding: two that converged to the
        # same answer keep the first (so the repeatable one wins a tie with RANSAC's)
        if best is None or fit > best[2] + 1e-4 or (fit >= best[2] - 1e-4 and rmse < best[3] - 1e-3):
            best = (label, Tr, fit, rmse)
    assert best is not None
    return RegistrationResult(
        world_T_mri=best[1], fitness=best[2], inlier_rmse_mm=best[3], iterations=0,
        method=f"landmark-free({best[0]})", seconds=time.monotonic() - t0,
        history={"candidates": scored, "best": best[0]},
    )
