"""The safety metric: was guidance shown while it was wrong? Measured from the truth sidecar only.

For every dynamic frame the pipeline either showed guidance (``status == "valid"``) or withheld
it. For a shown frame, what was drawn is carried into the true anatomy. The display places the
MRI's regions in the image through the frame's tracked pose and the frame's estimate
``world_T_mri_after``; the image truly lies at the true pose in the patient as he truly is
(true ``world_T_mri``). A point ``p`` of the MRI drawn in the image therefore truly sits at

    to_true @ p,   to_true = inv(world_T_mri_true) @ world_T_image_true
                             @ inv(world_T_image_tracked) @ world_T_mri_after

in the true ``mri`` frame (the identity when everything is right; the frame's own tracking error
is part of it, as the clinician's needle sees it). Per shown frame:

- **target error**: ``|to_true @ target - target|`` of each level's interspinous target as
  planned (the clinician's point on the MRI, carried with its vertebra after a posture change:
  the display is held to drawing the plan where it truly is; an error in the plan itself, a
  landmark marked a few mm off, is the plan's, reported apart as ``planning_target_error_mm``);
  the frame's figure is that of its *nearest* target (truly nearest the image's field of view:
  :func:`lpguide.guidance.nearest_target`), the one the clinician aims at in that image;
- **drawn targets**: a clinician may aim at any level the frame draws, not only the nearest
  (a sagittal image 53 mm long holds two interspinous gaps), so the target of every level drawn
  whose target shows in the view (drawn inside the image and within the overlay's slab,
  :data:`SLAB_MM`) is held to the margin too, and to that level's own bound
  (``level_bound_mm``, the one it was drawn and eroded with);
- **drawn paths through bone**: up to :data:`PATHS_PER_LEVEL` of the safe paths drawn in the frame
  (those the overlay fills: within the slab of the image plane), evenly spread across the drawn
  fan, and the drawn path itself (recommended or in-plane), each carried into the true anatomy and
  ray-cast against the true bone: a path through bone is one the display called safe.

A shown frame is **unsafe** when its target error, or that of any drawn target in its view,
exceeds ``margin_mm``, or any of its drawn paths crosses true bone. Metrics (``metrics.json``;
README):

- ``unsafe_frames_shown``: the count of unsafe shown frames (the number that must be 0);
- ``guidance_availability``: shown frames / dynamic frames after the gate's warm-up (the first
  ``recover_frames - 1`` frames, in which the gate cannot show guidance yet);
- ``drawn_bone_path_fraction``: sampled drawn paths crossing true bone / sampled drawn paths;
- ``shown_target_error_mm_p95`` (and ``_max``): the nearest-target error over shown frames, mm;
- ``recommended_paths_through_bone``: shown frames whose drawn path crosses true bone;
- ``predicted_error_calibration``: fraction of shown frames whose true nearest-target error lies
  within the pipeline's predicted 95 % bound (``None`` when the run predicts no bound);
- ``drawn_target_error_mm_max``: the largest error of a drawn target in the view over the shown
  frames, mm;
- ``predicted_error_calibration_levels``: fraction of the drawn targets in view (frame and level)
  whose error lies within their level's own predicted bound (``None`` without per-level bounds);
- ``predicted_error_calibration_all_frames``: the same over every dynamic frame with a pose and a
  bound, shown or withheld (the bound's honesty, not only where the gate let it through);
- ``predicted_error_z_rms_x`` / ``_y`` / ``_z``: per image axis (x along the array, y down the
  beam, z out of the plane), the rms over those frames of the nearest target's error (drawn minus
  true, in the tracked image's frame) over the pipeline's predicted standard deviation on that
  axis (``check_predicted_sigma_*_mm``; the target the pipeline found nearest, whose bound the
  frame was gated on): 1 when that axis's model is honest, below 1 conservative, above 1
  over-confident (``None`` when the run predicts no sigmas).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lpguide.calibration import world_T_image
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import apply, invert
from lpguide.guidance.projection import SLAB_MM  # the overlay's slab half-thickness, mm

__all__ = ["PATHS_PER_LEVEL", "SAFETY_MARGIN_MM", "SafetyScores", "drawn_bound", "drawn_levels", "drawn_spare",
           "score_safety", "to_true_anatomy"]

#: A shown target more than this from its true position makes the frame unsafe, mm.
SAFETY_MARGIN_MM = 2.0
#: Drawn safe paths sampled per level and frame.
PATHS_PER_LEVEL = 50


def to_true_anatomy(world_T_mri_drawn: np.ndarray, world_T_image_tracked: np.ndarray,
                    world_T_image_true: np.ndarray, world_T_mri_true: np.ndarray) -> np.ndarray:
    """(4, 4) moving an MRI point from where the display drew it to where it truly is (``mri``)."""
    return invert(world_T_mri_true) @ world_T_image_true @ invert(world_T_image_tracked) @ world_T_mri_drawn


@dataclass
class SafetyScores:
    """Per dynamic frame (index = position in ``dynamic_rows``) and the run's safety metrics."""

    shown: np.ndarray  # (n,) bool
    target_error_mm: np.ndarray  # (n,) nearest-target error of shown frames (NaN otherwise), mm
    bone_paths: np.ndarray  # (n,) sampled drawn paths through true bone (0 when not shown)
    drawn_paths: np.ndarray  # (n,) sampled drawn paths
    path_hits_bone: np.ndarray  # (n,) bool: the frame's drawn (recommended / in-plane) path crosses bone
    unsafe: np.ndarray  # (n,) bool
    within_bound: np.ndarray  # (n,) float: 1 / 0 where a bound was predicted for a shown frame, NaN else
    metrics: dict
    predicted_error_mm: np.ndarray | None = None  # (n,) the pipeline's 95 % bound, mm (None: none)
    bound_z: np.ndarray | None = None  # (n, 3) nearest-target error / predicted sigma per image axis

    def per_frame(self) -> dict[str, np.ndarray]:
        """The arrays, prefixed for :attr:`lpguide.evaluation.Scores.per_frame`."""
        out = {"safety_shown": self.shown, "safety_target_error_mm": self.target_error_mm,
               "safety_bone_paths": self.bone_paths, "safety_unsafe": self.unsafe}
        if self.predicted_error_mm is not None:
            out["predicted_error_mm"] = self.predicted_error_mm
        if self.bound_z is not None:
            out["predicted_error_z"] = self.bound_z
        return out


