"""Patient motion: the true pose of the patient (the ``mri`` frame) in the tracker's ``world``.

The twin's patient is rigid; it is placed once, then drifts slowly and breathes::

    world_T_mri(t) = drift(t) @ world_T_mri0 @ breathing(t)

- ``world_T_mri0`` (the placement, at ``t = 0``): a given transform (default: the identity) with
  an optional seeded random perturbation: a rotation about the ``mri`` origin by an angle drawn
  uniformly in ``[0, placement_random_rotation_deg]`` about a uniformly random axis, and a world
  translation of a length drawn uniformly in ``[0, placement_random_translation_mm]`` along a
  uniformly random direction.
- ``drift(t)``: a rigid motion in ``world`` at constant velocity, a translation of
  ``drift_velocity * t`` and a rotation by ``drift_deg_per_min * t / 60`` about a fixed axis
  through the pivot (the ``mri`` point ``pivot_mri``, by default the ``mri`` origin, as placed at
  ``t = 0``). A drift given as a magnitude gets a seeded uniformly random direction; the rotation
  axis is always seeded (uniform on the sphere) unless given.
- ``breathing(t)``: a translation in the ``mri`` frame along a unit direction ``d`` (default
  drawn, mostly antero-posterior with some supero-inferior and a little lateral component) by
  ``A sin(2 pi t / P + phi)``; ``A`` is the amplitude (peak displacement from the mean position,
  half the peak-to-peak excursion), mm, ``P`` the period, s, ``phi`` the phase (default 0, so
  ``world_T_mri(0) = world_T_mri0``).

All randomness is drawn once, at construction, from ``numpy.random.default_rng`` generators of
independent child streams (``SeedSequence(seed).spawn``: placement, drift, breathing), so changing
one part does not change the others' draws. :meth:`PatientMotion.draw_params` records the drawn
values; :meth:`PatientMotion.from_draw_params` replays them exactly. Time ``t`` is in seconds on the
video clock of the run, lengths in mm, angles in degrees at the interface.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from lpguide.geometry.transforms import check_rigid, make_transform

__all__ = ["MotionParams", "PatientMotion", "motion_params_from_scenario"]

#: Order of the child random streams spawned from the root seed.
_STREAMS = ("placement", "drift", "breathing")


@dataclass(frozen=True)
class MotionParams:
    """What the patient does, before any random draw.

    Attributes
    ----------
    world_T_mri0 : (4, 4) array_like, optional
        Placement of the patient at ``t = 0`` (maps ``mri`` coordinates into ``world``), mm;
        ``None`` means the identity. Must be rigid.
    placement_random_translation_mm : float
        Upper bound of an extra seeded random world translation of the placement, mm (0 = none).
    placement_random_rotation_deg : float
        Upper bound of an extra seeded random rotation of the placement about the ``mri`` origin,
        degrees (0 = none).
    drift_mm_per_min : float or (3,) array_like
        Slow translation drift: a ``world``-frame velocity vector, mm/min, or a magnitude (mm/min)
        whose direction is drawn uniformly on the sphere.
    drift_deg_per_min : float
        Slow rotation drift, degrees/min, about ``drift_axis_world`` through the pivot.
    drift_axis_world : (3,) array_like, optional
        Axis of the rotation drift in ``world``; ``None`` = drawn uniformly on the sphere.
    pivot_mri : (3,) array_like
        Point of the patient that the rotation drift turns about, ``mri`` mm (default origin).
    breathing_amplitude_mm : float
        Peak breathing displacement from the mean position, mm (0 = still; typical 1-3).
    breathing_period_s : float
        Breathing period, s (> 0).
    breathing_direction_mri : (3,) array_like, optional
        Direction of the breathing displacement in the ``mri`` frame (normalised); ``None`` = drawn:
        ``normalise([N(0, 0.1), 1, U(-0.5, 0.5)])``, mostly antero-posterior (+y posterior) with
        some supero-inferior.
    breathing_phase_deg : float, optional
        Phase ``phi`` of the breathing sine, degrees; ``None`` = drawn uniformly in [0, 360).
    seed : int, optional
        Root seed; ``None`` draws fresh entropy, which is recorded in
        :meth:`~PatientMotion.draw_params`.
    """

    world_T_mri0: ArrayLike | None = None
    placement_random_translation_mm: float = 0.0
    placement_random_rotation_deg: float = 0.0
    drift_mm_per_min: float | ArrayLike = 0.0
    drift_deg_per_min: float = 0.0
    drift_axis_world: ArrayLike | None = None
    pivot_mri: ArrayLike = field(default=(0.0, 0.0, 0.0))
    breathing_amplitude_mm: float = 0.0
    breathing_period_s: float = 4.0
    breathing_direction_mri: ArrayLike | None = None
    breathing_phase_deg: float | None = 0.0
    seed: int | None = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the parameters (lists and numbers)."""
        return {k: _jsonable(v) for k, v in asdict(self).items()}


