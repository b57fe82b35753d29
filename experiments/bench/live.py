"""``live``: ``lpguide live`` on the twin at 10 and 30 frames/s, with 3D Slicer's and a browser's
clients attached, beside the same loop with nothing attached.

Each run is the whole session, in real time: the twin's registration sweep (about
``SWEEP_FRAMES`` frames: the probe sweeps faster at a higher rate), the registration (the twin's
operator waits for it), then a dynamic sweep of 300 frames (60 with ``--quick``). The twin runs
at ``rate`` frames/s on its own clock, as the rig would stream, with its 100 Hz tracker; its
console renders in a process of its own (:mod:`sim.twin_process`), as ``lpguide live`` runs it. Latency: from the frame's delivery by the twin's capture
card to its messages posted to every client; only the guided (dynamic) frames count.
"""

from __future__ import annotations

import socket
import time
from typing import Any

import numpy as np

from experiments.bench.core import Context, Row

SWEEP_FRAMES = 120  # frames in the twin's registration sweep at any rate


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_CLIENTS = r"""
import json, socket, sys, threading, time, urllib.request
import pyigtl
igtl_port, http_port = int(sys.argv[1]), int(sys.argv[2])
counts, devices, mjpeg = [0], set(), [0]
deadline = time.monotonic() + 30
while True:
    try:
        socket.create_connection(("127.0.0.1", igtl_port), timeout=0.2).close()
        break
    except OSError:
        if time.monotonic() > deadline:
            sys.exit(1)
        time.sleep(0.05)
client = pyigtl.OpenIGTLinkClient("127.0.0.1", igtl_port)
def browser():
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/stream.mjpg", timeout=5) as r:
                while True:
                    chunk = r.read(65536)
                    if not chunk:
                        break
                    mjpeg[0] += len(chunk)
        except OSError:
            time.sleep(0.05)
threading.Thread(target=browser, daemon=True).start()
def stdin_closed():
    sys.stdin.read()
    print(json.dumps({"igtl_messages": counts[0], "igtl_devices": sorted(devices), "mjpeg_bytes": mjpeg[0]}), flush=True)
    import os
    os._exit(0)
threading.Thread(target=stdin_closed, daemon=True).start()
while True:
    for m in client.get_latest_messages():
        counts[0] += 1
        devices.add(m.device_name)
    time.sleep(0.002)
"""


