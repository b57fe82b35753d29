"""Bone segmentation of a T1-weighted MRI: threshold, island removal, sub-voxel surface, point cloud.

On T1 the vertebrae's fatty marrow is brighter than the surrounding soft tissue, CSF is dark and
air is ~0. The bright class is found by a threshold between the soft-tissue and the bright
intensity (multi-Otsu and the histogram's modes). Where its surface is depends on the image
(:func:`bone_contrast` measures which, from the voxels just outside the bright class):

- ``bright``: the bone is bright up to its surface (a CT, the twin's ideal MRI): the surface is the
  iso-surface of the intensity (optionally lightly Gaussian-smoothed) at the threshold;
- ``cortex``: the bright class is the marrow, and the cortical bone around it is a signal void
  (a real T1-weighted MRI, the twin's ``mri.appearance: t1``): the surface is the outer boundary
  of that dark shell, where the intensity rises back to the soft tissue's. The iso-surface of the
  marrow would put it a cortex (about 1 mm) inside the bone.

Marching cubes interpolates the surface to sub-voxel accuracy. All outputs are in the ``mri``
frame (DICOM LPS, mm).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from skimage.filters import threshold_multiotsu
from skimage.measure import marching_cubes

from lpguide.errors import InputError, UsageError
from lpguide.io_utils import atomic_output_dir, check_output_dir, to_jsonable
from lpguide.mri.volume import Volume

__all__ = [
    "bone_threshold_auto",
    "segment_bone",
    "bone_surface_mesh",
    "mesh_to_point_cloud",
    "write_mesh_stl",
    "write_point_cloud_pcd",
    "segment_dicom_to_files",
    "segment_series",
    "skin_surface_mesh",
]

SEGMENT_VERSION = "segment-1"


def _subsample(array: np.ndarray, max_samples: int, seed: int = 0) -> np.ndarray:
    """At most ``max_samples`` voxel values drawn at random (seeded, with replacement)."""
    flat = array.reshape(-1)
    if flat.size <= max_samples:
        return np.asarray(flat, np.float64)
    idx = np.random.default_rng(seed).integers(0, flat.size, max_samples)
    return np.asarray(flat[idx], np.float64)


def _smoothed_mode(values: np.ndarray, lo: float, hi: float, nbins: int = 256) -> float:
    """Most frequent value in [lo, hi] (histogram lightly smoothed), in intensity units."""
    v = values[(values > lo) & (values <= hi)]
    if v.size == 0:
        return float("nan")
    hist, edges = np.histogram(v, bins=nbins, range=(lo, hi))
    hist = ndimage.gaussian_filter1d(hist.astype(float), 2.0)
    b = int(np.argmax(hist))
    return float((edges[b] + edges[b + 1]) / 2.0)


def bone_threshold_auto(volume: Volume, *, classes: int = 4, max_samples: int = 2_000_000) -> float:
    """Automatic intensity threshold between soft tissue and bone (T1: bone is the bright class).

    Method: on a seeded random subsample of at most ``max_samples`` voxels, multi-Otsu with ``classes``
    classes (air, CSF, soft tissue, bone) gives thresholds ``t_1 < ... < t_top``. The soft-tissue
    level is the histogram mode between ``t_1`` and ``t_top`` (soft tissue is the largest
    foreground class), the bone level the mode above ``t_top``; the threshold is their midpoint
    (the 50 % level of the soft-tissue/bone edge, where a partial-volume edge crosses the true
    surface). If the bone class is implausibly small (< 0.05 % of the samples), ``t_top`` itself
    is returned.

    Parameters
    ----------
    volume : the MRI (intensities in any unit).
    classes : number of multi-Otsu classes (>= 3).
    max_samples : subsample size.

    Returns
    -------
    The threshold, in the volume's intensity units.
    """
    return bone_levels(volume, classes=classes, max_samples=max_samples)["threshold"]


def _field(volume: Volume, smooth_sigma_mm: float) -> np.ndarray:
    """The intensity (float32, [k, j, i]), Gaussian-smoothed with ``smooth_sigma_mm`` (mm)."""
    a = np.asarray(volume.array, np.float32)
    if smooth_sigma_mm and smooth_sigma_mm > 0:
        sp = volume.spacing  # (i, j, k)
        sigma = (smooth_sigma_mm / sp[2], smooth_sigma_mm / sp[1], smooth_sigma_mm / sp[0])
        a = ndimage.gaussian_filter(a, sigma=sigma, mode="nearest")
    return a


def _kept_mask(field: np.ndarray, threshold: float, min_island_mm3: float,
               voxel_mm3: float) -> tuple[np.ndarray, int]:
    """Above-threshold voxels in 26-connected components of at least ``min_island_mm3``."""
    mask = field > threshold
    nz = [np.flatnonzero(mask.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    if nz[0].size == 0:
        return mask, 0
    crop = tuple(slice(int(z[0]), int(z[-1]) + 1) for z in nz)  # label only the occupied box
    labels, n = ndimage.label(mask[crop], structure=np.ones((3, 3, 3), bool))
    counts = np.bincount(labels.ravel())
    keep = counts * voxel_mm3 >= min_island_mm3
    keep[0] = False
    mask[crop] = keep[labels]
    return mask, int(n - np.count_nonzero(keep[1:]))


def segment_bone(
    volume: Volume,
    threshold: float | None = None,
    min_island_mm3: float = 100.0,
    smooth_sigma_mm: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Binary bone mask: (smoothed) intensity above the threshold, small islands removed.

    Parameters
    ----------
    volume : T1 MRI.
    threshold : intensity threshold; None -> :func:`bone_threshold_auto`.
    min_island_mm3 : connected components (26-connectivity) smaller than this (mm^3) are removed.
    smooth_sigma_mm : Gaussian smoothing (mm, isotropic in physical space) before thresholding.

    Returns
    -------
    (mask, threshold): bool array indexed ``[k, j, i]`` like ``volume.array``, and the threshold.
    """
    if threshold is None:
        threshold = bone_threshold_auto(volume)
    field = _field(volume, smooth_sigma_mm)
    mask, _ = _kept_mask(field, float(threshold), min_island_mm3, volume.voxel_volume_mm3)
    return mask, float(threshold)


