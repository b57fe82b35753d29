"""The planning data a lab brings, read into vertebra meshes (and the skin) in the ``mri`` frame.

``mri`` is the patient frame of DICOM: LPS (+x left, +y posterior, +z superior), millimetres.
:func:`read_planning_source` accepts:

- a **DICOM series** (a folder of ``.dcm`` files, or a folder with ``mri/``): the bone is
  segmented (:func:`lpguide.mri.segment.bone_surface_mesh`, the MRI path the pipeline uses), its
  connected parts are the vertebrae, and the skin is the body's surface
  (:func:`lpguide.mri.segment.skin_surface_mesh`);
- a **NIfTI or NRRD volume** (``.nii``, ``.nii.gz``: RAS in the file, as NIfTI defines it;
  ``.nrrd``: the frame its ``space`` field names, :mod:`lpguide.mri.nrrd`): an image is
  segmented like a DICOM series; a **label map** (integer voxels with few values) gives one
  vertebra per label. Labels are numbered as TotalSegmentator numbers them (26 = S1 ... 31 = L1,
  32 = T12) unless ``labels`` names them (``{29: "L3", ...}``); a **3D Slicer segmentation**
  (``.seg.nrrd``) names its segments: a segment whose name holds a level (``L3``,
  ``L3 vertebra``, ``vertebrae_L3``; ``sacrum`` is S1) is that vertebra, the others (skin, ...)
  are left out. An image with ``labels_path`` beside it gives the bones from the label map or
  segmentation and the skin from the image;
- **meshes** (STL, PLY, OBJ, VTK: :mod:`lpguide.geometry.vtk_legacy`, :mod:`lpguide.geometry.vtk_xml`): one file whose
  connected parts are the vertebrae, or a folder with one file per vertebra named by its level
  (``L3.stl``). The coordinate system is read from the ``SPACE=LPS`` / ``SPACE=RAS`` comment 3D
  Slicer writes in the file's header (Slicer writes
  LPS since 4.11 and assumes LPS when a file says nothing; so does this), or given as ``space``:
  ``LPS``, ``RAS`` or any three-letter code of where the file's +x, +y, +z point (the Visible
  Human meshes in the shared data are ``ALS``: +x anterior, +y left, +z superior). Units are
  millimetres or metres: found from the size of a vertebra (a lumbar vertebra is 40-100 mm
  across) unless ``units`` says.

Levels: a label map names its own. Parts of a mesh or a segmented image are ordered head to foot
and named from ``levels`` (one name per part), else from ``first_level`` (consecutive names from
it), else from the sacrum: the most caudal part when it is much larger than the others (a sacrum
is about twice a lumbar vertebra's volume) is S1 and the parts above it L5, L4, ...

Every problem is a one-line :class:`~lpguide.errors.InputError` naming the file: no vertebra,
an implausible size, vertebrae not stacked head to foot (not a patient frame), spinous processes
pointing anterior (RAS read as LPS), files of one folder in different coordinate systems.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from lpguide.errors import InputError, UsageError
from lpguide.geometry.mesh_io import closed_part as _clean
from lpguide.landmarks import LEVELS

__all__ = ["MESH_SUFFIXES", "PlanningInput", "axes_matrix", "name_levels", "read_planning_source"]

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".vtk", ".vtp")
NIFTI_SUFFIXES = (".nii", ".nii.gz")
NRRD_SUFFIXES = (".nrrd",)  # also 3D Slicer's .seg.nrrd
#: a lumbar vertebra's largest extent (mm): between these it is millimetres, 1000 times smaller metres
VERTEBRA_SIZE_MM = (20.0, 250.0)
#: smaller parts of a split mesh or segmentation are not vertebrae (osteophytes, noise), mm^3
MIN_PART_MM3 = 1000.0
#: the most caudal part is the sacrum when its volume is at least this times the median of the others
SACRUM_VOLUME_RATIO = 1.5
_AXES = {"L": (0, 1.0), "R": (0, -1.0), "P": (1, 1.0), "A": (1, -1.0), "S": (2, 1.0), "I": (2, -1.0)}


@dataclass
class PlanningInput:
    """What :func:`read_planning_source` read: ``bones`` level -> watertight mesh (``mri`` frame,
    LPS mm), head to foot; ``skin`` the body's surface when the source has an image, else None;
    ``notes``: one line each on how it was read (kind, units, coordinate system, levels)."""

    source: Path
    kind: str
    bones: dict[str, trimesh.Trimesh]
    skin: trimesh.Trimesh | None = None
    notes: list[str] = field(default_factory=list)
    units: str = "mm"
    space: str = "LPS"


def axes_matrix(code: str, where: str = "space") -> np.ndarray:
    """The (3, 3) rotation taking a file's axes, named by a three-letter code of where its +x, +y
    and +z point (``LPS``, ``RAS``, ``ALS``, ...), into LPS; a :class:`UsageError` on a bad code."""
    code = str(code).upper()
    if len(code) != 3 or any(c not in _AXES for c in code) or len({_AXES[c][0] for c in code}) != 3:
        raise UsageError(f"{where}: {code!r} is not a coordinate-system code (three letters, one of L/R, "
                         "P/A and S/I each, e.g. LPS, RAS)")
    M = np.zeros((3, 3))
    for col, c in enumerate(code):
        row, sign = _AXES[c]
        M[row, col] = sign
    return M


def _header_space(path: Path) -> str | None:
    """The ``SPACE=...`` 3D Slicer writes in a mesh file's header (STL's first 80 bytes or first
    line, a comment of OBJ and PLY, legacy VTK's title line; an XML VTK file's field-data array
    ``SPACE``), or None."""
    if path.suffix.lower() == ".vtp":
        from lpguide.geometry.vtk_xml import read_vtp

        space = read_vtp(path)[2]
        return space if space in ("LPS", "RAS") else None
    try:
        with path.open("rb") as f:
            head = f.read(4096)
    except OSError as err:
        raise InputError(path, f"cannot read ({err.strerror})") from None
    text = head.decode("latin-1", "replace").upper()
    for code in ("LPS", "RAS"):
        if f"SPACE={code}" in text:
            return code
    return None


def _units_scale(extents: Sequence[float], units: str, where: str) -> tuple[float, str, str]:
    """(scale to mm, units used, how it was decided) from the parts' largest extents."""
    size = float(np.median(extents))
    lo, hi = VERTEBRA_SIZE_MM
    if units == "mm":
        return 1.0, "mm", "mm (--units)"
    if units == "m":
        return 1000.0, "m", "metres (--units), scaled to mm"
    if lo <= size <= hi:
        return 1.0, "mm", f"mm (a vertebra {size:.0f} units across)"
    if lo <= size * 1000.0 <= hi:
        return 1000.0, "m", f"metres (a vertebra {size:.3f} units across), scaled to mm"
    raise InputError(where, f"a vertebra is {size:.3g} units across: neither mm ({lo:g}-{hi:g}) nor "
                            "metres; give --units")


