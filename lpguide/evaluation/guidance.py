"""What the drawn guidance was worth against the truth: the overlay's Dice against the one drawn
with the true transform, and the recommended paths carried into the true anatomy."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lpguide.calibration import world_T_image
from lpguide.evaluation.safety import drawn_levels, drawn_spare
from lpguide.evaluation.truth import Truth
from lpguide.geometry.mesh_io import load_mesh
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import apply, invert

__all__ = ["regions_of_run", "score_guidance"]


def regions_of_run(results: Path, bone: MeshScene, targets: dict):
    """The safe regions the run drew from (``safe_regions.npz``), or computed again from its MRI
    surfaces for results written before that file existed."""
    from lpguide.guidance import load_regions, precompute_safe_regions

    if (results / "safe_regions.npz").is_file():
        return load_regions(results / "safe_regions.npz")
    skin = MeshScene(load_mesh(results / "mri_skin.stl"))
    return precompute_safe_regions(bone, skin, targets)


def score_guidance(ds, est: dict, truth: Truth, regions: dict, calib, true_bone: MeshScene | None = None) -> dict:
    """Overlay Dice (drawn vs drawn with the true transform) and the recommended paths vs true bone
    (``true_bone``: the true bone surface, loaded from the truth when not given)."""
    from lpguide.guidance import project_regions

    if "status" not in est or not regions:
        return {}
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    tf = truth.frames
    packed = est["drawn_mask"]  # unpacked one frame at a time: 8x smaller than the bool masks
    dice = []
    for j, i in enumerate(est["dynamic_rows"]):
        if est["status"][j] != "valid" or ds.occluded[i].any():
            continue
        wTi = world_T_image(ds.positions_mm[i], calib)
        drawn_here = drawn_levels(est, j, regions)  # the levels drawn, each eroded like the drawn one
        masks, _ = project_regions({k: regions[k] for k in drawn_here}, invert(tf["world_T_mri"][i]) @ wTi,
                                   spacing, (h, w), spare_mm={k: drawn_spare(est, j, k) for k in drawn_here})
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
        wTi_true = truth.world_T_image(i, calib.probetip_T_image)
        to_true = invert(tf["world_T_mri"][i]) @ wTi_true @ invert(wTi) @ est["world_T_mri_after"][j]
        if true_bone is None:
            true_bone = MeshScene.shared(load_mesh(truth.bone_mesh_path))
        true_t = truth.true_targets({k: r.target for k, r in regions.items()})
        for k, r in regions.items():
            if r.empty:
                continue
            entry, target = apply(to_true, r.recommended_entry), apply(to_true, r.target)
            errs.append(float(np.linalg.norm(target - true_t[k])))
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
