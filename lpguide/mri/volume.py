"""A 3-D image on a regular grid with its geometry in the ``mri`` frame (DICOM LPS, mm).

Voxel indices are ``(i, j, k)`` = (column, row, slice). The array is indexed ``array[k, j, i]``
(slice-major, as the DICOM files are stacked). ``mri_T_voxel`` maps the homogeneous column
``(i, j, k, 1)`` to LPS millimetres: its first three columns are the steps (mm) of one voxel along
i, j and k, its last column is the centre of voxel ``(0, 0, 0)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Volume:
    """A scalar volume and its placement in the ``mri`` frame.

    Attributes
    ----------
    array : (nk, nj, ni) intensities, indexed ``array[k, j, i]``.
    mri_T_voxel : (4, 4) maps voxel indices ``(i, j, k, 1)`` to LPS mm.
    meta : free-form description (series description, UIDs, files, rescale, ...).
    """

    array: np.ndarray
    mri_T_voxel: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.mri_T_voxel = np.asarray(self.mri_T_voxel, dtype=float).reshape(4, 4)

    @property
    def spacing(self) -> np.ndarray:
        """(3,) voxel size in mm along i, j, k."""
        return np.linalg.norm(self.mri_T_voxel[:3, :3], axis=0)

    @property
    def origin(self) -> np.ndarray:
        """(3,) LPS position (mm) of the centre of voxel (0, 0, 0)."""
        return self.mri_T_voxel[:3, 3].copy()

    @property
    def direction(self) -> np.ndarray:
        """(3, 3) unit direction cosines: column c is the LPS direction of increasing index c."""
        return self.mri_T_voxel[:3, :3] / self.spacing

    @property
    def shape_ijk(self) -> tuple[int, int, int]:
        """Number of voxels along i (columns), j (rows) and k (slices)."""
        nk, nj, ni = self.array.shape
        return int(ni), int(nj), int(nk)

    @property
    def voxel_volume_mm3(self) -> float:
        """Volume of one voxel in mm^3."""
        return float(abs(np.linalg.det(self.mri_T_voxel[:3, :3])))

    def voxel_to_mri(self, ijk: np.ndarray) -> np.ndarray:
        """Map voxel indices (..., 3) ``(i, j, k)`` (may be fractional) to LPS mm (..., 3)."""
        ijk = np.asarray(ijk, dtype=float)
        return ijk @ self.mri_T_voxel[:3, :3].T + self.mri_T_voxel[:3, 3]

    def mri_to_voxel(self, xyz: np.ndarray) -> np.ndarray:
        """Map LPS mm (..., 3) to fractional voxel indices (..., 3) ``(i, j, k)``."""
        xyz = np.asarray(xyz, dtype=float)
        voxel_T_mri = np.linalg.inv(self.mri_T_voxel)
        return xyz @ voxel_T_mri[:3, :3].T + voxel_T_mri[:3, 3]

    def bounds_mri(self) -> np.ndarray:
        """(2, 3) axis-aligned LPS box (mm) holding all voxel centres."""
        ni, nj, nk = self.shape_ijk
        corners = np.array(
            [[i, j, k] for i in (0, ni - 1) for j in (0, nj - 1) for k in (0, nk - 1)], float
        )
        pts = self.voxel_to_mri(corners)
        return np.stack([pts.min(0), pts.max(0)])
