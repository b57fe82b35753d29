"""``registration`` (robust vs thesis variant) and ``nn`` (nearest neighbours, brute force vs KD-trees)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from experiments.bench.core import Context, Row, _ms

# --------------------------------------------------------------------------------------------------
# registration: robust vs thesis variant on a simulated sweep


def _errors(T: np.ndarray, T_true: np.ndarray, pts_mri: np.ndarray) -> dict[str, float]:
    from lpguide.geometry.transforms import apply, rotation_error_deg

    d = np.linalg.norm(apply(T, pts_mri) - apply(T_true, pts_mri), axis=1)
    return {"target_error_mm_max": float(d.max()), "rotation_error_deg": float(rotation_error_deg(T, T_true))}


def bench_registration(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """:func:`lpguide.registration.register`, robust vs thesis variant, seconds."""
    from lpguide.registration import register

    sw = ctx.sweep
    mesh = ctx.bone_mesh
    lm_mri = ctx.phantom.landmarks.alignment_centres
    targets = np.array(list(ctx.phantom.landmarks.interspinous_targets.values()))
    reps = ctx.size("registration_repeats")
    out: dict[str, Any] = {}
    for variant in ("thesis", "robust"):
        secs = []
        for _ in range(reps):
            t0 = time.perf_counter()
            r = register(sw["cloud_world"], mesh, sw["landmarks_world"], lm_mri, variant=variant)
            secs.append(time.perf_counter() - t0)
        out[variant] = {"seconds_median": float(np.median(secs)), "seconds": secs,
                        "fitness": r.fitness, "inlier_rmse_mm": r.inlier_rmse_mm,
                        "iterations": r.iterations, "method": r.method,
                        **_errors(r.world_T_mri, ctx.world_T_mri, targets)}
    rows = [Row("registration", "robust (landmarks + roll + p2plane Tukey ICP)",
                out["robust"]["seconds_median"], "s", "thesis (landmarks + p2p ICP)",
                out["thesis"]["seconds_median"], n=reps)]
    detail = {"cloud_points": len(sw["cloud_world"]), "sweep_frames": sw["frames"],
              "landmarks": sorted(sw["landmarks_world"]), "mri_mesh_faces": len(mesh.faces),
              "mri": "the phantom's bone mesh (no DICOM segmentation)", "repeats": reps,
              "variants": out,
              "errors": "at the interspinous targets against the true world_T_mri"}
    return rows, detail


# --------------------------------------------------------------------------------------------------
# nn: nearest neighbours, brute force vs KD-trees


def nearest_brute_force(query: np.ndarray, points: np.ndarray,
                        chunk: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Index of and distance to the nearest of ``points`` for every ``query`` row (exhaustive).

    Squared distances by ``|q|^2 - 2 q.p + |p|^2`` in chunks of ``chunk`` queries, the winner's
    distance recomputed exactly.
    """
    q = np.asarray(query, float)
    p = np.asarray(points, float)
    pp = np.einsum("ij,ij->i", p, p)
    idx = np.empty(len(q), np.int64)
    for a in range(0, len(q), chunk):
        b = q[a : a + chunk]
        d2 = pp[None, :] - 2.0 * (b @ p.T)  # + |q|^2 is the same for the whole row
        idx[a : a + chunk] = np.argmin(d2, axis=1)
    return idx, np.linalg.norm(q - p[idx], axis=1)


def nearest_open3d(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same with Open3D's KD-tree (``open3d.core.nns.NearestNeighborSearch``, build + query)."""
    import open3d as o3d

    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(points, float)))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query, float)), 1)
    return idx.numpy()[:, 0].astype(np.int64), np.sqrt(d2.numpy()[:, 0])


def nearest_ckdtree(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same with SciPy's ``cKDTree`` (build + query)."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(points).query(query, k=1)
    return i.astype(np.int64), d


def same_neighbours(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray],
                    tol_mm: float = 1e-9) -> bool:
    """Whether two searches found the same neighbours (a different index only at an exact tie)."""
    (ia, da), (ib, db) = a, b
    return bool(np.allclose(da, db, rtol=0, atol=tol_mm) and
                np.all((ia == ib) | (np.abs(da - db) <= tol_mm)))


