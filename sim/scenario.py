"""Scenario files: one YAML file describes one simulated experiment; validated on load.

Every key, its type, its allowed values and its default live in :data:`SPEC`, the one place where
defaults are documented (``lpguide scenario defaults`` prints them). Unknown keys are errors, not
silently ignored; every error names the key, its value and what is allowed, and exits with code 2.

Sections: ``seed``, ``phantom``, ``placement``, ``mri``, ``ultrasound``, ``tracking``, ``protocol``,
``motion``, ``faults``, ``pipeline`` (key names shared with the sweeps: ``ultrasound.depth_in``, ``.gain``,
``.frequency_mhz``, ``.lines``, ``tracking.marker_noise_mm``, ``.rate_hz``, ``.latency_ms``,
``.occlusion_rate``, ``protocol.dynamic_frames``, ...).
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from lpguide.errors import InputError, UsageError
from sim.faults import TRACKING_FAULTS
from sim.motion import MotionParams
from sim.mri_params import APPEARANCES, DEFAULT_CORTEX_MM, MRIParams
from sim.tracking import TrackingParams
from sim.ultrasound.appearance import appearance_names
from sim.ultrasound.params import UltrasoundParams

# the parameter classes own the defaults; the schema documents and validates them
_US, _TR, _MO, _MRI = UltrasoundParams(), TrackingParams(), MotionParams(), MRIParams()


@dataclass(frozen=True)
class Key:
    """One scenario key: default, type, and the allowed range or choices; ``doc`` says what it is."""

    default: Any
    type: type | tuple[type, ...]
    doc: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple | None = None
    length: int | None = None  # for lists: required length
    nullable: bool = False
    item_lo: float | None = None  # for lists of numbers: the range of each element
    item_hi: float | None = None


NUM = (int, float)
SPEC: dict[str, Key] = {
    "seed": Key(0, int, "master seed; every random draw of the run is derived from it", lo=0),
    # phantom
    "phantom.name": Key("kyoto-lp2a", str, "kyoto-lp2a | visible-human | ssm-mean | totalseg-ct | a mesh file path"),
    "phantom.seed": Key(None, int, "anatomical variation seed (kyoto-lp2a); null = nominal", lo=0, nullable=True),
    "phantom.skin_depth_mm": Key(20.0, NUM, "skin to spinous tips (15-30 normal habitus, 50-80 obese)", lo=3, hi=120),
    "phantom.scoliosis_cobb_deg": Key(0.0, NUM, "lateral curve of the kyoto-lp2a spine, deg", lo=-40, hi=40),
    "phantom.vertebrae": Key("auto", str,
                             "kyoto-lp2a's vertebra shapes: procedural (boxes, cones and extruded outlines), "
                             "visible-human (the real Visible Human L1-L5 and sacrum of ../shared/data, scaled to "
                             "its dimensions and bent to its lordosis, scoliosis and discs; sim/phantom/kyoto_real.py) "
                             "or auto (visible-human when the shared data folder has them, else procedural, said "
                             "on stderr; the dataset's phantom/phantom.json records which)",
                             choices=("auto", "procedural", "visible-human")),
    "phantom.levels": Key(None, list, "level names of a mesh file's parts, cranial first", nullable=True),
    # placement: world_T_mri at t = 0
    # default: the phantom lies prone on a table, its back (mri +y) up (Vicon world +z), 900 mm up
    "placement.translation_mm": Key([0.0, 0.0, 900.0], list, "world position of the mri origin, mm", length=3,
                                    item_lo=-1e5, item_hi=1e5),
    "placement.rotation_deg": Key([90.0, 0.0, 0.0], list, "world_R_mri as extrinsic xyz Euler angles, deg", length=3,
                                  item_lo=-360, item_hi=360),
    "placement.random_translation_mm": Key(_MO.placement_random_translation_mm, NUM, "extra seeded random translation up to this, mm", lo=0, hi=500),
    "placement.random_rotation_deg": Key(_MO.placement_random_rotation_deg, NUM, "extra seeded random rotation up to this, deg", lo=0, hi=180),
    # mri
    "mri.voxel_mm": Key(list(_MRI.voxel_mm), list, "MRI voxel size i, j, k in mm (thesis: 0.293 x 0.293 x 1.0)", length=3,
                        item_lo=0.05, item_hi=10.0),
    "mri.noise_sigma": Key(_MRI.noise_sigma, NUM, "Rician noise sigma (soft tissue reads 600; bone 1200, or marrow 1250 with appearance t1)", lo=0, hi=400),
    "mri.bias_field": Key(_MRI.bias_field, NUM, "bias field amplitude (fraction, +-)", lo=0, hi=0.5),
    "mri.appearance": Key("ideal", str, "ideal (bone bright up to its surface) or t1 (as a patient's "
                          "T1-weighted spin echo: bright fatty marrow in a dark cortical shell, CSF below "
                          "muscle, each voxel's own partial volume; sim/mri.py)", choices=APPEARANCES),
    "mri.cortex_mm": Key(DEFAULT_CORTEX_MM, NUM, "thickness of the dark cortical shell with appearance t1, mm "
                         "(lumbar laminae and spinous processes about 1, the vertebral body's shell 0.2-0.5)",
                         lo=0.1, hi=5.0),
    "mri.landmark_error_mm": Key(0.0, NUM, "error of each planning landmark the clinician marks on the MRI "
                                 "(spinous tips, alignment centres, interspinous targets): RMS over the three "
                                 "axes of a seeded Gaussian draw, mm; the truth keeps the true ones (manual "
                                 "landmarks on MR: about 2 mm)", lo=0, hi=20),
    # ultrasound (GE Logiq E9 with the 9L probe)
    "ultrasound.depth_in": Key(_US.depth_in, int, "console depth setting, inches (thesis: 5)", choices=(4, 5, 6)),
    "ultrasound.gain": Key(_US.gain, NUM, "console gain 0-100 (thesis: 60)", lo=0, hi=100),
    "ultrasound.frequency_mhz": Key(_US.frequency_mhz, NUM, "centre frequency, MHz (9L: 3-8)", lo=3, hi=8),
    "ultrasound.lines": Key(_US.lines, int, "scan lines across the 53 mm field", lo=16, hi=1024),
    "ultrasound.samples": Key(_US.samples, int, "axial samples per line", lo=64, hi=4096),
    "ultrasound.dynamic_range_db": Key(_US.dynamic_range_db, NUM, "log-compression dynamic range, dB", lo=20, hi=120),
    "ultrasound.tgc_db": Key(list(_US.tgc_db), list, "time-gain compensation sliders, dB, shallow to deep", length=8,
                             item_lo=-40, item_hi=40),
    "ultrasound.speckle": Key(_US.tissue_echogenicity, NUM, "scatterer strength (tissue echogenicity) relative to the default", lo=0, hi=10),
    "ultrasound.noise_floor": Key(1.0, NUM, f"electronic noise relative to the default ({_US.noise_floor_db:g} dB re speckle)", lo=0, hi=100),
    "ultrasound.reverberation": Key(_US.reverberation, NUM, "reverberation strength (0 = off)", lo=0, hi=1),
    "ultrasound.tissue_sound_speed_m_s": Key(_US.tissue_sound_speed_m_s, NUM, "speed of sound in the tissue "
                                             "under the fat, m/s; the scanner assumes 1540 (muscle about 1580, "
                                             "Duck 1990)", lo=1300, hi=1800),
    "ultrasound.fat_sound_speed_m_s": Key(_US.fat_sound_speed_m_s, NUM, "speed of sound in the subcutaneous fat, "
                                          "m/s (about 1450, Duck 1990)", lo=1300, hi=1800),
    "ultrasound.fat_thickness_mm": Key(_US.fat_thickness_mm, NUM, "subcutaneous fat under the skin along each "
                                       "scan line at fat_sound_speed_m_s, mm (0: none)", lo=0, hi=200),
    "ultrasound.appearance": Key("ideal", str, "display, attenuation, aperture and bone-echo settings: ideal (the "
                                 "twin as built) or one fitted to real ultrasound (sim/ultrasound/appearances/: "
                                 "plus-fit, to the two PLUS recordings; spine-phantom-fit, to the spine phantom's "
                                 "alone, on tips 10 mm deep: set phantom.skin_depth_mm 10 with it; "
                                 "tissue-fit, to real tissue (fascia, muscle) over bone, BoneUltrasound_L14, "
                                 "the realistic scenario's; "
                                 "python -m experiments.fit_appearance)",
                                 choices=appearance_names()),
    # tracking (Vicon, three markers on the probe cuff)
    "tracking.marker_noise_mm": Key(_TR.marker_noise_mm, NUM, "Gaussian noise per marker per axis, mm (Vicon static accuracy)", lo=0, hi=20),
    "tracking.rate_hz": Key(_TR.rate_hz, NUM, "tracker rate, Hz", lo=1, hi=2000),
    "tracking.latency_ms": Key(_TR.latency_ms, NUM, "tracker clock offset against the video, ms", lo=-1000, hi=1000),
    "tracking.occlusion_rate": Key(_TR.occlusion_rate, NUM, "fraction of marker samples occluded", lo=0, hi=0.9),
    "tracking.calibration_error_mm": Key(0.0, NUM, "error of the rig's probe calibration (probetip_T_image), "
                                         "translation per axis (seeded draw), mm", lo=0, hi=20),
    "tracking.calibration_error_deg": Key(0.0, NUM, "error of the rig's probe calibration, rotation per axis "
                                          "about the probe face (seeded draw), deg", lo=0, hi=20),
    "tracking.patient_reference": Key(False, bool, "a three-marker reference on the patient's skin (left flank, "
                                      "over the pelvis), tracked with the probe: the pipeline then tracks the "
                                      "probe relative to the patient (PLUS's ProbeToReference)"),
    "tracking.reference_breathing_fraction": Key(0.5, NUM, "how much of the spine's breathing motion the reference "
                                                 "shares (the skin over the pelvis moves less than the lumbar "
                                                 "spine)", lo=0, hi=2),
    "tracking.reference_slip_mm_per_min": Key(0.5, NUM, "the skin under the reference sliding over the bone, "
                                              "mm/min (seeded direction along the skin)", lo=0, hi=60),
    # protocol
    "protocol.frame_rate_hz": Key(0.5, NUM, "screen capture rate, frames/s (thesis: 0.5)", lo=0.01, hi=120),
    "protocol.registration_sweep": Key(True, bool, "run the horizontal registration sweep L1 -> L5"),
    "protocol.sweep_speed_mm_s": Key(2.0, NUM, "how fast the probe moves along the spine in the registration "
                                     "sweep, mm/s (with frame_rate_hz: how many sweep frames; a rig streaming "
                                     "at 30 frames/s sweeps faster to keep the sweep short)", lo=0.1, hi=100),
    "protocol.registration_return": Key(False, bool, "the registration sweep goes back up to L1 after L5 (each "
                                        "level seen twice: patient drift during it moves the registration "
                                        "instead of turning it, and shows as the passes' difference)"),
    "protocol.landmark_captures": Key(["L1", "L2", "L3", "L4"], list, "levels with a landmark capture (thesis: L1-L4); [] = none"),
    "protocol.landmark_capture_offset_mm": Key(0.0, NUM, "how far from each landmark the operator holds the probe "
                                               "for its capture, mm, in a seeded direction along the skin (placed "
                                               "by eye over a spinous process: 3-5 mm)", lo=0, hi=30),
    "protocol.dynamic_frames": Key(44, int, "frames of the vertical dynamic sweep (thesis: 44)", lo=0, hi=10000),
    "protocol.dynamic_transverse_every": Key(0, int, "every N-th dynamic frame transverse (probe across the "
                                             "spine, re-observing lateral motion; experimental, see the README's safety "
                                             "matrix); 0 = all sagittal",
                                             lo=0, hi=10000),
    "protocol.probe_press_mm": Key(0.0, NUM, "how far the operator presses the probe face into the skin, "
                                   "mm (sim/pressure.py: the tissue under it compressed, the patient pushed by "
                                   "motion.probe_push_share of it; a few mm in practice: the ultrasound depth of the "
                                   "epidural space reads a few mm shorter than the needle's)", lo=0, hi=20),
    "protocol.probe_press_variation_mm": Key(0.0, NUM, "RMS of the press's slow variation with the operator's "
                                             "force (periods 4-15 s), mm", lo=0, hi=10),
    "protocol.pairing": Key("latest", str, "pose for each frame: the thesis' latest sample, or interpolated", choices=("latest", "interpolate")),
    # capture: the card between the console's video output and the recorded screen (sim/capture.py)
    "capture.source_lines": Key(0, int, "lines of the console's video output that the capture card scales to "
                                "the 1080-line screen (e.g. 720 for a 720p output); 0 = 1080, no scaling", lo=0, hi=2160),
    "capture.jpeg_quality": Key(0, int, "MJPEG quality of the capture card's compression, 1-100 (IJG scale; "
                                "0 = lossless, an uncompressed YUY2/RGB capture; the real PLUS recordings show no "
                                "block artefacts, so there is no measured default)", lo=0, hi=100),
    "capture.limited_range": Key(False, bool, "the card delivers TV-range levels (16-235) that are read as full "
                                 "range: every gray level compressed into 16-235"),
    # motion: the true world_T_mri(t)
    "motion.drift_mm_per_min": Key(float(_MO.drift_mm_per_min), NUM, "slow patient drift, mm/min", lo=0, hi=100),
    "motion.drift_deg_per_min": Key(_MO.drift_deg_per_min, NUM, "slow patient rotation, deg/min", lo=0, hi=30),
    "motion.breathing_amplitude_mm": Key(_MO.breathing_amplitude_mm, NUM, "breathing motion amplitude, mm", lo=0, hi=20),
    "motion.probe_push_share": Key(0.3, NUM, "share of the probe's press that moves the whole patient along "
                                   "the beam (a prone patient on a soft support); the rest compresses the tissue "
                                   "under the probe. Only with protocol.probe_press_mm or _variation_mm",
                                   lo=0, hi=1),
    "motion.breathing_period_s": Key(_MO.breathing_period_s, NUM, "breathing period, s", lo=0.5, hi=30),
    # posture: the spine at the puncture against the MRI's (sim/posture.py)
    "posture.flexion_deg_per_level": Key(0.0, NUM, "flexion added at each intervertebral joint between the "
                                         "MRI (neutral) and the procedure, deg; 0 = rigid", lo=0, hi=20),
    # faults: what a real recording can carry, injected into the recorded files (sim/faults.py)
    "faults.tracking": Key([], list, "tracking faults injected into the recorded poses.csv, in order "
                           "(sim/faults.py TRACKING_FAULTS: " + ", ".join(TRACKING_FAULTS) + "); [] = none"),
    # pipeline: the pipeline's own settings (lpguide.config), added below
}


def _pipeline_keys() -> dict[str, Key]:
    """The ``pipeline.*`` keys, from the pipeline's own declarations (:func:`lpguide.config.pipeline_schema`)."""
    from lpguide.config import pipeline_schema

    out = {}
    for e in pipeline_schema():
        t = NUM if e["type"] in (int, float) and e["type"] is not bool else e["type"]
        if e["type"] is int:
            t = int
        out[f"pipeline.{e['key']}"] = Key(e["default"], t, e["doc"], lo=e["lo"], hi=e["hi"],
                                          choices=e["choices"], nullable=e["nullable"])
    return out


