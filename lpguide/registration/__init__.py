"""Registration of the ultrasound bone cloud (``world``) to the MRI bone surface: ``world_T_mri``."""

from lpguide.registration.register import (
    VARIANTS,
    RegistrationResult,
    icp,
    landmark_free_init,
    mri_bone_cloud,
    posterior_visible_cloud,
    register,
    register_landmarks,
    resolve_roll,
)

__all__ = [
    "VARIANTS",
    "RegistrationResult",
    "icp",
    "landmark_free_init",
    "mri_bone_cloud",
    "posterior_visible_cloud",
    "register",
    "register_landmarks",
    "resolve_roll",
]
