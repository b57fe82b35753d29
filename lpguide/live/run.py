"""The live loop: the newest frame, its pose, one pipeline step, published; faults said within a second.

:func:`run_live` takes the frame and pose feeds (:mod:`lpguide.live.streams`), a
:class:`~lpguide.live.session.LiveSession` and where to publish (OpenIGTLink, the browser view,
a recording) and runs until the frames end, ``duration_s`` passes or Ctrl-C:

1. take the newest frame (queue depth 1; older ones were dropped by the feed);
2. skip it if it waited longer than ``max_age_s`` (it is stale: never processed, never queued);
3. pair it with the newest pose at or before its time and run the session's step;
4. publish; the latency is from the frame's capture (a live device's timestamp, or when a paced
   replay or the twin delivered it) to the moment its messages are posted to every client.

While no frame comes, or a source has a problem (stalled, failed, garbage, ended), the status
says so within ``status_every_s`` and the last image is shown again marked withheld: guidance is
never left on screen from a frame older than the fault. The loop keeps running; a feed with a
way to reopen its source reconnects on its own.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np

from lpguide.errors import LpguideError
from lpguide.guidance import draw_overlay

__all__ = ["ProtocolDriver", "run_live"]


class ProtocolDriver:
    """Drives a session by a recorded or scripted protocol (the twin's scenario, a replayed
    dataset's ``session.json``) instead of the user: the sweep starts at its first registration
    frame, each landmark capture is marked, the sweep ends at the first dynamic frame. ``rows``:
    the source's frame index -> protocol row (default: the same)."""

    def __init__(self, protocol: dict, rows: dict[int, int] | None = None):
        self.phase = list(protocol.get("phase") or [])
        self.landmark_at = {int(r): lv for lv, rr in (protocol.get("landmark_frames") or {}).items() for r in rr}
        self.rows = rows

    def before(self, session, index: int) -> None:
        row = index if self.rows is None else self.rows.get(int(index))
        if row is None or not 0 <= row < len(self.phase):
            return
        p = self.phase[row]
        if p == "registration":
            # a sweep starts at the protocol's first registration frame, and again at each later
            # run of them (a re-registration)
            first_of_run = row == 0 or self.phase[row - 1] != "registration"
            if session.state == "waiting" or (first_of_run and session.state not in ("acquiring", "registering")):
                session.start_sweep()
            if row in self.landmark_at:
                session.mark_landmark(self.landmark_at[row])
        elif p == "dynamic" and session.state == "acquiring":
            session.end_sweep()


def _percentiles(x) -> dict:
    a = np.asarray(x, float)
    if not len(a):
        return {"n": 0}
    return {"n": int(len(a)), "p50": round(float(np.percentile(a, 50)), 2),
            "p95": round(float(np.percentile(a, 95)), 2), "max": round(float(a.max()), 2)}


def run_live(frames, poses, session, *, publishers=(), recording=None, driver: ProtocolDriver | None = None,
             duration_s: float | None = None, max_age_s: float = 0.1, status_every_s: float = 0.5,
             stop: threading.Event | None = None, on_frame=None, clock=None) -> dict:
    """Run the live loop (module docstring); returns its summary (counts, latency p50/p95/max ms,
    throughput, why it stopped).

    ``publishers``: objects with ``publish(out, latency_ms)`` and ``models(registration)``
    (the OpenIGTLink server's and the browser view's adapters); ``recording``: a
    :class:`~lpguide.live.recording.LiveRecording`; ``driver``: the protocol that plays the
    user (the twin); ``stop``: set it to end the loop (the browser view's controls, tests);
    ``on_frame(out, latency_ms)``: called after each published frame; ``clock``: the paced
    sources' :class:`~lpguide.live.streams.SourceClock`, held while a ``driver``-driven session
    registers (the twin's operator waits for the registration, as a user would).
    """
    stop = stop or threading.Event()
    t_start = time.monotonic()
    latencies, pipeline_ms, waits = [], [], []
    n_processed = n_stale = n_bad = n_waited = 0
    oldest_processed_ms = 0.0
    stopped_by = "end of frames"
    last_out = None
    last_status_t = 0.0
    shown_registration = None
    problems_seen: list[tuple[float, str]] = []
    states: dict[str, int] = {}
    last_problem = ""
    try:
        while True:
            now = time.monotonic()
            if duration_s is not None and now - t_start >= duration_s:
                stopped_by = "duration"
                break
            if stop.is_set():
                stopped_by = "stopped"
                break
            if clock is not None and driver is not None:
                if session.state in ("registering", "review"):
                    clock.hold()
                else:
                    clock.release()
            lf = frames.get(timeout=min(0.1, status_every_s))
            now = time.monotonic()
            problem = frames.problem(now) or poses.problem(now)
            kind = problem.split(":")[0]  # "video source stalled", "tracker failed", ...
            if kind != last_problem:
                if problem:
                    problems_seen.append((round(now - t_start, 3), problem))
                last_problem = kind
            if lf is None:
                if frames.ended:
                    break
                dead = next((f for f in (frames, poses) if f.dead), None)
                if dead is not None:  # a replay's file broke: nothing will come again
                    stopped_by = dead.problem(now)
                    break
                if problem and last_out is not None and now - last_status_t >= status_every_s:
                    # say it now, and take the guidance off the screen
                    shown = replace(last_out, shown="withheld", source_problem=problem,
                                    overlay=draw_overlay(last_out.bmode, {}, {}, "withheld", problem),
                                    predicted_error_mm=None, guidance=None)
                    for p in publishers:
                        p.publish(shown, None)
                    last_status_t = now
                continue
            age = now - lf.t_capture_wall
            if age > max_age_s:
                n_stale += 1
                continue
            oldest_processed_ms = max(oldest_processed_ms, age * 1e3)
            f = lf.frame
            sample, pose_t = poses.pair(f.timestamp_s)
            waited = False
            if driver is not None:
                driver.before(session, f.index)
                if session.state == "registering":
                    # the protocol's operator waits for the registration before the next frame
                    # (as a user would); this frame is then the first one guided
                    if clock is not None:
                        clock.hold()
                    session.wait_registered()
                    waited = True
            try:
                out = session.step(f, sample, pose_t)
            except LpguideError as err:  # a frame the pipeline cannot use (its size, ...)
                n_bad += 1
                msg = f"bad frame {f.index}: {' '.join(str(err).split())}"
                problems_seen.append((round(now - t_start, 3), msg))
                continue
            if waited:
                out = replace(out, waited=True)
            if problem and not problem.endswith(" ended"):
                # a source in trouble: nothing of this frame is shown as valid (the recording
                # keeps the pipeline's own status beside what was shown)
                out = replace(out, shown="withheld", source_problem=problem,
                              overlay=draw_overlay(out.bmode, {}, {}, "withheld", problem))
            reg = session.registration
            if reg is not None and reg is not shown_registration:
                # the models go out once, beside the frames (not in any frame's latency)
                threading.Thread(target=lambda ps=tuple(publishers), r=reg: [p.models(r) for p in ps],
                                 name="lpguide-models", daemon=True).start()
                shown_registration = reg
            latency_now = (time.monotonic() - lf.t_capture_wall) * 1e3
            for p in publishers:
                p.publish(out, latency_now)
            latency = (time.monotonic() - lf.t_capture_wall) * 1e3
            last_status_t = time.monotonic()
            if recording is not None:
                recording.add(f, sample, pose_t, out, latency)
            if waited:  # its wait for the registration is not the pipeline's latency
                n_waited += 1
            else:
                latencies.append(latency)
                pipeline_ms.append(out.ms)
                waits.append(age * 1e3)
            n_processed += 1
            states[out.state] = states.get(out.state, 0) + 1
            last_out = out
            if on_frame is not None:
                on_frame(out, latency)
    except KeyboardInterrupt:
        stopped_by = "interrupt"
    wall = time.monotonic() - t_start
    summary = {
        "stopped_by": stopped_by, "wall_s": round(wall, 2), "n_processed": n_processed,
        "n_delivered": frames.n_delivered, "n_dropped_newer_frame": frames.n_dropped,
        "n_skipped_stale": n_stale, "n_bad_frames": n_bad + frames.n_bad, "n_bad_poses": poses.n_bad,
        "n_waited_for_registration": n_waited, "max_age_ms": round(max_age_s * 1e3, 1), "oldest_processed_ms": round(oldest_processed_ms, 2),
        "latency_ms": _percentiles(latencies), "pipeline_ms": _percentiles(pipeline_ms),
        "wait_ms": _percentiles(waits),
        "throughput_fps": round(n_processed / wall, 2) if wall > 0 else None,
        "states": states, "final_state": session.state, "final_reason": session.reason, "problems": problems_seen,
        "registration": None if session.registration_summary is None else {
            k: session.registration_summary.get(k) for k in
            ("fitness", "inlier_rmse_mm", "registration_method", "n_cloud_points", "landmarks_captured",
             "n_frames_registration", "seconds")},
    }
    return summary