SPEC.update(_pipeline_keys())
SECTIONS = sorted({k.split(".")[0] for k in SPEC if "." in k})
#: Every mapping level a key can sit under (``pipeline``, ``pipeline.gate``, ...).
SECTION_PATHS = sorted({k.rsplit(".", i)[0] for k in SPEC for i in range(1, k.count(".") + 1)})


def defaults() -> dict:
    """The default scenario as a nested dict."""
    out: dict = {}
    for path, key in SPEC.items():
        _set(out, path, copy.deepcopy(key.default))
    return out


def _set(d: dict, path: str, value: Any) -> None:
    *head, last = path.split(".")
    for h in head:
        d = d.setdefault(h, {})
    d[last] = value


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        path = f"{prefix}{k}"
        if isinstance(v, dict) and path in SECTION_PATHS:
            out.update(_flatten(v, path + "."))
        else:
            out[path] = v
    return out


def _allowed(key: Key) -> str:
    if key.choices:
        return "one of " + ", ".join(map(str, key.choices))
    t = key.type if isinstance(key.type, tuple) else (key.type,)
    names = "number" if set(t) == {int, float} else "/".join(x.__name__ for x in t)
    if key.length:
        names = f"a list of {key.length} numbers"
        if key.item_lo is not None:
            names += f" each in [{key.item_lo:g}, {key.item_hi:g}]"
    rng = ""
    if key.lo is not None and key.hi is not None:
        rng = f" in [{key.lo}, {key.hi}]"
    elif key.lo is not None:
        rng = f" >= {key.lo}"
    elif key.hi is not None:
        rng = f" <= {key.hi}"
    return names + rng + (" or null" if key.nullable else "")


