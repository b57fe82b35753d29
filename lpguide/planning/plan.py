"""``lpguide plan``: from the planning source to a plan folder that 3D Slicer and ``lpguide process`` read.

The plan (:func:`make_plan`) is the project's anatomy (:mod:`lpguide.anatomy`) computed on the
source's vertebrae: the spinal canal, a dural sac inside it, the landmarks (spinous tips,
alignment centres, interspinous targets, the midline) and, at each target, the widest cone of
straight bone-free needle paths to the skin (its half-angle and axis), and the recommended path:
the midline approach, in the sagittal plane through the target, at the middle of its widest run
of bone-free angles (:func:`midline_path`); where each meets the skin is its entry point, with its
angles from straight posterior (cranial tilt in the sagittal plane, lateral in the transverse
plane). Each target is checked against the anatomy it was planned on (:func:`target_checks`). Landmarks from
Slicer markups files replace the computed ones (:func:`lpguide.planning.markups.apply_markups`);
a moved target gets its own cone and entry point.

The folder (:func:`write_plan`, written whole or not at all) holds, all in the ``mri`` frame
(LPS mm, as DICOM and 3D Slicer's files are):

- ``plan.json``: what was read and how (units, coordinate system, levels), and per target its
  cone half-angle, entry point, path length and angles; ``landmarks.json`` (the pipeline's);
- models: ``bone.stl`` (all vertebrae), ``bones/L1.stl`` ..., ``dural_sac.stl``, ``skin.stl``
  (when the source has an image), each with ``SPACE=LPS`` in its header so that Slicer places it;
- Slicer point lists: ``targets.mrk.json``, ``spinous_tips.mrk.json``,
  ``alignment_centres.mrk.json`` (read back with ``--landmarks``), ``entry_points.mrk.json``
  (each target's midline entry and its widest cone's; for viewing, not read back).

``lpguide process --mri PLAN`` reads the bone, the skin and the landmarks from it, without
segmenting anything again.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from lpguide.anatomy import (
    compute_landmarks,
    dural_sac_mesh,
    estimate_canal,
    free_cone,
    sorted_levels,
)
from lpguide.errors import InputError
from lpguide.geometry.mesh_io import write_stl
from lpguide.geometry.raycast import MeshScene
from lpguide.io_utils import atomic_output_dir, atomic_write, check_output_dir, dumps_json
from lpguide.landmarks import Landmarks
from lpguide.planning.markups import apply_markups, write_markups
from lpguide.planning.sources import PlanningInput

__all__ = ["PLAN_KIND", "Plan", "TargetPlan", "format_plan", "is_plan", "load_plan", "make_plan",
           "write_plan"]

PLAN_KIND = "plan"
#: a spinous tip farther than this from the median of the tips' lateral positions: no spinous process
MAX_TIP_OFF_MIDLINE_MM = 5.0
POSTERIOR = np.array([0.0, 1.0, 0.0])


@dataclass
class TargetPlan:
    """One interspinous target's plan (``mri`` frame, mm / deg).

    Two paths: the *midline* path (the recommended one: the midline approach of a lumbar
    puncture, in the sagittal plane through the target, at the middle of the widest run of
    bone-free angles, ``midline_clearance_deg`` from the nearest blocked one) and the axis of the
    widest cone of bone-free paths (``half_angle_deg``; it may lean to one side, a paramedian
    approach). Entry points are where a path meets the skin (None: no skin surface or no free
    path)."""

    name: str
    target: np.ndarray
    half_angle_deg: float
    axis: np.ndarray  # the widest cone's axis, unit, from the target toward the skin
    entry: np.ndarray | None  # the recommended (midline) path's entry on the skin
    depth_mm: float  # target to that entry (NaN without one)
    cranial_deg: float  # the midline path's tilt from straight posterior toward the head (+)
    midline_clearance_deg: float  # its angle to the nearest blocked midline path (0: none free)
    cone_entry: np.ndarray | None  # where the widest cone's axis meets the skin
    cone_cranial_deg: float  # that axis' tilt toward the head (+), sagittal plane
    cone_lateral_deg: float  # its tilt toward the patient's left (+), transverse plane
    checks: dict = field(default_factory=dict)  # the target's place in the anatomy (:func:`target_checks`)

    def to_dict(self) -> dict:
        r = lambda v: None if v is None else [round(float(x), 3) for x in v]  # noqa: E731
        f = lambda v: None if not np.isfinite(v) else round(float(v), 2)  # noqa: E731
        return {"target_mm": r(self.target),
                "recommended": {"approach": "midline", "entry_mm": r(self.entry), "depth_mm": f(self.depth_mm),
                                "angle_cranial_deg": f(self.cranial_deg),
                                "clearance_deg": f(self.midline_clearance_deg)},
                "widest_cone": {"half_angle_deg": f(self.half_angle_deg), "axis": r(self.axis),
                                "entry_mm": r(self.cone_entry), "angle_cranial_deg": f(self.cone_cranial_deg),
                                "angle_lateral_deg": f(self.cone_lateral_deg)},
                "checks": self.checks}


def midline_path(scene: MeshScene, target: np.ndarray, skin: MeshScene | None,
                 max_deg: float = 60.0, step_deg: float = 0.5) -> tuple[np.ndarray | None, float, float]:
    """The midline path from ``target``: in the sagittal plane through it (directions
    ``(0, cos a, sin a)``, ``a`` from straight posterior toward the head), the middle of the widest
    run of angles whose straight path meets no bone before the skin (before the ray leaves the
    scene without skin). Returns ``(direction, angle a, clearance)`` in deg, the clearance half
    the run's width; ``(None, nan, 0)`` when no angle is free."""
    a = np.arange(-max_deg, max_deg + 1e-9, step_deg)
    d = np.stack([np.zeros_like(a), np.cos(np.radians(a)), np.sin(np.radians(a))], 1)
    o = np.broadcast_to(np.asarray(target, float), d.shape)
    t_bone, _ = scene.first_hit(o, d)
    limit = skin.first_hit(o, d)[0] if skin is not None else np.full(len(a), np.inf)
    free = ~(t_bone < limit)
    if not free.any():
        return None, float("nan"), 0.0
    # the longest run of free angles (its ends count as blocked: the search stops there)
    padded = np.concatenate([[False], free, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(int)))
    starts, ends = edges[::2], edges[1::2]
    k = int(np.argmax(ends - starts))
    i0, i1 = starts[k], ends[k] - 1
    mid = 0.5 * (a[i0] + a[i1])
    direction = np.array([0.0, np.cos(np.radians(mid)), np.sin(np.radians(mid))])
    return direction, float(mid), float(0.5 * (a[i1] - a[i0]) + 0.5 * step_deg)


