"""``lpguide live``: turn the flags into sources, planning data and who drives the session.

- ``sim:SCENARIO`` for both flags: the twin, paced at ``--rate`` frames/s (default the
  scenario's own rate; its data keep the scenario's clock, so a faster pace plays the same
  session faster). Its protocol plays the user (sweep, landmark captures, acceptance); the MRI
  is the twin's phantom MRI (exported into ``--record OUT/phantom``, else a temporary folder)
  unless ``--mri`` / ``--plan`` is given.
- ``replay:DATASET`` for both: a recorded dataset, paced by its timestamps (``--rate`` scales
  the pace against its frame rate); its ``session.json`` protocol plays the user when it has
  one; the MRI defaults to ``DATASET/phantom``.
- ``replay:FILE.igs.mha`` (a PLUS sequence) as ``--frames``, with the cuff's markers from another
  source: B-mode frames; ``--calibration`` needed; the user drives it. A PLUS file as ``--poses``
  is refused: it holds rigid-body transforms, not the cuff's markers.
- ``rig``: the capture card and the Vicon, not paced; ``--calibration`` needed; the user drives
  the session from the browser view or the terminal (keys: ``s`` start the sweep, ``L3`` mark
  the landmark of L3, ``e`` end the sweep, ``a`` accept, ``r`` reset, then Enter).
"""

from __future__ import annotations

import sys
import tempfile
import threading
from pathlib import Path

from lpguide.errors import UsageError
from lpguide_cli.sources import PLUS_SUFFIXES, frame_source, pose_source, sim_run


def _kind(spec: str) -> tuple[str, str]:
    kind, _, arg = spec.partition(":")
    return kind, arg


def _loader(mri, contrast: str):
    def load():
        from lpguide.pipeline import load_mri

        return load_mri(mri, contrast)
    return load


def live_inputs(args, config) -> dict:
    """The keyword arguments of :func:`lpguide.live.app.run_session` for the parsed flags, and
    ``cleanup`` (a callable to run at the end)."""
    fk, fa = _kind(args.frames)
    pk, pa = _kind(args.poses)
    if (fk == "sim") != (pk == "sim"):
        raise UsageError("--frames and --poses: the twin's frames need the twin's poses (sim:SCENARIO for both)")
    if fk == "sim" and (fa or None) != (pa or None):
        raise UsageError("--frames and --poses: give the same scenario to both")
    if pk == "replay" and Path(pa).suffix.lower() in PLUS_SUFFIXES:
        raise UsageError(f"--poses {args.poses}: a PLUS sequence file holds rigid-body transforms "
                         "(ProbeToTracker), not the probe cuff's three markers the pipeline tracks the "
                         "probe by; live guidance from PLUS files is not supported yet")
    cleanup: list = []
    out = _sim_inputs(args, config, fa, cleanup) if fk == "sim" else _device_inputs(args, config, fk, fa)
    meta = out["session_meta"]
    if "calibration" in meta and hasattr(meta["calibration"], "to_dict"):
        meta["calibration"] = meta["calibration"].to_dict()
    out["cleanup"] = lambda: [c() for c in reversed(cleanup)]
    return out


def _sim_inputs(args, config, scenario, cleanup: list) -> dict:
    """The twin: its sources, session and protocol; its phantom's MRI unless --mri is given."""
    from sim.twin_process import TwinFrameProcess

    run = sim_run(scenario or None)
    rate = float(run.scenario["protocol"]["frame_rate_hz"])
    meta = dict(run.session)
    # the twin's console renders in a process of its own, as the rig's is another machine
    frames = TwinFrameProcess(run.scenario, run.frames)
    cleanup.append(frames.close)
    out = {"frames": frames, "poses": run.poses, "session_meta": meta, "auto_accept": True,
           "speed": (args.rate or rate) / rate, "protocol": run.session["protocol"]}
    if args.mri is not None:
        out["mri_loader"] = _loader(args.mri, config.mri_contrast)
        return out
    truth = tempfile.TemporaryDirectory(prefix="lpguide-truth-")
    cleanup.append(truth.cleanup)
    if args.record is not None:  # the planning data beside the recording, as a simulated dataset has it
        planning = Path(args.record) / "phantom"
        meta.update(mri="phantom/mri", landmarks="phantom/landmarks.json")
    else:
        tmp = tempfile.TemporaryDirectory(prefix="lpguide-live-")
        cleanup.append(tmp.cleanup)
        planning = Path(tmp.name) / "phantom"

    def load():
        from lpguide.pipeline import load_mri
        from sim.session import export_planning

        export_planning(run, planning, Path(truth.name))
        return load_mri(planning, config.mri_contrast)
    out["mri_loader"] = load
    return out


def _device_inputs(args, config, kind: str, arg: str) -> dict:
    """The rig or a replay: the sources, what session.json would hold, the protocol if any."""
    frames = frame_source(args.frames)
    try:
        poses = pose_source(args.poses, reference=args.reference)
    except BaseException:
        frames.close()
        raise
    meta, out = {}, {"auto_accept": False, "speed": None, "protocol": None}
    if kind == "replay" and Path(arg).suffix.lower() not in PLUS_SUFFIXES:
        ds = frames.dataset
        meta = {k: ds.session[k] for k in ("settings", "calibration", "reference_markers") if k in ds.session}
        if (ds.session.get("protocol") or {}).get("phase"):
            out.update(protocol=ds.session["protocol"], auto_accept=True)
        if args.mri is None and (Path(arg) / "phantom").is_dir():
            args.mri = Path(arg) / "phantom"
        rate = _median_rate(ds.image_time_s)
        out["speed"] = (args.rate / rate) if (args.rate and rate) else 1.0
    elif kind == "replay":
        out["speed"] = 1.0
    else:  # the rig: the capture card shows the Logiq E9's screen
        meta["settings"] = {"machine": "GE Logiq E9", "probe": "9L", "screen_layout": "LOGIQ_E9",
                            "depth_in": args.depth_in}
        out["reopen_frames"] = lambda spec=args.frames: frame_source(spec)
        out["reopen_poses"] = lambda spec=args.poses, ref=args.reference: pose_source(spec, reference=ref)
    if args.calibration is not None:
        from lpguide.calibration import ProbeCalibration

        meta["calibration"] = ProbeCalibration.load(args.calibration).to_dict()
    elif "calibration" not in meta and getattr(frames, "calibration", None) is not None:
        meta["calibration"] = frames.calibration
    if args.mri is None:
        frames.close()
        poses.close()
        raise UsageError("--mri or --plan: the planning data to register to (a folder with mri/ and "
                         "landmarks.json, a plan folder, or any source lpguide plan reads)")
    return {**out, "frames": frames, "poses": poses, "session_meta": meta,
            "mri_loader": _loader(args.mri, config.mri_contrast)}


def _median_rate(t) -> float | None:
    import numpy as np

    d = np.diff(np.asarray(t, float))
    d = d[d > 0]
    return float(1.0 / np.median(d)) if len(d) else None


def terminal_controls(session, stop: threading.Event) -> None:
    """Keys from the terminal (one per line) for a session the user drives (module docstring)."""
    if not sys.stdin or not sys.stdin.isatty():
        return

    def loop():
        for line in sys.stdin:
            key = line.strip()
            if stop.is_set():
                return
            if key == "s":
                session.start_sweep()
            elif key == "e":
                session.end_sweep()
            elif key == "a":
                session.accept()
            elif key == "r":
                session.reset()
            elif key == "q":
                stop.set()
                return
            elif key:
                session.mark_landmark(key)
    threading.Thread(target=loop, name="lpguide-keys", daemon=True).start()
