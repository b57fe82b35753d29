"""Simulated vs real B-mode frames: speckle SNR, bone echo / shadow contrast, histograms.

Real frames: ``<shared data>/plus-spine-us/SpinePhantomFreehand.igs.mha`` (a PLUS recording of a
spine phantom; read with SimpleITK as (N, H, W)); its B-mode region is the bounding box of the
non-black pixels; its pixel size is not in the file, 0.085 mm/px is assumed (the value of the
sibling PLUS spine dataset's config) and its dynamic range is assumed to be 60 dB. Simulated
frames: the kyoto-lp2a phantom, horizontal (transverse) and vertical probe over L1..L4 (depth 4 in,
the real frames' depth range), default settings (seed 0).

Rows: each statistic of the simulated frames beside the real ones. With ``--pictures`` it also
writes ``docs/us_realism.json``, the picture ``docs/us_real_vs_sim.jpg`` (real | simulated, and
their histograms below), and the documentation pictures ``docs/us_frames_grid.jpg`` (transverse
frame over L3: depth 4/5/6 in (rows) x gain 30/60/90 (columns)) and
``docs/us_vertical_horizontal.jpg`` (vertical = sagittal over L3/L4 and horizontal = transverse
over L3, 5 in, gain 60).

    lpguide bench --only realism [--quick] [--pictures]
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import SimpleITK as sitk

from experiments.bench.core import Context, Row
from lpguide.io_utils import atomic_write
from lpguide.paths import REPO_ROOT

REAL_MM_PER_PX = 0.085
REAL_DR_DB = 60.0
ROOT = REPO_ROOT


def measure(frames: list[np.ndarray], sv_mm: float, dr_db: float, truth_rows=None) -> dict:
    from sim.ultrasound import realism as R

    size = (max(16, int(4 / sv_mm)), max(16, int(4 / sv_mm)))
    snr8, snrl, con_det, con_truth, hist = [], [], [], [], np.zeros(256)
    for i, g in enumerate(frames):
        pos = R.find_speckle_patch(g, size)
        if pos is not None:
            r, c = pos
            s = R.speckle_snr(g[r : r + size[0], c : c + size[1]], dr_db)
            snr8.append(s["snr_8bit"])
            snrl.append(s["snr_linear"])
        rows = R.detect_bone_rows(g, sv_mm)
        con_det.append(R.bone_shadow_contrast_db(g, rows, sv_mm, dr_db))
        if truth_rows is not None:
            con_truth.append(R.bone_shadow_contrast_db(g, truth_rows[i], sv_mm, dr_db))
        hist += R.histogram(g)
    allpx = np.concatenate([g.ravel() for g in frames])
    out = {
        "frames": len(frames),
        "speckle_snr_8bit": float(np.median(snr8)) if snr8 else None,
        "speckle_snr_linear": float(np.median(snrl)) if snrl else None,
        "bone_shadow_contrast_db_detected": float(np.nanmedian(con_det)) if np.any(np.isfinite(con_det)) else None,
        **{f"gray_{k}": v for k, v in R.image_stats(allpx).items()},
    }
    if truth_rows is not None:
        out["bone_shadow_contrast_db_truth"] = float(np.nanmedian(con_truth))
    return out, hist / len(frames)


def real_frames() -> list[np.ndarray]:
    from lpguide.paths import shared_data_dir

    path = shared_data_dir() / "plus-spine-us" / "SpinePhantomFreehand.igs.mha"
    a = sitk.GetArrayFromImage(sitk.ReadImage(str(path)))
    a = a.reshape(a.shape[0], a.shape[-2], a.shape[-1]) if a.ndim == 4 else a
    nz = (a > 0).any(axis=0)
    rr, cc = np.flatnonzero(nz.any(axis=1)), np.flatnonzero(nz.any(axis=0))
    return [np.ascontiguousarray(f[rr[0] : rr[-1] + 1, cc[0] : cc[-1] + 1]) for f in a]


def draw_hist(hists: list[np.ndarray], labels: list[str], size=(600, 220)) -> np.ndarray:
    w, h = size
    img = np.full((h, w, 3), 24, np.uint8)
    colors = [(80, 200, 255), (255, 160, 60)]
    top = max(float(hh[1:255].max()) for hh in hists) * 1.1
    for hh, col, lab, k in zip(hists, colors, labels, range(len(hists))):
        pts = np.stack([np.arange(256) * (w - 20) / 255 + 10,
                        h - 20 - np.minimum(hh / top, 1.0) * (h - 50)], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, col, 2, cv2.LINE_AA)
        cv2.putText(img, lab, (20 + 220 * k, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, col, 1, cv2.LINE_AA)
    cv2.putText(img, "gray 0..255 (0 and 255 bins off scale)", (10, h - 4), cv2.FONT_HERSHEY_SIMPLEX,
                0.4, (200, 200, 200), 1, cv2.LINE_AA)
    return img


def bench_realism(ctx: Context) -> tuple[list[Row], dict]:
    """The twin's default frames beside the real PLUS spine-phantom frames, statistic by statistic."""
    from sim.phantom.library import build_phantom
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over

    real = real_frames()
    real_m, real_h = measure(real, REAL_MM_PER_PX, REAL_DR_DB)
    coarse = ctx.quick
    phantom = build_phantom("kyoto-lp2a", overrides={"mesh": {"voxel_mm": 1.0}} if coarse else None)
    params = UltrasoundParams(depth_in=4, seed=0)
    sim = UltrasoundSimulator(phantom, params)
    frames, truth = [], []
    for k in ("L1", "L2", "L3", "L4"):
        for o in ("horizontal", "vertical"):
            for dx in (-4.0, 0.0, 4.0):
                T = probe_pose_over(phantom, k, o, lateral_offset_mm=dx if o == "vertical" else 0.0)
                if o == "horizontal":
                    T[:3, 3] += T[:3, 2] * dx  # elevation shift: other slices of the vertebra
                f = sim.simulate(T)
                frames.append(f.bmode)
                truth.append(f.bone_surface_px)
    sv = params.pixel_spacing_mm[1]
    sim_m, sim_h = measure(frames, sv, params.dynamic_range_db, truth)
    table = {"real": {"source": "plus-spine-us/SpinePhantomFreehand.igs.mha",
                      "assumed_mm_per_px": REAL_MM_PER_PX, "assumed_dynamic_range_db": REAL_DR_DB,
                      "image_size_px": list(real[0].shape[::-1]), **real_m},
             "sim": {"phantom": "kyoto-lp2a" + (" (coarse)" if coarse else ""),
                     "params": {"depth_in": 4, "seed": 0, "gain": params.gain,
                                "frequency_mhz": params.frequency_mhz},
                     "image_size_px": [params.lines, params.samples], **sim_m},
             "rayleigh_speckle_snr": 1.91}
    keys = ["speckle_snr_8bit", "speckle_snr_linear", "bone_shadow_contrast_db_detected",
            "gray_mean", "gray_median", "gray_p95", "gray_fraction_zero", "gray_fraction_255"]
    rows = [Row("realism", f"twin {k}", sim_m[k], "", "real frames", real_m.get(k), n=len(frames),
                ratio=False)
            for k in keys if sim_m.get(k) is not None]
    if ctx.pictures:
        atomic_write(ROOT / "docs" / "us_realism.json", json.dumps(table, indent=2) + "\n")
        _comparison_picture(real, real_h, frames, sim_h, params, ROOT / "docs" / "us_real_vs_sim.jpg")
        figures(sim, phantom, ROOT / "docs")
    return rows, table