def target_checks(name: str, p: np.ndarray, landmarks: Landmarks, scene: MeshScene, sac: MeshScene) -> dict:
    """Where a target lies in the anatomy it was planned on: outside bone, inside the dural sac,
    between its two levels' spinous tips along the spine (``between_tips``; the fraction of the way
    from the upper tip's height to the lower's), and its distance from the midline (mm, from the
    line through the two tips)."""
    a, b = name.split("/")
    out = {"outside_bone": bool(not scene.inside(p[None])[0]), "inside_sac": bool(sac.inside(p[None])[0])}
    tips = landmarks.spinous_tips
    if a in tips and b in tips:
        ta, tb = np.asarray(tips[a], float), np.asarray(tips[b], float)
        f = float((ta[2] - p[2]) / (ta[2] - tb[2])) if abs(ta[2] - tb[2]) > 1e-6 else float("nan")
        out["between_tips"] = round(f, 3)
        out["off_midline_mm"] = round(float(abs(p[0] - (ta[0] + f * (tb[0] - ta[0])))), 2)
    return out


@dataclass
class Plan:
    """What :func:`make_plan` made: the source's meshes, the sac, the landmarks and the targets."""

    source: PlanningInput
    dural_sac: trimesh.Trimesh
    landmarks: Landmarks
    targets: dict[str, TargetPlan]
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # what to check before trusting the plan


def _on_skin(p: np.ndarray, d: np.ndarray | None, skin: MeshScene | None) -> tuple[np.ndarray | None, float]:
    if skin is None or d is None:
        return None, float("nan")
    t, _ = skin.first_hit(p[None], d[None])
    return (p + float(t[0]) * d, float(t[0])) if np.isfinite(t[0]) else (None, float("nan"))


