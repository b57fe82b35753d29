"""Registration of the ultrasound bone cloud (``world``) to the MRI bone surface: ``world_T_mri``.

- :mod:`.register`: the pipeline's step (:func:`register`, three variants);
- :mod:`.landmarks`, :mod:`.initialisation`: initial alignments (landmark Kabsch; the roll about
  the spine's axis; landmark-free from the clouds' shapes);
- :mod:`.icp`: ICP with Open3D; :mod:`.surface`: the MRI bone surface as points with normals;
- :mod:`.in_plane`: the thesis' Algorithm 1, per frame in the image plane;
- :mod:`.tracker6dof`: the 6-DoF filter over a window of frames, which owns the estimate it keeps.

Imports lpguide's geometry, landmarks and MRI modules only.
"""

from lpguide.registration.icp import icp
from lpguide.registration.in_plane import (
    LocalResult,
    local_update,
    refine_in_plane,
    virtual_probe_rows,
)
from lpguide.registration.initialisation import landmark_free_init, resolve_roll
from lpguide.registration.landmarks import register_landmarks
from lpguide.registration.register import VARIANTS, register
from lpguide.registration.result import RegistrationResult
from lpguide.registration.surface import mri_bone_cloud, posterior_visible_cloud
from lpguide.registration.tracker6dof import Local6DofConfig, Local6DofTracker

__all__ = [
    "VARIANTS",
    "Local6DofConfig",
    "Local6DofTracker",
    "LocalResult",
    "RegistrationResult",
    "icp",
    "landmark_free_init",
    "local_update",
    "mri_bone_cloud",
    "posterior_visible_cloud",
    "refine_in_plane",
    "register",
    "register_landmarks",
    "resolve_roll",
    "virtual_probe_rows",
]
