"""``lpguide live``: the feeds, the session's states, OpenIGTLink to a pyigtl client, the recording.

The end-to-end tests replay a small simulated dataset through the live loop at 25x its pace and
check the live statuses against ``lpguide process`` of the same dataset and of the recording
the live session made.
"""

from __future__ import annotations

import csv
import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lpguide.errors import LpguideError
from lpguide.hardware.types import ScreenFrame, TrackerSample
from lpguide.live.streams import FrameFeed, PoseFeed, SourceClock
from tests.conftest import run_cli

# kyoto-lp2a's procedural vertebrae (no shared data needed), a 0.6 mm MRI, 8 dynamic frames;
# the gate allows a 3 mm bound so that frames are shown (as tests/conftest.py's SMALL_RUN)
LIVE_RUN = {"phantom": {"name": "kyoto-lp2a", "vertebrae": "procedural"},
            "protocol": {"dynamic_frames": 8},
            "mri": {"voxel_mm": [0.6, 0.6, 1.0]},
            "pipeline": {"gate": {"max_predicted_error_mm": 3.0}}}


# -- the feeds ---------------------------------------------------------------------------------


class FakeFrames:
    """A FrameSource of 64 x 48 frames, one per ``period_s`` (wall), scripted faults."""

    def __init__(self, n=1000, period_s=0.01, stall_at=None, stall_s=0.0, garbage_at=(), fail_at=None):
        self.n, self.period, self.i = n, period_s, 0
        self.stall_at, self.stall_s, self.garbage_at, self.fail_at = stall_at, stall_s, set(garbage_at), fail_at
        self.closed = 0

    def read(self):
        if self.i >= self.n:
            return None
        time.sleep(self.period)
        if self.i == self.stall_at:
            time.sleep(self.stall_s)
        if self.i == self.fail_at:
            self.fail_at = None
            raise LpguideError("capture card /dev/video9: device lost")
        img = np.zeros((32, 32, 3) if self.i in self.garbage_at else (48, 64, 3), np.uint8)
        f = ScreenFrame(image=img, timestamp_s=time.monotonic(), index=self.i)
        self.i += 1
        return f

    def describe(self):
        return {"kind": "fake"}

    def close(self):
        self.closed += 1


def test_frame_feed_keeps_only_the_newest_frame():
    feed = FrameFeed(FakeFrames(n=40, period_s=0.005)).start()
    time.sleep(0.5)  # nobody takes frames meanwhile
    f = feed.get(1.0)
    assert f is not None and f.frame.index == 39  # the newest, not the first
    assert feed.n_dropped == 39 and feed.get(0.05) is None  # the rest were dropped, not queued
    feed.stop()


def test_frame_feed_reports_a_stall_within_a_second_and_recovers():
    feed = FrameFeed(FakeFrames(n=400, period_s=0.01, stall_at=20, stall_s=2.0), stall_s=1.0).start()
    t0, seen = time.monotonic(), None
    while time.monotonic() - t0 < 3.0:
        feed.get(0.05)
        if feed.problem() and seen is None:
            seen = time.monotonic()
            assert "video source stalled" in feed.problem()
        if seen is not None and not feed.problem():
            break
    feed.stop()
    assert seen is not None
    stall_start = t0 + 20 * 0.01
    assert seen - stall_start < 1.3  # said within about a second (1 s limit + one poll)
    assert not feed.problem()  # frames came again


def test_frame_feed_drops_garbage_and_reconnects_a_lost_device():
    src = FakeFrames(n=200, period_s=0.005, garbage_at=(5,), fail_at=50)
    opened = []

    def reopen():
        opened.append(1)
        return src  # the same card, found again

    feed = FrameFeed(src, reopen=reopen, retry_s=0.1, stall_s=0.5).start()
    problems = set()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0 and not feed.ended:
        f = feed.get(0.02)
        assert f is None or f.frame.image.shape == (48, 64, 3)  # garbage never delivered
        if feed.problem():
            problems.add(feed.problem().split(":")[0])
    feed.stop()
    assert feed.n_bad == 1 and opened and feed.n_reconnects == 1
    assert {"video source gave garbage", "video source failed"} <= problems


