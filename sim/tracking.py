"""The twin's Vicon: the three probe-cuff markers, with noise, occlusions and latency.

:class:`SimPoseSource` is a :class:`~lpguide.hardware.protocols.PoseSource` like the rig's Vicon
adapter. Given the probe's true pose ``world_T_probetip(t)`` (e.g.
:func:`sim.trajectory.world_pose_fn`) and the cuff geometry (:class:`ProbeCalibration`), it
computes every sample at construction, then serves them one by one.

Model
-----
- Sampling: true times ``t_i = t_start + i / rate_hz`` for ``i = 0 .. floor((t_end - t_start)
  * rate_hz)`` (s, the run's video clock).
- Markers: the true positions ``markers_in_world(world_T_probetip(t_i), calib)`` (mm, world) plus
  independent Gaussian noise of std ``marker_noise_mm`` per marker, per axis, per sample.
- Occlusion: each marker independently follows a two-state Markov chain (visible / occluded)
  whose stationary occluded fraction is ``occlusion_rate`` and whose occluded runs last
  ``occlusion_mean_run`` samples on average (geometric run lengths): per sample,
  ``P(occluded -> visible) = 1 / occlusion_mean_run`` and ``P(visible -> occluded) =
  occlusion_rate / ((1 - occlusion_rate) * occlusion_mean_run)``; the first sample starts in the
  stationary distribution. An occluded marker is reported with ``occluded = True`` and a NaN row;
  no sample is dropped.
- Latency: the tracker's timestamps run ``latency_ms`` ahead of the video clock: the sample that
  describes the probe at true time ``t_i`` carries ``timestamp_s = t_i + latency_ms / 1000``. A
  consumer pairing a video frame at time ``tau`` with the sample stamped ``tau`` thus gets the
  probe as it was at ``tau - latency``: the effect of a processing latency that is not
  subtracted (equivalently, a constant offset between the tracker and video clocks).
- Frame numbers: ``frame_number_offset + i`` (they do not start at 0, so no consumer mistakes
  them for sample indices).

- Patient reference (optional): three more markers fixed on the patient (``reference_fn`` gives
  their true world positions at each sample time), with the same noise and occlusion model,
  drawn from their own streams; reported after the cuff's markers, named ``reference_names``
  (``describe()["reference_markers"]``, which the recorder puts in ``session.json``).

Randomness: ``SeedSequence(seed).spawn(4)`` gives independent streams for the noise and the
occlusions of the cuff and of the reference (changing the occlusion rate does not change the
noise, and vice versa; adding a reference changes neither of the cuff's), each read by
``numpy.random.default_rng``; :meth:`SimPoseSource.describe` records the seed and the streams.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from lpguide.calibration import ProbeCalibration, markers_in_world, world_T_probetip
from lpguide.geometry.transforms import check_rigid
from lpguide.hardware.types import TrackerSample

__all__ = [
    "TrackingParams",
    "SimPoseSource",
    "true_marker_positions",
    "sample_times",
    "occlusion_runs",
    "tracking_params_from_scenario",
]

#: Order of the child random streams spawned from the seed.
STREAMS = ("noise", "occlusion", "reference_noise", "reference_occlusion")

PoseFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class TrackingParams:
    """Settings of the simulated Vicon.

    Attributes
    ----------
    rate_hz : float
        Sample rate, Hz (Vicon: 100).
    marker_noise_mm : float
        Standard deviation of the Gaussian noise per marker, per axis, mm (>= 0).
    occlusion_rate : float
        Fraction of marker samples occluded, in [0, 1): the stationary probability of the
        occluded state of each marker's Markov chain.
    occlusion_mean_run : float
        Mean length of an occlusion, samples (>= 1).
    latency_ms : float
        Offset of the tracker's timestamps against the video clock, ms: a sample describing the
        probe at true time ``t`` is stamped ``t + latency_ms / 1000`` (may be negative).
    frame_number_offset : int
        Frame number of the first sample (>= 0).
    rigid_body : str, optional
        If set, each sample's ``transforms`` holds ``{rigid_body: world_T_probetip}`` computed
        from its (noisy) markers, all-NaN when a marker is occluded (as the Vicon reports a
        segment it cannot solve). Default: no rigid body, markers only.
    seed : int, optional
        Root seed (``None`` = fresh entropy, recorded by ``describe()``).
    """

    rate_hz: float = 100.0
    marker_noise_mm: float = 0.15
    occlusion_rate: float = 0.0
    occlusion_mean_run: float = 5.0
    latency_ms: float = 0.0
    frame_number_offset: int = 1000
    rigid_body: str | None = None
    seed: int | None = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if not (np.isfinite(self.marker_noise_mm) and self.marker_noise_mm >= 0):
            raise ValueError(f"marker_noise_mm must be >= 0, got {self.marker_noise_mm}")
        if not 0.0 <= self.occlusion_rate < 1.0:
            raise ValueError(f"occlusion_rate must be in [0, 1), got {self.occlusion_rate}")
        if not self.occlusion_mean_run >= 1.0:
            raise ValueError(
                f"occlusion_mean_run must be >= 1 sample, got {self.occlusion_mean_run}"
            )
        if self.occlusion_rate / (1.0 - self.occlusion_rate) > self.occlusion_mean_run:
            raise ValueError(
                f"occlusion_rate {self.occlusion_rate} needs occlusion_mean_run >= "
                f"{self.occlusion_rate / (1 - self.occlusion_rate):.3g} samples"
            )
        if not np.isfinite(self.latency_ms):
            raise ValueError(f"latency_ms must be finite, got {self.latency_ms}")
        off = self.frame_number_offset
        if int(off) != off or off < 0:
            raise ValueError(f"frame_number_offset must be a whole number >= 0, "
                             f"got {self.frame_number_offset}")

    @property
    def clock_offset_s(self) -> float:
        """Tracker timestamp minus true (video-clock) time, s: ``latency_ms / 1000``."""
        return self.latency_ms / 1000.0

    @property
    def clock_offset_ms(self) -> float:
        """Tracker timestamp minus true (video-clock) time, ms (= ``latency_ms``)."""
        return float(self.latency_ms)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the settings."""
        return asdict(self)


