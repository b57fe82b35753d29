"""Sweep files: a base scenario and axes of dotted scenario keys, expanded into validated runs.

See :mod:`experiments.sweep` for the file format.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lpguide.errors import InputError, UsageError

SWEEP_KEYS = ("description", "base", "mode", "axes", "cases", "seeds", "n", "sweep_seed")
MODES = ("grid", "random", "cases")
CASE_AXIS = "case"
"""The table's column naming each run's case (``mode: cases``)."""
RANGE_DECIMALS = 4
"""Decimals kept of a float drawn from a ``{low, high}`` range (so run ids and tables stay readable)."""

SEED_AXIS = "seed"
"""The scenario key set by ``seeds``; in the plots it is the spread, never an x axis."""

MAIN_METRICS = (
    "tre_mm_median",  # target registration error at the interspinous targets, mm
    "tre_mm_p95",
    "tre_mm_median_after_local",  # TRE over the dynamic frames after the local optimisation, mm
    "iou_before_mean",  # the thesis' US-vs-MRI bone mask IoU, registration alone
    "iou_after_mean",  # ... after the local optimisation
    "edge_error_mm_mean",  # detected bone edge vs the true surface, mm
    "edge_recall",
    "overlay_dice_mean",  # drawn safe region vs the one drawn with the true transform
    "needle_target_error_mm",  # recommended path's end vs the true target, mm
    "unsafe_frames_shown",  # the safety metric: frames shown while wrong
    "guidance_availability",  # shown / dynamic frames after the warm-up
    "shown_target_error_mm_p95",  # nearest-target error over the shown frames, mm
    "predicted_error_calibration",  # shown frames within the predicted 95 % bound
    "frame_ms_p95",  # time per dynamic frame, ms (a timing: machine dependent)
)
"""Metrics plotted against each axis (those absent from every run are left out)."""

RUN_FILES = ("scenario.yaml", "metrics.json", "error.txt", "traceback.txt")
SWEEP_KIND = "sweep"  # the output kind of the sweep folder (lpguide.io_utils markers)


def is_timing_key(name: str) -> bool:
    """True for metrics that measure time (``frame_ms_*``, ``*_s``): they differ between machines."""
    last = name.rsplit(".", 1)[-1]
    return last.startswith("frame_ms") or last.endswith("_s")


# --------------------------------------------------------------------------------------------------
# the sweep file and its expansion into runs


@dataclass(frozen=True)
class Run:
    """One expanded run: its id, the values of the swept keys and the full validated scenario."""

    run_id: str
    values: dict[str, Any]
    scenario: dict


@dataclass
class Sweep:
    """A loaded and validated sweep file, expanded into its runs (every scenario already validated)."""

    path: Path | None
    description: str
    mode: str
    axes: dict[str, Any]
    seeds: list[int] | None
    n: int | None
    sweep_seed: int
    base: dict
    runs: list[Run] = field(default_factory=list)
    text: str = ""
    base_path: Path | None = None  # the base scenario file, when the sweep names one
    cases: dict[str, dict[str, Any]] = field(default_factory=dict)  # mode cases: name -> keys

    @property
    def axis_keys(self) -> list[str]:
        """The table's axis columns: every swept key (the case in mode cases), the seed last."""
        keys = [CASE_AXIS] if self.mode == "cases" else list(self.axes)
        if self.seeds is not None:
            keys.append(SEED_AXIS)
        return keys


def _set_key(scenario: dict, dotted: str, value: Any) -> dict:
    out = copy.deepcopy(scenario)
    *head, last = dotted.split(".")
    d = out
    for h in head:
        d = d.setdefault(h, {})
    d[last] = copy.deepcopy(value)
    return out


def _get_key(scenario: dict, dotted: str) -> Any:
    d = scenario
    for part in dotted.split("."):
        d = d[part]
    return d


def _unknown_axis(where: str, key: str, label: str = "axes") -> UsageError:
    from sim.scenario import SECTIONS, SPEC

    section = key.split(".")[0]
    if section in SECTIONS:
        known = sorted(k for k in SPEC if k.startswith(section + "."))
    else:
        known = sorted([k for k in SPEC if "." not in k] + [f"{s}.*" for s in SECTIONS])
    return UsageError(f"{where}: {label}: unknown scenario key '{key}' (known: {', '.join(known)})")


def _canonical(key: str, value: Any) -> Any:
    """The value as it is hashed and shown: numbers of float keys as floats (0 and 0.0 are one run)."""
    from sim.scenario import SPEC

    spec = SPEC[key]
    if isinstance(value, (int, float)) and not isinstance(value, bool) and spec.type is not int:
        return float(value)
    return value


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list):
        return "x".join(_short(v) for v in value)
    return str(value)


