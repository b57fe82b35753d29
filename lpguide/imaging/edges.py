"""Bone edge detection in B-mode frames.

Every detector takes a gray uint8 B-mode image ``(H, W)`` in the ``image`` frame (row v = depth,
column u = scan line) and its pixel spacing ``(su, sv)`` mm per column and per row, and returns an
:class:`EdgeResult`: the fractional row of the first bone surface per column (NaN where it
sees no bone), the same as points ``(u, v)`` px, and its intermediate arrays.

Methods (:data:`METHODS`, picked by :func:`detect_edges`):

``thesis``
    The seed thesis' method, vectorised with column cumulative sums. Read as follows:

    1. *Bright point* of a column: its brightest pixel if that is at least ``threshold``
       (gray 0-255; the topmost on ties), else none.
    2. *Transition point* of a column: the row v whose mean intensity over ``window_mm`` above
       (rows ``v - n .. v - 1``) exceeds the mean over ``window_mm`` below (rows
       ``v + 1 .. v + n``) by more than ``diff`` (40 gray levels): bright above, dark shadow
       below. Of the qualifying rows the one with the largest difference is taken (rows without
       both full windows are not considered).
    3. *Kept point*: the bright point if it lies within ``keep_px`` (50 px, in pixels of the
       image as the thesis states it; ``keep_mm`` overrides it in mm) of the transition point,
       else the transition point; a column without a transition point keeps nothing.
    4. *Gaussian fit*: the kept rows are smoothed across columns by a normalised Gaussian-
       weighted average (``sigma_mm`` lateral, over the columns that have a kept point); kept
       points farther than ``reject_mm`` from the fit are rejected as outliers and the fit is
       redone on the rest (``n_iter`` times); columns where the inliers carry less than
       ``min_support`` of the kernel's weight are dropped (isolated points). The result is the
       fit at the inlier columns.

``thesis_loop``
    The same, with per-pixel Python loops as the thesis describes it (the benchmark's baseline;
    equal to ``thesis`` up to float rounding; slow: use small images).

``dp``
    Dynamic programming of a bone path across the columns (after Foroughi et al. 2007): a
    per-pixel bone score from the smoothed echo intensity, the darkness of the shadow below
    (mean intensity below relative to above, by cumulative sums) and the "last bright before
    dark" cue (the pixel is brighter than anything in the few mm below it); a Viterbi pass over
    the columns (vectorised over rows) with a penalty per mm of row jump between neighbouring
    columns (capped: a larger jump costs ``jump_cost``) and a "no bone" state per column, so
    that the path may leave the bone over the interspinous space. The path's rows are refined
    to the echo peak (parabolic sub-pixel fit); runs shorter than ``min_run_mm`` are dropped and
    ``trim_mm`` is cut off the interior ends of each run (the lateral beam width spreads an
    echo past the bone's end).

``canny``
    Baseline: ``cv2.Canny`` edges of the smoothed image; per column the deepest edge pixel that
    has a bright echo just above it and a dark shadow below it (the edge found is the echo's
    lower flank, so it sits below the surface by about half the echo's thickness).

``threshold``
    Baseline: per column the deepest pixel of the smoothed image at or above ``threshold``.

:func:`auto_crop_bmode` finds the B-mode region on a console screen capture when there is no
preset for it (see :mod:`lpguide.hardware.screen_layout`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numba
import numpy as np

__all__ = [
    "EdgeResult",
    "METHODS",
    "DEFAULT_METHOD",
    "detect_edges",
    "edges_thesis",
    "edges_thesis_loop",
    "edges_dp",
    "bone_score",
    "edges_canny",
    "edges_threshold",
    "thesis_debug_picture",
    "auto_crop_bmode",
]


@dataclass
class EdgeResult:
    """Detected bone surface of one B-mode frame.

    Attributes
    ----------
    rows : (W,) float
        Fractional row v (px) of the bone surface per column u; NaN where no bone is detected.
    points_uv : (N, 2) float
        ``(u, v)`` px of the detected points (the finite entries of ``rows``).
    method : str
        Name of the method that produced it.
    debug : dict
        Intermediate arrays (method-specific; e.g. the thesis' ``bright_rows``,
        ``transition_rows``, ``kept_rows``, ``fit_rows``, each (W,) px with NaN).
    """

    rows: np.ndarray
    points_uv: np.ndarray
    method: str
    debug: dict[str, Any] = field(default_factory=dict)


def _result(rows: np.ndarray, method: str, debug: dict[str, Any]) -> EdgeResult:
    rows = np.asarray(rows, float)
    u = np.flatnonzero(np.isfinite(rows))
    pts = np.stack([u.astype(float), rows[u]], axis=1) if len(u) else np.zeros((0, 2))
    return EdgeResult(rows=rows, points_uv=pts, method=method, debug=debug)


def _check(image: np.ndarray, spacing_mm: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"image must be a 2-D uint8 gray image, got {img.dtype} {img.shape}")
    su, sv = (float(s) for s in spacing_mm)
    if not (su > 0 and sv > 0):
        raise ValueError(f"pixel spacing must be positive, got {spacing_mm}")
    return np.ascontiguousarray(img), su, sv


def _window_sums(csum: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column sums over rows ``lo .. hi - 1`` (clipped to the image) from ``csum`` (H+1, W).

    ``lo`` and ``hi`` are (H,) row bounds; returns the (H, W) sums and the (H, 1) row counts.
    """
    H = csum.shape[0] - 1
    lo = np.clip(lo, 0, H)
    hi = np.clip(hi, 0, H)
    hi = np.maximum(hi, lo)
    return csum[hi] - csum[lo], (hi - lo)[:, None]