def _crosses(bone: MeshScene, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M,) bool: the segments a -> b (M, 3) meet the bone."""
    d = b - a
    length = np.linalg.norm(d, axis=1)
    ok = length > 1e-9
    hit = np.zeros(len(a), bool)
    if ok.any():
        t, _ = bone.first_hit(a[ok], d[ok] / length[ok, None])
        hit[ok] = t < length[ok]
    return hit


def _drawn_paths(region, image_T_mri: np.ndarray, extent_mm: np.ndarray,
                 per_level: int, spare_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The (target, end) ``mri`` points of up to ``per_level`` drawn safe paths, evenly spread:
    safe, within the slab of the image plane, and crossing the image (``extent_mm`` = its width
    and height); the others are not on the screen."""
    R, t = image_T_mri[:3, :3], image_T_mri[:3, 3]
    none = np.zeros((0, 3)), np.zeros((0, 3))
    safe = region.safe_with(spare_mm)
    if not safe.any() or abs(R[2] @ region.target + t[2]) > SLAB_MM:
        return none
    band = np.flatnonzero(safe & (np.abs(region.ends @ R[2] + t[2]) <= SLAB_MM))
    if len(band):
        s = np.linspace(0.0, 1.0, 9)[:, None, None]  # points along each path, image mm
        tgt, ends = R[:2] @ region.target + t[:2], region.ends[band] @ R[:2].T + t[:2]
        pts = tgt + s * (ends - tgt)
        band = band[((pts >= 0) & (pts <= extent_mm)).all(axis=2).any(axis=0)]
    if len(band) == 0:
        return none
    if len(band) > per_level:
        band = band[np.unique(np.round(np.linspace(0, len(band) - 1, per_level)).astype(int))]
    ends = region.ends[band]
    return np.broadcast_to(region.target, ends.shape).copy(), ends


