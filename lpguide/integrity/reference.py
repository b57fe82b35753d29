"""The patient reference: a marker triad fixed on the patient, so that the probe is tracked
relative to the patient (PLUS's ``ProbeToReference``) and a patient who moves moves the reference
with him.

Without it every pose is in the tracker's ``world`` and a patient who drifts during the
procedure drifts away from the registration: the pipeline must then follow him from the images
alone, and sagittal frames cannot see lateral motion. With it, each frame's probe markers are
taken into the ``reference`` frame of that frame's reference markers (the same three-marker
construction as the probe cuff's ``centroid`` frame, :func:`lpguide.calibration.centroid_frame`),
the registration is ``reference_T_mri``, and the drift of the whole patient cancels. What remains
is what the reference does not share with the spine: breathing (the skin over the pelvis moves
less than the lumbar spine) and the skin sliding over the bone.

Layout: ``session.json["reference_markers"]`` names the reference's three markers among
``marker_names`` (in the order that defines its frame); the other three are the probe cuff's.
No ``reference_markers``: no reference, poses stay in ``world`` (the thesis' rig).

Checks (each frame, from the data alone): the reference's three markers visible and finite, and
its marker distances within a tolerance of their median over the dataset (a reference is rigid
but its size is not calibrated: the median of the recording is its size); the tolerance is
:class:`~lpguide.config.TrackingLimits`'s, as for the cuff. A frame whose reference fails has no
pose: it gives no ultrasound points and no guidance, with the reason.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from lpguide.calibration import centroid_frame
from lpguide.config import TrackingLimits
from lpguide.errors import InputError
from lpguide.geometry.transforms import apply, invert, rotation_error_deg
from lpguide.integrity.tracking import PAIRS, _robust_noise, marker_tolerance, triad_distances

__all__ = ["REFERENCE", "PatientReference", "ReferenceGuard", "patient_reference", "probe_marker_names",
           "probe_only", "reference_step"]

#: The prefix of every reason a frame's reference gives.
REFERENCE = "patient reference"


@dataclasses.dataclass
class ReferenceGuard:
    """The per-frame check of the reference triad: ``distances_mm`` (its size, m1-m2, m1-m3,
    m2-m3 of the reference markers) within ``tolerance_mm``; ``marker_sigma_mm``: its markers'
    noise per axis as measured (None: unknown), for the predicted error."""

    distances_mm: np.ndarray
    tolerance_mm: float
    marker_sigma_mm: float | None = None
    names: tuple[str, ...] = ("r1", "r2", "r3")

    def check(self, markers_mm: np.ndarray, occluded: np.ndarray | None = None) -> str:
        """Why this frame's reference cannot be used, or ''."""
        m = np.asarray(markers_mm, float).reshape(-1, 3)
        occ = np.zeros(len(m), bool) if occluded is None else np.asarray(occluded, bool).reshape(-1)
        occ = occ | ~np.isfinite(m).all(axis=1)
        if occ.any():
            return f"no pose: {REFERENCE} marker {', '.join(self.names[k] for k in np.flatnonzero(occ))} occluded"
        d = triad_distances(m)
        err = np.abs(d - self.distances_mm)
        k = int(np.argmax(err))
        if err[k] > self.tolerance_mm:
            a, b = PAIRS[k]
            name = f"{self.names[a]}-{self.names[b]}"
            return (f"tracking fault: {REFERENCE} marker distance {name} {d[k]:.1f} mm, usually "
                    f"{self.distances_mm[k]:.1f} mm (tolerance {self.tolerance_mm:.1f} mm): a marker "
                    "moved on the patient, or a ghost")
        return ""

    def world_T_reference(self, markers_mm: np.ndarray) -> np.ndarray:
        """The reference's frame in ``world`` from its three markers (checked first), (4, 4)."""
        return centroid_frame(np.asarray(markers_mm, float).reshape(3, 3))