#: Marrow pieces smaller than this (mm^3) are not taken as seeds of a bone (``contrast="cortex"``).
MARROW_SPECK_MM3 = 5.0

#: The bone contrasts :func:`bone_surface_mesh` knows (``contrast``).
CONTRASTS = ("auto", "bright", "cortex")
#: :func:`bone_contrast` below this: a cortex (-0.67 on the twin's T1 MRI, +0.2 on its ideal one)
CORTEX_BELOW = -0.2
#: how far past CORTEX_BELOW a measure must lie to contradict a contrast set by hand
CONTRAST_MARGIN = 0.2


def bone_levels(volume: Volume, *, classes: int = 4, max_samples: int = 2_000_000) -> dict:
    """The soft tissue's and the bright class's intensity levels and the threshold between them
    (the method of :func:`bone_threshold_auto`): ``{"soft", "bright", "threshold"}`` (``soft`` and
    ``bright`` NaN when the histogram has no clear mode there)."""
    if classes < 3:
        raise UsageError("bone_threshold_auto: classes must be >= 3")
    x = _subsample(volume.array, max_samples)
    x = x[np.isfinite(x)]
    if x.size < 100 or np.ptp(x) <= 0:
        raise InputError(volume.meta.get("folder", "volume"), "cannot threshold a constant image")
    hi = float(np.percentile(x, 99.99))
    x = np.minimum(x, hi)
    t = threshold_multiotsu(x, classes=classes, nbins=256)
    t1, top = float(t[0]), float(t[-1])
    soft = _smoothed_mode(x, t1, top)
    bright = _smoothed_mode(x, top, hi)
    if np.count_nonzero(x > top) < 5e-4 * x.size:
        threshold = top
    elif not (np.isfinite(soft) and np.isfinite(bright)) or bright <= soft:
        threshold = top
    else:
        threshold = float((soft + bright) / 2.0)
    return {"soft": soft, "bright": bright, "threshold": threshold}


