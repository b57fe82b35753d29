"""Does the MRI's bone in this image plane explain the bone edges the frame shows, and vice versa?

Live evidence from each dynamic frame, independent of the registration's fit: the MRI's bone
surface cut by the frame's image plane under the estimate the frame would draw (the first bone
hit down each scan line, :func:`lpguide.registration.virtual_probe_rows`) against the bone edges
detected in the frame, column by column. Two fractions, both needed:

- ``explained_edges``: of the columns with a detected edge, those where the MRI has bone within
  ``tol_mm`` of it in depth (an edge the MRI does not explain is either a false edge or the MRI in
  the wrong place);
- ``explained_bone``: of the columns where the MRI has bone, those with a detected edge within
  ``tol_mm`` (the MRI's bone that the image does not show: a steep wall the beam grazes, shadowed
  bone, or again the MRI in the wrong place).

A frame in the right place explains most of both (on the twin: 5th percentiles 0.93 and 0.85 at
1.5 mm on the default scenario); a registration off by a flip, a level, 4 mm laterally or 6 deg of
pitch explains a fraction of either (``docs``: the measured distributions). The thresholds are
:class:`lpguide.config.IntegrityLimits`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EdgeConsistency", "edge_consistency"]


@dataclass(frozen=True)
class EdgeConsistency:
    explained_edges: float  # NaN when no column has an edge
    explained_bone: float  # NaN when no column has MRI bone
    n_edges: int  # columns with a detected edge
    n_bone: int  # columns with MRI bone


def edge_consistency(edge_rows: np.ndarray, mri_rows: np.ndarray, row_spacing_mm: float,
                     tol_mm: float) -> EdgeConsistency:
    """The two fractions for one frame; rows per image column (px, NaN where none)."""
    e = np.asarray(edge_rows, float)
    m = np.asarray(mri_rows, float)
    has_e, has_m = np.isfinite(e), np.isfinite(m)
    both = has_e & has_m
    agree = np.zeros(len(e), bool)
    agree[both] = np.abs(e[both] - m[both]) * row_spacing_mm <= tol_mm
    n_e, n_m, n_a = int(has_e.sum()), int(has_m.sum()), int(agree.sum())
    return EdgeConsistency(n_a / n_e if n_e else float("nan"), n_a / n_m if n_m else float("nan"), n_e, n_m)