def _deepest(mask: np.ndarray) -> np.ndarray:
    """Row of the deepest True per column of an (H, W) mask; NaN where none."""
    H = mask.shape[0]
    last = H - 1 - np.argmax(mask[::-1], axis=0)
    return np.where(mask.any(axis=0), last, np.nan).astype(float)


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
    img, su, sv = _check(image, spacing_mm)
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
    return _result(fit, "thesis", dbg)


def edges_thesis_loop(image: np.ndarray, spacing_mm: tuple[float, float],
                      **params: Any) -> EdgeResult:
    """The thesis method with per-pixel Python loops (slow reference of :func:`edges_thesis`).

    Parameters and result as :func:`edges_thesis` (``debug`` without ``contrast``).
    """
    img, su, sv = _check(image, spacing_mm)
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
    return _result(np.array(out), "thesis_loop", dbg)


def thesis_debug_picture(image: np.ndarray, result: EdgeResult, stage: str = "all",
                         radius: int = 1) -> np.ndarray:
    """The thesis method's stages drawn on the image, in the thesis' colours.

    Parameters
    ----------
    image : (H, W) uint8 gray B-mode image.
    result : EdgeResult of :func:`edges_thesis` (or ``thesis_loop``).
    stage : ``"bright"`` (blue), ``"transition"`` (green), ``"kept"`` (red), ``"fit"`` (the
        Gaussian fit, red line), ``"input"`` (nothing drawn) or ``"all"`` (blue, green, red
        points and the fit in yellow).
    radius : dot radius, px.

    Returns
    -------
    (H, W, 3) uint8 BGR picture.
    """
    img = np.asarray(image, np.uint8)
    pic = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    d = result.debug
    layers = {"bright": [("bright_rows", (255, 0, 0))],
              "transition": [("transition_rows", (0, 255, 0))],
              "kept": [("kept_rows", (0, 0, 255))], "fit": [], "input": [],
              "all": [("bright_rows", (255, 0, 0)), ("transition_rows", (0, 255, 0)),
                      ("kept_rows", (0, 0, 255))]}
    if stage not in layers:
        raise ValueError(f"stage must be one of {sorted(layers)}, got {stage!r}")
    for key, color in layers[stage]:
        rows = np.asarray(d.get(key, []), float)
        for u in np.flatnonzero(np.isfinite(rows)):
            cv2.circle(pic, (int(u), int(round(rows[u]))), radius, color, -1)
    if stage in ("fit", "all"):
        draw_rows(pic, result.rows, (0, 0, 255) if stage == "fit" else (0, 255, 255), 1)
    return pic


def draw_rows(pic: np.ndarray, rows: np.ndarray | None, color: tuple[int, int, int],
              thickness: int = 1, max_jump_px: float = 12.0) -> None:
    """Draw a per-column row curve (an edge) on ``pic`` as polylines, broken at NaN and at
    jumps over ``max_jump_px``; nothing when ``rows`` is None."""
    if rows is None:
        return
    rows = np.asarray(rows, float)
    u = np.flatnonzero(np.isfinite(rows))
    if not len(u):
        return
    brk = np.flatnonzero((np.diff(u) > 1) | (np.abs(np.diff(rows[u])) > max_jump_px)) + 1
    for seg in np.split(u, brk):
        pts = np.stack([seg, np.round(rows[seg])], axis=1).astype(np.int32)
        if len(seg) == 1:
            cv2.circle(pic, tuple(int(a) for a in pts[0]), thickness, color, -1)
        else:
            cv2.polylines(pic, [pts.reshape(-1, 1, 2)], False, color, thickness, cv2.LINE_AA)


# -----------------------------------------------------------------------------------------------
# dynamic programming


