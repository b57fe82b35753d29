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

    def __init__(self, n=1000, period_s=0.01, stall_at=None, stall_s=0.0, garbage_at=(), fail_at=None,
                 periods=None):
        self.n, self.period, self.i, self.periods = n, period_s, 0, periods
        self.stall_at, self.stall_s, self.garbage_at, self.fail_at = stall_at, stall_s, set(garbage_at), fail_at
        self.closed = 0

    def read(self):
        if self.i >= self.n:
            return None
        time.sleep(self.period if self.periods is None else self.periods[self.i % len(self.periods)])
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
    feed = FrameFeed(FakeFrames(n=400, period_s=0.01, stall_at=20, stall_s=2.0)).start()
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
    assert seen - stall_start < 1.0  # said within a second (0.5 s without a frame is a stall here)
    assert not feed.problem()  # frames came again


def test_frame_feed_drops_garbage_and_reconnects_a_lost_device():
    src = FakeFrames(n=200, period_s=0.005, garbage_at=(5,), fail_at=50)
    opened = []

    def reopen():
        opened.append(1)
        return src  # the same card, found again

    feed = FrameFeed(src, reopen=reopen, retry_s=0.1).start()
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
    from lpguide.calibration import ProbeCalibration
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
    # every frame must be processed for the statuses to be compared: a frame is let be up to 1 s
    # old (not the live default of 0.1 s), so that a busy second core (the other test worker)
    # cannot make one stale; skipping stale frames is tested on its own below
    summary = run_session(DatasetFrameSource(ds_path), DatasetPoseSource(ds_path), meta,
                          lambda: load_mri(ds_path / "phantom", cfg.mri_contrast), config=cfg, speed=6.0,
                          protocol=ds.session["protocol"], auto_accept=True, igtl_port=port,
                          record=live_dataset / "rec", on_session=on_session, on_frame=on_frame,
                          max_age_s=1.0)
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
    spacing = ProbeCalibration.from_dict(ds.session["calibration"]).pixel_spacing_mm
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
    rows = list(csv.DictReader((rec / "live.csv").read_text().splitlines()))
    assert len(rows) == summary["recorded_frames"] == len(open_dataset(rec))
    r = run_cli("process", str(rec), "--mri", str(ds_path / "phantom"), "--out", str(live_dataset / "rec-results"),
                "--config", str(live_dataset / "s.yaml"))
    assert r.returncode == 0, r.stderr
    again = _statuses(live_dataset / "rec-results")
    assert again == [(row["status"], row["reason"]) for row in rows if row["phase"] == "dynamic"] == live


