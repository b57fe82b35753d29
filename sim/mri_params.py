"""Defaults of the synthetic MRI (:func:`sim.mri.synthesize_mri`), in a module light enough for the
scenario schema to read them."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MRIParams", "THESIS_VOXEL_MM"]

#: The seed thesis' MRI voxel size (i, j in-plane, k slice), mm.
THESIS_VOXEL_MM = (0.293, 0.293, 1.0)


@dataclass(frozen=True)
class MRIParams:
    """Acquisition defaults: voxel size (mm), Rician noise sigma (stored units; soft tissue reads
    600, bone 1200) and the bias field amplitude (fraction, +-)."""

    voxel_mm: tuple[float, float, float] = THESIS_VOXEL_MM
    noise_sigma: float = 20.0
    bias_field: float = 0.10
