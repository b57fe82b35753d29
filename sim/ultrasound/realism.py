"""Realism measures of B-mode images, the same for simulated and real frames.

- Speckle SNR (:func:`speckle_snr`): mean / std of the envelope in a homogeneous tissue patch
  (:func:`find_speckle_patch`); fully developed speckle (Rayleigh envelope) gives 1.91. On the
  8-bit (log-compressed) values as they are, and on the envelope recovered by undoing the log
  compression (:func:`linearize`) with a dynamic range (the simulator's own for simulated
  frames, an assumed one for real frames).
- Bone surfaces (:func:`detect_bone_rows`): a brightest-echo-above-a-shadow heuristic, applied
  alike to real and simulated frames for like-for-like numbers.
- Intensity histogram (:func:`histogram`, 256 bins, normalised).

On a common grid (:func:`to_grid`: the top ``TOP_MM`` below the transducer face, resampled to
``GRID_MM`` square pixels, so that a twin frame and a real one are compared in millimetres, not
pixels), :func:`frame_statistics` measures every statistic of :data:`STATISTICS` the same way in
both, and :func:`recording_statistics` takes their medians over a recording's frames.
:func:`target_range` is the range two real recordings span, widened by 15 % at each end: where a
twin's statistic should lie.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d, uniform_filter

__all__ = [
    "GRID_MM",
    "STATISTICS",
    "SURFACE_STATISTICS",
    "TOP_MM",
    "autocorrelation_half_width_mm",
    "echo_fwhm_mm",
    "frame_statistics",
    "recording_statistics",
    "target_range",
    "to_grid",
    "linearize",
    "find_speckle_patch",
    "speckle_snr",
    "surface_to_grid",
    "tissue_texture_db",
    "detect_bone_rows",
    "histogram",
]


def linearize(gray: np.ndarray, dynamic_range_db: float) -> np.ndarray:
    """Undo the log compression: 8-bit value -> envelope amplitude relative to white (255 -> 1)."""
    return 10.0 ** ((np.asarray(gray, float) / 255.0 - 1.0) * dynamic_range_db / 20.0)


def find_speckle_patch(gray: np.ndarray, size_px: tuple[int, int], valid: np.ndarray | None = None,
                       max_clip_fraction: float = 0.01, min_mean: float = 30.0,
                       max_mean: float = 200.0) -> tuple[int, int] | None:
    """Top-left (row, col) of the most homogeneous tissue patch of ``size_px = (rows, cols)``.

    Among windows with at most ``max_clip_fraction`` of pixels at 0 or 255, mean gray within
    ``[min_mean, max_mean]`` (mid-gray: away from the display's compressed ends) and inside ``valid`` (bool mask, optional), the one whose four quadrant means
    differ least relative to its mean. None if no window qualifies.
    """
    g = np.asarray(gray, float)
    h, w = size_px
    clip = ((g <= 0) | (g >= 255)).astype(float)
    if valid is not None:
        clip = np.maximum(clip, (~valid).astype(float))
    mean = uniform_filter(g, (h, w), mode="nearest")
    clipf = uniform_filter(clip, (h, w), mode="nearest")
    qm = [uniform_filter(g, (h // 2, w // 2), mode="nearest")]
    best, best_score = None, np.inf
    step = max(4, min(h, w) // 4)
    for r in range(0, g.shape[0] - h, step):
        for c in range(0, g.shape[1] - w, step):
            rc, cc = r + h // 2, c + w // 2
            if clipf[rc, cc] > max_clip_fraction or not min_mean <= mean[rc, cc] <= max_mean:
                continue
            quads = [qm[0][r + h // 4 + i * (h // 2), c + w // 4 + j * (w // 2)]
                     for i in (0, 1) for j in (0, 1)]
            score = np.std(quads) / mean[rc, cc]
            if score < best_score:
                best, best_score = (r, c), score
    return best


def speckle_snr(patch_gray: np.ndarray, dynamic_range_db: float) -> dict[str, float]:
    """Speckle SNR (mean / std) of a patch: on the 8-bit values and on the linearised envelope."""
    g = np.asarray(patch_gray, float)
    env = linearize(g, dynamic_range_db)
    return {"snr_8bit": float(g.mean() / g.std()), "snr_linear": float(env.mean() / env.std())}


def detect_bone_rows(gray: np.ndarray, sv_mm: float, min_peak: float = 150.0,
                     shadow_ratio: float = 0.35, margin_mm: float = 3.0) -> np.ndarray:
    """Heuristic bone surface row per column (NaN where none): a bright echo above a shadow.

    The brightest row of the column profile (smoothed 0.3 mm) below ``margin_mm`` whose value is
    at least ``min_peak`` and whose 2-10 mm below average less than ``shadow_ratio`` of it.
    """
    g = gaussian_filter1d(np.asarray(gray, float), max(0.3 / sv_mm, 0.5), axis=0)
    H, W = g.shape
    top = int(margin_mm / sv_mm)
    a, b = int(2 / sv_mm), int(10 / sv_mm)
    rows = np.full(W, np.nan)
    cs = np.vstack([np.zeros((1, W)), np.cumsum(g, axis=0)])
    for c in range(W):  # one candidate per column: fine for a few hundred columns
        col = g[top : H - b, c]
        if col.size == 0:
            continue
        r = int(np.argmax(col)) + top
        if g[r, c] < min_peak:
            continue
        below = (cs[r + b, c] - cs[r + a, c]) / (b - a)
        if below < shadow_ratio * g[r, c]:
            rows[c] = r
    return rows


def histogram(gray: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Normalised 256-bin histogram of 8-bit values (inside ``mask`` if given)."""
    v = np.asarray(gray)[mask] if mask is not None else np.asarray(gray).ravel()
    h = np.bincount(v.astype(np.int64).ravel(), minlength=256)[:256].astype(float)
    return h / max(h.sum(), 1.0)


#: The common grid: square pixels (mm) and the depth below the transducer face that is compared (mm).
GRID_MM = 0.15
TOP_MM = 45.0

#: Every statistic of :func:`frame_statistics`: key -> (what it is, unit).
STATISTICS: dict[str, tuple[str, str]] = {
    "gray_p10": ("10th percentile of the gray values", "0-255"),
    "gray_p50": ("median gray value", "0-255"),
    "gray_p90": ("90th percentile of the gray values", "0-255"),
    "gray_p99": ("99th percentile of the gray values", "0-255"),
    "gray_p99_deep": ("99th percentile of the gray values 15-45 mm deep (the brightest echoes there: "
                      "bone)", "0-255"),
    "speckle_snr": ("mean / std of the gray values in the most homogeneous 4 x 4 mm tissue patch", ""),
    "speckle_half_width_lateral_mm": ("half-width at half maximum of that patch's autocorrelation, "
                                      "laterally", "mm"),
    "speckle_half_width_axial_mm": ("the same, axially", "mm"),
    "bone_columns_fraction": ("fraction of the scan lines with a bone echo over a shadow "
                              "(detect_bone_rows)", ""),
    "bone_echo_fwhm_mm": ("axial full width at half maximum of the bone echo above its surroundings",
                          "mm"),
    "echo_to_tissue_db": ("bone echo over the tissue 2-5 mm above it (envelope)", "dB"),
    "shadow_to_tissue_db": ("the shadow 2-10 mm below the bone echo over that tissue (envelope)", "dB"),
    "depth_slope_db_per_cm": ("slope of the mean log intensity against depth, 3-45 mm", "dB/cm"),
    # at the bone surface itself (a real frame's annotation, the twin's truth), not where a
    # heuristic finds bone: what decides whether an edge detector can see it
    "surface_gray_p50": ("median over the surface's columns of the brightest gray from 0.3 mm above "
                         "to 2 mm below the known surface (annotated / true)", "0-255"),
    "surface_to_tissue_db": ("median of that echo over the tissue 2-5 mm above it (envelope)", "dB"),
    "tissue_texture_db": ("the tissue's structure in front of the bone: the spread (std) of its "
                          "1.5 x 1.5 mm block levels (envelope, dB) about each depth's median", "dB"),
}
#: The statistics that need the bone surface's rows (:func:`frame_statistics`' ``surface``).
SURFACE_STATISTICS = ("surface_gray_p50", "surface_to_tissue_db", "tissue_texture_db")
#: :func:`tissue_texture_db`'s block size, mm
TEXTURE_BLOCK_MM = 1.5


def to_grid(gray: np.ndarray, spacing_mm: tuple[float, float], grid_mm: float = GRID_MM,
            top_mm: float = TOP_MM) -> np.ndarray:
    """The top ``top_mm`` of a B-mode image (row 0 at the transducer face, ``spacing_mm`` =
    (lateral, axial) mm per pixel) resampled to square ``grid_mm`` pixels (float32): area
    averaging where the image is finer than the grid, linear interpolation where it is coarser."""
    su, sv = (float(x) for x in spacing_mm)
    rows = min(gray.shape[0], int(round(top_mm / sv)))
    g = np.asarray(gray[:rows], np.float32)
    size = (max(1, int(round(g.shape[1] * su / grid_mm))), max(1, int(round(rows * sv / grid_mm))))
    finer = su < grid_mm and sv < grid_mm
    return cv2.resize(g, size, interpolation=cv2.INTER_AREA if finer else cv2.INTER_LINEAR)


def autocorrelation_half_width_mm(patch: np.ndarray, axis: int, grid_mm: float = GRID_MM) -> float:
    """Half-width at half maximum (mm) of a patch's normalised autocorrelation (its mean removed)
    along ``axis`` (0: axial, 1: lateral): the speckle's size. NaN if it never falls to half."""
    x = np.asarray(patch, float) - float(np.mean(patch))
    F = np.fft.rfft2(x, s=(2 * x.shape[0], 2 * x.shape[1]))  # zero-padded: no wrap-around
    ac = np.fft.irfft2(F * np.conj(F), s=(2 * x.shape[0], 2 * x.shape[1]))
    if not ac[0, 0] > 0:
        return float("nan")
    prof = (ac[:, 0] if axis == 0 else ac[0, :])[: x.shape[axis]] / ac[0, 0]
    below = np.flatnonzero(prof < 0.5)
    if not len(below):
        return float("nan")
    k = int(below[0])
    a, b = prof[k - 1], prof[k]
    return float((k - 1 + (a - 0.5) / (a - b)) * grid_mm)


def echo_fwhm_mm(profile: np.ndarray, row: int, grid_mm: float = GRID_MM, window_mm: float = 3.0) -> float:
    """Axial full width at half maximum (mm) of the echo at ``row`` of a column's profile (its
    peak within 3 pixels of it), above the profile's floor (20th percentile) within
    +-``window_mm``; NaN when the echo does not fall to half inside the window."""
    w = int(round(window_mm / grid_mm))
    lo = max(0, row - w)
    seg = np.asarray(profile[lo : row + w + 1], float)
    k0 = row - lo
    k = int(np.argmax(seg[max(0, k0 - 3) : k0 + 4])) + max(0, k0 - 3)
    floor = float(np.percentile(seg, 20))
    half = floor + 0.5 * (seg[k] - floor)
    above = seg >= half
    a = k - int(np.argmin(above[k::-1])) + 1 if not above[: k + 1].all() else 0
    b = k + int(np.argmin(above[k:])) - 1 if not above[k:].all() else len(seg) - 1
    if a == 0 or b == len(seg) - 1 or seg[k] <= floor:
        return float("nan")
    left = a - (seg[a] - half) / (seg[a] - seg[a - 1])
    right = b + (seg[b] - half) / (seg[b] - seg[b + 1])
    return float((right - left) * grid_mm)


def surface_to_grid(rows_px: np.ndarray, spacing_mm: tuple[float, float], width: int,
                    grid_mm: float = GRID_MM) -> np.ndarray:
    """A surface given as a row per image column (pixels, NaN where none) as a row per column of
    the image on the grid (:func:`to_grid`, ``width`` columns), in grid pixels."""
    su, sv = (float(x) for x in spacing_mm)
    rows_px = np.asarray(rows_px, float)
    u = np.clip(np.round((np.arange(width) + 0.5) * grid_mm / su - 0.5).astype(int), 0, len(rows_px) - 1)
    return rows_px[u] * sv / grid_mm


def tissue_texture_db(env: np.ndarray, surface: np.ndarray, grid_mm: float = GRID_MM,
                      block_mm: float = TEXTURE_BLOCK_MM) -> float:
    """The tissue's structure in front of the bone: ``env`` (an envelope image on the grid)
    averaged in ``block_mm`` square blocks, in dB; only blocks that end at least 1 mm above the
    known surface in every one of their columns (tissue the beam crosses before the bone, never
    its shadow; no surface in a column: the whole column); each block row's median removed (the
    depth's own level: gain, attenuation, a brighter layer), and the standard deviation of what
    is left over the blocks of the rows with at least four of them. Speckle alone gives about
    5.6 dB / sqrt(speckle cells per block); tissue with fat, fascia and fibres more. NaN: too few
    blocks."""
    b = max(1, int(round(block_mm / grid_mm)))
    gap = int(round(1.0 / grid_mm))
    H, W = env.shape[0] // b * b, env.shape[1] // b * b
    if H == 0 or W == 0:
        return float("nan")
    level = 10.0 * np.log10(np.maximum(env[:H, :W].reshape(H // b, b, W // b, b).mean(axis=(1, 3)) ** 2, 1e-24))
    surf = np.where(np.isfinite(surface[:W]), surface[:W], np.inf).reshape(W // b, b).min(axis=1)
    bottom = (np.arange(H // b) + 1) * b  # each block row's bottom, grid rows
    ok = bottom[:, None] + gap <= surf[None, :]
    left = []
    for r in range(H // b):
        if ok[r].sum() >= 4:
            v = level[r, ok[r]]
            left.append(v - np.median(v))
    if sum(len(v) for v in left) < 8:
        return float("nan")
    return float(np.std(np.concatenate(left)))


def frame_statistics(gray_grid: np.ndarray, dynamic_range_db: float, grid_mm: float = GRID_MM,
                     surface: np.ndarray | None = None) -> dict:
    """Every statistic of :data:`STATISTICS` of one frame on the grid (:func:`to_grid`); NaN
    where the frame has none (no homogeneous patch, no bone echo). ``dynamic_range_db``: the
    log compression's range (the simulator's own; for a real scanner an assumption).
    ``surface``: the known bone surface, a grid row per grid column (:func:`surface_to_grid`),
    for :data:`SURFACE_STATISTICS` (NaN without it)."""
    g = np.asarray(gray_grid, float)
    nan = float("nan")
    out = dict.fromkeys(STATISTICS, nan)
    out["gray_p10"], out["gray_p50"], out["gray_p90"], out["gray_p99"] = (
        float(v) for v in np.percentile(g, [10, 50, 90, 99]))
    deep = g[int(round(15.0 / grid_mm)) :]
    if deep.size:
        out["gray_p99_deep"] = float(np.percentile(deep, 99))
    n = int(round(4.0 / grid_mm))
    pos = find_speckle_patch(g, (n, n))
    if pos is not None:
        patch = g[pos[0] : pos[0] + n, pos[1] : pos[1] + n]
        out["speckle_snr"] = float(patch.mean() / patch.std())
        out["speckle_half_width_lateral_mm"] = autocorrelation_half_width_mm(patch, 1, grid_mm)
        out["speckle_half_width_axial_mm"] = autocorrelation_half_width_mm(patch, 0, grid_mm)
    rows = detect_bone_rows(g, grid_mm)
    out["bone_columns_fraction"] = float(np.mean(np.isfinite(rows)))
    env = linearize(g, dynamic_range_db)
    smooth = gaussian_filter1d(g, 1.0, axis=1)  # across 3 columns: the echo, not one column's speckle
    above2, above5, below2, below10, half = (int(round(x / grid_mm)) for x in (2.0, 5.0, 2.0, 10.0, 0.5))
    widths, echo_db, shadow_db = [], [], []
    for c in np.flatnonzero(np.isfinite(rows)):
        r = int(rows[c])
        if r - above5 < 0 or r + below10 >= g.shape[0]:
            continue
        widths.append(echo_fwhm_mm(smooth[:, c], r, grid_mm))
        tissue = max(float(env[r - above5 : r - above2, c].mean()), 1e-12)
        echo_db.append(20.0 * np.log10(env[r - half : r + half + 1, c].max() / tissue))
        shadow_db.append(20.0 * np.log10(max(float(env[r + below2 : r + below10, c].mean()), 1e-12) / tissue))
    if np.any(np.isfinite(widths)):
        out["bone_echo_fwhm_mm"] = float(np.nanmedian(widths))
    if echo_db:
        out["echo_to_tissue_db"] = float(np.median(echo_db))
        out["shadow_to_tissue_db"] = float(np.median(shadow_db))
    depth_cm = np.arange(g.shape[0]) * grid_mm / 10.0
    keep = depth_cm >= 0.3  # below the skin / gel line
    if keep.sum() >= 2:
        level_db = g.mean(axis=1) / 255.0 * dynamic_range_db  # the gray value is log-compressed
        out["depth_slope_db_per_cm"] = float(np.polyfit(depth_cm[keep], level_db[keep], 1)[0])
    if surface is not None:
        peaks, ratios = [], []
        up, down = int(round(0.3 / grid_mm)), int(round(2.0 / grid_mm))
        for c in np.flatnonzero(np.isfinite(surface[: g.shape[1]])):
            r = int(round(surface[c]))
            if r - above5 < 0 or r + down >= g.shape[0]:
                continue
            k = r - up + int(np.argmax(g[r - up : r + down + 1, c]))
            peaks.append(g[k, c])
            tissue = max(float(env[r - above5 : r - above2, c].mean()), 1e-12)
            ratios.append(20.0 * np.log10(env[k, c] / tissue))
        if peaks:
            out["surface_gray_p50"] = float(np.median(peaks))
            out["surface_to_tissue_db"] = float(np.median(ratios))
        out["tissue_texture_db"] = tissue_texture_db(env, surface, grid_mm)
    return out


def recording_statistics(frames_grid: list[np.ndarray], dynamic_range_db: float,
                         grid_mm: float = GRID_MM, surfaces: list | None = None) -> dict:
    """The median over a recording's frames (on the grid) of each statistic (NaN: in none);
    ``surfaces``: per frame its known bone surface on the grid (:func:`surface_to_grid`) or None."""
    surfaces = surfaces if surfaces is not None else [None] * len(frames_grid)
    per = [frame_statistics(f, dynamic_range_db, grid_mm, sf) for f, sf in zip(frames_grid, surfaces)]
    out = {}
    for k in STATISTICS:
        v = np.array([d[k] for d in per], float)
        out[k] = float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")
    return out


def target_range(values: list[float], widen: float = 0.15) -> tuple[float, float]:
    """The range the real recordings' values span, each end moved out by ``widen`` of its own
    magnitude: where a twin's statistic should lie."""
    lo, hi = float(np.min(values)), float(np.max(values))
    return lo - widen * abs(lo), hi + widen * abs(hi)
