"""Scoring a pipeline run against the twin's truth sidecar (``DATASET/truth/``).

Only this module reads the truth, and only to score: the pipeline's outputs (``registration.json``,
``estimates.npz``) are compared with the true ``world_T_mri(t)``, the true bone surface per scan
line and the planning targets. Metric keys carry their units and keep their meaning (README).

Bone masks (the thesis' IoU) are *bone-and-shadow* masks: in each image column, the pixels at and
below the first bone surface. ``iou_before_mean`` / ``iou_after_mean`` compare the mask under the
detected ultrasound edges with the MRI slice's mask (the virtual probe through the segmented MRI at
the estimated ``world_T_mri``), before and after the local optimisation, as the thesis did;
``iou_truth_*`` compare the MRI slice's mask with the true bone mask instead. "Before" is the
global registration alone; "after" is the estimate carried through the local optimisation up to
and including that frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from lpguide.calibration import world_T_image
from lpguide.dataset import open_dataset
from lpguide.errors import InputError
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import apply, invert, transform_error
from lpguide.imaging.masks import mask_iou, shadow_mask_from_rows
from lpguide.imaging.scoring import edge_scores
from lpguide.landmarks import Landmarks
from lpguide.registration import virtual_probe_rows
from lpguide.session import session_calibration


def _truth(dataset: Path) -> tuple[dict, dict]:
    folder = dataset / "truth"
    if not (folder / "frames.npz").is_file():
        raise InputError(folder, "no truth sidecar (only simulated datasets can be scored)")
    with np.load(folder / "frames.npz") as z:
        frames = {k: z[k] for k in z.files}
    return frames, json.loads((folder / "truth.json").read_text())


def truth_rows_on_image_grid(rows_sim: np.ndarray, sim_spacing: tuple[float, float],
                             image_spacing: tuple[float, float], width: int) -> np.ndarray:
    """Resample the simulator's per-line truth rows onto the cropped image's columns and rows."""
    su_s, sv_s = sim_spacing
    su, sv = image_spacing
    x = np.arange(width) * su / su_s  # fractional simulator line of each image column
    k0 = np.clip(np.floor(x).astype(int), 0, len(rows_sim) - 1)
    k1 = np.clip(k0 + 1, 0, len(rows_sim) - 1)
    f = x - np.floor(x)
    a, b = rows_sim[k0], rows_sim[k1]
    r = np.where(np.isfinite(a) & np.isfinite(b), (1 - f) * a + f * b, np.where(f < 0.5, a, b))
    return r * sv_s / sv


def score(dataset: str | Path, results: str | Path, mri_dir: str | Path) -> dict:
    """Metrics of one run (``results`` = the pipeline's output folder) against the truth."""
    dataset, results = Path(dataset), Path(results)
    ds = open_dataset(dataset)
    truth, meta = _truth(dataset)
    reg = json.loads((results / "registration.json").read_text())
    with np.load(results / "estimates.npz") as z:
        est = {k: z[k] for k in z.files}
    from lpguide.pipeline import planning_paths

    lm = Landmarks.load(planning_paths(mri_dir)[1])
    targets = lm.interspinous_targets
    calib = session_calibration(ds)
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    bone = MeshScene(trimesh.load(results / "mri_bone.stl", force="mesh"))

    T_reg = np.asarray(reg["world_T_mri"], float)
    i_reg = int(est["registration_rows"][-1])
    T_true_reg = truth["world_T_mri"][i_reg]
    rot_deg, trans_mm = transform_error(T_reg, T_true_reg)
    names = sorted(targets)
    P = np.array([targets[k] for k in names])
    tre_reg = np.linalg.norm(apply(T_reg, P) - apply(T_true_reg, P), axis=1)

    dyn = est["dynamic_rows"]
    tre_dyn_before, tre_dyn_after = [], []
    tre_img_before, tre_img_after = [], []
    iou_b, iou_a, iou_tb, iou_ta = [], [], [], []
    edge_est, edge_true = [], []
    sim_spacing = tuple(meta["bmode_pixel_spacing_mm"])
    for j, i in enumerate(dyn):
        Ttrue = truth["world_T_mri"][i]
        # "before" = the global registration alone (the thesis' baseline); "after" = the carried
        # estimate once this frame's local optimisation has run
        stages = (("before", T_reg), ("after", est["world_T_mri_after"][j]))
        # in world: the maintained estimate (6dof mode: without the frame's in-plane view)
        kept = est.get("world_T_mri_tracked", est["world_T_mri_after"])[j]
        for T, acc in zip((T_reg, kept), (tre_dyn_before, tre_dyn_after)):
            acc.append(np.linalg.norm(apply(T, P) - apply(Ttrue, P), axis=1))
        # where the targets land in this frame's image (what the overlay shows): through the
        # tracked pose with the estimate, against the true pose with the true world_T_mri
        if not ds.occluded[i].any():
            wTi_est = world_T_image(ds.positions_mm[i], calib)
            wTi_true = truth["world_T_probetip"][i] @ calib.probetip_T_image
            p_true = apply(invert(wTi_true) @ Ttrue, P)
            for (_, T), acc in zip(stages, (tre_img_before, tre_img_after)):
                acc.append(np.linalg.norm(apply(invert(wTi_est) @ T, P) - p_true, axis=1))
        true_rows = truth_rows_on_image_grid(truth["bone_surface_px"][i], sim_spacing, spacing, w)
        edge_est.append(est["edge_rows"][j])
        edge_true.append(true_rows)
        if ds.occluded[i].any():
            continue
        wTi = world_T_image(ds.positions_mm[i], calib)
        us_mask = shadow_mask_from_rows(est["edge_rows"][j], h)
        true_mask = shadow_mask_from_rows(true_rows, h)
        for (_, T), acc_us, acc_true in zip(stages, (iou_b, iou_a), (iou_tb, iou_ta)):
            rows = virtual_probe_rows(bone, invert(T) @ wTi, spacing, (h, w))
            mri_mask = shadow_mask_from_rows(rows, h)
            acc_us.append(mask_iou(us_mask, mri_mask))
            acc_true.append(mask_iou(true_mask, mri_mask))
    guidance = _score_guidance(dataset, results, est, truth, lm, calib, ds)
    es = edge_scores(np.stack(edge_est), np.stack(edge_true), spacing) if edge_est else {}
    after = np.concatenate(tre_dyn_after) if tre_dyn_after else np.array([np.nan])
    before = np.concatenate(tre_dyn_before) if tre_dyn_before else np.array([np.nan])
    ms = est["frame_ms"]

    def r(x, nd=4):
        return None if x is None or not np.isfinite(x) else round(float(x), nd)

    return {
        "iou_before_mean": r(np.mean(iou_b)) if iou_b else None,
        "iou_after_mean": r(np.mean(iou_a)) if iou_a else None,
        "iou_truth_before_mean": r(np.mean(iou_tb)) if iou_tb else None,
        "iou_truth_after_mean": r(np.mean(iou_ta)) if iou_ta else None,
        "tre_mm_median": r(np.median(tre_reg)),
        "tre_mm_p95": r(np.percentile(tre_reg, 95)),
        "tre_mm_per_target": {k: r(v) for k, v in zip(names, tre_reg)},
        "tre_mm_median_dynamic_before_local": r(np.median(before)),
        "tre_mm_median_after_local": r(np.median(after)),
        "tre_mm_p95_after_local": r(np.percentile(after, 95)),
        **_image_tre(tre_img_before, tre_img_after, r),
        "rotation_error_deg": r(rot_deg),
        "translation_error_mm": r(trans_mm),
        "registration_fitness": r(reg["fitness"]),
        "registration_inlier_rmse_mm": r(reg["inlier_rmse_mm"]),
        "edge_error_mm_mean": r(es.get("edge_error_mm_mean")),
        "edge_recall": r(es.get("edge_recall")),
        "edge_precision": r(es.get("edge_precision")),
        "edge_error_mm_median": r(es.get("edge_error_mm_median")),
        "edge_recall_facing": r(es.get("edge_recall_facing")),
        "edge_error_mm_axial_mean": r(es.get("edge_error_mm_axial_mean")),
        "frame_ms_p50": r(np.nanmedian(ms), 2) if len(ms) else None,
        "frame_ms_p95": r(np.nanpercentile(ms, 95), 2) if len(ms) else None,
        "registration_s": r(reg["registration_s"], 3),
        **guidance,
        "n_frames_dynamic": int(len(dyn)),
        "n_frames_registration": int(len(est["registration_rows"])),
    }


def _image_tre(before: list, after: list, r) -> dict:
    """Target error in the image frame (mm), before and after the local optimisation."""
    out = {}
    for name, acc in (("before_local", before), ("after_local", after)):
        a = np.concatenate(acc) if acc else np.array([np.nan])
        out[f"tre_image_mm_median_{name}"] = r(np.median(a))
        out[f"tre_image_mm_p95_{name}"] = r(np.percentile(a, 95))
    return out


def _score_guidance(dataset: Path, results: Path, est: dict, truth: dict, lm: Landmarks, calib, ds) -> dict:
    """Overlay Dice (drawn vs drawn with the true transform) and the recommended paths vs true bone."""
    from lpguide.guidance import precompute_safe_regions, project_regions

    if "status" not in est or not lm.interspinous_targets:
        return {}
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    bone = MeshScene(trimesh.load(results / "mri_bone.stl", force="mesh"))
    skin = MeshScene(trimesh.load(results / "mri_skin.stl", force="mesh"))
    regions = precompute_safe_regions(bone, skin, lm.interspinous_targets)
    packed = est["drawn_mask"]  # unpacked one frame at a time: 8x smaller than the bool masks
    dice = []
    for j, i in enumerate(est["dynamic_rows"]):
        if est["status"][j] != "valid" or ds.occluded[i].any():
            continue
        wTi = world_T_image(ds.positions_mm[i], calib)
        masks, _ = project_regions(regions, invert(truth["world_T_mri"][i]) @ wTi, spacing, (h, w))
        true_mask = np.zeros((h, w), bool)
        for m in masks.values():
            true_mask |= m
        drawn = np.unpackbits(packed[j], axis=-1, count=w).astype(bool)
        total = drawn.sum() + true_mask.sum()
        dice.append(1.0 if total == 0 else 2.0 * np.logical_and(drawn, true_mask).sum() / total)
    # the recommended path of each level as the last frame that showed guidance placed it,
    # against the true anatomy: the path is shown relative to the probe, so it is carried into
    # the true mri frame through that frame's tracked and true poses (the frame's refinement
    # corrects its own tracking error; comparing in world would count that as an error)
    shown = [j for j in range(len(est["dynamic_rows"])) if est["status"][j] == "valid"
             and not ds.occluded[est["dynamic_rows"][j]].any()]
    errs, hits = [], 0
    if shown:
        j = shown[-1]
        i = est["dynamic_rows"][j]
        wTi = world_T_image(ds.positions_mm[i], calib)
        wTi_true = truth["world_T_probetip"][i] @ calib.probetip_T_image
        to_true = invert(truth["world_T_mri"][i]) @ wTi_true @ invert(wTi) @ est["world_T_mri_after"][j]
        true_bone = MeshScene(trimesh.load(dataset / "phantom" / "bone.stl", force="mesh"))
        for r in regions.values():
            if r.empty:
                continue
            entry, target = apply(to_true, r.recommended_entry), apply(to_true, r.target)
            errs.append(float(np.linalg.norm(target - r.target)))
            d = target - entry
            length = float(np.linalg.norm(d))
            t, _ = true_bone.first_hit(entry[None], (d / length)[None])
            hits += int(t[0] < length)
    return {
        "overlay_dice_mean": round(float(np.mean(dice)), 4) if dice else None,
        "needle_target_error_mm": round(float(np.median(errs)), 4) if errs else None,
        "needle_bone_hits": hits,
        "n_frames_withheld": int((est["status"] != "valid").sum()),
    }


def iou_per_frame(dataset: str | Path, results: str | Path,
                  bone: MeshScene | None = None) -> dict[str, np.ndarray]:
    """The thesis' IoU of every dynamic frame, before and after the local optimisation.

    The same masks as :func:`score` (whose ``iou_*_mean`` are the means of these arrays): the
    bone-and-shadow mask under the detected edges against the MRI slice's mask, with the global
    registration ("before") and with the carried estimate ("after"). Needs no truth; when the
    dataset has a truth sidecar the ``iou_truth_*`` arrays compare the MRI slice's mask with the
    true bone mask instead.

    Returns
    -------
    dict with ``dynamic_rows`` (n,) int and ``iou_before``, ``iou_after`` (n,) float (NaN for a
    frame with an occluded marker, which is not scored), plus ``iou_truth_before`` and
    ``iou_truth_after`` when the truth sidecar is present. ``bone``: the scene of
    ``results/mri_bone.stl`` when the caller has it already (loaded otherwise).
    """
    dataset, results = Path(dataset), Path(results)
    ds = open_dataset(dataset)
    reg = json.loads((results / "registration.json").read_text())
    with np.load(results / "estimates.npz") as z:
        est = {k: z[k] for k in ("dynamic_rows", "world_T_mri_after", "edge_rows")}
    try:
        truth, meta = _truth(dataset)
    except InputError:
        truth = meta = None
    calib = session_calibration(ds)
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    if bone is None:
        bone = MeshScene(trimesh.load(results / "mri_bone.stl", force="mesh"))
    T_reg = np.asarray(reg["world_T_mri"], float)
    dyn = est["dynamic_rows"]
    out = {k: np.full(len(dyn), np.nan) for k in ("iou_before", "iou_after")}
    if truth is not None:
        out |= {k: np.full(len(dyn), np.nan) for k in ("iou_truth_before", "iou_truth_after")}
    for j, i in enumerate(dyn):
        if ds.occluded[i].any():
            continue
        wTi = world_T_image(ds.positions_mm[i], calib)
        us_mask = shadow_mask_from_rows(est["edge_rows"][j], h)
        true_mask = None
        if truth is not None:
            true_rows = truth_rows_on_image_grid(truth["bone_surface_px"][i],
                                                 tuple(meta["bmode_pixel_spacing_mm"]), spacing, w)
            true_mask = shadow_mask_from_rows(true_rows, h)
        for stage, T in (("before", T_reg), ("after", est["world_T_mri_after"][j])):
            rows = virtual_probe_rows(bone, invert(T) @ wTi, spacing, (h, w))
            mri_mask = shadow_mask_from_rows(rows, h)
            out[f"iou_{stage}"][j] = mask_iou(us_mask, mri_mask)
            if true_mask is not None:
                out[f"iou_truth_{stage}"][j] = mask_iou(true_mask, mri_mask)
    return {"dynamic_rows": np.asarray(dyn, int), **out}