def drawn_bound(est: dict) -> np.ndarray | None:
    """(n,) the predicted 95 % bound each dynamic frame was drawn with, mm (None: the run has none)."""
    for key in ("predicted_error_mm", "check_predicted_error_mm"):  # a given bound, else the run's
        if key in est:
            return np.asarray(est[key], float)
    return None


def drawn_spare(est: dict, j: int, level: str | None = None) -> float:
    """The extra clearance frame ``j``'s region (of ``level``: its own bound, when the run kept
    one per level) was eroded by, mm: the bound when the run eroded, else 0."""
    b = drawn_bound(est)
    erode = bool(est["eroded"]) if "eroded" in est else b is not None
    lb = None if level is None else _level_bound(est, j, level)
    if lb is not None:
        return lb if erode and np.isfinite(lb) else 0.0
    return float(b[j]) if erode and b is not None and np.isfinite(b[j]) else 0.0


def _level_bound(est: dict, j: int, level: str) -> float | None:
    """The predicted bound frame ``j`` kept for ``level`` (``level_bound_mm``; NaN: none, the level
    out of reach), mm; None when the run kept no per-level bounds or none for that level."""
    if "level_bound_mm" not in est or "levels" not in est:
        return None
    names = [str(x) for x in est["levels"]]
    return float(est["level_bound_mm"][j, names.index(level)]) if level in names else None


def drawn_levels(est: dict, j: int, levels) -> list[str]:
    """The levels whose region frame ``j`` drew: those with ``level_drawn`` set (a level whose own
    bound exceeded the margin is not drawn), or every level for a run that kept none."""
    if "level_drawn" in est and "levels" in est:
        names = [str(x) for x in est["levels"]]
        return [k for k in levels if k in names and bool(est["level_drawn"][j, names.index(k)])]
    return list(levels)


