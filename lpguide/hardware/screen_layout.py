"""Where the B-mode image sits on the ultrasound console's screen, and how to crop it.

The frame grabber delivers the whole monitor output of the console (for the GE Logiq E9 a
1920 x 1080 BGR picture with menus, readouts and a depth scale around the image). The pipeline
keeps only the B-mode region; this module says where that region is for each depth setting.

:data:`LOGIQ_E9` (keyed by the console depth in inches, 4, 5 or 6) describes the layout the
digital twin draws (``sim.ultrasound.screen.compose_screen``), modelled on the E9's: a dark
screen, a 64 px top bar (logo, probe name), a 320 px left panel of readouts, and the image
region centred at screen column 960, from row 100 down, 880 px tall. The image is drawn with
(nearly) square screen pixels: its width is ``round(880 * 53 mm / depth_mm)`` px for the 9L's
53 mm field:

====== ========= ============================ =====================
depth  depth mm  image rect (x, y, w, h) px   mm per px (x, y)
====== ========= ============================ =====================
4 in   101.6     (731, 100, 459, 880)         (0.11547, 0.11545)
5 in   127.0     (777, 100, 367, 880)         (0.14441, 0.14432)
6 in   152.4     (807, 100, 306, 880)         (0.17320, 0.17318)
====== ========= ============================ =====================

For the real rig, measure the rectangle on a captured frame and build a :class:`ScreenLayout`
with those numbers (this module has no knowledge of the simulator).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lpguide.errors import LpguideError

__all__ = ["ScreenLayout", "LOGIQ_E9", "logiq_e9_layout", "crop_bmode"]

MM_PER_INCH = 25.4


@dataclass(frozen=True)
class ScreenLayout:
    """Geometry of one console screen layout.

    Attributes
    ----------
    screen_size_px : (width, height) of the captured screen, pixels (e.g. ``(1920, 1080)``).
    image_rect_px : (x, y, w, h) of the B-mode image region in screen pixels: top-left corner
        ``(x, y)`` (column, row) and size ``(w, h)``. Row ``y`` is the transducer face.
    field_width_mm : lateral extent of the image region, mm.
    depth_mm : depth covered by the image region's height, mm.
    """

    screen_size_px: tuple[int, int]
    image_rect_px: tuple[int, int, int, int]
    field_width_mm: float
    depth_mm: float

    def __post_init__(self) -> None:
        W, H = self.screen_size_px
        x, y, w, h = self.image_rect_px
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
            raise LpguideError(
                f"screen layout image_rect_px {self.image_rect_px}: must lie inside the "
                f"{W}x{H} screen with a positive size"
            )
        if self.field_width_mm <= 0 or self.depth_mm <= 0:
            raise LpguideError("screen layout field_width_mm and depth_mm must be positive")

    @property
    def scale_mm_per_px(self) -> tuple[float, float]:
        """(lateral, axial) mm per screen pixel inside the image region."""
        _, _, w, h = self.image_rect_px
        return self.field_width_mm / w, self.depth_mm / h


def logiq_e9_layout(depth_in: int, field_width_mm: float = 53.0) -> ScreenLayout:
    """The simulated Logiq E9 layout for a depth setting (see the module docstring)."""
    depth_mm = float(depth_in) * MM_PER_INCH
    h = 880
    w = int(round(h * field_width_mm / depth_mm))
    x = 960 - w // 2
    return ScreenLayout((1920, 1080), (x, 100, w, h), float(field_width_mm), depth_mm)


#: Logiq E9 layouts keyed by console depth in inches (4, 5, 6), for the 9L probe's 53 mm field.
LOGIQ_E9: dict[int, ScreenLayout] = {d: logiq_e9_layout(d) for d in (4, 5, 6)}


def crop_bmode(screen_bgr: np.ndarray, layout: ScreenLayout) -> np.ndarray:
    """Cut the B-mode image out of a captured screen.

    Parameters
    ----------
    screen_bgr : (H, W, 3) uint8 BGR (or (H, W) gray) screen capture; its size must match
        ``layout.screen_size_px``.
    layout : ScreenLayout

    Returns
    -------
    bmode : (h, w) uint8 gray image of the region ``layout.image_rect_px`` (a copy). Its pixel
        spacing is ``layout.scale_mm_per_px``.

    Raises
    ------
    LpguideError
        The screen's size does not match the layout.
    """
    img = np.asarray(screen_bgr)
    W, H = layout.screen_size_px
    if img.shape[:2] != (H, W):
        raise LpguideError(
            f"screen capture of {img.shape[1]}x{img.shape[0]} px does not match the layout's "
            f"screen_size_px {W}x{H}"
        )
    x, y, w, h = layout.image_rect_px
    roi = img[y : y + h, x : x + w]
    if roi.ndim == 3:
        roi = cv2.cvtColor(np.ascontiguousarray(roi), cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(roi, dtype=np.uint8)
