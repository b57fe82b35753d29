"""The phantom library: build any phantom by name (or from a mesh file) into a :class:`Phantom`.

Names (each with a parameter file ``phantoms/NAME.yaml``):

- ``kyoto-lp2a``: a Kyoto Kagaku Lumbar Puncture Simulator IIA-like phantom: its layout and
  dimensions from ``phantoms/kyoto-lp2a.yaml``, its vertebrae either procedural
  (:mod:`sim.phantom.kyoto`) or the real Visible Human shapes fitted to it
  (``vertebrae: visible-human``, :mod:`sim.phantom.kyoto_real`; ``auto``, the default: those when
  the shared data folder has them, else the procedural ones).
- ``visible-human``: real L1-L5 + sacrum meshes (Visible Human male, ../shared/data).
- ``ssm-mean``: real mean L2-L5 shape of a statistical shape model from 87 patients' CT.
- ``totalseg-ct``: L1-L5 + S1 of a real patient CT, from its automatic vertebra label map.
- any other argument: a mesh file (STL/OBJ/PLY) in the ``mri`` frame (LPS mm, +y posterior,
  +z superior), one connected component per vertebra; levels are named cranial to caudal.

All of them get the same soft-tissue block, skin, dural sac and landmarks (:mod:`lpguide.anatomy`).
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import trimesh
import yaml

from lpguide.anatomy import compute_landmarks, dural_sac_mesh, estimate_canal, spinous_tip
from lpguide.cache import cached, file_digest
from lpguide.errors import InputError, UsageError
from lpguide.geometry.mesh_io import closed_part
from lpguide.paths import PHANTOMS_DIR, shared_data_dir
from sim.phantom.model import Phantom
from sim.phantom.tissue import TissueParams, tissue_block

NAMED = ("kyoto-lp2a", "visible-human", "ssm-mean", "totalseg-ct")
LEVELS = ["L1", "L2", "L3", "L4", "L5", "S1"]

# Real-data meshes store superior as +z and posterior as -x; the mri frame (LPS) has posterior +y.
# This proper rotation maps (x, y, z) -> (y, -x, z).
REALDATA_MRI_R_SRC = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def load_params(name: str) -> dict:
    """The phantom's parameter file ``phantoms/NAME.yaml`` as a dict."""
    path = PHANTOMS_DIR / f"{name}.yaml"
    try:
        return yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise InputError(path, "no such phantom parameter file") from None
    except yaml.YAMLError as err:
        raise InputError(path, f"not valid YAML ({err.__class__.__name__})") from None


def _center(bones: dict[str, trimesh.Trimesh], ref: str) -> dict[str, trimesh.Trimesh]:
    """Translate so the midline is x = 0 and the ``ref`` vertebra's centroid has y = z = 0."""
    c = bones[ref].centroid if ref in bones else trimesh.util.concatenate(list(bones.values())).centroid
    x_mid = np.median([spinous_tip(m)[0] for m in bones.values()])
    shift = -np.array([x_mid, c[1], c[2]])
    for m in bones.values():
        m.apply_translation(shift)
    return bones


def visible_human_bones(params: dict) -> dict[str, trimesh.Trimesh]:
    """Real Visible Human vertebrae: metres -> mm, vertices merged, rotated into the mri frame."""
    folder = shared_data_dir() / params.get("source", "lumbar-visible-human")
    bones = {}
    for k in params.get("levels", ["L1", "L2", "L3", "L4", "L5", "S1"]):
        path = folder / f"{k}.obj"
        try:
            m = trimesh.load(path, force="mesh", process=False)
        except (OSError, ValueError) as err:
            raise InputError(path, f"cannot read mesh ({err})") from None
        v = np.asarray(m.vertices, float) * float(params.get("scale_to_mm", 1000.0))
        bones[k] = closed_part(trimesh.Trimesh(v @ REALDATA_MRI_R_SRC.T, m.faces, process=False), str(path))
    return _center(bones, "L3")


