"""Scores of a detected bone edge against a reference edge (the twin's truth)."""

from __future__ import annotations

import numpy as np

__all__ = ["edge_scores"]


def edge_scores(rows_est: np.ndarray, rows_true: np.ndarray, sv_mm: float,
                tol_mm: float = 1.0) -> dict[str, float]:
    """Error, recall and precision of a per-column bone edge.

    Parameters
    ----------
    rows_est : (W,) float
        Detected fractional row (px) of the bone surface per column, NaN where none was found.
    rows_true : (W,) float
        Reference row (px) per column, NaN where there is no bone.
    sv_mm : float
        Axial pixel spacing, mm per row.
    tol_mm : float
        A detection counts as correct when within this distance of the reference, mm.

    Returns
    -------
    dict
        ``edge_error_mm_mean``: mean ``|rows_est - rows_true| * sv_mm`` over the columns where
        both exist (NaN if there are none); ``edge_recall``: fraction of the reference's bone
        columns with a detection within ``tol_mm`` (NaN if the reference has no bone);
        ``edge_precision``: fraction of the detected columns with reference bone within
        ``tol_mm`` (NaN if nothing was detected). Also ``n_true``, ``n_detected``, ``n_both``
        (column counts).
    """
    est = np.asarray(rows_est, float).ravel()
    true = np.asarray(rows_true, float).ravel()
    if est.shape != true.shape:
        raise ValueError(f"rows_est {est.shape} and rows_true {true.shape} differ in length")
    has_e, has_t = np.isfinite(est), np.isfinite(true)
    both = has_e & has_t
    err_mm = np.abs(est[both] - true[both]) * float(sv_mm)
    good = np.zeros_like(both)
    good[both] = err_mm <= tol_mm
    n_t, n_e, n_b = int(has_t.sum()), int(has_e.sum()), int(both.sum())
    return {
        "edge_error_mm_mean": float(err_mm.mean()) if n_b else float("nan"),
        "edge_recall": float(good.sum() / n_t) if n_t else float("nan"),
        "edge_precision": float(good.sum() / n_e) if n_e else float("nan"),
        "n_true": n_t,
        "n_detected": n_e,
        "n_both": n_b,
    }
