"""What the user sees: the B-mode frame with the drawn safe regions, paths and angles, or the
withheld banner with its reason."""

from __future__ import annotations

import functools
from collections.abc import Mapping

import cv2
import numpy as np

from lpguide.guidance.projection import ImagePath

# --------------------------------------------------------------------------------------------------
# Drawing

#: Colours, BGR.
GREEN = (0, 200, 0)
RED = (0, 0, 210)
YELLOW = (0, 230, 255)
WHITE = (255, 255, 255)


def banner_text(reason: str) -> str:
    """The withheld banner: ``"NOT REGISTERED — guidance withheld: <reason>"``."""
    return f"NOT REGISTERED \u2014 guidance withheld: {reason}"


_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _ascii(text: str) -> str:
    """Hershey fonts draw ASCII only: the em dash becomes '-'."""
    return text.replace("\u2014", "-").encode("ascii", "replace").decode()


@functools.lru_cache(maxsize=512)
def _wrap(text: str, width_px: int, scale: float) -> tuple[str, ...]:
    """Greedy word wrap of ``text`` to lines at most ``width_px`` wide (a long word stays whole).
    Kept per text and width: a withheld reason is drawn on frame after frame, and measuring its
    words took 0.3 ms of each."""
    lines: list[str] = []
    for word in _ascii(text).split():
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(trial, _FONT, scale, 1)[0][0] <= width_px:
            lines[-1] = trial
        else:
            lines.append(word)
    return tuple(lines) or ("",)


def _put(img: np.ndarray, text: str, org: tuple[int, int], scale: float, colour) -> None:
    cv2.putText(img, _ascii(text), org, _FONT, scale, colour, 1, cv2.LINE_AA)


def draw_overlay(
    bmode: np.ndarray,
    masks: Mapping[str, np.ndarray] | None,
    entries: Mapping[str, ImagePath | None] | None,
    status: str,
    reason: str = "",
    alpha: float = 0.35,
    bound_mm: float | None = None,
) -> np.ndarray:
    """The guidance overlay on a B-mode frame (BGR uint8).

    ``status == "valid"``: each level's safe region blended translucent green with an outline,
    the path (entry dot, needle line to the target) in yellow and a text line per level with its
    angles. Any other status (``"withheld"``): no region, path or angle at all, only a plain red
    banner :func:`banner_text` across the top: a stale or unverified region never looks valid.

    Parameters
    ----------
    bmode : (H, W) gray or (H, W, 3) BGR image, uint8.
    masks : level -> (H, W) bool from :func:`region_in_image` (ignored when withheld).
    entries : level -> :class:`ImagePath` or None (ignored when withheld).
    status : ``"valid"`` or ``"withheld"``.
    reason : why guidance is withheld (shown in the banner).
    alpha : opacity of the green fill.
    bound_mm : the predicted 95 % error bound of the drawn targets (shown beside the region, and
        the region already eroded by it), mm.
    """
    img = np.asarray(bmode)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
    h, w = out.shape[:2]
    scale = max(0.35, min(1.0, w / 900.0))
    line_h = int(round(30 * scale)) + 6
    if status != "valid":
        lines = _wrap(banner_text(reason or "registration not verified"), w - 12, scale)
        cv2.rectangle(out, (0, 0), (w - 1, line_h * len(lines) + 8), RED, thickness=-1)
        for i, text in enumerate(lines):
            _put(out, text, (6, line_h * (i + 1) - 2), scale, WHITE)
        return out
    masks = masks or {}
    entries = entries or {}
    union = np.zeros((h, w), bool)
    for m in masks.values():
        if m is not None and m.shape == (h, w):
            union |= m
    rows = np.flatnonzero(union.any(axis=1))
    if len(rows):
        # blended and traced within the regions' bounding box: the same pixels as over the whole
        # image (a test checks), several times faster
        cols = np.flatnonzero(union.any(axis=0))
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        box = out[r0:r1, c0:c1]
        u8 = union[r0:r1, c0:c1].astype(np.uint8)
        green = np.empty_like(box)
        for channel, value in enumerate(GREEN):  # (``green[:] = GREEN`` is 5x slower)
            green[..., channel] = value
        cv2.copyTo(cv2.addWeighted(box, 1 - alpha, green, alpha, 0.0), u8, box)  # into ``out``
        contours, _ = cv2.findContours(u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(int(c0), int(r0)))
        cv2.drawContours(out, contours, -1, GREEN, 1, cv2.LINE_AA)
    texts = []
    for level in sorted(set(masks) | set(entries)):
        p = entries.get(level)
        if p is not None:
            e = tuple(int(round(c)) for c in p.entry_uv)
            tg = tuple(int(round(c)) for c in p.target_uv)
            cv2.line(out, e, tg, YELLOW, 2, cv2.LINE_AA)
            cv2.circle(out, e, 5, YELLOW, -1, cv2.LINE_AA)
            cv2.drawMarker(out, tg, YELLOW, cv2.MARKER_CROSS, 12, 2)
            tag = "" if p.kind == "recommended" else " in-plane"
            texts.append(f"{level}{tag}: ceph {p.cephalad_deg:+.0f} left {p.left_deg:+.0f} deg, "
                         f"{p.depth_mm:.0f} mm")
        elif masks.get(level) is not None and masks[level].any():
            texts.append(f"{level}: safe region")
    if bound_mm is not None and np.isfinite(bound_mm):
        texts.append(f"target within +-{bound_mm:.1f} mm (95 %), region eroded by it")
    y = line_h  # text last, on a dark backdrop, so that no drawing hides it
    for line in (ln for text in texts for ln in _wrap(text, w - 12, scale)):
        (tw, th), base = cv2.getTextSize(line, _FONT, scale, 1)
        cv2.rectangle(out, (3, y - th - 3), (min(w - 1, 9 + tw), y + base), (0, 0, 0), -1)
        _put(out, line, (6, y), scale, GREEN)
        y += line_h
    return out
