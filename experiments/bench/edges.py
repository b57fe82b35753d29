"""Bone edge detectors scored against the twin's truth, with pictures of their stages and outputs.

Simulates ~40 seeded twin frames (horizontal and vertical probe poses over L1..L5 and the
interspinous spaces, random lateral offsets, console gains 40/60/80), runs every method of
:mod:`lpguide.imaging.edges` on each, scores it against the truth bone surface
(:func:`lpguide.imaging.scoring.edge_scores`, tolerance 1 mm) and prints a table: mean error
mm, recall, precision, ms per frame, plus the speed of the per-pixel-loop thesis version against
the vectorised one. With ``--pictures``: ``docs/edges_stages.jpg`` (the thesis method's stages),
``docs/edges_methods.jpg`` (every method on one twin frame with its score) and
``docs/edges_real.jpg`` (every method on real frames of the PLUS SpinePhantomFreehand sequence).

    lpguide bench --only edges [--quick] [--pictures]
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from experiments.bench.core import Context, Row
from lpguide.imaging.edges import METHODS, edges_thesis, thesis_debug_picture
from lpguide.imaging.scoring import edge_scores
from lpguide.paths import REPO_ROOT

ROOT = REPO_ROOT
FAST = ["thesis", "dp", "canny", "threshold"]
COLORS = {"thesis": (0, 0, 255), "dp": (0, 255, 255), "canny": (255, 0, 255),
          "threshold": (255, 160, 0), "truth": (0, 255, 0)}
LEVELS = ["L1", "L2", "L3", "L4", "L5", "L1/L2", "L2/L3", "L3/L4", "L4/L5"]


def make_frames(n: int, seed: int, fine: bool, appearance: str = "ideal", gains=(40, 60, 80),
                orientations=("horizontal", "vertical"), overrides: dict | None = None) -> tuple[list, list[dict]]:
    """Simulate ``n`` seeded twin frames with the named ``appearance``
    (:mod:`sim.ultrasound.appearance`), on the anatomy it was fitted on
    (:func:`~sim.ultrasound.appearance.appearance_anatomy`); returns the SimFrames and their pose
    descriptions. The frames cycle through ``orientations``, the levels and ``gains``;
    ``overrides``: more simulator settings on top of the appearance's."""
    from experiments.bench.realism import twin_phantom
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over
    from sim.ultrasound.appearance import appearance_anatomy, appearance_overrides

    ph = twin_phantom(not fine, appearance_anatomy(appearance))
    base = UltrasoundSimulator(ph, UltrasoundParams(seed=seed, **{**appearance_overrides(appearance),
                                                                  **(overrides or {})}))
    sims = {g: base.replace(gain=float(g)) for g in gains}
    rng = np.random.default_rng(seed)
    frames, info = [], []
    for i in range(n):
        orient = orientations[i % len(orientations)]
        level = LEVELS[(i // len(orientations)) % len(LEVELS)]
        gain = gains[i % len(gains)]
        lat = float(rng.uniform(-12.0, 12.0)) if orient == "vertical" else float(rng.uniform(-6, 6))
        f = sims[gain].simulate(probe_pose_over(ph, level, orient, lateral_offset_mm=lat),
                                frame_index=i)
        frames.append(f)
        info.append({"orientation": orient, "level": level, "gain": gain, "lateral_offset_mm": lat})
    return frames, info


def dome_poses(phantom, n: int, seed: int) -> tuple[list[np.ndarray], list[float]]:
    """``n`` seeded probe poses across the bone of :func:`sim.phantom.dome.dome_phantom`
    (transverse, up to 6 mm to either side of its top) and their lateral offsets, mm."""
    from sim.ultrasound import probe_pose_over

    rng = np.random.default_rng(seed)
    lats = [float(rng.uniform(-6.0, 6.0)) for _ in range(n)]
    return [probe_pose_over(phantom, "L3", "horizontal", lateral_offset_mm=x) for x in lats], lats


def make_dome_frames(n: int, seed: int, appearance: str, gains=(60,)) -> tuple[list, list[dict]]:
    """``n`` seeded twin frames of one rounded bone under tissue (:func:`sim.phantom.dome.dome_phantom`:
    the anatomy of the real ``BoneUltrasound_L14`` recording), the probe across it
    (:func:`dome_poses`), with the named ``appearance``; like :func:`make_frames`."""
    from sim.phantom.dome import dome_phantom
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator
    from sim.ultrasound.appearance import appearance_overrides

    ph = dome_phantom()
    base = UltrasoundSimulator(ph, UltrasoundParams(seed=seed, **appearance_overrides(appearance)))
    sims = {g: base.replace(gain=float(g)) for g in gains}
    poses, lats = dome_poses(ph, n, seed)
    frames, info = [], []
    for i, (T, lat) in enumerate(zip(poses, lats)):
        gain = gains[i % len(gains)]
        frames.append(sims[gain].simulate(T, frame_index=i))
        info.append({"orientation": "horizontal", "level": "dome", "gain": gain, "lateral_offset_mm": lat})
    return frames, info


def _aspect_resize(img: np.ndarray, spacing: tuple[float, float], width: int,
                   max_depth_mm: float | None = None) -> tuple[np.ndarray, float, float]:
    """Resize to square pixels of ``width`` columns; returns it and the (x, y) scale factors."""
    su, sv = spacing
    H, W = img.shape[:2]
    if max_depth_mm is not None:
        img = img[: min(H, int(max_depth_mm / sv))]
        H = img.shape[0]
    fx = width / W
    fy = fx * sv / su
    out = cv2.resize(img, (width, max(1, int(round(H * fy)))), interpolation=cv2.INTER_AREA)
    return out, fx, fy


def _draw(pic: np.ndarray, rows: np.ndarray, fx: float, fy: float, color, r: int = 1) -> None:
    for u in np.flatnonzero(np.isfinite(rows)):
        y = int(round(rows[u] * fy))
        if 0 <= y < pic.shape[0]:
            cv2.circle(pic, (int(round((u + 0.5) * fx)), y), r, color, -1)


def _label(pic: np.ndarray, lines: list[str]) -> None:
    if not lines:
        return
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.42
    wmax = max(cv2.getTextSize(s, font, scale, 1)[0][0] for s in lines)
    cv2.rectangle(pic, (0, 0), (wmax + 8, 6 + 15 * len(lines)), (0, 0, 0), -1)
    for i, s in enumerate(lines):
        cv2.putText(pic, s, (4, 16 + 15 * i), font, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _write(path: Path, img: np.ndarray) -> int:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return path.stat().st_size


def stages_picture(f, width: int = 240, depth_mm: float = 80.0) -> np.ndarray:
    """The thesis method's stages on one frame, as in the thesis' Fig 3.5."""
    res = edges_thesis(f.bmode, f.pixel_spacing_mm)
    panels = []
    for stage, title in [("input", "input"), ("bright", "bright points (blue)"),
                         ("transition", "transition points (green)"),
                         ("kept", "kept points (red)"), ("fit", "Gaussian fit (red)")]:
        pic = thesis_debug_picture(f.bmode, res, stage=stage, radius=2)
        small, _, _ = _aspect_resize(pic, f.pixel_spacing_mm, width, depth_mm)
        _label(small, [title])
        panels.append(small)
    return np.hstack(panels)


def methods_picture(f, width: int = 224, depth_mm: float = 80.0) -> np.ndarray:
    """Every method's edge on the same frame with its score (as the thesis' Fig 3.2)."""
    gray = cv2.cvtColor(f.bmode, cv2.COLOR_GRAY2BGR)
    base, fx, fy = _aspect_resize(gray, f.pixel_spacing_mm, width, depth_mm)
    panels = []
    truth = base.copy()
    _draw(truth, f.bone_surface_px, fx, fy, COLORS["truth"])
    _label(truth, ["truth"])
    panels.append(truth)
    for m in FAST:
        res = METHODS[m](f.bmode, f.pixel_spacing_mm)
        s = edge_scores(res.rows, f.bone_surface_px, f.pixel_spacing_mm)
        pic = base.copy()
        _draw(pic, res.rows, fx, fy, COLORS[m])
        _label(pic, [m, f"err {s['edge_error_mm_mean']:.2f} mm",
                     f"R {s['edge_recall']:.2f} P {s['edge_precision']:.2f}"])
        panels.append(pic)
    return np.hstack(panels)


def real_picture(n_frames: int = 3, width: int = 200) -> tuple[np.ndarray | None, dict]:
    """Every method on a few real frames of the PLUS SpinePhantomFreehand sequence."""
    from lpguide.paths import shared_data_dir
    from lpguide.plus.device_set import image_to_probe
    from lpguide.plus.sequence import read_plus_sequence

    d = shared_data_dir() / "plus-spine-us"
    mha = d / "SpinePhantomFreehand.igs.mha"
    xml = d / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"
    if not mha.is_file() or not xml.is_file():
        return None, {}
    seq = read_plus_sequence(mha)
    imgs = np.asarray(seq.images)
    if imgs.ndim == 4:
        imgs = imgs[..., 0]
    _, spacing = image_to_probe(xml)
    spacing = (float(spacing[0]), float(spacing[1]))
    idx = np.linspace(0, len(imgs) - 1, n_frames + 2).round().astype(int)[1:-1]
    rows_out, meta = [], {"file": mha.name, "frames": idx.tolist(), "spacing_mm": spacing,
                          "image_shape": list(imgs.shape[1:]), "ms_per_frame": {}}
    for i in idx:
        img = np.ascontiguousarray(imgs[i], np.uint8)
        gray = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        base, fx, fy = _aspect_resize(gray, spacing, width)
        panels = [base.copy()]
        _label(panels[0], [f"frame {i}"])
        for m in FAST:
            t0 = time.perf_counter()
            res = METHODS[m](img, spacing)
            meta["ms_per_frame"].setdefault(m, []).append(1e3 * (time.perf_counter() - t0))
            pic = base.copy()
            _draw(pic, res.rows, fx, fy, COLORS[m])
            _label(pic, [m, f"{len(res.points_uv)} cols"])
            panels.append(pic)
        rows_out.append(np.hstack(panels))
    hmax = max(r.shape[0] for r in rows_out)
    rows_out = [np.pad(r, ((0, hmax - r.shape[0]), (0, 0), (0, 0))) for r in rows_out]
    meta["ms_per_frame"] = {k: float(np.mean(v)) for k, v in meta["ms_per_frame"].items()}
    return np.vstack(rows_out), meta


def _no_nan(x):
    """NaN -> None throughout nested dicts and lists (strict JSON)."""
    if isinstance(x, dict):
        return {k: _no_nan(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_no_nan(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def bench_edges(ctx: Context) -> tuple[list[Row], dict]:
    """Every detector on seeded twin frames against the truth; the thesis loop vs its vectorised form."""
    n_frames, n_loop, seed = ctx.size("edges_frames"), ctx.size("edges_loop_frames"), ctx.seed + 1
    t0 = time.perf_counter()
    frames, info = make_frames(n_frames, seed, False)
    sim_s = time.perf_counter() - t0
    est: dict[str, list[np.ndarray]] = {m: [] for m in FAST}
    ms: dict[str, list[float]] = {m: [] for m in FAST}
    for m in FAST:  # warm up (the compiled kernels load on first use)
        METHODS[m](frames[0].bmode, frames[0].pixel_spacing_mm)
    for f in frames:
        for m in FAST:
            t1 = time.perf_counter()
            res = METHODS[m](f.bmode, f.pixel_spacing_mm)
            ms[m].append(1e3 * (time.perf_counter() - t1))
            est[m].append(res.rows)
    true = np.stack([f.bone_surface_px for f in frames])
    spacing = frames[0].pixel_spacing_mm
    summary = {}
    for m in FAST:
        s = edge_scores(np.stack(est[m]), true, spacing)  # pooled over the points of all frames
        e = np.abs(np.stack(est[m]) - true) * spacing[1]
        s["gross_error_fraction_over_3mm"] = float(np.mean(e[np.isfinite(e)] > 3.0))
        s["ms_per_frame"] = float(np.mean(ms[m]))
        summary[m] = s
    loop = _loop_vs_vectorised(frames[:max(0, min(n_loop, len(frames)))])
    rows = []
    for m, s in summary.items():
        rows += [Row("edges", f"{m}: error vs truth, mean", s["edge_error_mm_mean"], "mm", n=len(frames)),
                 Row("edges", f"{m}: recall", s["edge_recall"], "", higher_is_better=True),
                 Row("edges", f"{m}: precision", s["edge_precision"], "", higher_is_better=True),
                 Row("edges", f"{m}: time per frame", s["ms_per_frame"], "ms")]
    if loop:
        rows.append(Row("edges", "thesis vectorised", loop["vectorised_ms_per_frame"], "ms",
                        "thesis per-pixel loop", loop["loop_ms_per_frame"], n=loop["frames"]))
    f0 = frames[0]
    out = {
        "frames": len(frames), "seed": seed, "simulate_s": round(sim_s, 2),
        "image_shape_px": list(f0.bmode.shape), "pixel_spacing_mm": list(f0.pixel_spacing_mm),
        "tolerance_mm": 1.0, "phantom": "kyoto-lp2a (1 mm mesh)",
        "pooling": "over the points of all frames, in-plane distance to the other curve "
                   "(lpguide.imaging.scoring.edge_scores): error over the detected points of "
                   "frames with bone, recall over the true surface points, precision over the "
                   "detected points; the gross fraction on the column-wise depth difference",
        "methods": summary, "thesis_loop_vs_vectorised": loop, "poses": info,
    }
    if ctx.pictures:
        out["pictures_bytes"] = _pictures(frames, info, out)
    return rows, _no_nan(out)


def _loop_vs_vectorised(frames: list) -> dict:
    """The thesis method as the per-pixel loop it describes against the vectorised one."""
    if not frames:
        return {}
    tl, tv, same = 0.0, 0.0, True
    for f in frames:
        t1 = time.perf_counter()
        a = METHODS["thesis_loop"](f.bmode, f.pixel_spacing_mm)
        tl += time.perf_counter() - t1
        t1 = time.perf_counter()
        b = edges_thesis(f.bmode, f.pixel_spacing_mm)
        tv += time.perf_counter() - t1
        same &= bool(np.allclose(a.rows, b.rows, equal_nan=True, atol=1e-9))
    n = len(frames)
    return {"frames": n, "loop_ms_per_frame": 1e3 * tl / n, "vectorised_ms_per_frame": 1e3 * tv / n,
            "speedup": tl / max(tv, 1e-12), "identical_rows": same}


def _pictures(frames: list, info: list[dict], out: dict) -> dict[str, int]:
    """docs/edges_stages.jpg, edges_methods.jpg and (with the PLUS data) edges_real.jpg."""
    pics = {}
    iv = next((i for i, d in enumerate(info) if d["orientation"] == "vertical"
               and "/" in d["level"]), 1)
    ih = next((i for i, d in enumerate(info) if d["orientation"] == "horizontal"
               and d["gain"] == 60), 0)
    pics["docs/edges_stages.jpg"] = _write(ROOT / "docs/edges_stages.jpg", stages_picture(frames[ih]))
    pics["docs/edges_methods.jpg"] = _write(
        ROOT / "docs/edges_methods.jpg",
        np.vstack([methods_picture(frames[ih]), methods_picture(frames[iv])]))
    real, meta = real_picture()
    if real is not None:
        pics["docs/edges_real.jpg"] = _write(ROOT / "docs/edges_real.jpg", real)
        out["real"] = meta
    return pics
