"""Bone-and-shadow masks in the image plane (the thesis' IoU), shared by the local optimisation's
scoring and the report: in each column, the pixels at and below the first bone surface."""

from __future__ import annotations

import numpy as np

__all__ = ["mask_iou", "shadow_mask_from_rows"]


def shadow_mask_from_rows(rows: np.ndarray, height: int) -> np.ndarray:
    """(H, W) bool: in each column, the pixels at and below the bone surface row (none where NaN)."""
    v = np.arange(height)[:, None]
    r = np.where(np.isfinite(rows), rows, np.inf)[None, :]
    return v >= np.floor(r)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)