def make_run_id(values: dict[str, Any]) -> str:
    """A readable, deterministic run id: ``gain60-depth_in5-seed0-1a2b3c4d`` (hash of the values)."""
    canon = json.dumps(values, sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha1(canon.encode()).hexdigest()[:8]
    name = "-".join(f"{k.rsplit('.', 1)[-1]}{_short(v)}" for k, v in values.items())
    name = re.sub(r"[^A-Za-z0-9._=-]+", "_", name)[:80]
    return f"{name}-{digest}" if name else digest


def _load_base(raw: Any, sweep_dir: Path, where: str) -> dict:
    from sim.scenario import defaults, load_scenario, validate

    if raw is None:
        return defaults()
    if isinstance(raw, str):
        return load_scenario(sweep_dir / raw)
    if isinstance(raw, dict):
        return validate(raw, where=f"{where}: base")
    raise UsageError(f"{where}: base = {raw!r}: must be a scenario file path or a scenario mapping")


def _check_axis(where: str, key: str, spec_values: Any, mode: str, base: dict) -> Any:
    """Validate one axis: every listed value (or both ends of a range) against the scenario schema."""
    from sim.scenario import SPEC, validate

    if key not in SPEC:
        raise _unknown_axis(where, key)
    if isinstance(spec_values, list):
        if not spec_values:
            raise UsageError(f"{where}: axes: {key} = []: give at least one value")
        out = []
        for v in spec_values:
            checked = validate(_set_key(base, key, v), where=f"{where}: axes")
            out.append(_canonical(key, _get_key(checked, key)))
        return out
    if isinstance(spec_values, dict) and mode == "random":
        spec = SPEC[key]
        numeric = spec.type is int or spec.type is float or spec.type == (int, float)
        if set(spec_values) != {"low", "high"}:
            raise UsageError(f"{where}: axes: {key} = {spec_values!r}: a range needs exactly the keys low and high")
        if not numeric or spec.choices is not None:
            raise UsageError(f"{where}: axes: {key} = {spec_values!r}: a range needs a numeric key without "
                             f"fixed choices; give a list to choose from")
        lo, hi = spec_values["low"], spec_values["high"]
        for end in (lo, hi):
            validate(_set_key(base, key, end), where=f"{where}: axes")
        if not hi > lo:
            raise UsageError(f"{where}: axes: {key} = {spec_values!r}: high must be greater than low")
        if spec.type is int and not (isinstance(lo, int) and isinstance(hi, int)):
            raise UsageError(f"{where}: axes: {key} = {spec_values!r}: an integer key needs integer ends")
        return {"low": lo, "high": hi}
    want = "a list of values or a {low, high} range" if mode == "random" else "a list of values"
    raise UsageError(f"{where}: axes: {key} = {spec_values!r}: must be {want}")


def _draw(rng, key: str, spec_values: Any) -> Any:
    from sim.scenario import SPEC

    if isinstance(spec_values, list):
        return spec_values[int(rng.integers(len(spec_values)))]
    lo, hi = spec_values["low"], spec_values["high"]
    if SPEC[key].type is int:
        return int(rng.integers(lo, hi + 1))
    return round(float(rng.uniform(lo, hi)), RANGE_DECIMALS)


def parse_sweep(raw: Any, *, sweep_dir: Path, where: str = "sweep") -> Sweep:
    """Validate a sweep mapping and expand it into runs; raises UsageError naming the bad key.

    Parameters
    ----------
    raw : the sweep file's content (a mapping, see the module docstring).
    sweep_dir : folder against which a base scenario path is resolved.
    where : name used in error messages (the sweep file's path).
    """
    import numpy as np

    from sim.scenario import validate

    if not isinstance(raw, dict):
        raise UsageError(f"{where}: a sweep must be a mapping with the keys {', '.join(SWEEP_KEYS)}")
    for k in raw:
        if k not in SWEEP_KEYS:
            raise UsageError(f"{where}: unknown key '{k}' (known: {', '.join(SWEEP_KEYS)})")
    mode = raw.get("mode", "grid")
    if mode not in MODES:
        raise UsageError(f"{where}: mode = {mode!r} (allowed: {', '.join(MODES)})")
    description = raw.get("description") or ""
    if not isinstance(description, str):
        raise UsageError(f"{where}: description = {description!r}: must be text")
    n = raw.get("n")
    if mode == "random":
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise UsageError(f"{where}: n = {n!r}: mode random needs the number of draws n >= 1")
    elif n is not None:
        raise UsageError(f"{where}: n = {n!r}: only for mode random")
    sweep_seed = raw.get("sweep_seed", 0)
    if isinstance(sweep_seed, bool) or not isinstance(sweep_seed, int) or sweep_seed < 0:
        raise UsageError(f"{where}: sweep_seed = {sweep_seed!r}: must be an integer >= 0")
    if mode == "grid" and "sweep_seed" in raw:
        raise UsageError(f"{where}: sweep_seed = {sweep_seed!r}: only for mode random")

    base = _load_base(raw.get("base"), sweep_dir, where)
    axes_raw = raw.get("axes") or {}
    if not isinstance(axes_raw, dict):
        raise UsageError(f"{where}: axes = {axes_raw!r}: must be a mapping of dotted scenario keys to values")
    axes_raw = dict(axes_raw)
    seeds_raw = raw.get("seeds")
    if "seeds" in axes_raw:  # ``seeds`` may also be written among the axes
        if seeds_raw is not None:
            raise UsageError(f"{where}: seeds is given twice (top level and under axes)")
        seeds_raw = axes_raw.pop("seeds")
    if seeds_raw is not None and SEED_AXIS in axes_raw:
        raise UsageError(f"{where}: axes: seed and seeds both set the scenario's seed; keep one")
    seeds = None
    if seeds_raw is not None:
        if not isinstance(seeds_raw, list) or not seeds_raw:
            raise UsageError(f"{where}: seeds = {seeds_raw!r}: must be a non-empty list of integers")
        seeds = [_get_key(validate(_set_key(base, SEED_AXIS, s), where=f"{where}: seeds"), SEED_AXIS)
                 for s in seeds_raw]
        if len(set(seeds)) != len(seeds):
            raise UsageError(f"{where}: seeds = {seeds_raw!r}: repeated seed")
    axes = {str(k): _check_axis(where, str(k), v, mode, base) for k, v in axes_raw.items()}
    cases = _check_cases(where, raw.get("cases"), mode, base)
    if mode == "cases" and axes:
        raise UsageError(f"{where}: axes: mode cases takes its keys from cases, not axes")

    if mode == "cases":
        combos = [{CASE_AXIS: name} for name in cases]
    elif mode == "grid":
        combos = [dict(zip(axes, vals)) for vals in itertools.product(*axes.values())]
    else:
        rng = np.random.default_rng(sweep_seed)
        combos = [{k: _draw(rng, k, v) for k, v in axes.items()} for _ in range(n)]
    runs: list[Run] = []
    seen: set[str] = set()
    for combo in combos:
        for s in (seeds if seeds is not None else [None]):
            values = dict(combo) if s is None else {**combo, SEED_AXIS: s}
            run_id = make_run_id(values)
            if run_id in seen:  # a random draw may repeat an earlier one
                continue
            seen.add(run_id)
            scenario = base
            keys = ({**cases[values[CASE_AXIS]], **({SEED_AXIS: s} if s is not None else {})}
                    if mode == "cases" else values)
            for k, v in keys.items():
                scenario = _set_key(scenario, k, v)
            runs.append(Run(run_id, values, validate(scenario, where=f"{where}: run {run_id}")))
    base_raw = raw.get("base")
    base_path = sweep_dir / base_raw if isinstance(base_raw, str) else None
    return Sweep(None, description.strip(), mode, axes, seeds, n, sweep_seed, base, runs,
                 base_path=base_path, cases=cases)


def _check_cases(where: str, raw: Any, mode: str, base: dict) -> dict[str, dict[str, Any]]:
    """``cases``: a mapping of case names to mappings of dotted scenario keys (mode cases only)."""
    from sim.scenario import SPEC, validate

    if mode != "cases":
        if raw is not None:
            raise UsageError(f"{where}: cases: only for mode cases")
        return {}
    if not isinstance(raw, dict) or not raw:
        raise UsageError(f"{where}: cases = {raw!r}: mode cases needs a mapping of case names to "
                         "mappings of dotted scenario keys")
    out = {}
    for name, keys in raw.items():
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise UsageError(f"{where}: cases: {name!r}: a case name is letters, digits, '.', '_' or '-'")
        if keys is None:
            keys = {}
        if not isinstance(keys, dict):
            raise UsageError(f"{where}: cases: {name} = {keys!r}: must be a mapping of dotted scenario keys")
        scenario = base
        for k, v in keys.items():
            if k not in SPEC:
                raise _unknown_axis(where, str(k), f"cases: {name}")
            scenario = _set_key(scenario, k, v)
        validate(scenario, where=f"{where}: cases: {name}")
        out[name] = dict(keys)
    return out


def load_sweep(path: str | Path) -> Sweep:
    """Read, validate and expand a sweep YAML file (see the module docstring for the format)."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
        raw = yaml.safe_load(text)
    except (FileNotFoundError, IsADirectoryError):
        raise InputError(path, "no such sweep file") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise UsageError(f"{path}: not valid YAML{at}") from None
    sweep = parse_sweep(raw, sweep_dir=path.parent, where=str(path))
    sweep.path, sweep.text = path, text
    return sweep
