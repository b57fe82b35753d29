"""The console screen the frame grabber sees: a B-mode image drawn into a Logiq E9-like UI.

Layout (1920 x 1080 BGR, see :mod:`lpguide.hardware.screen_layout` for the numbers): a near-black
background (BGR 12, 12, 12); a 64 px top bar (dark blue-gray) with a "GE" logo disc at
(20..60, 12..52), the probe name "9L" and "MSK"; a 320 px left panel of readouts (gain, depth,
frequency, dynamic range); the B-mode image in the preset's rectangle (resized from
``(lines, samples)`` to the rectangle with ``cv2.INTER_LINEAR``); a depth scale 12 px right of
the image with a major tick every cm (labelled) and a minor tick every 5 mm; a focus marker
(triangle) at the focal depth left of the scale. Nothing is drawn inside the image rectangle.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from lpguide.hardware.screen_layout import LOGIQ_E9, ScreenLayout

__all__ = ["compose_screen"]

_BG = (12, 12, 12)
_BAR = (48, 36, 28)
_TEXT = (220, 220, 220)
_ACCENT = (200, 170, 60)


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.7,
          color: tuple[int, int, int] = _TEXT, thick: int = 1) -> None:
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


def compose_screen(bmode: np.ndarray, layout: ScreenLayout | None = None, depth_in: int = 5,
                   gain: float = 60.0, frequency_mhz: float = 6.0, *,
                   dynamic_range_db: float = 60.0, focus_mm: float | None = None) -> np.ndarray:
    """Draw a B-mode image into a Logiq E9-like screen.

    Parameters
    ----------
    bmode : (H, W) uint8 gray B-mode image (rows = depth from the transducer face).
    layout : ScreenLayout, optional
        Where to draw it; default ``LOGIQ_E9[depth_in]``.
    depth_in : console depth, inches (4, 5 or 6), shown in the readouts and the depth scale.
    gain : console gain (0-100), shown.
    frequency_mhz : centre frequency, MHz, shown.
    dynamic_range_db : shown.
    focus_mm : focal depth, mm, for the focus marker (default ``depth_mm / 3``).

    Returns
    -------
    screen : (1080, 1920, 3) uint8 BGR (the layout's screen size).
    """
    if layout is None:
        layout = LOGIQ_E9[int(depth_in)]
    img = np.asarray(bmode)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"bmode must be a 2-D uint8 image, got {img.dtype} {img.shape}")
    x, y, w, h = layout.image_rect_px
    screen = _console(layout, depth_in, float(gain), float(frequency_mhz), float(dynamic_range_db),
                      None if focus_mm is None else float(focus_mm)).copy()
    # the image, gray in all three channels (nothing else is drawn inside its rectangle)
    screen[y : y + h, x : x + w] = cv2.cvtColor(cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR),
                                                cv2.COLOR_GRAY2BGR)
    return screen


@functools.lru_cache(maxsize=8)
def _console(layout: ScreenLayout, depth_in: int, gain: float, frequency_mhz: float,
             dynamic_range_db: float, focus_mm: float | None) -> np.ndarray:
    """Everything on the screen but the image: it changes only with the settings, so a stream of
    frames draws it once (filling and drawing a 1920 x 1080 screen cost more than the ultrasound
    physics of a frame). Read-only; :func:`compose_screen` copies it."""
    W, H = layout.screen_size_px
    x, y, w, h = layout.image_rect_px
    screen = np.empty((H, W, 3), np.uint8)
    screen[:, :] = np.array(_BG, np.uint8)
    # top bar: logo, probe, preset
    screen[:64] = np.array(_BAR, np.uint8)
    cv2.circle(screen, (40, 32), 20, _TEXT, 2, cv2.LINE_AA)
    _text(screen, "GE", (25, 40), 0.7, _TEXT, 2)
    _text(screen, "LOGIQ E9", (75, 42), 0.8, _TEXT, 2)
    _text(screen, "9L   MSK   Lumbar", (330, 42), 0.8, _ACCENT, 2)
    _text(screen, "lpguide digital twin", (1580, 42), 0.7, _TEXT, 1)
    # left panel readouts
    depth_mm = layout.depth_mm
    rows = [("B", ""), ("Frq", f"{frequency_mhz:.1f} MHz"), ("Gn", f"{gain:.0f}"),
            ("D", f"{depth_mm / 10:.1f} cm ({depth_in} in)"), ("DR", f"{dynamic_range_db:.0f}"),
            ("FR", "--"), ("AO", "--")]
    for i, (k, v) in enumerate(rows):
        _text(screen, k, (30, 140 + 40 * i), 0.75, _ACCENT, 2)
        _text(screen, v, (100, 140 + 40 * i), 0.75, _TEXT, 1)
    # depth scale right of the image
    sx = x + w + 12
    px_per_mm = h / depth_mm
    for mm in range(0, int(depth_mm) + 1, 5):
        yy = y + int(round(mm * px_per_mm))
        if yy >= y + h:
            yy = y + h - 1
        major = mm % 10 == 0
        cv2.line(screen, (sx, yy), (sx + (14 if major else 7), yy), _TEXT, 2 if major else 1)
        if major and mm > 0:
            _text(screen, f"{mm // 10}", (sx + 20, yy + 7), 0.6, _TEXT, 1)
    cv2.line(screen, (sx, y), (sx, y + h - 1), _TEXT, 1)
    f = focus_mm if focus_mm is not None else depth_mm / 3.0
    fy = y + int(round(f * px_per_mm))
    tri = np.array([[sx - 2, fy], [sx - 10, fy - 6], [sx - 10, fy + 6]], np.int32)
    cv2.fillPoly(screen, [tri], _ACCENT)
    screen.flags.writeable = False
    return screen