def motion_params_from_scenario(
    scenario: Mapping[str, Any], seed: int | None = None
) -> MotionParams:
    """:class:`MotionParams` from a validated scenario dict (sections ``placement``, ``motion``).

    Parameters
    ----------
    scenario : mapping
        As returned by :func:`sim.scenario.validate` (``placement.translation_mm``,
        ``.rotation_deg`` (extrinsic xyz Euler, degrees), ``.random_translation_mm``,
        ``.random_rotation_deg``, ``motion.drift_mm_per_min`` (magnitude), ``.drift_deg_per_min``,
        ``.breathing_amplitude_mm``, ``.breathing_period_s``).
    seed : int, optional
        Seed of the motion streams; default the scenario's master ``seed``.
    """
    pl = scenario.get("placement", {})
    mo = scenario.get("motion", {})
    R = Rotation.from_euler("xyz", pl.get("rotation_deg", [0.0, 0.0, 0.0]), degrees=True)
    return MotionParams(
        world_T_mri0=make_transform(R.as_matrix(), pl.get("translation_mm", [0.0, 0.0, 0.0])),
        placement_random_translation_mm=float(pl.get("random_translation_mm", 0.0)),
        placement_random_rotation_deg=float(pl.get("random_rotation_deg", 0.0)),
        drift_mm_per_min=float(mo.get("drift_mm_per_min", 0.0)),
        drift_deg_per_min=float(mo.get("drift_deg_per_min", 0.0)),
        breathing_amplitude_mm=float(mo.get("breathing_amplitude_mm", 0.0)),
        breathing_period_s=float(mo.get("breathing_period_s", 4.0)),
        seed=int(scenario.get("seed", 0)) if seed is None else int(seed),
    )


class PatientMotion:
    """The true ``world_T_mri(t)`` of a rigid, drifting, breathing patient.

    Parameters
    ----------
    params : MotionParams
        The parameters; the random ones are drawn here, once.

    Notes
    -----
    After construction the motion is deterministic: :meth:`world_T_mri` is a pure function of
    ``t`` and the drawn values (:meth:`draw_params`).
    """

    def __init__(self, params: MotionParams | None = None):
        self.params = params if params is not None else MotionParams()
        self._drawn = _draw(self.params)
        self._unpack()

    @classmethod
    def from_draw_params(cls, drawn: Mapping[str, Any]) -> PatientMotion:
        """Replay a motion from a record written by :meth:`draw_params` (no random draw)."""
        self = cls.__new__(cls)
        self.params = None
        self._drawn = {k: drawn[k] for k in _DRAWN_KEYS}
        self._drawn["seed"] = drawn.get("seed")
        self._unpack()
        return self

    def _unpack(self) -> None:
        d = self._drawn
        self._T0 = check_rigid(np.asarray(d["world_T_mri0"], float), "world_T_mri0")
        self._v = np.asarray(d["drift_velocity_mm_per_s"], float).reshape(3)
        self._axis = np.asarray(d["drift_axis_world"], float).reshape(3)
        self._omega = np.radians(float(d["drift_deg_per_s"]))
        self._pivot_world = self._T0[:3, :3] @ np.asarray(d["pivot_mri"], float) + self._T0[:3, 3]
        self._A = float(d["breathing_amplitude_mm"])
        self._P = float(d["breathing_period_s"])
        self._dir = np.asarray(d["breathing_direction_mri"], float).reshape(3)
        self._phi = np.radians(float(d["breathing_phase_deg"]))

    def draw_params(self) -> dict[str, Any]:
        """JSON-ready record of every drawn value (and the seed), enough to replay the motion.

        Keys: ``seed`` (the root entropy actually used), ``streams`` (child stream names),
        ``world_T_mri0`` (4x4, mm), ``drift_velocity_mm_per_s`` (world, mm/s), ``drift_axis_world``
        (unit), ``drift_deg_per_s``, ``pivot_mri`` (mm), ``breathing_amplitude_mm``,
        ``breathing_period_s``, ``breathing_direction_mri`` (unit), ``breathing_phase_deg``.
        """
        out = {k: _jsonable(v) for k, v in self._drawn.items()}
        out["streams"] = list(_STREAMS)
        return out

    @property
    def world_T_mri0(self) -> np.ndarray:
        """The placement at ``t = 0`` (a copy), (4, 4)."""
        return self._T0.copy()

    @property
    def is_static(self) -> bool:
        """True when ``world_T_mri(t)`` does not depend on ``t`` (no drift, no breathing)."""
        return not (np.any(self._v) or self._omega or self._A)

    def world_T_mri(self, t: float | ArrayLike, breathing_scale: float = 1.0) -> np.ndarray:
        """The patient's true pose at time(s) ``t``.

        Parameters
        ----------
        t : float or (N,) array_like
            Time, s (the run's video clock; ``t = 0`` is the placement).
        breathing_scale : float
            The breathing's amplitude as a fraction of the spine's (1: the spine; a point of the
            skin that moves less with breathing, e.g. a patient reference, less).

        Returns
        -------
        world_T_mri : (4, 4) or (N, 4, 4) ndarray
            Maps ``mri`` coordinates (mm) into ``world`` (mm) at each time.
        """
        tt = np.asarray(t, dtype=float)
        scalar = tt.ndim == 0
        tt = tt.reshape(-1)
        n = len(tt)
        # breathing: mri-frame translation
        B = np.tile(np.eye(4), (n, 1, 1))
        s = float(breathing_scale) * self._A * np.sin(2.0 * np.pi * tt / self._P + self._phi)
        B[:, :3, 3] = s[:, None] * self._dir
        # drift: world-frame rotation about the pivot plus a translation
        R = Rotation.from_rotvec(np.outer(self._omega * tt, self._axis)).as_matrix()
        D = np.tile(np.eye(4), (n, 1, 1))
        D[:, :3, :3] = R
        D[:, :3, 3] = self._pivot_world - R @ self._pivot_world + tt[:, None] * self._v
        out = D @ self._T0 @ B
        return out[0] if scalar else out


