"""What every edge detector shares: the result type, the input check, column window sums, smoothing."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np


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


def make_result(rows: np.ndarray, method: str, debug: dict[str, Any]) -> EdgeResult:
    rows = np.asarray(rows, float)
    u = np.flatnonzero(np.isfinite(rows))
    pts = np.stack([u.astype(float), rows[u]], axis=1) if len(u) else np.zeros((0, 2))
    return EdgeResult(rows=rows, points_uv=pts, method=method, debug=debug)


def check_image(image: np.ndarray, spacing_mm: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"image must be a 2-D uint8 gray image, got {img.dtype} {img.shape}")
    su, sv = (float(s) for s in spacing_mm)
    if not (su > 0 and sv > 0):
        raise ValueError(f"pixel spacing must be positive, got {spacing_mm}")
    return np.ascontiguousarray(img), su, sv


def window_sums(csum: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column sums over rows ``lo .. hi - 1`` (clipped to the image) from ``csum`` (H+1, W).

    ``lo`` and ``hi`` are (H,) row bounds; returns the (H, W) sums and the (H, 1) row counts.
    """
    H = csum.shape[0] - 1
    lo = np.clip(lo, 0, H)
    hi = np.clip(hi, 0, H)
    hi = np.maximum(hi, lo)
    return csum[hi] - csum[lo], (hi - lo)[:, None]


def deepest(mask: np.ndarray) -> np.ndarray:
    """Row of the deepest True per column of an (H, W) mask; NaN where none."""
    H = mask.shape[0]
    last = H - 1 - np.argmax(mask[::-1], axis=0)
    return np.where(mask.any(axis=0), last, np.nan).astype(float)


def smooth(img: np.ndarray, su: float, sv: float, sigma_u_mm: float,
            sigma_v_mm: float) -> np.ndarray:
    su_px, sv_px = max(sigma_u_mm / su, 0.3), max(sigma_v_mm / sv, 0.3)
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigmaX=su_px, sigmaY=sv_px,
                            borderType=cv2.BORDER_REFLECT)