def _check(path: str, value: Any, where: str) -> Any:
    key = SPEC[path]

    def bad(why: str = "") -> UsageError:
        return UsageError(f"{where}: {path} = {value!r}{': ' + why if why else ''} (allowed: {_allowed(key)})")

    if value is None:
        if key.nullable:
            return None
        raise bad("must be set")
    if key.type is bool:
        if not isinstance(value, bool):
            raise bad("wrong type")
        return value
    if isinstance(value, bool) or not isinstance(value, key.type):
        raise bad("wrong type")
    if key.choices is not None and value not in key.choices:
        raise bad("not allowed")
    if isinstance(value, list):
        if key.length is not None:
            if len(value) != key.length or not all(isinstance(x, NUM) and not isinstance(x, bool) for x in value):
                raise bad("wrong length or not numbers")
            if not all(math.isfinite(x) for x in value):
                raise bad("not finite numbers")
            if key.item_lo is not None and not all(key.item_lo <= x <= key.item_hi for x in value):
                raise bad("out of range")
            return [float(x) for x in value]
        if not all(isinstance(x, str) for x in value):
            raise bad("expected a list of names")
        return list(value)
    if isinstance(value, NUM):
        if not math.isfinite(value):
            raise bad("not a finite number")
        if key.lo is not None and value < key.lo or key.hi is not None and value > key.hi:
            raise bad("out of range")
    return value


