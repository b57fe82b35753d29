"""Do the ultrasound and the MRI agree on the bone's size? A check the registration cannot fit away.

A registration moves the MRI rigidly; it cannot make a bone bigger or smaller. When the MRI's bone
surface is off along its own normals (a segmentation that found the marrow of a T1 image, a cortex
inside the bone; a threshold set too high or too low; a mesh from elsewhere), the rigid fit takes
up what it can, the offset along the beam, and leaves the rest: on the flanks, facing the probe at
an angle or each other, the ultrasound's bone lies outside (or inside) the MRI's on both sides at
once. That shows as the mean signed distance of the registered ultrasound points to the MRI's
visible surface (the registration's own, 1 mm apart), positive outside, over the points within
``max_mm`` of it. The measure sees a too-small bone on the surfaces that face the probe at an
angle, so it depends on how many of those the edge detector keeps. Measured on the twin
(kyoto-lp2a, the registration sweep; the 27-case safety matrix, seeds 0-2, and the error budget
at 4f01ef0, whose ``dp`` keeps fewer steep flanks than before): within 0.036 mm of zero with the
MRI's bone right wherever guidance was shown (-0.11 to +0.10 mm under patient motion, bad tracking
or posture change, which were withheld anyway), and +0.084 to +0.095 mm over seven seeds with the T1
MRI's marrow taken for its bone (the bone 1.2 mm small all round; before this check the targets
were then 1.5 mm off, up to 12 % of the shown frames outside their predicted bound, the worst
1.98 mm off; with the earlier ``dp`` the measure was +0.135 to +0.154 mm).
``pipeline.integrity.max_surface_offset_mm`` (0.06 mm) is the limit past which the registration
is not trusted. A uniform shift of the echoes along the beam (echoes placed deeper than the surface) is
taken up by the fit and does not show here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from lpguide.geometry.transforms import apply, invert

__all__ = ["surface_offset_mm"]


def surface_offset_mm(cloud_world: np.ndarray, surface_mri: np.ndarray, normals_mri: np.ndarray,
                      world_T_mri: np.ndarray, max_mm: float = 3.0) -> tuple[float, int]:
    """Mean signed distance (mm, + = outside the bone) of the ultrasound points to the MRI's
    visible surface under ``world_T_mri``, over the points within ``max_mm`` of it (point to the
    nearest surface point's tangent plane); and how many points that is (NaN, 0 when none)."""
    p = apply(invert(np.asarray(world_T_mri, float)), np.asarray(cloud_world, float))  # world -> mri
    if not len(p) or not len(surface_mri):
        return float("nan"), 0
    d, i = cKDTree(surface_mri).query(p, distance_upper_bound=max_mm)
    near = np.isfinite(d)
    if not near.any():
        return float("nan"), 0
    s = np.einsum("ij,ij->i", p[near] - surface_mri[i[near]], normals_mri[i[near]])
    return float(s.mean()), int(near.sum())
