"""Scores of a detected bone edge against a reference edge (the twin's truth).

An edge is given per image column (one fractional row per column, NaN where there is none), as the
detectors of :mod:`lpguide.imaging.edges` return it and as the twin's truth sidecar stores the true
bone surface. Distances are measured in the image plane, in millimetres, from a point to the other
curve (the standard bone-surface metric of the ultrasound segmentation literature): a column-wise
depth difference would count a detection a fraction of a millimetre beside a steep wall as an error
of several millimetres. The column-wise (axial) error is reported beside it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["edge_scores", "edge_curve_mm", "surface_incidence_deg"]


def edge_curve_mm(rows: np.ndarray, spacing_mm: tuple[float, float], *, max_link_mm: float = 2.0,
                  step_mm: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Per-column edge -> points in image-plane mm, and the polyline densely sampled.

    Neighbouring columns are linked by a straight segment when they are at most ``max_link_mm``
    apart (a continuous surface, steep walls included); a larger jump is a step between two
    different bone surfaces (one occluding the other) and is not linked.

    Returns
    -------
    points : (n, 2) the column points ``(u * su, row * sv)``, mm.
    dense : (m, 2) the points and the linked segments sampled every ``step_mm``, mm.
    """
    rows = np.asarray(rows, float)
    su, sv = (float(s) for s in spacing_mm)
    u = np.flatnonzero(np.isfinite(rows))
    pts = np.stack([u * su, rows[u] * sv], 1) if len(u) else np.zeros((0, 2))
    if len(u) < 2:
        return pts, pts
    a, b = pts[:-1], pts[1:]
    seg = b - a
    length = np.hypot(seg[:, 0], seg[:, 1])
    link = (np.diff(u) == 1) & (length <= max_link_mm) & (length > step_mm)
    parts = [pts]
    n = np.floor(length[link] / step_mm).astype(int)
    if n.sum():
        seg_i = np.repeat(np.flatnonzero(link), n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 1
        t = (k / np.repeat(n + 1, n))[:, None]
        parts.append(a[seg_i] + seg[seg_i] * t)
    return pts, np.concatenate(parts)


def surface_incidence_deg(rows: np.ndarray, spacing_mm: tuple[float, float]) -> np.ndarray:
    """Per column, the angle (deg) between an edge and the image rows (0 = facing the probe,
    90 = a wall along the beam), from its neighbouring columns; NaN where there is no edge or no
    neighbour."""
    rows = np.asarray(rows, float)
    su, sv = (float(s) for s in spacing_mm)
    left = np.full(len(rows), np.nan)
    right = np.full(len(rows), np.nan)
    left[1:] = np.abs(rows[1:] - rows[:-1])
    right[:-1] = np.abs(rows[1:] - rows[:-1])
    with np.errstate(invalid="ignore"):
        step = np.fmax(left, right)  # the steeper side (NaN only when both sides are missing)
    return np.degrees(np.arctan2(step * sv, su))


def edge_scores(rows_est: np.ndarray, rows_true: np.ndarray, spacing_mm: tuple[float, float],
                tol_mm: float = 1.0, facing_deg: float = 60.0) -> dict[str, float]:
    """Error, recall and precision of a per-column bone edge, in the image plane.

    Parameters
    ----------
    rows_est : (W,) or (N, W) float
        Detected fractional row (px) of the bone surface per column, NaN where none was found;
        one row of the array per frame.
    rows_true : same shape
        Reference row (px) per column, NaN where there is no bone.
    spacing_mm : (su, sv)
        Pixel spacing, mm per column and per row.
    tol_mm : float
        A point counts as matched when the other curve passes within this distance, mm.

    Returns
    -------
    dict
        ``edge_error_mm_mean`` / ``edge_error_mm_median`` / ``edge_error_mm_p95``: in-plane
        distance from each detected point to the true surface, over the frames that have true
        bone (NaN if none); ``edge_recall``: fraction of the true surface points (one per bone
        column) with the detected curve within ``tol_mm``; ``edge_precision``: fraction of the
        detected points with the true surface within ``tol_mm`` (a detection in a frame without
        bone counts as wrong); ``edge_recall_facing``: the recall over the true points whose
        surface is within ``facing_deg`` of facing the probe (:func:`surface_incidence_deg`;
        steeper walls return almost no echo); ``edge_error_mm_axial_mean``: the column-wise
        depth difference
        over the columns where both exist; ``n_true``, ``n_detected`` (points).
    """
    est = np.atleast_2d(np.asarray(rows_est, float))
    true = np.atleast_2d(np.asarray(rows_true, float))
    if est.shape != true.shape:
        raise ValueError(f"rows_est {est.shape} and rows_true {true.shape} differ in shape")
    sv = float(spacing_mm[1])
    err, rec, prec, axial, facing = [], [], [], [], []
    for e_rows, t_rows in zip(est, true):
        e_pts, e_dense = edge_curve_mm(e_rows, spacing_mm)
        t_pts, t_dense = edge_curve_mm(t_rows, spacing_mm)
        inc = surface_incidence_deg(t_rows, spacing_mm)[np.isfinite(t_rows)]
        facing.append(~(inc > facing_deg))  # no neighbour: counted as facing
        if len(t_pts) and len(e_pts):
            d_est = cKDTree(t_dense).query(e_pts)[0]
            err.append(d_est)
            prec.append(d_est <= tol_mm)
            rec.append(cKDTree(e_dense).query(t_pts)[0] <= tol_mm)
        elif len(t_pts):
            rec.append(np.zeros(len(t_pts), bool))
        elif len(e_pts):
            prec.append(np.zeros(len(e_pts), bool))
        both = np.isfinite(e_rows) & np.isfinite(t_rows)
        axial.append(np.abs(e_rows[both] - t_rows[both]) * sv)
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    err, rec, prec, axial = cat(err), cat(rec), cat(prec), cat(axial)
    facing = cat(facing).astype(bool)
    rec_facing = rec[facing] if len(rec) == len(facing) else np.zeros(0)
    nan = float("nan")
    return {
        "edge_error_mm_mean": float(err.mean()) if len(err) else nan,
        "edge_error_mm_median": float(np.median(err)) if len(err) else nan,
        "edge_error_mm_p95": float(np.percentile(err, 95)) if len(err) else nan,
        "edge_recall": float(rec.mean()) if len(rec) else nan,
        "edge_precision": float(prec.mean()) if len(prec) else nan,
        "edge_recall_facing": float(rec_facing.mean()) if len(rec_facing) else nan,
        "edge_error_mm_axial_mean": float(axial.mean()) if len(axial) else nan,
        "n_true": int(np.isfinite(true).sum()),
        "n_detected": int(np.isfinite(est).sum()),
    }
