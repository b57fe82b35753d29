"""3D Slicer Markups point lists (``.mrk.json``) of the plan's landmarks: written and read back.

The format is Slicer's own (``markups-schema-v1.0.3``): a ``markups`` list, each a ``Fiducial``
node with a ``coordinateSystem`` (``LPS``, which Slicer writes, or ``RAS``) and its
``controlPoints``, each with a ``label`` and a ``position`` (mm). The plan writes one node per
landmark kind, each point labelled by its level. Read back, a label says what a point is:

- ``L3/L4``: the interspinous target between L3 and L4 (adjacent levels);
- ``L3``: the spinous tip of L3;
- ``L3 centre``: L3's alignment centre (the centroid of its posterior bone under the probe).

Points whose ``positionStatus`` is not ``defined`` (placed and then cleared in Slicer) are
skipped. Entry points and other labels the plan writes for viewing only (``... entry``) are
not landmarks and are refused, as is any label not of these forms: a point a clinician meant as
a landmark must not be silently dropped.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from lpguide.errors import InputError
from lpguide.io_utils import atomic_write, dumps_json
from lpguide.landmarks import LEVELS, Landmarks

__all__ = ["KINDS", "apply_markups", "read_markups", "write_markups"]

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
          "Schema/markups-schema-v1.0.3.json#")
#: landmark kind -> (the Landmarks attribute, the label's form)
KINDS = {"target": "interspinous_targets", "tip": "spinous_tips", "centre": "alignment_centres"}
_LEVEL = "|".join(LEVELS)
_PATTERNS = (
    ("target", re.compile(rf"^({_LEVEL})\s*/\s*({_LEVEL})$", re.I)),
    ("centre", re.compile(rf"^({_LEVEL})\s+(?:centre|center)$", re.I)),
    ("tip", re.compile(rf"^({_LEVEL})$", re.I)),
)
_RAS = np.array([-1.0, -1.0, 1.0])


def write_markups(path: str | Path, name: str, points: Mapping[str, Iterable[float]], *,
                  color: tuple[float, float, float] = (1.0, 0.5, 0.5), description: str = "",
                  locked: bool = False) -> Path:
    """One Slicer point list at ``path``: ``points`` label -> position (``mri`` frame = LPS, mm)."""
    cps = []
    for i, (label, p) in enumerate(points.items()):
        cps.append({"id": str(i + 1), "label": str(label), "description": description,
                    "associatedNodeID": "", "position": [round(float(v), 4) for v in p],
                    "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
                    "selected": True, "locked": locked, "visibility": True, "positionStatus": "defined"})
    doc = {"@schema": SCHEMA,
           "markups": [{"type": "Fiducial", "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm",
                        "locked": locked, "labelFormat": "%N-%d", "controlPoints": cps,
                        "display": {"color": list(color), "selectedColor": list(color),
                                    "pointLabelsVisibility": True, "glyphScale": 2.0, "textScale": 3.0}}]}
    return atomic_write(path, dumps_json(doc))


def read_markups(path: str | Path) -> list[tuple[str, np.ndarray]]:
    """Every defined control point of every point list in a ``.mrk.json`` file: ``(label, position
    in LPS mm)``; a one-line :class:`InputError` naming the file when it is not a markups file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such markups file")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(path, f"not a readable markups file ({err.__class__.__name__})") from None
    nodes = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(nodes, list) or not nodes:
        raise InputError(path, "not a 3D Slicer markups file (no 'markups' list)")
    out = []
    for n, node in enumerate(nodes):
        if not isinstance(node, dict):
            raise InputError(path, f"markups[{n}] is not an object")
        cs = str(node.get("coordinateSystem", "LPS")).upper()
        if cs not in ("LPS", "RAS"):
            raise InputError(path, f"markups[{n}]: coordinateSystem {cs!r} (expected LPS or RAS)")
        units = str(node.get("coordinateUnits", "mm"))
        if units != "mm":
            raise InputError(path, f"markups[{n}]: coordinateUnits {units!r} (expected mm)")
        for i, cp in enumerate(node.get("controlPoints") or []):
            if not isinstance(cp, dict):
                raise InputError(path, f"markups[{n}] control point {i} is not an object")
            if cp.get("positionStatus", "defined") != "defined":
                continue
            try:
                p = np.asarray(cp["position"], float).reshape(3)
            except (KeyError, TypeError, ValueError):
                raise InputError(path, f"markups[{n}] control point {i} ({cp.get('label', '?')!r}): "
                                       "no position of three numbers") from None
            if not np.all(np.isfinite(p)):
                raise InputError(path, f"markups[{n}] control point {i}: position is not finite")
            out.append((str(cp.get("label", "")).strip(), p * _RAS if cs == "RAS" else p))
    return out


def parse_label(label: str) -> tuple[str, str] | None:
    """``(kind, key)`` of a landmark label (module docstring), or None."""
    for kind, pat in _PATTERNS:
        m = pat.match(label.strip())
        if m:
            if kind == "target":
                return kind, f"{m.group(1).upper()}/{m.group(2).upper()}"
            return kind, m.group(1).upper()
    return None


def apply_markups(landmarks: Landmarks, files: Iterable[str | Path]) -> tuple[Landmarks, list[str]]:
    """The landmarks with every point of the markups ``files`` put in place of the computed one
    (or added); returns them and one line per change. Unknown labels, a target between levels that
    are not adjacent and a landmark given twice are one-line errors naming the file."""
    lm = Landmarks(dict(landmarks.spinous_tips), dict(landmarks.alignment_centres),
                   dict(landmarks.interspinous_targets), np.array(landmarks.midline_points, float),
                   np.array(landmarks.midline_direction, float))
    seen: dict[tuple[str, str], Path] = {}
    changes = []
    for f in files:
        f = Path(f)
        for label, p in read_markups(f):
            parsed = parse_label(label)
            if parsed is None:
                raise InputError(f, f"unknown landmark label {label!r} (expected a level as L3 for its spinous "
                                    "tip, 'L3 centre' for its alignment centre, or L3/L4 for a target)")
            kind, key = parsed
            if kind == "target":
                a, b = key.split("/")
                if LEVELS.index(b) - LEVELS.index(a) != 1:
                    raise InputError(f, f"target {label!r}: {a} and {b} are not adjacent levels (cranial first)")
            if (kind, key) in seen:
                raise InputError(f, f"{label!r} is given twice (also in {seen[(kind, key)].name})")
            seen[(kind, key)] = f
            table = getattr(lm, KINDS[kind])
            old = table.get(key)
            table[key] = p
            moved = "added" if old is None else f"moved {np.linalg.norm(p - old):.1f} mm"
            changes.append(f"{KINDS[kind].replace('_', ' ')[:-1]} {key}: {moved} ({f.name})")
    return lm, changes