def test_live_cli_bad_inputs_are_one_line_errors(tmp_path):
    r = run_cli("live", "--frames", "sim:scenarios/default.yaml", "--poses", "replay:nowhere")
    assert r.returncode != 0 and "Traceback" not in r.stderr and "twin's poses" in r.stderr
    r = run_cli("live", "--frames", "replay:x.igs.mha", "--poses", "replay:x.igs.mha")
    assert r.returncode != 0 and "Traceback" not in r.stderr and "rigid-body transforms" in r.stderr
    r = run_cli("live", "--frames", "replay:nowhere", "--poses", "replay:nowhere")
    assert r.returncode != 0 and "Traceback" not in r.stderr and "nowhere" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _chromium():
    """A headless Chromium driven by Selenium (Debian's chromium + chromium-driver, which
    scripts/bootstrap.sh installs when it can), or skip saying what is missing."""
    import shutil

    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (pip install selenium)")
    binary, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not binary or not driver:
        pytest.skip("no chromium / chromedriver (apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", "--window-size=1400,1000"):
        opts.add_argument(a)
    import resource

    # Chromium reserves far more address space than it uses: started without the suite's soft
    # limit (conftest.py), which its processes would inherit
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (hard, hard))
    try:
        return webdriver.Chrome(service=Service(driver), options=opts)
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def test_browser_view_updates_and_its_controls_change_the_state(live_dataset, tmp_path):
    """In a real headless browser: the page loads, the overlay image and the frame counter
    update, and the buttons drive a session no protocol drives (start sweep, reset)."""
    from selenium.webdriver.common.by import By

    from lpguide.config import load_pipeline_config
    from lpguide.dataset import DatasetFrameSource, DatasetPoseSource, open_dataset
    from lpguide.live.app import run_session
    from lpguide.pipeline import load_mri

    browser = _chromium()
    ds_path = live_dataset / "ds"
    ds = open_dataset(ds_path)
    cfg = load_pipeline_config(live_dataset / "s.yaml", {})
    port, stop, box = _free_port(), threading.Event(), {}
    meta = {k: ds.session[k] for k in ("settings", "calibration")}

    def run():
        box["summary"] = run_session(DatasetFrameSource(ds_path), DatasetPoseSource(ds_path), meta,
                                     lambda: load_mri(ds_path / "phantom", cfg.mri_contrast), config=cfg,
                                     speed=4.0, http_port=port, stop=stop, on_session=lambda s: box.update(session=s))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 60
        while "session" not in box or box["session"].wait_mri(0.1):
            assert time.monotonic() < deadline and t.is_alive(), "the session did not start"
        time.sleep(1.0)
        browser.get(f"http://127.0.0.1:{port}/")

        def text(i):
            return browser.find_element(By.ID, i).text

        def until(cond, what, timeout=10.0):
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                if cond():
                    return
                time.sleep(0.1)
            pytest.fail(f"the page never showed {what} (state {text('state')!r}, frame {text('frame')!r})")

        until(lambda: text("state") == "waiting" and text("frame") not in ("", "-"), "the first frame")
        f0 = int(text("frame"))
        until(lambda: int(text("frame")) > f0 + 2, "new frames")
        width = browser.execute_script("return document.getElementById('overlay').naturalWidth")
        assert width == ds.session["calibration"]["image_size_px"][0]  # the overlay, as drawn
        assert text("status") == "withheld"
        browser.find_element(By.ID, "start_sweep").click()
        until(lambda: text("state") == "acquiring", "the sweep")
        browser.find_element(By.ID, "reset").click()
        until(lambda: text("state") == "waiting", "the reset")
    finally:
        stop.set()
        t.join(10)
        browser.quit()
    assert box["summary"]["stopped_by"] in ("stopped", "end of frames")


class _Stub:
    """A session stand-in whose step takes ``step_s`` (for the loop's own rules)."""

    state, reason, registration, registration_summary = "waiting", "", None, None

    def __init__(self, step_s):
        self.step_s = step_s

    def step(self, frame, sample, pose_t):
        from lpguide.live.session import LiveOutput

        time.sleep(self.step_s)
        img = frame.image[..., 0]
        return LiveOutput(frame.index, frame.timestamp_s, "waiting", "withheld", "", "idle", img, frame.image,
                          None, None, None)


class _NoPoses:
    n_bad, ended, dead = 0, False, False

    def problem(self, now=None):
        return ""

    def pair(self, t):
        return None, None


def test_a_frame_older_than_max_age_is_skipped_never_processed():
    from lpguide.live.run import run_live

    # frames in pairs 50 ms apart, a pair every 0.55 s; the pipeline takes 0.3 s: the second of
    # each pair comes while the first is processed and has waited 0.25 s when the loop is free
    feed = FrameFeed(FakeFrames(n=12, periods=(0.5, 0.05))).start()
    s = run_live(feed, _NoPoses(), _Stub(0.3), max_age_s=0.1)
    feed.stop()
    assert s["n_skipped_stale"] >= 4 and s["n_processed"] >= 4
    assert s["oldest_processed_ms"] <= 100.0
    assert s["n_processed"] + s["n_skipped_stale"] + s["n_dropped_newer_frame"] == s["n_delivered"]


