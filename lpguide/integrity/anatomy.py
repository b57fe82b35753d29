"""Is the registered anatomy where a probe on a patient's back can be? Checks that do not trust the fit.

A registration can fit its sweep well and still be impossible: the spine flipped 180 deg about its
axis (spinous processes pointing away from the probe), or placed so that the probe face would sit
deep inside the body. These checks look only at the geometry of the registered MRI against the
tracked probe, never at the registration's fitness or RMSE:

- **probe over the back**: the probe's beam (image +v, into the body) must point roughly
  anterior in the MRI (DICOM LPS: ``-y``), so that the spinous processes face the probe: the
  angle between the beam reversed and the MRI's posterior (``+y``) at most
  ``max_probe_tilt_deg``;
- **probe on the skin**: the probe face (the image's top row, centre) must lie on the MRI's skin
  surface, within ``max_skin_gap_mm`` (tissue compression, breathing and the registration's own
  error fit well inside);
- **cranial direction**: the labelled landmark captures (L1 cranial of L4, ...) must run along the
  registered MRI's spine the same way, within ``max_cranial_angle_deg``; without two captures, the
  registration sweep's declared direction (``protocol.registration_sweep`` in ``session.json``,
  e.g. from L1 to L5) against the probe's travel (from its start to where it went farthest, so a
  sweep that comes back counts by its way out).

:func:`check_registration` applies them to the registration sweep (the median over its frames,
so that one odd frame does not decide); :class:`FramePlausibility` applies the first two to every
dynamic frame with the estimate that frame would draw. Thresholds: :class:`lpguide.config.IntegrityLimits`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from lpguide.config import IntegrityLimits
from lpguide.geometry.transforms import apply, invert
from lpguide.landmarks import level_sort_key

__all__ = ["FramePlausibility", "RegistrationIntegrity", "check_registration", "face_image_mm",
           "probe_in_mri", "targets_moved_mm"]

POSTERIOR = np.array([0.0, 1.0, 0.0])


def face_image_mm(calib) -> np.ndarray:
    """The probe face's centre in the image frame, mm: the top row's middle."""
    return np.array([0.5 * calib.field_width_mm, 0.0, 0.0])


def probe_in_mri(world_T_mri: np.ndarray, world_T_images: np.ndarray, face_image_mm: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Face centres (N, 3) and unit beam directions (N, 3) of tracked images, in ``mri``."""
    mri_T_images = invert(np.asarray(world_T_mri, float)) @ np.asarray(world_T_images, float).reshape(-1, 4, 4)
    faces = mri_T_images[:, :3, :3] @ face_image_mm + mri_T_images[:, :3, 3]
    beams = mri_T_images[:, :3, 1]
    return faces, beams / np.linalg.norm(beams, axis=1, keepdims=True)


def _tilt_deg(beams: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(-beams @ POSTERIOR, -1.0, 1.0)))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (deg) between two (3,) arrays; NaN when either is (nearly) zero."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return float("nan")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


class FramePlausibility:
    """Per-frame anatomy checks (probe over the back, on the skin) against the MRI skin surface.

    ``skin``: the MRI skin mesh (``mri``, mm); ``face_image_mm``: the probe face centre in the
    image (``(width / 2, 0, 0)`` mm).
    """

    def __init__(self, skin: trimesh.Trimesh, face_image_mm: Sequence[float], limits: IntegrityLimits):
        self.limits = limits
        self.face = np.asarray(face_image_mm, float)
        v = np.asarray(skin.vertices, float)
        # the skin as points about 1 mm apart (vertices plus face centres of a coarse mesh)
        self.tree = cKDTree(np.vstack([v, np.asarray(skin.triangles_center, float)]) if len(v) else np.zeros((1, 3)))

    def measure(self, world_T_mri: np.ndarray, world_T_images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tilt deg, skin gap mm) per image."""
        faces, beams = probe_in_mri(world_T_mri, world_T_images, self.face)
        gap, _ = self.tree.query(faces)
        return _tilt_deg(beams), np.asarray(gap, float)

    def problem(self, world_T_mri: np.ndarray, world_T_image: np.ndarray) -> str:
        """Empty when the frame's probe is plausible under ``world_T_mri``, else why not."""
        tilt, gap = (float(x[0]) for x in self.measure(world_T_mri, world_T_image[None]))
        return self.problem_of(tilt, gap)

    def problem_of(self, tilt: float, gap: float) -> str:
        """:meth:`problem` from a frame's measured tilt (deg) and skin gap (mm)."""
        lim = self.limits
        if tilt > lim.max_probe_tilt_deg:
            return (f"implausible registration: the probe's beam is {tilt:.0f} deg from the spine's "
                    f"posterior (limit {lim.max_probe_tilt_deg:g} deg)")
        if gap > lim.max_skin_gap_mm:
            return (f"implausible registration: the probe face lies {gap:.0f} mm from the MRI skin "
                    f"(limit {lim.max_skin_gap_mm:g} mm)")
        return ""


