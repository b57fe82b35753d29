"""Pictures of detected edges: rows drawn over a frame, the thesis method's stages."""

from __future__ import annotations

import cv2
import numpy as np

from lpguide.imaging.edges.common import EdgeResult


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