class _Faulty:
    """A replayed source with a fault from its ``at``-th item on: ``stall`` (blocks ``seconds``),
    ``garbage`` (one frame of the wrong size), ``lost`` (raises once, then works again)."""

    def __init__(self, source, at, kind, seconds=2.0):
        self.source, self.at, self.kind, self.seconds, self.k = source, at, kind, seconds, 0
        self.fault_wall: float | None = None

    def read(self):
        item = self.source.read()
        k, self.k = self.k, self.k + 1
        if item is None or k != self.at:
            return item
        self.fault_wall = time.monotonic()
        if self.kind == "stall":
            time.sleep(self.seconds)
        elif self.kind == "garbage":
            return ScreenFrame(np.zeros((100, 100, 3), np.uint8), item.timestamp_s, item.index)
        elif self.kind == "lost":
            raise LpguideError("capture card: device lost")
        return item

    def describe(self):
        return self.source.describe()

    def close(self):
        self.source.close()


class _Slow(_Faulty):
    """A source whose items from the ``at``-th on take ``seconds`` each."""

    def __init__(self, source, at, seconds):
        super().__init__(source, at, "slow", seconds)

    def read(self):
        if self.k >= self.at:
            time.sleep(self.seconds)
        self.k += 1
        return self.source.read()


@pytest.mark.parametrize("fault", ["video stall", "garbage frame", "tracker stall"])
def test_a_source_fault_is_said_within_a_second_and_withholds_guidance(live_dataset, fault, record_property):
    """During guidance: the status names the fault within a second, nothing is shown as valid
    until it is over, and the loop goes on (the frames after it are processed)."""
    from lpguide.config import load_pipeline_config
    from lpguide.dataset import DatasetFrameSource, DatasetPoseSource, open_dataset
    from lpguide.live.app import run_session
    from lpguide.pipeline import load_mri

    ds_path = live_dataset / "ds"
    ds = open_dataset(ds_path)
    cfg = load_pipeline_config(live_dataset / "s.yaml", {})
    first_dyn = ds.session["protocol"]["phase"].index("dynamic")
    frames, poses = DatasetFrameSource(ds_path), DatasetPoseSource(ds_path)
    if fault == "video stall":
        frames = _Faulty(frames, first_dyn + 4, "stall", 2.5)
    elif fault == "garbage frame":
        frames = _Faulty(frames, first_dyn + 4, "garbage")
    else:  # the dynamic frames slowed to 3 a second, so that some come while the tracker is stalled
        poses = _Faulty(poses, first_dyn + 2, "stall", 2.5)
        frames = _Slow(frames, first_dyn, 0.3)
    published = []

    class Recorder:
        def publish(self, out, latency):
            published.append((time.monotonic(), out.shown, out.source_problem, out.index))

        def models(self, reg):
            pass

    meta = {k: ds.session[k] for k in ("settings", "calibration")}
    summary = run_session(frames, poses, meta, lambda: load_mri(ds_path / "phantom", cfg.mri_contrast),
                          config=cfg, speed=25.0, protocol=ds.session["protocol"], auto_accept=True,
                          on_session=lambda s: None, publishers=(Recorder(),))
    t_fault = poses.fault_wall if fault == "tracker stall" else frames.fault_wall
    assert t_fault is not None
    said = [(t, shown, p) for t, shown, p, _ in published if t >= t_fault and p]
    assert said, f"the fault was never said: {summary['problems']}"
    record_property("said_after_s", round(said[0][0] - t_fault, 3))
    record_property("said", said[0][2])
    assert said[0][0] - t_fault < 1.0  # within a second
    word = {"video stall": "video source stalled", "garbage frame": "video source gave garbage",
            "tracker stall": "tracker stalled"}[fault]
    assert any(word in p for _, _, p in said)
    assert all(shown == "withheld" for _, shown, p, _ in published if p)  # never valid while faulted
    assert published[-1][3] == len(ds) - 1  # the loop went on to the last frame


