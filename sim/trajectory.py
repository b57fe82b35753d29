"""Probe trajectories of the twin: where the operator holds the probe, in the ``mri`` frame.

A :class:`Trajectory` is a list of timed poses ``mri_T_probetip`` (one per captured frame) with a
tag each (``"sweep"``, ``"landmark:L1"``, ..., ``"dynamic"``); between them the pose is
interpolated (:meth:`Trajectory.at`: spherical linear for the rotation, linear for the
translation). The probe's world pose follows from the patient motion::

    world_T_probetip(t) = world_T_mri(t) @ mri_T_probetip(t)

(:func:`world_pose_fn` builds that function for :class:`sim.tracking.SimPoseSource`).

Frames (``shared/conventions.md``): ``mri`` is DICOM LPS, mm (+x patient left, +y posterior,
+z superior); ``probetip`` has its origin at the centre of the transducer face, +x along the
array, +y along the beam (into the body), +z = x cross y (elevation). Times are seconds on the
video clock of the run.

The two protocols of the thesis:

- :func:`registration_sweep`: probe horizontal (array along the patient's left-right axis, beam
  anterior), its face on the skin over the midline, moved cranio-caudally from L1 to L5, stopping
  over L1-L4 for the landmark captures.
- :func:`dynamic_sweep`: probe vertical (array along the spine), over the interspinous spaces.

The probe face follows the skin: the contact point is where a ray cast along ``-y`` from above
hits ``phantom.skin``, and (with ``follow_skin``) the beam is the inward normal of a plane fitted
to the skin under the probe's footprint. The operator's hand adds, per frame, seeded white tremor
(a tangential shift of the contact point, std ``tremor_mm`` along mri x and z, and a rotation of
std ``tremor_deg`` about each probe axis) and a slow tilt (about the probe's x and z axes, an
AR(1) process of std ``tilt_deg`` and correlation time ``tilt_correlation_s``). Rotations turn
about the contact point, so the tip stays on the skin. Every draw comes from an independent child
stream of ``SeedSequence(seed)`` and is recorded in ``Trajectory.params["drawn"]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation, Slerp

from lpguide.calibration import GE_9L_FIELD_WIDTH_MM
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import check_rigid
from lpguide.landmarks import level_sort_key
from sim.phantom.model import Phantom

__all__ = [
    "Trajectory",
    "registration_sweep",
    "dynamic_sweep",
    "world_pose_fn",
    "skin_contact_points",
    "SKIN_MISS_ERROR",
]

LUMBAR = ("L1", "L2", "L3", "L4", "L5")
#: Levels with a landmark capture by default (the thesis' initial-alignment levels).
DEFAULT_LANDMARK_LEVELS = ("L1", "L2", "L3", "L4")
DEFAULT_DYNAMIC_TARGETS = ("L2/L3", "L3/L4", "L4/L5")
#: Default probe footprint on the skin: (along the array, along the elevation), mm.
DEFAULT_FOOTPRINT_MM = (GE_9L_FIELD_WIDTH_MM, 10.0)
SKIN_MISS_ERROR = "the probe left the skin: no skin under the contact point"


# --------------------------------------------------------------------------------------------------
# The trajectory record


@dataclass
class Trajectory:
    """Timed probe poses in the ``mri`` frame, with a tag per pose.

    Attributes
    ----------
    times_s : (N,) ndarray
        Pose times, s, strictly increasing (the frame capture times).
    poses : (N, 4, 4) ndarray
        ``mri_T_probetip`` at each time: maps probetip coordinates (mm) into ``mri`` (mm).
    tags : list of str
        One tag per pose: ``"sweep"``, ``"landmark:L1"`` ... ``"landmark:L4"``, ``"dynamic"``.
    params : dict
        How it was made: the function's arguments, the seed, and every drawn value
        (``params["drawn"]``), JSON-ready after :meth:`to_dict`.
    """

    times_s: np.ndarray
    poses: np.ndarray
    tags: list[str]
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=float).reshape(-1)
        self.poses = check_rigid(np.asarray(self.poses, dtype=float), "mri_T_probetip", atol=1e-6)
        self.tags = [str(t) for t in self.tags]
        n = len(self.times_s)
        if n == 0:
            raise ValueError("a trajectory needs at least one pose")
        if self.poses.shape != (n, 4, 4) or len(self.tags) != n:
            raise ValueError(
                f"times ({n}), poses {self.poses.shape} and tags ({len(self.tags)}) disagree"
            )
        if n > 1 and not np.all(np.diff(self.times_s) > 0):
            raise ValueError("trajectory times must strictly increase")

    def __len__(self) -> int:
        return len(self.times_s)

    @property
    def t_start_s(self) -> float:
        """Time of the first pose, s."""
        return float(self.times_s[0])

    @property
    def t_end_s(self) -> float:
        """Time of the last pose, s."""
        return float(self.times_s[-1])

    def indices(self, tag: str) -> np.ndarray:
        """Indices of the poses whose tag is ``tag``, or starts with ``tag`` if it ends in ``:``."""
        match = (lambda s: s.startswith(tag)) if tag.endswith(":") else (lambda s: s == tag)
        return np.array([i for i, s in enumerate(self.tags) if match(s)], dtype=int)

    def landmark_captures(self) -> dict[str, np.ndarray]:
        """Level (``"L1"`` ...) -> indices of its landmark-capture poses, cranial to caudal."""
        out: dict[str, list[int]] = {}
        for i, s in enumerate(self.tags):
            if s.startswith("landmark:"):
                out.setdefault(s.split(":", 1)[1], []).append(i)
        return {k: np.array(out[k]) for k in sorted(out, key=level_sort_key)}

    def at(self, t: float | ArrayLike) -> np.ndarray:
        """Interpolated ``mri_T_probetip`` at time(s) ``t``.

        Rotations are interpolated by slerp, translations linearly, between the two poses around
        ``t``; before the first and after the last pose the end pose is held.

        Parameters
        ----------
        t : float or (M,) array_like
            Time(s), s.

        Returns
        -------
        mri_T_probetip : (4, 4) or (M, 4, 4) ndarray
        """
        tt = np.asarray(t, dtype=float)
        scalar = tt.ndim == 0
        tt = np.clip(tt.reshape(-1), self.times_s[0], self.times_s[-1])
        out = np.tile(np.eye(4), (len(tt), 1, 1))
        if len(self) == 1:
            out[:] = self.poses[0]
        else:
            slerp = Slerp(self.times_s, Rotation.from_matrix(self.poses[:, :3, :3]))
            out[:, :3, :3] = slerp(tt).as_matrix()
            for k in range(3):
                out[:, k, 3] = np.interp(tt, self.times_s, self.poses[:, k, 3])
        return out[0] if scalar else out

    def shifted(self, dt_s: float) -> Trajectory:
        """The same trajectory ``dt_s`` seconds later."""
        params = dict(self.params, t_shift_s=float(self.params.get("t_shift_s", 0.0)) + dt_s)
        return Trajectory(self.times_s + dt_s, self.poses.copy(), list(self.tags), params)

    @staticmethod
    def concatenate(parts: Sequence[Trajectory], gap_s: float = 10.0) -> Trajectory:
        """One trajectory of ``parts`` in sequence, each starting ``gap_s`` s after the previous.

        Every part after the first is shifted in time so that its first pose comes ``gap_s``
        seconds after the previous part's last pose; between parts :meth:`at` interpolates.
        """
        if not parts:
            raise ValueError("nothing to concatenate")
        if gap_s <= 0:
            raise ValueError(f"gap_s must be > 0, got {gap_s}")
        out = [parts[0]]
        for p in parts[1:]:
            out.append(p.shifted(out[-1].t_end_s + gap_s - p.t_start_s))
        return Trajectory(
            np.concatenate([p.times_s for p in out]),
            np.concatenate([p.poses for p in out]),
            [s for p in out for s in p.tags],
            {"kind": "concatenation", "gap_s": float(gap_s), "parts": [p.params for p in out]},
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: frame, units, times, poses (nested lists), tags and params."""
        return {
            "frame": "mri",
            "transform": "mri_T_probetip",
            "units": {"time": "s", "length": "mm"},
            "times_s": self.times_s.tolist(),
            "poses": self.poses.tolist(),
            "tags": list(self.tags),
            "params": _jsonable(self.params),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Trajectory:
        """Rebuild from :meth:`to_dict` output."""
        return cls(np.asarray(d["times_s"]), np.asarray(d["poses"]), list(d["tags"]),
                   dict(d.get("params", {})))


def world_pose_fn(
    trajectory: Trajectory,
    world_T_mri: Callable[[np.ndarray], np.ndarray] | ArrayLike | Any,
) -> Callable[[float | ArrayLike], np.ndarray]:
    """The probe's true world pose as a function of time, for :class:`sim.tracking.SimPoseSource`.

    Parameters
    ----------
    trajectory : Trajectory
        ``mri_T_probetip(t)``.
    world_T_mri : PatientMotion, callable or (4, 4) array_like
        The patient pose: an object with a ``world_T_mri(t)`` method (e.g.
        :class:`sim.motion.PatientMotion`), a function ``t -> (4, 4) or (N, 4, 4)``, or a fixed
        transform.

    Returns
    -------
    f : callable
        ``f(t) = world_T_mri(t) @ trajectory.at(t)``: (4, 4) for a scalar ``t`` (s), (N, 4, 4) for
        an (N,) array; maps probetip mm into world mm.
    """
    if hasattr(world_T_mri, "world_T_mri"):
        motion = world_T_mri.world_T_mri
    elif callable(world_T_mri):
        motion = world_T_mri
    else:
        fixed = check_rigid(np.asarray(world_T_mri, dtype=float), "world_T_mri")
        motion = lambda t: np.broadcast_to(fixed, np.shape(t) + (4, 4))  # noqa: E731

    def f(t: float | ArrayLike) -> np.ndarray:
        return motion(t) @ trajectory.at(t)

    return f


# --------------------------------------------------------------------------------------------------
# Skin geometry


def _skin_scene(phantom: Phantom) -> tuple[MeshScene, float]:
    return MeshScene({"skin": phantom.skin}), float(phantom.skin.bounds[1][1]) + 50.0


def skin_contact_points(phantom_or_scene: Phantom | MeshScene, xz: ArrayLike,
                        y_above: float | None = None) -> np.ndarray:
    """Skin points under ``(x, z)`` positions: first hit of rays cast along ``-y`` from above.

    Parameters
    ----------
    phantom_or_scene : Phantom or MeshScene
        The phantom (its ``skin`` is used) or a scene of the skin alone.
    xz : (N, 2) array_like
        Lateral (x) and superior (z) coordinates in ``mri``, mm.
    y_above : float, optional
        Height the rays start from (default: 50 mm above the skin's bounding box; needed with a
        scene).

    Returns
    -------
    points : (N, 3) ndarray, ``mri`` mm.

    Raises
    ------
    ValueError
        A ray misses the skin (the position is off the phantom).
    """
    if isinstance(phantom_or_scene, MeshScene):
        if y_above is None:
            raise ValueError("y_above is needed with a MeshScene")
        scene = phantom_or_scene
    else:
        scene, y0 = _skin_scene(phantom_or_scene)
        y_above = y0 if y_above is None else y_above
    pts, hit = _cast_down(scene, np.asarray(xz, dtype=float).reshape(-1, 2), y_above)
    if not hit.all():
        i = int(np.flatnonzero(~hit)[0])
        where = np.asarray(xz, dtype=float).reshape(-1, 2)[i].tolist()
        raise ValueError(f"{SKIN_MISS_ERROR} at x, z = {where} mm")
    return pts


def _cast_down(scene: MeshScene, xz: np.ndarray, y_above: float) -> tuple[np.ndarray, np.ndarray]:
    """Rays along -y from ``(x, y_above, z)``: hit points (NaN where missed) and a hit mask."""
    origins = np.stack([xz[..., 0], np.full(xz.shape[:-1], y_above), xz[..., 1]], axis=-1)
    dist, _ = scene.first_hit(origins.reshape(-1, 3), np.array([0.0, -1.0, 0.0]))
    dist = dist.reshape(xz.shape[:-1])
    hit = np.isfinite(dist)
    pts = origins.copy()
    pts[..., 1] = np.where(hit, y_above - dist, np.nan)
    return pts, hit


def _skin_normals(scene: MeshScene, y_above: float, centres_xz: np.ndarray, array_xz: np.ndarray,
                  footprint_mm: tuple[float, float]) -> np.ndarray:
    """Outward (+y) unit normals of planes fitted to the skin under each probe footprint.

    ``centres_xz`` (N, 2), ``array_xz`` (N, 2) unit directions of the array in the x-z plane.
    Footprint samples that miss the skin are left out; with fewer than 3 left the normal is +y.
    """
    elev_xz = np.stack([-array_xz[:, 1], array_xz[:, 0]], axis=1)
    u = np.linspace(-0.5, 0.5, 9) * footprint_mm[0]
    w = np.linspace(-0.5, 0.5, 3) * footprint_mm[1]
    uu, ww = (a.reshape(-1) for a in np.meshgrid(u, w, indexing="ij"))
    grid = (centres_xz[:, None, :] + uu[None, :, None] * array_xz[:, None, :]
            + ww[None, :, None] * elev_xz[:, None, :])  # (N, K, 2)
    pts, hit = _cast_down(scene, grid, y_above)
    normals = np.tile([0.0, 1.0, 0.0], (len(centres_xz), 1))
    full = hit.all(axis=1)
    if full.any():
        P = pts[full] - pts[full].mean(axis=1, keepdims=True)
        normals[full] = np.linalg.svd(P)[2][:, -1, :]
    for i in np.flatnonzero(~full & (hit.sum(axis=1) >= 3)):  # rare: footprint over an edge
        P = pts[i, hit[i]] - pts[i, hit[i]].mean(axis=0)
        normals[i] = np.linalg.svd(P)[2][-1]
    normals *= np.where(normals[:, 1:2] < 0, -1.0, 1.0)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _poses_on_skin(
    phantom: Phantom,
    centres_xz: np.ndarray,
    array_dir: np.ndarray,
    rotvec_probe_rad: np.ndarray,
    follow_skin: bool,
    footprint_mm: tuple[float, float],
) -> np.ndarray:
    """``mri_T_probetip`` (N, 4, 4) with the tip on the skin under ``centres_xz``.

    The nominal frame has the beam (+y) along the inward skin normal (or exactly -y), the array
    (+x) along ``array_dir`` (N, 3) made orthogonal to the beam, +z = x cross y; then it is
    turned by ``rotvec_probe_rad`` (N, 3), rotation vectors in the probe's own axes, about the tip.
    """
    scene, y_above = _skin_scene(phantom)
    contact = skin_contact_points(scene, centres_xz, y_above)
    if follow_skin:
        a_xz = array_dir[:, [0, 2]]
        a_xz = a_xz / np.linalg.norm(a_xz, axis=1, keepdims=True)
        normal = _skin_normals(scene, y_above, centres_xz, a_xz, footprint_mm)
    else:
        normal = np.tile([0.0, 1.0, 0.0], (len(centres_xz), 1))
    beam = -normal
    x = array_dir - np.sum(array_dir * beam, axis=1, keepdims=True) * beam
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, beam)
    R0 = np.stack([x, beam, z], axis=2)  # columns: probe axes in mri
    R = R0 @ Rotation.from_rotvec(rotvec_probe_rad).as_matrix()
    T = np.tile(np.eye(4), (len(contact), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = contact
    return T


# --------------------------------------------------------------------------------------------------
# Random hand motion


def _ar1(rng: np.random.Generator, n: int, k: int, std: float, dt: float, tau: float) -> np.ndarray:
    """Stationary AR(1) series (n, k) of standard deviation ``std`` and correlation time ``tau``."""
    eps = rng.standard_normal((n, k))
    a = math.exp(-dt / tau) if tau > 0 else 0.0
    s = math.sqrt(1.0 - a * a)
    # x_0 = eps_0, x_i = a x_(i-1) + s eps_i (stationary, unit variance)
    out, _ = lfilter([s], [1.0, -a], eps, axis=0, zi=(1.0 - s) * eps[:1])
    return std * out


def _hand(seed: int | None, n: int, dt: float, tremor_mm: float, tremor_deg: float,
          tilt_deg: float, tilt_correlation_s: float, extra_streams: int = 0
          ) -> tuple[dict[str, np.ndarray], dict[str, Any], list[np.random.Generator]]:
    """Draw the hand's tremor and tilt for ``n`` frames; returns draws, seed record, extra rngs."""
    root = np.random.SeedSequence(seed)
    g_tremor, g_tilt, *extra = (np.random.default_rng(s) for s in root.spawn(2 + extra_streams))
    drawn = {
        "tremor_shift_xz_mm": tremor_mm * g_tremor.standard_normal((n, 2)),
        "tremor_rotvec_deg": tremor_deg * g_tremor.standard_normal((n, 3)),
        "tilt_xz_deg": _ar1(g_tilt, n, 2, tilt_deg, dt, tilt_correlation_s),
    }
    return drawn, {"seed": int(root.entropy)}, extra


def _rotvec_probe_rad(drawn: dict[str, np.ndarray]) -> np.ndarray:
    rv = drawn["tremor_rotvec_deg"].copy()
    rv[:, 0] += drawn["tilt_xz_deg"][:, 0]  # tilt about the array axis (elevational)
    rv[:, 2] += drawn["tilt_xz_deg"][:, 1]  # rock about the elevation axis (in-plane)
    return np.radians(rv)


def _midline_x(phantom: Phantom) -> Callable[[np.ndarray], np.ndarray]:
    """Lateral position (mri x, mm) of the midline as a function of z, from the canal points."""
    mp = np.asarray(phantom.landmarks.midline_points, dtype=float).reshape(-1, 3)
    if len(mp) == 0:
        return lambda z: np.zeros_like(np.asarray(z, float))
    order = np.argsort(mp[:, 2])
    zs, xs = mp[order, 2], mp[order, 0]
    return lambda z: np.interp(z, zs, xs)


# --------------------------------------------------------------------------------------------------
# Protocols


def registration_sweep(
    phantom: Phantom,
    *,
    speed_mm_s: float = 2.0,
    frame_rate_hz: float = 0.5,
    landmark_levels: Sequence[str] | None = None,
    landmark_source: str = "alignment_centres",
    dwell_frames: int = 2,
    margin_mm: float = 10.0,
    tremor_mm: float = 0.3,
    tremor_deg: float = 0.5,
    tilt_deg: float = 1.5,
    tilt_correlation_s: float = 10.0,
    follow_skin: bool = True,
    footprint_mm: tuple[float, float] = DEFAULT_FOOTPRINT_MM,
    t_start_s: float = 0.0,
    seed: int | None = 0,
    return_pass: bool = False,
    landmark_offset_mm: float = 0.0,
) -> Trajectory:
    """The horizontal registration sweep from L1 to L5 with landmark captures over L1-L4.

    The probe is horizontal (array along mri +x, the patient's left; beam anterior, ``-y``, or
    along the inward skin normal with ``follow_skin``), its face centre on the skin over the
    midline. It starts ``margin_mm`` cranial of the most cranial lumbar level (spinous tip or
    landmark) and moves caudally at ``speed_mm_s``, one frame every ``1 / frame_rate_hz`` s, to
    ``margin_mm`` caudal of the most caudal lumbar spinous tip. Over each landmark level it stops
    (the last step before it is shortened so that it arrives exactly) for ``dwell_frames`` frames
    centred over the landmark's ``(x, z)``, tagged ``"landmark:<level>"``; the others are tagged
    ``"sweep"``.

    Parameters
    ----------
    phantom : Phantom
    speed_mm_s : float
        Probe speed along the midline between stops, mm/s.
    frame_rate_hz : float
        Frame capture rate, Hz (the thesis: 0.5); one pose per frame.
    landmark_levels : sequence of str, optional
        Levels with a landmark capture; default those of L1-L4 that have a landmark in
        ``landmark_source``. ``[]`` = none. A listed level without a landmark is an error.
    landmark_source : {"alignment_centres", "spinous_tips"}
        Which landmark the capture is centred over (its x and z; the probe sits on the skin).
    dwell_frames : int
        Frames per landmark capture (>= 1).
    margin_mm : float
        How far the sweep extends beyond the first and last levels, mm.
    tremor_mm, tremor_deg : float
        Standard deviation of the per-frame white tremor: tangential shift (mm, along mri x and
        z) and rotation (degrees, about each probe axis).
    tilt_deg, tilt_correlation_s : float
        Standard deviation (degrees) and correlation time (s) of the slow tilt about the probe's x
        and z axes.
    follow_skin : bool
        Beam along the inward normal of the skin under the footprint (True) or exactly ``-y``.
    footprint_mm : (float, float)
        Probe face size (along the array, along the elevation), mm, for the skin-normal fit.
    t_start_s : float
        Time of the first frame, s.
    seed : int, optional
        Root seed of the hand's random draws (``None`` = fresh entropy, recorded).
    return_pass : bool
        After the caudal end, sweep back cranially at the same speed to the start (no landmark
        stops; tagged ``"sweep"``). Every level is then seen twice, at times whose mean is the
        same for all of them, so that a patient drifting during the sweep moves the
        registration instead of turning it, and the sweep's halves (the two passes) differ by the
        drift itself (:func:`lpguide.registration.repeatability.split_sweep`).

    landmark_offset_mm : float
        How far from its landmark the operator holds the probe for each capture, mm: each
        capture's centre moves this far along the skin (x and z) in its own seeded direction
        (drawn from ``seed`` apart from the hand's tremor, so 0 leaves every other draw alone).
        The probe is placed by eye over a spinous process: 3-5 mm off is usual.

    Returns
    -------
    Trajectory
        Poses ``mri_T_probetip`` at ``t_start_s + k / frame_rate_hz``.

    Raises
    ------
    ValueError
        A requested level has no landmark, or the sweep leaves the skin.
    """
    if speed_mm_s <= 0 or frame_rate_hz <= 0 or dwell_frames < 1:
        raise ValueError("speed_mm_s and frame_rate_hz must be > 0 and dwell_frames >= 1")
    lm = phantom.landmarks
    if landmark_source not in ("alignment_centres", "spinous_tips"):
        raise ValueError(f"landmark_source must be 'alignment_centres' or 'spinous_tips', "
                         f"got {landmark_source!r}")
    source: dict[str, np.ndarray] = getattr(lm, landmark_source)
    if landmark_levels is None:
        landmark_levels = [k for k in DEFAULT_LANDMARK_LEVELS if k in source]
    missing = [k for k in landmark_levels if k not in source]
    if missing:
        raise ValueError(f"no {landmark_source} landmark for level(s) {missing} "
                         f"(available: {sorted(source, key=level_sort_key)})")
    levels = sorted(landmark_levels, key=level_sort_key)
    tips = [np.asarray(lm.spinous_tips[k], float) for k in LUMBAR if k in lm.spinous_tips]
    stops = [np.asarray(source[k], float) for k in levels]
    if not tips:
        raise ValueError("the phantom has no lumbar spinous tips to sweep over")
    z_top = max(p[2] for p in tips + stops) + margin_mm
    z_bottom = min(p[2] for p in tips + stops) - margin_mm

    # frame positions (x, z) and tags: constant speed, shortened steps into each stop
    ds = speed_mm_s / frame_rate_hz
    mid_x = _midline_x(phantom)
    zs: list[float] = [z_top]
    xs: list[float | None] = [None]
    tags = ["sweep"]
    z_here = z_top
    offsets = np.zeros((len(stops), 2))
    if landmark_offset_mm > 0 and stops:
        rng = np.random.default_rng(np.random.SeedSequence(None if seed is None else [int(seed), 0x1A4D]))
        ang = rng.uniform(0.0, 2.0 * math.pi, len(stops))
        offsets = landmark_offset_mm * np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (dx, dz)
    legs = [(p[2] + o[1], p[0] + o[0], f"landmark:{k}") for k, p, o in zip(levels, stops, offsets)]
    for target_z, target_x, tag in [*legs, (z_bottom, None, "sweep")]:
        length = z_here - target_z
        n_steps = max(int(math.ceil(length / ds - 1e-9)), 0)
        for k in range(1, n_steps):
            zs.append(z_here - k * ds)
            xs.append(None)
            tags.append("sweep")
        reps = dwell_frames if tag != "sweep" else 1
        if n_steps == 0 and tag == "sweep":
            reps = 0
        for _ in range(reps):
            zs.append(float(target_z))
            xs.append(None if target_x is None else float(target_x))
            tags.append(tag)
        z_here = float(target_z)
    if return_pass:  # back up to the start at the same speed, without stops
        n_back = max(int(math.ceil((z_top - z_here) / ds - 1e-9)), 1)
        for k in range(1, n_back + 1):
            zs.append(min(z_here + k * ds, z_top))
            xs.append(None)
            tags.append("sweep")
    z_arr = np.asarray(zs)
    x_arr = np.array([mid_x(z) if x is None else x for x, z in zip(xs, zs)], dtype=float)
    n = len(z_arr)
    dt = 1.0 / frame_rate_hz

    drawn, seed_rec, _ = _hand(seed, n, dt, tremor_mm, tremor_deg, tilt_deg, tilt_correlation_s)
    centres = np.stack([x_arr, z_arr], axis=1) + drawn["tremor_shift_xz_mm"]
    array_dir = np.tile([1.0, 0.0, 0.0], (n, 1))
    poses = _poses_on_skin(phantom, centres, array_dir, _rotvec_probe_rad(drawn), follow_skin,
                           footprint_mm)
    params = {
        "kind": "registration_sweep",
        "return_pass": bool(return_pass),
        "phantom": phantom.name,
        "speed_mm_s": speed_mm_s,
        "frame_rate_hz": frame_rate_hz,
        "landmark_levels": levels,
        "landmark_source": landmark_source,
        "landmark_offset_mm": float(landmark_offset_mm),
        "landmark_offsets_xz_mm": {k: [round(float(v), 4) for v in o] for k, o in zip(levels, offsets)},
        "dwell_frames": dwell_frames,
        "margin_mm": margin_mm,
        "tremor_mm": tremor_mm,
        "tremor_deg": tremor_deg,
        "tilt_deg": tilt_deg,
        "tilt_correlation_s": tilt_correlation_s,
        "follow_skin": follow_skin,
        "footprint_mm": list(footprint_mm),
        "t_start_s": t_start_s,
        **seed_rec,
        "streams": ["tremor", "tilt"],
        "nominal_centres_xz_mm": np.stack([x_arr, z_arr], axis=1),
        "drawn": drawn,
    }
    return Trajectory(t_start_s + dt * np.arange(n), poses, tags, params)


def dynamic_sweep(
    phantom: Phantom,
    n_frames: int = 44,
    *,
    targets: Sequence[str] | str | None = None,
    frame_rate_hz: float = 0.5,
    margin_mm: float = 10.0,
    lateral_jitter_mm: float = 1.0,
    jitter_correlation_s: float = 10.0,
    tremor_mm: float = 0.3,
    tremor_deg: float = 0.5,
    tilt_deg: float = 1.5,
    tilt_correlation_s: float = 10.0,
    follow_skin: bool = True,
    footprint_mm: tuple[float, float] = DEFAULT_FOOTPRINT_MM,
    t_start_s: float = 0.0,
    seed: int | None = 0,
    transverse_every: int = 0,
) -> Trajectory:
    """The vertical dynamic sweep over the interspinous spaces (the thesis: 44 frames).

    The probe is vertical: its array along the spine (``landmarks.midline_direction``, pointing
    caudal, made orthogonal to the beam), the beam anterior (or along the inward skin normal),
    the face centre on the skin over the midline. It moves caudally at constant speed over
    ``n_frames`` frames from ``margin_mm`` cranial of the first target to ``margin_mm`` caudal of
    the last, with a slow seeded lateral jitter (AR(1), std ``lateral_jitter_mm``, correlation
    time ``jitter_correlation_s``) besides the hand's tremor and tilt. Every pose is tagged
    ``"dynamic"``.

    Parameters
    ----------
    phantom : Phantom
    n_frames : int
        Number of frames (>= 1).
    targets : sequence of str or "all", optional
        Interspinous spaces to cover (keys of ``landmarks.interspinous_targets``); default
        L2/L3, L3/L4 and L4/L5 (those present; all of them if none is).
    frame_rate_hz, margin_mm, tremor_mm, tremor_deg, tilt_deg, tilt_correlation_s : float
        As in :func:`registration_sweep`.
    follow_skin, footprint_mm, t_start_s, seed
        As in :func:`registration_sweep`.
    lateral_jitter_mm, jitter_correlation_s : float
        Standard deviation (mm, along mri x) and correlation time (s) of the lateral jitter.
    transverse_every : int
        Every ``transverse_every``-th frame (0: none) the probe is turned horizontal (array
        across the spine) at the same place: a transverse view that sees the lateral motion the
        sagittal frames cannot.

    Returns
    -------
    Trajectory
    """
    if n_frames < 1 or frame_rate_hz <= 0:
        raise ValueError("n_frames must be >= 1 and frame_rate_hz > 0")
    lm = phantom.landmarks
    avail = sorted(lm.interspinous_targets, key=lambda k: level_sort_key(k.split("/")[0]))
    if not avail:
        raise ValueError("the phantom has no interspinous targets")
    if targets is None:
        chosen = [k for k in DEFAULT_DYNAMIC_TARGETS if k in lm.interspinous_targets] or avail
    elif isinstance(targets, str):
        if targets != "all":
            raise ValueError(f"targets must be a list of spaces or 'all', got {targets!r}")
        chosen = avail
    else:
        chosen = list(targets)
        missing = [k for k in chosen if k not in lm.interspinous_targets]
        if missing:
            raise ValueError(f"no interspinous target {missing} (available: {avail})")
    pts = np.array([lm.interspinous_targets[k] for k in chosen], dtype=float)
    z = np.linspace(pts[:, 2].max() + margin_mm, pts[:, 2].min() - margin_mm, n_frames)
    dt = 1.0 / frame_rate_hz

    drawn, seed_rec, (g_lat,) = _hand(seed, n_frames, dt, tremor_mm, tremor_deg, tilt_deg,
                                      tilt_correlation_s, extra_streams=1)
    drawn["lateral_jitter_mm"] = _ar1(g_lat, n_frames, 1, lateral_jitter_mm, dt,
                                      jitter_correlation_s)[:, 0]
    x = _midline_x(phantom)(z)
    centres = np.stack([x + drawn["lateral_jitter_mm"], z], axis=1) + drawn["tremor_shift_xz_mm"]
    d = np.asarray(lm.midline_direction, dtype=float).reshape(3)
    d = d / np.linalg.norm(d)
    if abs(d[1]) > 0.9:
        raise ValueError(f"midline_direction {d.tolist()} is nearly antero-posterior")
    dirs = np.tile(d, (n_frames, 1))
    if transverse_every > 0:
        dirs[transverse_every - 1::transverse_every] = [1.0, 0.0, 0.0]  # across the spine
    poses = _poses_on_skin(phantom, centres, dirs, _rotvec_probe_rad(drawn), follow_skin, footprint_mm)
    params = {
        "kind": "dynamic_sweep",
        "transverse_every": int(transverse_every),
        "phantom": phantom.name,
        "n_frames": n_frames,
        "targets": chosen,
        "frame_rate_hz": frame_rate_hz,
        "margin_mm": margin_mm,
        "lateral_jitter_mm": lateral_jitter_mm,
        "jitter_correlation_s": jitter_correlation_s,
        "tremor_mm": tremor_mm,
        "tremor_deg": tremor_deg,
        "tilt_deg": tilt_deg,
        "tilt_correlation_s": tilt_correlation_s,
        "follow_skin": follow_skin,
        "footprint_mm": list(footprint_mm),
        "t_start_s": t_start_s,
        **seed_rec,
        "streams": ["tremor", "tilt", "lateral"],
        "nominal_centres_xz_mm": np.stack([x, z], axis=1),
        "drawn": drawn,
    }
    return Trajectory(t_start_s + dt * np.arange(n_frames), poses, ["dynamic"] * n_frames, params)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v