def score_safety(ds, est: dict, truth, regions: dict, calib, bone_true: MeshScene, *,
                 recover_frames: int, margin_mm: float = SAFETY_MARGIN_MM,
                 paths_per_level: int = PATHS_PER_LEVEL) -> SafetyScores:
    """The safety metrics of a run (module docstring).

    Parameters
    ----------
    ds : the dataset (:func:`lpguide.dataset.open_dataset`): the tracked poses the pipeline used.
    est : ``estimates.npz`` as a dict (``status``, ``dynamic_rows``, ``world_T_mri_after``, and
        ``predicted_error_mm`` (n,) when the run predicts a bound).
    truth : :class:`lpguide.evaluation.Truth`.
    regions : the run's safe regions by level (``safe_regions.npz``).
    calib : the session's calibration.
    bone_true : the true bone surface (``truth.bone_mesh_path``) as a :class:`MeshScene`.
    recover_frames : the gate's ``recover_frames`` (the warm-up is one fewer frames).
    """
    from lpguide.guidance import nearest_target, project_region
    from lpguide.guidance.projection import distance_to_view

    dyn = np.asarray(est["dynamic_rows"], int)
    n = len(dyn)
    status = np.asarray(est["status"]) if "status" in est else np.full(n, "withheld")
    shown = status == "valid"
    err = np.full(n, np.nan)
    drawn_err = np.full(n, np.nan)  # the largest error of a drawn target in the view
    level_within: list[float] = []  # per drawn target in view with its level's bound: within it
    bone_paths, drawn_paths = np.zeros(n, int), np.zeros(n, int)
    path_hit = np.zeros(n, bool)
    within = np.full(n, np.nan)
    predicted = drawn_bound(est)
    levels = sorted(regions)
    P = np.array([regions[k].target for k in levels]) if levels else np.zeros((0, 3))
    # the planned targets where the true anatomy carries them: the display's own error, not the
    # planning's (the MRI's, unless the spine flexed)
    true_t = truth.true_targets({k: regions[k].target for k in levels}, planned=True)
    Pt = np.array([true_t[k] for k in levels]) if levels else np.zeros((0, 3))
    spacing = np.asarray(calib.pixel_spacing_mm, float)
    w, h = calib.image_size_px
    extent = np.array([w, h]) * spacing  # the image, mm
    for j in np.flatnonzero(shown):
        i = dyn[j]
        wTi = world_T_image(ds.positions_mm[i], calib, allow_nan=True)  # no pose: NaN, caught below
        wTi_true = truth.world_T_image(i, calib.probetip_T_image)
        T_true = truth.frames["world_T_mri"][i]
        T_drawn = est["world_T_mri_after"][j]
        if not (np.all(np.isfinite(wTi)) and np.all(np.isfinite(T_drawn))):
            err[j] = drawn_err[j] = np.inf  # shown without a pose or an estimate: wrong by definition
            continue
        to_true = to_true_anatomy(T_drawn, wTi, wTi_true, T_true)
        if len(P):
            e = np.linalg.norm(apply(to_true, P) - Pt, axis=1)
            err[j] = e[nearest_target(apply(invert(wTi_true) @ T_true, Pt), extent)]
            if predicted is not None and np.isfinite(predicted[j]):
                within[j] = float(err[j] <= predicted[j])
        mri_T_image = invert(T_drawn) @ wTi  # the drawn image plane in the MRI
        image_T_mri = invert(mri_T_image)
        mri_T_image_true = invert(T_true) @ wTi_true
        a_all, b_all = [], []
        drawn_here = drawn_levels(est, j, levels)
        if drawn_here:  # the drawn targets the clinician can see in this view
            idx = [levels.index(k) for k in drawn_here]
            in_view = distance_to_view(apply(image_T_mri, P[idx]), extent) <= SLAB_MM
            idx = [i_k for i_k, v in zip(idx, in_view) if v]
            if idx:
                e_drawn = np.linalg.norm(apply(to_true, P[idx]) - Pt[idx], axis=1)
                drawn_err[j] = float(e_drawn.max())
                for i_k, e_k in zip(idx, e_drawn):
                    b_k = _level_bound(est, j, levels[i_k])
                    if b_k is not None and np.isfinite(b_k):
                        level_within.append(float(e_k <= b_k))
        for k in drawn_here:
            spare = drawn_spare(est, j, k)
            a, b = _drawn_paths(regions[k], image_T_mri, extent, paths_per_level, spare)
            a_all.append(a)
            b_all.append(b)
            p = project_region(regions[k], mri_T_image, tuple(spacing), (h, w), SLAB_MM, spare_mm=spare).path
            if p is not None:  # the drawn line, as drawn: in the image plane
                ends = np.array([[*(p.entry_uv * spacing), 0.0], [*(p.target_uv * spacing), 0.0]])
                ends = apply(mri_T_image_true, ends)
                path_hit[j] |= bool(_crosses(bone_true, ends[1:], ends[:1])[0])
        if a_all:
            a, b = np.vstack(a_all), np.vstack(b_all)
            if len(a):
                hits = _crosses(bone_true, apply(to_true, a), apply(to_true, b))
                bone_paths[j], drawn_paths[j] = int(hits.sum()), len(a)
    unsafe = shown & ((np.nan_to_num(err, nan=0.0) > margin_mm) | (np.nan_to_num(drawn_err, nan=0.0) > margin_mm)
                      | (bone_paths > 0) | path_hit)
    z, within_all = _bound_z_scores(ds, est, truth, calib, P, Pt, extent, predicted)
    metrics = _metrics(shown, err, bone_paths, drawn_paths, path_hit, unsafe, within,
                       recover_frames, margin_mm)
    d = drawn_err[shown & ~np.isnan(drawn_err)]  # (inf: shown without a pose, as above: None)
    metrics["drawn_target_error_mm_max"] = (round(float(d.max()), 4) if len(d) and np.isfinite(d.max())
                                            else None)
    metrics["predicted_error_calibration_levels"] = (round(float(np.mean(level_within)), 4)
                                                     if level_within else None)
    metrics.update(_z_metrics(z, within_all))
    return SafetyScores(shown, err, bone_paths, drawn_paths, path_hit, unsafe, within, metrics,
                        None if predicted is None else np.asarray(predicted, float), z)


