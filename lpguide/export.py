"""Export a recorded dataset as a PLUS sequence file (tracked B-mode images that 3D Slicer opens)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lpguide.calibration import ProbeCalibration, world_T_probetip
from lpguide.dataset import open_dataset
from lpguide.errors import InputError
from lpguide.hardware.screen_layout import LOGIQ_E9, crop_bmode
from lpguide.plus.sequence import write_plus_sequence


def export_plus_sequence(dataset: str | Path, out: str | Path) -> dict:
    """Write ``dataset`` as a PLUS sequence file ``out`` (``.igs.mha`` or ``.seq.nrrd``).

    Per frame: the B-mode image (cropped from the screen with the session's layout when the frames
    are screen captures), ``ProbeToTrackerTransform`` (``world_T_probetip`` from the markers and
    the session's calibration; INVALID when a marker is occluded), ``ImageToProbeTransform`` (the
    calibration with its mm/px scaling, as PLUS stores it) and ``ImageToTrackerTransform``.
    """
    ds = open_dataset(dataset)
    if len(ds) == 0:
        raise InputError(ds.path, "dataset holds no frames")
    cal = ds.session.get("calibration")
    if not cal:
        raise InputError(ds.path / "session.json", "no calibration: cannot place the images (record with --calibration)")
    calib = ProbeCalibration.from_dict(cal)
    settings = ds.session.get("settings") or {}
    layout = LOGIQ_E9.get(int(settings["depth_in"])) if settings.get("screen_layout") == "LOGIQ_E9" else None
    images = []
    for i in range(len(ds)):
        img = ds.load_image(i)
        images.append(crop_bmode(img, layout) if layout is not None else (img[..., 1] if img.ndim == 3 else img))
    images = np.stack(images)
    h, w = images.shape[1:3]
    if (w, h) != tuple(calib.image_size_px):
        raise InputError(ds.path / "session.json", f"calibration image_size_px {tuple(calib.image_size_px)} does not match the images ({w}, {h})")
    su, sv = calib.pixel_spacing_mm
    probe_T_image = calib.probetip_T_image @ np.diag([su, sv, 1.0, 1.0])
    tracker_T_probe = world_T_probetip(ds.positions_mm, calib, allow_nan=True) if ds.positions_mm.shape[1] == 3 \
        else np.full((len(ds), 4, 4), np.nan)
    transforms = {
        "ProbeToTracker": tracker_T_probe,
        "ImageToProbe": np.broadcast_to(probe_T_image, (len(ds), 4, 4)).copy(),
        "ImageToTracker": tracker_T_probe @ probe_T_image,
    }
    write_plus_sequence(out, images, ds.image_time_s, transforms, orientation="MF")
    invalid = int(np.isnan(tracker_T_probe).any(axis=(1, 2)).sum())
    return {"n_frames": len(ds), "size_px": (w, h), "n_frames_invalid": invalid, "path": str(out)}