# --------------------------------------------------------------------------------------------------

_DRAWN_KEYS = (
    "world_T_mri0",
    "drift_velocity_mm_per_s",
    "drift_axis_world",
    "drift_deg_per_s",
    "pivot_mri",
    "breathing_amplitude_mm",
    "breathing_period_s",
    "breathing_direction_mri",
    "breathing_phase_deg",
)


def _unit_sphere(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _unit(v: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {v!r}")
    return a / np.linalg.norm(a)


def _draw(p: MotionParams) -> dict[str, Any]:
    """Draw every random value of ``p``, each part from its own child stream, in a fixed order."""
    if p.breathing_period_s <= 0 or not np.isfinite(p.breathing_period_s):
        raise ValueError(f"breathing_period_s must be > 0, got {p.breathing_period_s}")
    if p.breathing_amplitude_mm < 0:
        raise ValueError(f"breathing_amplitude_mm must be >= 0, got {p.breathing_amplitude_mm}")
    root = np.random.SeedSequence(p.seed)
    rng = dict(zip(_STREAMS, (np.random.default_rng(s) for s in root.spawn(len(_STREAMS)))))

    # placement (always the same number of draws from its stream)
    g = rng["placement"]
    rot_axis, rot_u = _unit_sphere(g), g.uniform()
    tr_dir, tr_u = _unit_sphere(g), g.uniform()
    base = np.eye(4) if p.world_T_mri0 is None else check_rigid(p.world_T_mri0, "world_T_mri0")
    R_rand = Rotation.from_rotvec(rot_axis * np.radians(p.placement_random_rotation_deg) * rot_u)
    T0 = make_transform(
        R_rand.as_matrix() @ base[:3, :3],
        base[:3, 3] + tr_dir * p.placement_random_translation_mm * tr_u,
    )

    # drift
    g = rng["drift"]
    drift_dir, axis_draw = _unit_sphere(g), _unit_sphere(g)
    dm = np.asarray(p.drift_mm_per_min, dtype=float)
    if dm.ndim == 0:
        velocity = drift_dir * float(dm) / 60.0
    elif dm.shape == (3,):
        velocity = dm / 60.0
    else:
        raise ValueError(
            f"drift_mm_per_min must be a number or a 3-vector, got {p.drift_mm_per_min!r}"
        )
    axis = (axis_draw if p.drift_axis_world is None
            else _unit(p.drift_axis_world, "drift_axis_world"))

    # breathing
    g = rng["breathing"]
    bdir = np.array([0.1 * g.standard_normal(), 1.0, g.uniform(-0.5, 0.5)])
    bdir /= np.linalg.norm(bdir)
    phase = g.uniform(0.0, 360.0)
    if p.breathing_direction_mri is not None:
        bdir = _unit(p.breathing_direction_mri, "breathing_direction_mri")
    if p.breathing_phase_deg is not None:
        phase = float(p.breathing_phase_deg)

    return {
        "seed": int(root.entropy),
        "world_T_mri0": T0,
        "drift_velocity_mm_per_s": velocity,
        "drift_axis_world": axis,
        "drift_deg_per_s": float(p.drift_deg_per_min) / 60.0,
        "pivot_mri": np.asarray(p.pivot_mri, dtype=float).reshape(3),
        "breathing_amplitude_mm": float(p.breathing_amplitude_mm),
        "breathing_period_s": float(p.breathing_period_s),
        "breathing_direction_mri": bdir,
        "breathing_phase_deg": phase,
    }


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v
