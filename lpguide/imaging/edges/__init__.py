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
    dark" cue (the pixel is brighter than anything in the few mm below it), the onset (an echo
    brighter than the tissue just in front of it: real tissue is textured and the bottom of any
    bright layer is "bright, then darker") and no bone in the first ``skin_mm`` (6 mm) below the
    probe face (the skin and the fascia under it); a Viterbi pass over
    the columns (vectorised over rows) with a penalty per mm of row jump between neighbouring
    columns (capped: a larger jump costs ``jump_cost``) and a "no bone" state per column, so
    that the path may leave the bone over the interspinous space. The path's rows are refined
    to the echo peak (parabolic sub-pixel fit); runs shorter than ``min_run_mm`` are dropped and
    ``trim_mm`` is cut off the interior ends of each run (the lateral beam width spreads an
    echo past the bone's end).

``dp-contrast``
    ``dp`` with one more factor in its score: an echo must also be brighter than the tissue at
    its own depth (the median over the frame's columns; ``bone_score``'s ``contrast_lo``). The
    best variant on the two annotated real recordings (``lpguide bench --only edges-real``), at
    some recall on the ideal twin; not the default yet.

``canny``
    Baseline: ``cv2.Canny`` edges of the smoothed image; per column the deepest edge pixel that
    has a bright echo just above it and a dark shadow below it (the edge found is the echo's
    lower flank, so it sits below the surface by about half the echo's thickness).

``threshold``
    Baseline: per column the deepest pixel of the smoothed image at or above ``threshold``.

Modules: :mod:`.common` (the result and input check), :mod:`.thesis`, :mod:`.dp` with its
compiled :mod:`.kernels` (each beside its numpy reference), :mod:`.baselines`, :mod:`.drawing`.
Imports numpy, OpenCV and numba only. The B-mode crop of a screen capture is
:func:`lpguide.hardware.bmode_crop.auto_crop_bmode`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lpguide.imaging.edges.baselines import edges_canny, edges_threshold
from lpguide.imaging.edges.common import EdgeResult
from lpguide.imaging.edges.dp import bone_score, edges_dp, edges_dp_contrast
from lpguide.imaging.edges.drawing import draw_rows, thesis_debug_picture
from lpguide.imaging.edges.thesis import edges_thesis, edges_thesis_loop

__all__ = [
    "EdgeResult",
    "METHODS",
    "DEFAULT_METHOD",
    "detect_edges",
    "edges_thesis",
    "edges_thesis_loop",
    "edges_dp",
    "edges_dp_contrast",
    "bone_score",
    "edges_canny",
    "edges_threshold",
    "draw_rows",
    "thesis_debug_picture",
]

#: Registered detectors: name -> function(image, spacing_mm, **params) -> EdgeResult.
METHODS: dict[str, Callable[..., EdgeResult]] = {
    "thesis": edges_thesis,
    "thesis_loop": edges_thesis_loop,
    "dp": edges_dp,
    "dp-contrast": edges_dp_contrast,
    "canny": edges_canny,
    "threshold": edges_threshold,
}

#: The method that measures best on the twin (``lpguide bench --only edges``).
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