def _target_plan(name: str, p: np.ndarray, scene: MeshScene, skin: MeshScene | None, checks: dict) -> TargetPlan:
    half, axis, _ = free_cone(scene, p, skin=skin)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    cone_entry, _ = _on_skin(p, axis, skin)
    d, a, clear = midline_path(scene, p, skin)
    entry, depth = _on_skin(p, d, skin)
    return TargetPlan(name, np.asarray(p, float), half, axis, entry, depth, a, clear, cone_entry,
                      float(np.degrees(np.arctan2(axis[2], axis[1]))),
                      float(np.degrees(np.arctan2(axis[0], axis[1]))), checks)


def make_plan(inp: PlanningInput, markups: Iterable[str | Path] = ()) -> Plan:
    """The plan of a planning source (module docstring); ``markups``: Slicer point lists whose
    landmarks replace the computed ones."""
    bones = {k: inp.bones[k] for k in sorted_levels(inp.bones)}
    try:
        canal = estimate_canal(bones)
    except ValueError:
        raise InputError(inp.source, "no spinal canal found in two adjacent vertebrae (the arches must close "
                                     "the canal; is +y posterior?)") from None
    sac = dural_sac_mesh(bones, canal)
    lm, _ = compute_landmarks(bones, sac, inp.skin, canal)
    notes = list(inp.notes)
    files = list(markups)
    if files:
        lm, changes = apply_markups(lm, files)
        notes += [f"markups: {c}" for c in changes] or ["markups: no landmark in the files"]
    if not lm.interspinous_targets:
        raise InputError(inp.source, "no interspinous target: no two adjacent vertebrae with a canal")
    scene = MeshScene(bones)
    sac_scene = MeshScene(sac)
    skin = MeshScene(inp.skin) if inp.skin is not None else None
    targets = {}
    for k, p in lm.interspinous_targets.items():
        p = np.asarray(p, float)
        targets[k] = _target_plan(k, p, scene, skin, target_checks(k, p, lm, scene, sac_scene))
    # the gaps between levels that got no target, and why
    levels = list(bones)
    for a, b in zip(levels[:-1], levels[1:]):
        name = f"{a}/{b}"
        if name in targets or "L" not in a + b:
            continue
        why = [lv for lv in (a, b) if lv not in canal.levels]
        notes.append(f"no target at {name}: " + (f"no spinal canal found in {', '.join(why)}" if why
                                                 else "not a lumbar gap"))
    warnings = []
    for k, t in targets.items():
        bad = [c for c in ("outside_bone", "inside_sac") if not t.checks.get(c, True)]
        if bad or not 0.0 < t.checks.get("between_tips", 0.5) < 1.0:
            warnings.append(f"target {k} is not where a target belongs ({', '.join(bad) or 'not between its tips'}"
                            "): check it in 3D Slicer")
    # a spinous tip is the most posterior bone within 15 mm of the vertebra's midline: one that far
    # out means the vertebra has no spinous process (lost to a neighbour where touching vertebrae
    # were told apart, or not segmented), and its landmarks and the targets beside it are suspect
    tips = {k: np.asarray(v, float) for k, v in lm.spinous_tips.items()}
    if len(tips) >= 3:
        mid = float(np.median([v[0] for v in tips.values()]))
        for k, v in tips.items():
            if abs(v[0] - mid) > MAX_TIP_OFF_MIDLINE_MM:
                warnings.append(f"{k} has no spinous process on the midline (its most posterior bone lies "
                                f"{abs(v[0] - mid):.0f} mm to the side): its parts may belong to a neighbour; check "
                                "the vertebrae in 3D Slicer (or plan from a label map)")
    return Plan(inp, sac, lm, targets, notes, warnings)


