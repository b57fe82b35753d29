"""Image processing of B-mode frames: bone edge detection and B-mode region cropping.

Images follow the ``image`` frame of the conventions: a gray uint8 array ``(H, W)``, row v down
(depth), column u right, with its pixel spacing ``(su, sv)`` mm kept beside it.
"""

from lpguide.imaging.edges import (
    DEFAULT_METHOD,
    METHODS,
    EdgeResult,
    auto_crop_bmode,
    detect_edges,
    thesis_debug_picture,
)
from lpguide.imaging.scoring import edge_scores

__all__ = [
    "DEFAULT_METHOD",
    "METHODS",
    "EdgeResult",
    "auto_crop_bmode",
    "detect_edges",
    "edge_scores",
    "thesis_debug_picture",
]
