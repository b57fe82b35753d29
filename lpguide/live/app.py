"""``lpguide live``: the sources, the session, its publishers and its recording, put together.

:func:`run_session` is what the command runs; the command line (``lpguide_cli``) only turns its
flags into the sources and the planning data and calls it.
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

from lpguide.config import PipelineConfig
from lpguide.errors import LpguideError
from lpguide.live.igtl import IgtlServer, frame_messages, model_messages
from lpguide.live.recording import LiveRecording
from lpguide.live.run import ProtocolDriver, run_live
from lpguide.live.session import LiveSession
from lpguide.live.streams import FrameFeed, PoseFeed, SourceClock

__all__ = ["IgtlPublisher", "run_session"]


class IgtlPublisher:
    """Publishes a session's frames and models on an :class:`~lpguide.live.igtl.IgtlServer`."""

    def __init__(self, server: IgtlServer, spacing_mm):
        self.server, self.spacing = server, spacing_mm

    def publish(self, out, latency_ms) -> None:
        self.server.send(frame_messages(out, self.spacing, latency_ms=latency_ms))
        self.server.n_frames += 1

    def models(self, registration) -> None:
        self.server.set_models(model_messages(registration.guide_mesh, registration.guide.regions))


def _marker_names(poses, feed: PoseFeed, timeout_s: float = 5.0) -> tuple[str, ...]:
    """The tracker's marker names: as the source describes them, else from its first sample
    (the feed is started for it)."""
    names = (poses.describe() or {}).get("marker_names")
    if names:
        return tuple(names)
    if feed.clock is not None:  # a paced tracker waits for the frames' clock: it cannot tell them first
        raise LpguideError("tracker: the replayed pose source does not describe its marker_names")
    feed.start()
    t_end = time.monotonic() + timeout_s
    while feed.marker_names is None and time.monotonic() < t_end:
        if feed.problem():
            break
        time.sleep(0.05)
    if feed.marker_names is None:
        raise LpguideError(f"tracker: no sample in {timeout_s:g} s and no marker_names described "
                           f"({feed.problem() or 'nothing received'})")
    return feed.marker_names


@contextlib.contextmanager
def _one_thread_per_kernel():
    """numpy's BLAS (OpenBLAS) and OpenCV on one thread each while the session runs. Their
    thread pools spread each call over the cores, and the live loop's calls are small: with the
    twin, the servers, the clients and the registration busy on the other core, each call waited
    for a worker there. Measured on the 2-core machine here: OpenCV's pool made the per-frame step
    half as slow again (p50 23 -> 15 ms with a busy second core), and with OpenBLAS's workers,
    which spin while they wait, one run at 30 frames/s had p95 52 ms and max 194 ms against
    40 and 44 ms without."""
    import cv2
    from threadpoolctl import threadpool_limits

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        cv2.setNumThreads(before)


@_one_thread_per_kernel()
def run_session(frames, poses, session_meta: dict, mri_loader, *, config: PipelineConfig | None = None,
                speed: float | None = None, protocol: dict | None = None, auto_accept: bool = False,
                igtl_port: int | None = None, igtl_host: str = "127.0.0.1", http_port: int | None = None,
                record: str | Path | None = None, duration_s: float | None = None, max_age_s: float = 0.1,
                reopen_frames=None, reopen_poses=None, stop: threading.Event | None = None,
                on_frame=None, on_session=None, publishers=(), log=None) -> dict:
    """Run a live session to its end (see :mod:`lpguide.live`); returns its summary.

    ``frames`` / ``poses``: the sources; ``speed``: pace them on a shared clock (replays and the
    twin; None: live devices, not paced); ``session_meta``: what the session's ``session.json``
    holds besides the sources (calibration, settings, the twin's protocol keys);
    ``mri_loader()``: returns :func:`lpguide.pipeline.load_mri`'s result (run in a thread at
    once); ``protocol``: drive the session by it (the twin, a replayed dataset) instead of the
    user; ``record``: a new folder for the recording (:mod:`lpguide.live.recording`);
    ``publishers``: more publishers beside the OpenIGTLink server and the browser view (each
    with ``publish(out, latency_ms)`` and ``models(registration)``).
    """
    from lpguide.recorder import _session_dict

    config = config or PipelineConfig()
    clock = SourceClock(speed) if speed else None
    ref_names = (poses.describe() or {}).get("reference_markers") or ()
    pose_feed = PoseFeed(poses, clock=clock, reference_markers=ref_names, reopen=reopen_poses)
    frame_feed = None
    server = recording = summary = web = None
    try:
        marker_names = _marker_names(poses, pose_feed)
        session_d = _session_dict(frames, poses, marker_names, "latest", session_meta)
        session_d["clock"] = ("the source's own clock, s (replayed or simulated, paced at "
                              f"{speed:g}x)" if speed else "time.monotonic() of the host, s (live)")
        if not session_d.get("calibration"):
            raise LpguideError("no probe calibration: give --calibration FILE (the frames cannot be placed in 3D)")
        if record is not None:  # first: the planning data may be exported into it (the twin's)
            recording = LiveRecording(record, marker_names, session_d)
        session = LiveSession(session_d, mri_loader, config, marker_names, auto_accept=auto_accept)
        if on_session is not None:
            on_session(session)
        publishers = list(publishers)
        if igtl_port is not None:
            server = IgtlServer(igtl_port, igtl_host)
            publishers.append(IgtlPublisher(server, session.calib.pixel_spacing_mm))
            if log:
                log(f"OpenIGTLink server on {server.host}:{server.port}")
        if http_port is not None:
            from lpguide.live.web import WebView

            web = WebView(session, http_port)
            publishers.append(web)
            if log:
                log(f"browser view at {web.url}")
        if log:
            log("loading the planning data ...")
        problem = session.wait_mri()
        if problem:
            raise LpguideError(f"planning data: {problem}")
        # both feeds start together: a paced pair's clock starts with them
        frame_feed = FrameFeed(frames, clock=clock, reopen=reopen_frames)
        if not pose_feed.started:
            pose_feed.start()
        frame_feed.start()
        driver = ProtocolDriver(protocol) if protocol else None
        summary = run_live(frame_feed, pose_feed, session, publishers=publishers, recording=recording,
                           driver=driver, duration_s=duration_s, max_age_s=max_age_s, stop=stop,
                           on_frame=on_frame, clock=clock)
        summary["igtl"] = None if server is None else {"port": server.port, "frames_published": server.n_frames}
        summary["recorded_frames"] = None if recording is None else recording.n
        return summary
    except BaseException as err:  # the recording says why it stopped; the error goes on
        summary = {"stopped_by": f"error: {' '.join(str(err).split()) or type(err).__name__}"}
        raise
    finally:
        for feed in (frame_feed, pose_feed):
            if feed is not None:
                feed.stop()
        if server is not None:
            server.close()
        if web is not None:
            web.close()
        if recording is not None:
            recording.close(summary)
