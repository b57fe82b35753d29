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

Note on the landmarks: the four or five alignment centres lie almost on a line along the spine
(they differ by a few mm of lordosis only), so Kabsch fixes translation and the direction of the
spine axis well, but the roll about that axis poorly: with 2-3 mm capture noise it is off by tens
of degrees (even flipped by 180 deg). The thesis' point-to-point ICP converges only from about
+-45 deg of roll error and then fails with a low fitness. :func:`register_landmarks` reports the
conditioning (``history["roll_conditioning"]``, ``history["roll_weak"]``), and the robust variant
re-estimates the roll from the sweep cloud before the fine ICP.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d
import trimesh
from numpy.typing import ArrayLike

from lpguide.errors import LpguideError, UsageError
from lpguide.geometry.transforms import (
    DegenerateGeometryError,
    apply,
    from_axis_angle,
    invert,
    kabsch,
    make_transform,
)
from lpguide.landmarks import level_sort_key
from lpguide.mri.segment import mesh_to_point_cloud

__all__ = [
    "RegistrationResult",
    "posterior_visible_cloud",
    "mri_bone_cloud",
    "register_landmarks",
    "icp",
    "resolve_roll",
    "landmark_free_init",
    "register",
    "VARIANTS",
]

VARIANTS = ("thesis", "robust", "landmark-free")
LANDMARK_OUTLIER_MM = 10.0  # a capture this far from its registered MRI landmark is suspect
ROLL_WEAK_RATIO = 0.15  # landmark spread across / along the spine below this: roll weakly fixed
_reg = o3d.pipelines.registration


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


# --------------------------------------------------------------------------------------------------
# MRI clouds


def _as_points(points: ArrayLike, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise UsageError(f"{name} must have shape (N, 3), got {p.shape}")
    if len(p) < 3:
        raise UsageError(f"{name} has {len(p)} points; registration needs at least 3")
    if not np.all(np.isfinite(p)):
        raise UsageError(f"{name} contains NaN or inf")
    return p


def _perpendicular_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to unit vector ``d``."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, d)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def posterior_visible_cloud(
    mesh: trimesh.Trimesh,
    spacing_mm: float = 1.0,
    direction: ArrayLike = (0.0, 1.0, 0.0),
    max_incidence_deg: float = 75.0,
    tilts_deg: Sequence[float] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """The part of the bone surface an ultrasound probe on the back can see (``mri`` frame, mm).

    Rays are cast from outside the mesh toward ``-direction`` on a square grid (``spacing_mm``)
    perpendicular to ``direction``; the first hit of each ray is kept if the surface faces the
    probe (angle between the outward normal and ``direction`` at most ``max_incidence_deg``).
    With ``tilts_deg``, the same is repeated for the direction tilted by each angle (degrees)
    about the two axes perpendicular to it (e.g. ``(-20, 20)`` for a probe rocked by +-20 deg), and
    the union is thinned to one point per ``spacing_mm`` voxel.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Bone surface in the ``mri`` frame (mm), outward normals.
    spacing_mm : float
        Ray grid spacing, mm.
    direction : (3,) array_like
        Direction toward the probe (default +y: posterior in DICOM LPS).
    max_incidence_deg : float
        Largest accepted angle between the surface normal and the ray back to the probe, deg.
    tilts_deg : sequence of float
        Extra tilt angles of the viewing direction, deg.

    Returns
    -------
    points : (N, 3) ndarray
        Visible surface points, ``mri`` frame, mm.
    normals : (N, 3) ndarray
        Unit outward surface normals at those points (facing the probe).
    """
    if spacing_mm <= 0:
        raise UsageError(f"posterior_visible_cloud: spacing_mm must be > 0, got {spacing_mm}")
    d0 = np.asarray(direction, dtype=float).reshape(3)
    d0 = d0 / np.linalg.norm(d0)
    verts = np.ascontiguousarray(mesh.vertices, np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)))
    centre = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    radius = 0.5 * float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0])) + 10.0
    a0, b0 = _perpendicular_basis(d0)
    dirs = [d0]
    for tilt in tilts_deg:
        if tilt == 0:
            continue
        for axis in (a0, b0):
            dirs.append(apply(from_axis_angle(axis, float(tilt)), d0[None, :])[0])
    cos_max = np.cos(np.radians(max_incidence_deg))
    pts_all, nrm_all = [], []
    g = np.arange(-radius, radius + 1e-9, spacing_mm)
    U, V = np.meshgrid(g, g, indexing="ij")
    for d in dirs:
        a, b = _perpendicular_basis(d)
        origins = centre + radius * d + U.reshape(-1, 1) * a + V.reshape(-1, 1) * b
        rays = np.hstack([origins, np.broadcast_to(-d, origins.shape)]).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
        t = ans["t_hit"].numpy().astype(float)
        n = ans["primitive_normals"].numpy().astype(float)
        hit = np.isfinite(t)
        n = n[hit]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        facing = n @ d >= cos_max
        p = origins[hit] - t[hit, None] * d
        pts_all.append(p[facing])
        nrm_all.append(n[facing])
    pts = np.concatenate(pts_all)
    nrm = np.concatenate(nrm_all)
    if len(dirs) > 1 and len(pts):
        keys = np.floor((pts - pts.min(axis=0)) / spacing_mm).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        first.sort()
        pts, nrm = pts[first], nrm[first]
    return pts, nrm