def test_ctrl_c_ends_the_session_cleanly_with_the_recording_consistent(live_dataset, tmp_path):
    import os
    import signal
    import subprocess
    import sys

    from lpguide.dataset import open_dataset

    rec = tmp_path / "rec"
    ds = live_dataset / "ds"
    p = subprocess.Popen([sys.executable, "-m", "lpguide_cli.main", "live", "--frames", f"replay:{ds}",
                          "--poses", f"replay:{ds}", "--rate", "5", "--record", str(rec),
                          "--config", str(live_dataset / "s.yaml")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         # a test run started in the background (nohup, &) ignores SIGINT, and a
                         # child Python then never turns it into Ctrl-C: give it the default back
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not (rec / "live.csv").exists() or len((rec / "live.csv").read_text().splitlines()) < 6:
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "no frames recorded"
            time.sleep(0.1)
        os.kill(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "Traceback" not in err
    d = open_dataset(rec)
    rows = list(csv.DictReader((rec / "live.csv").read_text().splitlines()))
    assert len(d) == len(rows) >= 5
    s = json.loads((rec / "session.json").read_text())
    assert s["summary"]["stopped_by"] == "interrupt" and len(s["protocol"]["phase"]) == len(d)


def _read_messages(sock, n_wanted, timeout=10.0) -> list[tuple[str, str, bytes, int]]:
    """OpenIGTLink v1 messages read off a raw socket: (type, device, body, crc in the header)."""
    import struct

    sock.settimeout(timeout)
    buf, out = b"", []
    while len(out) < n_wanted:
        chunk = sock.recv(1 << 20)
        if not chunk:
            break
        buf += chunk
        while len(buf) >= 58:
            _, mtype, device, _, _, size, crc = struct.unpack(">H12s20sIIQQ", buf[:58])
            if len(buf) < 58 + size:
                break
            out.append((mtype.rstrip(b"\0").decode(), device.rstrip(b"\0").decode(), buf[58:58 + size], crc))
            buf = buf[58 + size:]
    return out


def test_polydata_models_as_the_openigtlink_spec_lays_them_out(kyoto_coarse):
    """MriBone (triangles) and SafePaths (lines) decoded by the spec's layout, with the CRC-64
    3D Slicer checks, match the meshes and paths they came from (pyigtl cannot decode POLYDATA)."""
    import struct

    import crcmod

    from lpguide.geometry.raycast import MeshScene
    from lpguide.guidance import precompute_safe_regions
    from lpguide.live.igtl import IgtlServer, model_messages

    ph = kyoto_coarse
    bone = ph.bone_mesh()
    targets = dict(list(ph.landmarks.interspinous_targets.items())[:1])
    regions = precompute_safe_regions(MeshScene(bone), MeshScene(ph.skin), targets)
    server = IgtlServer(0)
    try:
        sock = socket.create_connection(("127.0.0.1", server.port))
        time.sleep(0.2)
        server.set_models(model_messages(bone, regions))
        msgs = {d: (t, body, crc) for t, d, body, crc in _read_messages(sock, 2)}
        sock.close()
    finally:
        server.close()
    crc64 = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)
    for device in ("MriBone", "SafePaths"):
        t, body, crc = msgs[device]
        assert t == "POLYDATA" and crc64(body) == crc
    body = msgs["MriBone"][1]
    n_pts, _, _, n_lines, _, n_polys, size_polys, _, _, n_attr = struct.unpack(">10I", body[:40])
    pts = np.frombuffer(body[40:40 + 12 * n_pts], ">f4").reshape(-1, 3)
    polys = np.frombuffer(body[40 + 12 * n_pts:40 + 12 * n_pts + size_polys], ">u4").reshape(-1, 4)
    assert n_pts == len(bone.vertices) and n_polys == len(bone.faces) and n_lines == n_attr == 0
    assert np.allclose(pts, bone.vertices * [-1, -1, 1], atol=1e-3)  # LPS -> RAS
    assert (polys[:, 0] == 3).all() and (polys[:, 1:] == bone.faces).all()
    body = msgs["SafePaths"][1]
    n_pts, _, _, n_lines, size_lines = struct.unpack(">5I", body[:20])
    r = next(iter(regions.values()))
    assert n_lines == int(np.sum(r.safe)) > 0 and n_pts == 2 * n_lines
    pts = np.frombuffer(body[40:40 + 12 * n_pts], ">f4").reshape(-1, 3)
    assert np.allclose(pts[0], r.target * [-1, -1, 1], atol=1e-3)  # each path starts at the target
    assert np.allclose(pts[1::2], r.ends[r.safe] * [-1, -1, 1], atol=1e-2)
