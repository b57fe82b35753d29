"""The metrics of one run (``metrics.json``), measured against the twin's truth sidecar.

The pipeline's outputs (``registration.json``, ``estimates.npz``, ``safe_regions.npz``) are
compared with the true ``world_T_mri(t)``, the true probe poses, the true bone surface per scan
line and the planning targets. Metric keys carry their units and keep their meaning (README).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from lpguide.calibration import world_T_image
from lpguide.config import GateThresholds
from lpguide.dataset import open_dataset
from lpguide.evaluation.guidance import regions_of_run, score_guidance
from lpguide.evaluation.iou import iou_arrays, registration_per_frame
from lpguide.evaluation.safety import score_safety
from lpguide.evaluation.truth import read_truth
from lpguide.geometry.mesh_io import load_mesh
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.surface_distance import surface_distances
from lpguide.geometry.transforms import apply, invert, transform_error
from lpguide.imaging.scoring import edge_scores
from lpguide.integrity.reference import probe_only
from lpguide.landmarks import Landmarks
from lpguide.session import session_calibration

__all__ = ["Scores", "score", "score_run"]


def score(dataset: str | Path, results: str | Path, mri_dir: str | Path) -> dict:
    """Metrics of one run (``results`` = the pipeline's output folder) against the truth."""
    return score_run(dataset, results, mri_dir).metrics


@dataclass
class Scores:
    """A run's scores: ``metrics`` (``metrics.json``) and ``per_frame`` arrays the report reuses
    (``dynamic_rows`` and the IoU arrays of :func:`lpguide.evaluation.iou.iou_arrays`)."""

    metrics: dict
    per_frame: dict = field(default_factory=dict)
    bone_mesh: trimesh.Trimesh | None = None  # the results' mri_bone.stl, read once (the report draws it too)


#: Points drawn on each surface for the MRI segmentation's surface distances.
SURFACE_SAMPLES = 100_000


def score_run(dataset: str | Path, results: str | Path, mri_dir: str | Path) -> Scores:
    """:func:`score`, with the per-frame arrays beside the metrics (each computed once)."""
    from lpguide.pipeline import planning_paths

    dataset, results = Path(dataset), Path(results)
    ds = probe_only(open_dataset(dataset))  # the cuff's markers, in world
    truth = read_truth(dataset)
    reg = json.loads((results / "registration.json").read_text())
    with np.load(results / "estimates.npz") as z:
        est = {k: z[k] for k in z.files}
    lm = Landmarks.load(planning_paths(mri_dir)[1])
    targets = lm.interspinous_targets
    calib = session_calibration(ds)
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    mri_bone = load_mesh(results / "mri_bone.stl")  # loaded once
    bone = MeshScene.shared(mri_bone)  # the pipeline's own, when it ran in this process

    T_reg = np.asarray(reg["world_T_mri"], float)
    # the registration in world: at the sweep's last frame (with a patient reference: its last
    # usable one, where the reference's pose took it into world)
    i_reg = int((reg.get("patient_reference") or {}).get("row", est["registration_rows"][-1]))
    T_regs = registration_per_frame(reg, est)
    T_true_reg = truth.frames["world_T_mri"][i_reg]
    rot_deg, trans_mm = transform_error(T_reg, T_true_reg)
    names = sorted(targets)
    P = np.array([targets[k] for k in names])
    true_targets = truth.true_targets(targets)  # differ from the MRI's after a posture change
    Pt = np.array([true_targets[k] for k in names])
    tre_reg = np.linalg.norm(apply(T_reg, P) - apply(T_true_reg, Pt), axis=1)
    # each target through its own level's transform, when the run registered per vertebra
    per_v = (reg.get("per_vertebra") or {}).get("world_T_target") or {}
    if reg.get("patient_reference") and per_v:  # found in the reference's frame: into world as T_reg
        W_reg = T_reg @ invert(np.asarray(reg["patient_reference"]["reference_T_mri"], float))
        per_v = {k: W_reg @ np.asarray(v, float) for k, v in per_v.items()}
    tre_pv = (np.array([np.linalg.norm(apply(np.asarray(per_v[k], float), P[j:j + 1])[0]
                                       - apply(T_true_reg, Pt[j:j + 1])[0]) for j, k in enumerate(names)])
              if per_v and all(k in per_v for k in names) else None)

    # what the guidance drew with: the run's own targets (the MRI's, or deformed per vertebra
    # when the run found the spine's shape changed), in the frame of its estimates
    regions = regions_of_run(results, bone, targets)
    Pd = np.array([regions[k].target if k in regions else targets[k] for k in names])
    dyn = est["dynamic_rows"]
    tre_dyn_before, tre_dyn_after = [], []
    tre_img_before, tre_img_after = [], []
    edge_est, edge_true = [], []
    for j, i in enumerate(dyn):
        Ttrue = truth.frames["world_T_mri"][i]
        # "before" = the global registration alone (the thesis' baseline); "after" = the carried
        # estimate once this frame's local optimisation has run
        stages = (("before", T_regs[j]), ("after", est["world_T_mri_after"][j]))
        # in world: the maintained estimate (6dof mode: without the frame's in-plane view)
        kept = est.get("world_T_mri_tracked", est["world_T_mri_after"])[j]
        for T, Q, acc in zip((T_regs[j], kept), (P, Pd), (tre_dyn_before, tre_dyn_after)):
            acc.append(np.linalg.norm(apply(T, Q) - apply(Ttrue, Pt), axis=1))
        # where the targets land in this frame's image (what the overlay shows): through the
        # tracked pose with the estimate, against the true pose with the true world_T_mri
        if not ds.occluded[i].any():
            wTi_est = world_T_image(ds.positions_mm[i], calib)
            p_true = apply(invert(truth.world_T_image(i, calib.probetip_T_image)) @ Ttrue, Pt)
            for (_, T), Q, acc in zip(stages, (P, Pd), (tre_img_before, tre_img_after)):
                acc.append(np.linalg.norm(apply(invert(wTi_est) @ T, Q) - p_true, axis=1))
        edge_est.append(est["edge_rows"][j])
        edge_true.append(truth.rows_on_image(i, spacing, w))
    ious = iou_arrays(ds, est, T_regs, bone, calib, truth)
    # the MRI segmentation the run planned on, against the bone as it was in the MRI
    seg = surface_distances(mri_bone, load_mesh(truth.mri_bone_mesh_path),
                            n_samples=SURFACE_SAMPLES)
    true_bone = MeshScene.shared(load_mesh(truth.bone_mesh_path))
    guidance = score_guidance(ds, est, truth, regions, calib, true_bone)
    gate = (reg.get("config") or {}).get("gate") or {}
    safety = score_safety(ds, est, truth, regions, calib, true_bone,
                          recover_frames=int(gate.get("recover_frames", GateThresholds().recover_frames)))
    es = edge_scores(np.stack(edge_est), np.stack(edge_true), spacing) if edge_est else {}
    after = np.concatenate(tre_dyn_after) if tre_dyn_after else np.array([np.nan])
    before = np.concatenate(tre_dyn_before) if tre_dyn_before else np.array([np.nan])
    ms = est["frame_ms"]

    def r(x, nd=4):
        return None if x is None or not np.isfinite(x) else round(float(x), nd)

    def mean_scored(a):  # over the frames scored (occluded ones are NaN)
        a = a[np.isfinite(a)]
        return r(np.mean(a)) if len(a) else None

    metrics = {
        "iou_before_mean": mean_scored(ious["iou_before"]),
        "iou_after_mean": mean_scored(ious["iou_after"]),
        "iou_truth_before_mean": mean_scored(ious["iou_truth_before"]),
        "iou_truth_after_mean": mean_scored(ious["iou_truth_after"]),
        "planning_target_error_mm": r(float(np.median(list(truth.planning_errors_mm(targets).values())))),
        "tre_mm_median": r(np.median(tre_reg)),
        "tre_mm_p95": r(np.percentile(tre_reg, 95)),
        "tre_mm_per_target": {k: r(v) for k, v in zip(names, tre_reg)},
        "tre_mm_median_per_vertebra": None if tre_pv is None else r(np.median(tre_pv)),
        "tre_mm_p95_per_vertebra": None if tre_pv is None else r(np.percentile(tre_pv, 95)),
        "tre_mm_per_target_per_vertebra": None if tre_pv is None else {k: r(v) for k, v in zip(names, tre_pv)},
        "tre_mm_median_dynamic_before_local": r(np.median(before)),
        "tre_mm_median_after_local": r(np.median(after)),
        "tre_mm_p95_after_local": r(np.percentile(after, 95)),
        **_image_tre(tre_img_before, tre_img_after, r),
        "mri_surface_assd_mm": r(seg["assd_mm"]),
        "mri_surface_p95_mm": r(seg["p95_mm"]),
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
        "register_s": r(reg.get("register_s"), 3),  # of it: the alignment and ICP alone
        **guidance,
        **safety.metrics,
        "n_frames_dynamic": int(len(dyn)),
        "n_frames_registration": int(len(est["registration_rows"])),
    }
    return Scores(metrics, {"dynamic_rows": np.asarray(dyn, int), **ious, **safety.per_frame()}, mri_bone)




def _image_tre(before: list, after: list, r) -> dict:
    """Target error in the image frame (mm), before and after the local optimisation."""
    out = {}
    for name, acc in (("before_local", before), ("after_local", after)):
        a = np.concatenate(acc) if acc else np.array([np.nan])
        out[f"tre_image_mm_median_{name}"] = r(np.median(a))
        out[f"tre_image_mm_p95_{name}"] = r(np.percentile(a, 95))
    return out


