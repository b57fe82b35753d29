"""The guidance pipeline on a recorded dataset (rig, replay or twin alike).

Stages, each from its own module:

0. Checks, before any work: the settings, the output folder (:mod:`lpguide.io_utils`),
   ``session.json`` (:mod:`lpguide.session`) and every frame's tracked pose
   (:mod:`lpguide.integrity.tracking`); a frame whose pose fails is used nowhere and its
   guidance is withheld with the reason.
1. MRI: bone surface segmented from the DICOM series (:mod:`lpguide.mri.segment`) and the
   landmarks marked on it (``landmarks.json`` beside the series, mri frame).
2. Registration sweep: bone edges in every registration frame (:mod:`lpguide.imaging`), placed in
   ``world`` through the calibration chain (:mod:`lpguide.pointcloud`); the landmark captures give
   one point per level (the centroid of that frame's bone points); :func:`lpguide.registration.register`
   turns cloud + landmarks into ``world_T_mri``.
3. Dynamic frames (:class:`DynamicGuidance`, one call per frame): each frame's edges refine
   ``world_T_mri`` (:mod:`lpguide.registration.in_plane`, :mod:`lpguide.registration.tracker6dof`). ``in-plane`` is the thesis' Algorithm 1
   (in the image plane, carried from frame to frame); ``6dof`` (default) keeps the estimate with
   a filter over a window of frames in all six degrees of freedom (following patient motion)
   and refines each frame's view of it in its image plane without carrying that on.
4. Guidance (the thesis' Algorithm 2, :mod:`lpguide.guidance`): the safe insertion regions,
   computed once from the MRI's bone and skin, are cut by each frame's image plane and drawn over
   it, only while the trust gate says the registration holds; otherwise the frame is marked
   plainly as not registered.

Outputs in ``out``: ``us_cloud.pcd``, ``mri_bone.stl``, ``mri_skin.stl``, ``registration.json``,
``safe_regions.json`` (summary) with ``safe_regions.npz`` (every path, exactly), ``overlay/NNNNNN.png`` and ``estimates.npz`` (per dynamic frame:
``world_T_mri_before`` / ``_tracked`` / ``_after`` = the maintained estimate as the frame
arrived / after it / what the frame's guidance used, detected edge rows, gate status and reason,
the drawn region mask, milliseconds in all and per stage). Overlays and masks are written to
disk as each frame is made, so memory does not grow with the session. The folder appears
complete or not at all. Nothing here reads the twin's truth; :mod:`lpguide.evaluation` scores
the outputs against it.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from lpguide.anatomy import skin_contact_points
from lpguide.calibration import world_T_image
from lpguide.config import ErrorModel, PipelineConfig
from lpguide.dataset import open_dataset
from lpguide.errors import InputError
from lpguide.geometry.mesh_io import write_stl
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import apply, invert, rotation_error_deg
from lpguide.guidance import (
    GuidanceGate,
    distance_to_view,
    draw_overlay,
    nearest_target,
    project_regions,
    safe_regions_cached,
    save_regions,
)
from lpguide.guidance.projection import SLAB_MM
from lpguide.imaging.edges import detect_edges
from lpguide.integrity.anatomy import (
    FramePlausibility,
    check_registration,
    face_image_mm,
    targets_moved_mm,
)
from lpguide.integrity.bound import (
    pooled_stretch,
    predicted_covariances,
    quantile_norms,
    reference_covariance,
)
from lpguide.integrity.consistency import edge_consistency
from lpguide.integrity.reference import REFERENCE, ReferenceGuard, patient_reference, reference_step
from lpguide.integrity.surface import surface_offset_mm
from lpguide.integrity.tracking import (
    TrackingGuard,
    check_dataset_tracking,
    reason_group,
)
from lpguide.io_utils import atomic_output_dir, check_output_dir, dumps_json
from lpguide.landmarks import Landmarks, level_sort_key
from lpguide.pointcloud import accumulate, frame_edges, save_pcd
from lpguide.progress import progress
from lpguide.registration import Local6DofTracker, local_update, posterior_visible_cloud, register
from lpguide.registration.alternatives import registration_alternatives
from lpguide.registration.icp import fit_quality, icp
from lpguide.registration.in_plane import depth_stretch, refine_in_plane, virtual_probe_rows
from lpguide.registration.per_vertebra import register_per_vertebra
from lpguide.registration.register import landmark_residuals_mm
from lpguide.registration.repeatability import SplitSweep, split_sweep
from lpguide.registration.result import RegistrationResult
from lpguide.session import (
    Protocol,
    bmode_image,
    session_calibration,
    session_layout,
    session_protocol,
)


def planning_paths(mri_dir: str | Path) -> tuple[Path, Path]:
    """The DICOM series folder and ``landmarks.json`` of the planning data in ``mri_dir``.

    ``mri_dir`` holds ``mri/`` (DICOM) and ``landmarks.json``, or is the DICOM folder itself with
    ``landmarks.json`` in its parent.

    Raises
    ------
    InputError
        ``mri_dir`` is missing or not a folder, or there is no ``landmarks.json``.
    """
    mri_dir = Path(mri_dir)
    if not mri_dir.exists():
        raise InputError(mri_dir, "no such MRI folder (expected a folder with mri/ and landmarks.json)")
    if not mri_dir.is_dir():
        raise InputError(mri_dir, "not a folder (expected a folder with mri/ and landmarks.json)")
    series = mri_dir / "mri" if (mri_dir / "mri").is_dir() else mri_dir
    lm_path = next((p for p in (mri_dir / "landmarks.json", series.parent / "landmarks.json")
                    if p.is_file()), None)
    if lm_path is None:
        raise InputError(mri_dir, "no landmarks.json beside the MRI series (the planning landmarks are needed)")
    return series, lm_path


def _without_landmarks(mri_dir: str | Path) -> bool:
    """Planning data without the project's ``landmarks.json``: any planning source of
    :func:`lpguide.planning.read_planning_source` (a file: a NIfTI or NRRD volume or label map, a
    Slicer segmentation, a mesh; a folder: a DICOM series or meshes) with no ``landmarks.json``
    beside it. A missing path is not (it is reported as missing, as before)."""
    d = Path(mri_dir)
    if d.is_file():
        return True
    if not d.is_dir():
        return False
    series = d / "mri" if (d / "mri").is_dir() else d
    return not (d / "landmarks.json").is_file() and not (series.parent / "landmarks.json").is_file()


def load_mri(mri_dir: str | Path, contrast: str = "auto") -> tuple[trimesh.Trimesh, trimesh.Trimesh, Landmarks, dict]:
    """Bone and skin surfaces and landmarks from a folder with ``mri/`` (DICOM) + ``landmarks.json``
    (see :func:`planning_paths`), or from a plan folder (``lpguide plan``,
    :func:`lpguide.planning.load_plan`); ``contrast``: where the bone surface is
    (:func:`lpguide.mri.segment.bone_surface_mesh`, ``pipeline.mri_contrast``; a plan's is already made).
    Planning data without ``landmarks.json`` (a DICOM series, or any source ``lpguide plan`` reads)
    is planned here (:mod:`lpguide.planning`, the bone's contrast measured), and refused when the
    plan has a warning (it needs a clinician's review) or no skin."""
    from lpguide.mri.segment import segment_series
    from lpguide.planning import is_plan, load_plan

    t0 = time.perf_counter()
    if is_plan(mri_dir):  # ``lpguide plan``'s folder: its surfaces and landmarks, nothing segmented again
        mesh, skin, landmarks, doc = load_plan(mri_dir)
        return mesh, skin, landmarks, {"plan": str(mri_dir), "plan_source": doc.get("source"),
                                       "plan_warnings": list(doc.get("warnings") or []),
                                       "segment_s": round(time.perf_counter() - t0, 2), "faces": len(mesh.faces)}
    if _without_landmarks(mri_dir):  # a patient's planning data alone: planned here, as lpguide plan would
        from lpguide.planning import make_plan, read_planning_source

        plan = make_plan(read_planning_source(mri_dir))
        if plan.warnings:
            raise InputError(mri_dir, f"the automatic plan needs a review ({plan.warnings[0]}): run lpguide plan, "
                                      "review it in 3D Slicer and give the plan folder")
        if plan.source.skin is None:
            raise InputError(mri_dir, "has no skin surface (a label map or meshes alone): give the image, or plan it "
                                      "with lpguide plan IMAGE --labels-map LABELS")
        mesh = trimesh.util.concatenate(list(plan.source.bones.values()))
        return mesh, plan.source.skin, plan.landmarks, {
            "plan": "made from the MRI (no landmarks.json)", "plan_source": str(mri_dir), "plan_warnings": [],
            "segment_s": round(time.perf_counter() - t0, 2), "faces": len(mesh.faces)}
    series, lm_path = planning_paths(mri_dir)
    landmarks = Landmarks.load(lm_path)
    mesh, skin, thr, stats = segment_series(series, contrast)
    info = {"threshold": thr, "contrast": stats["contrast"],
            "contrast_source": "measured" if contrast == "auto" else "setting",
            "contrast_measure": stats.get("contrast_measure"),
            "segment_s": round(time.perf_counter() - t0, 2), "faces": len(mesh.faces)}
    return mesh, skin, landmarks, info


#: The per-frame integrity measures (:meth:`DynamicGuidance.frame_checks`), saved in
#: ``estimates.npz`` as ``check_<name>``.
FRAME_CHECKS = ("probe_tilt_deg", "skin_gap_mm", "drift_mm", "drift_deg", "explained_edges",
                "explained_bone", "predicted_error_mm", "predicted_sigma_x_mm", "predicted_sigma_y_mm",
                "predicted_sigma_z_mm", "depth_stretch", "depth_stretch_sigma", "depth_stretch_pooled",
                "depth_stretch_pooled_sigma")


@dataclass
class FrameGuidance:
    """What :meth:`DynamicGuidance.frame` made of one dynamic frame."""

    edge_rows: np.ndarray  # (W,) detected bone row per column, NaN where none
    world_T_mri_before: np.ndarray  # the maintained estimate as the frame arrived
    world_T_mri_tracked: np.ndarray  # the maintained estimate after the frame
    world_T_mri_frame: np.ndarray  # what this frame's guidance used
    updated: bool  # the local optimisation changed the estimate
    status: str  # "valid" or "withheld"
    reason: str  # why withheld (or verifying), "" when valid
    masks: dict  # level -> (H, W) bool safe region drawn in the image
    paths: dict  # level -> recommended path in the image
    overlay: np.ndarray  # (H, W, 3) BGR picture shown to the user
    ms: float  # wall time of the frame's work (Algorithm 2), ms
    stage_ms: dict  # edges, local, guidance: ms each
    checks: dict | None = None  # the integrity measures of the frame (FRAME_CHECKS), NaN: not made
    level_bounds: np.ndarray | None = None  # (K,) each level's predicted 95 % bound (DynamicGuidance.levels), mm
    drawn_levels: np.ndarray | None = None  # (K,) bool: the level's region was drawn
    # the patient reference's pose in world (None: no reference, the estimates are in world;
    # else every transform above is in the reference's frame)
    world_T_reference: np.ndarray | None = None


class DynamicGuidance:
    """Per-frame work of the dynamic phase (the thesis' Algorithms 1 and 2), one frame at a time.

    Built once after the registration; :meth:`frame_markers` takes a B-mode image with its tracked
    markers and times, checks the tracking (:class:`~lpguide.integrity.TrackingGuard`) and
    returns the edges, the refined ``world_T_mri``, the trust decision and the overlay.
    :func:`process` runs it over a dataset; a live loop or a benchmark calls it on frames as
    they come. :meth:`frame` is the same step for a pose already checked.

    Parameters
    ----------
    world_T_mri, fitness, rmse_mm : the registration and its quality.
    bone, skin : the MRI bone and skin surfaces (mri frame).
    targets : level -> interspinous target (mri mm).
    calib : the probe calibration (markers -> probetip -> image).
    config : the pipeline settings (edge method, local optimisation mode).
    registration_frames : frames in the registration sweep (sets the 6-DoF filter's prior).
    tracking : the tracking check with its limits (e.g. from the registration sweep's data,
        :func:`~lpguide.integrity.check_dataset_tracking`); default: the calibration's cuff with
        a 1 mm tolerance and a 100 Hz tracker.
    registration_problem : why the registration must not be trusted at all (the integrity
        checks of :func:`verify_registration`); non-empty: every frame is withheld with it.
    sweep_split : the sweep's halves registered on their own
        (:func:`~lpguide.registration.repeatability.split_sweep`): their difference is added to
        the registration's prior covariance, and over their time apart sets the least motion
        rate of the filter's model.
    target_sigma_mm : level -> an error of that target the models above do not know (mm, one
        standard deviation per axis): e.g. how far the per-vertebra deformation moved it.
    reference : the patient reference's check (:class:`~lpguide.integrity.reference.ReferenceGuard`),
        when the session has one: the probe is then tracked relative to it, ``world_T_mri`` is
        ``reference_T_mri`` and every frame needs the reference's markers
        (:meth:`frame_markers`). ``reference_pose``: its ``world_T_reference`` when the
        registration was made (the first frame's move is checked against it; None: not checked).

    Every frame with a pose is checked against evidence the registration's fit does not give
    (:meth:`frame_checks`): the probe over the back and on the MRI skin under the frame's
    estimate, the estimate's drift from the registration, and how much of the frame's detected
    bone edges and of the MRI's bone in its plane explain each other.
    """

    def __init__(self, world_T_mri: np.ndarray, fitness: float, rmse_mm: float,
                 bone: trimesh.Trimesh, skin: trimesh.Trimesh, targets: dict, calib,
                 config: PipelineConfig, *, registration_frames: int | None = None,
                 tracking: TrackingGuard | None = None, registration_problem: str = "",
                 t_registration_s: float | None = None, marker_sigma_mm: float | None = None,
                 sweep_split: SplitSweep | None = None, target_sigma_mm: dict | None = None,
                 reference: ReferenceGuard | None = None, reference_pose: np.ndarray | None = None):
        self.config, self.calib = config, calib
        self.reference = reference
        self._reference_mm: np.ndarray | None = None  # this frame's reference markers, world
        self._reference_last = reference_pose  # the last frame's world_T_reference
        self.registration_problem = registration_problem
        # the predicted error: the registration's covariance, the clock of the motion model, the
        # tracker's noise (the setting, else as measured from the data, else 0.2 mm)
        self.t_registration = t_registration_s
        self.P_registration = Local6DofTracker.prior_covariance(config.tracker, registration_frames)
        # what the sweep's halves registered on their own disagree by: the registration's error
        # scale, and (over the time between them) the least rate the patient may be moving at
        prior_extra = process_rate = None
        if sweep_split is not None:
            prior_extra = sweep_split.covariance
            process_rate = sweep_split.delta**2 / max(sweep_split.seconds_apart, 1.0)
            self.P_registration = self.P_registration + prior_extra
        self.process_rate = process_rate
        self.marker_sigma_mm = float(config.error_model.marker_sigma_mm or marker_sigma_mm or 0.2)
        self.face = face_image_mm(calib)
        # the image's field of view in the plane, mm
        self.extent_mm = np.asarray(calib.image_size_px, float) * np.asarray(calib.pixel_spacing_mm, float)
        self.T_registration = np.asarray(world_T_mri, float).copy()
        self.levels = list(targets) if targets else []
        self.targets = np.array(list(targets.values())) if targets else np.zeros((0, 3))
        self.target_var = np.array([float((target_sigma_mm or {}).get(lv, 0.0)) ** 2 for lv in self.levels])
        self.plausibility = FramePlausibility(skin, self.face, config.integrity)
        self.tracking = tracking  # None: a default guard for the calibration, made when first needed
        self.fitness, self.rmse_mm = float(fitness), float(rmse_mm)
        # built now, not at the first frame's ray cast (which the safe regions made here when they
        # were not yet cached)
        self.bone = MeshScene.shared(bone)
        self.regions = safe_regions_cached(bone, skin, targets, self.bone) if targets else {}
        # how far from the image plane a level's target may be for its region to show in it
        self._reach_mm = np.array([self.regions[lv].reach_mm + SLAB_MM if lv in self.regions else 0.0
                                   for lv in self.levels])
        self.gate = GuidanceGate(config.gate, ref_points_mri=self.targets if len(self.targets) else None)
        self._T = np.asarray(world_T_mri, float).copy()  # the estimate when no tracker keeps it
        # load the compiled kernels now, so that the first live frame is not the slow one
        detect_edges(np.zeros((96, 48), np.uint8), calib.pixel_spacing_mm, method=config.edge_method)
        line = np.stack([np.arange(12.0), np.zeros(12)], 1)
        depth_stretch(line, line, refine_in_plane(line, line)[0])
        # the point the estimate turns about: the targets' centre
        self.pivot_mri = self.targets.mean(0) if len(self.targets) else np.asarray(bone.centroid, float)
        self.pivot_world = self._T[:3, :3] @ self.pivot_mri + self._T[:3, 3]
        self.tracker = None
        if config.local_optimisation == "6dof":
            # the surface the probe on the back can see (rocked by up to 25 deg), 0.5 mm apart
            tc = config.tracker
            pts, nrm = posterior_visible_cloud(bone, spacing_mm=tc.surface_spacing_mm,
                                               tilts_deg=(-tc.surface_tilt_deg, tc.surface_tilt_deg))
            self.tracker = Local6DofTracker(self._T, pts, nrm, self.pivot_mri, config=tc,
                                            registration_frames=registration_frames,
                                            t_registration_s=t_registration_s,
                                            prior_extra=prior_extra, process_rate=process_rate)
        self._drawn_pivots: list[np.ndarray] = []  # where the last frames drew the pivot, world
        # (time, image-plane normal, maintained world_T_mri) of the frames seen
        self._normals: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._drift_anchor: tuple[float, np.ndarray] | None = None  # (time, kept pivot) once settled
        self._t_first_frame: float | None = None  # the first dynamic frame's time
        # the recent frames' measured depth stretch, (s, sigma_s) (:func:`pooled_stretch`)
        self._stretches: list[tuple[float, float]] = []

    @property
    def T(self) -> np.ndarray:
        """The maintained ``world_T_mri``: kept by the 6-DoF tracker when there is one (its sole
        owner), else by this object (in-plane mode carries it, ``off`` keeps the registration)."""
        return self.tracker.T if self.tracker is not None else self._T

    def state(self) -> tuple:
        """A copy of everything :meth:`frame` changes (estimate, filter, gate), for :meth:`restore`."""
        return (self._T.copy(), None if self.tracker is None else self.tracker.state(),
                copy.deepcopy(self.gate), list(self._drawn_pivots), list(self._normals),
                self._reference_last, self.P_registration.copy(), self._drift_anchor, self._t_first_frame,
                list(self._stretches))

    def restore(self, state: tuple) -> None:
        """Go back to a :meth:`state` (e.g. to replay a frame with other settings)."""
        (T, tracker_state, gate, pivots, normals, ref_last, P_reg, self._drift_anchor, self._t_first_frame,
         stretches) = state
        self._stretches = list(stretches)
        self._T, self.gate, self._drawn_pivots = T.copy(), copy.deepcopy(gate), list(pivots)
        self._reference_last, self.P_registration = ref_last, P_reg.copy()
        self._normals = list(normals)
        if tracker_state is not None:
            self.tracker.restore(tracker_state)

    def frame_markers(self, img: np.ndarray, markers_mm: np.ndarray, occluded: np.ndarray | None,
                      image_time_s: float, pose_time_s: float | None, *,
                      reference_mm: np.ndarray | None = None,
                      reference_occluded: np.ndarray | None = None) -> FrameGuidance:
        """One dynamic frame as the tracker gave it: ``markers_mm`` (3, 3) the cuff's markers in
        ``world`` (NaN where occluded), ``occluded`` (3,), the image's and the pose's times (s;
        pose None: no pose); with a patient reference, ``reference_mm`` (3, 3) its markers in
        ``world`` and ``reference_occluded`` (3,).

        The pose is checked first (cuff geometry, time offset, visibility; the reference's
        markers); a frame that fails is withheld with the reason and does not touch the estimate."""
        if self.tracking is None:
            self.tracking = TrackingGuard.for_calibration(self.calib)
        markers = np.asarray(markers_mm, float)
        fault, W = "", None
        self._reference_mm = None
        if self.reference is not None:
            if reference_mm is None:
                fault = f"no pose: {REFERENCE} not tracked in this frame"
            else:
                fault = self.reference.check(reference_mm, reference_occluded)
            if not fault:
                self._reference_mm = np.asarray(reference_mm, float).reshape(3, 3)
                W = self.reference.world_T_reference(self._reference_mm)
                markers = apply(invert(W), markers.reshape(3, 3))
        fault = fault or self.tracking.check(markers, occluded, image_time_s, pose_time_s)
        moved = "" if fault or W is None else self._reference_step(W)
        wTi = None if fault else world_T_image(markers, self.calib)
        f = self.frame(img, wTi, image_time_s, tracking_fault=fault, distrust=moved)
        f.world_T_reference = W
        return f

    def _reference_step(self, W: np.ndarray) -> str:
        """Whether the patient reference moved too far since the last frame (in world, at the
        targets): then it was bumped, or the patient moved with it; either way the estimate
        (in the reference's frame) may now be off by that move, which is added to its covariance
        (the directions the next frames see settle again, the others stay uncertain), and the
        guidance is verified again. Returns the problem, or ''."""
        last, self._reference_last = self._reference_last, W
        if last is None:
            return ""
        p = apply(last, apply(self.T, self.pivot_mri[None]))[0]  # the targets' centre in world
        mm, deg = reference_step(last, W, p)
        lim = self.config.tracking
        if mm <= lim.max_reference_step_mm and deg <= lim.max_reference_step_deg:
            return ""
        extra = np.diag([np.radians(deg) ** 2] * 3 + [mm**2] * 3)
        if self.tracker is not None:
            self.tracker.P = self.tracker.P + extra
        else:
            self.P_registration = self.P_registration + extra
        return (f"{REFERENCE} moved {mm:.1f} mm / {deg:.1f} deg since the last frame (limits "
                f"{lim.max_reference_step_mm:g} mm / {lim.max_reference_step_deg:g} deg): bumped, or the "
                "patient moved; verifying again")

    def frame(self, img: np.ndarray, world_T_image: np.ndarray | None, t_s: float, *,
              tracking_fault: str = "", distrust: str = "") -> FrameGuidance:
        """One dynamic frame: ``img`` (H, W) gray B-mode, ``world_T_image`` its tracked pose,
        already checked (None: no usable pose, nothing is refined or drawn; ``tracking_fault``
        says why), ``t_s`` its time (s); ``distrust``: a reason to verify the guidance again
        (the frame is still used)."""
        cfg = self.config
        spacing = self.calib.pixel_spacing_mm
        t0 = time.perf_counter()
        res = detect_edges(img, spacing, method=cfg.edge_method)
        t1 = time.perf_counter()
        T_before = self.T
        T_frame = self.T
        updated = in_plane = False
        D_plane = None  # the in-plane refinement's motion of the image plane (image mm), when it ran
        stretch = None  # the depth stretch its edges show against the MRI, (s, sigma_s), when it ran
        wTi = None if tracking_fault else world_T_image
        if cfg.local_optimisation != "off" and wTi is not None:
            if self.tracker is not None:
                # the maintained estimate follows the patient (6 DoF, filtered over a window of
                # frames); this frame's view of it is then refined in its image plane, which
                # absorbs the frame's own tracking error, and is not carried on
                lr6 = self.tracker.update(t_s, wTi, res.points_uv, spacing)
                lr = local_update(self.T, wTi, res.points_uv, self.bone, spacing, img.shape)
                T_frame = lr.world_T_mri
                updated, in_plane = lr6.updated or lr.updated, lr.updated
            else:  # the thesis' Algorithm 1: the in-plane step is carried from frame to frame
                lr = local_update(self.T, wTi, res.points_uv, self.bone, spacing, img.shape)
                self._T = T_frame = lr.world_T_mri
                updated = in_plane = lr.updated
            D_plane = lr.image_D if lr.updated else None
            stretch = (lr.stretch, lr.stretch_sigma) if lr.updated else None
        n_pool = cfg.error_model.stretch_frames
        if stretch is not None and n_pool > 0:
            self._stretches = (self._stretches + [stretch])[-n_pool:]
        pooled = pooled_stretch(np.array(self._stretches)) if n_pool > 0 else None
        t2 = time.perf_counter()
        # guidance (Algorithm 2): the safe regions in this image plane, only when trusted
        problem = tracking_fault or ("no pose" if wTi is None else "") or self.registration_problem or distrust
        if not problem and self.tracker is not None and self.tracker.lost:
            problem = "local refinement lost the registration (updates rejected)"
        checks, verified = dict.fromkeys(FRAME_CHECKS, np.nan), True
        imprecise, limit = "", cfg.gate.max_predicted_error_mm
        level_bounds = np.full(len(self.levels), np.nan)
        if wTi is not None:
            check_problem, verified, checks = self.frame_checks(T_frame, wTi, res.rows)
            if stretch is not None:  # this frame's own measurement; the bound used the pooled one
                checks["depth_stretch"], checks["depth_stretch_sigma"] = stretch
            if pooled is not None:
                checks["depth_stretch_pooled"], checks["depth_stretch_pooled_sigma"] = pooled
            problem = problem or check_problem
            uv = np.asarray(res.points_uv, float).reshape(-1, 2)
            centroid = uv.mean(axis=0) * np.asarray(spacing, float) if len(uv) else None
            level_bounds, covs, k = self.predicted_errors(T_frame, wTi, t_s, in_plane, D_plane, centroid,
                                                          pooled)
            if k >= 0:
                bound = float(level_bounds[k])
                checks["predicted_error_mm"] = bound
                for axis, v in zip("xyz", np.sqrt(np.clip(np.diag(covs[k]), 0, None))):
                    checks[f"predicted_sigma_{axis}_mm"] = float(v)
                if not bound <= limit:  # this frame is too uncertain; the registration is not in doubt
                    imprecise = (f"predicted error {bound:.1f} mm > {limit:g} mm "
                                 "(95 % bound on the nearest target)")
        st, why = self.gate.update(t_s, None if wTi is None else T_frame, self.fitness,
                                   self.rmse_mm, len(res.points_uv) > 0 and verified, problem,
                                   frame_problem=imprecise)
        masks, paths = {}, {}
        shown_bound = None
        drawn_levels = np.zeros(len(self.levels), bool)
        if st == "valid":
            # each level is drawn only when its own target's bound is within the margin, and
            # eroded by that bound (a level far from the nearest one may be known less well)
            shown_bound = checks["predicted_error_mm"]
            drawn_levels = level_bounds <= limit  # NaN (no bound: out of reach) is not drawn
            levels = [lv for lv, d in zip(self.levels, drawn_levels) if d and lv in self.regions]
            spare = {lv: float(b) if cfg.error_model.erode and np.isfinite(b) else 0.0
                     for lv, b in zip(self.levels, level_bounds)}
            masks, paths = project_regions({lv: self.regions[lv] for lv in levels},
                                           invert(T_frame) @ wTi, spacing, img.shape, spare_mm=spare)
        overlay = draw_overlay(img, masks, paths, st, why, bound_mm=shown_bound)
        t3 = time.perf_counter()
        return FrameGuidance(res.rows, T_before, self.T, T_frame, updated, st, why, masks, paths,
                             overlay, (t3 - t0) * 1e3,
                             {"edges": (t1 - t0) * 1e3, "local": (t2 - t1) * 1e3,
                              "guidance": (t3 - t2) * 1e3}, checks, level_bounds, drawn_levels)

    def predicted_errors(self, T_frame: np.ndarray, wTi: np.ndarray, t_s: float,
                         in_plane: bool, D_plane: np.ndarray | None = None,
                         edge_centroid_mm: np.ndarray | None = None,
                         stretch: tuple[float, float] | None = None
                         ) -> tuple[np.ndarray, np.ndarray, int]:
        """The predicted 95 % bound (mm) on the error of each target as drawn, their (3, 3)
        image-frame covariances and the index of the frame's nearest target
        (:func:`lpguide.guidance.nearest_target`): ``(bounds (K,), covariances (K, 3, 3), k)``.

        Each is :func:`lpguide.integrity.bound.predicted_bound`: the filter's covariance (or,
        without the filter, the registration's grown by the motion model since the registration),
        this frame's tracking noise, the patient reference's noise (when there is one) and the
        calibration's error (with ``D_plane``, the in-plane refinement's (4, 4) motion of the image
        plane, its step at each target) and the speed of sound's stretch about the frame's edges
        (``edge_centroid_mm``, image x, y; ``stretch``, the stretch the recent frames' edges show,
        :func:`lpguide.integrity.bound.pooled_stretch`); then, out of the plane, the drift the filter has seen carried on for
        as long as no frame has seen this direction, the estimate's own move along it since a
        frame last saw it (``error_model.unseen_move_share``), and the drawn estimate's recent
        frame-to-frame jitter (:meth:`_jitter_variances`). Call once per frame (it keeps the
        frames' normals, maintained and drawn estimates)."""
        K = len(self.targets)
        if not K:
            return np.zeros(0), np.zeros((0, 3, 3)), -1
        q = apply(invert(wTi) @ T_frame, self.targets)  # the targets in this image's frame
        k = nearest_target(q, self.extent_mm)
        if self.tracker is not None:
            P, pivot = self.tracker.P, self.tracker.pivot_world
        else:
            if self.t_registration is None:
                self.t_registration = t_s
            P = self.P_registration + Local6DofTracker.process_covariance(
                self.config.tracker, t_s - self.t_registration, self.process_rate)
            pivot = self.pivot_world
        # the levels whose region can reach this image: the others are not drawn, and get no bound
        near = np.flatnonzero(distance_to_view(q, self.extent_mm) <= self._reach_mm)
        near = np.union1d(near, [k]).astype(int)
        C = np.full((K, 3, 3), np.nan)
        extra = None
        if self._reference_mm is not None:  # the reference's own marker noise, this frame
            sigma = self.reference.marker_sigma_mm
            extra = reference_covariance(self._reference_mm, wTi, apply(T_frame, self.targets[near]),
                                         self.marker_sigma_mm if sigma is None else sigma)
        step = None
        if D_plane is not None:  # where each target was before the frame's in-plane step
            step = np.linalg.norm((q[near] - apply(invert(D_plane), q[near]))[:, :2], axis=1)
        C[near] = predicted_covariances(P, pivot, T_frame, wTi, self.calib, self.targets[near], self.face,
                                        self.config.error_model, self.marker_sigma_mm, in_plane,
                                        extra=extra, in_plane_step_mm=step,
                                        edge_centroid_mm=edge_centroid_mm, stretch=stretch)
        C[near] += self.target_var[near, None, None] * np.eye(3)  # e.g. the deformation's own move
        # the patient's drift in the directions no frame has seen since: sagittal frames cannot
        # see lateral motion, so the drift the filter has observed (:meth:`drift_speed`) is
        # assumed to go on unseen along this frame's normal for as long as no frame's plane has
        # contained it (the registration sweep's did)
        n_now = wTi[:3, 2] / np.linalg.norm(wTi[:3, 2])
        # the earlier frames whose plane held this frame's normal (saw that direction)
        saw = [(t, T) for t, n, T in self._normals if abs(float(n @ n_now)) < 0.5]
        if self.t_registration is not None and t_s > self.t_registration:
            unseen_s = t_s - max([t for t, _ in saw] + [self.t_registration])
            C[:, 2, 2] += (self.drift_speed(t_s, n_now) * unseen_s) ** 2
        # the estimate's own move along this frame's normal since a frame (or the registration's
        # sweep) last saw that direction: the frames since inferred it from what they saw in
        # their planes, through the anatomy's shape, and nothing has confirmed it; a bias in what
        # they saw (the speed of sound's stretch, a calibration error) turns into just such a
        # move, so it may be wholly wrong (``unseen_move_share`` of it is one more standard
        # deviation along the normal)
        share = self.config.error_model.unseen_move_share
        if share > 0:
            T_anchor = saw[-1][1] if saw else self.T_registration
            along = (apply(T_frame, self.targets) - apply(T_anchor, self.targets)) @ n_now
            C[:, 2, 2] += (share * along) ** 2
        # (the maintained estimate, which a frame seeing that direction has placed along it; not
        # this frame's in-plane view, whose step also takes up the frame's own tracking error)
        self._normals = (self._normals + [(t_s, n_now, np.array(self.T, float))])[-200:]
        # what the models above do not know (breathing, a patient moving faster than the motion
        # model) shows as the drawn estimate jittering from frame to frame over the last frames
        # (:meth:`_jitter_variances`); in the plane of a frame refined in its plane, the
        # refinement's step at each target stands for it instead
        m = self.config.error_model.jitter_frames
        self._drawn_pivots = (self._drawn_pivots + [(T_frame[:3, :3] @ self.pivot_mri + T_frame[:3, 3], n_now)])[-m:]
        if m >= 2 and len(self._drawn_pivots) >= 3:
            var_xy, var_z = self._jitter_variances(n_now)
            if in_plane:  # this frame's own edges placed it in the plane: its step says how well
                var_xy = 0.0
            C = C + np.diag([var_xy, var_xy, var_z])
        bounds = np.full(K, np.nan)
        bounds[near] = quantile_norms(C[near])
        return bounds, C, k

    def drift_speed(self, t_s: float, n_now: np.ndarray) -> float:
        """How fast the patient has been seen to drift, mm/s: the maintained estimate's move at
        the pivot in this frame's plane (the directions this view sees; what the filter makes of
        the normal comes from the anatomy's shape, not from a drift it saw), per second.

        Two readings of it, and the slower is taken:

        - *whole*: the move since the registration over the time since. The first frames of a new
          view move the estimate at once by what the registration's view saw least (along the
          spine; a probe calibration error seen from the side; refraction), by up to 2-3 mm in a
          step (measured on the calibration-error and realistic scenarios), which this reading
          counts as drift;
        - *settled*: the move since the anchor, where the estimate stood ``drift_settle_s`` after
          the first dynamic frame, over at least ``drift_settle_s`` more: the step is left out,
          and on its short baseline the estimate's frame-to-frame noise counts as drift.

        Each overstates in one case and neither understates a steady drift (the step only adds to
        the first; the noise only adds to the second), so the smaller of them still holds a steady
        drift; the settled one exists only once its baseline is long enough."""
        settle = self.config.error_model.drift_settle_s
        p_kept = self.T[:3, :3] @ self.pivot_mri + self.T[:3, 3]
        if self._t_first_frame is None:
            self._t_first_frame = t_s
        if self._drift_anchor is None and t_s - self._t_first_frame >= settle:
            self._drift_anchor = (t_s, p_kept.copy())

        def in_plane(d: np.ndarray) -> float:
            return float(np.linalg.norm(d - float(d @ n_now) * n_now))

        speed = in_plane(p_kept - self.pivot_world) / max(t_s - self.t_registration, 1e-9)
        if self._drift_anchor is not None and t_s - self._drift_anchor[0] >= settle:
            t0, p0 = self._drift_anchor
            speed = min(speed, in_plane(p_kept - p0) / (t_s - t0))
        return speed

    def _jitter_variances(self, n_now: np.ndarray) -> tuple[float, float]:
        """The drawn estimate's jitter over the last frames as error variances (mm^2): in this
        frame's plane and along its normal ``n_now``.

        Along the normal: the frames that had that direction in their plane (a transverse frame
        for a sagittal one) placed the estimate along it from their own edges, so each step
        between such a frame and one that did not is the other's error along it (counted in full;
        half of it between two that both did, ``E d^2 = 2 sigma^2``). When no frame in the window
        saw that direction, it may move as much as the estimate moved in all directions together
        (``E|d|^2 / 2``; sagittal frames alone never see lateral motion). In the plane: that too;
        the caller drops it when the frame's in-plane refinement placed the targets, whose own
        step then stands for it (:func:`lpguide.integrity.bound.predicted_covariances`): an
        estimate that follows the patient's breathing jitters by the breathing, which is not an
        error, while a refinement that does not settle (poor edges deep under fat) shows in its
        step."""
        P = np.array([p for p, _ in self._drawn_pivots])
        sees = np.array([abs(float(n @ n_now)) < 0.5 for _, n in self._drawn_pivots])
        d = np.diff(P, axis=0)
        worst = float(np.mean(np.sum(d**2, axis=1))) / 2.0
        along = d @ n_now
        w = sees[1:].astype(float) + sees[:-1]  # how many frames of each pair saw the normal
        use = w > 0
        var_z = float(np.mean(along[use] ** 2 / w[use])) if use.any() else worst
        return worst, var_z

    def frame_checks(self, T_frame: np.ndarray, wTi: np.ndarray, edge_rows: np.ndarray
                     ) -> tuple[str, bool, dict]:
        """The frame's integrity checks under the estimate it would draw: ``(problem, verified,
        measures)``; ``verified`` False: too little bone (detected or in the MRI's plane) to
        judge, so the frame does not count toward showing guidance."""
        lim, gate = self.config.integrity, self.config.gate
        tilt, gap = (float(x[0]) for x in self.plausibility.measure(T_frame, wTi[None]))
        drift_mm = targets_moved_mm(T_frame, self.T_registration, self.targets)
        drift_deg = float(rotation_error_deg(T_frame, self.T_registration))
        predicted = virtual_probe_rows(self.bone, invert(T_frame) @ wTi, self.calib.pixel_spacing_mm,
                                       (self.calib.image_size_px[1], self.calib.image_size_px[0]))
        c = edge_consistency(edge_rows, predicted, self.calib.pixel_spacing_mm[1], lim.consistency_tol_mm)
        checks = {"probe_tilt_deg": tilt, "skin_gap_mm": gap, "drift_mm": drift_mm, "drift_deg": drift_deg,
                  "explained_edges": c.explained_edges, "explained_bone": c.explained_bone}
        problem = self.plausibility.problem_of(tilt, gap)
        if not problem and (drift_mm > gate.max_drift_mm or drift_deg > gate.max_drift_deg):
            problem = (f"estimate moved {drift_mm:.0f} mm / {drift_deg:.0f} deg from the registration "
                       f"(limits {gate.max_drift_mm:g} mm / {gate.max_drift_deg:g} deg): register again")
        verified = c.n_edges >= lim.min_consistency_columns and c.n_bone >= lim.min_consistency_columns
        if not problem and verified:
            if c.explained_edges < lim.min_explained_edges or c.explained_bone < lim.min_explained_bone:
                problem = (f"MRI and ultrasound disagree: the MRI's bone explains {100 * c.explained_edges:.0f} % "
                           f"of the edges, the edges {100 * c.explained_bone:.0f} % of the MRI's bone (limits "
                           f"{100 * lim.min_explained_edges:.0f} %, {100 * lim.min_explained_bone:.0f} %)")
        return problem, verified, checks


def _mri_capture_points(landmarks: Landmarks, skin: trimesh.Trimesh, kind: str) -> tuple[dict, list[str]]:
    """The MRI points (``mri``, mm) that the landmark captures of ``kind`` measure, and the levels
    that have none: the skin straight posterior of each alignment centre (``"skin-contact"``,
    :func:`lpguide.anatomy.skin_contact_points`), or the alignment centres themselves."""
    centres = landmarks.alignment_centres
    if kind != "skin-contact":
        return dict(centres), []
    on_skin = skin_contact_points(centres, skin)
    return on_skin, [k for k in centres if k not in on_skin]


def _landmark_captures(protocol, edges_by_row: dict, usable: np.ndarray, reasons: tuple[str, ...],
                       kind: str, probetip_T_image: np.ndarray) -> tuple[dict, list[str]]:
    """Each level's captured landmark (``world``, mm) and what was lost.

    ``kind`` (``pipeline.landmark_capture``): ``"skin-contact"``, the mean over the level's frames
    of the centre of the probe's face (``world_T_probetip``'s origin: on the skin, whatever the
    image shows); ``"bone-centroid"``, the centroid of its frames' bone points (the thesis' way,
    which needs the bone found, and moves with the parts of it the detector misses).
    """
    us_landmarks, warnings = {}, []
    image_T_probetip = invert(np.asarray(probetip_T_image, float))
    for level, rows in protocol.landmark_frames.items():
        if kind == "skin-contact":
            good = [r for r in rows if usable[r] and r in edges_by_row
                    and np.isfinite(edges_by_row[r].world_T_image).all()]
            if good:
                us_landmarks[level] = np.mean([(edges_by_row[r].world_T_image @ image_T_probetip)[:3, 3]
                                               for r in good], axis=0)
                continue
        else:
            good = [r for r in rows if usable[r] and r in edges_by_row and len(edges_by_row[r].points_world)]
            if good:
                us_landmarks[level] = np.vstack([edges_by_row[r].points_world for r in good]).mean(axis=0)
                continue
        why = sorted({reason_group(reasons[r]) for r in rows if not usable[r]}) or ["no bone edges found"]
        warnings.append(f"landmark capture {level} lost: none of its {len(rows)} frame(s) usable "
                        f"({'; '.join(why)})")
    return us_landmarks, warnings


class _FrameLog:
    """Per-dynamic-frame outputs, written to disk as they are made (memory does not grow)."""

    def __init__(self, folder: Path, n: int, width: int, height: int, reference: bool = False):
        self.overlay_dir = folder / "overlay"
        self.overlay_dir.mkdir()
        self.before = np.full((n, 4, 4), np.nan)
        self.after = np.full((n, 4, 4), np.nan)
        self.tracked = np.full((n, 4, 4), np.nan)
        # the patient reference's pose per frame (identity: none); the estimates are kept in world
        self.reference = reference
        self.world_T_reference = np.tile(np.eye(4), (n, 1, 1))
        self._W = None
        self.rows = np.full((n, width), np.nan)
        self.ms = np.full(n, np.nan)
        self.stage_ms = {k: np.full(n, np.nan) for k in ("edges", "local", "guidance")}
        self.updated = np.zeros(n, bool)
        self.checks = {k: np.full(n, np.nan) for k in FRAME_CHECKS}
        self.status = np.zeros(n, dtype="U8")
        self.reasons: list[str] = []
        self.level_bounds: np.ndarray | None = None  # (n, K), sized by the first frame
        self.drawn_levels: np.ndarray | None = None
        self.n = n
        # the drawn masks, bit-packed, straight into a file: 1/8 byte per pixel, never all in RAM
        self._mask_path = folder / ".drawn_mask.npy"
        shape = (n, height, (width + 7) // 8)
        self.drawn = (np.lib.format.open_memmap(self._mask_path, mode="w+", dtype=np.uint8, shape=shape)
                      if n else np.zeros(shape, np.uint8))

    def add(self, j: int, row: int, f: FrameGuidance) -> None:
        self.rows[j] = f.edge_rows
        if self.reference:
            # a frame without a reference pose (withheld) keeps the last one seen, so that its
            # estimate still reads in world; before the first, the estimate has no world pose
            self._W = f.world_T_reference if f.world_T_reference is not None else self._W
            self.world_T_reference[j] = self._W if self._W is not None else np.nan
        W = self.world_T_reference[j]
        self.before[j], self.tracked[j], self.after[j] = (W @ f.world_T_mri_before, W @ f.world_T_mri_tracked,
                                                          W @ f.world_T_mri_frame)
        self.updated[j], self.status[j] = f.updated, f.status
        self.reasons.append(f.reason)
        if f.masks:
            drawn = np.zeros(f.overlay.shape[:2], bool)
            for m in f.masks.values():
                drawn |= m
            self.drawn[j] = np.packbits(drawn, axis=-1)
        cv2.imwrite(str(self.overlay_dir / f"{row:06d}.png"), f.overlay)
        self.ms[j] = f.ms
        for k, v in f.stage_ms.items():
            self.stage_ms[k][j] = v
        for k, v in (f.checks or {}).items():
            self.checks[k][j] = v
        if f.level_bounds is not None:
            if self.level_bounds is None:
                self.level_bounds = np.full((self.n, len(f.level_bounds)), np.nan)
                self.drawn_levels = np.zeros((self.n, len(f.level_bounds)), bool)
            self.level_bounds[j], self.drawn_levels[j] = f.level_bounds, f.drawn_levels

    def save(self, path: Path, **extra) -> None:
        """``estimates.npz`` (compressed); the packed masks are streamed into it in chunks."""
        import zipfile

        reasons = np.array(self.reasons, dtype=f"U{max([1] + [len(r) for r in self.reasons])}")
        np.savez_compressed(path, world_T_mri_before=self.before, world_T_mri_after=self.after,
                            world_T_mri_tracked=self.tracked, edge_rows=self.rows, frame_ms=self.ms,
                            **{f"frame_ms_{k}": v for k, v in self.stage_ms.items()},
                            updated=self.updated, status=self.status, reasons=reasons,
                            world_T_reference=self.world_T_reference,
                            **{f"check_{k}": v for k, v in self.checks.items()},
                            **({} if self.level_bounds is None else
                               {"level_bound_mm": self.level_bounds, "level_drawn": self.drawn_levels}),
                            **extra)
        if isinstance(self.drawn, np.memmap):
            self.drawn.flush()
        with zipfile.ZipFile(path, mode="a", compression=zipfile.ZIP_DEFLATED) as zf, \
                zf.open("drawn_mask.npy", mode="w", force_zip64=True) as fh:
            np.lib.format.write_array(fh, self.drawn, allow_pickle=False)
        del self.drawn
        self._mask_path.unlink(missing_ok=True)


def _verify_once(world_T_mri, cloud, visible, plaus, landmarks, us_landmarks, mri_landmarks, reg_poses,
                 sweep, config):
    """(problems, warnings, anatomy report, alternatives report or None) of one registration.

    ``mri_landmarks``: the MRI points the landmark captures ``us_landmarks`` measure (level ->
    (3,), ``mri`` frame, mm; :func:`_mri_capture_points`)."""
    lim = config.integrity
    anatomy = check_registration(world_T_mri, reg_poses, plaus, landmarks_us=us_landmarks,
                                 landmarks_mri=mri_landmarks, sweep=sweep)
    problems, warnings = list(anatomy.problems), list(anatomy.warnings)
    # the captures name their levels and, taken on the skin, do not depend on the image: a
    # registration far from all of them has put the spine somewhere they say it is not
    resid = list(landmark_residuals_mm(world_T_mri, us_landmarks, mri_landmarks).values())
    if len(resid) >= 2:
        rms = float(np.sqrt(np.mean(np.square(resid))))
        anatomy.details["landmark_rms_mm"] = rms
        if rms > lim.max_landmark_rms_mm:
            problems.append(f"registration lies {rms:.0f} mm (RMS) from the landmark captures (limit "
                            f"{lim.max_landmark_rms_mm:g} mm): the sweep's fit and the captures name "
                            "different places")
    offset, _ = surface_offset_mm(cloud, visible[0], visible[1], world_T_mri, config.icp.max_corr_mm)
    anatomy.details["surface_offset_mm"] = offset
    if np.isfinite(offset) and abs(offset) > lim.max_surface_offset_mm:
        problems.append(f"the ultrasound's bone lies {offset:+.2f} mm {'outside' if offset > 0 else 'inside'} "
                        f"the MRI's on average (limit {lim.max_surface_offset_mm:g} mm): the MRI "
                        f"segmentation and the ultrasound disagree on the bone's size")
    alt = None
    targets = np.array(list(landmarks.interspinous_targets.values()))
    if lim.alternatives and len(targets):
        r = lim.alternative_roll_deg
        alt = registration_alternatives(
            cloud, visible[0], visible[1], world_T_mri, targets, landmarks_us=us_landmarks,
            landmarks_mri=mri_landmarks, rolls_deg=(-r, r, 180.0),
            max_corr_mm=config.icp.max_corr_mm, score_mm=lim.alternative_score_mm,
            margin=lim.alternative_margin, min_separation_mm=lim.min_separation_mm)
        if alt.problem:
            problems.append(alt.problem)
    return problems, warnings, anatomy, alt


def verify_registration(reg: RegistrationResult, cloud: np.ndarray, visible: tuple, skin: trimesh.Trimesh,
                        landmarks: Landmarks, us_landmarks: dict, reg_poses: np.ndarray,
                        sweep: dict | None, calib, config: PipelineConfig,
                        mri_landmarks: dict | None = None) -> tuple[RegistrationResult, dict]:
    """The registration's integrity checks, independent of its fit: the anatomy under the sweep's
    probe (:func:`lpguide.integrity.anatomy.check_registration`) and the alternative hypotheses
    (:func:`lpguide.registration.alternatives.registration_alternatives`).

    When a distinct hypothesis that the landmark captures do not rule out fits clearly better
    (ICP stopped in a local minimum, e.g. one level off after a landmark-free start), the robust
    registrations take it (refined by the same ICP on the whole cloud) and verify it again, once;
    the thesis variant, a reproduction, is only checked (``integrity.take_better_alternative``
    false: none is). A registration that still fails is never displayed.

    ``mri_landmarks`` are the MRI points the captures ``us_landmarks`` measure (default: the
    alignment centres, as ``landmark_capture: bone-centroid`` captures them).

    Returns the registration kept and ``{"ok", "problem": why it must not be displayed ("" if
    none), "anatomy", "alternatives", "corrected": the hypothesis taken or None, "warnings"}``
    (JSON-ready).
    """
    plaus = FramePlausibility(skin, face_image_mm(calib), config.integrity)
    if mri_landmarks is None:
        mri_landmarks = landmarks.alignment_centres if landmarks is not None else {}
    args = (cloud, visible, plaus, landmarks, us_landmarks, mri_landmarks, reg_poses, sweep, config)
    problems, warnings, anatomy, alt = _verify_once(reg.world_T_mri, *args)
    corrected = None
    if alt is not None and alt.better is not None and config.registration != "thesis" \
            and config.integrity.take_better_alternative:
        first = alt.problem
        res = icp(cloud, visible[0], visible[1], alt.better.world_T_mri, method="point-to-plane",
                  robust_kernel="tukey", max_corr_mm=config.icp.max_corr_mm)
        score_mm = config.integrity.alternative_score_mm
        if fit_quality(cloud, visible[0], res.world_T_mri, score_mm)[0] < \
                fit_quality(cloud, visible[0], alt.better.world_T_mri, score_mm)[0]:
            # the whole cloud's refinement slid back toward where the registration was (seen
            # under posture change, where no rigid answer fits well): keep the hypothesis as
            # its own refinement left it
            fit = fit_quality(cloud, visible[0], alt.better.world_T_mri, config.icp.max_corr_mm)
            res = dataclasses.replace(res, world_T_mri=alt.better.world_T_mri, fitness=fit[0],
                                      inlier_rmse_mm=fit[1])
        p2, w2, an2, alt2 = _verify_once(res.world_T_mri, *args)
        corrected = {"hypothesis": alt.better.name, "because": first, "ok": not p2}
        warnings.append(f"registration corrected: {first}; the hypothesis '{alt.better.name}' was taken"
                        + ("" if not p2 else " and fails too"))
        reg = dataclasses.replace(reg, world_T_mri=res.world_T_mri, fitness=res.fitness,
                                  inlier_rmse_mm=res.inlier_rmse_mm, method=f"{reg.method}+{alt.better.name}",
                                  history={**reg.history, "corrected": corrected})
        problems, anatomy, alt = p2, an2, alt2
        warnings += w2
    problem = "; ".join(problems)
    if problem:
        warnings.append(f"registration not trusted, guidance withheld on every frame: {problem}")
    return reg, {"ok": not problem, "problem": problem, "anatomy": anatomy.to_dict(),
                 "alternatives": None if alt is None else alt.to_dict(), "corrected": corrected,
                 "warnings": warnings}


#: the speed of sound every scanner converts echo time to depth with, m/s
SCANNER_SOUND_SPEED_M_S = 1540.0


def _stretch_summary(checks: dict, model: ErrorModel) -> dict | None:
    """The session's depth stretch as the last dynamic frame pooled it (:func:`pooled_stretch`),
    the mean speed of sound it implies, and a warning when it is larger than the error model's
    prior (``sound_speed_sigma``) and than three of its standard errors (the bound then had to
    widen beyond what it assumes of any patient); None when no frame measured it."""
    s_all, se_all = checks["depth_stretch_pooled"], checks["depth_stretch_pooled_sigma"]
    ok = np.isfinite(s_all) & np.isfinite(se_all)
    if not ok.any():
        return None
    s, se = float(s_all[ok][-1]), float(se_all[ok][-1])
    c = SCANNER_SOUND_SPEED_M_S / (1.0 + s)  # shown depth = true depth * 1540 / c
    warning = ""
    if abs(s) > max(model.sound_speed_sigma, 3 * se):
        warning = (f"the frames' edges are {'compressed' if s < 0 else 'stretched'} {abs(100 * s):.1f} % in "
                   f"depth against the MRI: the tissue's "
                   f"speed of sound is about {c:.0f} m/s, not the scanner's {SCANNER_SOUND_SPEED_M_S:.0f} "
                   f"(the error bound counts it; the drawn positions are not corrected)")
    return {"pooled": s, "pooled_sigma": se, "speed_of_sound_m_s": round(c, 1),
            "n_frames_measured": int(np.isfinite(checks["depth_stretch"]).sum()), "warning": warning}


def _withheld_summary(status: np.ndarray, reasons: list[str]) -> dict[str, int]:
    """Counts of the withheld frames by reason group."""
    counts: dict[str, int] = {}
    for st, r in zip(status, reasons):
        if st != "valid":
            g = reason_group(r) if r else "withheld"
            counts[g] = counts.get(g, 0) + 1
    return counts


@dataclass
class PreparedSession:
    """A dataset checked for the pipeline (:func:`prepare_session`): everything about it that is
    known before any image is read."""

    ds: object  # the Dataset, with a patient reference: the probe relative to it
    ds_world: object  # the Dataset as recorded (world)
    reference: object | None  # lpguide.integrity.reference.PatientReference, or None
    probe_idx: list  # the probe's marker columns in ds_world
    ref_idx: list  # the reference's marker columns in ds_world ([] without one)
    layout: object  # the screen layout (None: B-mode frames)
    calib: object  # the probe calibration
    protocol: Protocol
    tracking: object  # lpguide.integrity.tracking.TrackingReport
    reg_rows: list
    dyn_rows: list
    reg_usable: list
    sweep_jump: str  # the reference jumped during the sweep ('' if not)
    warnings: list


def prepare_session(dataset, config: PipelineConfig, *, measure_rows: str = "registration") -> PreparedSession:
    """Check a dataset for :func:`register_session` (cheap: no image is read): the patient
    reference, ``session.json`` (layout, calibration, protocol) and every frame's tracking, whose
    limits are measured on the registration sweep's rows (as a live session can); too few usable
    registration frames is an error."""
    ds = open_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
    # with a patient reference the probe is tracked relative to it: every pose below is in the
    # reference's frame, and the registration is reference_T_mri
    reference = patient_reference(ds, config.tracking)
    ds_world = ds
    if reference is not None:
        ds = reference.probe_dataset(ds)
    probe_idx = [ds_world.marker_names.index(nm) for nm in ds.marker_names]
    ref_idx = [] if reference is None else [ds_world.marker_names.index(nm) for nm in reference.names]
    layout = session_layout(ds)
    calib = session_calibration(ds)
    protocol = session_protocol(ds)
    warnings = list(ds.warnings) + list(protocol.warnings)
    if not protocol.declared:
        warnings.append("session.json has no protocol: every frame is taken as a registration frame")
    reg_rows, dyn_rows = protocol.registration_rows, protocol.dynamic_rows
    if not reg_rows:
        raise InputError(ds.path / "session.json", "no registration frames: nothing to register the MRI to")
    tracking = check_dataset_tracking(ds, calib, config.tracking,
                                      measure_rows=reg_rows if measure_rows == "registration" else None)
    warnings += tracking.warnings
    sweep_jump = ""
    if reference is not None:
        tracking = dataclasses.replace(tracking, reasons=reference.merge_reasons(tracking.reasons))
        bad = [r for r in reference.reasons if r]
        if bad:
            warnings.append(f"{len(bad)} of {len(ds)} frames have no usable {REFERENCE} (first: {bad[0]}); "
                            "they are not used")
        # a reference that jumped during the sweep mixes two registrations into one cloud
        near = np.nanmean(ds_world.positions_mm[reg_rows][:, probe_idx], axis=(0, 1))
        sweep_jump = reference.largest_step([i for i in reg_rows if not tracking.reasons[i]], near,
                                            config.tracking)
    usable = tracking.usable
    reg_usable = [i for i in reg_rows if usable[i]]
    checks = config.sweep
    if len(reg_usable) < max(checks.min_usable_frames, int(checks.min_usable_fraction * len(reg_rows))):
        groups = tracking.groups(reg_rows)
        first = next((tracking.reasons[i] for i in reg_rows if tracking.reasons[i]), "")
        raise InputError(ds.path / "poses.csv",
                         f"only {len(reg_usable)} of {len(reg_rows)} registration frames have a usable "
                         f"pose ({', '.join(f'{v} {k}' for k, v in groups.items())}; first: {first}): "
                         "too few to register")
    if len(reg_usable) < len(reg_rows):
        lost = tracking.groups(reg_rows)
        warnings.append(f"registration sweep: {len(reg_rows) - len(reg_usable)} of {len(reg_rows)} frames "
                        f"unusable ({', '.join(f'{v} {k}' for k, v in lost.items())})")
    return PreparedSession(ds, ds_world, reference, probe_idx, ref_idx, layout, calib, protocol, tracking,
                           reg_rows, dyn_rows, reg_usable, sweep_jump, warnings)


@dataclass
class SessionRegistration:
    """The registration of a session's sweep (:func:`register_session`) and the per-frame
    guidance built on it."""

    guide: DynamicGuidance
    summary: dict  # registration.json's fields about the registration
    cloud: np.ndarray  # the ultrasound bone cloud, world (or the reference's frame)
    guide_mesh: trimesh.Trimesh  # the bone the guidance draws with (deformed per vertebra or not)
    skin: trimesh.Trimesh
    world_T_mri: np.ndarray  # the registration in world (with a reference: as at the sweep's end)
    warnings: list


def register_session(prep: PreparedSession, mri, config: PipelineConfig) -> SessionRegistration:
    """Register the MRI to the session's registration sweep and build the per-frame guidance.

    ``mri``: :func:`load_mri`'s ``(bone, skin, landmarks, info)``. Reads the sweep's images;
    the dynamic frames are left to the caller (:meth:`DynamicGuidance.frame_markers`, as
    :func:`process` and the live session do)."""
    ds, calib, protocol, tracking = prep.ds, prep.calib, prep.protocol, prep.tracking
    reg_rows, reg_usable, reference = prep.reg_rows, prep.reg_usable, prep.reference
    usable = tracking.usable
    warnings = list(prep.warnings)
    mesh, skin, landmarks, mri_info = mri
    warnings += [f"plan: {w}" for w in mri_info.get("plan_warnings", [])]

    def detector(img, sp):
        return detect_edges(img, sp, method=config.edge_method).points_uv

    t0 = time.perf_counter()
    edges = frame_edges(ds, reg_rows, detector, tracking.reasons)
    cloud = accumulate(edges)
    us_landmarks, lm_warnings = _landmark_captures(protocol, {e.index: e for e in edges}, usable,
                                                   tracking.reasons, config.landmark_capture,
                                                   calib.probetip_T_image)
    warnings += lm_warnings
    if len(cloud) < config.sweep.min_points:
        raise InputError(ds.path, f"only {len(cloud)} bone points found in the registration sweep")
    t_edges = time.perf_counter() - t0
    mri_lm, lost = _mri_capture_points(landmarks, skin, config.landmark_capture)
    for level in sorted(set(lost) & set(us_landmarks), key=level_sort_key):
        warnings.append(f"landmark capture {level} not used: the MRI's skin has no point straight "
                        "posterior of its alignment centre")
        del us_landmarks[level]
    t_visible = time.perf_counter()
    visible = posterior_visible_cloud(mesh, spacing_mm=config.icp.surface_spacing_mm)
    t_icp = time.perf_counter()
    reg = register(cloud, mesh if config.registration == "thesis" else visible, us_landmarks or None,
                   mri_lm if us_landmarks else None, variant=config.registration,
                   spacing_mm=config.icp.surface_spacing_mm, max_corr_mm=config.icp.max_corr_mm,
                   min_fitness=config.icp.min_fitness)
    t_reg = time.perf_counter() - t0
    t_visible, t_icp = t_icp - t_visible, time.perf_counter() - t_icp
    reg_poses = np.array([world_T_image(ds.positions_mm[i], calib) for i in reg_usable])
    reg, integrity = verify_registration(reg, cloud, visible, skin, landmarks, us_landmarks,
                                         reg_poses, protocol.registration_sweep, calib, config,
                                         mri_landmarks=mri_lm)
    warnings += integrity["warnings"]
    if prep.sweep_jump and not integrity["problem"]:
        integrity = {**integrity, "problem": prep.sweep_jump}
    from lpguide.mri.segment import contrast_contradiction

    # (a plan's bone came from labels, meshes, or the MRI with its contrast measured: nothing to contradict)
    seg_problem = "" if "plan" in mri_info else contrast_contradiction(
        mri_info["contrast"], mri_info.get("contrast_measure"), mri_info["contrast_source"])
    if seg_problem:  # the MRI's own intensities refuse its segmentation, whatever the fit
        integrity = {**integrity, "ok": False, "problem": "; ".join(
            p for p in (integrity["problem"], seg_problem) if p)}
        warnings.append(f"registration not trusted, guidance withheld on every frame: {seg_problem}")
    t_verify = time.perf_counter() - t0 - t_reg
    # the spine's shape at the puncture: each vertebra refined on its own; when that moves a
    # target beyond per_vertebra_apply_mm the guidance draws with the MRI deformed into it
    per_vertebra, t1 = None, time.perf_counter()
    guide_mesh, guide_targets = mesh, landmarks.interspinous_targets
    guide_fit = (reg.fitness, reg.inlier_rmse_mm)  # the gate checks the fit of the model drawn
    if config.icp.per_vertebra and config.registration != "thesis":
        pv = register_per_vertebra(
            cloud, visible[0], visible[1], reg.world_T_mri, landmarks.alignment_centres,
            landmarks.interspinous_targets, max_corr_mm=config.icp.max_corr_mm,
            min_points=config.icp.per_vertebra_min_points)
        corr = pv.correction_mm(landmarks.interspinous_targets)
        applied = bool(corr) and max(corr.values()) > config.icp.per_vertebra_apply_mm
        if applied:  # not a fault of the data: the patient's spine, recorded as such
            guide_mesh, guide_targets = pv.deform(mesh, landmarks.interspinous_targets)
            deformed = posterior_visible_cloud(guide_mesh, spacing_mm=config.icp.surface_spacing_mm)
            guide_fit = fit_quality(cloud, deformed[0], reg.world_T_mri, config.icp.max_corr_mm)
        per_vertebra = {**pv.to_dict(), "correction_mm": {k: round(v, 3) for k, v in corr.items()},
                        "applied": applied, "fitness": guide_fit[0], "inlier_rmse_mm": guide_fit[1],
                        "seconds": round(time.perf_counter() - t1, 3)}
    resid = reg.history.get("landmark_residuals_mm") or {}
    for level in reg.history.get("landmark_outliers") or []:
        warnings.append(f"landmark capture {level} lies {resid[level]:.1f} mm from its MRI landmark "
                        "after registration (captured over the wrong level?)")
    if reg.history.get("init_error"):
        got = ", ".join(sorted(us_landmarks)) or "none"
        why = (f"only {got} usable, 3 levels needed" if len(us_landmarks) < 3
               else reg.history["init_error"])
        warnings.append(f"landmark alignment not possible ({why}): the landmark-free "
                        "initialisation was used")

    split = None
    if config.error_model.split_sweep and len(landmarks.interspinous_targets):
        # on the rigid model even when the guidance draws with the deformed one: a model with
        # a pose per vertebra absorbs the very motion the halves' difference is to show
        pivot = np.array(list(landmarks.interspinous_targets.values())).mean(0)
        split = split_sweep([e.points_world for e in edges], ds.image_time_s[reg_rows], visible[0],
                            visible[1], reg.world_T_mri, pivot, max_corr_mm=config.icp.max_corr_mm)
    # a deformation found from a one-way sweep may be the patient's motion during it, not a
    # posture change: each target's move is then part of its error
    target_sigma = (per_vertebra["correction_mm"] if per_vertebra and per_vertebra["applied"]
                    and config.error_model.deformation_sigma else None)
    guide = DynamicGuidance(reg.world_T_mri, *guide_fit, guide_mesh, skin,
                            guide_targets, calib, config,
                            registration_frames=len(reg_usable), tracking=tracking.guard,
                            registration_problem=integrity["problem"],
                            t_registration_s=float(np.mean(ds.image_time_s[reg_usable])),
                            marker_sigma_mm=None if tracking.distance_noise_mm is None
                            else tracking.distance_noise_mm / np.sqrt(2.0), sweep_split=split,
                            target_sigma_mm=target_sigma,
                            reference=None if reference is None else reference.guard,
                            reference_pose=None if reference is None
                            else reference.world_T_reference[max(reg_usable)])
    # the registration in world: as the patient reference was at the sweep's last frame
    T_world, ref_summary = reg.world_T_mri, None
    if reference is not None:
        row = max(reg_usable)  # the sweep's last usable frame: its reference pose is usable
        T_world = reference.world_T_reference[row] @ reg.world_T_mri
        ref_summary = {**reference.to_dict(), "row": int(row), "reference_T_mri": reg.world_T_mri}
    summary = {
        "world_T_mri": T_world, "patient_reference": ref_summary,
        "fitness": reg.fitness, "inlier_rmse_mm": reg.inlier_rmse_mm,
        "registration_method": reg.method, "registration_s": round(t_reg, 3), "edges_s": round(t_edges, 3),
        # of registration_s: the visible MRI surface (cached: lpguide.cache) and the alignment and ICP
        "visible_surface_s": round(t_visible, 3), "register_s": round(t_icp, 3),
        "verify_s": round(t_verify, 3), "integrity": integrity, "per_vertebra": per_vertebra,
        "sweep_split": None if split is None else split.to_dict(),
        "n_cloud_points": len(cloud), "landmarks_captured": sorted(us_landmarks),
        "n_frames_registration": len(reg_rows), "n_frames_registration_used": len(reg_usable),
        "mri_segmentation": mri_info, "tracking": tracking.to_dict(),
    }
    return SessionRegistration(guide, summary, cloud, guide_mesh, skin, T_world, warnings)


def process(dataset: str | Path, mri_dir: str | Path, out: str | Path,
            config: PipelineConfig | None = None, *, show_progress: bool = True) -> dict:
    """Run the pipeline on ``dataset`` with the MRI in ``mri_dir``; write the results into ``out``.

    Everything that can be checked is checked before the work starts: the settings, the output
    folder (never an existing folder that is not a previous ``process`` output, never inside or
    around an input), ``session.json`` (layout, calibration, protocol), the planning files, and
    every frame's tracking (:func:`~lpguide.integrity.check_dataset_tracking`): frames that fail
    are left out of the registration and withheld from guidance, with the reason. The summary
    (returned, and ``registration.json``) lists every warning; ``warnings`` is empty only for a
    clean dataset.

    The stages are :func:`prepare_session`, :func:`register_session` and one
    :meth:`DynamicGuidance.frame_markers` per dynamic frame, the same calls a live session makes
    (:mod:`lpguide.live`), so that a recorded live session processed here gets its statuses again.
    """
    config = config or PipelineConfig()
    out = check_output_dir(out, "results", inputs=[dataset, mri_dir])
    prep = prepare_session(dataset, config)
    planning_paths(mri_dir)
    ds, ds_world, calib = prep.ds, prep.ds_world, prep.calib
    probe_idx, ref_idx, dyn_rows = prep.probe_idx, prep.ref_idx, prep.dyn_rows
    with atomic_output_dir(out, "results", inputs=[dataset, mri_dir]) as tmp:
        sr = register_session(prep, load_mri(mri_dir, config.mri_contrast), config)
        guide, warnings = sr.guide, sr.warnings
        n = len(dyn_rows)
        log = _FrameLog(tmp, n, calib.image_size_px[0], calib.image_size_px[1], prep.reference is not None)
        it = progress(range(n), desc="dynamic frames", unit="frame") if show_progress else range(n)
        for j in it:
            i = dyn_rows[j]
            img = bmode_image(ds, i, prep.layout, calib.image_size_px)
            f = guide.frame_markers(img, ds_world.positions_mm[i, probe_idx], ds.occluded[i],
                                    float(ds.image_time_s[i]),
                                    float(ds.pose_time_s[i]) if ds.has_pose[i] else None,
                                    reference_mm=ds_world.positions_mm[i, ref_idx] if ref_idx else None,
                                    reference_occluded=ds_world.occluded[i, ref_idx] if ref_idx else None)
            log.add(j, i, f)
        withheld = _withheld_summary(log.status, log.reasons)
        stretch = _stretch_summary(log.checks, config.error_model)  # the tissue's speed of sound, measured
        if stretch is not None and (warning := stretch.pop("warning")):
            warnings.append(warning)

        save_pcd(sr.cloud, tmp / "us_cloud.pcd")  # in the frame of reference_T_mri when there is one
        # the bone the guidance drew with, and the skin (the folder is written whole: no fsync)
        write_stl(sr.guide_mesh, tmp / "mri_bone.stl", fsync=False)
        write_stl(sr.skin, tmp / "mri_skin.stl", fsync=False)
        (tmp / "safe_regions.json").write_text(
            dumps_json({k: r.summary() for k, r in guide.regions.items()}))
        save_regions(guide.regions, tmp / "safe_regions.npz")  # exact, for scoring and replays
        summary = {
            # relative to this folder, so that a run stays readable when moved as a whole
            "dataset": os.path.relpath(Path(dataset).resolve(), out),
            "mri": os.path.relpath(Path(mri_dir).resolve(), out), "config": config.to_dict(),
            **sr.summary,
            "n_frames_dynamic": n, "n_frames_updated": int(log.updated.sum()),
            "n_frames_withheld": int((log.status != "valid").sum()), "withheld_by_reason": withheld,
            "depth_stretch": stretch, "warnings": warnings,
        }
        (tmp / "registration.json").write_text(dumps_json(summary))
        log.save(tmp / "estimates.npz", dynamic_rows=np.array(dyn_rows, int),
                 registration_rows=np.array(prep.reg_rows, int), world_T_mri_registration=sr.world_T_mri,
                 eroded=np.array(config.error_model.erode), levels=np.array(guide.levels, dtype=str))
    return summary
