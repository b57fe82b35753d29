"""Make the pictures in docs/: the phantoms, and the MRI with its segmented bone surface.

    .venv/bin/python docs/make_figures.py

    .venv/bin/python docs/make_figures.py kyoto-shapes   # only docs/kyoto_shapes.jpg

Writes docs/phantoms.png, docs/mri_segmentation.jpg and docs/kyoto_shapes.jpg (small pictures,
committed).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import trimesh

from lpguide.mri.dicom_io import read_dicom_series
from lpguide.mri.segment import bone_surface_mesh
from lpguide.viz.scene3d import render_meshes
from sim.mri import mri_series_cached
from sim.phantom.library import NAMED, build_phantom

DOCS = Path(__file__).resolve().parent
BONE, SAC, SKIN = (0.93, 0.90, 0.80, 1.0), (0.25, 0.45, 1.0, 1.0), (0.95, 0.65, 0.55, 0.22)


def _label(img: np.ndarray, text: str, color=(20, 20, 20)) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (10, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.7, color, 2, cv2.LINE_AA)
    return img


def phantoms_figure(out: Path) -> None:
    """Posterior and lateral views of every named phantom, with targets (red) and tips (orange)."""
    cols = []
    for name in NAMED:
        p = build_phantom(name)
        pts = [(np.array(list(p.landmarks.interspinous_targets.values())), (1, 0, 0, 1), 2.5),
               (np.array(list(p.landmarks.spinous_tips.values())), (1, 0.55, 0, 1), 2.0)]
        parts = [(m, BONE) for m in p.bones.values()] + [(p.dural_sac, SAC)]
        post = render_meshes(parts + [(p.skin, SKIN)], view_dir=(0, 1, 0), points=pts, size=(240, 420))
        lat = render_meshes(parts, view_dir=(1, 0, 0), points=pts, size=(240, 420))
        cols.append(np.vstack([_label(post, f"{name}: posterior"), _label(lat, "left lateral")]))
    cv2.imwrite(str(out), np.hstack(cols)[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])


def _contour_px(mesh: trimesh.Trimesh, origin, normal, to_px) -> list[np.ndarray]:
    sec = mesh.section(plane_origin=origin, plane_normal=normal)
    return [] if sec is None else [to_px(np.asarray(e)) for e in sec.discrete]


def mri_figure(out: Path, name: str = "kyoto-lp2a") -> None:
    """Mid-sagittal and axial MRI slices with the true (green) and segmented (red) bone outlines."""
    p = build_phantom(name)
    with tempfile.TemporaryDirectory() as scratch:  # used only with the cache off
        vol = read_dicom_series(mri_series_cached(p, progress=False, scratch=Path(scratch) / "mri"))
    seg = bone_surface_mesh(vol)
    truth = p.bone_mesh()
    si, sj, sk = vol.spacing
    lo, hi = np.percentile(vol.array[:: 8, :: 8, :: 8], [0.5, 99.5])

    def gray(a):
        return cv2.cvtColor(np.clip((a - lo) / (hi - lo) * 255, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)

    # mid-sagittal: voxel column i at x = 0, image rows = superior (k descending), cols = j (posterior right)
    i_mid = int(round(vol.mri_to_voxel(np.array([0.0, 0.0, 0.0]))[0]))
    sag = vol.array[::-1, :, i_mid]
    up = sk / sj
    sag = cv2.resize(gray(sag), (sag.shape[1], int(sag.shape[0] * up)), interpolation=cv2.INTER_LINEAR)
    nk = vol.array.shape[0]

    def sag_px(P):
        ijk = vol.mri_to_voxel(P)
        return np.stack([ijk[:, 1], (nk - 1 - ijk[:, 2]) * up], 1).astype(np.int32)

    x0 = vol.voxel_to_mri(np.array([i_mid, 0, 0]))
    for m, col in [(truth, (0, 200, 0)), (seg, (0, 0, 255))]:
        for c in _contour_px(m, x0, [1, 0, 0], sag_px):
            cv2.polylines(sag, [c], False, col, 1, cv2.LINE_AA)
    # axial through the L3/L4 target
    tgt = p.landmarks.interspinous_targets.get("L3/L4", next(iter(p.landmarks.interspinous_targets.values())))
    k = int(round(vol.mri_to_voxel(tgt[None])[0, 2]))
    ax = gray(vol.array[k])
    z = vol.voxel_to_mri(np.array([0, 0, k]))

    def ax_px(P):
        ijk = vol.mri_to_voxel(P)
        return np.stack([ijk[:, 0], ijk[:, 1]], 1).astype(np.int32)

    for m, col in [(truth, (0, 200, 0)), (seg, (0, 0, 255))]:
        for c in _contour_px(m, z, [0, 0, 1], ax_px):
            cv2.polylines(ax, [c], False, col, 1, cv2.LINE_AA)
    h = 700
    sag = cv2.resize(sag, (int(sag.shape[1] * h / sag.shape[0]), h))
    ax = cv2.resize(ax, (int(ax.shape[1] * h / ax.shape[0]), h))
    white = (255, 255, 255)
    img = np.hstack([_label(sag, "mid-sagittal", white), _label(ax, "axial at L3/L4", white)])
    cv2.putText(img, "green: true bone   red: segmented from DICOM", (10, h - 14),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_JPEG_QUALITY, 85])


def kyoto_shapes_figure(out: Path) -> None:
    """kyoto-lp2a's two vertebra shapes side by side: the procedural model and the real Visible
    Human vertebrae fitted to it (nominal and seed 3), posterior and lateral, and the twin's
    sagittal and transverse frames over each (ideal appearance, depth 5 in, gain 60)."""
    from experiments.bench.realism import _frame_picture
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over

    rows = []
    for vert, seed in (("procedural", None), ("visible-human", None), ("visible-human", 3)):
        p = build_phantom("kyoto-lp2a", seed=seed, overrides={"vertebrae": vert})
        pts = [(np.array(list(p.landmarks.interspinous_targets.values())), (1, 0, 0, 1), 2.5),
               (np.array(list(p.landmarks.spinous_tips.values())), (1, 0.55, 0, 1), 2.0)]
        parts = [(m, BONE) for m in p.bones.values()] + [(p.dural_sac, SAC)]
        post = render_meshes(parts, view_dir=(0, 1, 0), points=pts, size=(240, 420))
        lat = render_meshes(parts, view_dir=(1, 0, 0), points=pts, size=(240, 420))
        sim = UltrasoundSimulator(p, UltrasoundParams(seed=0))
        us = []
        for where, how in (("L3/L4", "vertical"), ("L3", "horizontal")):
            f = sim.simulate(probe_pose_over(p, where, how))
            pic = _frame_picture(f.bmode, f.pixel_spacing_mm, 0.2, f"{how} over {where}")
            us.append(cv2.resize(pic, (int(pic.shape[1] * 420 / pic.shape[0]), 420))[..., ::-1])
        name = f"{vert}" + ("" if seed is None else f", seed {seed}")
        rows.append(np.hstack([_label(post, name), _label(lat, "left lateral")] + us))
    w = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    cv2.imwrite(str(out), np.vstack(rows)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])


def main() -> int:
    if sys.argv[1:] == ["kyoto-shapes"]:
        kyoto_shapes_figure(DOCS / "kyoto_shapes.jpg")
        print(f"written {DOCS / 'kyoto_shapes.jpg'}")
        return 0
    phantoms_figure(DOCS / "phantoms.png")
    mri_figure(DOCS / "mri_segmentation.jpg")
    kyoto_shapes_figure(DOCS / "kyoto_shapes.jpg")
    print(f"written {DOCS / 'phantoms.png'}, {DOCS / 'mri_segmentation.jpg'} and {DOCS / 'kyoto_shapes.jpg'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
