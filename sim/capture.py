"""The capture path between the console's video output and the frames the rig records.

On the thesis' rig the Logiq E9's screen reaches the computer through a USB capture card. What
the card delivers is not the console's framebuffer:

- **scaling**: the console's video output may have fewer lines than the 1920 x 1080 the card
  delivers (a 720p or 1280 x 1024 output); the card resamples it (bilinear here), which blurs the
  B-mode by the ratio (``source_lines``);
- **compression**: in its MJPEG mode a UVC card compresses every frame (8 x 8 DCT blocks, 4:2:0
  chroma), which blocks the speckle and smears the bone's edge (``jpeg_quality``; OpenCV's
  encoder, the IJG quality scale);
- **levels**: a card that delivers TV-range video (16-235) read as full range (0-255) compresses
  every gray level into 16-235 (``limited_range``).

The two real PLUS recordings in ``../shared/data/plus-spine-us`` show none of these (no 8-pixel
block period in their B-mode region, measured: the recording's line-interpolation period of about
2.2 px is the only one; they were captured digitally), so they cannot calibrate these settings:
the defaults leave the path lossless, and a scenario that models a particular card sets them.
The geometry is unchanged (the card scales the whole frame back to the screen's size), so the
screen layout, the calibration and the truth stay as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CaptureParams", "capture", "capture_params_from_scenario"]


@dataclass(frozen=True)
class CaptureParams:
    """The capture card's effect on a frame (:mod:`sim.capture`); all off by default.

    Attributes
    ----------
    source_lines : int
        Lines of the console's video output, which the card scales to the screen's height
        (0: the screen's own, no scaling).
    jpeg_quality : int
        MJPEG quality, 1-100 (0: lossless, as an uncompressed YUY2 or RGB capture).
    limited_range : bool
        Gray levels compressed into 16-235 (TV range read as full range).
    """

    source_lines: int = 0
    jpeg_quality: int = 0
    limited_range: bool = False

    @property
    def is_off(self) -> bool:
        return self.source_lines == 0 and self.jpeg_quality == 0 and not self.limited_range


def capture(screen: np.ndarray, params: CaptureParams) -> np.ndarray:
    """The frame the card delivers for a console screen (H, W, 3) or (H, W) uint8; the same
    size and type. Order: the card scales what it receives, compresses it, and the levels are
    read as it sent them."""
    if params.is_off:
        return screen
    out = np.asarray(screen)
    H, W = out.shape[:2]
    if params.source_lines and params.source_lines != H:
        w = max(1, round(W * params.source_lines / H))
        small = cv2.resize(out, (w, params.source_lines), interpolation=cv2.INTER_AREA)
        out = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    if params.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(params.jpeg_quality)])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
            raise RuntimeError("JPEG encoding of a captured frame failed")
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if params.limited_range:
        lut = np.round(16 + np.arange(256) * (219 / 255)).astype(np.uint8)
        out = cv2.LUT(out, lut)
    return np.ascontiguousarray(out, dtype=np.uint8)


def capture_params_from_scenario(scenario: dict) -> CaptureParams:
    """The ``capture.*`` keys of a validated scenario."""
    c = scenario["capture"]
    return CaptureParams(source_lines=int(c["source_lines"]), jpeg_quality=int(c["jpeg_quality"]),
                         limited_range=bool(c["limited_range"]))