def test_pose_feed_pairs_the_newest_sample_as_the_recorder_does():
    class Poses:
        def __init__(self):
            self.k = 0

        def read(self):
            if self.k >= 50:
                return None
            self.k += 1
            t = 0.01 * self.k
            return TrackerSample(self.k, t, ("P1", "P2", "P3"), np.full((3, 3), float(self.k)), np.zeros(3, bool))

        def describe(self):
            return {}

        def close(self):
            pass

    feed = PoseFeed(Poses()).start()
    time.sleep(0.2)
    s, t = feed.pair(0.105)
    assert s.frame_number == 10 and t == pytest.approx(0.10)  # newest with t <= the frame's
    assert feed.pair(0.0) == (None, None)
    feed.stop()


def test_source_clock_paces_and_holds():
    clock, stop = SourceClock(speed=10.0), threading.Event()
    t0 = time.monotonic()
    clock.wait(0.0, stop)
    clock.wait(1.0, stop)  # 1 s of source time at 10x
    assert 0.08 < time.monotonic() - t0 < 0.3
    clock.hold()
    threading.Timer(0.3, clock.release).start()
    t1 = time.monotonic()
    clock.wait(1.5, stop)  # 0.05 s due, but held for 0.3 s
    assert time.monotonic() - t1 > 0.3


# -- the whole session, replayed -----------------------------------------------------------------


@pytest.fixture(scope="module")
def live_dataset(tmp_path_factory):
    """A small simulated dataset (with its phantom MRI) and ``lpguide process`` of it."""
    import yaml

    from lpguide.config import load_pipeline_config
    from lpguide.pipeline import process
    from sim.scenario import load_scenario
    from sim.session import simulate_scenario

    out = tmp_path_factory.mktemp("live")
    scen = out / "s.yaml"
    scen.write_text(yaml.safe_dump(LIVE_RUN))
    simulate_scenario(load_scenario(scen), out / "ds", show_progress=False)
    cfg = load_pipeline_config(scen, {})
    process(out / "ds", out / "ds" / "phantom", out / "results", cfg, show_progress=False)
    return out


def _statuses(results: Path) -> list[tuple[str, str]]:
    e = np.load(results / "estimates.npz", allow_pickle=True)
    return list(zip(e["status"].tolist(), e["reasons"].tolist()))


