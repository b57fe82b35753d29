"""Bone segmentation of a T1-weighted MRI: threshold, island removal, sub-voxel surface, point cloud.

On T1 the vertebrae's fatty marrow is brighter than the surrounding soft tissue, CSF is dark and
air is ~0. The bone surface is taken as the iso-surface of the intensity (optionally lightly
Gaussian-smoothed) at a threshold between the soft-tissue and the bone intensity; marching cubes
interpolates it to sub-voxel accuracy. All outputs are in the ``mri`` frame (DICOM LPS, mm).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage
from skimage.filters import threshold_multiotsu
from skimage.measure import marching_cubes

from lpguide.errors import InputError, UsageError
from lpguide.io_utils import atomic_output_dir, check_output_dir
from lpguide.mri.volume import Volume

__all__ = [
    "bone_threshold_auto",
    "segment_bone",
    "bone_surface_mesh",
    "mesh_to_point_cloud",
    "write_mesh_stl",
    "write_point_cloud_pcd",
    "segment_dicom_to_files",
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
    n_bone = np.count_nonzero(x > top)
    if n_bone < 5e-4 * x.size:
        return top
    soft = _smoothed_mode(x, t1, top)
    bone = _smoothed_mode(x, top, hi)
    if not (np.isfinite(soft) and np.isfinite(bone)) or bone <= soft:
        return top
    return float((soft + bone) / 2.0)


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


def bone_surface_mesh(
    volume: Volume,
    threshold: float | None = None,
    *,
    smooth_sigma_mm: float = 0.0,
    min_island_mm3: float = 100.0,
    stats: dict | None = None,
) -> trimesh.Trimesh:
    """Bone surface (LPS mm) by marching cubes on the intensity at the threshold level.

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
    stats : if a dict is given, it receives counts (islands removed, components) and the threshold.

    Returns
    -------
    Triangle mesh in the ``mri`` frame (mm), outward normals.
    """
    if threshold is None:
        threshold = bone_threshold_auto(volume)
    threshold = float(threshold)
    field = _field(volume, smooth_sigma_mm)
    kept, n_removed = _kept_mask(field, threshold, min_island_mm3, volume.voxel_volume_mm3)
    if not kept.any():
        raise InputError(volume.meta.get("folder", "volume"),
                         f"no bone found above threshold {threshold:.4g}")
    nz = [np.flatnonzero(kept.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    lo = [max(0, int(z[0]) - 2) for z in nz]
    hi = [min(n, int(z[-1]) + 3) for z, n in zip(nz, field.shape, strict=True)]
    crop = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    src = field[crop]
    low = np.float32(min(float(src.min()), threshold - 1.0))
    # padded copy (surfaces close at the field-of-view border); removed islands get no surface
    sub = np.full(tuple(n + 2 for n in src.shape), low, np.float32)
    inner = sub[1:-1, 1:-1, 1:-1]
    inner[...] = src
    inner[(inner > threshold) & ~kept[crop]] = low
    del kept, src, inner
    verts, faces, _, _ = marching_cubes(sub, level=threshold, allow_degenerate=False)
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
    if stats is not None:
        stats.update({"threshold": threshold, "islands_removed": n_removed,
                      "mesh_components": int(keep.sum()),
                      "mesh_components_dropped": int((~keep).sum())})
    return mesh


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
    """Write a binary STL (mm, the mesh's frame)."""
    path = Path(path)
    mesh.export(path, file_type="stl")
    return path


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
    smooth_sigma_mm, min_island_mm3 : see :func:`bone_surface_mesh`.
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
                             min_island_mm3=min_island_mm3, stats=stats)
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