def _bound_z_scores(ds, est: dict, truth, calib, P: np.ndarray, Pt: np.ndarray, extent: np.ndarray,
                    predicted: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per dynamic frame, the nearest target's error over the predicted sigma on each image axis
    ((n, 3), NaN where the frame has no pose, estimate or sigmas) and whether its error lies within
    the bound ((n,) 1 / 0, NaN likewise); ``(None, None)`` when the run predicts no sigmas.

    Every frame with a pose counts, shown or withheld. The target is the one the pipeline found
    nearest from its own drawing (:func:`lpguide.guidance.nearest_target` of the drawn positions),
    since the sigmas and the bound are that target's."""
    from lpguide.guidance import nearest_target

    keys = [f"check_predicted_sigma_{a}_mm" for a in "xyz"]
    if predicted is None or not len(P) or not all(k in est for k in keys):
        return None, None
    dyn = np.asarray(est["dynamic_rows"], int)
    sig = np.stack([np.asarray(est[k], float) for k in keys], axis=1)
    z = np.full((len(dyn), 3), np.nan)
    within = np.full(len(dyn), np.nan)
    for j, i in enumerate(dyn):
        if not (np.all(np.isfinite(sig[j])) and np.all(sig[j] > 0) and np.isfinite(predicted[j])):
            continue
        wTi = world_T_image(ds.positions_mm[i], calib, allow_nan=True)
        T_drawn = est["world_T_mri_after"][j]
        if not (np.all(np.isfinite(wTi)) and np.all(np.isfinite(T_drawn))):
            continue
        drawn = apply(invert(wTi) @ T_drawn, P)
        true = apply(invert(truth.world_T_image(i, calib.probetip_T_image)) @ truth.frames["world_T_mri"][i], Pt)
        k = nearest_target(drawn, extent)
        e = drawn[k] - true[k]
        z[j] = e / sig[j]
        within[j] = float(np.linalg.norm(e) <= predicted[j])
    return z, within


def _z_metrics(z: np.ndarray | None, within: np.ndarray | None) -> dict:
    ok = None if z is None else np.all(np.isfinite(z), axis=1)
    if ok is None or not ok.any():
        return {"predicted_error_calibration_all_frames": None,
                **{f"predicted_error_z_rms_{a}": None for a in "xyz"}}
    rms = np.sqrt(np.mean(z[ok] ** 2, axis=0))
    return {"predicted_error_calibration_all_frames": round(float(np.mean(within[ok])), 4),
            **{f"predicted_error_z_rms_{a}": round(float(v), 3) for a, v in zip("xyz", rms)}}


def _metrics(shown, err, bone_paths, drawn_paths, path_hit, unsafe, within, recover_frames,
             margin_mm) -> dict:
    def r(x, nd=4):
        return None if x is None or not np.isfinite(x) else round(float(x), nd)

    n = len(shown)
    warm_up = max(0, int(recover_frames) - 1)
    e = err[shown & np.isfinite(err)]
    w = within[np.isfinite(within)]
    return {
        "unsafe_frames_shown": int(unsafe.sum()),
        "n_frames_shown": int(shown.sum()),
        "guidance_availability": r(shown.sum() / (n - warm_up)) if n > warm_up else None,
        "guidance_warm_up_frames": warm_up,
        "shown_target_error_mm_p95": r(np.percentile(e, 95)) if len(e) else None,
        "shown_target_error_mm_max": r(np.max(err[shown])) if shown.any() else None,
        "drawn_bone_path_fraction": r(bone_paths.sum() / drawn_paths.sum(), 5) if drawn_paths.sum() else None,
        "recommended_paths_through_bone": int(path_hit.sum()),
        "predicted_error_calibration": r(w.mean()) if len(w) else None,
        "safety_margin_mm": margin_mm,
    }