class _Client:
    """A pyigtl client that keeps every message it receives (pyigtl keeps only the newest)."""

    def __init__(self, port):
        import pyigtl

        self.got: dict[str, list] = {}
        self.client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        self._stop = threading.Event()
        threading.Thread(target=self._collect, daemon=True).start()

    def _collect(self):
        while not self._stop.is_set():
            for m in self.client.get_latest_messages():
                self.got.setdefault(m.device_name, []).append(m)
            time.sleep(0.002)

    def stop(self):
        self._stop.set()
        self.client.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_replay_guides_as_process_does_and_slicer_receives_it(live_dataset):
    """The replayed session goes through every state; its guided frames get the statuses
    ``lpguide process`` gives the same dataset; a pyigtl client receives every message with the
    pipeline's own values; ``lpguide process`` of the recording gives the live statuses again."""
    pytest.importorskip("pyigtl")
    from lpguide.config import load_pipeline_config
    from lpguide.dataset import DatasetFrameSource, DatasetPoseSource, open_dataset
    from lpguide.live.app import run_session
    from lpguide.live.igtl import LPS_TO_RAS, image_matrix
    from lpguide.pipeline import load_mri

    ds_path = live_dataset / "ds"
    ds = open_dataset(ds_path)
    cfg = load_pipeline_config(live_dataset / "s.yaml", {})
    port = _free_port()
    client_box, outs = {}, []

    def on_session(session):
        client_box["c"] = _Client(port)

    def on_frame(out, latency):
        outs.append(out)

    meta = {k: ds.session[k] for k in ("settings", "calibration")}
    summary = run_session(DatasetFrameSource(ds_path), DatasetPoseSource(ds_path), meta,
                          lambda: load_mri(ds_path / "phantom", cfg.mri_contrast), config=cfg, speed=25.0,
                          protocol=ds.session["protocol"], auto_accept=True, igtl_port=port,
                          record=live_dataset / "rec", on_session=on_session, on_frame=on_frame)
    time.sleep(0.5)
    client = client_box["c"]
    client.stop()
    assert summary["stopped_by"] == "end of frames"
    assert summary["n_skipped_stale"] == 0 and summary["n_processed"] == len(ds)
    states = summary["states"]
    assert states["acquiring"] == ds.session["protocol"]["phase"].count("registration")
    assert {"acquiring", "verifying"} <= set(states) and states.get("guiding", 0) >= 1

    # the guided frames: the same statuses and reasons as lpguide process of the dataset
    live = [(o.status, o.reason) for o in outs if o.phase == "dynamic"]
    assert live == _statuses(live_dataset / "results")

    # what Slicer gets: every device, with the pipeline's own values
    got = client.got
    for name in ("Image", "Overlay", "ImageToReference", "ProbeToReference", "MriToReference", "Status"):
        assert got.get(name), f"no {name} received"
    last = outs[-1]
    img = got["Image"][-1]
    assert img.image.shape == (1,) + last.bmode.shape and img.image.dtype == np.uint8
    assert got["Overlay"][-1].image.shape == (1,) + last.overlay.shape
    spacing = cfg and __import__("lpguide.calibration", fromlist=["ProbeCalibration"]).ProbeCalibration.from_dict(
        ds.session["calibration"]).pixel_spacing_mm
    guided = [o for o in outs if o.world_T_image is not None]
    M = image_matrix(guided[-1].world_T_image, spacing)
    assert np.allclose(img.ijk_to_world_matrix, M, atol=1e-3)  # pyigtl: origin back from the centre
    assert np.allclose(got["ImageToReference"][-1].matrix, guided[-1].world_T_image, atol=1e-3)
    mri_T = [o.world_T_mri for o in outs if o.world_T_mri is not None][-1]
    assert np.allclose(got["MriToReference"][-1].matrix, mri_T @ LPS_TO_RAS, atol=1e-3)
    status = [json.loads(m.string) for m in got["Status"]]
    assert {"state", "status", "reason", "predicted_error_mm", "latency_ms"} <= set(status[-1])
    assert {"acquiring", "guiding"} <= {s["state"] for s in status}

    # the recording: a dataset lpguide process reads, with the live statuses again
    rec = live_dataset / "rec"
    rows = list(csv.DictReader(open(rec / "live.csv")))
    assert len(rows) == summary["recorded_frames"] == len(open_dataset(rec))
    r = run_cli("process", str(rec), "--mri", str(ds_path / "phantom"), "--out", str(live_dataset / "rec-results"),
                "--config", str(live_dataset / "s.yaml"))
    assert r.returncode == 0, r.stderr
    again = _statuses(live_dataset / "rec-results")
    assert again == [(row["status"], row["reason"]) for row in rows if row["phase"] == "dynamic"] == live


def test_live_cli_bad_inputs_are_one_line_errors(tmp_path):
    r = run_cli("live", "--frames", "sim:scenarios/default.yaml", "--poses", "replay:nowhere")
    assert r.returncode != 0 and "Traceback" not in r.stderr and "twin's poses" in r.stderr
    r = run_cli("live", "--frames", "replay:nowhere", "--poses", "replay:nowhere")
    assert r.returncode != 0 and "Traceback" not in r.stderr and "nowhere" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