def _crop_box(mask: np.ndarray, margin: tuple[int, int, int]) -> tuple[slice, ...]:
    nz = [np.flatnonzero(mask.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    return tuple(slice(max(0, int(z[0]) - m), min(n, int(z[-1]) + m + 1))
                 for z, n, m in zip(nz, mask.shape, margin, strict=True))


def _dilate_mm(mask: np.ndarray, spacing_kji, r_mm: float) -> np.ndarray:
    """``mask`` grown by a ball of ``r_mm`` (an ellipsoid in voxels), slice by slice: each slice
    ORs its neighbours within ``r_mm`` along k, each dilated by the ball's section there (OpenCV,
    much faster than a 3D distance transform over a whole spine)."""
    hk, hj, hi = (float(x) for x in spacing_kji)
    m8 = mask.astype(np.uint8)
    out = np.zeros(mask.shape, bool)
    nk = mask.shape[0]
    for dk in range(-int(r_mm // hk), int(r_mm // hk) + 1):
        rr = math.sqrt(max(r_mm * r_mm - (dk * hk) ** 2, 0.0))
        ri, rj = int(rr // hi), int(rr // hj)
        yy, xx = np.mgrid[-rj:rj + 1, -ri:ri + 1]
        kernel = (((yy * hj) ** 2 + (xx * hi) ** 2) <= rr * rr + 1e-9).astype(np.uint8)
        src = slice(max(0, dk), nk + min(0, dk))
        dst = slice(max(0, -dk), nk + min(0, -dk))
        for a, b in zip(range(src.start, src.stop), range(dst.start, dst.stop), strict=True):
            if m8[a].any():
                out[b] |= cv2.dilate(m8[a], kernel).astype(bool)
    return out


def _dilate26(mask: np.ndarray) -> np.ndarray:
    """``mask`` grown by one voxel in all 26 directions."""
    k3 = np.ones((3, 3), np.uint8)
    d = np.stack([cv2.dilate(sl.astype(np.uint8), k3).astype(bool) if sl.any() else sl
                  for sl in mask])
    out = d.copy()
    out[1:] |= d[:-1]
    out[:-1] |= d[1:]
    return out


def _fill_small_holes_2d(mask: np.ndarray, spacing_kji, max_mm2: float) -> np.ndarray:
    """Each slice of ``mask`` with its cavities (4-connected background not reaching the slice's
    border) smaller than ``max_mm2`` filled."""
    if max_mm2 <= 0:
        return mask
    px = max(1, int(max_mm2 / (float(spacing_kji[1]) * float(spacing_kji[2]))))
    out = mask.copy()
    for k in range(mask.shape[0]):
        if not mask[k].any():
            continue
        _, lab, st, _ = cv2.connectedComponentsWithStats((~mask[k]).astype(np.uint8), connectivity=4)
        h, w = mask[k].shape
        x, y, bw, bh, area = st[:, 0], st[:, 1], st[:, 2], st[:, 3], st[:, 4]
        inner = (x > 0) & (y > 0) & (x + bw < w) & (y + bh < h) & (area <= px)
        inner[0] = False  # label 0: the mask itself
        if inner.any():
            out[k] |= inner[lab]
    return out


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every enclosed cavity (background not 6-connected to the array's border)
    filled."""
    labels, n = ndimage.label(~mask)
    border = np.unique(np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(),
                                       labels[:, :, [0, -1]].ravel()]))
    outside = np.zeros(n + 1, bool)
    outside[border] = True
    return mask | ~outside[labels]


def bone_contrast(field: np.ndarray, kept: np.ndarray, spacing_kji, soft: float,
                  bright: float) -> tuple[str, float]:
    """How the bone meets the soft tissue: ``"bright"`` (bone brighter than soft tissue up to
    its surface: CT, or an MRI whose bone is bright throughout) or ``"cortex"`` (the bright class
    is marrow inside a dark shell, the cortical bone of a real T1-weighted MRI).

    Measured, not assumed: the median intensity of the voxels 0.3-1.2 mm outside the bright class,
    as a fraction of the way from the soft tissue's level to the bright one. Past a bright surface
    it is positive (the partial volume of the bright class: +0.2 on the twin's ideal MRI); past
    marrow it is the cortex, darker than the soft tissue (-0.8 on its T1 MRI with a 1 mm cortex).
    ``"cortex"`` below :data:`CORTEX_BELOW`. Returns the contrast and that fraction."""
    if not kept.any() or not (np.isfinite(soft) and np.isfinite(bright)) or bright <= soft:
        return "bright", float("nan")
    crop = _crop_box(kept, (3, 6, 6))
    m = kept[crop]
    ring = _dilate_mm(m, spacing_kji, 1.2) & ~_dilate_mm(m, spacing_kji, 0.3)
    if not ring.any():
        return "bright", float("nan")
    frac = (float(np.median(field[crop][ring])) - soft) / (bright - soft)
    return ("cortex" if frac < CORTEX_BELOW else "bright"), frac


def contrast_contradiction(contrast: str, measure: float | None, source: str,
                           margin: float = CONTRAST_MARGIN) -> str:
    """A one-line problem when the bone was segmented with a contrast set by hand (``source`` not
    ``"measured"``) that its own measure (:func:`bone_contrast`) clearly contradicts: ``bright``
    on a bone measured more than ``margin`` below :data:`CORTEX_BELOW` (a dark cortex around
    bright marrow: the surface found is the marrow's, inside the bone) or ``cortex`` on one
    measured more than ``margin`` above it; else ``""``. Within the margin the measure does not
    decide, and a setting is taken as the user's knowledge."""
    if source == "measured" or measure is None or not np.isfinite(measure):
        return ""
    if contrast == "bright" and measure < CORTEX_BELOW - margin:
        return (f"the MRI was segmented as bright bone (pipeline.mri_contrast bright), but its bone "
                f"measures as a dark cortex around bright marrow ({measure:+.2f}; a cortex below "
                f"{CORTEX_BELOW:+.1f}): the surface found is the marrow's, inside the bone; segment "
                "with mri_contrast auto or cortex")
    if contrast == "cortex" and measure > CORTEX_BELOW + margin:
        return (f"the MRI was segmented as a cortex (pipeline.mri_contrast cortex), but its bone "
                f"measures as bright up to its surface ({measure:+.2f}; a cortex below "
                f"{CORTEX_BELOW:+.1f}); segment with mri_contrast auto or bright")
    return ""


def _cortex_field(field: np.ndarray, kept: np.ndarray, spacing_kji, soft: float,
                  max_mm: float, stats: dict, hole_mm2: float = 30.0) -> tuple[np.ndarray, np.ndarray, tuple[slice, ...]]:
    """The bone of a T1 MRI whose marrow (``kept``) sits in a dark cortical shell, as a field
    whose 0.5 level is the bone's outer surface.

    The shell: the voxels within ``max_mm`` of the marrow darker than ``t_c``, halfway between
    the soft tissue's level and the cortex's (the median of the voxels 0.3-1.2 mm outside the marrow
    that are darker than soft tissue), joined to the marrow, holes filled (the partial-volume
    voxels between marrow and cortex). The field is the cortex-ness ``clip((t_c - I) /
    (soft - cortex) + 1/2, 0, 1)`` at the bone's edge (so the level falls where the intensity
    crosses ``t_c``, interpolated between voxels), at least just above 1/2 inside the bone and
    just below it outside. A dark structure within ``max_mm`` of the marrow (CSF, a ligament) that
    touches the cortex is taken for bone, as a threshold-and-grow segmentation in an editor would.

    Returns the field and the bone mask on a crop, and the crop.
    """
    margin = tuple(int(math.ceil(max_mm / s)) + 2 for s in spacing_kji)
    crop = _crop_box(kept, margin)
    f, m = field[crop], kept[crop]
    ring = _dilate_mm(m, spacing_kji, max_mm) & ~m
    near = _dilate_mm(m, spacing_kji, 1.2) & ~_dilate_mm(m, spacing_kji, 0.3) & (f < soft)
    cortex = float(np.median(f[near])) if near.any() else float(np.percentile(f[ring], 5))
    t_c = 0.5 * (soft + cortex)
    shell = ring & (f < t_c)
    # a voxel next to both the marrow and the shell is their partial volume (a mixture of marrow
    # and cortex can read like soft tissue); soft tissue outside the bone never touches the
    # marrow as long as the cortex is at least a voxel thick
    shell |= ring & _dilate26(m) & _dilate26(shell)
    labels, _ = ndimage.label(m | shell, structure=np.ones((3, 3, 3), bool))
    joined = np.zeros(labels.max() + 1, bool)
    joined[np.unique(labels[m])] = True
    joined[0] = False
    bone = _fill_holes(joined[labels])
    # the partial-volume voxels between the marrow and its cortex look like soft tissue: in a
    # slice, a cavity of the mask smaller than ``hole_mm2`` is one of them (the spinal canal,
    # which a vertebra's ring also encloses in a slice, is ten times larger)
    bone = _fill_small_holes_2d(bone, spacing_kji, hole_mm2)
    c = np.clip((t_c - f) / max(soft - cortex, 1e-6) + 0.5, 0.0, 1.0).astype(np.float32)
    eps = np.float32(1e-3)
    out = np.where(bone, np.maximum(c, 0.5 + eps), np.where(ring, np.minimum(c, 0.5 - eps), 0.0))
    out[m] = 1.0
    stats.update({"cortex_level": cortex, "cortex_threshold": t_c,
                  "cortex_voxels": int(np.count_nonzero(bone & ~m))})
    return out.astype(np.float32), bone, crop


def bone_surface_mesh(
    volume: Volume,
    threshold: float | None = None,
    *,
    smooth_sigma_mm: float = 0.0,
    min_island_mm3: float = 100.0,
    stats: dict | None = None,
    contrast: str = "auto",
    cortex_max_mm: float = 2.0,
    mask_out: list | None = None,
) -> trimesh.Trimesh:
    """Bone surface (LPS mm) by marching cubes.

    ``contrast`` says where the surface is (``"auto"``: measured, :func:`bone_contrast`):

    - ``"bright"``: the iso-surface of the intensity at the threshold (the bone brighter than the
      soft tissue up to its surface: the ideal twin's MRI, a CT);
    - ``"cortex"``: the bright class is the marrow, wrapped in a dark cortical shell (a real
      T1-weighted MRI): the surface is the shell's outer boundary (:func:`_cortex_field`, at most
      ``cortex_max_mm`` outside the marrow).

    Components of the above-threshold region smaller than ``min_island_mm3`` are removed before
    meshing, the volume is padded so surfaces at the field-of-view border close, vertices (found
    at sub-voxel positions in ``(k, j, i)`` index space) are mapped through ``mri_T_voxel``, the
    winding is made consistent with outward normals, and surface components enclosing less than
    ``min_island_mm3`` are dropped.

    Parameters
    ----------
    volume : T1 MRI.
    threshold : intensity level; None -> :func:`bone_threshold_auto`.
    smooth_sigma_mm : Gaussian smoothing (mm) of the intensity before meshing (0 = none).
    min_island_mm3 : smallest kept bone piece (mm^3).
    stats : if a dict is given, it receives counts (islands removed, components), the threshold
        and the contrast used (with ``"cortex"``, the cortex's level and threshold).
    contrast : ``"auto"``, ``"bright"`` or ``"cortex"``.
    cortex_max_mm : how far outside the marrow the cortex may reach (``"cortex"``), mm.
    mask_out : if a list is given, it receives ``(mask, crop)``: the bone's voxels (``[k, j, i]``,
        the cortex included) on the crop of the volume (slices) the surface was made on.

    Returns
    -------
    Triangle mesh in the ``mri`` frame (mm), outward normals.
    """
    if contrast not in CONTRASTS:
        raise UsageError(f"bone contrast {contrast!r}: choose one of {list(CONTRASTS)}")
    info: dict = {}
    levels = None
    if threshold is None:
        levels = bone_levels(volume)
        threshold = levels["threshold"]
    threshold = float(threshold)
    field = _field(volume, smooth_sigma_mm)
    kept, n_removed = _kept_mask(field, threshold, min_island_mm3, volume.voxel_volume_mm3)
    if not kept.any():
        raise InputError(volume.meta.get("folder", "volume"),
                         f"no bone found above threshold {threshold:.4g}")
    sp = tuple(float(x) for x in volume.spacing[::-1])  # (k, j, i)
    # measured even when the contrast is set, so that a setting the image contradicts is seen
    # (:func:`contrast_contradiction`)
    levels = levels or bone_levels(volume)
    found, frac = bone_contrast(field, kept, sp, levels["soft"], levels["bright"])
    info["contrast_measure"] = frac
    if contrast == "auto":
        contrast = found
    info["contrast"] = contrast
    if contrast == "cortex":
        # a small bone's marrow is smaller than the bone: seed from every marrow piece bigger than
        # a speck, and leave the size limit to the bone with its cortex (the mesh's components)
        seeds, _ = _kept_mask(field, threshold, min(min_island_mm3, MARROW_SPECK_MM3),
                              volume.voxel_volume_mm3)
        src, kept_c, crop = _cortex_field(field, seeds, sp, levels["soft"], cortex_max_mm, info)
        del seeds
        level = 0.5
    else:
        crop = _crop_box(kept, (2, 2, 2))
        src, kept_c, level = field[crop], kept[crop], threshold
    del field, kept
    if mask_out is not None:
        mask_out.append((kept_c if contrast == "cortex" else kept_c & (src > level), crop))
    mesh, mstats = _mesh_at_level(src, kept_c, level, [c.start for c in crop], volume, min_island_mm3)
    if stats is not None:
        stats.update({"threshold": threshold, "islands_removed": n_removed, **mstats, **info})
    return mesh


def _mesh_at_level(src: np.ndarray, kept: np.ndarray, level: float, lo, volume: Volume,
                   min_island_mm3: float) -> tuple[trimesh.Trimesh, dict]:
    """Marching cubes of ``src`` (a crop of the volume starting at voxel ``lo`` (k, j, i)) at
    ``level``, the voxels above it outside ``kept`` left out, into the ``mri`` frame."""
    low = np.float32(min(float(src.min()), level - 1.0))
    # padded copy (surfaces close at the field-of-view border); removed islands get no surface
    sub = np.full(tuple(n + 2 for n in src.shape), low, np.float32)
    inner = sub[1:-1, 1:-1, 1:-1]
    inner[...] = src
    inner[(inner > level) & ~kept] = low
    del inner
    verts, faces, _, _ = marching_cubes(sub, level=level, allow_degenerate=False)
    del sub
    kji = verts.astype(np.float64) - 1.0 + np.asarray(lo, float)
    xyz = kji[:, ::-1] @ volume.mri_T_voxel[:3, :3].T + volume.mri_T_voxel[:3, 3]
    faces = np.asarray(faces, np.int64)
    labels, vols = _components(xyz, faces)
    if vols.sum() < 0:  # winding depends on the index -> LPS handedness: make normals outward
        faces = faces[:, ::-1]
        vols = -vols
    keep = np.abs(vols) >= min_island_mm3
    if not keep.any():
        keep[np.argmax(np.abs(vols))] = True
    if not keep.all():
        faces = faces[keep[labels]]
        used = np.zeros(len(xyz), bool)
        used[faces.ravel()] = True
        remap = np.cumsum(used) - 1
        xyz, faces = xyz[used], remap[faces]
    mesh = trimesh.Trimesh(vertices=xyz, faces=faces, process=False)
    return mesh, {"mesh_components": int(keep.sum()), "mesh_components_dropped": int((~keep).sum())}


def _components(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected components of a triangle mesh (shared vertices): per-face label, signed volumes."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(verts)
    e0 = np.concatenate([faces[:, 0], faces[:, 1]])
    e1 = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(e0), np.int8), (e0, e1)), shape=(n, n))
    _, vlab = connected_components(graph, directed=False)
    flab = vlab[faces[:, 0]]
    _, flab = np.unique(flab, return_inverse=True)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    det = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return flab, np.bincount(flab, weights=det)


def mesh_to_point_cloud(
    mesh: trimesh.Trimesh,
    spacing_mm: float | None = 1.0,
    *,
    n_points: int | None = None,
    method: str = "poisson",
    seed: int = 0,
) -> o3d.geometry.PointCloud:
    """Sample a point cloud with normals on a surface (same frame and units as the mesh, mm).

    Parameters
    ----------
    mesh : triangle mesh with outward normals.
    spacing_mm : mean point spacing; the number of points is ``area / spacing_mm**2``.
    n_points : explicit number of points (overrides ``spacing_mm``).
    method : ``"poisson"`` (Poisson-disk, even coverage) or ``"uniform"`` (area-weighted random).
    seed : seed of Open3D's random generator.

    Returns
    -------
    ``open3d.geometry.PointCloud`` with per-point normals (the triangles' outward normals).
    """
    if n_points is None:
        if not spacing_mm or spacing_mm <= 0:
            raise UsageError("mesh_to_point_cloud: give spacing_mm > 0 or n_points")
        n_points = int(math.ceil(mesh.area / spacing_mm**2))
    n_points = max(1, int(n_points))
    tm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, float)),
                                   o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    tm.compute_triangle_normals()
    o3d.utility.random.seed(int(seed))
    if method == "poisson":
        pcd = tm.sample_points_poisson_disk(n_points, init_factor=5, use_triangle_normal=True)
    elif method == "uniform":
        pcd = tm.sample_points_uniformly(n_points, use_triangle_normal=True)
    else:
        raise UsageError(f"mesh_to_point_cloud: method must be 'poisson' or 'uniform', got {method!r}")
    return pcd


def write_mesh_stl(mesh: trimesh.Trimesh, path: str | Path) -> Path:
    """Write a binary STL (mm, the ``mri`` frame, marked ``SPACE=LPS`` for 3D Slicer:
    :func:`lpguide.geometry.mesh_io.write_stl`)."""
    from lpguide.geometry.mesh_io import write_stl

    return write_stl(mesh, path)


def write_point_cloud_pcd(pcd: o3d.geometry.PointCloud, path: str | Path) -> Path:
    """Write a binary PCD file (points and normals, mm)."""
    path = Path(path)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise InputError(path, "could not write the point cloud")
    return path


def segment_dicom_to_files(
    dicom_dir: str | Path,
    out_dir: str | Path,
    threshold: float | None = None,
    progress: bool = True,
    *,
    smooth_sigma_mm: float = 0.0,
    min_island_mm3: float = 100.0,
    point_spacing_mm: float = 1.0,
    contrast: str = "auto",
) -> dict:
    """Segment the bone of a DICOM MRI series into ``bone.stl``, ``bone.pcd`` and ``segment.json``.

    The output folder is written atomically (:func:`lpguide.io_utils.atomic_output_dir`): on any
    error (bad DICOM, no bone found) no ``out_dir`` is left behind, and a previous result is kept.

    Parameters
    ----------
    dicom_dir : folder of the MRI series (see :func:`lpguide.mri.dicom_io.read_dicom_series`).
    out_dir : output folder.
    threshold : intensity threshold override; None -> :func:`bone_threshold_auto`.
    progress : show progress while reading.
    smooth_sigma_mm, min_island_mm3, contrast : see :func:`bone_surface_mesh`.
    point_spacing_mm : mean spacing of the point cloud (mm).

    Returns
    -------
    The ``segment.json`` content (threshold and its source, voxel size, counts, timings, paths).
    """
    from lpguide.mri.dicom_io import read_dicom_series

    if threshold is not None and not (np.isfinite(threshold) and threshold > 0):
        raise UsageError(f"--threshold {threshold}: must be a positive number (an MR or CT bone intensity)")
    check_output_dir(out_dir, "segmentation", inputs=[dicom_dir])
    t0 = time.perf_counter()
    volume = read_dicom_series(dicom_dir, progress=progress)
    t_read = time.perf_counter()
    source = "override" if threshold is not None else "auto"
    if threshold is None:
        threshold = bone_threshold_auto(volume)
    else:
        lo, hi = float(np.min(volume.array)), float(np.max(volume.array))
        if not lo < threshold < hi:
            raise UsageError(f"--threshold {threshold:g}: outside the series' intensities "
                             f"({lo:g} to {hi:g}); nothing or everything would be bone")
    t_thr = time.perf_counter()
    stats: dict = {}
    mesh = bone_surface_mesh(volume, threshold, smooth_sigma_mm=smooth_sigma_mm,
                             min_island_mm3=min_island_mm3, stats=stats, contrast=contrast)
    t_mesh = time.perf_counter()
    pcd = mesh_to_point_cloud(mesh, point_spacing_mm)
    t_pcd = time.perf_counter()
    out_dir = Path(out_dir)
    info = {
        "version": SEGMENT_VERSION,
        "frame": "mri (DICOM LPS)",
        "units": "mm",
        "dicom_dir": str(dicom_dir),
        "series_instance_uid": volume.meta.get("series_instance_uid"),
        "threshold": float(threshold),
        "threshold_source": source,
        "threshold_method": ("multi-Otsu (4 classes) on a subsample, midpoint of the soft-tissue "
                             "and bone histogram modes") if source == "auto" else "user override",
        "contrast": stats["contrast"],
        "contrast_source": "override" if contrast != "auto" else "measured",
        "contrast_measure": stats.get("contrast_measure"),
        **({k: float(stats[k]) for k in ("cortex_level", "cortex_threshold")} if stats["contrast"] == "cortex" else {}),
        "smooth_sigma_mm": float(smooth_sigma_mm),
        "min_island_mm3": float(min_island_mm3),
        "voxel_size_mm": [float(x) for x in volume.spacing],
        "shape_ijk": list(volume.shape_ijk),
        "islands_removed": stats.get("islands_removed"),
        "mesh_components": stats.get("mesh_components"),
        "n_vertices": int(len(mesh.vertices)),
        "n_faces": int(len(mesh.faces)),
        "surface_area_mm2": float(mesh.area),
        "n_points": int(len(pcd.points)),
        "point_spacing_mm": float(point_spacing_mm),
        "files": {"mesh": "bone.stl", "point_cloud": "bone.pcd"},
        "timings_s": {},
    }
    with atomic_output_dir(out_dir, "segmentation", inputs=[dicom_dir]) as tmp:
        write_mesh_stl(mesh, tmp / "bone.stl")
        write_point_cloud_pcd(pcd, tmp / "bone.pcd")
        t_write = time.perf_counter()
        info["timings_s"] = {"read": round(t_read - t0, 3), "threshold": round(t_thr - t_read, 3),
                             "mesh": round(t_mesh - t_thr, 3), "point_cloud": round(t_pcd - t_mesh, 3),
                             "write": round(t_write - t_pcd, 3), "total": round(t_write - t0, 3)}
        (tmp / "segment.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def skin_surface_mesh(vol, step: int = 3) -> trimesh.Trimesh:
    """The body surface (air/tissue boundary) of an MRI volume, mri frame mm.

    Otsu's threshold between air and everything else on an in-plane subsampled copy, inner
    cavities (CSF reads dark) filled, the largest component kept, marching cubes at that level.
    """
    from skimage.filters import threshold_otsu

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


#: The modules whose code makes :func:`segment_series`' result (the cache's code version).
SEGMENT_CODE = ("lpguide.mri.segment", "lpguide.mri.dicom_io")


def segment_series(series: str | Path, contrast: str = "auto") -> tuple[trimesh.Trimesh, trimesh.Trimesh, float, dict]:
    """The bone surface (:func:`bone_surface_mesh` at :func:`bone_threshold_auto`'s threshold), the
    skin surface (:func:`skin_surface_mesh`), the threshold and the segmentation's stats of a
    DICOM series folder.

    Built once per series content and ``contrast`` (:func:`lpguide.cache.cached`, keyed by the
    SHA-256 of every file in the folder): a sweep's runs of one MRI segment it once.
    """
    from lpguide.cache import cached, file_digest, load_meshes, save_meshes
    from lpguide.mri.dicom_io import read_dicom_series

    def compute():
        vol = read_dicom_series(series)
        thr = bone_threshold_auto(vol)
        stats: dict = {}
        mesh = bone_surface_mesh(vol, threshold=thr, stats=stats, contrast=contrast)
        return mesh, skin_surface_mesh(vol), thr, stats

    def build(folder: Path) -> None:
        mesh, skin, thr, stats = compute()
        save_meshes(folder / "surfaces.npz", {"bone": mesh, "skin": skin})
        doc = {"threshold": thr, "stats": stats}
        (folder / "segmentation.json").write_text(json.dumps(doc, default=to_jsonable))

    def load(folder: Path):
        surfaces = load_meshes(folder / "surfaces.npz")
        doc = json.loads((folder / "segmentation.json").read_text())
        return surfaces["bone"], surfaces["skin"], float(doc["threshold"]), doc["stats"]

    try:
        digests = [[p.name, file_digest(p)] for p in sorted(Path(series).iterdir()) if p.is_file()]
    except OSError:  # unreadable: reading the series says what is wrong, in one line
        digests = []
    got = cached("mri-segmentation", {"series": digests, "contrast": contrast}, build, load,
                 code=SEGMENT_CODE) if digests else None
    return got if got is not None else compute()
