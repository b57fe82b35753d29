"""``lpguide bench``: how fast the twin and the guidance run, each beside a baseline from the same run.

Four benchmarks. Each one times the project's method and a baseline on the same input in the same
process, so the two numbers were measured on the same machine under the same load:

``sim``
    Frames per second of the B-mode simulator (:class:`sim.ultrasound.UltrasoundSimulator`, 256
    lines x 1000 samples, over a probe sweep of the phantom). Baseline: the same simulator with
    its one batched Embree ``list_intersections`` call replaced by one call per scan line (the
    naive loop); both give bit-identical frames, which is checked.
``guidance``
    Per dynamic frame, the work of :func:`lpguide.pipeline.process` (the thesis' Algorithm 2)
    with its default settings: bone edges (``dp``), the local update (the pipeline's default
    ``PipelineConfig().local_optimisation``; the in-plane Algorithm 1 and the 6-DoF tracker are
    both timed), the trust gate, the safe regions cut by the image plane and the overlay
    drawing; p50 and p95 over simulated dynamic frames, per stage and in total. Baselines,
    replayed from the same state on the same frames: the thesis edge method written as the
    per-pixel loop it describes (``thesis_loop``; the vectorised ``thesis`` gives identical
    rows, which is checked), and the safe regions ray-cast again per frame instead of once per
    MRI. Image reading and the pose chain are not timed (they are I/O of the dataset).
``registration``
    :func:`lpguide.registration.register` of a simulated sweep cloud to the bone mesh: the
    ``robust`` variant (the pipeline's default) beside the ``thesis`` one (landmark Kabsch +
    point-to-point ICP); error against the true ``world_T_mri`` is recorded beside the time.
``nn``
    One nearest-neighbour pass of ICP (every ultrasound point to its closest MRI bone point):
    Open3D's KD-tree (and SciPy's ``cKDTree``) against a brute-force (chunked numpy) search;
    the neighbours must be identical, which is checked.

The phantom is ``kyoto-lp2a`` with a 1 mm mesh (built in a few seconds); the MRI side uses the
phantom's bone mesh directly (no DICOM, no segmentation: those are timed by
``benchmarks/foundation.py``). Nothing here asserts a time: timings are reported, never
asserted. Results are printed as one table and written as JSON with the machine's description.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from lpguide.errors import UsageError
from lpguide.io_utils import atomic_write, check_output_file

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = Path("benchmarks") / "results" / "bench.json"
PHANTOM = "kyoto-lp2a"
PHANTOM_OVERRIDES = {"mesh": {"voxel_mm": 1.0}}
SWEEP_LEVELS = ["L1", "L2", "L3", "L4", "L5", "L1/L2", "L2/L3", "L3/L4", "L4/L5"]

#: How many frames / repeats each benchmark uses: (quick, full).
SIZES = {
    "sim_frames": (20, 200),
    "sim_frames_per_line": (8, 40),
    "guidance_frames": (16, 60),
    "guidance_loop_frames": (3, 10),
    "guidance_recast_frames": (1, 3),
    "sweep_offsets": (1, 3),
    "registration_repeats": (1, 3),
    "nn_repeats": (1, 3),
}


# --------------------------------------------------------------------------------------------------
# Results


@dataclass
class Row:
    """One line of the table: a measured value beside its baseline (same run, same input).

    ``speedup`` is how many times better the value is than the baseline: ``baseline / value``
    for times, ``value / baseline`` for rates (``higher_is_better``).
    """

    benchmark: str
    name: str
    value: float
    unit: str
    baseline: str | None = None
    baseline_value: float | None = None
    higher_is_better: bool = False
    n: int = 0

    @property
    def speedup(self) -> float | None:
        if self.baseline_value is None or not self.value or not self.baseline_value:
            return None
        r = self.value / self.baseline_value
        return r if self.higher_is_better else 1.0 / r

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["speedup"] = self.speedup
        return d


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


def _pct(x: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


def format_table(rows: list[Row]) -> str:
    """The rows as a fixed-width text table."""

    def num(v: float | None) -> str:
        if v is None or not np.isfinite(v):
            return "-"
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"

    head = ("benchmark", "value", "unit", "baseline", "baseline value", "speed-up")
    body = [(f"{r.benchmark}: {r.name}", num(r.value), r.unit, r.baseline or "-",
             num(r.baseline_value), "-" if r.speedup is None else f"{r.speedup:.1f}x")
            for r in rows]
    w = [max(len(str(x[i])) for x in [head, *body]) for i in range(len(head))]
    align = ["<", ">", "<", "<", ">", ">"]
    lines = ["  ".join(f"{c:{a}{n}}" for c, a, n in zip(line, align, w)) for line in [head, *body]]
    lines.insert(1, "  ".join("-" * n for n in w))
    return "\n".join(lines)


def machine_info() -> dict[str, Any]:
    """Platform, CPU, Python and library versions, date and git commit of this run."""
    import cv2
    import open3d
    import scipy

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "open3d": open3d.__version__,
        "opencv": cv2.__version__,
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if hasattr(os, "sched_getaffinity"):
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    if hasattr(os, "getloadavg"):
        info["load_average_1min"] = round(os.getloadavg()[0], 2)
    try:
        git = ["git", "-C", str(ROOT)]
        info["git_commit"] = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True,
                                            text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


# --------------------------------------------------------------------------------------------------
# Shared inputs: one phantom, simulator and world placement for every benchmark


def _rigid(angles_deg: tuple[float, float, float], t_mm: tuple[float, float, float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()
    T[:3, 3] = t_mm
    return T


def _shifted(T: np.ndarray, dx_mm: float = 0.0, dz_mm: float = 0.0) -> np.ndarray:
    """A probe pose moved along its own array (x) and elevation (z) axes."""
    out = T.copy()
    out[:3, 3] += T[:3, 0] * dx_mm + T[:3, 2] * dz_mm
    return out


class Context:
    """Inputs built once per run and shared between benchmarks (built lazily)."""

    def __init__(self, quick: bool, seed: int = 0):
        self.quick = quick
        self.seed = seed
        self.build_s: dict[str, float] = {}
        #: the tracker's placement of the phantom (what registration should find)
        self.world_T_mri = _rigid((3.0, -2.0, 25.0), (310.0, -120.0, 950.0))

    def size(self, key: str) -> int:
        return SIZES[key][0 if self.quick else 1]

    @cached_property
    def phantom(self):
        from sim.phantom.library import build_phantom

        t0 = time.perf_counter()
        ph = build_phantom(PHANTOM, overrides=PHANTOM_OVERRIDES)
        self.build_s["phantom"] = round(time.perf_counter() - t0, 2)
        return ph

    @cached_property
    def simulator(self):
        from sim.ultrasound import UltrasoundParams, UltrasoundSimulator

        ph = self.phantom
        t0 = time.perf_counter()
        sim = UltrasoundSimulator(ph, UltrasoundParams(seed=self.seed))
        self.build_s["simulator"] = round(time.perf_counter() - t0, 2)
        return sim

    @cached_property
    def bone_mesh(self):
        return self.phantom.bone_mesh()

    @cached_property
    def sweep(self) -> dict[str, Any]:
        """A registration sweep: bone points (``world``, dp edges) and landmark captures."""
        from lpguide.geometry.transforms import apply
        from lpguide.imaging.edges import detect_edges
        from sim.ultrasound import probe_pose_over

        ph, sim = self.phantom, self.simulator
        rng = np.random.default_rng(self.seed + 1)
        t0 = time.perf_counter()
        pts, landmarks, n = [], {}, 0
        offsets = [0.0, -8.0, 8.0][: self.size("sweep_offsets")]
        for off in offsets:
            for level in SWEEP_LEVELS:
                for orient in ("horizontal", "vertical"):
                    T = probe_pose_over(ph, level, orient, lateral_offset_mm=off)
                    T = _shifted(T, float(rng.uniform(-2, 2)), float(rng.uniform(-1, 1)))
                    f = sim.simulate(T, frame_index=n)
                    n += 1
                    uv = detect_edges(f.bmode, f.pixel_spacing_mm, method="dp").points_uv
                    if not len(uv):
                        continue
                    su, sv = f.pixel_spacing_mm
                    img_mm = np.column_stack([uv[:, 0] * su, uv[:, 1] * sv, np.zeros(len(uv))])
                    p = apply(self.world_T_mri @ f.mri_T_image, img_mm)
                    pts.append(p)
                    if off == 0.0 and orient == "horizontal" and "/" not in level:
                        landmarks[level] = p.mean(axis=0)  # as the pipeline: the frame's centroid
        self.build_s["sweep"] = round(time.perf_counter() - t0, 2)
        return {"cloud_world": np.vstack(pts), "landmarks_world": landmarks, "frames": n}


# --------------------------------------------------------------------------------------------------
# sim: simulator frames per second, batched ray cast vs one call per scan line


class _Hits:
    """Stands in for an Open3D tensor: only ``.numpy()``."""

    def __init__(self, a: np.ndarray):
        self._a = a

    def numpy(self) -> np.ndarray:
        return self._a


class PerLineScene:
    """The simulator's Embree scene, cast one scan line (its elevation rays) per call.

    The naive loop the batched ``list_intersections`` call replaces: same rays, same hits.
    """

    def __init__(self, scene, lines: int):
        self._scene = scene
        self._lines = lines

    def list_intersections(self, rays):
        import open3d as o3d

        r = rays.numpy()
        L = self._lines
        out: dict[str, list[np.ndarray]] = {k: [] for k in
                                            ("t_hit", "ray_ids", "geometry_ids", "primitive_ids")}
        for line in range(L):
            ids = np.arange(line, len(r), L)  # ray index = elevation * L + line
            ans = self._scene.list_intersections(o3d.core.Tensor(np.ascontiguousarray(r[ids])))
            for k in out:
                a = ans[k].numpy()
                out[k].append(ids[a.astype(np.int64)] if k == "ray_ids" else a)
        return {k: _Hits(np.concatenate(v)) for k, v in out.items()}


def per_line_simulator(sim):
    """A copy of ``sim`` whose ray cast is one Embree call per scan line (same frames)."""
    from sim.ultrasound import UltrasoundSimulator

    sd = copy.copy(sim._sd)
    sd.scene = PerLineScene(sim._sd.scene, sim.params.lines)
    return UltrasoundSimulator(sim.phantom, sim.params, _scene=sd, _field=sim._field)


def _sim_poses(ctx: Context, n: int) -> list[np.ndarray]:
    """As ``benchmarks/ultrasound_fps.py``: over L1..L5, both orientations, lateral jitter."""
    from sim.ultrasound import probe_pose_over

    ph = ctx.phantom
    levels = [k for k in ph.levels if k in ph.landmarks.spinous_tips]
    rng = np.random.default_rng(ctx.seed)
    return [_shifted(probe_pose_over(ph, levels[i % len(levels)],
                                     "horizontal" if i % 2 == 0 else "vertical"),
                     float(rng.uniform(-3, 3))) for i in range(n)]


def bench_sim(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """Simulator frames/s and ray-cast ms, batched vs one call per scan line."""
    sim = ctx.simulator
    slow = per_line_simulator(sim)
    poses = _sim_poses(ctx, ctx.size("sim_frames"))
    for T in poses[:3]:  # warm-up
        sim.simulate(T)
        slow.simulate(T)

    # interleaved, each frame timed on its own, so that a change in the machine's load
    # falls on both alike; frames/s from the median frame time
    n_slow = ctx.size("sim_frames_per_line")
    every = max(1, len(poses) // n_slow)
    wall: dict[str, list[float]] = {"batched": [], "per_line": []}
    stages: dict[str, dict[str, list[float]]] = {"batched": {}, "per_line": {}}
    identical = True
    for i, T in enumerate(poses):
        todo = [("batched", sim)] + ([("per_line", slow)] if i % every == 0 else [])
        out = []
        for key, s in todo:
            t0 = time.perf_counter()
            f = s.simulate(T, frame_index=i)
            wall[key].append(time.perf_counter() - t0)
            out.append(f.bmode)
            for k, v in f.timings_s.items():
                stages[key].setdefault(k, []).append(1e3 * v)
        identical &= all(np.array_equal(out[0], o) for o in out[1:])
    fps = 1.0 / float(np.median(wall["batched"]))
    fps_slow = 1.0 / float(np.median(wall["per_line"]))
    ms = {k: float(np.median(v)) for k, v in stages["batched"].items()}
    ms_slow = {k: float(np.median(v)) for k, v in stages["per_line"].items()}
    n_slow = len(wall["per_line"])
    p = sim.params
    rows = [
        Row("sim", f"frames/s ({p.lines}x{p.samples}, {p.elevation_rays} rays/line, median)", fps,
            "frames/s", "ray cast per line", fps_slow, higher_is_better=True, n=len(poses)),
        Row("sim", "ray cast p50", ms["raycast"], "ms/frame", "ray cast per line",
            ms_slow["raycast"], n=len(poses)),
    ]
    detail = {
        "frames": len(poses), "frames_per_line_baseline": n_slow,
        "lines": p.lines, "samples": p.samples, "elevation_rays": p.elevation_rays,
        "frames_per_s": fps, "frames_per_s_mean": len(poses) / sum(wall["batched"]),
        "stages_ms_median": ms,
        "baseline": {"what": "one Embree list_intersections call per scan line instead of one "
                             "batched call, on every few frames, interleaved",
                     "frames_per_s": fps_slow,
                     "frames_per_s_mean": n_slow / sum(wall["per_line"]),
                     "stages_ms_median": ms_slow},
        "identical_frames": identical,
    }
    return rows, detail


# --------------------------------------------------------------------------------------------------
# guidance: the per-frame work of the pipeline on dynamic frames (Algorithm 2)


def _dynamic_poses(ctx: Context, n: int) -> list[np.ndarray]:
    """A probe held over L3/L4 (sagittal), then over L4/L5 (transverse), hand tremor of 1-2 mm."""
    from sim.ultrasound import probe_pose_over

    rng = np.random.default_rng(ctx.seed + 2)
    ph = ctx.phantom
    poses = []
    for i in range(n):
        level, orient = ("L3/L4", "vertical") if i < n // 2 else ("L4/L5", "horizontal")
        T = probe_pose_over(ph, level, orient)
        poses.append(_shifted(T, float(rng.normal(0, 2.0)), float(rng.normal(0, 0.7))))
    return poses


def bench_guidance(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """Per-frame work of the pipeline's dynamic phase (:class:`lpguide.pipeline.DynamicGuidance`,
    the code ``process`` runs), p50/p95 per stage, beside the thesis' per-frame work."""
    from types import SimpleNamespace

    from lpguide.geometry.raycast import MeshScene
    from lpguide.geometry.transforms import invert
    from lpguide.guidance.safe_region import precompute_safe_regions
    from lpguide.imaging.edges import detect_edges
    from lpguide.pipeline import DynamicGuidance, PipelineConfig

    ph, sim = ctx.phantom, ctx.simulator
    n = ctx.size("guidance_frames")
    frames = [sim.simulate(T, frame_index=i) for i, T in enumerate(_dynamic_poses(ctx, n))]
    targets = ph.landmarks.interspinous_targets
    centre = np.mean(list(targets.values()), axis=0)
    W = ctx.world_T_mri
    # the sweep's registration: ~1.4 mm and 0.7 deg off about the targets' centre
    c = _rigid((0.0, 0.0, 0.0), tuple(centre))
    T0 = W @ c @ _rigid((0.3, -0.3, 0.5), (1.0, -0.8, 0.5)) @ invert(c)
    calib = SimpleNamespace(pixel_spacing_mm=frames[0].pixel_spacing_mm)
    mode = PipelineConfig().local_optimisation
    guides = {}
    for name in dict.fromkeys([mode, "in-plane", "6dof"]):
        t0 = time.perf_counter()
        guides[name] = DynamicGuidance(T0, 0.9, 1.0, ctx.bone_mesh, ph.skin, targets, calib,
                                       PipelineConfig(local_optimisation=name),
                                       registration_frames=50)
        ctx.build_s[f"guidance_setup_{name}"] = round(time.perf_counter() - t0, 2)
    main = guides[mode]
    k = min(ctx.size("guidance_loop_frames"), n)
    m = min(ctx.size("guidance_recast_frames"), n)
    stages = ("edges", "local", "guidance")
    st_ms: dict[str, list[float]] = {key: [] for key in ("total", *stages, "guidance_valid",
                                                           "edges_thesis", "local_other")}
    states: dict[int, Any] = {}
    status, updated = [], 0
    for j, f in enumerate(frames):
        wTi = W @ f.mri_T_image
        t_s = j / 20.0  # 20 frames/s
        if j >= n - max(k, m):  # the state the baselines replay from
            states[j] = main.state()
        r = main.frame(f.bmode, wTi, t_s)
        status.append(r.status)
        updated += r.updated
        st_ms["total"].append(r.ms)
        for key in stages:
            st_ms[key].append(r.stage_ms[key])
        if r.status == "valid":
            st_ms["guidance_valid"].append(r.stage_ms["guidance"])
        for g in guides.values():  # the other local method, timed beside
            if g is not main:
                st_ms["local_other"].append(g.frame(f.bmode, wTi, t_s).stage_ms["local"])
        t0 = time.perf_counter()
        detect_edges(f.bmode, f.pixel_spacing_mm, method="thesis")
        st_ms["edges_thesis"].append(_ms(t0))
    other = next((name for name in guides if name != mode), None)

    # baselines, replayed from the same state on the last frames (where the gate is valid)
    base: dict[str, list[float]] = {"edges_thesis_loop": [], "total_thesis_loop": [],
                                    "guidance_recast": []}
    identical = True
    loop_cfg = PipelineConfig(local_optimisation=mode, edge_method="thesis_loop")
    for j in range(n - k, n):
        f = frames[j]
        main.restore(states[j])
        main.config = loop_cfg
        r = main.frame(f.bmode, W @ f.mri_T_image, j / 20.0)
        main.config = PipelineConfig(local_optimisation=mode)
        base["edges_thesis_loop"].append(r.stage_ms["edges"])
        base["total_thesis_loop"].append(r.ms)
        vec = detect_edges(f.bmode, f.pixel_spacing_mm, method="thesis")
        identical &= bool(np.allclose(r.edge_rows, vec.rows, equal_nan=True, atol=1e-9))
    bone, skin = MeshScene(ctx.bone_mesh), MeshScene(ph.skin)
    for j in range(n - m, n):
        f = frames[j]
        main.restore(states[j])
        t0 = time.perf_counter()
        main.regions = precompute_safe_regions(bone, skin, targets)  # the thesis: every frame
        recast_ms = _ms(t0)
        r = main.frame(f.bmode, W @ f.mri_T_image, j / 20.0)
        base["guidance_recast"].append(recast_ms + r.stage_ms["guidance"])

    p50 = {key: _pct(v, 50) for key, v in st_ms.items()}
    p95 = {key: _pct(v, 95) for key, v in st_ms.items()}
    b50 = {key: _pct(v, 50) for key, v in base.items()}
    b95 = {key: _pct(v, 95) for key, v in base.items()}
    loc_label = {"in-plane": "in-plane, Alg. 1", "6dof": "6-DoF filter + in-plane view"}
    rows = [
        Row("guidance", f"per frame p50 (dp edges + local {mode} + regions + overlay)",
            p50["total"], "ms", "thesis per-pixel-loop edges", b50["total_thesis_loop"], n=n),
        Row("guidance", "per frame p95", p95["total"], "ms", "thesis per-pixel-loop edges",
            b95["total_thesis_loop"], n=n),
        Row("guidance", "edges thesis vectorised p50", p50["edges_thesis"], "ms",
            "thesis per-pixel loop", b50["edges_thesis_loop"], n=n),
        Row("guidance", "edges dp p50", p50["edges"], "ms", n=n),
        Row("guidance", f"local update ({loc_label.get(mode, mode)}) p50", p50["local"], "ms", n=n),
        *([Row("guidance", f"local update ({loc_label.get(other, other)}) p50",
               p50["local_other"], "ms", n=n)] if other else []),
        Row("guidance", "gate + regions + overlay p50 (valid frames)", p50["guidance_valid"],
            "ms", "regions ray-cast per frame", b50["guidance_recast"],
            n=len(st_ms["guidance_valid"])),
    ]
    detail = {
        "frames": n, "image_shape_px": list(frames[0].bmode.shape),
        "pixel_spacing_mm": list(frames[0].pixel_spacing_mm),
        "local_optimisation": mode, "other_local_method": other,
        "stages": "lpguide.pipeline.DynamicGuidance.frame with the default PipelineConfig: "
                  "edges (dp) + local + guidance (gate + project_regions + draw_overlay) = "
                  "total; guidance_valid is guidance over the frames where the gate let the "
                  "regions be drawn; local_other is the other local method, timed beside",
        "p50_ms": p50, "p95_ms": p95,
        "mean_ms": {key: float(np.mean(v)) if v else None for key, v in st_ms.items()},
        "frames_valid": int(sum(s == "valid" for s in status)), "frames_updated": int(updated),
        "levels": list(targets),
        "baseline": {
            "what": "the same frames replayed from the same state: with the thesis edges as "
                    "the per-pixel loop (thesis_loop), and with the safe regions ray-cast again "
                    "(precompute_safe_regions) on every frame",
            "frames_thesis_loop": k, "frames_recast": m, "p50_ms": b50, "p95_ms": b95,
            "thesis_loop_rows_identical_to_vectorised": identical,
        },
        "per_frame_ms": st_ms,
    }
    return rows, detail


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
    from lpguide.registration.register import mri_bone_cloud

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


