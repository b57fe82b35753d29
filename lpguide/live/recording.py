"""``lpguide live --record OUT``: the session recorded as it runs, in the dataset layout.

The folder is a dataset (conventions.md: ``images/``, ``poses.csv``, ``session.json``) that
``lpguide process`` and ``lpguide inspect`` read like any other, plus ``live.csv``: one row per
recorded frame with what the live pipeline made of it (state; the pipeline's status and reason;
what was shown, withheld whenever a source was in trouble, and that trouble; the predicted
error; latency and pipeline time, ms). ``session.json["protocol"]`` says which frames were the registration sweep, which were
guided and which were only shown (``phase``: ``registration`` / ``dynamic`` / ``idle``), and the
landmark captures; it is rewritten before each frame is committed, so a recording cut short by a
crash stays readable (``lpguide.session`` ignores the phase entries of frames never committed).

Every frame the pipeline processed is recorded, with the pose it was paired with; frames the
live loop skipped as stale were never processed and are not recorded (their count is in the
summary). ``lpguide process`` of the recording therefore registers the same sweep and makes the
same call per guided frame as the live session did (``tests/test_live.py`` checks the statuses).
"""

from __future__ import annotations

import csv
from pathlib import Path

from lpguide.dataset import DatasetWriter
from lpguide.hardware.types import ScreenFrame, TrackerSample

__all__ = ["LIVE_CSV", "LIVE_COLUMNS", "LiveRecording"]

LIVE_CSV = "live.csv"
LIVE_COLUMNS = ("row", "frame", "time_s", "phase", "state", "status", "reason", "shown", "source_problem",
                "predicted_error_mm", "latency_ms", "pipeline_ms")


class LiveRecording:
    """A dataset folder written frame by frame during a live session (see the module docstring).

    ``session``: the ``session.json`` content (sources, calibration, settings); the folder must
    be new (:class:`~lpguide.dataset.DatasetWriter`)."""

    def __init__(self, out: str | Path, marker_names, session: dict, *, encode_workers: int = 1):
        self.path = Path(out)
        self._writer = DatasetWriter(self.path, marker_names, session, png_compression=1,
                                     encode_workers=encode_workers)
        self._phase: list[str] = []
        self._landmarks: dict[str, list[int]] = {}
        self._csv_file = open(self.path / LIVE_CSV, "w", newline="")
        self._csv = csv.writer(self._csv_file)
        self._csv.writerow(LIVE_COLUMNS)
        self._csv_file.flush()
        self.n = 0

    def add(self, frame: ScreenFrame, sample: TrackerSample | None, pose_time_s: float | None, out,
            latency_ms: float) -> None:
        """Record one processed frame and what the pipeline made of it (``out``: a LiveOutput)."""
        row = self.n
        self._phase.append(out.phase)
        if out.landmark:
            self._landmarks.setdefault(out.landmark, []).append(row)
        proto = dict(self._writer.session.get("protocol") or {})
        proto.update(phase=list(self._phase), landmark_frames={k: list(v) for k, v in self._landmarks.items()})
        self._writer.session["protocol"] = proto
        self._writer.write_session()
        self._writer.append(frame, sample, pose_time_s)
        bound = "" if out.predicted_error_mm is None else f"{out.predicted_error_mm:.4f}"
        self._csv.writerow([row, out.index, f"{out.t_s:.6f}", out.phase, out.state, out.status, out.reason,
                            out.shown, out.source_problem, bound, f"{latency_ms:.3f}", f"{out.ms:.3f}"])
        self._csv_file.flush()
        self.n += 1

    def close(self, summary: dict | None = None) -> None:
        """Commit the frames still encoding; ``summary`` goes into ``session.json``."""
        try:
            self._writer.close(summary)
        finally:
            self._csv_file.close()