def _comparison_picture(real, real_h, frames, sim_h, params, path: Path) -> None:
    """real | sim, both at 0.1 mm per px over the top 50 mm, histograms below."""

    def panel(g: np.ndarray, mm_px: tuple[float, float], label: str) -> np.ndarray:
        H = int(min(g.shape[0] * mm_px[1], 50.0) / 0.1)
        rows = int(round(H * 0.1 / mm_px[1]))
        img = cv2.resize(g[:rows], (int(g.shape[1] * mm_px[0] / 0.1), H), interpolation=cv2.INTER_AREA)
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        cv2.putText(img, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (80, 220, 255), 2, cv2.LINE_AA)
        return img

    a = panel(real[len(real) // 2], (REAL_MM_PER_PX, REAL_MM_PER_PX), "real (PLUS spine phantom)")
    b = panel(frames[13], params.pixel_spacing_mm, "simulated (kyoto-lp2a L3, transverse)")
    h = max(a.shape[0], b.shape[0])
    pad = lambda im: cv2.copyMakeBorder(im, 0, h - im.shape[0], 0, 0, cv2.BORDER_CONSTANT, value=0)  # noqa: E731
    top = np.hstack([pad(a), np.zeros((h, 12, 3), np.uint8), pad(b)])
    hist = draw_hist([real_h, sim_h], ["real", "simulated"], (top.shape[1], 220))
    cv2.imwrite(str(path), np.vstack([top, hist]))


def _frame_picture(bmode: np.ndarray, spacing: tuple[float, float], mm_per_px: float,
                   label: str) -> np.ndarray:
    size = (int(round(bmode.shape[1] * spacing[0] / mm_per_px)),
            int(round(bmode.shape[0] * spacing[1] / mm_per_px)))
    img = cv2.cvtColor(cv2.resize(bmode, size, interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
    cv2.putText(img, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (80, 220, 255), 1, cv2.LINE_AA)
    return img


def _grid(cells: list[list[np.ndarray]], gap: int = 8) -> np.ndarray:
    heights = [max(c.shape[0] for c in row) for row in cells]
    w = max(c.shape[1] for row in cells for c in row)
    out = np.full((sum(heights) + gap * len(cells), len(cells[0]) * (w + gap), 3), 40, np.uint8)
    y = 0
    for row, h in zip(cells, heights):
        for j, c in enumerate(row):
            out[y : y + c.shape[0], j * (w + gap) : j * (w + gap) + c.shape[1]] = c
        y += h + gap
    return out


def figures(sim, phantom, docs: Path) -> None:
    """The documentation pictures (see the module docstring)."""
    from sim.ultrasound import probe_pose_over

    T_h = probe_pose_over(phantom, "L3", "horizontal")
    cells = []
    for d in (4, 5, 6):
        row = []
        for g in (30, 60, 90):
            s = sim.replace(depth_in=d, gain=g)
            f = s.simulate(T_h)
            row.append(_frame_picture(f.bmode, f.pixel_spacing_mm, 0.25, f"{d} in, gain {g}"))
        cells.append(row)
    cv2.imwrite(str(docs / "us_frames_grid.jpg"), _grid(cells))
    s = sim.replace(depth_in=5, gain=60)
    T_v = probe_pose_over(phantom, "L3/L4", "vertical")
    fv, fh = s.simulate(T_v), s.simulate(T_h)
    pics = [_frame_picture(fv.bmode, fv.pixel_spacing_mm, 0.15, "vertical (sagittal) over L3/L4, cranial left"),
            _frame_picture(fh.bmode, fh.pixel_spacing_mm, 0.15, "horizontal (transverse) over L3")]
    cv2.imwrite(str(docs / "us_vertical_horizontal.jpg"), _grid([pics]))