def _smooth(img: np.ndarray, su: float, sv: float, sigma_u_mm: float,
            sigma_v_mm: float) -> np.ndarray:
    su_px, sv_px = max(sigma_u_mm / su, 0.3), max(sigma_v_mm / sv, 0.3)
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigmaX=su_px, sigmaY=sv_px,
                            borderType=cv2.BORDER_REFLECT)


def bone_score(image: np.ndarray, spacing_mm: tuple[float, float], *, sigma_u_mm: float = 0.4,
               sigma_v_mm: float = 0.3, gap_mm: float = 0.8, shadow_mm: float = 8.0,
               above_mm: float = 3.0, bright_ref: float = 160.0,
               shadow_pow: float = 1.0, deep_mm: float = 20.0) -> dict[str, np.ndarray]:
    """Per-pixel bone score of the ``dp`` method, in [0, 1].

    ``score = intensity * shadow * last_bright``, with ``intensity = min(I / bright_ref, 1)``
    (I the Gaussian-smoothed image), ``shadow = clip(1 - below / above, 0, 1)`` (mean of I over
    ``shadow_mm`` starting ``gap_mm`` below the pixel, and over ``above_mm`` ending ``gap_mm``
    above it; via column cumulative sums) times the same for the mean over the next
    ``deep_mm - shadow_mm`` below (see :func:`_shadow_numpy`) and ``last_bright = clip(I / max_below - 1, 0, 1)``
    (``max_below`` the largest I in the ``shadow_mm`` below: the pixel is the last bright echo
    before the dark).

    Parameters
    ----------
    image : (H, W) uint8; spacing_mm : (su, sv) mm.
    sigma_u_mm, sigma_v_mm : smoothing, mm (lateral, axial).
    gap_mm, shadow_mm, above_mm : window geometry, mm.
    bright_ref : gray level counted as a fully bright echo.

    Returns
    -------
    dict of (H, W) float32 arrays: ``smooth``, ``intensity``, ``shadow``, ``last_bright``,
    ``score``.
    """
    img, su, sv = _check(image, spacing_mm)
    H, W = img.shape
    Is = _smooth(img, su, sv, sigma_u_mm, sigma_v_mm)
    g = max(1, int(round(gap_mm / sv)))
    nb = max(2, int(round(shadow_mm / sv)))
    na = max(2, int(round(above_mm / sv)))
    nd = max(0, int(round(deep_mm / sv)) - nb)
    shadow = _shadow_compiled(np.ascontiguousarray(Is, np.float32), g, nb, na, nd)
    # max over the rows v + g .. v + g + nb - 1 (a forward-looking running maximum)
    pad = np.concatenate([Is, np.zeros((g + nb, W), np.float32)], axis=0)
    mx = cv2.dilate(pad, np.ones((nb, 1), np.uint8), anchor=(0, 0),
                    borderType=cv2.BORDER_CONSTANT, borderValue=0)
    max_below = mx[g : g + H]
    inten, last, score = _combine_compiled(np.ascontiguousarray(Is, np.float32),
                                           np.ascontiguousarray(max_below, np.float32), shadow,
                                           float(bright_ref), float(shadow_pow))
    return {"smooth": Is, "intensity": inten, "shadow": shadow, "last_bright": last,
            "score": score}


@numba.njit(cache=True)
def _combine_compiled(Is: np.ndarray, max_below: np.ndarray, shadow: np.ndarray, bright_ref: float,
                      shadow_pow: float):  # pragma: no cover - compiled
    """``intensity = min(I / bright_ref, 1)``, ``last = clip(I / max(max_below, 1) - 1, 0, 1)``
    and ``score = intensity * shadow ** shadow_pow * last``, in one pass."""
    H, W = Is.shape
    inten = np.empty((H, W), np.float32)
    last = np.empty((H, W), np.float32)
    score = np.empty((H, W), np.float32)
    for v in range(H):
        for u in range(W):
            i = Is[v, u]
            a = min(i / bright_ref, 1.0)
            b = min(max(i / max(max_below[v, u], 1.0) - 1.0, 0.0), 1.0)
            sh = shadow[v, u] if shadow_pow == 1.0 else shadow[v, u] ** shadow_pow
            inten[v, u], last[v, u], score[v, u] = a, b, a * sh * b
    return inten, last, score


