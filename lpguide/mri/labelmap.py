"""Per-vertebra surface meshes (``mri`` frame, LPS mm) from a NIfTI label map.

NIfTI affines map voxel indices to RAS mm; the ``mri`` frame is DICOM LPS, so
``mri_T_voxel = diag(-1, -1, 1, 1) @ affine``. Coarse label maps (e.g. TotalSegmentator at 3 mm)
are blocky: each label's binary mask is hole-filled, reduced to its largest 26-connected component,
Gaussian-smoothed (in mm) and resampled on a finer grid (trilinear) before marching cubes at level
0.5, which gives smooth, watertight, outward-oriented meshes.
"""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import marching_cubes

from lpguide.errors import InputError

__all__ = ["TOTALSEG_VERTEBRAE", "LPS_T_RAS", "labelmap_to_meshes", "mask_mesh", "nifti_volume", "read_labelmap"]

#: TotalSegmentator label values of the lower spine.
TOTALSEG_VERTEBRAE: dict[int, str] = {
    26: "S1", 27: "L5", 28: "L4", 29: "L3", 30: "L2", 31: "L1", 32: "T12", 33: "T11",
}

#: RAS -> LPS (x and y flip sign).
LPS_T_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def _load_nifti(path: Path, voxels, expected: str):
    """``(image, voxels(image))`` of a NIfTI file; a one-line :class:`InputError` naming it otherwise."""
    if not path.exists():
        raise InputError(path, "no such file")
    if not path.is_file():
        raise InputError(path, f"not a file (expected {expected})")
    try:
        img = nib.load(str(path))
        if not isinstance(img, nib.Nifti1Image | nib.Nifti2Image):
            raise InputError(path, f"not a NIfTI file ({type(img).__name__})")
        return img, voxels(img)
    except InputError:
        raise
    except Exception as err:  # noqa: BLE001 - nibabel raises many kinds on bad files
        raise InputError(path, f"not a readable NIfTI file ({err.__class__.__name__}: {err})") from None


