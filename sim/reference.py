"""The twin's patient reference: three markers on the patient's skin, moving with the patient.

A navigation system tracks the patient as well as the tool: here a marker triad on posts stuck on
the skin of the left flank over the pelvis (``mri`` frame: 60 mm left of the midline, at the
level of the lowest interspinous target, 12 mm above the skin). It moves with the patient's drift
exactly (the patient moves as a whole), but not exactly with the spine:

- breathing: the skin over the pelvis shares only ``breathing_fraction`` of the lumbar spine's
  breathing displacement (:meth:`sim.motion.PatientMotion.world_T_mri`'s ``breathing_scale``);
- skin slip: the skin under the reference slides over the bone at ``slip_mm_per_min``, a constant
  velocity in the skin's plane (``mri`` x, z) in a seeded direction.

Both are what the reference cannot see and the pipeline must still follow from the images; the
truth sidecar keeps the reference's true markers (``tracker.npz`` ``markers_mm``, after the cuff's)
and its drawn parameters (``truth.json`` ``patient_reference``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.motion import PatientMotion

__all__ = ["ReferenceParams", "PatientReferenceModel", "reference_markers_mri"]

#: The reference's markers around its centre in the skin's plane (mri x, z), mm: an asymmetric
#: triangle (sides 60, 67 and 55 mm) so that no relabelling of the markers fits it.
TRIAD_XZ_MM = np.array([[0.0, 35.0], [-25.0, -20.0], [30.0, -25.0]])


@dataclass(frozen=True)
class ReferenceParams:
    """``breathing_fraction`` (0-2), ``slip_mm_per_min`` (>= 0), ``lateral_mm`` (the centre's
    offset from the midline, mm, +x left), ``post_mm`` (marker height above the skin), ``seed``."""

    breathing_fraction: float = 0.5
    slip_mm_per_min: float = 0.5
    lateral_mm: float = 60.0
    post_mm: float = 12.0
    seed: int = 0


def reference_markers_mri(skin, targets_mri: np.ndarray, params: ReferenceParams) -> np.ndarray:
    """(3, 3) the reference's markers in ``mri``, mm: centred ``lateral_mm`` left of the midline at
    the lowest target's height, ``post_mm`` above the skin (``skin``: the posterior skin mesh)."""
    z0 = float(np.min(np.asarray(targets_mri, float)[:, 2]))
    x0 = float(np.median(np.asarray(targets_mri, float)[:, 0])) + params.lateral_mm
    v = np.asarray(skin.vertices, float)
    out = np.empty((3, 3))
    for k, (dx, dz) in enumerate(TRIAD_XZ_MM):
        x, z = x0 + dx, z0 + dz
        near = np.argsort((v[:, 0] - x) ** 2 + (v[:, 2] - z) ** 2)[:8]  # the skin's height there
        out[k] = (x, float(np.mean(v[near, 1])) + params.post_mm, z)
    return out


class PatientReferenceModel:
    """The reference's true markers in ``world`` over time, for :class:`sim.tracking.SimPoseSource`.

    ``markers_mri`` (3, 3): where they sit on the patient at ``t = 0``; ``motion``: the patient.
    """

    def __init__(self, markers_mri: np.ndarray, motion: PatientMotion, params: ReferenceParams):
        self.markers_mri = np.asarray(markers_mri, float).reshape(3, 3)
        self.motion, self.params = motion, params
        ang = np.random.default_rng(params.seed).uniform(0.0, 2.0 * np.pi)
        self.slip_direction_mri = np.array([np.cos(ang), 0.0, np.sin(ang)])

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N, 3, 3) true marker positions in world at times ``t`` (s)."""
        t = np.asarray(t, float).reshape(-1)
        W = self.motion.world_T_mri(t, breathing_scale=self.params.breathing_fraction)
        slip = (self.params.slip_mm_per_min / 60.0) * t[:, None, None] * self.slip_direction_mri
        p = self.markers_mri[None] + slip  # (N, 3, 3) in mri, slid along the skin
        return np.einsum("nij,nkj->nki", W[:, :3, :3], p) + W[:, None, :3, 3]

    def describe(self) -> dict:
        """JSON-ready record for the truth sidecar."""
        return {"markers_mri": self.markers_mri.tolist(), "breathing_fraction": self.params.breathing_fraction,
                "slip_mm_per_min": self.params.slip_mm_per_min,
                "slip_direction_mri": self.slip_direction_mri.tolist(), "seed": self.params.seed}