def tracking_params_from_scenario(scenario: Mapping[str, Any], seed: int | None = None,
                                  **overrides: Any) -> TrackingParams:
    """:class:`TrackingParams` from a validated scenario's ``tracking`` section.

    Keys: ``tracking.rate_hz``, ``.marker_noise_mm``, ``.latency_ms``, ``.occlusion_rate``; the
    seed defaults to the scenario's master ``seed``; ``overrides`` set any other field.
    """
    tr = scenario.get("tracking", {})
    kw: dict[str, Any] = {
        k: float(tr[k])
        for k in ("rate_hz", "marker_noise_mm", "latency_ms", "occlusion_rate")
        if k in tr
    }
    kw["seed"] = int(scenario.get("seed", 0)) if seed is None else int(seed)
    kw.update(overrides)
    return TrackingParams(**kw)


def sample_times(t_start: float, t_end: float, rate_hz: float) -> np.ndarray:
    """True sample times ``t_start + i / rate_hz`` up to and including ``t_end`` (s), (N,)."""
    if not (np.isfinite(t_start) and np.isfinite(t_end)) or t_end < t_start:
        raise ValueError(f"need finite t_start <= t_end, got {t_start}, {t_end}")
    n = int(np.floor((t_end - t_start) * rate_hz + 1e-9)) + 1
    return t_start + np.arange(n) / rate_hz


def _eval_poses(fn: PoseFn, t: np.ndarray) -> np.ndarray:
    """``fn`` on all times at once if it is vectorised, else one call per time; (N, 4, 4)."""
    try:
        T = np.asarray(fn(t), dtype=float)
    except Exception:  # a scalar-only function; fall back to a loop
        T = None
    if T is None or T.shape != (len(t), 4, 4):
        T = np.stack([np.asarray(fn(float(x)), dtype=float) for x in t])
    return check_rigid(T, "world_T_probetip", atol=1e-6)


def true_marker_positions(
    world_T_probetip_fn: PoseFn | ArrayLike,
    calib: ProbeCalibration,
    times_s: ArrayLike | None = None,
) -> np.ndarray:
    """True (noise-free, never occluded) cuff marker positions, for the truth sidecar.

    Parameters
    ----------
    world_T_probetip_fn : callable or (N, 4, 4) array_like
        The probe's true pose, ``t (s) -> world_T_probetip`` ((4, 4), or (N, 4, 4) for an (N,)
        array), or the poses themselves (then ``times_s`` is not needed).
    calib : ProbeCalibration
        Cuff geometry (``markers_probetip``, mm).
    times_s : (N,) array_like, optional
        True times, s.

    Returns
    -------
    markers_world : (N, 3, 3) ndarray
        Markers 1, 2, 3 in ``world``, mm.
    """
    if callable(world_T_probetip_fn):
        if times_s is None:
            raise ValueError("times_s is needed with a pose function")
        poses = _eval_poses(world_T_probetip_fn, np.asarray(times_s, float).reshape(-1))
    else:
        poses = check_rigid(np.asarray(world_T_probetip_fn, float).reshape(-1, 4, 4),
                            "world_T_probetip")
    return markers_in_world(poses, calib)


