"""``guidance``: the pipeline's per-frame work (Algorithm 2) beside the thesis' loop and re-cast regions."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from experiments.bench.core import Context, Row, _ms, _pct, _rigid, _shifted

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
    from lpguide.calibration import ProbeCalibration
    from lpguide.geometry.raycast import MeshScene
    from lpguide.geometry.transforms import invert
    from lpguide.guidance import precompute_safe_regions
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
    h, w = frames[0].bmode.shape
    su, sv = frames[0].pixel_spacing_mm
    # the twin's frames are exact: a calibration without error (as the twin's session.json states)
    calib = ProbeCalibration(image_size_px=(w, h), field_width_mm=w * su, depth_mm=h * sv,
                             error_mm=0.0, error_deg=0.0)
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
    status, reasons, updated = [], {}, 0
    for j, f in enumerate(frames):
        wTi = W @ f.mri_T_image
        t_s = j / 20.0  # 20 frames/s
        if j >= n - max(k, m):  # the state the baselines replay from
            states[j] = main.state()
        r = main.frame(f.bmode, wTi, t_s)
        status.append(r.status)
        if r.reason:
            reasons[r.reason.split(":")[0]] = reasons.get(r.reason.split(":")[0], 0) + 1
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
        "local_optimisation": mode, "other_local_method": other, "withheld_reasons": reasons,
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