BENCHMARKS: dict[str, Callable[[Context], tuple[list[Row], dict[str, Any]]]] = {
    "sim": bench_sim,
    "guidance": bench_guidance,
    "registration": bench_registration,
    "nn": bench_nn,
}


# --------------------------------------------------------------------------------------------------
# CLI


def run_benchmarks(names: list[str], quick: bool, seed: int = 0,
                   say: Callable[[str], None] | None = None) -> tuple[list[Row], dict[str, Any]]:
    """Run the named benchmarks; returns the table rows and the JSON document."""
    ctx = Context(quick, seed)
    rows: list[Row] = []
    details: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()
    for name in names:
        if say:
            say(f"bench: {name} ...")
        t0 = time.perf_counter()
        r, d = BENCHMARKS[name](ctx)
        seconds[name] = round(time.perf_counter() - t0, 2)
        rows += r
        details[name] = d
    doc = {
        "benchmark": "lpguide bench",
        "quick": quick, "seed": seed, "benchmarks_run": names,
        "phantom": f"{PHANTOM} (1 mm mesh)",
        "machine": machine_info(),
        "note": "timings are reported, never asserted; speedup = baseline / value for times, "
                "value / baseline for rates",
        "rows": [r.to_dict() for r in rows],
        "details": details,
        "setup_s": ctx.build_s,
        "seconds": seconds,
        "total_s": round(time.perf_counter() - t_all, 2),
    }
    return rows, doc


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def add_parser(sub) -> None:
    """Register the ``bench`` subcommand on the CLI's subparsers."""
    b = sub.add_parser(
        "bench", help="benchmarks: simulator, per-frame guidance, registration, each beside a baseline",
        description="Time the simulator (frames/s), the per-frame guidance (Algorithm 2, p50/p95) "
                    "and the registration, each beside a baseline measured in the same run; "
                    "print a table and write JSON. Timings are reported, never asserted.")
    b.add_argument("--quick", action="store_true", help="fewer frames and repeats (under a minute)")
    b.add_argument("--out", type=Path, default=None,
                   help=f"JSON file to write (default {DEFAULT_OUT})")
    b.add_argument("--only", default=None, metavar="NAME,...",
                   help=f"run only these benchmarks ({', '.join(BENCHMARKS)})")
    b.add_argument("--seed", type=int, default=0, help="seed of the simulated frames (default 0)")


def _is_bench_json(path: Path) -> bool:
    """An earlier ``lpguide bench`` result (which may be replaced), not someone else's file."""
    try:
        return json.loads(path.read_text()).get("benchmark") == "lpguide bench"
    except (OSError, ValueError, AttributeError):
        return False


def cmd_bench(args: argparse.Namespace) -> int:
    names = list(BENCHMARKS)
    if args.only:
        names = [s.strip() for s in args.only.split(",") if s.strip()]
        bad = [s for s in names if s not in BENCHMARKS]
        if bad or not names:
            raise UsageError(f"--only: unknown benchmark {', '.join(bad) or '(none)'}; "
                             f"choose from {', '.join(BENCHMARKS)}")
    out = args.out
    if out is None:
        out = (ROOT / DEFAULT_OUT) if (ROOT / "benchmarks").is_dir() else DEFAULT_OUT
    check_output_file(out, owned=_is_bench_json)
    rows, doc = run_benchmarks(names, args.quick, args.seed,
                               say=lambda m: print(m, file=sys.stderr, flush=True))
    print(format_table(rows))
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n")
    print(f"written {out} ({doc['total_s']:.0f} s)")
    return 0