def occlusion_runs(rng: np.random.Generator, n_samples: int, n_markers: int, rate: float,
                   mean_run: float) -> np.ndarray:
    """Occlusion mask (n_samples, n_markers) bool of independent two-state Markov chains.

    Built from alternating geometric run lengths (visible runs of mean ``(1 - rate) * mean_run
    / rate``, occluded runs of mean ``mean_run``), the first state drawn from the stationary
    distribution; exact for the chain described in the module docstring, and vectorised.
    """
    occ = np.zeros((n_samples, n_markers), dtype=bool)
    if rate <= 0.0 or n_samples == 0:
        return occ
    p_leave_occ = 1.0 / mean_run
    p_leave_vis = min(rate / ((1.0 - rate) * mean_run), 1.0)
    for j in range(n_markers):
        state = bool(rng.random() < rate)
        chunks: list[np.ndarray] = []
        states: list[np.ndarray] = []
        total = 0
        while total < n_samples:
            # enough pairs of runs for the expected remaining length, plus a margin
            pairs = int((n_samples - total) / (1.0 / p_leave_vis + mean_run)) + 8
            vis = rng.geometric(p_leave_vis, pairs)
            ocl = rng.geometric(p_leave_occ, pairs)
            first, second = (ocl, vis) if state else (vis, ocl)
            lengths = np.stack([first, second], axis=1).reshape(-1)
            chunks.append(lengths)
            states.append(np.tile([state, not state], pairs))
            total += int(lengths.sum())
        lengths = np.concatenate(chunks)
        flags = np.concatenate(states)
        occ[:, j] = np.repeat(flags, lengths)[:n_samples]
    return occ