def name_levels(parts: list[trimesh.Trimesh], where: str, levels: Sequence[str] | None = None,
                first_level: str | None = None) -> tuple[dict[str, trimesh.Trimesh], str]:
    """Name vertebra parts (``mri`` frame) head to foot; returns them and how they were named."""
    parts = sorted(parts, key=lambda p: -float(p.centroid[2]))
    n = len(parts)
    if levels:
        levels = [str(v).strip().upper() for v in levels]
        bad = [v for v in levels if v not in LEVELS]
        if bad:
            raise UsageError(f"--levels: unknown level {bad[0]!r} (known: {', '.join(LEVELS)})")
        if len(levels) != n:
            raise InputError(where, f"{n} vertebra parts found but {len(levels)} level names given "
                                    f"({','.join(levels)})")
        return dict(zip(levels, parts)), "levels as given"
    if first_level:
        first = str(first_level).strip().upper()
        if first not in LEVELS:
            raise UsageError(f"--first-level: unknown level {first!r} (known: {', '.join(LEVELS)})")
        i = LEVELS.index(first)
        if i + n > len(LEVELS):
            raise InputError(where, f"{n} vertebra parts from {first} run past S1")
        return dict(zip(LEVELS[i : i + n], parts)), f"named from the first level, {first}"
    vol = np.array([abs(p.volume) for p in parts])
    if n >= 2 and vol[-1] >= SACRUM_VOLUME_RATIO * float(np.median(vol[:-1])):
        i = LEVELS.index("S1") - (n - 1)
        if i < 0:
            raise InputError(where, f"{n} vertebra parts above the sacrum: more than T12-L5")
        return dict(zip(LEVELS[i:], parts)), (f"named from the sacrum (the lowest part, {vol[-1] / 1000:.0f} cm^3, "
                                              f"{vol[-1] / np.median(vol[:-1]):.1f} times the others)")
    raise InputError(where, f"cannot tell the levels of {n} vertebra parts: no sacrum among them (the lowest "
                            "is not larger than the others); give --levels or --first-level")


