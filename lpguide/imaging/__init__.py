"""Image processing of B-mode frames: bone edge detection (:mod:`.edges`), edge scores against a
true surface (:mod:`.scoring`) and bone-and-shadow masks (:mod:`.masks`).

Images follow the ``image`` frame of the conventions: a gray uint8 array ``(H, W)``, row v down
(depth), column u right, with its pixel spacing ``(su, sv)`` mm kept beside it. Imports nothing
of lpguide beyond its errors.
"""

from lpguide.imaging.edges import (
    DEFAULT_METHOD,
    METHODS,
    EdgeResult,
    detect_edges,
    thesis_debug_picture,
)
from lpguide.imaging.masks import mask_iou, shadow_mask_from_rows
from lpguide.imaging.scoring import edge_scores

__all__ = [
    "DEFAULT_METHOD",
    "METHODS",
    "EdgeResult",
    "detect_edges",
    "edge_scores",
    "mask_iou",
    "shadow_mask_from_rows",
    "thesis_debug_picture",
]