class SimPoseSource:
    """Simulated Vicon tracker (a :class:`~lpguide.hardware.protocols.PoseSource`).

    Parameters
    ----------
    world_T_probetip_fn : callable
        The probe's true pose: ``t`` (s, video clock; float or (N,) array) -> ``world_T_probetip``
        ((4, 4) or (N, 4, 4), maps probetip mm into world mm). Called once, with all sample
        times, at construction (or once per time if it does not take arrays).
    calib : ProbeCalibration
        Cuff geometry: ``markers_probetip`` (mm) places the markers on the probe.
    params : TrackingParams, optional
        Noise, occlusion, latency, rate and seed (defaults: :class:`TrackingParams`).
    t_start, t_end : float
        First and last true sample time, s (``t_end`` included if on the grid).
    marker_names : sequence of str
        Names of markers 1, 2, 3 (in the order of ``calib.markers_probetip``).
    reference_fn : callable, optional
        A patient reference: ``t`` ((N,) s) -> its three markers' true positions in world,
        (N, 3, 3) mm. None: no reference.
    reference_names : sequence of str
        Names of the reference's markers.

    Notes
    -----
    ``read()`` serves the precomputed samples in order and ``None`` after the last one (and after
    :meth:`close`). The truth (:attr:`true_times_s`, :attr:`true_world_T_probetip`,
    :attr:`true_markers_mm`) is kept for the simulator's truth sidecar; the pipeline must only
    see the samples.
    """

    def __init__(
        self,
        world_T_probetip_fn: PoseFn,
        calib: ProbeCalibration,
        params: TrackingParams | None = None,
        t_start: float = 0.0,
        t_end: float = 60.0,
        marker_names: Sequence[str] = ("P1", "P2", "P3"),
        reference_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        reference_names: Sequence[str] = ("R1", "R2", "R3"),
    ):
        self.params = params if params is not None else TrackingParams()
        self.calib = calib
        self.marker_names = tuple(str(m) for m in marker_names)
        m = len(calib.markers_probetip)
        if len(self.marker_names) != m:
            raise ValueError(f"{len(self.marker_names)} marker names for {m} cuff markers")
        p = self.params
        self.t_start, self.t_end = float(t_start), float(t_end)

        # truth
        self._t = sample_times(self.t_start, self.t_end, p.rate_hz)
        n = len(self._t)
        self._poses = _eval_poses(world_T_probetip_fn, self._t)
        self._true_markers = markers_in_world(self._poses, calib)

        # random draws, one independent stream per purpose
        root = np.random.SeedSequence(p.seed)
        self._seed = int(root.entropy)
        g_noise, g_occ, g_rnoise, g_rocc = (np.random.default_rng(s) for s in root.spawn(len(STREAMS)))
        noise = p.marker_noise_mm * g_noise.standard_normal((n, m, 3))
        occ = occlusion_runs(g_occ, n, m, p.occlusion_rate, p.occlusion_mean_run)
        self.reference_names: tuple[str, ...] = ()
        if reference_fn is not None:
            self.reference_names = tuple(str(r) for r in reference_names)
            ref = np.asarray(reference_fn(self._t), float).reshape(n, len(self.reference_names), 3)
            self._true_markers = np.concatenate([self._true_markers, ref], axis=1)
            noise = np.concatenate([noise, p.marker_noise_mm * g_rnoise.standard_normal(ref.shape)], axis=1)
            occ = np.concatenate([occ, occlusion_runs(g_rocc, n, ref.shape[1], p.occlusion_rate,
                                                      p.occlusion_mean_run)], axis=1)
            self.marker_names = self.marker_names + self.reference_names

        # what the tracker reports
        pos = self._true_markers + noise
        pos[occ] = np.nan
        self._positions = pos
        self._occluded = occ
        self._timestamps = self._t + p.clock_offset_s
        self._frame_numbers = int(p.frame_number_offset) + np.arange(n)
        self._rigid = None
        if p.rigid_body is not None:
            self._rigid = world_T_probetip(pos[:, :m], calib, allow_nan=True)
        self._next = 0
        self._closed = False

    # ---- PoseSource

    def read(self) -> TrackerSample | None:
        """The next sample, or ``None`` at the end (and after :meth:`close`)."""
        if self._closed or self._next >= len(self._t):
            return None
        i = self._next
        self._next += 1
        transforms = {}
        if self._rigid is not None:
            transforms = {str(self.params.rigid_body): self._rigid[i].copy()}
        return TrackerSample(
            frame_number=int(self._frame_numbers[i]),
            timestamp_s=float(self._timestamps[i]),
            marker_names=self.marker_names,
            positions_mm=self._positions[i].copy(),
            occluded=self._occluded[i].copy(),
            transforms=transforms,
        )

    def describe(self) -> dict[str, Any]:
        """JSON-ready settings.

        Keys: ``kind`` ("sim"), ``marker_names``, ``rate_hz`` (requested), ``actual_rate_hz``
        (from the delivered timestamps), ``latency_ms`` and ``clock_offset_s`` (tracker stamp
        minus true time), ``marker_noise_mm``, ``occlusion_rate`` (requested),
        ``occluded_fraction`` (realised, over all marker samples), ``occlusion_mean_run``,
        ``frame_number_offset``, ``t_start_s``, ``t_end_s``, ``n_samples``,
        ``samples_delivered``, ``rigid_body``, ``seed`` (root entropy) and ``streams`` (child
        stream name -> ``SeedSequence`` spawn key).
        """
        p = self.params
        n = len(self._t)
        actual = float((n - 1) / (self._t[-1] - self._t[0])) if n > 1 else None
        return {
            "kind": "sim",
            "marker_names": list(self.marker_names),
            **({"reference_markers": list(self.reference_names)} if self.reference_names else {}),
            "rate_hz": float(p.rate_hz),
            "actual_rate_hz": actual,
            "latency_ms": float(p.latency_ms),
            "clock_offset_s": float(p.clock_offset_s),
            "marker_noise_mm": float(p.marker_noise_mm),
            "occlusion_rate": float(p.occlusion_rate),
            "occluded_fraction": float(self._occluded.mean()) if n else 0.0,
            "occlusion_mean_run": float(p.occlusion_mean_run),
            "frame_number_offset": int(p.frame_number_offset),
            "t_start_s": self.t_start,
            "t_end_s": self.t_end,
            "n_samples": int(n),
            "samples_delivered": int(self._next),
            "rigid_body": p.rigid_body,
            "seed": self._seed,
            "streams": {name: [k] for k, name in enumerate(STREAMS)},
        }

    def close(self) -> None:
        """End the stream (idempotent): ``read()`` returns ``None`` afterwards."""
        self._closed = True

    # ---- bulk access

    def __len__(self) -> int:
        return len(self._t)

    def arrays(self) -> dict[str, np.ndarray]:
        """All samples at once (copies), as the tracker reports them.

        Returns
        -------
        dict
            ``frame_number`` (N,) int, ``timestamp_s`` (N,) float (tracker clock),
            ``positions_mm`` (N, M, 3) (world, NaN where occluded), ``occluded`` (N, M) bool.
        """
        return {
            "frame_number": self._frame_numbers.copy(),
            "timestamp_s": self._timestamps.copy(),
            "positions_mm": self._positions.copy(),
            "occluded": self._occluded.copy(),
        }

    @property
    def true_times_s(self) -> np.ndarray:
        """True time (video clock, s) that each sample describes, (N,). Truth: sidecar only."""
        return self._t.copy()

    @property
    def true_world_T_probetip(self) -> np.ndarray:
        """True probe pose at each sample, (N, 4, 4). Truth: sidecar only."""
        return self._poses.copy()

    @property
    def true_markers_mm(self) -> np.ndarray:
        """True (noise-free) marker positions in world, (N, M, 3) mm. Truth: sidecar only."""
        return self._true_markers.copy()