#: a thoracolumbar vertebra's height head to foot, processes included, is at most this (41-62 mm on
#: the real meshes here; two of them together 77-96 mm): a taller part holds more than one
MAX_VERTEBRA_HEIGHT_MM = 70.0


def _check_patient_frame(bones: Mapping[str, trimesh.Trimesh], where: str) -> None:
    """Vertebrae stacked along z and spinous processes toward +y: the frame is LPS; and no lumbar
    part taller than a vertebra (touching vertebrae left together)."""
    for k, m in bones.items():
        h = float(m.extents[2])
        if k != "S1" and h > MAX_VERTEBRA_HEIGHT_MM:
            raise InputError(where, f"part {k} is {h:.0f} mm head to foot, more than one vertebra (at most "
                                    f"{MAX_VERTEBRA_HEIGHT_MM:.0f}): touching vertebrae were not told apart; plan "
                                    "from a label map of the vertebrae")
    if len(bones) >= 2:
        c = np.array([m.centroid for m in bones.values()])
        span = c.max(axis=0) - c.min(axis=0)
        if span[2] < 1.5 * max(span[0], span[1]):
            raise InputError(where, "the vertebrae are not stacked head to foot along z: the file is not in a "
                                    "patient frame as read (give --space, e.g. RAS or ALS)")
    # a vertebra is mirror-symmetric about its sagittal plane (x = const in LPS), not about a
    # coronal one: a file turned about z (its front-back axis read as left-right) fails this
    asym = [(_mirror_gap(m, 0), _mirror_gap(m, 1)) for m in bones.values()]
    if np.median([a for a, _ in asym]) > np.median([b for _, b in asym]):
        raise InputError(where, "the vertebrae are mirror-symmetric about a plane y = const, not x = const: "
                                "their left-right axis is not x as read (give --space, e.g. ALS)")
    # a vertebra reaches much farther posterior of its centroid (the spinous process) than anterior
    # of it (the body's front); the median over the levels decides
    reach = [float(m.vertices[:, 1].max() - m.centroid[1]) - float(m.centroid[1] - m.vertices[:, 1].min())
             for m in bones.values()]
    if np.median(reach) < 0:
        raise InputError(where, "the spinous processes point to -y (anterior in LPS): the file is in another "
                                "frame than assumed (give --space, e.g. RAS)")


