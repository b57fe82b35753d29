"""Dynamic programming of the bone path across the columns (``dp``, the default; after Foroughi et
al. 2007): a bone score per pixel, a Viterbi pass with a "no bone" state, echo-peak refinement."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from lpguide.imaging.edges.common import EdgeResult, check_image, make_result, smooth
from lpguide.imaging.edges.kernels import (
    combine_compiled,
    max_below_compiled,
    onset_compiled,
    pool_rows_compiled,
    shadow_compiled,
    viterbi,
)

# -----------------------------------------------------------------------------------------------
# dynamic programming

def bone_score(image: np.ndarray, spacing_mm: tuple[float, float], *, sigma_u_mm: float = 0.4,
               sigma_v_mm: float = 0.3, gap_mm: float = 0.8, shadow_mm: float = 8.0,
               above_mm: float = 3.0, bright_ref: float = 160.0,
               shadow_pow: float = 1.0, deep_mm: float = 20.0, onset_lo: float = 1.2,
               onset_hi: float = 2.0, onset_mm: float = 3.0, skin_mm: float = 6.0,
               contrast_lo: float = 0.0, contrast_hi: float = 3.0,
               contrast_pct: float = 50.0, apex_lo: float = 0.0, apex_hi: float = 0.8,
               apex_side_mm: float = 4.0, apex_front: float = 0.8,
               apex_min_gray: float = 100.0) -> dict[str, np.ndarray]:
    """Per-pixel bone score of the ``dp`` method, in [0, 1].

    ``score = intensity * shadow * last_bright``, with ``intensity = min(I / bright_ref, 1)``
    (I the Gaussian-smoothed image), ``shadow = clip(1 - below / above, 0, 1)`` (mean of I over
    ``shadow_mm`` starting ``gap_mm`` below the pixel, and over ``above_mm`` ending ``gap_mm``
    above it; via column cumulative sums) times the same for the mean over the next
    ``deep_mm - shadow_mm`` below (see :func:`_shadow_numpy`) and ``last_bright = clip(I / max_below - 1, 0, 1)``
    (``max_below`` the largest I in the ``shadow_mm`` below: the pixel is the last bright echo
    before the dark), times two terms the real frames asked for (``lpguide bench --only
    edges-real``):

    - ``onset = clip((I / above - onset_lo) / (onset_hi - onset_lo), 0, 1)``, ``above`` the mean
      of I over ``onset_mm`` ending ``gap_mm`` above the pixel: a bone surface is a jump in
      echo over the tissue in front of it (its reflection is tens of dB above tissue
      backscatter). Real tissue is echogenic and textured and darkens with depth, so the lower
      boundary of any bright layer is "bright, then darker below", and the terms above alone
      found bone in nearly every column of a real frame; inside a bright layer the echo is no
      brighter than what lies above it and the onset is 0. Rows without a full window above
      (the top ``gap_mm + onset_mm``) get 1.
    - no bone in the first ``skin_mm`` below the probe face: the skin and the fascia under it,
      where the real tissue recording showed its brightest false line. Skin and fat cover every
      lumbar spinous process (about 10 mm in the real spine phantom, 20 mm in kyoto-lp2a);
      0 turns it off.

    Parameters
    ----------
    image : (H, W) uint8; spacing_mm : (su, sv) mm.
    sigma_u_mm, sigma_v_mm : smoothing, mm (lateral, axial).
    gap_mm, shadow_mm, above_mm : window geometry, mm.
    bright_ref : gray level counted as a fully bright echo.
    onset_lo, onset_hi, onset_mm : the onset term (above); ``onset_lo <= 0`` turns it off.
    skin_mm : depth below the probe face without bone, mm.
    apex_lo, apex_hi, apex_side_mm, apex_front, apex_min_gray : the shadow-apex term, off unless
        ``apex_lo > 0``: where a bone tip sits inside a bright layer its echo does not stand out
        (the onset is 0) but its shadow does, against the layer at the same depth
        ``apex_side_mm`` to either side (:func:`_apex`); the score is then the larger of the
        terms above and ``apex * shadow``. The real spine phantom's spinous tips are like that
        (``annotations/``, the shadow-apex polylines); measured there, not on by default. Like
        every path row, an apex's snaps to the brightest pixel within ``refine_mm`` (in the
        layer just above the shadow; left where the path put it, the real phantom's apexes
        matched their annotation worse).
    contrast_lo, contrast_hi, contrast_pct : off unless ``contrast_lo > 0``. The score is then
        multiplied by ``contrast = clip((c - contrast_lo) / (contrast_hi - contrast_lo), 0, 1)``,
        ``c = I / ref(v)`` with ``ref(v)`` the ``contrast_pct`` percentile of I over the image's
        columns at that depth (black columns outside the B-mode region left out): an echo must be
        brighter than the tissue at its own depth. Real tissue is echogenic and textured and its
        mean falls with depth, so that the absolute terms above find bone in nearly every column
        of a real frame (``lpguide bench --only edges-real``); on the ideal twin the tissue is
        uniform and the term costs recall. Measured there, not on by default.

    Returns
    -------
    dict of (H, W) float32 arrays: ``smooth``, ``intensity``, ``shadow``, ``last_bright``,
    ``score`` (and ``onset``, ``apex``, ``contrast`` when on).
    """
    img, su, sv = check_image(image, spacing_mm)
    H, W = img.shape
    Is = smooth(img, su, sv, sigma_u_mm, sigma_v_mm)
    g = max(1, int(round(gap_mm / sv)))
    nb = max(2, int(round(shadow_mm / sv)))
    na = max(2, int(round(above_mm / sv)))
    nd = max(0, int(round(deep_mm / sv)) - nb)
    shadow = shadow_compiled(np.ascontiguousarray(Is, np.float32), g, nb, na, nd)
    # max over the rows v + g .. v + g + nb - 1 (a forward-looking running maximum)
    max_below = max_below_compiled(np.ascontiguousarray(Is, np.float32), g, nb)
    inten, last, score = combine_compiled(np.ascontiguousarray(Is, np.float32), max_below, shadow,
                                           float(bright_ref), float(shadow_pow))
    out = {"smooth": Is, "intensity": inten, "shadow": shadow, "last_bright": last,
           "score": score}
    if onset_lo > 0:
        onset = onset_compiled(np.ascontiguousarray(Is, np.float32), g,
                               max(2, int(round(onset_mm / sv))), float(onset_lo), float(onset_hi))
        out["onset"] = onset
        out["score"] *= onset
    if contrast_lo > 0:
        region = img.max(axis=0) > 0
        cols = np.flatnonzero(region) if region.any() else np.arange(W)
        ref = np.maximum(np.percentile(Is[:, cols], contrast_pct, axis=1), 1.0)
        c = Is / ref[:, None]
        contrast = np.clip((c - contrast_lo) / (contrast_hi - contrast_lo), 0.0, 1.0)
        out["contrast"] = contrast.astype(np.float32)
        out["score"] = (out["score"] * contrast).astype(np.float32)
    if apex_lo > 0:
        apex = _apex(Is, g, nb, na, max(1, int(round(apex_side_mm / su))), apex_lo, apex_hi, apex_front,
                     apex_min_gray)
        out["apex"] = apex
        out["score"] = np.maximum(out["score"], apex * shadow).astype(np.float32)
    if skin_mm > 0:
        out["score"][: min(H, int(round(skin_mm / sv)))] = 0.0
    return out


def _apex(Is: np.ndarray, g: int, nb: int, na: int, side: int, lo: float, hi: float,
          front: float, min_gray: float) -> np.ndarray:
    """The shadow-apex term of :func:`bone_score`: a column dark below the pixel where the
    columns ``side`` pixels to both sides are not, under tissue as bright as theirs (a bone tip
    inside a bright layer, whose echo does not stand out but whose shadow does).
    ``clip((1 - below / side_below - lo) / (hi - lo), 0, 1)``, ``below`` the mean over the
    ``nb`` rows from ``g`` below the pixel, ``side_below`` the lesser of the same at ``u - side``
    and ``u + side``; 0 unless the mean over the ``na`` rows ending ``g`` above the pixel is at
    least ``front`` times ``side_below`` and at least ``min_gray`` (inside a bright layer: in
    darker tissue a dark patch beside brighter speckle is no sign of bone), and within ``side``
    of the image's edges."""
    H, W = Is.shape
    below = np.zeros_like(Is)
    above = np.zeros_like(Is)
    box_b = cv2.boxFilter(Is, cv2.CV_32F, (1, nb), anchor=(0, 0), normalize=True,
                          borderType=cv2.BORDER_REPLICATE)
    box_a = cv2.boxFilter(Is, cv2.CV_32F, (1, na), anchor=(0, na - 1), normalize=True,
                          borderType=cv2.BORDER_REPLICATE)
    if g < H:
        below[: H - g] = box_b[g:]
    if g + 1 < H:
        above[g + 1 :] = box_a[: H - g - 1]
    out = np.zeros_like(Is)
    if 2 * side >= W:
        return out
    ref = np.minimum(below[:, : W - 2 * side], below[:, 2 * side :])  # at u - side and u + side
    mid = below[:, side : W - side]
    c = 1.0 - mid / np.maximum(ref, 1.0)
    a = np.clip((c - lo) / (hi - lo), 0.0, 1.0)
    front_mean = above[:, side : W - side]
    a[(front_mean < front * ref) | (front_mean < min_gray)] = 0.0
    a[: g + na] = 0.0
    out[:, side : W - side] = a
    return out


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
             min_run_mm: float = 2.0, trim_mm: float = 0.2, thick_correct: bool = False,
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
    min_run_mm : detected runs narrower than this (lateral mm) are dropped (2 mm: on the real
        frames the shorter runs were speckle of the textured tissue, not bone).
    trim_mm : lateral mm cut off both interior ends of each detected run: the lateral beam
        width spreads a bone's echo beyond its end, where the surface really drops away.
    dp_row_mm : the path is searched on rows pooled to about this axial spacing (at most the
        image's), then refined at full resolution: a 2x pooling makes it ~4x faster for the same
        edges.
    thick_correct, thick_level : move echoes thicker than the frame's nominal echo toward
        their top (see ``_refine_echo``; width measured at ``thick_level`` of the peak). Off by
        default: on the twin benchmark it lowered recall (0.82 -> 0.73-0.80).
    **score_params : passed to :func:`bone_score` (``sigma_u_mm``, ``sigma_v_mm``, ``gap_mm``,
        ``shadow_mm``, ``above_mm``, ``bright_ref``, ``shadow_pow``, ``onset_lo``, ``onset_hi``,
        ``onset_mm``, ``skin_mm``, ``apex_*``, ``contrast_*``).

    Returns
    -------
    EdgeResult
        ``debug``: the :func:`bone_score` maps and ``path_rows`` (W,) int (-1 = no bone).
    """
    img, su, sv = check_image(image, spacing_mm)
    sc = bone_score(img, (su, sv), **score_params)
    # the path is found on rows pooled to about ``dp_row_mm`` (the best score of each group of
    # f rows), then placed on the best row of its group and refined on the echo at full resolution
    H = img.shape[0]
    f = max(1, int(round(dp_row_mm / sv)))
    best, best_in_group = pool_rows_compiled(np.ascontiguousarray(sc["score"], np.float32), f)
    cost = (tau - best).astype(np.float64)
    K = max(1, int(round(max_step_mm / (sv * f))))
    step_cost = np.abs(np.arange(-K, K + 1)) * (sv * f) * smooth_cost_per_mm
    coarse = viterbi(cost, K, step_cost, jump_cost, switch_cost)
    cols = np.arange(len(coarse))
    path = np.where(coarse >= 0, coarse * f + best_in_group[np.maximum(coarse, 0), cols], -1)
    path = np.minimum(path, H - 1)
    rows = _refine_echo(sc["smooth"], path, max(1, int(round(refine_mm / sv))),
                        max(2, int(round(3.0 / sv))), thick_correct, level_frac=thick_level)
    rows = _clean_runs(rows, int(round(min_run_mm / su)), max_step_mm / sv * 2,
                       int(round(trim_mm / su)))
    return make_result(rows, "dp", {**sc, "path_rows": path})


#: ``dp-contrast``'s contrast term (``bone_score``'s ``contrast_lo`` / ``contrast_hi``)
CONTRAST = {"contrast_lo": 1.4, "contrast_hi": 2.2}


def edges_dp_contrast(image: np.ndarray, spacing_mm: tuple[float, float], **params: Any) -> EdgeResult:
    """``dp`` with its depth-relative contrast term on (:data:`CONTRAST`; ``params`` may
    override it): an echo must also be brighter than the tissue at its own depth. On the two
    annotated real recordings it is the best variant (``lpguide bench --only edges-real``:
    1.63 mm on the spine phantom, 0.36 mm on the tissue, against ``dp``'s 1.82 and 0.95 mm); on
    the ideal twin it costs recall (0.68 -> 0.63). Not the default yet."""
    result = edges_dp(image, spacing_mm, **{**CONTRAST, **params})
    result.method = "dp-contrast"
    return result