def _shadow_numpy(Is: np.ndarray, g: int, nb: int, na: int, nd: int) -> np.ndarray:
    """The shadow evidence of :func:`bone_score` per pixel (numpy reference).

    ``clip(1 - below / above, 0, 1)`` with ``below`` the mean of ``Is`` over the ``nb`` rows from
    ``g`` below the pixel and ``above`` the mean over the ``na`` rows ending ``g`` above it (0
    where fewer than a quarter of those rows lie in the image: no evidence at the skin or the
    bottom); times ``clip(1 - deep / above, 0, 1)``, ``deep`` the mean over the next ``nd`` rows
    after the ``nb`` (bone's shadow persists; an anechoic pocket such as the CSF under the dura
    is dark for a few mm only), where at least a quarter of those rows lie in the image.
    """
    H, W = Is.shape
    csum = np.zeros((H + 1, W), np.float64)
    np.cumsum(Is, axis=0, out=csum[1:])
    v = np.arange(H)
    s_b, c_b = _window_sums(csum, v + g, v + g + nb)
    s_a, c_a = _window_sums(csum, v - g - na, v - g)
    below = s_b / np.maximum(c_b, 1)
    above = s_a / np.maximum(c_a, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        shadow = np.clip(1.0 - below / np.maximum(above, 1.0), 0.0, 1.0)
    shadow = np.where((c_b >= nb // 4) & (c_a >= na // 4), shadow, 0.0)
    if nd > 0:
        s_d, c_d = _window_sums(csum, v + g + nb, v + g + nb + nd)
        with np.errstate(invalid="ignore", divide="ignore"):
            deep = np.clip(1.0 - (s_d / np.maximum(c_d, 1)) / np.maximum(above, 1.0), 0.0, 1.0)
        shadow = shadow * np.where(c_d >= nd // 4, deep, 1.0)
    return shadow.astype(np.float32)


@numba.njit(cache=True)
def _shadow_compiled(Is: np.ndarray, g: int, nb: int, na: int,
                     nd: int) -> np.ndarray:  # pragma: no cover - compiled
    """:func:`_shadow_numpy` compiled (numba), row by row over the columns' cumulative sums."""
    H, W = Is.shape
    out = np.zeros((H, W), np.float32)
    c = np.zeros((H + 1, W))
    for v in range(H):
        for u in range(W):
            c[v + 1, u] = c[v, u] + Is[v, u]
    for v in range(H):
        lo_b, hi_b = min(max(v + g, 0), H), min(max(v + g + nb, 0), H)
        lo_a, hi_a = min(max(v - g - na, 0), H), min(max(v - g, 0), H)
        hi_b, hi_a = max(hi_b, lo_b), max(hi_a, lo_a)
        n_b, n_a = hi_b - lo_b, hi_a - lo_a
        if n_b < nb // 4 or n_a < na // 4:
            continue
        lo_d, hi_d = min(max(v + g + nb, 0), H), min(max(v + g + nb + nd, 0), H)
        hi_d = max(hi_d, lo_d)
        use_deep = nd > 0 and hi_d - lo_d >= nd // 4
        for u in range(W):
            below = (c[hi_b, u] - c[lo_b, u]) / max(n_b, 1)
            above = max((c[hi_a, u] - c[lo_a, u]) / max(n_a, 1), 1.0)
            sh = min(max(1.0 - below / above, 0.0), 1.0)
            if use_deep:
                deep = (c[hi_d, u] - c[lo_d, u]) / max(hi_d - lo_d, 1)
                sh *= min(max(1.0 - deep / above, 0.0), 1.0)
            out[v, u] = sh
    return out


@numba.njit(cache=True)
def _viterbi_compiled(cost: np.ndarray, K: int, step_cost: np.ndarray, jump_cost: float,
                      switch_cost: float) -> np.ndarray:  # pragma: no cover - compiled
    """:func:`_viterbi_numpy` compiled (numba), the same recursion and the same tie-breaking."""
    H, W = cost.shape
    D = cost[:, 0] + switch_cost
    new = np.empty(H)
    Dn = 0.0
    back = np.empty((H, W), np.int32)
    back_n = np.empty(W, np.int32)
    back[:, 0] = -1
    back_n[0] = -1
    for u in range(1, W):
        imin = 0
        for v in range(1, H):
            if D[v] < D[imin]:
                imin = v
        jump = D[imin] + jump_cost
        from_n = Dn + switch_cost
        for v in range(H):
            best = 1e300
            prev = -1
            for j in range(2 * K + 1):
                vv = v + j - K
                if 0 <= vv < H:
                    c = D[vv] + step_cost[j]
                    if c < best:
                        best, prev = c, vv
            if jump < best:
                best, prev = jump, imin
            if from_n < best:
                best, prev = from_n, -1
            back[v, u] = prev
            new[v] = best + cost[v, u]
        leave_b = D[imin] + switch_cost
        if Dn <= leave_b:
            back_n[u] = -1
        else:
            back_n[u] = imin
            Dn = leave_b
        D[:] = new
    path = np.full(W, -1, np.int64)
    imin = 0
    for v in range(1, H):
        if D[v] < D[imin]:
            imin = v
    state = imin if D[imin] + switch_cost < Dn else -1
    for u in range(W - 1, -1, -1):
        path[u] = state
        state = back[state, u] if state >= 0 else back_n[u]
    return path


def _viterbi(cost: np.ndarray, K: int, step_cost: np.ndarray, jump_cost: float,
             switch_cost: float) -> np.ndarray:
    """Best path over columns of a (H, W) bone cost with a zero-cost "no bone" state.

    Returns (W,) int rows, -1 where the path is in the "no bone" state. Runs the compiled
    recursion (:func:`_viterbi_compiled`, ~1 ms for 1000 x 256); :func:`_viterbi_numpy` is the
    same in numpy (one vectorised step per column), kept as the readable reference.
    """
    return _viterbi_compiled(np.ascontiguousarray(cost, np.float64), int(K),
                             np.ascontiguousarray(step_cost, np.float64), float(jump_cost),
                             float(switch_cost))


def _viterbi_numpy(cost: np.ndarray, K: int, step_cost: np.ndarray, jump_cost: float,
                   switch_cost: float) -> np.ndarray:
    """Best path over columns of a (H, W) bone cost with a zero-cost "no bone" state (numpy).

    Per column ``u`` and row ``v``: ``D[v] = cost[v, u] + min(D_prev[v + k] + step_cost[k]
    (|k| <= K), min(D_prev) + jump_cost, D_none + switch_cost)``; the "no bone" state costs
    nothing to stay in and ``switch_cost`` to enter or leave (also at the image borders).
    Returns (W,) int rows, -1 where the path is in the "no bone" state.
    """
    H, W = cost.shape
    offs = np.arange(-K, K + 1)
    BIG = np.float64(1e18)
    D = cost[:, 0].astype(np.float64) + switch_cost  # entering bone from "none" at the border
    Dn = 0.0
    back = np.empty((H, W), np.int32)  # previous row, or -1 = from "none"
    back_n = np.empty(W, np.int32)  # previous row for the none state, -1 = from none
    back[:, 0] = -1
    back_n[0] = -1
    rows = np.arange(H)
    for u in range(1, W):
        padded = np.full(H + 2 * K, BIG)
        padded[K : K + H] = D
        # cand[j, v] = D[v + offs[j]] + step_cost[j]
        idx = rows[None, :] + (offs + K)[:, None]
        cand = padded[idx] + step_cost[:, None]
        j = np.argmin(cand, axis=0)
        best = cand[j, rows]
        prev = rows + offs[j]
        imin = int(np.argmin(D))
        jump = D[imin] + jump_cost
        use_j = jump < best
        best = np.where(use_j, jump, best)
        prev = np.where(use_j, imin, prev)
        from_n = Dn + switch_cost
        use_n = from_n < best
        best = np.where(use_n, from_n, best)
        prev = np.where(use_n, -1, prev)
        back[:, u] = prev
        stay_n, leave_b = Dn, D[imin] + switch_cost
        back_n[u] = -1 if stay_n <= leave_b else imin
        Dn = min(stay_n, leave_b)
        D = best + cost[:, u]
    path = np.full(W, -1, np.int64)
    imin = int(np.argmin(D))
    state = imin if D[imin] + switch_cost < Dn else -1  # leaving bone at the border costs too
    for u in range(W - 1, -1, -1):
        path[u] = state
        state = int(back[state, u]) if state >= 0 else int(back_n[u])
    return path


def _crossing(Is: np.ndarray, u: np.ndarray, v0: np.ndarray, level: np.ndarray, step: int,
              reach: int) -> np.ndarray:
    """Fractional row where column ``u``'s profile first falls below ``level`` going from row
    ``v0`` in direction ``step`` (-1 up, +1 down), within ``reach`` rows (else the reach)."""
    H = Is.shape[0]
    steps = np.arange(1, reach + 1)
    rows = np.clip(v0[:, None] + step * steps[None, :], 0, H - 1)
    vals = Is[rows, u[:, None]].astype(float)
    below = vals < level[:, None]
    k = np.where(below.any(axis=1), np.argmax(below, axis=1), reach - 1)
    n = np.arange(len(u))
    y_out = vals[n, k]
    y_in = np.where(k > 0, vals[n, np.maximum(k - 1, 0)], Is[v0, u].astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(y_in > y_out, (y_in - level) / (y_in - y_out), 1.0)
    return v0 + step * (k + np.clip(t, 0.0, 1.0))


def _refine_echo(Is: np.ndarray, path: np.ndarray, r: int, reach: int,
                 thick_correct: bool = True, nominal_pct: float = 20.0,
                 level_frac: float = 0.5) -> np.ndarray:
    """Place each path column's bone surface on its echo.

    The row moves to the brightest smoothed pixel within ``+-r`` rows of the path (sub-pixel by
    a parabola). With ``thick_correct``, an echo thicker than the frame's nominal echo (the
    ``nominal_pct`` percentile of the echoes' full widths at half maximum: a surface normal to
    the beam) is a surface smeared in depth across the slice thickness or the beam width, whose
    first arrival is its top: the row becomes ``upper half-maximum + nominal / 2`` (never below
    the peak), which equals the peak for a nominal echo.
    """
    H, W = Is.shape
    rows = np.full(W, np.nan)
    u = np.flatnonzero(path >= 0)
    if not len(u):
        return rows
    win = np.clip(path[u][:, None] + np.arange(-r, r + 1)[None, :], 0, H - 1)
    vals = Is[win, u[:, None]]
    k = np.argmax(vals, axis=1)
    v0 = win[np.arange(len(u)), k]
    ym = Is[np.clip(v0 - 1, 0, H - 1), u].astype(float)
    y0 = Is[v0, u].astype(float)
    yp = Is[np.clip(v0 + 1, 0, H - 1), u].astype(float)
    den = ym - 2 * y0 + yp
    with np.errstate(invalid="ignore", divide="ignore"):
        dv = np.where(den < 0, 0.5 * (ym - yp) / den, 0.0)
    peak = v0 + np.clip(dv, -0.5, 0.5)
    if thick_correct and len(u) >= 5:
        half = level_frac * y0
        up = _crossing(Is, u, v0, half, -1, reach)
        down = _crossing(Is, u, v0, half, +1, reach)
        fwhm = down - up
        nominal = float(np.percentile(fwhm, nominal_pct))
        peak = np.minimum(peak, up + 0.5 * nominal)
    rows[u] = peak
    return rows


def _clean_runs(rows: np.ndarray, min_len: int, max_jump_px: float, trim: int = 0) -> np.ndarray:
    """Drop runs of consecutive finite columns shorter than ``min_len`` and trim ``trim``
    columns off both interior ends of each run (runs also break at row jumps above
    ``max_jump_px``)."""
    rows = np.asarray(rows, float)
    ok = np.isfinite(rows)
    if not ok.any():
        return rows
    W = len(rows)
    brk = np.zeros(W, bool)
    brk[1:] = ~(np.abs(np.diff(rows)) <= max_jump_px)  # NaN -> break
    start = ok & (brk | ~np.concatenate([[False], ok[:-1]]))
    run_id = np.cumsum(start)
    idx = np.arange(W)
    n_runs = int(run_id.max()) + 1
    first = np.full(n_runs, W)
    last = np.full(n_runs, -1)
    np.minimum.at(first, run_id[ok], idx[ok])
    np.maximum.at(last, run_id[ok], idx[ok])
    length = last - first + 1
    keep = ok & (length[run_id] >= max(min_len, 1))
    # trim interior run ends only (a run cut by the image border has no end there)
    keep &= ((idx - first[run_id] >= trim) | (first[run_id] == 0))
    keep &= ((last[run_id] - idx >= trim) | (last[run_id] == W - 1))
    return np.where(keep, rows, np.nan)


def edges_dp(image: np.ndarray, spacing_mm: tuple[float, float], *, tau: float = 0.06,
             smooth_cost_per_mm: float = 0.15, max_step_mm: float = 1.0,
             jump_cost: float = 0.6, switch_cost: float = 0.4, refine_mm: float = 2.0,
             min_run_mm: float = 1.2, trim_mm: float = 0.2, thick_correct: bool = False,
             thick_level: float = 0.5, dp_row_mm: float = 0.25,
             **score_params: Any) -> EdgeResult:
    """Bone edge by dynamic programming across columns (Foroughi et al. 2007 style).

    Parameters
    ----------
    image : (H, W) uint8; spacing_mm : (su, sv) mm per column / row.
    tau : bone score at which bone and "no bone" cost the same (cost of bone = ``tau - score``).
    smooth_cost_per_mm : cost per mm of row change between neighbouring columns.
    max_step_mm : largest row change (mm) priced by ``smooth_cost_per_mm``; beyond it the jump
        costs ``jump_cost`` whatever its size.
    switch_cost : cost of entering or leaving the "no bone" state.
    refine_mm : the path's rows snap to the echo peak within this distance, mm.
    min_run_mm : detected runs narrower than this (lateral mm) are dropped.
    trim_mm : lateral mm cut off both interior ends of each detected run: the lateral beam
        width spreads a bone's echo beyond its end, where the surface really drops away.
    dp_row_mm : the path is searched on rows pooled to about this axial spacing (at most the
        image's), then refined at full resolution: a 2x pooling makes it ~4x faster for the same
        edges.
    thick_correct, thick_level : move echoes thicker than the frame's nominal echo toward
        their top (see ``_refine_echo``; width measured at ``thick_level`` of the peak). Off by
        default: on the twin benchmark it lowered recall (0.82 -> 0.73-0.80).
    **score_params : passed to :func:`bone_score` (``sigma_u_mm``, ``sigma_v_mm``, ``gap_mm``,
        ``shadow_mm``, ``above_mm``, ``bright_ref``, ``shadow_pow``).

    Returns
    -------
    EdgeResult
        ``debug``: the :func:`bone_score` maps and ``path_rows`` (W,) int (-1 = no bone).
    """
    img, su, sv = _check(image, spacing_mm)
    sc = bone_score(img, (su, sv), **score_params)
    # the path is found on rows pooled to about ``dp_row_mm`` (the best score of each group of
    # f rows), then placed on the best row of its group and refined on the echo at full resolution
    H = img.shape[0]
    f = max(1, int(round(dp_row_mm / sv)))
    Hf = -(-H // f)
    padded = np.zeros((Hf * f, img.shape[1]), np.float32)
    padded[:H] = sc["score"]
    best = padded[0::f].copy()
    best_in_group = np.zeros(best.shape, np.int64)
    for k in range(1, f):
        row_k = padded[k::f]
        better = row_k > best
        best[better] = row_k[better]
        best_in_group[better] = k
    cost = (tau - best).astype(np.float64)
    K = max(1, int(round(max_step_mm / (sv * f))))
    step_cost = np.abs(np.arange(-K, K + 1)) * (sv * f) * smooth_cost_per_mm
    coarse = _viterbi(cost, K, step_cost, jump_cost, switch_cost)
    cols = np.arange(len(coarse))
    path = np.where(coarse >= 0, coarse * f + best_in_group[np.maximum(coarse, 0), cols], -1)
    path = np.minimum(path, H - 1)
    rows = _refine_echo(sc["smooth"], path, max(1, int(round(refine_mm / sv))),
                        max(2, int(round(3.0 / sv))), thick_correct, level_frac=thick_level)
    rows = _clean_runs(rows, int(round(min_run_mm / su)), max_step_mm / sv * 2,
                       int(round(trim_mm / su)))
    return _result(rows, "dp", {**sc, "path_rows": path})


# -----------------------------------------------------------------------------------------------
# baselines


def edges_canny(image: np.ndarray, spacing_mm: tuple[float, float], *, low: float = 40.0,
                high: float = 100.0, sigma_mm: float = 0.3, bright_min: float = 100.0,
                dark_frac: float = 0.2, above_mm: float = 1.0, gap_mm: float = 0.5,
                shadow_mm: float = 3.0) -> EdgeResult:
    """Baseline: the deepest Canny edge per column with a bright echo above and a shadow below.

    An edge pixel (``cv2.Canny(low, high)`` of the image smoothed by ``sigma_mm``) qualifies
    when the maximum of the smoothed image over ``above_mm`` above it (the echo) is at least
    ``bright_min`` and the mean over ``shadow_mm`` starting ``gap_mm`` below it (the shadow) is
    at most ``dark_frac`` times that echo.

    Returns
    -------
    EdgeResult
        ``debug``: ``canny`` (H, W) uint8 edge map, ``qualified`` (H, W) bool.
    """
    img, su, sv = _check(image, spacing_mm)
    H, W = img.shape
    Is = _smooth(img, su, sv, sigma_mm, sigma_mm)
    edges = cv2.Canny(np.clip(Is, 0, 255).astype(np.uint8), low, high, L2gradient=True)
    csum = np.zeros((H + 1, W), np.float64)
    np.cumsum(Is, axis=0, out=csum[1:])
    v = np.arange(H)
    g = max(1, int(round(gap_mm / sv)))
    nb = max(2, int(round(shadow_mm / sv)))
    s_b, c_b = _window_sums(csum, v + g, v + g + nb)
    below = np.where(c_b >= nb // 2, s_b / np.maximum(c_b, 1), np.inf)
    na = max(1, int(round(above_mm / sv)))
    pad = np.concatenate([np.zeros((na, W), np.float32), Is], axis=0)
    mx = cv2.dilate(pad, np.ones((na + 1, 1), np.uint8), anchor=(0, 0),
                    borderType=cv2.BORDER_CONSTANT, borderValue=0)[:H]  # max over v - na .. v
    qual = (edges > 0) & (mx >= bright_min) & (below <= dark_frac * mx)
    return _result(_deepest(qual), "canny", {"canny": edges, "qualified": qual})


def edges_threshold(image: np.ndarray, spacing_mm: tuple[float, float], *,
                    threshold: float = 150.0, sigma_mm: float = 0.3) -> EdgeResult:
    """Baseline: per column the deepest pixel of the smoothed image at or above ``threshold``.

    Returns
    -------
    EdgeResult
        ``debug``: ``mask`` (H, W) bool.
    """
    img, su, sv = _check(image, spacing_mm)
    Is = _smooth(img, su, sv, sigma_mm, sigma_mm)
    mask = Is >= threshold
    return _result(_deepest(mask), "threshold", {"mask": mask})


#: Registered detectors: name -> function(image, spacing_mm, **params) -> EdgeResult.
METHODS: dict[str, Callable[..., EdgeResult]] = {
    "thesis": edges_thesis,
    "thesis_loop": edges_thesis_loop,
    "dp": edges_dp,
    "canny": edges_canny,
    "threshold": edges_threshold,
}

#: The method that measures best on the twin (``benchmarks/edges.py``).
DEFAULT_METHOD = "dp"


def detect_edges(image: np.ndarray, spacing_mm: tuple[float, float],
                 method: str = DEFAULT_METHOD, **params: Any) -> EdgeResult:
    """Detect the bone surface in a B-mode image.

    Parameters
    ----------
    image : (H, W) uint8
        Gray B-mode image (rows = depth); a BGR image is converted to gray.
    spacing_mm : (su, sv)
        Pixel spacing, mm per column and per row.
    method : str
        One of :data:`METHODS` (default :data:`DEFAULT_METHOD`).
    **params
        The method's parameters (see its function).

    Returns
    -------
    EdgeResult
    """
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown edge method {method!r}; choose one of {sorted(METHODS)}") from None
    return fn(image, spacing_mm, **params)


# -----------------------------------------------------------------------------------------------
# B-mode region on a screen capture


def auto_crop_bmode(screen_bgr: np.ndarray, *, open_px: int = 9, win_px: int = 5,
                    min_texture: float = 3.0) -> tuple[int, int, int, int]:
    """Find the B-mode image region on a console screen capture (fallback when no preset).

    The console's UI is a flat background with thin text, ticks and flat-coloured bars; the
    B-mode image is a large textured (speckle) area. Pixels whose gray level differs from the
    screen's dominant (background) level are candidates; a 3 x 3 median filter fills the sparse
    image pixels that happen to have the background's level; a morphological opening with an
    ``open_px`` square removes the thin strokes of text and scales (and leaves a rectangle
    exactly as it was); of the connected components whose mean local standard deviation (over
    ``win_px`` x ``win_px``) is at least ``min_texture`` gray levels (speckle, not a flat bar),
    the largest one's bounding box is the region.

    Parameters
    ----------
    screen_bgr : (H, W, 3) uint8 BGR (or (H, W) gray) screen capture.
    open_px : side of the opening's square, px (wider than any text stroke, narrower than the
        image).
    win_px : window of the local standard deviation, px.
    min_texture : least mean local standard deviation of the region, gray levels.

    Returns
    -------
    (x, y, w, h) : int, px
        Top-left corner (column, row) and size of the region in screen pixels, as
        :attr:`lpguide.hardware.screen_layout.ScreenLayout.image_rect_px`.

    Raises
    ------
    ValueError
        No textured region was found.
    """
    img = np.asarray(screen_bgr)
    gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    gray = np.ascontiguousarray(gray, np.uint8)
    bg = int(np.argmax(np.bincount(gray.ravel(), minlength=256)))
    cand = (gray != bg).astype(np.uint8) * 255
    cand = (cv2.medianBlur(cand, 3) > 0).astype(np.uint8)  # fill sparse background-valued pixels
    cand = cv2.morphologyEx(cand, cv2.MORPH_OPEN, np.ones((open_px, open_px), np.uint8),
                            borderType=cv2.BORDER_CONSTANT, borderValue=0)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cand, connectivity=8)
    if n <= 1:
        raise ValueError("auto_crop_bmode: nothing but background on the screen capture")
    g = gray.astype(np.float32)
    m = cv2.blur(g, (win_px, win_px))
    std = np.sqrt(np.maximum(cv2.blur(g * g, (win_px, win_px)) - m * m, 0.0))
    texture = np.bincount(labels.ravel(), weights=std.ravel(), minlength=n) / np.maximum(
        stats[:, cv2.CC_STAT_AREA], 1)
    area = np.where(texture >= min_texture, stats[:, cv2.CC_STAT_AREA], 0)
    area[0] = 0
    k = int(np.argmax(area))
    if area[k] == 0:
        raise ValueError("auto_crop_bmode: no textured (speckle) region on the screen capture")
    x, y, w, h = (int(stats[k, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                             cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
    return x, y, w, h
