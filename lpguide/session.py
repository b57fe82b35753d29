"""What a dataset's ``session.json`` says, read once and checked: screen layout, calibration, protocol.

Every value the pipeline takes from ``session.json`` goes through here, so that a bad value is
one line naming ``session.json``, the key and the problem (:class:`~lpguide.errors.InputError`),
never a ``KeyError`` from deep inside the pipeline.

- ``settings.screen_layout`` / ``settings.depth_in``: where the B-mode image sits on the
  captured screen (:data:`lpguide.hardware.screen_layout.LOGIQ_E9`); no layout means the frames
  are B-mode images already.
- ``calibration``: :class:`lpguide.calibration.ProbeCalibration`.
- ``protocol``: ``phase`` (one of ``"registration"`` / ``"dynamic"`` / ``"idle"`` per row, in
  row order; ``idle``: a frame a live session showed without using it, e.g. while it registered,
  :mod:`lpguide.live.recording`; the pipeline leaves it out),
  ``landmark_frames`` (level -> row indices of that level's landmark capture, registration rows),
  ``registration_sweep`` (optional: ``{"from": "L1", "to": "L5"}``, the levels the registration
  sweep started and ended over; the integrity checks compare it with the registered spine).
  Without a protocol every row is a registration frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lpguide.calibration import CalibrationError, ProbeCalibration
from lpguide.dataset import Dataset
from lpguide.errors import InputError
from lpguide.hardware.screen_layout import LOGIQ_E9, ScreenLayout, crop_bmode

__all__ = ["PHASES", "Protocol", "bmode_image", "frame_bmode", "session_calibration", "session_layout",
           "session_protocol"]

PHASES = ("registration", "dynamic", "idle")
LAYOUTS = {"LOGIQ_E9": LOGIQ_E9}


def _where(ds: Dataset):
    return ds.path / "session.json"


def _section(ds: Dataset, name: str) -> dict:
    v = ds.session.get(name)
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise InputError(_where(ds), f"{name}: expected an object, got {type(v).__name__}")
    return v


def session_layout(ds: Dataset) -> ScreenLayout | None:
    """The screen layout the frames were captured with (None: the frames are B-mode already)."""
    settings = _section(ds, "settings")
    name = settings.get("screen_layout")
    if name is None:
        return None
    if name not in LAYOUTS:
        raise InputError(_where(ds), f"settings.screen_layout = {name!r}: unknown (known: "
                                     f"{', '.join(LAYOUTS)}; omit it for B-mode frames)")
    depth = settings.get("depth_in")
    layouts = LAYOUTS[name]
    if isinstance(depth, bool) or not isinstance(depth, (int, float)) or depth not in layouts:
        raise InputError(_where(ds), f"settings.depth_in = {depth!r}: the {name} screen layout has "
                                     f"depths {', '.join(map(str, layouts))} (inches)")
    return layouts[int(depth)]


def session_calibration(ds: Dataset) -> ProbeCalibration:
    """The probe calibration stored with the session."""
    cal = ds.session.get("calibration")
    if not cal:
        raise InputError(_where(ds), "no calibration: the frames cannot be placed in 3D "
                                     "(record with --calibration)")
    try:
        return ProbeCalibration.from_dict(cal)
    except CalibrationError as err:
        raise InputError(_where(ds), str(err)) from None


def bmode_image(ds: Dataset, i: int, layout: ScreenLayout | None,
                size_px: tuple[int, int] | None = None) -> np.ndarray:
    """Row ``i``'s gray B-mode image, cropped from the screen when there is a layout.

    ``size_px`` (width, height), e.g. the calibration's ``image_size_px``, is checked too. Errors
    name the image file.
    """
    return frame_bmode(ds.load_image(i), layout, size_px, where=ds.image_path(i))


def frame_bmode(img: np.ndarray, layout: ScreenLayout | None, size_px: tuple[int, int] | None = None,
                where="frame") -> np.ndarray:
    """A frame's gray B-mode image: cropped from the screen with ``layout``, else the frame itself
    (gray: B = G = R); its size checked against the screen layout and ``size_px``. Errors name
    ``where`` (the image file, or the live frame)."""
    if layout is not None:
        W, H = layout.screen_size_px
        if img.shape[:2] != (H, W):
            raise InputError(where, f"is {img.shape[1]}x{img.shape[0]} px; the session's "
                                    f"screen layout expects {W}x{H} screen captures")
        out = crop_bmode(img, layout)
    else:
        out = np.ascontiguousarray(img[..., 1]) if img.ndim == 3 else img
    if size_px is not None and (out.shape[1], out.shape[0]) != tuple(size_px):
        what = "its B-mode crop is" if layout is not None else "is"
        raise InputError(where, f"{what} {out.shape[1]}x{out.shape[0]} px; the "
                                f"calibration's image_size_px is {size_px[0]}x{size_px[1]}")
    return out


@dataclass(frozen=True)
class Protocol:
    """Which rows are registration and dynamic frames, and the landmark captures (row indices)."""

    phase: tuple[str, ...]
    landmark_frames: dict[str, list[int]] = field(default_factory=dict)
    declared: bool = True
    warnings: tuple[str, ...] = ()
    registration_sweep: dict[str, str] | None = None  # {"from": level, "to": level}

    @property
    def registration_rows(self) -> list[int]:
        return [i for i, p in enumerate(self.phase) if p == "registration"]

    @property
    def dynamic_rows(self) -> list[int]:
        return [i for i, p in enumerate(self.phase) if p == "dynamic"]


def session_protocol(ds: Dataset) -> Protocol:
    """The session's protocol, checked against the rows (one-line errors naming the key)."""
    where = _where(ds)
    proto = _section(ds, "protocol")
    n = len(ds)
    warnings: list[str] = []
    if "phase" not in proto:
        if proto.get("landmark_frames"):
            raise InputError(where, "protocol.landmark_frames given without protocol.phase")
        return Protocol(("registration",) * n, {}, declared=bool(proto))
    phase = proto["phase"]
    if not isinstance(phase, list):
        raise InputError(where, f"protocol.phase: expected a list (one entry per frame), got "
                                f"{type(phase).__name__}")
    for k, p in enumerate(phase):
        if p not in PHASES:
            raise InputError(where, f"protocol.phase[{k}] = {p!r}: expected one of "
                                    f"{', '.join(map(repr, PHASES))}")
    # a recording killed mid-frame (an image without its row), or before it closed (no
    # "summary": a live recording writes the protocol before each frame's commit)
    cut_short = (any("incomplete last row" in w or "without a row" in w for w in ds.warnings)
                 or "summary" not in ds.session)
    if len(phase) != n:
        if len(phase) > n and cut_short:
            warnings.append(f"protocol.phase has {len(phase)} entries for {n} frames (the recording "
                            f"was cut short); the last {len(phase) - n} are ignored")
            phase = phase[:n]
        else:
            raise InputError(where, f"protocol.phase has {len(phase)} entries for {n} frames")
    lf = proto.get("landmark_frames") or {}
    if not isinstance(lf, dict):
        raise InputError(where, f"protocol.landmark_frames: expected an object level -> frames, got "
                                f"{type(lf).__name__}")
    landmarks: dict[str, list[int]] = {}
    for level, rows in lf.items():
        if not isinstance(rows, list) or not all(isinstance(r, int) and not isinstance(r, bool)
                                                 for r in rows):
            raise InputError(where, f"protocol.landmark_frames.{level} = {rows!r}: expected a list "
                                    "of frame rows")
        for r in rows:
            if not 0 <= r < n:
                raise InputError(where, f"protocol.landmark_frames.{level}: frame {r} is outside "
                                        f"the dataset's {n} frames (rows 0-{n - 1})")
            if phase[r] != "registration":
                raise InputError(where, f"protocol.landmark_frames.{level}: frame {r} is a "
                                        f"{phase[r]} frame, not a registration frame")
        landmarks[str(level)] = list(rows)
    sweep = proto.get("registration_sweep")
    if sweep is not None:
        if not (isinstance(sweep, dict) and set(sweep) == {"from", "to"}
                and all(isinstance(v, str) and v for v in sweep.values()) and sweep["from"] != sweep["to"]):
            raise InputError(where, f"protocol.registration_sweep = {sweep!r}: expected "
                                    '{"from": level, "to": level}, e.g. {"from": "L1", "to": "L5"}')
        sweep = {"from": sweep["from"], "to": sweep["to"]}
    return Protocol(tuple(phase), landmarks, True, tuple(warnings), sweep)
