"""Realism measures of B-mode images, the same for simulated and real frames.

- Speckle SNR: mean / std of the envelope in a homogeneous tissue patch; fully developed speckle
  (Rayleigh envelope) gives 1.91. Reported on the 8-bit (log-compressed) values as they are and
  on the envelope recovered by undoing the log compression with a dynamic range (the
  simulator's own for simulated frames, an assumed one for real frames).
- Bone echo vs shadow contrast, dB: per scan line, the brightest envelope within +-0.5 mm of the
  bone surface over the mean envelope 2-10 mm below it; the median over lines.
- Intensity histogram (256 bins, normalised) and its percentiles.

The patch is picked the same way in both kinds of images (:func:`find_speckle_patch`); bone
surfaces come from the truth for simulated frames and from :func:`detect_bone_rows` (a
brightest-echo-above-a-shadow heuristic) for real ones, and from the heuristic for simulated
frames too, for a like-for-like number.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d, uniform_filter

__all__ = [
    "linearize",
    "find_speckle_patch",
    "speckle_snr",
    "detect_bone_rows",
    "bone_shadow_contrast_db",
    "histogram",
    "image_stats",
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


def bone_shadow_contrast_db(gray: np.ndarray, surface_rows: np.ndarray, sv_mm: float,
                            dynamic_range_db: float) -> float:
    """Median over lines of 20 log10(bone echo / shadow), on the linearised envelope (dB)."""
    env = linearize(gray, dynamic_range_db)
    H = env.shape[0]
    half, a, b = max(1, int(round(0.5 / sv_mm))), int(2 / sv_mm), int(10 / sv_mm)
    vals = []
    for c in np.flatnonzero(np.isfinite(surface_rows)):
        r = int(round(surface_rows[c]))
        if r + b >= H:
            continue
        echo = env[max(0, r - half) : r + half + 1, c].max()
        shadow = env[r + a : r + b, c].mean()
        vals.append(20.0 * np.log10(echo / max(shadow, 1e-12)))
    return float(np.median(vals)) if vals else float("nan")


def histogram(gray: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Normalised 256-bin histogram of 8-bit values (inside ``mask`` if given)."""
    v = np.asarray(gray)[mask] if mask is not None else np.asarray(gray).ravel()
    h = np.bincount(v.astype(np.int64).ravel(), minlength=256)[:256].astype(float)
    return h / max(h.sum(), 1.0)


def image_stats(gray: np.ndarray) -> dict[str, float]:
    """Mean, percentiles and clipped fractions of 8-bit values."""
    g = np.asarray(gray)
    p = np.percentile(g, [5, 25, 50, 75, 95])
    return {"mean": float(g.mean()), "p5": float(p[0]), "p25": float(p[1]), "median": float(p[2]),
            "p75": float(p[3]), "p95": float(p[4]), "fraction_zero": float(np.mean(g == 0)),
            "fraction_255": float(np.mean(g == 255))}