@dataclass
class RegistrationIntegrity:
    """Outcome of :func:`check_registration`: ``problems`` (any: never display), ``warnings``
    (a check that could not be made) and the measured values."""

    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    details: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def problem(self) -> str:
        return "; ".join(self.problems)

    def to_dict(self) -> dict:
        return {"ok": self.ok, "problems": self.problems, "warnings": self.warnings, **self.details}


def _cranial(world_T_mri: np.ndarray, landmarks_us: Mapping | None, landmarks_mri: Mapping | None,
             sweep: Mapping | None, faces_world: np.ndarray) -> tuple[float | None, str]:
    """Angle (deg) between the captured (or swept) cranial direction and the registered one."""
    common = sorted(set(landmarks_us or {}) & set(landmarks_mri or {}), key=level_sort_key)
    R = np.asarray(world_T_mri)[:3, :3]
    if len(common) >= 2:
        top, bottom = common[0], common[-1]  # cranial-most, caudal-most
        captured = np.subtract(landmarks_us[top], landmarks_us[bottom])
        model = R @ np.subtract(landmarks_mri[top], landmarks_mri[bottom])
        return _angle_deg(captured, model), f"landmark captures {top} and {bottom}"
    if sweep and landmarks_mri and sweep.get("from") in landmarks_mri and sweep.get("to") in landmarks_mri \
            and len(faces_world) >= 2:
        a, b = sweep["from"], sweep["to"]
        # from the start to where the probe went farthest: the end of a one-way sweep, the turn of
        # one that comes back
        far = int(np.argmax(np.linalg.norm(faces_world - faces_world[0], axis=1)))
        travel = faces_world[far] - faces_world[0]
        model = R @ np.subtract(landmarks_mri[b], landmarks_mri[a])
        return _angle_deg(travel, model), f"the registration sweep from {a} to {b}"
    return None, ""


def check_registration(
    world_T_mri: np.ndarray, world_T_images: np.ndarray, plausibility: FramePlausibility, *,
    landmarks_us: Mapping | None = None, landmarks_mri: Mapping | None = None,
    sweep: Mapping | None = None,
) -> RegistrationIntegrity:
    """The anatomy checks of a registration over its sweep's tracked images (module docstring).

    Parameters
    ----------
    world_T_mri : the registration.
    world_T_images : (N, 4, 4) the registration frames' tracked image poses (usable ones).
    plausibility : the per-frame checker (MRI skin, probe face, limits).
    landmarks_us, landmarks_mri : the landmark captures (``world``) and their MRI landmarks.
    sweep : ``{"from": "L1", "to": "L5"}``, the declared direction of the registration sweep.
    """
    out = RegistrationIntegrity()
    lim = plausibility.limits
    wTi = np.asarray(world_T_images, float).reshape(-1, 4, 4)
    if len(wTi) == 0:
        out.warnings.append("no registration frame with a usable pose: the anatomy checks were not made")
        return out
    tilt, gap = plausibility.measure(world_T_mri, wTi)
    t_med, g_med = float(np.median(tilt)), float(np.median(gap))
    out.details.update(probe_tilt_deg_median=round(t_med, 1), skin_gap_mm_median=round(g_med, 2))
    if t_med > lim.max_probe_tilt_deg:
        out.problems.append(f"implausible registration: over the sweep the probe's beam is {t_med:.0f} deg "
                            f"from the registered spine's posterior (limit {lim.max_probe_tilt_deg:g} deg): "
                            "the spine is flipped or turned")
    if g_med > lim.max_skin_gap_mm:
        out.problems.append(f"implausible registration: over the sweep the probe face lies {g_med:.0f} mm "
                            f"from the registered MRI's skin (limit {lim.max_skin_gap_mm:g} mm)")
    faces_world = wTi[:, :3, :3] @ plausibility.face + wTi[:, :3, 3]
    angle, source = _cranial(world_T_mri, landmarks_us, landmarks_mri, sweep, faces_world)
    out.details["cranial_angle_deg"] = None if angle is None else round(angle, 1)
    if angle is None:
        out.warnings.append("the registered spine's cranial direction was not checked (no two landmark "
                            "captures and no protocol.registration_sweep in session.json)")
    elif not np.isfinite(angle) or angle > lim.max_cranial_angle_deg:
        out.problems.append(f"implausible registration: the registered spine runs {angle:.0f} deg from the "
                            f"cranial direction of {source} (limit {lim.max_cranial_angle_deg:g} deg)")
    return out


def targets_moved_mm(a: np.ndarray, b: np.ndarray, targets: np.ndarray) -> float:
    """Largest displacement (mm) of the targets between two ``world_T_mri``."""
    P = np.asarray(targets, float).reshape(-1, 3)
    return float(np.max(np.linalg.norm(apply(a, P) - apply(b, P), axis=1))) if len(P) else 0.0
