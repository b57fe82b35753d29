"""Dynamic frames (thesis Fig. 4.1): the MRI slice along each image plane beside the frame and its overlay."""

from __future__ import annotations

import cv2
import numpy as np

from lpguide.calibration import world_T_image
from lpguide.errors import InputError
from lpguide.geometry.transforms import invert
from lpguide.imaging.edges import draw_rows
from lpguide.mri.slicing import mri_slice
from lpguide.report.pictures import (
    fig_block,
    gray_bgr,
    grid,
    img_tag,
    labelled,
)
from lpguide.report.run import (
    GREEN,
    RED,
    YELLOW,
    RunData,
    Skip,
)


def section_montage(run: RunData) -> str:
    est, ds = run.need_est(), run.need_ds()
    calib = run.calib
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    frames = run.montage_frames()
    notes = []
    try:
        vol, lo, hi = run.volume()
    except (Skip, InputError) as err:
        vol = None
        notes.append(f"MRI slices left out: {err}")
    try:
        bone = run.bone_scene()
    except Skip as err:
        bone = None
        notes.append(f"MRI bone edge left out: {err}")
    overlay_dir = run.results / "overlay"
    n_overlay = 0
    from lpguide.registration import virtual_probe_rows

    iou = None
    try:
        iou = run.iou()
    except Exception:  # noqa: BLE001 - the titles simply go without the IoU
        pass
    tiles = []
    scale = 0.5
    for j in frames:
        i = int(est["dynamic_rows"][j])
        wTi = world_T_image(ds.positions_mm[i], calib)
        mri_T_image = invert(est["world_T_mri_after"][j]) @ wTi
        mri_rows = virtual_probe_rows(bone, mri_T_image, spacing, (h, w)) if bone is not None else None
        img = run.image(i)
        png = overlay_dir / f"{i:06d}.png"
        us = cv2.imread(str(png)) if png.is_file() else None
        if us is None or us.shape[:2] != (h, w):
            us = gray_bgr(img)
            if "drawn_mask" in est:
                drawn = np.unpackbits(est["drawn_mask"][j], axis=-1, count=w).astype(bool)
                us[drawn] = (0.6 * us[drawn] + 0.4 * np.array(GREEN)).astype(np.uint8)
        else:
            n_overlay += 1
        draw_rows(us, est["edge_rows"][j], RED, 2)
        draw_rows(us, mri_rows, YELLOW, 1)
        if vol is not None:
            sl = mri_slice(vol, mri_T_image, spacing, (h, w))
            mri = gray_bgr(np.clip((sl - lo) / (hi - lo) * 255, 0, 255))
            draw_rows(mri, mri_rows, YELLOW, 2)
            pair = np.hstack([mri, np.full((h, 4, 3), 255, np.uint8), us])
        else:
            pair = us
        pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        title = f"frame {i}"
        if iou is not None and np.isfinite(iou["iou_after"][j]):
            title += f"  IoU {iou['iou_before'][j]:.2f} -> {iou['iou_after'][j]:.2f}"
        if "status" in est:
            title += f"  [{est['status'][j]}]"
        tiles.append(labelled(pair, title))
    if n_overlay < len(frames):
        notes.append(f"{len(frames) - n_overlay} of {len(frames)} frames had no pipeline overlay in "
                     f"{overlay_dir}; drawn from the estimates' region mask instead")
    left = "left the MRI slice along the image plane, right " if vol is not None else ""
    desc = (f"{len(frames)} of the {len(est['dynamic_rows'])} dynamic frames, evenly spread: {left}the "
            "ultrasound frame with the guidance overlay the pipeline drew (green: safe insertion "
            "region). The MRI is cut along the tracked image plane with the registration after the "
            "local optimisation of that frame. Red: bone edge detected in the ultrasound; yellow: "
            "the MRI bone surface as the virtual probe sees it. Where red and yellow agree the "
            "MRI sits where the ultrasound sees the bone. Title: the frame's IoU before -> after "
            "the local optimisation, and the guidance status.")
    ncols = 4 if vol is not None else 8
    body = img_tag(grid(tiles, min(ncols, len(tiles))), "dynamic frames montage", width="100%")
    return fig_block(desc, body, notes)
