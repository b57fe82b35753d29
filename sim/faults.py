"""Faults a real recording can have, injected into a copy of a dataset's files.

Each fault edits ``poses.csv`` or ``session.json`` of a dataset folder in place (work on a copy:
:func:`copy_dataset`) the way a broken tracker, a wrong export or a slip of the hand would, so
that the pipeline meets them exactly as it would meet a bad file from the rig. The truth sidecar
is never touched: scoring still knows where everything really was.

:data:`TRACKING_FAULTS` (tracking and timing, in ``poses.csv``) and :data:`SESSION_FAULTS` (in
``session.json``) map a name to its function and a one-line description; :func:`inject` applies
one by name. Rows are dataset rows (0-based, the order of ``poses.csv``).
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["SESSION_FAULTS", "TRACKING_FAULTS", "copy_dataset", "inject"]


def copy_dataset(src: str | Path, dst: str | Path, *, with_truth: bool = True) -> Path:
    """Copy a dataset folder (images hard-linked where possible: they are never edited)."""
    src, dst = Path(src), Path(dst)

    def link(a, b):
        try:
            Path(b).hardlink_to(a)
        except OSError:
            shutil.copy2(a, b)

    ignore = None if with_truth else shutil.ignore_patterns("truth")
    shutil.copytree(src, dst, copy_function=link, ignore=ignore)
    for name in ("poses.csv", "session.json"):  # edited: real copies, never links
        p = dst / name
        data = p.read_bytes()
        p.unlink()
        p.write_bytes(data)
    return dst


def _read(ds: Path) -> tuple[list[str], list[list[str]]]:
    with open(ds / "poses.csv", newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def _write(ds: Path, header: list[str], rows: list[list[str]], *, cut_last: bool = False) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    text = buf.getvalue()
    if cut_last:  # the last row cut mid-line, as a killed recording leaves it
        text = text[: text.rstrip("\n").rfind(",")]
    (ds / "poses.csv").write_text(text)


def _col(header: list[str], name: str) -> int:
    return header.index(name)


def _dynamic_rows(ds: Path) -> list[int]:
    phase = (json.loads((ds / "session.json").read_text()).get("protocol") or {}).get("phase") or []
    return [i for i, p in enumerate(phase) if p == "dynamic"]


def swap_markers(ds: Path, a: int = 1, b: int = 2) -> None:
    """Marker columns ``m{a}`` and ``m{b}`` exchanged in every row (a labelling mix-up)."""
    header, rows = _read(ds)
    for ax in ("x_mm", "y_mm", "z_mm", "occluded"):
        ia, ib = _col(header, f"m{a}_{ax}"), _col(header, f"m{b}_{ax}")
        for r in rows:
            r[ia], r[ib] = r[ib], r[ia]
    _write(ds, header, rows)


def _scale_positions(ds: Path, factor: float) -> None:
    header, rows = _read(ds)
    cols = [i for i, h in enumerate(header) if h.endswith(("_x_mm", "_y_mm", "_z_mm"))]
    for r in rows:
        for i in cols:
            if r[i]:
                r[i] = repr(float(r[i]) * factor)
    _write(ds, header, rows)


def metres(ds: Path) -> None:
    """Marker positions written in metres instead of mm."""
    _scale_positions(ds, 1e-3)


def stale_pose(ds: Path) -> None:
    """Every pose shifted down by one row: each frame carries the previous frame's pose."""
    header, rows = _read(ds)
    pose_cols = [i for i, h in enumerate(header) if h == "pose_time_s" or h == "tracker_frame"
                 or h.startswith("m")]
    prev = [rows[0][i] for i in pose_cols]
    for r in rows[1:]:
        cur = [r[i] for i in pose_cols]
        for i, v in zip(pose_cols, prev):
            r[i] = v
        prev = cur
    _write(ds, header, rows)