def mri_bone_cloud(
    mesh: trimesh.Trimesh, spacing_mm: float = 1.0, method: str = "uniform", seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals sampled on the whole bone surface (``mri`` frame, mm).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Bone surface, ``mri`` frame, mm.
    spacing_mm : float
        Mean point spacing, mm (``area / spacing_mm**2`` points).
    method : {"uniform", "poisson"}
        Sampling of :func:`lpguide.mri.segment.mesh_to_point_cloud` (Poisson-disk is evener but
        several times slower).
    seed : int
        Seed of Open3D's sampler (deterministic output).

    Returns
    -------
    points, normals : (N, 3) ndarrays, mm and unit vectors.
    """
    pcd = mesh_to_point_cloud(mesh, spacing_mm, method=method, seed=seed)
    return np.asarray(pcd.points, float).copy(), np.asarray(pcd.normals, float).copy()


def _cloud_from(
    mri: trimesh.Trimesh | tuple[np.ndarray, np.ndarray] | np.ndarray, kind: str, spacing_mm: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """MRI points/normals from a mesh (sampled as ``kind``) or pass a given cloud through."""
    if isinstance(mri, trimesh.Trimesh):
        if kind == "visible":
            return posterior_visible_cloud(mri, spacing_mm)
        return mri_bone_cloud(mri, spacing_mm)
    if isinstance(mri, tuple):
        pts = _as_points(mri[0], "MRI cloud")
        nrm = None if mri[1] is None else np.asarray(mri[1], float).reshape(pts.shape)
        return pts, nrm
    return _as_points(mri, "MRI cloud"), None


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


# --------------------------------------------------------------------------------------------------
# ICP


def _pcd(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, float)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, float))
    return pcd


def _kernel(name: str | None, k: float) -> Any:
    if name is None:
        return None
    if name == "tukey":
        return _reg.TukeyLoss(k=float(k))
    if name == "huber":
        return _reg.HuberLoss(k=float(k))
    raise UsageError(f"robust_kernel must be 'tukey', 'huber' or None, got {name!r}")


ICP_CHUNK = 10  # iterations per Open3D call (its legacy result does not report its count)


def _icp_core(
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
    us = _as_points(us_world, "ultrasound cloud")
    mp = _as_points(mri_points, "MRI cloud")
    nrm = None
    if mri_normals is not None:
        nrm = np.asarray(mri_normals, float).reshape(mp.shape)
    elif method == "point-to-plane":
        raise UsageError("icp: point-to-plane needs the MRI normals")
    if schedule_mm is None:
        schedule_mm = [4 * max_corr_mm, 2 * max_corr_mm, max_corr_mm] if multiscale else [max_corr_mm]
    T, fit, rmse, its, hist = _icp_core(_pcd(us), _pcd(mp, nrm), invert(init_world_T_mri),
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


def _quick_score(
    src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud, world_T_mri: np.ndarray,
    normals: bool, schedule: Sequence[float] = (12.0, 6.0, 3.0), iters: int = 15,
) -> tuple[np.ndarray, float, float]:
    """Short ICP from ``world_T_mri``; returns (refined world_T_mri, fitness at 2 mm, rmse)."""
    method = "point-to-plane" if normals else "point-to-point"
    kern = "tukey" if normals else None
    T, _, _, _, _ = _icp_core(src, tgt, invert(world_T_mri), method, schedule, kern, None, iters)
    ev = _reg.evaluate_registration(src, tgt, 2.0, T)
    return invert(T), float(ev.fitness), float(ev.inlier_rmse)


def _downsample(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    return np.asarray(_pcd(points).voxel_down_sample(voxel_mm).points, float)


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
    us = _downsample(_as_points(us_world, "ultrasound cloud"), 3.0)
    mp = _as_points(mri_points, "MRI cloud")
    nrm = None if mri_normals is None else np.asarray(mri_normals, float).reshape(mp.shape)
    src, tgt = _pcd(us), _pcd(mp, nrm)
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
    pcd = _pcd(points).voxel_down_sample(voxel)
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
    us = _as_points(us_world, "ultrasound cloud")
    mp = _as_points(mri_points, "MRI cloud")
    nrm = None if mri_normals is None else np.asarray(mri_normals, float).reshape(mp.shape)
    us_ds = _downsample(us, 3.0)
    src, tgt = _pcd(us_ds), _pcd(mp, nrm)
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
    if use_fpfh and len(cands) - 1 not in keep:
        keep = np.append(keep, len(cands) - 1)
    best = None
    scored = []
    for i in keep:
        label, T = cands[int(i)]
        Tr, fit, rmse = _quick_score(src, tgt, T, nrm is not None)
        scored.append({"candidate": label, "fitness": round(fit, 4), "rmse_mm": round(rmse, 3)})
        if best is None or (fit, -rmse) > (best[2], -best[3]):
            best = (label, Tr, fit, rmse)
    assert best is not None
    return RegistrationResult(
        world_T_mri=best[1], fitness=best[2], inlier_rmse_mm=best[3], iterations=0,
        method=f"landmark-free({best[0]})", seconds=time.monotonic() - t0,
        history={"candidates": scored, "best": best[0]},
    )


# --------------------------------------------------------------------------------------------------
# The pipeline step


def _landmark_check(T: np.ndarray, lm_us: Mapping[str, ArrayLike] | None,
                    lm_mri: Mapping[str, ArrayLike] | None) -> dict[str, float]:
    """Distance (mm) per common level between the captured landmark and the mapped MRI one."""
    if not lm_us or not lm_mri:
        return {}
    common = sorted(set(lm_us) & set(lm_mri), key=level_sort_key)
    if not common:
        return {}
    P = np.array([np.asarray(lm_mri[k], float) for k in common])
    Q = np.array([np.asarray(lm_us[k], float) for k in common])
    return dict(zip(common, np.linalg.norm(apply(T, P) - Q, axis=1).round(3).tolist(), strict=True))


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
    us = _as_points(us_world, "ultrasound cloud")
    have_lm = bool(landmarks_us) and bool(landmarks_mri)
    hist: dict[str, Any] = {"variant": variant}

    if variant == "thesis":
        if not have_lm:
            raise LpguideError("the thesis registration needs landmark captures (landmarks_us "
                               "and landmarks_mri); use variant='landmark-free' without them")
        mp, mn = _cloud_from(mri_mesh_or_cloud, "whole", spacing_mm)
        init = register_landmarks(landmarks_us, landmarks_mri)  # type: ignore[arg-type]
        res = icp(us, mp, mn, init.world_T_mri, method="point-to-point", max_corr_mm=max_corr_mm)
        hist["init"] = {"method": init.method, "rmse_mm": init.inlier_rmse_mm, **init.history}
    else:
        mp, mn = _cloud_from(mri_mesh_or_cloud, "visible", spacing_mm)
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
    resid = _landmark_check(res.world_T_mri, landmarks_us, landmarks_mri)
    hist["landmark_residuals_mm"] = resid
    if resid:
        limit = max(LANDMARK_OUTLIER_MM, 3.0 * float(np.median(list(resid.values()))))
        hist["landmark_outliers"] = [k for k, v in resid.items() if v > limit]
    return RegistrationResult(
        world_T_mri=res.world_T_mri, fitness=res.fitness, inlier_rmse_mm=res.inlier_rmse_mm,
        iterations=res.iterations, method=f"{variant}:{res.method}",
        seconds=time.monotonic() - t0, history=hist,
    )