def read_labelmap(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a NIfTI label map: ``(labels [i, j, k] int array, mri_T_voxel (4, 4) LPS mm)``."""
    path = Path(path)
    img, data = _load_nifti(path, lambda im: np.asarray(im.dataobj), "a NIfTI label map")
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(path, f"expected a 3-D label map, got shape {data.shape}")
    if not np.issubdtype(data.dtype, np.integer):
        rounded = np.rint(data)
        if not np.allclose(rounded, data):
            raise InputError(path, "not a label map (non-integer voxel values)")
        data = rounded.astype(np.int32)
    return data, LPS_T_RAS @ img.affine


def nifti_volume(path: str | Path):
    """A NIfTI image as a :class:`lpguide.mri.volume.Volume` (``mri`` frame: the file's RAS affine
    turned into LPS; intensities with the file's scaling applied)."""
    from lpguide.mri.volume import Volume

    path = Path(path)
    img, data = _load_nifti(path, lambda im: np.asarray(im.get_fdata(dtype=np.float32)), "a NIfTI image")
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(path, f"expected a 3-D volume, got shape {data.shape}")
    affine = LPS_T_RAS @ img.affine
    if abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise InputError(path, "the affine is singular (no voxel size)")
    return Volume(np.ascontiguousarray(data.transpose(2, 1, 0)), affine,
                  {"source": str(path), "format": "NIfTI"})


def mask_mesh(mask: np.ndarray, mri_T_voxel: np.ndarray) -> trimesh.Trimesh | None:
    """Smooth watertight mesh (LPS mm) of a binary mask indexed ``[i, j, k]`` (its largest part),
    smoothed and resampled for its voxel size: a coarse map (3 mm) is smoothed by 0.8 voxel and
    resampled 3 times finer, a fine one (under 1 mm) by 0.8 voxel without resampling. None if empty."""
    step = float(np.linalg.norm(np.asarray(mri_T_voxel, float)[:3, :3], axis=0).max())
    upsample = int(np.clip(round(step / 0.75), 1, 3))
    return _label_mesh(mask, mri_T_voxel, upsample, 0.8 * step)


def _label_mesh(mask: np.ndarray, mri_T_voxel: np.ndarray, upsample: int,
                sigma_mm: float) -> trimesh.Trimesh | None:
    """Smooth watertight mesh (LPS mm) of one binary mask (indexed [i, j, k]); None if empty."""
    mask = ndimage.binary_fill_holes(mask)
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return None
    if n > 1:
        mask = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    spacing = np.linalg.norm(mri_T_voxel[:3, :3], axis=0)
    pad = int(np.ceil(3 * sigma_mm / spacing.min())) + 2
    nzs = [np.flatnonzero(mask.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    lo = np.array([z[0] for z in nzs]) - pad
    hi = np.array([z[-1] for z in nzs]) + pad + 1
    box = np.zeros(tuple(hi - lo), np.float32)
    src_lo = np.maximum(lo, 0)
    src_hi = np.minimum(hi, mask.shape)
    box[tuple(slice(a - b, c - b) for a, b, c in zip(src_lo, lo, src_hi, strict=True))] = \
        mask[tuple(slice(a, c) for a, c in zip(src_lo, src_hi, strict=True))]
    if sigma_mm > 0:
        box = ndimage.gaussian_filter(box, sigma=sigma_mm / spacing, mode="constant")
    # resample on a grid ``upsample`` times finer (trilinear), coordinates in box index space
    axes = [np.arange(0, n - 1 + 1e-9, 1.0 / upsample) for n in box.shape]
    grid = np.meshgrid(*axes, indexing="ij")
    fine = ndimage.map_coordinates(box, grid, order=3, mode="nearest").astype(np.float32)
    del grid
    fine[0], fine[-1], fine[:, 0], fine[:, -1], fine[:, :, 0], fine[:, :, -1] = 0, 0, 0, 0, 0, 0
    if fine.max() <= 0.5:
        return None
    verts, faces, _, _ = marching_cubes(fine, level=0.5, allow_degenerate=False)
    ijk = verts / upsample + lo
    xyz = ijk @ mri_T_voxel[:3, :3].T + mri_T_voxel[:3, 3]
    mesh = trimesh.Trimesh(vertices=xyz, faces=faces, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda p: abs(p.volume))
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def labelmap_to_meshes(
    path: str | Path,
    labels: dict[int, str] | list[str] | None = None,
    *,
    upsample: int = 3,
    sigma_mm: float = 2.5,
) -> dict[str, trimesh.Trimesh]:
    """Watertight surface meshes (``mri`` frame, LPS mm) of the labels of a NIfTI label map.

    Parameters
    ----------
    path : NIfTI file (``.nii`` / ``.nii.gz``).
    labels : which labels: a dict value -> name, a list of names from :data:`TOTALSEG_VERTEBRAE`,
        or None for every vertebra of :data:`TOTALSEG_VERTEBRAE` present in the file.
    upsample : resampling factor of the (smoothed) mask before marching cubes.
    sigma_mm : Gaussian smoothing of each binary mask (mm) to remove the voxel staircase.

    Returns
    -------
    dict name -> watertight mesh with outward normals, ordered cranial to caudal as listed in
    :data:`TOTALSEG_VERTEBRAE` (or in the order given).

    Raises
    ------
    InputError
        Missing file, not NIfTI, a requested label absent, or a mesh that cannot be made watertight.
    """
    path = Path(path)
    data, mri_T_voxel = read_labelmap(path)
    present = set(np.unique(data).tolist())
    if labels is None:
        wanted = {v: n for v, n in sorted(TOTALSEG_VERTEBRAE.items(), reverse=True) if v in present}
        if not wanted:
            raise InputError(path, "no vertebra labels (TotalSegmentator 26..33) in the label map")
    elif isinstance(labels, dict):
        wanted = dict(labels)
    else:
        by_name = {n: v for v, n in TOTALSEG_VERTEBRAE.items()}
        unknown = [n for n in labels if n not in by_name]
        if unknown:
            raise InputError(path, f"unknown label name(s) {unknown}; known: {sorted(by_name)}")
        wanted = {by_name[n]: n for n in labels}
    out: dict[str, trimesh.Trimesh] = {}
    for value, name in wanted.items():
        if value not in present:
            raise InputError(path, f"label {value} ({name}) is not present in the label map")
        mesh = _label_mesh(data == value, mri_T_voxel, upsample, sigma_mm)
        if mesh is None:
            raise InputError(path, f"label {value} ({name}) is too small to mesh")
        if not mesh.is_watertight:
            trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight:
            raise InputError(path, f"label {value} ({name}): the mesh is not watertight")
        out[name] = mesh
    return out