def validate(raw: dict, where: str = "scenario") -> dict:
    """Check a (partial) scenario dict and fill in the defaults; raises UsageError naming the key."""
    if not isinstance(raw, dict):
        raise UsageError(f"{where}: a scenario must be a mapping of keys, got {type(raw).__name__}")
    for s in SECTIONS:
        if s in raw and not isinstance(raw[s], dict):
            raise UsageError(f"{where}: {s} = {raw[s]!r}: must be a mapping of keys")
    out = defaults()
    for path, value in _flatten(raw).items():
        if path not in SPEC:
            section = path.rsplit(".", 1)[0] if "." in path else ""
            while section and section not in SECTION_PATHS:
                section = section.rsplit(".", 1)[0] if "." in section else ""
            if section:
                known = sorted(k for k in SPEC if k.startswith(section + "."))
            else:
                known = sorted([k for k in SPEC if "." not in k] + SECTIONS)
            raise UsageError(f"{where}: unknown key '{path}' (known: {', '.join(known)})")
        _set(out, path, _check(path, value, where))
    for lvl in out["protocol"]["landmark_captures"]:
        if lvl not in ("L1", "L2", "L3", "L4", "L5"):
            raise UsageError(f"{where}: protocol.landmark_captures contains {lvl!r} (allowed: L1..L5)")
    for name in out["faults"]["tracking"]:
        if name not in TRACKING_FAULTS:
            raise UsageError(f"{where}: faults.tracking contains {name!r} (allowed: {', '.join(TRACKING_FAULTS)})")
        if name.startswith("reference-") and not out["tracking"]["patient_reference"]:
            raise UsageError(f"{where}: faults.tracking {name!r} needs tracking.patient_reference: true")
    lines = out["capture"]["source_lines"]
    if 0 < lines < 240:
        raise UsageError(f"{where}: capture.source_lines = {lines}: a video output has 240 lines or more (0 = no scaling)")
    _check_phantom_name(out["phantom"]["name"], where)
    check_memory(out, where)
    return out


MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb")


def _check_phantom_name(name: str, where: str) -> None:
    from sim.phantom.library import NAMED

    if name in NAMED:
        return
    p = Path(name)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise UsageError(f"{where}: phantom.name = {name!r}: not a named phantom "
                         f"({', '.join(NAMED)}) nor a mesh file ({', '.join(MESH_SUFFIXES)})")
    if not p.is_file():
        raise UsageError(f"{where}: phantom.name = {name!r}: no such mesh file")


# --------------------------------------------------------------------------------------------------
# memory: refuse what cannot fit before hours of work, not after

#: Size (x, y, z) of each named phantom's tissue block at the default 20 mm skin depth, mm; the
#: MRI images it with a 5 mm margin. Measured once (``sim.mri.mri_geometry`` of each phantom).
NOMINAL_TISSUE_MM = {
    "kyoto-lp2a": (160.0, 132.0, 258.0),
    "visible-human": (176.0, 155.0, 358.0),
    "ssm-mean": (146.0, 128.4, 166.0),
    "totalseg-ct": (144.0, 135.1, 222.0),
}
#: Peak memory of the MRI path (``lpguide mri segment`` / ``process``: the volume read, thresholded,
#: islands removed, marching cubes), measured on ssm-mean at 3.9, 15.4 and 44.9 M voxels:
#: 386, 519 and 817 MiB, i.e. about 355 MiB + 10.8 bytes per voxel. 12 bytes are budgeted.
MRI_FIXED_MB, MRI_BYTES_PER_VOXEL = 400.0, 12.0
#: Peak of the phantom build (kyoto-lp2a meshing, the largest): about 0.7 GiB.
PHANTOM_BUILD_MB = 800.0


