"""The MRI resampled along an image plane (the report's Fig. 4.1 slices; the virtual probe's picture)."""

from __future__ import annotations

import numpy as np

__all__ = ["mri_slice"]


def mri_slice(vol, mri_T_image: np.ndarray, spacing_mm: tuple[float, float],
              image_shape: tuple[int, int]) -> np.ndarray:
    """The MRI resampled on the image grid (trilinear, 0 outside the volume), (H, W) float.

    ``mri_T_image`` maps image-plane mm ``(u * su, v * sv, 0)`` into the mri frame; ``vol`` is a
    :class:`~lpguide.mri.volume.Volume`.
    """
    from scipy.ndimage import map_coordinates

    h, w = image_shape
    su, sv = spacing_mm
    M = np.linalg.inv(vol.mri_T_voxel) @ np.asarray(mri_T_image, float)  # voxel_T_image
    u = np.arange(w, dtype=float)[None, :] * su
    v = np.arange(h, dtype=float)[:, None] * sv
    # the plane is affine in (u, v): voxel index c = M[c, 0] u + M[c, 1] v + M[c, 3]
    i, j, k = (M[c, 0] * u + M[c, 1] * v + M[c, 3] for c in range(3))
    return map_coordinates(vol.array, [k, j, i], order=1, mode="constant", cval=0.0)