def _mirror_gap(mesh: trimesh.Trimesh, axis: int, n: int = 2000) -> float:
    """Median distance (mm) from the vertices mirrored about the plane through the centroid normal
    to ``axis`` to the nearest vertex: small for a plane of symmetry."""
    from scipy.spatial import cKDTree

    v = np.asarray(mesh.vertices, float)
    sub = v[:: max(1, len(v) // n)].copy()
    c = float(mesh.centroid[axis])
    sub[:, axis] = 2.0 * c - sub[:, axis]
    return float(np.median(cKDTree(v).query(sub)[0]))


def _split(mesh: trimesh.Trimesh, where: str) -> list[trimesh.Trimesh]:
    parts = [p for p in mesh.split(only_watertight=False) if abs(p.volume) >= MIN_PART_MM3]
    if not parts:
        raise InputError(where, f"no vertebra: no closed part of at least {MIN_PART_MM3 / 1000:g} cm^3")
    return parts


def _read_mesh(path: Path) -> trimesh.Trimesh:
    if path.suffix.lower() == ".vtk":  # 3D Slicer's own model format (legacy VTK polydata)
        from lpguide.geometry.vtk_legacy import read_vtk_polydata

        v, f, _ = read_vtk_polydata(path)
        return trimesh.Trimesh(v, f, process=False)
    if path.suffix.lower() == ".vtp":  # and its XML one
        from lpguide.geometry.vtk_xml import read_vtp

        v, f, _ = read_vtp(path)
        return trimesh.Trimesh(v, f, process=False)
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as err:  # noqa: BLE001 - trimesh raises many kinds on a corrupt file
        raise InputError(path, f"cannot read the mesh ({type(err).__name__}: {err})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError(path, "the file holds no triangles")
    return m


def _read_meshes(path: Path, *, units: str, space: str, levels, first_level) -> PlanningInput:
    """Meshes: one file (its connected parts) or a folder of one file per level."""
    if path.is_dir():
        if levels or first_level:
            raise UsageError("--levels / --first-level: a folder of meshes is named by its file names")
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES and not p.name.startswith("."))
        named = {p.stem.split(".")[0].upper(): p for p in files}
        per_level = {k: v for k, v in named.items() if k in LEVELS}
        if not per_level:
            raise InputError(path, f"no mesh named by a level ({', '.join(LEVELS)}, e.g. L3.stl) in the folder")
        spaces = {k: _header_space(p) for k, p in per_level.items()}
    else:
        per_level = {"": path}
        spaces = {"": _header_space(path)}
    stated = {s for s in spaces.values() if s}
    if len(stated) > 1:
        detail = ", ".join(f"{per_level[k].name} SPACE={s}" for k, s in spaces.items() if s)
        raise InputError(path, f"mixed coordinate systems ({detail}): export every model in one")
    if space == "auto":
        code = stated.pop() if stated else "LPS"
        how = (f"{code} (SPACE={code} in the header)" if spaces and any(spaces.values())
               else "LPS (no SPACE in the header: 3D Slicer's default since 4.11)")
    else:
        code = space.upper()
        how = f"{code} (--space)"
    R = axes_matrix(code, "--space")
    raw = {k: _read_mesh(p) for k, p in per_level.items()}
    if "" in raw:  # one file: its connected parts (units decided on the largest few)
        merged = trimesh.Trimesh(np.asarray(raw[""].vertices, float), raw[""].faces, process=True)
        pieces = [p for p in merged.split(only_watertight=False) if len(p.faces) >= 20] or [merged]
        extents = sorted(float(max(p.extents)) for p in pieces)[-6:]
        scale, used, units_how = _units_scale(extents, units, str(path))
        parts = []
        for p in pieces:
            p = trimesh.Trimesh(np.asarray(p.vertices, float) * scale @ R.T, p.faces, process=False)
            if abs(p.volume) >= MIN_PART_MM3:
                parts.append(p)
        if not parts:
            raise InputError(path, f"no vertebra: no closed part of at least {MIN_PART_MM3 / 1000:g} cm^3")
        bones, naming = name_levels(parts, str(path), levels, first_level)
        bones = {k: _clean(m, f"{path} part {k}") for k, m in bones.items()}
    else:
        scale, used, units_how = _units_scale([float(max(m.extents)) for m in raw.values()], units, str(path))
        bones = {}
        for k, m in raw.items():
            mm = trimesh.Trimesh(np.asarray(m.vertices, float) * scale @ R.T, m.faces, process=False)
            bones[k] = _clean(mm, str(per_level[k]))
        bones = dict(sorted(bones.items(), key=lambda kv: LEVELS.index(kv[0])))
        naming = "levels from the file names"
    _check_patient_frame(bones, str(path))
    return PlanningInput(path, "meshes", bones, None,
                         [f"meshes: {len(bones)} vertebrae ({', '.join(bones)}), {naming}",
                          f"units: {units_how}", f"coordinate system: {how}"], used, code)


def _segment_level(name: str) -> str | None:
    """The level a segment's name gives (``L3``, ``L3 vertebra``, ``vertebrae_L3``, ``sacrum``), or None."""
    m = re.search(r"(?<![A-Z0-9])(" + "|".join(LEVELS) + r")(?![0-9])", name.upper())
    if m:
        return m.group(1)
    return "S1" if "SACRUM" in name.upper() else None


def _read_label_file(path: Path, labels: Mapping[int, str] | None
                     ) -> tuple[np.ndarray, np.ndarray, Mapping[int, str] | None, str]:
    """A label map (NIfTI, NRRD) or a Slicer segmentation as ``(labels [i, j, k], mri_T_voxel,
    value -> level or None, how)``."""
    from lpguide.mri.labelmap import read_labelmap

    name = path.name.lower()
    if name.endswith(".seg.nrrd"):
        from lpguide.mri.nrrd import read_segmentation

        data, T, names = read_segmentation(path)
        if labels:
            raise UsageError("--labels: a Slicer segmentation names its own segments")
        levels = {v: _segment_level(n) for v, n in names.items()}
        named = {v: lv for v, lv in levels.items() if lv}
        if not named:
            raise InputError(path, f"no segment named by a level (e.g. 'L3'): the segments are "
                                   f"{', '.join(names.values())}")
        dup = [lv for lv in set(named.values()) if list(named.values()).count(lv) > 1]
        if dup:
            raise InputError(path, f"two segments name level {dup[0]}")
        other = [names[v] for v in names if v not in named]
        how = "segments named by their levels" + (f" (not vertebrae: {', '.join(other)})" if other else "")
        return data.transpose(2, 1, 0), T, named, how
    if name.endswith(NRRD_SUFFIXES):
        from lpguide.mri.nrrd import read_nrrd

        arr, T, _ = read_nrrd(path)
        if arr.ndim != 3 or not _is_label_map(arr):
            raise InputError(path, "not a label map (expected integer labels on a 3-D grid)")
        return np.rint(arr).astype(np.int32).transpose(2, 1, 0), T, labels, ""
    data, T = read_labelmap(path)
    return data, T, labels, ""


def _labels_to_bones(data: np.ndarray, mri_T_voxel: np.ndarray, where: Path,
                     labels: Mapping[int, str] | None, how: str = "") -> tuple[dict[str, trimesh.Trimesh], str]:
    from lpguide.mri.labelmap import TOTALSEG_VERTEBRAE, mask_mesh

    present = {int(v) for v in np.unique(data) if v != 0}
    if labels:
        names = {int(k): str(v).upper() for k, v in labels.items()}
        bad = [v for v in names.values() if v not in LEVELS]
        if bad:
            raise UsageError(f"--labels: unknown level {bad[0]!r} (known: {', '.join(LEVELS)})")
        how = how or "labels as given"
    else:
        names = dict(TOTALSEG_VERTEBRAE)
        how = "labels numbered as TotalSegmentator numbers them"
    wanted = {v: n for v, n in names.items() if v in present and n in LEVELS}
    if not wanted:
        shown = sorted(present)[:12]
        raise InputError(where, f"no vertebra label: the label map holds {shown} and {how} none of them is "
                                f"{'/'.join(LEVELS[:1] + LEVELS[-1:])} or between; give --labels (e.g. 5=L3)")
    bones = {}
    for value, name in sorted(wanted.items(), key=lambda kv: LEVELS.index(kv[1])):
        m = mask_mesh(data == value, mri_T_voxel)
        if m is None:
            raise InputError(where, f"label {value} ({name}) is too small to mesh")
        bones[name] = _clean(m, f"{where} label {value} ({name})")
    return bones, how


def _is_label_map(data: np.ndarray) -> bool:
    """Integer-valued voxels with at most 256 values (a label map), not an image."""
    sample = data.ravel()[:: max(1, data.size // 2_000_000)]
    if not np.allclose(sample, np.rint(sample)):
        return False
    return len(np.unique(sample)) <= 256


#: a vertebra's core (the bone deeper than this under its surface, mm) is at least this big, mm^3
CORE_MIN_MM3 = 2000.0


def touching_vertebrae(mask: np.ndarray, spacing_kji, max_depth_mm: float = 6.0, grid_mm: float = 0.8
                       ) -> tuple[np.ndarray, int, float]:
    """Vertebrae that touch in a bone mask (``[k, j, i]``), told apart: ``(labels, n, depth)``.

    Where vertebrae meet (facet joints, a thin disc at a coarse resolution) the segmented bone is
    one connected piece, joined by bridges a few millimetres thick, while each vertebra's body is
    some 30 mm across. The bone deeper than ``depth`` under its surface (the distance transform,
    mm) falls apart into one core per vertebra: ``depth`` is the smallest of 1, 2, ... ``max_depth_mm``
    giving the most cores of at least :data:`CORE_MIN_MM3` (smaller cores are processes and
    noise). A watershed of the distance from those cores, inside the mask, gives every bone voxel
    to one of them (a bridge goes to the core whose bone reaches it deepest). All of it on the
    mask sampled every ``grid_mm`` or so (the cores are tens of mm across), then every voxel of
    the mask given its nearest label. ``labels`` is 0 outside the bone, 1..n; ``depth`` NaN and
    ``labels`` the connected parts when no piece holds two cores."""
    from scipy import ndimage
    from skimage.segmentation import watershed

    st = np.ones((3, 3, 3), bool)
    parts, n_parts = ndimage.label(mask, st)
    nz = [np.flatnonzero(mask.any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1))]
    if nz[0].size == 0:
        return parts, 0, float("nan")
    crop = tuple(slice(int(z[0]), int(z[-1]) + 1) for z in nz)
    step = tuple(max(1, int(round(grid_mm / float(s)))) for s in spacing_kji)
    m = mask[crop][:: step[0], :: step[1], :: step[2]]
    sp = tuple(float(s) * k for s, k in zip(spacing_kji, step))
    dist = ndimage.distance_transform_edt(m, sampling=sp).astype(np.float32)
    voxel = float(np.prod(sp))
    best = (0, float("nan"), None)
    for depth in np.arange(1.0, max_depth_mm + 0.5, 1.0):
        cores, n = ndimage.label(dist > depth, st)
        if n == 0:
            break
        big = np.flatnonzero(np.bincount(cores.ravel())[1:] * voxel >= CORE_MIN_MM3) + 1
        if len(big) > best[0]:
            best = (len(big), float(depth), (cores, big))
    if best[2] is None or best[0] <= n_parts:
        return parts, n_parts, float("nan")
    cores, big = best[2]
    markers = np.zeros(m.shape, np.int32)
    for i, c in enumerate(big, 1):
        markers[cores == c] = i
    lab = watershed(-dist, markers, mask=m)
    # every coarse cell gets its nearest label, every bone voxel its cell's
    idx = ndimage.distance_transform_edt(lab == 0, return_distances=False, return_indices=True)
    lab = lab[tuple(idx)]
    sub = mask[crop]
    kk, jj, ii = np.nonzero(sub)
    full = np.zeros(sub.shape, np.int32)
    full[kk, jj, ii] = lab[np.minimum(kk // step[0], lab.shape[0] - 1), np.minimum(jj // step[1], lab.shape[1] - 1),
                           np.minimum(ii // step[2], lab.shape[2] - 1)]
    out = np.zeros(mask.shape, np.int32)
    out[crop] = full
    return out, len(big), best[1]


def _skin(vol) -> trimesh.Trimesh:
    """The body's surface (:func:`lpguide.mri.segment.skin_surface_mesh`) on about 0.9 mm pixels in the
    slice: every third of a 0.293 mm MRI's (as the pipeline does), every one of a 3 mm CT's."""
    from lpguide.mri.segment import skin_surface_mesh

    return skin_surface_mesh(vol, step=max(1, int(round(0.9 / float(min(vol.spacing[:2]))))))


def _segment_image(vol, where: Path, *, levels, first_level) -> tuple[dict, trimesh.Trimesh, str, str]:
    from lpguide.mri.labelmap import mask_mesh
    from lpguide.mri.segment import bone_surface_mesh, bone_threshold_auto

    thr = bone_threshold_auto(vol)
    stats: dict = {}
    masks: list = []
    mesh = bone_surface_mesh(vol, threshold=thr, stats=stats, mask_out=masks)
    seg = f"bone segmented at {thr:.0f} ({stats.get('contrast')} contrast)"
    parts = _split(mesh, str(where))
    mask, crop = masks[0]
    del masks
    labels, n, depth = touching_vertebrae(mask, tuple(float(x) for x in vol.spacing[::-1]))
    del mask
    if np.isfinite(depth):  # some vertebrae touched: mesh each from its own voxels
        T = np.array(vol.mri_T_voxel, float)
        T[:3, 3] += T[:3, :3] @ np.array([crop[2].start, crop[1].start, crop[0].start], float)
        ijk = labels.transpose(2, 1, 0)
        parts = [m for m in (mask_mesh(ijk == i, T) for i in range(1, n + 1)) if m is not None]
        seg += (f"; {len(parts)} vertebrae told apart where they touched (their cores deeper than "
                f"{depth:.0f} mm, a watershed between them)")
    bones, naming = name_levels(parts, str(where), levels, first_level)
    bones = {k: _clean(m, f"{where} part {k}") for k, m in bones.items()}
    return bones, _skin(vol), naming, seg


def _read_volume(path: Path):
    """(Volume in the mri frame, what it is) of a NIfTI or NRRD file or a DICOM folder."""
    from lpguide.mri.labelmap import nifti_volume
    from lpguide.mri.volume import Volume

    if path.name.lower().endswith(NRRD_SUFFIXES):
        from lpguide.mri.nrrd import read_nrrd

        arr, T, _ = read_nrrd(path)
        if arr.ndim != 3:
            raise InputError(path, f"a {arr.ndim}-D NRRD is not a volume (a segmentation with layers: name it "
                                   ".seg.nrrd)")
        return Volume(np.asarray(arr, np.float32), T, {"source": str(path), "format": "NRRD"}), "NRRD"
    if path.is_dir():
        from lpguide.mri.dicom_io import read_dicom_series

        series = path / "mri" if (path / "mri").is_dir() else path
        return read_dicom_series(series), "DICOM series"
    return nifti_volume(path), "NIfTI"


def source_kind(path: Path) -> str:
    """``meshes``, ``volume`` (NIfTI or DICOM) from the path alone; an error naming it otherwise."""
    name = path.name.lower()
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_file():
        if name.endswith(MESH_SUFFIXES):
            return "meshes"
        if name.endswith(NIFTI_SUFFIXES + NRRD_SUFFIXES):
            return "volume"
        raise InputError(path, "not a planning source: expected a DICOM folder, a NIfTI or NRRD volume or label "
                               "map (.nii, .nii.gz, .nrrd, .seg.nrrd) or meshes (.stl, .ply, .obj, .vtk, .vtp)")
    if any(p.suffix.lower() in MESH_SUFFIXES for p in path.iterdir()):
        return "meshes"
    return "volume"


def read_planning_source(path: str | Path, *, units: str = "auto", space: str = "auto",
                         levels: Sequence[str] | None = None, first_level: str | None = None,
                         labels: Mapping[int, str] | None = None,
                         labels_path: str | Path | None = None) -> PlanningInput:
    """Read the planning source at ``path`` (module docstring); ``labels_path``: a label map for the
    bones beside the image at ``path`` (which then gives only the skin)."""
    path = Path(path)
    if units not in ("auto", "mm", "m"):
        raise UsageError(f"--units: {units!r} is not one of auto, mm, m")
    if space != "auto":
        axes_matrix(space, "--space")
    kind = source_kind(path)
    if kind == "meshes":
        if labels_path is not None:
            raise UsageError("--labels-map: meshes need no label map")
        return _read_meshes(path, units=units, space=space, levels=levels, first_level=first_level)
    if units != "auto" or space != "auto":
        raise UsageError("--units / --space: a volume's file states its own units and frame")
    if labels_path is not None:
        lp = Path(labels_path)
        vol, what = _read_volume(path)
        data, mri_T_voxel, labels, how = _read_label_file(lp, labels)
        bones, how = _labels_to_bones(data, mri_T_voxel, lp, labels, how)
        _check_patient_frame(bones, str(lp))
        return PlanningInput(path, "image + label map", bones, _skin(vol),
                             [f"bones: {len(bones)} vertebrae ({', '.join(bones)}) from the label map {lp.name}, {how}",
                              f"skin: the body's surface in the {what} image"])
    if path.name.lower().endswith(".seg.nrrd"):
        vol, what = None, "Slicer segmentation"
    else:
        vol, what = _read_volume(path)
    label_map = vol is None or (what in ("NIfTI", "NRRD") and _is_label_map(vol.array))
    if label_map:
        if vol is None:  # a Slicer segmentation
            data, mri_T_voxel, labels, how = _read_label_file(path, labels)
        else:  # the voxels already read, as labels
            data, mri_T_voxel, how = np.rint(vol.array).astype(np.int32).transpose(2, 1, 0), vol.mri_T_voxel, ""
        bones, how = _labels_to_bones(data, mri_T_voxel, path, labels, how)
        _check_patient_frame(bones, str(path))
        return PlanningInput(path, "label map", bones, None,
                             [f"label map: {len(bones)} vertebrae ({', '.join(bones)}), {how}",
                              "skin: none (a label map has no body surface: give the image with --labels-map "
                              "for the entry points)"])
    if labels:
        raise UsageError("--labels: only for a label map")
    bones, skin, naming, seg = _segment_image(vol, path, levels=levels, first_level=first_level)
    _check_patient_frame(bones, str(path))
    return PlanningInput(path, f"{what} image", bones, skin,
                         [f"{what} image: {seg}; {len(bones)} vertebrae ({', '.join(bones)}), {naming}",
                          "skin: the body's surface in the image"])