def marker_jump(ds: Path, mm: float = 15.0, direction: str = "along", first: int | None = None,
                n: int = 2) -> None:
    """Marker 1 moved ``mm`` in ``n`` consecutive dynamic frames (knocked on its post, a ghost).

    ``direction``: ``"along"`` the m1 -> m2 side (changes the marker distances) or ``"normal"``
    to the marker plane (changes them only to second order: undetectable from the tracking).
    """
    header, rows = _read(ds)
    dyn = _dynamic_rows(ds)
    first = dyn[len(dyn) // 2] if first is None else first
    xyz = [[_col(header, f"m{k}_{a}_mm") for a in "xyz"] for k in (1, 2, 3)]
    for r in rows[first:first + n]:
        m = np.array([[float(r[i]) if r[i] else np.nan for i in cols] for cols in xyz])
        if not np.isfinite(m).all():
            continue
        if direction == "along":
            d = m[1] - m[0]
        else:
            d = np.cross(m[1] - m[0], m[2] - m[0])
        m[0] += mm * d / np.linalg.norm(d)
        for i, v in zip(xyz[0], m[0]):
            r[i] = repr(float(v))
    _write(ds, header, rows)


def marker_jump_normal(ds: Path) -> None:
    """Marker 1 moved 15 mm normal to the marker plane in 2 dynamic frames."""
    marker_jump(ds, direction="normal")


def _shift_pose_time(ds: Path, seconds: float) -> None:
    header, rows = _read(ds)
    i = _col(header, "pose_time_s")
    for r in rows:
        if r[i]:
            r[i] = repr(float(r[i]) + seconds)
    _write(ds, header, rows)


def pose_time_old(ds: Path) -> None:
    """Every pose_time_s 10 s older than it was (a tracker clock 10 s behind, a stale stream)."""
    _shift_pose_time(ds, -10.0)


def pose_time_new(ds: Path) -> None:
    """Every pose_time_s 3 s newer than the image it is paired with."""
    _shift_pose_time(ds, 3.0)


def occlusion(ds: Path, rate: float = 0.5, seed: int = 0) -> None:
    """Each marker sample occluded with probability ``rate`` (cells emptied, flag set)."""
    header, rows = _read(ds)
    rng = np.random.default_rng(seed)
    for k in (1, 2, 3):
        cols = [_col(header, f"m{k}_{a}_mm") for a in "xyz"]
        occ = _col(header, f"m{k}_occluded")
        for r in rows:
            if rng.random() < rate:
                for i in cols:
                    r[i] = ""
                r[occ] = "1"
    _write(ds, header, rows)


def nan_cell(ds: Path) -> None:
    """One visible marker coordinate written as ``nan``."""
    header, rows = _read(ds)
    rows[len(rows) // 2][_col(header, "m2_y_mm")] = "nan"
    _write(ds, header, rows)


def truncated_last_row(ds: Path) -> None:
    """The last row cut in the middle (a recording killed mid-write)."""
    header, rows = _read(ds)
    _write(ds, header, rows, cut_last=True)


def _edit_session(ds: Path, fn: Callable[[dict], None]) -> None:
    p = ds / "session.json"
    s = json.loads(p.read_text())
    fn(s)
    p.write_text(json.dumps(s, indent=2) + "\n")


def phase_typo(ds: Path) -> None:
    """``protocol.phase`` says ``Dynamic`` (capitalised) for every dynamic frame."""
    _edit_session(ds, lambda s: s["protocol"].update(
        phase=["Dynamic" if p == "dynamic" else p for p in s["protocol"]["phase"]]))


def _reference_columns(ds: Path, header: list[str]) -> list[list[int]]:
    """The x, y, z columns of the patient reference's three markers."""
    session = json.loads((ds / "session.json").read_text())
    names, ref = session["marker_names"], session.get("reference_markers")
    if not ref:
        raise ValueError(f"{ds}: no patient reference (session.json reference_markers) to fault")
    return [[_col(header, f"m{names.index(r) + 1}_{a}_mm") for a in "xyz"] for r in ref]


def reference_jump(ds: Path, mm: float = 15.0, n: int = 2) -> None:
    """The patient reference's first marker moved ``mm`` toward its second in ``n`` dynamic frames
    from the middle of the phase (a ghost, a marker knocked on its post)."""
    header, rows = _read(ds)
    dyn = _dynamic_rows(ds)
    cols = _reference_columns(ds, header)
    for r in rows[dyn[len(dyn) // 2]:dyn[len(dyn) // 2] + n]:
        m = np.array([[float(r[i]) if r[i] else np.nan for i in c] for c in cols])
        if np.isfinite(m).all():
            m[0] += mm * (m[1] - m[0]) / np.linalg.norm(m[1] - m[0])
            for i, v in zip(cols[0], m[0]):
                r[i] = repr(float(v))
    _write(ds, header, rows)


def reference_bump(ds: Path, mm: float = 6.0, direction=(1.0, 0.0, 0.0)) -> None:
    """The whole patient reference displaced ``mm`` (world ``direction``, default x) from the middle
    of the dynamic phase on, the patient staying where he was (the reference knocked and stuck
    back elsewhere on the skin): its geometry is intact, so only its sudden move shows it."""
    header, rows = _read(ds)
    dyn = _dynamic_rows(ds)
    d = mm * np.asarray(direction, float) / np.linalg.norm(direction)
    cols = _reference_columns(ds, header)
    for r in rows[dyn[len(dyn) // 2]:]:
        for c in cols:
            for i, v in zip(c, d):
                if r[i]:
                    r[i] = repr(float(r[i]) + float(v))
    _write(ds, header, rows)


def landmark_past_end(ds: Path) -> None:
    """One level's landmark capture points past the last frame."""
    def edit(s):
        lf = s["protocol"]["landmark_frames"]
        lf[sorted(lf)[0]] = [len(s["protocol"]["phase"]) + 5]
    _edit_session(ds, edit)


def no_protocol(ds: Path) -> None:
    """``session.json`` without its ``protocol`` (every frame is then a registration frame)."""
    _edit_session(ds, lambda s: s.pop("protocol", None))


def two_markers(ds: Path) -> None:
    """``marker_names`` lists 2 markers (and poses.csv has only their columns)."""
    _edit_session(ds, lambda s: s.update(marker_names=s["marker_names"][:2]))
    header, rows = _read(ds)
    keep = [i for i, h in enumerate(header) if not h.startswith("m3_")]
    _write(ds, [header[i] for i in keep], [[r[i] for i in keep] for r in rows])


def depth_7(ds: Path) -> None:
    """``settings.depth_in`` 7, a depth the screen layout does not have."""
    _edit_session(ds, lambda s: s["settings"].update(depth_in=7))


def calibration_text(ds: Path) -> None:
    """A calibration value that is text (``field_width_mm: "abc"``)."""
    _edit_session(ds, lambda s: s["calibration"].update(field_width_mm="abc"))


def calibration_nan(ds: Path) -> None:
    """A NaN in ``probetip_T_image``."""
    def edit(s):
        s["calibration"]["probetip_T_image"][0][3] = float("nan")
    _edit_session(ds, edit)


def sweep_half(ds: Path) -> None:
    """``protocol.registration_sweep`` names only where the sweep started."""
    _edit_session(ds, lambda s: s["protocol"].update(registration_sweep={"from": "L1"}))


TRACKING_FAULTS: dict[str, Callable[[Path], None]] = {
    "swap-m1-m2": swap_markers,
    "metres": metres,
    "stale-pose": stale_pose,
    "marker-jump": marker_jump,
    "marker-jump-normal": marker_jump_normal,
    "pose-time-old": pose_time_old,
    "pose-time-new": pose_time_new,
    "occlusion-0.5": occlusion,
    "nan-cell": nan_cell,
    "truncated-last-row": truncated_last_row,
    # a dataset with a patient reference (tracking.patient_reference) only
    "reference-jump": reference_jump,
    "reference-bump": reference_bump,
}
SESSION_FAULTS: dict[str, Callable[[Path], None]] = {
    "phase-typo": phase_typo,
    "landmark-past-end": landmark_past_end,
    "no-protocol": no_protocol,
    "two-markers": two_markers,
    "depth-7": depth_7,
    "calibration-text": calibration_text,
    "calibration-nan": calibration_nan,
    "sweep-half": sweep_half,
}


def inject(ds: str | Path, name: str) -> None:
    """Apply the fault ``name`` (a key of :data:`TRACKING_FAULTS` or :data:`SESSION_FAULTS`)."""
    table = {**TRACKING_FAULTS, **SESSION_FAULTS}
    if name not in table:
        raise KeyError(f"unknown fault {name!r} (known: {', '.join(table)})")
    table[name](Path(ds))
