"""Baseline detectors: Canny edges with an echo-and-shadow test, and a plain threshold."""

from __future__ import annotations

import cv2
import numpy as np

from lpguide.imaging.edges.common import (
    EdgeResult,
    check_image,
    deepest,
    make_result,
    smooth,
    window_sums,
)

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
    img, su, sv = check_image(image, spacing_mm)
    H, W = img.shape
    Is = smooth(img, su, sv, sigma_mm, sigma_mm)
    edges = cv2.Canny(np.clip(Is, 0, 255).astype(np.uint8), low, high, L2gradient=True)
    csum = np.zeros((H + 1, W), np.float64)
    np.cumsum(Is, axis=0, out=csum[1:])
    v = np.arange(H)
    g = max(1, int(round(gap_mm / sv)))
    nb = max(2, int(round(shadow_mm / sv)))
    s_b, c_b = window_sums(csum, v + g, v + g + nb)
    below = np.where(c_b >= nb // 2, s_b / np.maximum(c_b, 1), np.inf)
    na = max(1, int(round(above_mm / sv)))
    pad = np.concatenate([np.zeros((na, W), np.float32), Is], axis=0)
    mx = cv2.dilate(pad, np.ones((na + 1, 1), np.uint8), anchor=(0, 0),
                    borderType=cv2.BORDER_CONSTANT, borderValue=0)[:H]  # max over v - na .. v
    qual = (edges > 0) & (mx >= bright_min) & (below <= dark_frac * mx)
    return make_result(deepest(qual), "canny", {"canny": edges, "qualified": qual})


def edges_threshold(image: np.ndarray, spacing_mm: tuple[float, float], *,
                    threshold: float = 150.0, sigma_mm: float = 0.3) -> EdgeResult:
    """Baseline: per column the deepest pixel of the smoothed image at or above ``threshold``.

    Returns
    -------
    EdgeResult
        ``debug``: ``mask`` (H, W) bool.
    """
    img, su, sv = check_image(image, spacing_mm)
    Is = smooth(img, su, sv, sigma_mm, sigma_mm)
    mask = Is >= threshold
    return make_result(deepest(mask), "threshold", {"mask": mask})