class _Clients:
    """3D Slicer's and a browser's places, in a process of their own (as they would be): a pyigtl
    client taking every message and a reader of the MJPEG stream; :meth:`stop` returns what they got."""

    def __init__(self, igtl_port: int, http_port: int):
        import subprocess
        import sys

        self.p = subprocess.Popen([sys.executable, "-c", _CLIENTS, str(igtl_port), str(http_port)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def stop(self) -> dict:
        import json

        try:
            out, _ = self.p.communicate("", timeout=10)
            return json.loads(out.strip().splitlines()[-1])
        except Exception:
            self.p.kill()
            return {}


def _scenario(rate: float, n_dynamic: int) -> tuple[dict, float]:
    from lpguide.paths import SCENARIOS_DIR
    from sim.scenario import load_scenario, validate

    s = load_scenario(SCENARIOS_DIR / "default.yaml")
    # the twin streams at ``rate`` on its own clock too (so a frame's pose is as fresh as on the
    # rig), and sweeps fast enough for the sweep to stay about SWEEP_FRAMES frames
    base_rate, base_speed = float(s["protocol"]["frame_rate_hz"]), float(s["protocol"]["sweep_speed_mm_s"])
    s["protocol"]["frame_rate_hz"] = float(rate)
    s["protocol"]["sweep_speed_mm_s"] = base_speed * (rate / base_rate) * (48.0 / SWEEP_FRAMES)
    s["protocol"]["dynamic_frames"] = int(n_dynamic)
    return validate(s), 1.0


def _one(rate: float, n_dynamic: int, attached: bool, say, replay: bool = False) -> dict[str, Any]:
    import tempfile
    from pathlib import Path

    from lpguide.config import PipelineConfig
    from lpguide.live.app import run_session
    from lpguide.pipeline import load_mri
    from sim.session import build_sim_run, export_planning

    scen, speed = _scenario(rate, n_dynamic)
    run = build_sim_run(scen, show_progress=False)
    tmp = tempfile.TemporaryDirectory(prefix="lpguide-bench-live-")
    planning = Path(tmp.name) / "phantom"
    export_planning(run, planning, Path(tmp.name) / "truth")
    frames, poses, meta = run.frames, run.poses, dict(run.session)
    if not replay:  # as `lpguide live` streams the twin: its console in a process of its own
        from sim.twin_process import TwinFrameProcess

        frames = TwinFrameProcess(run.scenario, run.frames)
    if replay:  # the twin's session recorded first, then replayed: the frames cost only their PNGs
        from lpguide.dataset import DatasetFrameSource, DatasetPoseSource
        from lpguide.recorder import record

        record(run.frames, run.poses, Path(tmp.name) / "ds", session=meta, encode_workers=2, fsync=False)
        frames, poses = DatasetFrameSource(Path(tmp.name) / "ds"), DatasetPoseSource(Path(tmp.name) / "ds")
    cfg = PipelineConfig()
    mri = load_mri(planning, cfg.mri_contrast)
    igtl_port, http_port = (_free_port(), _free_port()) if attached else (None, None)
    clients: list = []
    guided_lat: list[float] = []
    guided_ms: list[float] = []
    guided_t: list[float] = []

    def on_session(session):
        if attached:
            clients.append(_Clients(igtl_port, http_port))

    def on_frame(out, latency):
        if out.phase == "dynamic" and not out.waited:
            guided_lat.append(latency)
            guided_ms.append(out.ms)
            guided_t.append(time.monotonic())

    t0 = time.perf_counter()
    s = run_session(frames, poses, meta, lambda: mri, config=cfg, speed=speed,
                    protocol=run.session["protocol"], auto_accept=True, igtl_port=igtl_port,
                    http_port=http_port, on_session=on_session, on_frame=on_frame)
    wall = time.perf_counter() - t0
    got = clients[0].stop() if clients else {}
    frames.close()
    tmp.cleanup()
    lat = np.array(guided_lat)
    d = {"rate": rate, "attached": attached, "replay": replay, "wall_s": round(wall, 2), "summary": s,
         "guided_latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
         "guided_latency_p95_ms": float(np.percentile(lat, 95)) if len(lat) else None,
         "guided_latency_max_ms": float(lat.max()) if len(lat) else None,
         "guided_pipeline_p95_ms": float(np.percentile(guided_ms, 95)) if guided_ms else None,
         "n_guided": int(len(lat)), "n_dynamic_frames": n_dynamic,
         "guided_fps": (len(guided_t) - 1) / (guided_t[-1] - guided_t[0]) if len(guided_t) > 1 else None,
         "igtl_messages": got.get("igtl_messages"), "igtl_devices": got.get("igtl_devices"),
         "mjpeg_bytes": got.get("mjpeg_bytes")}
    say(f"bench live: {rate:g} frames/s {'attached' if attached else 'bare'}: p95 "
        f"{d['guided_latency_p95_ms']} ms, {d['n_guided']} of {n_dynamic} dynamic frames")
    return d


def bench_live(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """Latency and throughput of ``lpguide live`` on the twin (module docstring)."""
    def say(m):
        pass

    n = 60 if ctx.quick else 300
    rows: list[Row] = []
    details: dict[str, Any] = {}
    for rate in (10.0, 30.0):
        bare = _one(rate, n, False, say)
        full = _one(rate, n, True, say)
        details[f"{rate:g}fps"] = {"attached": full, "bare": bare}
        for key, label in (("guided_latency_p50_ms", "p50"), ("guided_latency_p95_ms", "p95"),
                           ("guided_latency_max_ms", "max")):
            rows.append(Row("live", f"{rate:g} frames/s in: capture -> published {label} (Slicer + browser attached)",
                            full[key], "ms", "nothing attached", bare[key], n=full["n_guided"]))
        rows.append(Row("live", f"{rate:g} frames/s in: guided frames/s (Slicer + browser attached)",
                        full["guided_fps"], "frames/s", "frames/s in", rate, higher_is_better=True,
                        n=full["n_guided"], ratio=False))
        lost = full["summary"]["n_dropped_newer_frame"] + full["summary"]["n_skipped_stale"]
        rows.append(Row("live", f"{rate:g} frames/s in: frames the twin delivered that were not processed",
                        lost, "frames", "frames delivered", full["summary"]["n_delivered"], ratio=False))
        rows.append(Row("live", f"{rate:g} frames/s in: oldest frame processed",
                        full["summary"]["oldest_processed_ms"], "ms", "max age allowed",
                        full["summary"]["max_age_ms"], ratio=False))
    # the rig's case: frames that cost the loop nothing to make (the twin's session replayed)
    rate = 30.0
    bare = _one(rate, n, False, say, replay=True)
    full = _one(rate, n, True, say, replay=True)
    details["30fps-replay"] = {"attached": full, "bare": bare}
    for key, label in (("guided_latency_p50_ms", "p50"), ("guided_latency_p95_ms", "p95"),
                       ("guided_latency_max_ms", "max")):
        rows.append(Row("live", f"30 frames/s replayed: capture -> published {label} (Slicer + browser attached)",
                        full[key], "ms", "nothing attached", bare[key], n=full["n_guided"]))
    rows.append(Row("live", "30 frames/s replayed: guided frames/s (Slicer + browser attached)",
                    full["guided_fps"], "frames/s", "frames/s in", rate, higher_is_better=True,
                    n=full["n_guided"], ratio=False))
    lost = full["summary"]["n_dropped_newer_frame"] + full["summary"]["n_skipped_stale"]
    rows.append(Row("live", "30 frames/s replayed: frames delivered that were not processed",
                    lost, "frames", "frames delivered", full["summary"]["n_delivered"], ratio=False))
    return rows, details