def ssm_mean_bones(params: dict) -> dict[str, trimesh.Trimesh]:
    """Real mean L2-L5 of the morphable lumbar model (CSV vertices in mm, 1-based faces)."""
    folder = shared_data_dir() / params.get("source", "lumbar-ssm-mean")
    vpath, fpath = folder / "meanMesh_vertices.csv", folder / "meanMesh_faces.csv"
    try:
        v = np.loadtxt(vpath, delimiter=",", dtype=float).reshape(-1, 3)
    except (OSError, ValueError) as err:
        raise InputError(vpath, f"cannot read vertices ({err})") from None
    try:
        f = np.loadtxt(fpath, delimiter=",", dtype=np.int64).reshape(-1, 3) - 1
    except (OSError, ValueError) as err:
        raise InputError(fpath, f"cannot read faces ({err})") from None
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(fpath, f"face indices out of range 1..{len(v)}")
    whole = trimesh.Trimesh(v @ REALDATA_MRI_R_SRC.T, f, process=True)
    return _label_components(whole, params.get("levels", ["L2", "L3", "L4", "L5"]), str(vpath), ref="L3")


def _label_components(mesh: trimesh.Trimesh, levels: list[str] | None, source: str, ref: str = "L3",
                      min_volume_mm3: float = 1000.0, center: bool = True) -> dict[str, trimesh.Trimesh]:
    """Split a mesh into vertebrae (connected components), name them cranial to caudal."""
    parts = [p for p in mesh.split(only_watertight=False) if abs(p.volume) >= min_volume_mm3]
    if not parts:
        raise InputError(source, f"no closed part of at least {min_volume_mm3:g} mm^3 (units must be mm)")
    parts.sort(key=lambda p: -p.centroid[2])
    levels = list(levels) if levels else ["L1", "L2", "L3", "L4", "L5", "S1"][: len(parts)]
    if len(levels) != len(parts):
        raise InputError(source, f"{len(parts)} vertebra parts found but {len(levels)} level names given ({','.join(levels)})")
    bones = {k: closed_part(p, f"{source} part {k}") for k, p in zip(levels, parts)}
    return _center(bones, ref) if center else bones


