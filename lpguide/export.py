"""Export a recorded dataset as a PLUS sequence file (tracked B-mode images that 3D Slicer opens)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import lpguide
from lpguide.calibration import world_T_probetip
from lpguide.dataset import open_dataset
from lpguide.errors import InputError
from lpguide.geometry.transforms import invert
from lpguide.integrity.reference import patient_reference, probe_only
from lpguide.io_utils import check_output_file
from lpguide.plus.sequence import write_plus_sequence, written_by_lpguide
from lpguide.session import bmode_image, session_calibration, session_layout

SUFFIXES = (".igs.mha", ".seq.mha", ".mha", ".seq.nrrd", ".nrrd")


def export_plus_sequence(dataset: str | Path, out: str | Path) -> dict:
    """Write ``dataset`` as a PLUS sequence file ``out`` (``.igs.mha`` or ``.seq.nrrd``).

    Per frame: the B-mode image (cropped from the screen with the session's layout when the frames
    are screen captures), ``ProbeToTrackerTransform`` (``world_T_probetip`` from the markers and
    the session's calibration; INVALID when a marker is occluded), ``ImageToProbeTransform`` (the
    calibration with its mm/px scaling, as PLUS stores it) and ``ImageToTrackerTransform``; with a
    patient reference also ``ReferenceToTrackerTransform``, ``ProbeToReferenceTransform`` and
    ``ImageToReferenceTransform`` (INVALID where the reference is unusable).

    ``out`` is checked before anything is read: an existing file is replaced only when lpguide
    wrote it (its header's ``lpguideWriter`` field); the file appears complete or not at all.
    """
    out = Path(out)
    if not out.name.lower().endswith(SUFFIXES):
        raise InputError(out, f"a PLUS sequence file must end in {', '.join(SUFFIXES)}")
    check_output_file(out, inputs=[dataset], owned=written_by_lpguide)
    full = open_dataset(dataset)
    reference = patient_reference(full)
    ds = probe_only(full)  # the cuff's markers, in world
    if len(ds) == 0:
        raise InputError(ds.path, "dataset holds no frames")
    calib = session_calibration(ds)
    layout = session_layout(ds)
    images = np.stack([bmode_image(ds, i, layout, calib.image_size_px) for i in range(len(ds))])
    h, w = images.shape[1:3]
    su, sv = calib.pixel_spacing_mm
    probe_T_image = calib.probetip_T_image @ np.diag([su, sv, 1.0, 1.0])
    tracker_T_probe = world_T_probetip(ds.positions_mm, calib, allow_nan=True) if ds.positions_mm.shape[1] == 3 \
        else np.full((len(ds), 4, 4), np.nan)
    transforms = {
        "ProbeToTracker": tracker_T_probe,
        "ImageToProbe": np.broadcast_to(probe_T_image, (len(ds), 4, 4)).copy(),
        "ImageToTracker": tracker_T_probe @ probe_T_image,
    }
    if reference is not None:  # PLUS's way: everything also relative to the patient's reference
        tracker_T_ref = reference.world_T_reference  # NaN where the reference is unusable
        transforms["ReferenceToTracker"] = tracker_T_ref
        transforms["ProbeToReference"] = invert(tracker_T_ref) @ tracker_T_probe  # NaN rows stay NaN
        transforms["ImageToReference"] = transforms["ProbeToReference"] @ probe_T_image
    write_plus_sequence(out, images, ds.image_time_s, transforms, orientation="MF",
                        writer_tag=f"lpguide {lpguide.__version__} export-plus")
    invalid = int(np.isnan(tracker_T_probe).any(axis=(1, 2)).sum())
    return {"n_frames": len(ds), "size_px": (w, h), "n_frames_invalid": invalid, "path": str(out)}
