"""The seed thesis' bone edge method (``thesis``: vectorised; ``thesis_loop``: the per-pixel loops
it describes, the benchmark's baseline). See :mod:`lpguide.imaging.edges` for the steps."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lpguide.imaging.edges.common import EdgeResult, check_image, make_result

# -----------------------------------------------------------------------------------------------
# thesis method


@dataclass(frozen=True)
class _ThesisParams:
    threshold: float
    diff: float
    keep_px: float
    n_win: int
    sigma_cols: float
    reject_px: float
    n_iter: int
    min_support: float


def _thesis_params(su: float, sv: float, threshold: float = 120.0, diff: float = 40.0,
                   keep_px: float = 50.0, keep_mm: float | None = None, window_mm: float = 2.0,
                   sigma_mm: float = 0.6, reject_mm: float = 1.5, n_iter: int = 2,
                   min_support: float = 0.3) -> _ThesisParams:
    return _ThesisParams(
        threshold=float(threshold), diff=float(diff),
        keep_px=float(keep_mm / sv) if keep_mm is not None else float(keep_px),
        n_win=max(1, int(round(window_mm / sv))), sigma_cols=max(float(sigma_mm) / su, 1e-3),
        reject_px=float(reject_mm) / sv, n_iter=int(n_iter), min_support=float(min_support))


def _gauss_taps(sigma_cols: float) -> np.ndarray:
    half = max(1, int(math.ceil(3.0 * sigma_cols)))
    x = np.arange(-half, half + 1, dtype=np.float64)
    return np.exp(-0.5 * (x / sigma_cols) ** 2)


def _thesis_select(bright: np.ndarray, trans: np.ndarray, keep_px: float) -> np.ndarray:
    near = np.isfinite(bright) & np.isfinite(trans) & (np.abs(bright - trans) <= keep_px)
    return np.where(near, bright, trans)


def _thesis_fit(kept: np.ndarray, p: _ThesisParams) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-weighted fit of the kept rows with outlier rejection (vectorised)."""
    g = _gauss_taps(p.sigma_cols)
    inl = np.isfinite(kept)
    val = np.where(inl, kept, 0.0)
    fit = np.full(kept.shape, np.nan)
    for it in range(p.n_iter + 1):
        w = inl.astype(float)
        num = np.convolve(val * w, g, mode="same")
        den = np.convolve(w, g, mode="same")
        with np.errstate(invalid="ignore", divide="ignore"):
            fit = np.where(den > 0, num / den, np.nan)
        if it < p.n_iter:
            inl = inl & (np.abs(kept - fit) <= p.reject_px)
    support = den / g.sum()
    ok = inl & (support >= p.min_support)
    return np.where(ok, fit, np.nan), ok


def edges_thesis(image: np.ndarray, spacing_mm: tuple[float, float], **params: Any) -> EdgeResult:
    """Bone edge by the seed thesis' method, vectorised (see the module docstring).

    Parameters
    ----------
    image : (H, W) uint8
        B-mode image, rows = depth.
    spacing_mm : (su, sv)
        Pixel spacing, mm per column and per row.
    **params
        ``threshold`` (gray, default 120), ``diff`` (gray, 40), ``keep_px`` (px, 50) or
        ``keep_mm``, ``window_mm`` (2.0), ``sigma_mm`` (lateral Gaussian, 0.6), ``reject_mm``
        (1.5), ``n_iter`` (2), ``min_support`` (0.3).

    Returns
    -------
    EdgeResult
        ``debug``: ``bright_rows``, ``transition_rows``, ``kept_rows``, ``fit_rows`` (W,) px,
        ``inlier`` (W,) bool, ``contrast`` (H, W) mean-above minus mean-below.
    """
    img, su, sv = check_image(image, spacing_mm)
    p = _thesis_params(su, sv, **params)
    H, W = img.shape
    # 1. bright points
    best = np.argmax(img, axis=0)
    peak = img[best, np.arange(W)]
    bright = np.where(peak >= p.threshold, best, np.nan).astype(float)
    # 2. transition points from column cumulative sums (exact integer sums)
    n = p.n_win
    csum = np.zeros((H + 1, W), np.int64)
    np.cumsum(img, axis=0, out=csum[1:])
    contrast = np.full((H, W), -np.inf)
    if H >= 2 * n + 1:
        v = np.arange(n, H - n)
        above = (csum[v] - csum[v - n]) / n
        below = (csum[v + n + 1] - csum[v + 1]) / n
        contrast[v] = above - below
    qual = contrast > p.diff
    tbest = np.argmax(np.where(qual, contrast, -np.inf), axis=0)
    trans = np.where(qual.any(axis=0), tbest, np.nan).astype(float)
    # 3. kept points, 4. Gaussian fit
    kept = _thesis_select(bright, trans, p.keep_px)
    fit, inl = _thesis_fit(kept, p)
    dbg = {"bright_rows": bright, "transition_rows": trans, "kept_rows": kept,
           "fit_rows": fit, "inlier": inl, "contrast": contrast}
    return make_result(fit, "thesis", dbg)


def edges_thesis_loop(image: np.ndarray, spacing_mm: tuple[float, float],
                      **params: Any) -> EdgeResult:
    """The thesis method with per-pixel Python loops (slow reference of :func:`edges_thesis`).

    Parameters and result as :func:`edges_thesis` (``debug`` without ``contrast``).
    """
    img, su, sv = check_image(image, spacing_mm)
    p = _thesis_params(su, sv, **params)
    H, W = img.shape
    data = img.tolist()
    n = p.n_win
    bright = [math.nan] * W
    trans = [math.nan] * W
    for u in range(W):
        best_v, best_i = 0, -1
        for v in range(H):
            if data[v][u] > best_i:
                best_v, best_i = v, data[v][u]
        if best_i >= p.threshold:
            bright[u] = float(best_v)
        best_c, best_t = -math.inf, -1
        for v in range(n, H - n):
            s_above = 0
            for k in range(v - n, v):
                s_above += data[k][u]
            s_below = 0
            for k in range(v + 1, v + n + 1):
                s_below += data[k][u]
            c = s_above / n - s_below / n
            if c > p.diff and c > best_c:
                best_c, best_t = c, v
        if best_t >= 0:
            trans[u] = float(best_t)
    kept = [math.nan] * W
    for u in range(W):
        b, t = bright[u], trans[u]
        if not math.isnan(t):
            kept[u] = b if (not math.isnan(b) and abs(b - t) <= p.keep_px) else t
    g = _gauss_taps(p.sigma_cols).tolist()
    half = len(g) // 2
    inl = [not math.isnan(k) for k in kept]
    fit = [math.nan] * W
    den = [0.0] * W
    for it in range(p.n_iter + 1):
        for u in range(W):
            num_u = 0.0
            den_u = 0.0
            for j in range(len(g)):
                c = u + half - j  # np.convolve: out[u] = sum_j x[u + half - j] g[j]
                if 0 <= c < W and inl[c]:
                    num_u += kept[c] * g[j]
                    den_u += g[j]
            den[u] = den_u
            fit[u] = num_u / den_u if den_u > 0 else math.nan
        if it < p.n_iter:
            for u in range(W):
                inl[u] = inl[u] and abs(kept[u] - fit[u]) <= p.reject_px
    gs = sum(g)
    out = [fit[u] if (inl[u] and den[u] / gs >= p.min_support) else math.nan for u in range(W)]
    dbg = {"bright_rows": np.array(bright), "transition_rows": np.array(trans),
           "kept_rows": np.array(kept), "fit_rows": np.array(out), "inlier": np.array(inl)}
    return make_result(np.array(out), "thesis_loop", dbg)
