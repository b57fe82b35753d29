"""The thesis' metric per dynamic frame: the IoU of the bone-and-shadow mask under the detected
ultrasound edges and the MRI slice's mask (the virtual probe through the segmented MRI at the
estimate), registration alone ("before") and after the local optimisation ("after"); with a
truth sidecar, the MRI slice's mask against the true bone mask as well."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lpguide.calibration import world_T_image
from lpguide.dataset import Dataset, open_dataset
from lpguide.evaluation.truth import Truth, find_truth
from lpguide.geometry.mesh_io import load_mesh
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import invert
from lpguide.imaging.masks import mask_iou, shadow_mask_from_rows
from lpguide.integrity.reference import probe_only
from lpguide.registration import virtual_probe_rows
from lpguide.session import session_calibration

__all__ = ["iou_arrays", "iou_per_frame"]


def registration_per_frame(reg: dict, est: dict) -> np.ndarray:
    """(n, 4, 4): the global registration alone in ``world`` at each dynamic frame of a run
    (``registration.json`` as ``reg``, ``estimates.npz`` as ``est``): the same ``world_T_mri``
    for every frame, or, with a patient reference, ``reference_T_mri`` carried by the
    reference's pose at each frame."""
    n = len(est["dynamic_rows"])
    ref = reg.get("patient_reference")
    if ref and "world_T_reference" in est:
        return np.asarray(est["world_T_reference"], float) @ np.asarray(ref["reference_T_mri"], float)
    return np.tile(np.asarray(reg["world_T_mri"], float), (n, 1, 1))


def iou_arrays(ds: Dataset, est: dict, world_T_mri_registration: np.ndarray, bone: MeshScene,
               calib, truth: Truth | None = None) -> dict[str, np.ndarray]:
    """Per dynamic frame (NaN for a frame with an occluded marker, which is not scored):
    ``iou_before``, ``iou_after`` and, with ``truth``, ``iou_truth_before``, ``iou_truth_after``.
    ``world_T_mri_registration``: (4, 4), or (n, 4, 4) one per dynamic frame
    (:func:`registration_per_frame`)."""
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    dyn = est["dynamic_rows"]
    T_regs = np.asarray(world_T_mri_registration, float)
    T_regs = np.broadcast_to(T_regs, (len(dyn), 4, 4)) if T_regs.ndim == 2 else T_regs
    keys = ["iou_before", "iou_after"] + (["iou_truth_before", "iou_truth_after"] if truth else [])
    out = {k: np.full(len(dyn), np.nan) for k in keys}
    for j, i in enumerate(dyn):
        if ds.occluded[i].any():
            continue
        wTi = world_T_image(ds.positions_mm[i], calib)
        us_mask = shadow_mask_from_rows(est["edge_rows"][j], h)
        true_mask = (shadow_mask_from_rows(truth.rows_on_image(i, spacing, w), h)
                     if truth is not None else None)
        for stage, T in (("before", T_regs[j]), ("after", est["world_T_mri_after"][j])):
            rows = virtual_probe_rows(bone, invert(T) @ wTi, spacing, (h, w))
            mri_mask = shadow_mask_from_rows(rows, h)
            out[f"iou_{stage}"][j] = mask_iou(us_mask, mri_mask)
            if true_mask is not None:
                out[f"iou_truth_{stage}"][j] = mask_iou(true_mask, mri_mask)
    return out


def iou_per_frame(dataset: str | Path, results: str | Path,
                  bone: MeshScene | None = None) -> dict[str, np.ndarray]:
    """:func:`iou_arrays` of a processed dataset (``results`` = the pipeline's output folder).

    Needs no truth; the ``iou_truth_*`` arrays are there when the dataset has a truth sidecar.
    ``bone``: the scene of ``results/mri_bone.stl`` when the caller has it already.

    Returns
    -------
    dict with ``dynamic_rows`` (n,) int and the arrays of :func:`iou_arrays`.
    """
    dataset, results = Path(dataset), Path(results)
    ds = probe_only(open_dataset(dataset))
    reg = json.loads((results / "registration.json").read_text())
    with np.load(results / "estimates.npz") as z:
        est = {k: z[k] for k in ("dynamic_rows", "world_T_mri_after", "edge_rows", "world_T_reference")
               if k in z.files}
    if bone is None:
        bone = MeshScene.shared(load_mesh(results / "mri_bone.stl"))
    out = iou_arrays(ds, est, registration_per_frame(reg, est), bone, session_calibration(ds),
                     find_truth(dataset))
    return {"dynamic_rows": np.asarray(est["dynamic_rows"], int), **out}
