"""Where the B-mode image is on a console screen capture, found from the picture itself (the
fallback when there is no :mod:`lpguide.hardware.screen_layout` preset for the console)."""

from __future__ import annotations

import cv2
import numpy as np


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
