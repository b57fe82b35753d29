"""The live session's state machine: sweep, registration, verification, guidance, one frame at a time.

States (:data:`STATES`), as the user sees them:

``waiting``
    Frames are shown; nothing is collected. The user starts the registration sweep
    (:meth:`LiveSession.start_sweep`); after a failed registration the session comes back here
    with the reason.
``acquiring``
    The registration sweep: every frame is kept (its B-mode crop, markers and times, in memory:
    :class:`~lpguide.dataset.MemoryDataset`). :meth:`LiveSession.mark_landmark` marks the next
    frame as the capture of a level's landmark (the probe held over its spinous process).
    :meth:`LiveSession.end_sweep` ends it.
``registering``
    :func:`lpguide.pipeline.prepare_session` and :func:`~lpguide.pipeline.register_session` on
    the sweep, exactly as ``lpguide process`` runs them, in a background thread; frames are shown
    meanwhile without guidance.
``review``
    The registration is done and its quality shown; on the rig the user accepts it
    (:meth:`LiveSession.accept`) or sweeps again. ``auto_accept`` (the twin) skips this.
``verifying`` / ``guiding`` / ``withheld``
    Every frame goes through :meth:`~lpguide.pipeline.DynamicGuidance.frame_markers`: the
    guidance gate first verifies the registration over a run of good frames (``verifying``),
    then draws the safe regions (``guiding``) or withholds them with the reason (``withheld``).
``lost``
    The per-frame refinement lost the registration: guidance stays withheld until a new sweep.

Each frame's phase in a recording (:mod:`lpguide.live.recording`) is ``registration`` (a sweep
frame), ``dynamic`` (guided) or ``idle`` (shown only), so that ``lpguide process`` of the
recording makes the same registration from the same frames and the same call per guided frame.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpguide.calibration import ProbeCalibration, world_T_probetip
from lpguide.config import PipelineConfig
from lpguide.dataset import MemoryDataset
from lpguide.errors import LpguideError
from lpguide.guidance import draw_overlay
from lpguide.hardware.types import ScreenFrame, TrackerSample
from lpguide.session import LAYOUTS, frame_bmode

__all__ = ["STATES", "LiveOutput", "LiveSession"]

STATES = ("waiting", "acquiring", "registering", "review", "verifying", "guiding", "withheld", "lost")

#: what the user is told to do in each state that waits for them
PROMPTS = {
    "waiting": "start the registration sweep",
    "review": "accept the registration, or sweep again",
    "lost": "the registration was lost: sweep again",
}


@dataclass
class LiveOutput:
    """What one frame of a live session produced (published to Slicer, the browser, the recording)."""

    index: int  # the frame source's index
    t_s: float  # the frame's time, the source's clock
    state: str  # one of STATES
    status: str  # "valid" (safe regions drawn) or "withheld"
    reason: str  # why withheld, or what the state is waiting for
    phase: str  # "idle", "registration" or "dynamic" (the recording's protocol)
    bmode: np.ndarray  # (H, W) uint8, the B-mode crop
    overlay: np.ndarray  # (H, W, 3) uint8 BGR, as drawn
    world_T_image: np.ndarray | None  # the image's tracked pose (reference frame if any), mm
    world_T_probe: np.ndarray | None  # the probe tip's tracked pose
    world_T_mri: np.ndarray | None  # the registration this frame used (None: none yet)
    predicted_error_mm: float | None = None
    landmark: str | None = None  # the level whose landmark this frame captured
    ms: float = 0.0  # the pipeline's time on this frame, ms
    guidance: object | None = None  # the FrameGuidance of a guided frame
    source_problem: str = ""  # a source's fault at the time (lpguide.live.streams); '' when none
    shown: str = ""  # what the display shows: status, or "withheld" when a source is in trouble
    waited: bool = False  # the loop held this frame for the registration (its latency is not the pipeline's)

    def __post_init__(self):
        self.shown = self.shown or self.status


class LiveSession:
    """One live session over frames and poses as they come (:meth:`step`), with the user's controls.

    Parameters
    ----------
    session : the dataset's ``session.json`` as a recording of this session would hold it
        (:func:`lpguide.recorder._session_dict`: sources, calibration, settings with the screen
        layout); the sweep is registered from it.
    mri : :func:`lpguide.pipeline.load_mri`'s result, or a callable that returns it (called in
        a background thread at once, so that the MRI is ready by the sweep's end).
    config : the pipeline settings.
    marker_names : the tracker's marker names (the probe's three; with a patient reference its
        three too, named in ``session["reference_markers"]``).
    auto_accept : accept a registration without the user (the twin).
    background : register in a thread (live); False registers inside :meth:`step` (tests).
    """

    def __init__(self, session: dict, mri, config: PipelineConfig, marker_names, *,
                 auto_accept: bool = False, background: bool = True):
        self.session_json = dict(session)
        self.config = config
        self.marker_names = tuple(marker_names)
        self.calib = ProbeCalibration.from_dict(session["calibration"])
        st = session.get("settings") or {}
        self.layout = LAYOUTS[st["screen_layout"]][int(st["depth_in"])] if st.get("screen_layout") else None
        ref = session.get("reference_markers") or []
        self.reference_idx = [self.marker_names.index(n) for n in ref]
        self.probe_idx = [i for i in range(len(self.marker_names)) if i not in self.reference_idx]
        self.auto_accept, self.background = bool(auto_accept), bool(background)
        self.state = "waiting"
        self.reason = PROMPTS["waiting"]
        self._lock = threading.Lock()
        self._mri = None
        self._mri_error = ""
        self._mri_ready = threading.Event()
        if callable(mri):
            threading.Thread(target=self._load_mri, args=(mri,), name="lpguide-mri", daemon=True).start()
        else:
            self._mri = mri
            self._mri_ready.set()
        self._sweep: list[tuple] = []  # (index, t, bmode, markers (M,3), occluded (M,), pose_t, tracker_frame)
        self._landmarks: dict[str, list[int]] = {}
        self._pending_landmark: str | None = None
        self._registering: threading.Thread | None = None
        self._result = None  # (SessionRegistration | None, error)
        self.registration = None  # lpguide.pipeline.SessionRegistration once accepted
        self.registration_summary: dict | None = None
        self.n_sweeps = 0

    # -- the user's controls ------------------------------------------------------------------

    def start_sweep(self) -> None:
        """Start a (new) registration sweep; a guided session's registration is dropped."""
        with self._lock:
            if self.state in ("acquiring", "registering"):
                return
            self._sweep, self._landmarks, self._pending_landmark = [], {}, None
            self.registration, self.state, self.reason = None, "acquiring", "registration sweep: 0 frames"
            self.n_sweeps += 1

    def mark_landmark(self, level: str) -> None:
        """The next sweep frame is the landmark capture of ``level`` (e.g. ``"L3"``)."""
        with self._lock:
            if self.state == "acquiring":
                self._pending_landmark = str(level)

    def end_sweep(self) -> None:
        """End the sweep and register (in the background unless ``background`` is False)."""
        with self._lock:
            if self.state != "acquiring":
                return
            self.state, self.reason = "registering", f"registering {len(self._sweep)} sweep frames"
            sweep, landmarks = list(self._sweep), {k: list(v) for k, v in self._landmarks.items()}
        if self.background:
            self._registering = threading.Thread(target=self._register, args=(sweep, landmarks),
                                                 name="lpguide-register", daemon=True)
            self._registering.start()
        else:
            self._register(sweep, landmarks)

    def accept(self) -> None:
        """Accept the registration under review: guidance starts (verified frame by frame)."""
        with self._lock:
            if self.state == "review" and self._result and self._result[0] is not None:
                self.registration = self._result[0]
                self.state, self.reason = "verifying", "verifying registration"

    def reset(self) -> None:
        """Back to ``waiting``: the sweep and the registration are dropped."""
        with self._lock:
            self._sweep, self._landmarks, self._pending_landmark = [], {}, None
            self.registration, self._result = None, None
            self.state, self.reason = "waiting", PROMPTS["waiting"]

    # -- the work ------------------------------------------------------------------------------

    def _load_mri(self, loader) -> None:
        try:
            self._mri = loader()
        except Exception as err:  # reported when the registration needs it
            self._mri_error = " ".join(str(err).split()) or type(err).__name__
        finally:
            self._mri_ready.set()

    def sweep_dataset(self, sweep, landmarks) -> MemoryDataset:
        """The sweep's frames as a dataset of B-mode crops (no screen layout), every row a
        registration frame, for :func:`lpguide.pipeline.prepare_session`."""
        m = len(self.marker_names)
        n = len(sweep)
        session = {k: v for k, v in self.session_json.items() if k != "summary"}
        session["settings"] = {k: v for k, v in (session.get("settings") or {}).items()
                               if k not in ("screen_layout", "depth_in")}
        proto = dict(session.get("protocol") or {})
        proto.update(phase=["registration"] * n, landmark_frames=landmarks)
        session["protocol"] = proto
        return MemoryDataset(
            path=Path("live session"), session=session, marker_names=self.marker_names,
            frame=np.array([s[0] for s in sweep], np.int64), image_files=tuple("" for _ in sweep),
            image_time_s=np.array([s[1] for s in sweep], float),
            pose_time_s=np.array([np.nan if s[5] is None else s[5] for s in sweep], float),
            tracker_frame=np.array([s[6] for s in sweep], np.int64),
            positions_mm=np.array([s[3] for s in sweep], float).reshape(n, m, 3),
            occluded=np.array([s[4] for s in sweep], bool).reshape(n, m),
            images=tuple(s[2] for s in sweep))

    def _register(self, sweep, landmarks) -> None:
        from lpguide.pipeline import prepare_session, register_session

        t0 = time.perf_counter()
        result: tuple = (None, "")
        try:
            if not sweep:
                raise LpguideError("the sweep has no frames")
            self._mri_ready.wait()
            if self._mri_error:
                raise LpguideError(f"MRI: {self._mri_error}")
            prep = prepare_session(self.sweep_dataset(sweep, landmarks), self.config)
            result = (register_session(prep, self._mri, self.config), "")
        except Exception as err:
            result = (None, " ".join(str(err).split()) or type(err).__name__)
        with self._lock:
            if self.state != "registering":  # reset meanwhile
                return
            self._result = result
            sr, error = result
            if sr is None:
                self.state, self.reason = "waiting", f"registration failed: {error}; {PROMPTS['waiting']}"
                return
            s = sr.summary
            self.registration_summary = {**s, "seconds": round(time.perf_counter() - t0, 2),
                                         "warnings": sr.warnings}
            problem = (s.get("integrity") or {}).get("problem") or ""
            quality = (f"fitness {s['fitness']:.2f}, RMSE {s['inlier_rmse_mm']:.2f} mm"
                       + (f"; not trusted: {problem}" if problem else ""))
            if self.auto_accept:
                self.registration = sr
                self.state, self.reason = "verifying", f"registered ({quality})"
            else:
                self.state, self.reason = "review", f"registered ({quality}): {PROMPTS['review']}"

    def step(self, frame: ScreenFrame, sample: TrackerSample | None, pose_time_s: float | None) -> LiveOutput:
        """One frame with its paired pose (None: none yet): collect it, or guide it."""
        t0 = time.perf_counter()
        bmode = frame_bmode(frame.image, self.layout, self.calib.image_size_px, where=f"frame {frame.index}")
        m = len(self.marker_names)
        if sample is None:
            markers, occluded, tracker_frame = np.full((m, 3), np.nan), np.ones(m, bool), -1
        else:
            markers = np.asarray(sample.positions_mm, float).reshape(m, 3)
            occluded = np.asarray(sample.occluded, bool).reshape(m) | ~np.isfinite(markers).all(axis=1)
            markers = np.where(occluded[:, None], np.nan, markers)
            tracker_frame = int(sample.frame_number)
        probe = markers[self.probe_idx]
        wTp = wTi = None
        if np.isfinite(probe).all():
            wTp = world_T_probetip(probe, self.calib)
            wTi = wTp @ self.calib.probetip_T_image
        t = float(frame.timestamp_s)
        with self._lock:
            state = self.state
            landmark = None
            if state == "acquiring":
                landmark, self._pending_landmark = self._pending_landmark, None
                if landmark:
                    self._landmarks.setdefault(landmark, []).append(len(self._sweep))
                self._sweep.append((int(frame.index), t, bmode, markers, occluded, pose_time_s, tracker_frame))
                self.reason = f"registration sweep: {len(self._sweep)} frames" + (
                    f", landmarks {', '.join(sorted(self._landmarks))}" if self._landmarks else "")
            reg = self.registration if state in ("verifying", "guiding", "withheld", "lost") else None
            reason = self.reason
        if reg is None:
            phase = "registration" if state == "acquiring" else "idle"
            overlay = draw_overlay(bmode, {}, {}, "withheld", f"{state}: {reason}")
            return LiveOutput(int(frame.index), t, state, "withheld", reason, phase, bmode, overlay, wTi, wTp,
                              None, landmark=landmark, ms=(time.perf_counter() - t0) * 1e3)
        g = reg.guide
        f = g.frame_markers(bmode, markers[self.probe_idx], occluded[self.probe_idx], t, pose_time_s,
                            reference_mm=markers[self.reference_idx] if self.reference_idx else None,
                            reference_occluded=occluded[self.reference_idx] if self.reference_idx else None)
        if f.status == "valid":
            state = "guiding"
        elif g.tracker is not None and g.tracker.lost:
            state = "lost"
        elif f.reason.startswith("verifying"):
            state = "verifying"
        else:
            state = "withheld"
        with self._lock:
            if self.registration is reg:
                self.state, self.reason = state, (f.reason if state != "lost" else
                                                  f"{f.reason}; {PROMPTS['lost']}")
        bound = (f.checks or {}).get("predicted_error_mm")
        T_ref = f.world_T_reference
        wTi_ref = wTi if T_ref is None or wTi is None else np.linalg.inv(T_ref) @ wTi
        wTp_ref = wTp if T_ref is None or wTp is None else np.linalg.inv(T_ref) @ wTp
        return LiveOutput(int(frame.index), t, state, f.status, f.reason, "dynamic", bmode, f.overlay,
                          wTi_ref, wTp_ref, f.world_T_mri_frame,
                          predicted_error_mm=None if bound is None or not np.isfinite(bound) else float(bound),
                          ms=(time.perf_counter() - t0) * 1e3, guidance=f)

    def wait_mri(self, timeout: float | None = None) -> str:
        """Wait for the planning data to load; returns its error ('' when loaded)."""
        self._mri_ready.wait(timeout)
        return self._mri_error if self._mri_ready.is_set() else "still loading"

    def wait_registered(self, timeout: float | None = None) -> bool:
        """Wait for a background registration to finish (True: it did)."""
        t = self._registering
        if t is not None:
            t.join(timeout)
            return not t.is_alive()
        return True
