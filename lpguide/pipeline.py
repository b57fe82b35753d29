"""The guidance pipeline on a recorded dataset (rig, replay or twin alike).

Stages, each from its own module:

1. MRI: bone surface segmented from the DICOM series (:mod:`lpguide.mri.segment`) and the
   landmarks marked on it (``landmarks.json`` beside the series, mri frame).
2. Registration sweep: bone edges in every registration frame (:mod:`lpguide.imaging`), placed in
   ``world`` through the calibration chain (:mod:`lpguide.pointcloud`); the landmark captures give
   one point per level (the centroid of that frame's bone points); :func:`lpguide.registration.register`
   turns cloud + landmarks into ``world_T_mri``.
3. Dynamic frames: each frame's edges refine ``world_T_mri`` in the image plane
   (:mod:`lpguide.registration.local`, the thesis' Algorithm 1), carried from frame to frame.
4. Guidance (the thesis' Algorithm 2, :mod:`lpguide.guidance`): the safe insertion regions,
   computed once from the MRI's bone and skin, are cut by each frame's image plane and drawn over
   it, only while the trust gate says the registration holds; otherwise the frame is marked
   plainly as not registered.

Outputs in ``out``: ``us_cloud.pcd``, ``mri_bone.stl``, ``mri_skin.stl``, ``registration.json``,
``safe_regions.json``, ``overlay/NNNNNN.png`` and ``estimates.npz`` (per dynamic frame:
``world_T_mri`` before and after the local step, detected edge rows, gate status and reason,
the drawn region mask, milliseconds). Nothing
here reads the twin's truth; :mod:`lpguide.evaluation` scores the outputs against it.
"""

from __future__ import annotations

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
from lpguide.registration.local import local_update


@dataclass
class PipelineConfig:
    """Pipeline settings (the scenario's ``pipeline`` section maps onto these)."""

    edge_method: str = "dp"
    registration: str = "robust"  # thesis | robust | landmark-free
    local_optimisation: str = "in-plane"  # off | in-plane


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


def process(dataset: str | Path, mri_dir: str | Path, out: str | Path,
            config: PipelineConfig | None = None, *, show_progress: bool = True) -> dict:
    """Run the pipeline on ``dataset`` with the MRI in ``mri_dir``; write the results into ``out``."""
    config = config or PipelineConfig()
    ds = open_dataset(dataset)
    layout = session_layout(ds)
    calib = session_calibration(ds)
    spacing = calib.pixel_spacing_mm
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

    bone = MeshScene(mesh)
    targets = landmarks.interspinous_targets
    regions = precompute_safe_regions(bone, MeshScene(skin), targets) if targets else {}
    gate = GuidanceGate(ref_points_mri=np.array(list(targets.values())) if targets else None)
    T = reg.world_T_mri.copy()
    n = len(dyn_rows)
    before = np.full((n, 4, 4), np.nan)
    after = np.full((n, 4, 4), np.nan)
    rows_est = np.full((n, calib.image_size_px[0]), np.nan)
    frame_ms = np.full(n, np.nan)
    updated = np.zeros(n, bool)
    status = np.zeros(n, dtype="U8")
    reasons: list[str] = []
    drawn = np.zeros((n, calib.image_size_px[1], calib.image_size_px[0]), bool)
    overlays = []
    it = progress(range(n), desc="dynamic frames", unit="frame") if show_progress else range(n)
    for j in it:
        i = dyn_rows[j]
        img = bmode_image(ds, i, layout)
        t1 = time.perf_counter()
        res = detect_edges(img, spacing, method=config.edge_method)
        rows_est[j] = res.rows
        before[j] = T
        if config.local_optimisation != "off" and not ds.occluded[i].any():
            wTi = world_T_image(ds.positions_mm[i], calib)
            lr = local_update(T, wTi, res.points_uv, bone, spacing, img.shape)
            T = lr.world_T_mri
            updated[j] = lr.updated
        after[j] = T
        # guidance (Algorithm 2): the safe regions in this image plane, only when trusted
        st, why = gate.update(float(ds.image_time_s[i]), None if ds.occluded[i].any() else T,
                              reg.fitness, reg.inlier_rmse_mm, len(res.points_uv) > 0)
        masks, paths = ({}, {})
        if st == "valid":
            wTi = world_T_image(ds.positions_mm[i], calib)
            masks, paths = project_regions(regions, invert(T) @ wTi, spacing, img.shape)
            for m in masks.values():
                drawn[j] |= m
        overlays.append(draw_overlay(img, masks, paths, st, why))
        status[j] = st
        reasons.append(why)
        frame_ms[j] = (time.perf_counter() - t1) * 1e3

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
                            world_T_mri_before=before, world_T_mri_after=after, edge_rows=rows_est,
                            frame_ms=frame_ms, updated=updated, status=status,
                            reasons=np.array(reasons, dtype="U120"), drawn_mask=np.packbits(drawn, axis=-1))
    return summary
