"""The guidance pipeline on a recorded dataset (rig, replay or twin alike).

Stages, each from its own module:

1. MRI: bone surface segmented from the DICOM series (:mod:`lpguide.mri.segment`) and the
   landmarks marked on it (``landmarks.json`` beside the series, mri frame).
2. Registration sweep: bone edges in every registration frame (:mod:`lpguide.imaging`), placed in
   ``world`` through the calibration chain (:mod:`lpguide.pointcloud`); the landmark captures give
   one point per level (the centroid of that frame's bone points); :func:`lpguide.registration.register`
   turns cloud + landmarks into ``world_T_mri``.
3. Dynamic frames (:class:`DynamicGuidance`, one call per frame): each frame's edges refine
   ``world_T_mri`` (:mod:`lpguide.registration.local`). ``in-plane`` is the thesis' Algorithm 1
   (in the image plane, carried from frame to frame); ``6dof`` (default) keeps the estimate with
   a filter over a window of frames in all six degrees of freedom (following patient motion)
   and refines each frame's view of it in its image plane without carrying that on.
4. Guidance (the thesis' Algorithm 2, :mod:`lpguide.guidance`): the safe insertion regions,
   computed once from the MRI's bone and skin, are cut by each frame's image plane and drawn over
   it, only while the trust gate says the registration holds; otherwise the frame is marked
   plainly as not registered.

Outputs in ``out``: ``us_cloud.pcd``, ``mri_bone.stl``, ``mri_skin.stl``, ``registration.json``,
``safe_regions.json``, ``overlay/NNNNNN.png`` and ``estimates.npz`` (per dynamic frame:
``world_T_mri_before`` / ``_tracked`` / ``_after`` = the maintained estimate as the frame
arrived / after it / what the frame's guidance used, detected edge rows, gate status and reason,
the drawn region mask, milliseconds in all and per stage). Nothing
here reads the twin's truth; :mod:`lpguide.evaluation` scores the outputs against it.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from lpguide.calibration import world_T_image
from lpguide.dataset import open_dataset
from lpguide.errors import InputError
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import invert
from lpguide.guidance.safe_region import (
    GuidanceGate,
    draw_overlay,
    precompute_safe_regions,
    project_regions,
)
from lpguide.imaging.edges import detect_edges
from lpguide.io_utils import atomic_output_dir, to_jsonable
from lpguide.landmarks import Landmarks
from lpguide.pointcloud import (
    accumulate,
    bmode_image,
    frame_edges,
    save_pcd,
    session_calibration,
    session_layout,
)
from lpguide.progress import progress
from lpguide.registration import register
from lpguide.registration.local import Local6DofTracker, local_update
from lpguide.registration.register import posterior_visible_cloud


@dataclass
class PipelineConfig:
    """Pipeline settings (the scenario's ``pipeline`` section maps onto these)."""

    edge_method: str = "dp"
    registration: str = "robust"  # thesis | robust | landmark-free
    local_optimisation: str = "6dof"  # off | in-plane (thesis Algorithm 1) | 6dof (windowed filter)


def skin_surface_mesh(vol, step: int = 3) -> trimesh.Trimesh:
    """The body surface (air/tissue boundary) of an MRI volume, mri frame mm.

    Otsu's threshold between air and everything else on an in-plane subsampled copy, inner
    cavities (CSF reads dark) filled, the largest component kept, marching cubes at that level.
    """
    from scipy import ndimage
    from skimage.filters import threshold_otsu
    from skimage.measure import marching_cubes

    a = vol.array[:, ::step, ::step]
    thr = float(threshold_otsu(a[::2, ::2, ::2]))
    body = ndimage.binary_fill_holes(a > thr)
    lab, n = ndimage.label(body)
    if n == 0:
        raise InputError("MRI", "no body found above the air threshold")
    body = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    field = ndimage.gaussian_filter(np.pad(body.astype(np.float32), 1), 1.0)
    verts, faces, _, _ = marching_cubes(field, level=0.5)
    kji = verts - 1.0
    ijk = np.stack([kji[:, 2] * step, kji[:, 1] * step, kji[:, 0]], axis=1)
    xyz = vol.voxel_to_mri(ijk)
    return trimesh.Trimesh(xyz, faces[:, ::-1], process=True)


def load_mri(mri_dir: str | Path) -> tuple[trimesh.Trimesh, trimesh.Trimesh, Landmarks, dict]:
    """Bone and skin surfaces and landmarks from a folder with ``mri/`` (DICOM) + ``landmarks.json``.

    ``mri_dir`` may also be the DICOM folder itself, with ``landmarks.json`` in its parent.
    """
    from lpguide.mri.dicom_io import read_dicom_series
    from lpguide.mri.segment import bone_surface_mesh, bone_threshold_auto

    mri_dir = Path(mri_dir)
    series = mri_dir / "mri" if (mri_dir / "mri").is_dir() else mri_dir
    lm_path = next((p for p in (mri_dir / "landmarks.json", series.parent / "landmarks.json") if p.is_file()), None)
    if lm_path is None:
        raise InputError(mri_dir, "no landmarks.json beside the MRI series (the planning landmarks are needed)")
    t0 = time.perf_counter()
    vol = read_dicom_series(series)
    thr = bone_threshold_auto(vol)
    mesh = bone_surface_mesh(vol, threshold=thr)
    skin = skin_surface_mesh(vol)
    info = {"threshold": thr, "segment_s": round(time.perf_counter() - t0, 2), "faces": len(mesh.faces)}
    return mesh, skin, Landmarks.load(lm_path), info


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


class DynamicGuidance:
    """Per-frame work of the dynamic phase (the thesis' Algorithms 1 and 2), one frame at a time.

    Built once after the registration; :meth:`frame` takes a B-mode image with its tracked
    markers and returns the edges, the refined ``world_T_mri``, the trust decision and the
    overlay. :func:`process` runs it over a dataset; a live loop or a benchmark can call it on
    frames as they come.

    Parameters
    ----------
    world_T_mri, fitness, rmse_mm : the registration and its quality.
    bone, skin : the MRI bone and skin surfaces (mri frame).
    targets : level -> interspinous target (mri mm).
    calib : the probe calibration (markers -> probetip -> image).
    config : the pipeline settings (edge method, local optimisation mode).
    registration_frames : frames in the registration sweep (sets the 6-DoF filter's prior).
    """

    def __init__(self, world_T_mri: np.ndarray, fitness: float, rmse_mm: float,
                 bone: trimesh.Trimesh, skin: trimesh.Trimesh, targets: dict, calib,
                 config: PipelineConfig, *, registration_frames: int | None = None):
        if config.local_optimisation not in ("off", "in-plane", "6dof"):
            raise ValueError(f"unknown local optimisation {config.local_optimisation!r}; "
                             "choose off, in-plane or 6dof")
        self.config, self.calib = config, calib
        self.fitness, self.rmse_mm = float(fitness), float(rmse_mm)
        self.bone = MeshScene(bone)
        self.regions = precompute_safe_regions(self.bone, MeshScene(skin), targets) if targets else {}
        self.gate = GuidanceGate(ref_points_mri=np.array(list(targets.values())) if targets else None)
        self.T = np.asarray(world_T_mri, float).copy()
        # load the compiled kernels now, so that the first live frame is not the slow one
        detect_edges(np.zeros((96, 48), np.uint8), calib.pixel_spacing_mm, method=config.edge_method)
        self.tracker = None
        if config.local_optimisation == "6dof":
            pivot = np.array(list(targets.values())).mean(0) if targets else bone.centroid
            # the surface the probe on the back can see (rocked by up to 25 deg), 0.5 mm apart
            pts, nrm = posterior_visible_cloud(bone, spacing_mm=0.5, tilts_deg=(-25.0, 25.0))
            self.tracker = Local6DofTracker(self.T, pts, nrm, pivot,
                                            registration_frames=registration_frames)

    def state(self) -> tuple:
        """A copy of everything :meth:`frame` changes (estimate, filter, gate), for :meth:`restore`."""
        tr = self.tracker
        tracker_state = None if tr is None else (tr.T.copy(), tr.P.copy(), list(tr.window),
                                                 tr.t_last, tr.rejections)
        return self.T.copy(), tracker_state, copy.deepcopy(self.gate)

    def restore(self, state: tuple) -> None:
        """Go back to a :meth:`state` (e.g. to replay a frame with other settings)."""
        T, tracker_state, gate = state
        self.T, self.gate = T.copy(), copy.deepcopy(gate)
        if tracker_state is not None:
            tr = self.tracker
            tr.T, tr.P, tr.window, tr.t_last, tr.rejections = (
                tracker_state[0].copy(), tracker_state[1].copy(), list(tracker_state[2]),
                tracker_state[3], tracker_state[4])

    def frame(self, img: np.ndarray, world_T_image: np.ndarray | None, t_s: float) -> FrameGuidance:
        """One dynamic frame: ``img`` (H, W) gray B-mode, ``world_T_image`` its tracked pose
        (None when a marker is occluded: nothing is refined or drawn), ``t_s`` its time (s)."""
        cfg = self.config
        spacing = self.calib.pixel_spacing_mm
        t0 = time.perf_counter()
        res = detect_edges(img, spacing, method=cfg.edge_method)
        t1 = time.perf_counter()
        T_before = self.T
        T_frame = self.T
        updated = False
        wTi = world_T_image
        if cfg.local_optimisation != "off" and wTi is not None:
            if self.tracker is not None:
                # the maintained estimate follows the patient (6 DoF, filtered over a window of
                # frames); this frame's view of it is then refined in its image plane, which
                # absorbs the frame's own tracking error, and is not carried on
                lr6 = self.tracker.update(t_s, wTi, res.points_uv, spacing)
                self.T = self.tracker.T
                lr = local_update(self.T, wTi, res.points_uv, self.bone, spacing, img.shape)
                T_frame = lr.world_T_mri
                updated = lr6.updated or lr.updated
            else:  # the thesis' Algorithm 1: the in-plane step is carried from frame to frame
                lr = local_update(self.T, wTi, res.points_uv, self.bone, spacing, img.shape)
                self.T = T_frame = lr.world_T_mri
                updated = lr.updated
        t2 = time.perf_counter()
        # guidance (Algorithm 2): the safe regions in this image plane, only when trusted
        lost = ("local refinement lost the registration (updates rejected)"
                if self.tracker is not None and self.tracker.lost else "")
        st, why = self.gate.update(t_s, None if wTi is None else T_frame, self.fitness,
                                   self.rmse_mm, len(res.points_uv) > 0, lost)
        masks, paths = {}, {}
        if st == "valid":
            masks, paths = project_regions(self.regions, invert(T_frame) @ wTi, spacing, img.shape)
        overlay = draw_overlay(img, masks, paths, st, why)
        t3 = time.perf_counter()
        return FrameGuidance(res.rows, T_before, self.T, T_frame, updated, st, why, masks, paths,
                             overlay, (t3 - t0) * 1e3,
                             {"edges": (t1 - t0) * 1e3, "local": (t2 - t1) * 1e3,
                              "guidance": (t3 - t2) * 1e3})


def process(dataset: str | Path, mri_dir: str | Path, out: str | Path,
            config: PipelineConfig | None = None, *, show_progress: bool = True) -> dict:
    """Run the pipeline on ``dataset`` with the MRI in ``mri_dir``; write the results into ``out``."""
    config = config or PipelineConfig()
    ds = open_dataset(dataset)
    layout = session_layout(ds)
    calib = session_calibration(ds)
    if config.local_optimisation not in ("off", "in-plane", "6dof"):
        raise ValueError(f"unknown local optimisation {config.local_optimisation!r}; "
                         "choose off, in-plane or 6dof")
    protocol = ds.session.get("protocol") or {}
    phase = protocol.get("phase") or ["registration"] * len(ds)
    if len(phase) != len(ds):
        raise InputError(ds.path / "session.json", f"protocol.phase has {len(phase)} entries for {len(ds)} frames")
    reg_rows = [i for i in range(len(ds)) if phase[i] == "registration"]
    dyn_rows = [i for i in range(len(ds)) if phase[i] == "dynamic"]
    if not reg_rows:
        raise InputError(ds.path / "session.json", "no registration frames: nothing to register the MRI to")

    mesh, skin, landmarks, mri_info = load_mri(mri_dir)

    def detector(img, sp):
        return detect_edges(img, sp, method=config.edge_method).points_uv

    t0 = time.perf_counter()
    edges = frame_edges(ds, reg_rows, detector)
    cloud = accumulate(edges)
    by_row = {e.index: e for e in edges}
    us_landmarks = {}
    for level, rows in (protocol.get("landmark_frames") or {}).items():
        pts = [by_row[r].points_world for r in rows if r in by_row and len(by_row[r].points_world)]
        if pts:
            us_landmarks[level] = np.vstack(pts).mean(axis=0)
    if len(cloud) < 50:
        raise InputError(ds.path, f"only {len(cloud)} bone points found in the registration sweep")
    t_edges = time.perf_counter() - t0
    mri_lm = landmarks.alignment_centres
    reg = register(cloud, mesh, us_landmarks or None, mri_lm if us_landmarks else None, variant=config.registration)
    t_reg = time.perf_counter() - t0

    guide = DynamicGuidance(reg.world_T_mri, reg.fitness, reg.inlier_rmse_mm, mesh, skin,
                            landmarks.interspinous_targets, calib, config,
                            registration_frames=len(reg_rows))
    n = len(dyn_rows)
    before = np.full((n, 4, 4), np.nan)
    after = np.full((n, 4, 4), np.nan)
    tracked = np.full((n, 4, 4), np.nan)
    rows_est = np.full((n, calib.image_size_px[0]), np.nan)
    frame_ms = np.full(n, np.nan)
    stage_ms = {k: np.full(n, np.nan) for k in ("edges", "local", "guidance")}
    updated = np.zeros(n, bool)
    status = np.zeros(n, dtype="U8")
    reasons: list[str] = []
    drawn = np.zeros((n, calib.image_size_px[1], calib.image_size_px[0]), bool)
    overlays = []
    it = progress(range(n), desc="dynamic frames", unit="frame") if show_progress else range(n)
    for j in it:
        i = dyn_rows[j]
        img = bmode_image(ds, i, layout)
        wTi = None if ds.occluded[i].any() else world_T_image(ds.positions_mm[i], calib)
        f = guide.frame(img, wTi, float(ds.image_time_s[i]))
        rows_est[j] = f.edge_rows
        before[j], tracked[j], after[j] = f.world_T_mri_before, f.world_T_mri_tracked, f.world_T_mri_frame
        updated[j], status[j] = f.updated, f.status
        reasons.append(f.reason)
        for m in f.masks.values():
            drawn[j] |= m
        overlays.append(f.overlay)
        frame_ms[j] = f.ms
        for k, v in f.stage_ms.items():
            stage_ms[k][j] = v
    regions = guide.regions

    out = Path(out)
    with atomic_output_dir(out) as tmp:
        save_pcd(cloud, tmp / "us_cloud.pcd")
        mesh.export(tmp / "mri_bone.stl")
        skin.export(tmp / "mri_skin.stl")
        (tmp / "overlay").mkdir()
        for j, img in enumerate(overlays):
            cv2.imwrite(str(tmp / "overlay" / f"{dyn_rows[j]:06d}.png"), img)
        (tmp / "safe_regions.json").write_text(json.dumps({k: r.summary() for k, r in regions.items()},
                                                          indent=2, default=to_jsonable) + "\n")
        summary = {
            "dataset": str(ds.path), "mri": str(mri_dir), "config": asdict(config),
            "world_T_mri": reg.world_T_mri, "fitness": reg.fitness, "inlier_rmse_mm": reg.inlier_rmse_mm,
            "registration_method": reg.method, "registration_s": round(t_reg, 3), "edges_s": round(t_edges, 3),
            "n_cloud_points": len(cloud), "landmarks_captured": sorted(us_landmarks),
            "n_frames_registration": len(reg_rows), "n_frames_dynamic": n,
            "n_frames_updated": int(updated.sum()), "mri_segmentation": mri_info,
            "n_frames_withheld": int((status != "valid").sum()),
        }
        (tmp / "registration.json").write_text(json.dumps(summary, indent=2, default=to_jsonable) + "\n")
        np.savez_compressed(tmp / "estimates.npz", dynamic_rows=np.array(dyn_rows, int),
                            registration_rows=np.array(reg_rows, int), world_T_mri_registration=reg.world_T_mri,
                            world_T_mri_before=before, world_T_mri_after=after,
                            world_T_mri_tracked=tracked, edge_rows=rows_est,
                            frame_ms=frame_ms, **{f"frame_ms_{k}": v for k, v in stage_ms.items()},
                            updated=updated, status=status,
                            reasons=np.array(reasons, dtype="U120"), drawn_mask=np.packbits(drawn, axis=-1))
    return summary