def write_plan(plan: Plan, out: str | Path) -> Path:
    """The plan folder (module docstring), complete or not at all; returns its path."""
    out = check_output_dir(out, PLAN_KIND, inputs=[plan.source.source])
    lm = plan.landmarks
    with atomic_output_dir(out, PLAN_KIND, inputs=[plan.source.source]) as tmp:
        (tmp / "bones").mkdir()
        for k, m in plan.source.bones.items():
            write_stl(m, tmp / "bones" / f"{k}.stl")
        write_stl(trimesh.util.concatenate(list(plan.source.bones.values())), tmp / "bone.stl")
        write_stl(plan.dural_sac, tmp / "dural_sac.stl")
        if plan.source.skin is not None:
            write_stl(plan.source.skin, tmp / "skin.stl")
        lm.save(tmp / "landmarks.json")
        write_markups(tmp / "targets.mrk.json", "targets", lm.interspinous_targets, color=(1.0, 0.2, 0.2))
        write_markups(tmp / "spinous_tips.mrk.json", "spinous tips", lm.spinous_tips, color=(0.2, 0.6, 1.0))
        write_markups(tmp / "alignment_centres.mrk.json", "alignment centres",
                      {f"{k} centre": p for k, p in lm.alignment_centres.items()}, color=(0.3, 0.9, 0.3))
        entries = {f"{k} entry": t.entry for k, t in plan.targets.items() if t.entry is not None}
        entries.update({f"{k} cone entry": t.cone_entry for k, t in plan.targets.items() if t.cone_entry is not None})
        if entries:
            write_markups(tmp / "entry_points.mrk.json", "entry points", entries, color=(1.0, 0.9, 0.1),
                          description="recommended entry (viewing only: not read back)", locked=True)
        doc = {"frame": "mri (LPS)", "units": "mm", "source": str(plan.source.source),
               "source_kind": plan.source.kind, "source_units": plan.source.units,
               "source_space": plan.source.space, "notes": plan.notes, "warnings": plan.warnings,
               "levels": list(plan.source.bones),
               "skin": plan.source.skin is not None,
               "targets": {k: t.to_dict() for k, t in plan.targets.items()}}
        atomic_write(tmp / "plan.json", dumps_json(doc))
    return Path(out)


def is_plan(folder: str | Path) -> bool:
    """Whether ``folder`` is a plan folder (it has ``plan.json``)."""
    return (Path(folder) / "plan.json").is_file()


def load_plan(folder: str | Path) -> tuple[trimesh.Trimesh, trimesh.Trimesh, Landmarks, dict]:
    """A plan's bone and skin surfaces, landmarks and ``plan.json``, for the pipeline; a one-line
    :class:`InputError` when a file is missing (a plan without skin: planned from a label map or
    meshes alone, which the pipeline's skin checks and landmark captures cannot use)."""
    from lpguide.geometry.mesh_io import load_mesh

    folder = Path(folder)
    try:
        doc = json.loads((folder / "plan.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(folder / "plan.json", f"not a readable plan ({err.__class__.__name__})") from None
    if not (folder / "skin.stl").is_file():
        raise InputError(folder, "the plan has no skin.stl (planned from a label map or meshes alone): plan "
                                 "from the image too (lpguide plan IMAGE --labels-map LABELS)")
    for name in ("bone.stl", "landmarks.json"):
        if not (folder / name).is_file():
            raise InputError(folder / name, "missing from the plan folder")
    return load_mesh(folder / "bone.stl"), load_mesh(folder / "skin.stl"), Landmarks.load(folder / "landmarks.json"), doc


def format_plan(plan: Plan, out: Path | None = None) -> str:
    """The plan's summary: how the source was read, then a table of the targets."""
    lines = [f"plan of {plan.source.source}" + (f" -> {out}" if out else "")]
    lines += [f"  {n}" for n in plan.notes]
    lines += [f"  WARNING: {w}" for w in plan.warnings]
    lines.append("")
    lines.append(f"  {'target':8s} {'midline path':>13s} {'clearance':>10s} {'depth':>9s}  {'entry (LPS mm)':24s}"
                 f" {'widest cone':>12s} {'its tilt: cranial, lateral':>27s}")
    for k, t in plan.targets.items():
        entry = "-" if t.entry is None else "(" + ", ".join(f"{v:.1f}" for v in t.entry) + ")"
        depth = "-" if not np.isfinite(t.depth_mm) else f"{t.depth_mm:.1f} mm"
        path = "none free" if not np.isfinite(t.cranial_deg) else f"{t.cranial_deg:+.1f} deg"
        lines.append(f"  {k:8s} {path:>13s} {t.midline_clearance_deg:6.1f} deg {depth:>9s}  {entry:24s} "
                     f"{t.half_angle_deg:8.1f} deg {t.cone_cranial_deg:+13.1f} deg, {t.cone_lateral_deg:+.1f} deg")
    lines.append("  (angles from straight posterior: + toward the head, + toward the patient's left)")
    return "\n".join(lines)
