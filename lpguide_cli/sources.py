"""Turn ``--frames`` / ``--poses`` specifications into sources (rig, twin or replay).

``--frames``: ``rig`` or ``rig:DEVICE`` (UVC capture card, index or /dev path; default 0),
``sim`` or ``sim:SCENARIO.yaml`` (the twin's screen grabber), ``replay:PATH`` (a recorded
dataset folder or a PLUS sequence file ``.igs.mha`` / ``.seq.mha`` / ``.seq.nrrd``).

``--poses``: ``rig`` or ``rig:HOST[:PORT]`` (Vicon DataStream, default localhost:801),
``sim`` or ``sim:SCENARIO.yaml`` (the twin's Vicon), ``replay:PATH`` (as above).
"""

from __future__ import annotations

from pathlib import Path

from lpguide.errors import UsageError

PLUS_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")


def _split(spec: str, what: str) -> tuple[str, str | None]:
    kind, _, arg = spec.partition(":")
    if kind not in ("rig", "sim", "replay"):
        raise UsageError(f"--{what} {spec!r}: expected rig[:...], sim[:SCENARIO] or replay:PATH")
    if kind == "replay" and not arg:
        raise UsageError(f"--{what} {spec!r}: replay needs a path, e.g. replay:data/session1")
    return kind, arg or None


def source_paths(*specs: str) -> list[Path]:
    """The files and folders the ``--frames`` / ``--poses`` specifications read (replays, scenarios)."""
    paths = []
    for spec in specs:
        kind, _, arg = spec.partition(":")
        if kind in ("replay", "sim") and arg:
            paths.append(Path(arg))
    return paths


_SIM_CACHE: dict[str, object] = {}


def sim_run(scenario_path: str | None):
    """The twin's run for a scenario (sim.session.SimRun: its sources, session and phantom),
    built once and shared by ``--frames sim:...`` and ``--poses sim:...``."""
    from lpguide.paths import SCENARIOS_DIR

    key = str(scenario_path or SCENARIOS_DIR / "default.yaml")
    if key not in _SIM_CACHE:
        from sim.scenario import load_scenario
        from sim.session import build_sim_run

        _SIM_CACHE[key] = build_sim_run(load_scenario(key), show_progress=False)
    return _SIM_CACHE[key]


def _sim_pair(scenario_path: str | None):
    """The twin's frame and pose sources for one scenario (built once, shared by both flags)."""
    run = sim_run(scenario_path)
    return run.frames, run.poses


def frame_source(spec: str):
    """A FrameSource from a ``--frames`` specification."""
    kind, arg = _split(spec, "frames")
    if kind == "rig":
        from lpguide.hardware.uvc import UVCFrameSource

        device: int | str = int(arg) if arg is not None and arg.isdigit() else (arg or 0)
        return UVCFrameSource(device)
    if kind == "sim":
        return _sim_pair(arg)[0]
    path = Path(arg)
    if path.suffix.lower() in PLUS_SUFFIXES:
        from lpguide.hardware.plus_replay import PlusFrameSource

        return PlusFrameSource(path)
    from lpguide.dataset import DatasetFrameSource

    return DatasetFrameSource(path)


def parse_reference(spec: str | None) -> tuple[str | None, tuple[str, ...]]:
    """``--reference SUBJECT:M1,M2,M3`` -> (subject, markers); None -> (None, ())."""
    if spec is None:
        return None, ()
    subject, _, names = spec.partition(":")
    markers = tuple(n.strip() for n in names.split(",") if n.strip())
    if not subject or len(markers) != 3:
        raise UsageError(f"--reference {spec!r}: expected SUBJECT:M1,M2,M3 (the patient reference's "
                         "Vicon subject and its three marker names)")
    return subject, markers


def pose_source(spec: str, reference: str | None = None):
    """A PoseSource from a ``--poses`` specification (``reference``: ``--reference``, rig only)."""
    kind, arg = _split(spec, "poses")
    if reference is not None and kind != "rig":
        raise UsageError("--reference is for the rig's Vicon; the twin's scenario "
                         "(tracking.patient_reference) and a replay say whether they have one")
    if kind == "rig":
        from lpguide.hardware.vicon import ViconPoseSource

        host = arg or "localhost:801"
        subject, markers = parse_reference(reference)
        return ViconPoseSource(host if ":" in host else f"{host}:801", reference_subject=subject,
                               reference_markers=markers)
    if kind == "sim":
        return _sim_pair(arg)[1]
    path = Path(arg)
    if path.suffix.lower() in PLUS_SUFFIXES:
        from lpguide.hardware.plus_replay import PlusPoseSource

        return PlusPoseSource(path)
    from lpguide.dataset import DatasetPoseSource

    return DatasetPoseSource(path)