def bench_nn(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """Nearest MRI point of every ultrasound point: brute force vs Open3D and SciPy KD-trees."""
    from lpguide.geometry.transforms import apply, invert
    from lpguide.registration import mri_bone_cloud

    pts, _ = mri_bone_cloud(ctx.bone_mesh, 1.0)
    q = apply(invert(ctx.world_T_mri), ctx.sweep["cloud_world"])  # the cloud where ICP ends
    reps = ctx.size("nn_repeats")
    res, ms = {}, {}
    for name, fn in (("brute", nearest_brute_force), ("open3d", nearest_open3d),
                     ("ckdtree", nearest_ckdtree)):
        t = []
        for _ in range(1 if name == "brute" else reps):  # the slow baseline once
            t0 = time.perf_counter()
            res[name] = fn(q, pts)
            t.append(_ms(t0))
        ms[name] = float(np.median(t))
    same = {k: same_neighbours(res["brute"], res[k]) for k in ("open3d", "ckdtree")}
    label = f"{len(q)} US -> {len(pts)} MRI points"
    rows = [Row("nn", f"Open3D KD-tree ({label})", ms["open3d"], "ms", "brute force (numpy)",
                ms["brute"], n=reps),
            Row("nn", "SciPy cKDTree", ms["ckdtree"], "ms", "brute force (numpy)", ms["brute"],
                n=reps)]
    detail = {"queries": len(q), "points": len(pts), "repeats_kd_trees": reps,
              "repeats_brute_force": 1, "ms_median": ms,
              "identical_neighbours": same,
              "median_distance_mm": float(np.median(res["brute"][1])),
              "what": "one ICP correspondence pass: each ultrasound point (mapped by the true "
                      "world_T_mri) to its nearest MRI bone point (whole surface, 1 mm); "
                      "KD-tree times include building the tree"}
    return rows, detail


# --------------------------------------------------------------------------------------------------
# robustness: registration success with displaced landmark captures, and every failure caught


def _displace(landmarks: dict, rng: np.random.Generator, max_mm: float, max_deg: float) -> dict:
    """The captures moved together by a random rigid motion about their centroid: a rotation of
    up to ``max_deg`` about a random axis and a translation of up to ``max_mm`` in a random
    direction (a capture sweep made over the wrong place, or with the probe rocked)."""
    from lpguide.geometry.transforms import apply, from_axis_angle, make_transform

    P = np.array(list(landmarks.values()))
    c = P.mean(0)
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    M = (make_transform(t=c + direction / np.linalg.norm(direction) * rng.uniform(0, max_mm))
         @ from_axis_angle(axis / np.linalg.norm(axis), rng.uniform(0, max_deg)) @ make_transform(t=-c))
    return dict(zip(landmarks, apply(M, P)))


def bench_robustness(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """Registration success (largest target error <= 2 mm) over seeded trials with the landmark
    captures displaced by up to 20 mm / 20 deg; each failure must be caught by
    :func:`lpguide.pipeline.verify_registration` (guidance withheld), never shown."""
    from lpguide.calibration import ProbeCalibration
    from lpguide.config import PipelineConfig
    from lpguide.pipeline import verify_registration
    from lpguide.registration import posterior_visible_cloud, register

    sw, mesh, ph = ctx.sweep, ctx.bone_mesh, ctx.phantom
    cfg = PipelineConfig()
    visible = posterior_visible_cloud(mesh, spacing_mm=cfg.icp.surface_spacing_mm)
    targets = np.array(list(ph.landmarks.interspinous_targets.values()))
    calib = ProbeCalibration()
    n = ctx.size("robustness_trials")
    rng = np.random.default_rng(ctx.seed + 11)
    trials, secs = [], []
    for k in range(n):
        lm = _displace(sw["landmarks_world"], rng, 20.0, 20.0)
        t0 = time.perf_counter()
        r = register(sw["cloud_world"], visible, lm, ph.landmarks.alignment_centres,
                     max_corr_mm=cfg.icp.max_corr_mm, min_fitness=cfg.icp.min_fitness)
        r, v = verify_registration(r, sw["cloud_world"], visible, ph.skin, ph.landmarks, lm,
                                   sw["poses_world"], None, calib, cfg)
        secs.append(time.perf_counter() - t0)
        err = _errors(r.world_T_mri, ctx.world_T_mri, targets)
        trials.append({"trial": k, **{key: round(val, 3) for key, val in err.items()},
                       "success": err["target_error_mm_max"] <= 2.0, "withheld": not v["ok"],
                       "problem": v["problem"], "corrected": (v["corrected"] or {}).get("hypothesis"),
                       "fitness": round(r.fitness, 4), "method": r.method})
    ok = [t["success"] for t in trials]
    failed = [t for t in trials if not t["success"]]
    caught = [t for t in failed if t["withheld"]]
    false_alarms = [t for t in trials if t["success"] and t["withheld"]]
    rows = [Row("robustness", f"success, captures displaced <= 20 mm / 20 deg ({n} trials)",
                100.0 * np.mean(ok), "%", None, None, n=n),
            Row("robustness", "failures withheld", 100.0 * len(caught) / len(failed) if failed else 100.0, "%",
                None, None, n=len(failed)),
            Row("robustness", "successes withheld (false alarms)",
                100.0 * len(false_alarms) / max(1, sum(ok)), "%", None, None, n=sum(ok)),
            Row("robustness", "register + verify", float(np.median(secs)), "s", None, None, n=n)]
    detail = {"trials": trials, "success_rate": float(np.mean(ok)), "failures": len(failed),
              "failures_withheld": len(caught), "false_alarms": len(false_alarms),
              "corrected": sum(t["corrected"] is not None for t in trials),
              "target_error_mm_max_median": float(np.median([t["target_error_mm_max"] for t in trials])),
              "displacement": "captures moved together: rotation U(0, 20) deg about a random axis through "
                              "their centroid, translation U(0, 20) mm in a random direction",
              "success": "largest interspinous-target error <= 2 mm against the true world_T_mri"}
    return rows, detail