def _tissue_extent(s: dict) -> tuple[float, float, float]:
    name = s["phantom"]["name"]
    if name in NOMINAL_TISSUE_MM:
        x, y, z = NOMINAL_TISSUE_MM[name]
    else:  # a mesh file: its bounds with the tissue block's margins (an over-estimate is fine)
        import trimesh

        try:
            ext = trimesh.load(name, force="mesh").extents
        except Exception:  # unreadable: the phantom build names the file later
            return max(NOMINAL_TISSUE_MM.values())
        ext = np.sort(np.asarray(ext, float))[::-1] / (1000.0 if ext.max() < 2.0 else 1.0)
        x, y, z = 2 * 25 + ext[1], 60 + ext[2], 20 + ext[0]
    return x, y + max(0.0, float(s["phantom"]["skin_depth_mm"]) - 20.0), z


def memory_estimate_mb(s: dict) -> dict[str, float]:
    """Estimated peak memory (MiB) of a scenario's stages, and the MRI's size in voxels."""
    x, y, z = _tissue_extent(s)
    vi, vj, vk = s["mri"]["voxel_mm"]
    voxels = (x + 10) / vi * (y + 10) / vj * (z + 10) / vk
    mri = MRI_FIXED_MB + MRI_BYTES_PER_VOXEL * voxels / 2**20
    return {"voxels": voxels, "mri_mb": mri, "phantom_mb": PHANTOM_BUILD_MB,
            "peak_mb": max(mri, PHANTOM_BUILD_MB)}


def machine_memory_mb() -> float:
    """Physical memory of this machine, MiB."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20


def check_memory(s: dict, where: str = "scenario", key: str = "mri.voxel_mm") -> None:
    """Refuse a scenario whose estimated peak memory exceeds this machine's (UsageError, the numbers).

    ``s`` needs ``phantom.name``, ``phantom.skin_depth_mm`` and ``mri.voxel_mm``; ``key`` is how
    the user gave the voxel size (``--voxel`` for ``lpguide phantom build``).
    """
    est = memory_estimate_mb(s)
    have = machine_memory_mb()
    if est["peak_mb"] > have:
        v = s["mri"]["voxel_mm"]
        raise UsageError(
            f"{where}: {key} = {list(v)}: the MRI would have {est['voxels']:.3g} voxels and need "
            f"about {_size(est['peak_mb'])} of memory; this machine has {_size(have)} (use larger "
            f"voxels, e.g. the default {list(_MRI.voxel_mm)})")


def _size(mb: float) -> str:
    for unit, f in (("TiB", 2**20), ("GiB", 2**10)):
        if mb >= f:
            return f"{mb / f:.1f} {unit}"
    return f"{mb:.0f} MiB"


def load_scenario(path: str | Path) -> dict:
    """Read and validate a scenario YAML file (defaults filled in)."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "no such scenario file") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(path, f"not valid YAML{at}") from None
    return validate(raw or {}, where=str(path))


def describe_defaults() -> str:
    """A table of every key with its default and what is allowed (for ``--help`` and docs)."""
    rows = [(p, repr(k.default), _allowed(k), k.doc) for p, k in SPEC.items()]
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    return "\n".join(f"{a:<{w0}}  {b:<{w1}}  {d} ({c})" for a, b, c, d in rows)


def render_yaml(values: dict | None = None) -> str:
    """A complete scenario file with every key and its documentation as comments."""
    values = values or defaults()
    flat = _flatten(values)
    lines = ["# lpguide scenario: every key with its default; see sim/scenario.py (SPEC).", ""]
    opened: list[str] = []  # the sections open at the current line, outermost first
    for path, key in SPEC.items():
        *head, name = path.split(".")
        common = 0
        while common < min(len(opened), len(head)) and opened[common] == head[common]:
            common += 1
        opened = opened[:common]
        for part in head[common:]:
            lines.append(f"{'  ' * len(opened)}{part}:")
            opened.append(part)
        text = yaml.safe_dump(flat[path], default_flow_style=True).strip()
        text = text.removesuffix("...").strip()
        lines.append(f"{'  ' * len(opened)}{name}: {text}  # {key.doc}")
    return "\n".join(lines) + "\n"