@dataclasses.dataclass
class PatientReference:
    """A dataset's patient reference (:func:`patient_reference`).

    Attributes
    ----------
    names : the reference's three marker names; ``probe_names`` the cuff's three.
    guard : the per-frame check with the limits found in the data.
    world_T_reference : (N, 4, 4) per row, NaN where the reference is unusable.
    reasons : (N,) why a row's reference is unusable ('' = usable).
    noise_mm : the reference's marker-distance noise measured from the data (None: too few rows).
    """

    names: tuple[str, ...]
    probe_names: tuple[str, ...]
    guard: ReferenceGuard
    world_T_reference: np.ndarray
    reasons: tuple[str, ...]
    noise_mm: float | None

    def probe_dataset(self, ds):
        """``ds`` with only the probe's markers, taken into each row's ``reference`` frame (NaN
        where the reference is unusable, which :func:`~lpguide.integrity.check_dataset_tracking`
        then reports as no pose; :meth:`merge_reasons` puts this module's reason first)."""
        idx = [ds.marker_names.index(n) for n in self.probe_names]
        ref_T_world = invert(self.world_T_reference)  # NaN rows stay NaN
        pos = np.einsum("nij,nkj->nki", ref_T_world[:, :3, :3], ds.positions_mm[:, idx]) + ref_T_world[:, None, :3, 3]
        return dataclasses.replace(ds, marker_names=self.probe_names, positions_mm=pos,
                                   occluded=ds.occluded[:, idx].copy())

    def merge_reasons(self, reasons) -> tuple[str, ...]:
        """Each row's reason: the reference's when it failed, else the probe's."""
        return tuple(r or p for r, p in zip(self.reasons, reasons))

    def largest_step(self, rows, point_world: np.ndarray, limits: TrackingLimits) -> str:
        """The first move of the reference between consecutive ``rows`` beyond ``limits``
        (``max_reference_step_mm`` at ``point_world``, ``max_reference_step_deg``) as a problem
        for the registration, or ''."""
        rows = [int(i) for i in rows if np.isfinite(self.world_T_reference[i]).all()]
        for a, b in zip(rows[:-1], rows[1:]):
            mm, deg = reference_step(self.world_T_reference[a], self.world_T_reference[b], point_world)
            if mm > limits.max_reference_step_mm or deg > limits.max_reference_step_deg:
                return (f"{REFERENCE} moved {mm:.1f} mm / {deg:.1f} deg between frames {a} and {b} of the "
                        f"registration sweep (limits {limits.max_reference_step_mm:g} mm / "
                        f"{limits.max_reference_step_deg:g} deg): bumped, or the patient moved; register again")
        return ""

    def to_dict(self) -> dict:
        """JSON-ready summary for ``registration.json``."""
        return {"markers": list(self.names), "probe_markers": list(self.probe_names),
                "distances_mm": [round(float(x), 3) for x in self.guard.distances_mm],
                "tolerance_mm": round(self.guard.tolerance_mm, 3),
                "marker_distance_noise_mm": None if self.noise_mm is None else round(self.noise_mm, 4),
                "n_frames_unusable": sum(1 for r in self.reasons if r)}


def reference_step(before: np.ndarray, after: np.ndarray, point_world: np.ndarray) -> tuple[float, float]:
    """How far a reference pose moved from ``before`` to ``after`` (both ``world_T_reference``):
    the move of ``point_world`` carried with it (mm) and its rotation (deg)."""
    step = np.asarray(after, float) @ invert(np.asarray(before, float))
    p = np.asarray(point_world, float).reshape(1, 3)
    return float(np.linalg.norm(apply(step, p)[0] - p[0])), float(rotation_error_deg(before, after))


def probe_marker_names(ds) -> tuple[str, ...]:
    """The probe cuff's marker names: all but the reference's (all when there is none)."""
    ref = ds.session.get("reference_markers") or []
    return tuple(n for n in ds.marker_names if n not in ref)


def patient_reference(ds, limits: TrackingLimits | None = None) -> PatientReference | None:
    """The dataset's patient reference, or None when ``session.json`` names none.

    Raises
    ------
    InputError
        ``reference_markers`` is not a list of three of the dataset's marker names, the probe is
        not left with three, or the reference's markers are never all visible (``session.json``
        or ``poses.csv`` named).
    """
    names = ds.session.get("reference_markers")
    if names is None:
        return None
    where = ds.path / "session.json"
    if (not isinstance(names, list) or len(names) != 3 or len(set(map(str, names))) != 3
            or not all(isinstance(n, str) for n in names)):
        raise InputError(where, f"reference_markers must list the patient reference's 3 marker names, got {names!r}")
    unknown = [n for n in names if n not in ds.marker_names]
    if unknown:
        raise InputError(where, f"reference_markers {', '.join(unknown)} not among marker_names "
                                f"({', '.join(ds.marker_names)})")
    probe = probe_marker_names(ds)
    if len(probe) != 3:
        raise InputError(where, f"{len(probe)} probe markers left besides the patient reference's 3 "
                                f"({', '.join(probe) or 'none'}); the probe cuff has 3")
    limits = limits or TrackingLimits()
    idx = [ds.marker_names.index(n) for n in names]
    m = ds.positions_mm[:, idx]
    vis = ~ds.occluded[:, idx].any(axis=1) & np.isfinite(m).all(axis=(1, 2))
    if not vis.any():
        raise InputError(ds.path / "poses.csv", f"the patient reference's markers ({', '.join(names)}) "
                                                "are never all visible")
    d = triad_distances(m[vis])
    size = np.median(d, axis=0)
    noise = _robust_noise(d - size)
    noise = None if noise is None or not math.isfinite(noise) else float(noise)
    tol = marker_tolerance(noise, limits)
    guard = ReferenceGuard(size, tol, None if noise is None else noise / math.sqrt(2.0), tuple(names))
    reasons = tuple(guard.check(m[i], ds.occluded[i, idx]) for i in range(len(ds)))
    W = np.full((len(ds), 4, 4), np.nan)
    for i, r in enumerate(reasons):
        if not r:
            W[i] = guard.world_T_reference(m[i])
    return PatientReference(tuple(names), probe, guard, W, reasons, noise)


def probe_only(ds):
    """``ds`` with only the probe cuff's markers (still in ``world``): what every consumer that
    places the probe (scoring, reports, exports) reads; the dataset itself when it has no
    patient reference."""
    names = probe_marker_names(ds)
    if names == ds.marker_names:
        return ds
    idx = [ds.marker_names.index(n) for n in names]
    return dataclasses.replace(ds, marker_names=names, positions_mm=ds.positions_mm[:, idx],
                               occluded=ds.occluded[:, idx])
