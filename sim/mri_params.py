"""Defaults of the synthetic MRI (:func:`sim.mri.synthesize_mri`), in a module light enough for the
scenario schema to read them."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["APPEARANCES", "DEFAULT_CORTEX_MM", "MRIParams", "THESIS_VOXEL_MM"]

#: The seed thesis' MRI voxel size (i, j in-plane, k slice), mm.
THESIS_VOXEL_MM = (0.293, 0.293, 1.0)


#: The MRI appearances (``mri.appearance``): ``ideal``, bone bright to its surface (a ramp 2 mm
#: wide: it segments to 0.05 mm); ``t1``, a T1-weighted image as of a patient, bright marrow in a
#: dark cortical shell with the voxel's own partial volume (:mod:`sim.mri`).
APPEARANCES = ("ideal", "t1")

#: ``appearance: t1``: thickness of the cortical shell, mm. The laminae and spinous processes of a
#: lumbar vertebra have a cortex of about 1 mm (the vertebral body's shell is thinner, 0.2-0.5 mm);
#: a part thinner than twice this is cortex through and through.
DEFAULT_CORTEX_MM = 1.0


@dataclass(frozen=True)
class MRIParams:
    """Acquisition defaults: voxel size (mm), Rician noise sigma (stored units; soft tissue reads
    600, bone 1200) and the bias field amplitude (fraction, +-)."""

    voxel_mm: tuple[float, float, float] = THESIS_VOXEL_MM
    noise_sigma: float = 20.0
    bias_field: float = 0.10