def mesh_file_bones(path: str | Path, levels: list[str] | None = None) -> dict[str, trimesh.Trimesh]:
    """Vertebrae from any mesh file (STL/OBJ/PLY) already in the mri frame, mm."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such mesh file")
    try:
        m = trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many types for corrupt files
        raise InputError(path, f"cannot read mesh ({err.__class__.__name__}: {err})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise InputError(path, "file holds no triangles")
    return _label_components(m, levels, str(path), center=False)


def totalseg_ct_bones(params: dict) -> dict[str, trimesh.Trimesh]:
    """L1-L5 and S1 of the real TotalSegmentator CT label map."""
    from lpguide.mri.labelmap import labelmap_to_meshes

    path = shared_data_dir() / params.get("source", "totalsegmentator-ct/example_ct_totalseg_labels.nii.gz")
    meshes = labelmap_to_meshes(path, labels=params.get("levels", ["L1", "L2", "L3", "L4", "L5", "S1"]))
    bones = {k: closed_part(m, f"{path} label {k}") for k, m in meshes.items()}
    return _center(bones, "L3")


def _deep_update(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        out[k] = _deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


#: kyoto-lp2a's vertebra shapes (``vertebrae`` in its parameter file, ``phantom.vertebrae``).
KYOTO_VERTEBRAE = ("auto", "procedural", "visible-human")


def kyoto_vertebrae(choice: str) -> str:
    """The vertebra shapes kyoto-lp2a is built with: ``auto`` is the real Visible Human meshes
    when they are in the shared data folder, else the procedural ones (said on stderr; the
    phantom's ``phantom.json`` records which); ``visible-human`` insists on the real meshes."""
    if choice not in KYOTO_VERTEBRAE:
        raise UsageError(f"phantom kyoto-lp2a: vertebrae '{choice}' is not one of {', '.join(KYOTO_VERTEBRAE)}")
    if choice != "auto":
        return choice
    folder = shared_data_dir() / load_params("visible-human").get("source", "lumbar-visible-human")
    if folder.is_dir():
        return "visible-human"
    print(f"kyoto-lp2a: the Visible Human vertebrae are not in {folder} (set LPGUIDE_SHARED_DATA to "
          "the shared data folder): building the procedural vertebrae", file=sys.stderr, flush=True)
    return "procedural"


def build_phantom(name: str, seed: int | None = None, overrides: dict | None = None,
                  levels: list[str] | None = None) -> Phantom:
    """Build a phantom by name or mesh path; ``overrides`` deep-update its parameter file.

    ``overrides={"tissue": {"skin_depth_mm": 60}}`` models an obese habitus, for example.
    """
    if name in NAMED:
        params = _deep_update(load_params(name), overrides or {})
    elif Path(name).suffix.lower() in (".stl", ".obj", ".ply", ".off", ".glb"):
        params = _deep_update({"source": str(Path(name).resolve())}, overrides or {})
    else:
        raise UsageError(f"phantom '{name}': not one of {', '.join(NAMED)} nor a mesh file (.stl/.obj/.ply)")
    try:
        tissue = TissueParams.from_dict(params.get("tissue"))
    except (TypeError, ValueError) as err:
        raise UsageError(f"phantom '{name}': {err}") from None
    if name == "kyoto-lp2a":
        params = dict(params, vertebrae=kyoto_vertebrae(params.get("vertebrae", "auto")))
    try:
        digests = {str(p): file_digest(p) for p in _input_files(name, params)}
    except OSError:  # an input is missing or unreadable: building says which, as ever
        return _build(name, params, tissue, seed, levels)
    key = {"name": name, "params": params, "seed": seed, "levels": levels, "inputs": digests}
    got = cached("phantom", key, lambda d: _build(name, params, tissue, seed, levels).save_exact(d),
                 Phantom.load_exact, code=PHANTOM_CODE)
    return got if got is not None else _build(name, params, tissue, seed, levels)


#: The modules that build a phantom (the cache's code version follows their imports).
PHANTOM_CODE = ("sim.phantom.library", "sim.phantom.kyoto", "sim.phantom.kyoto_real",
                "lpguide.mri.labelmap")


def _input_files(name: str, params: dict) -> list[Path]:
    """The data files a phantom is built from."""
    data = shared_data_dir()
    if name == "kyoto-lp2a" and params["vertebrae"] == "visible-human":
        return _input_files("visible-human", load_params("visible-human"))
    if name == "kyoto-lp2a":
        files = []
    elif name == "visible-human":
        files = [data / params.get("source", "lumbar-visible-human") / f"{k}.obj"
                 for k in params.get("levels", LEVELS)]
    elif name == "ssm-mean":
        folder = data / params.get("source", "lumbar-ssm-mean")
        files = [folder / "meanMesh_vertices.csv", folder / "meanMesh_faces.csv"]
    elif name == "totalseg-ct":
        files = [data / params.get("source", "totalsegmentator-ct/example_ct_totalseg_labels.nii.gz")]
    else:
        files = [Path(params["source"])]
    return files


def _build(name: str, params: dict, tissue: TissueParams, seed: int | None, levels: list[str] | None) -> Phantom:
    if name == "kyoto-lp2a" and params["vertebrae"] == "visible-human":
        from sim.phantom.kyoto_real import build_kyoto_real_bones

        bones, fit = build_kyoto_real_bones(params, seed=seed)
        params = dict(params, vertebrae_fit=fit)
    elif name == "kyoto-lp2a":
        from sim.phantom.kyoto import build_kyoto_bones

        bones = build_kyoto_bones(params, seed=seed)
    elif name == "visible-human":
        bones = visible_human_bones(params)
    elif name == "ssm-mean":
        bones = ssm_mean_bones(params)
    elif name == "totalseg-ct":
        bones = totalseg_ct_bones(params)
    else:
        bones = mesh_file_bones(name, levels)
        name = Path(name).stem
    return assemble_phantom(name, bones, tissue, params, seed)


def assemble_phantom(name: str, bones: dict[str, trimesh.Trimesh], tissue: TissueParams,
                     params: dict | None = None, seed: int | None = None) -> Phantom:
    """Add the canal, dural sac, tissue block, skin and landmarks to a set of vertebrae."""
    try:
        canal = estimate_canal(bones)
    except ValueError as err:
        raise InputError(name, str(err)) from None
    sac = dural_sac_mesh(bones, canal)
    tips = {k: spinous_tip(m) for k, m in bones.items() if k != "S1"}
    block, skin = tissue_block(bones, tips, tissue)
    landmarks, cones = compute_landmarks(bones, sac, skin, canal)
    record = dict(params or {})
    record.update({"seed": seed, "tissue": tissue.to_dict(),
                   "target_cone_half_angle_deg": {k: round(v, 2) for k, v in cones.items()},
                   "canal": {"levels": canal.levels, "ap_mm": canal.ap_mm.round(2).tolist(),
                             "width_mm": canal.width_mm.round(2).tolist()}})
    return Phantom(name=name, bones=bones, tissue=block, skin=skin, dural_sac=sac,
                   landmarks=landmarks, params=record)
