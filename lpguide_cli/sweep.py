"""``lpguide sweep``: run a sweep of scenarios (grid or random axes) locally or on a Dask cluster.

A sweep file (YAML) names a base scenario and the axes to vary::

    description: marker noise x gain x depth, three seeds each
    base: ../scenarios/default.yaml      # relative to this file, or an inline scenario mapping
    mode: grid                           # grid (Cartesian product) | random (n draws)
    axes:                                # dotted scenario keys (sim/scenario.py, SPEC)
      tracking.marker_noise_mm: [0, 0.5, 1.0]
      ultrasound.gain: [30, 60, 90]
      ultrasound.depth_in: [4, 5, 6]
    seeds: [0, 1, 2]                     # the scenario's top-level ``seed``; crossed with every run

In ``mode: random`` the sweep also takes ``n`` (the number of draws) and ``sweep_seed`` (default 0,
seeds the draws so that they are reproducible); each axis is then either a list to choose from or a
range ``{low: 0.0, high: 2.0}`` (uniform; integers for integer keys, otherwise rounded to
:data:`RANGE_DECIMALS` decimals). ``seeds`` is never drawn: every draw runs once per seed.

Each run is one task (:func:`run_task`, the same function in this process, in a local Dask cluster
and on a remote one) that writes ``OUT/runs/<run_id>/scenario.yaml`` (the fully expanded scenario)
and calls :func:`lpguide_cli.main.run_scenario`, which writes ``metrics.json`` there. A run whose
``metrics.json`` exists beside a matching ``scenario.yaml`` is skipped on a restart; a failed run
leaves ``error.txt`` (one line) and ``traceback.txt`` and the sweep goes on. The table of all runs
is written to ``OUT/results.csv`` and ``OUT/results.parquet``, the plots to ``OUT/plots/`` and a
self-contained ``OUT/report.html``.

Timing keys (:func:`is_timing_key`: ``frame_ms_*`` and every key ending in ``_s``) depend on the
machine and its load; every other number is a function of the scenario alone, so the same sweep
gives the same numbers on this machine and on a cluster.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import html
import itertools
import json
import os
import re
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lpguide.errors import InputError, LpguideError, UsageError
from lpguide.io_utils import (
    atomic_output_dir,
    atomic_write,
    check_output_dir,
    dumps_json,
    output_kind,
    resumable_output_dir,
)

SWEEP_KEYS = ("description", "base", "mode", "axes", "seeds", "n", "sweep_seed")
MODES = ("grid", "random")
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

    @property
    def axis_keys(self) -> list[str]:
        """The table's axis columns: every swept key, the seed last."""
        keys = list(self.axes)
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


def _unknown_axis(where: str, key: str) -> UsageError:
    from sim.scenario import SECTIONS, SPEC

    section = key.split(".")[0]
    if section in SECTIONS:
        known = sorted(k for k in SPEC if k.startswith(section + "."))
    else:
        known = sorted([k for k in SPEC if "." not in k] + [f"{s}.*" for s in SECTIONS])
    return UsageError(f"{where}: axes: unknown scenario key '{key}' (known: {', '.join(known)})")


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

    if mode == "grid":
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
            for k, v in values.items():
                scenario = _set_key(scenario, k, v)
            runs.append(Run(run_id, values, validate(scenario, where=f"{where}: run {run_id}")))
    base_raw = raw.get("base")
    base_path = sweep_dir / base_raw if isinstance(base_raw, str) else None
    return Sweep(None, description.strip(), mode, axes, seeds, n, sweep_seed, base, runs,
                 base_path=base_path)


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


# --------------------------------------------------------------------------------------------------
# running: one task per run, the same function everywhere


def _one_line(err: BaseException) -> str:
    msg = " ".join(str(err).split())
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


def _write_failure(run_dir: Path, scenario_yaml: str, error: str, tb: str | None) -> None:
    """A failed run's record (``scenario.yaml``, ``error.txt``, ``traceback.txt``), written as
    one unit in place of the run folder (which holds only a previous run, if anything)."""
    from lpguide_cli.main import RUN_KIND

    with atomic_output_dir(run_dir, RUN_KIND) as tmp:
        (tmp / "scenario.yaml").write_text(scenario_yaml)
        (tmp / "error.txt").write_text(error + "\n")
        if tb:
            (tmp / "traceback.txt").write_text(tb)


def run_task(run_id: str, run_dir: str, scenario_yaml: str) -> dict:
    """Run one scenario into ``run_dir``: the task the sweep submits, locally and on a cluster.

    Calls :func:`lpguide_cli.main.run_scenario`, which writes the whole run (``scenario.yaml``,
    ``dataset/``, ``results/``, ``metrics.json``, ``report.html``) as one unit, and never raises
    for a failed run: the folder then holds the failure's record instead (``scenario.yaml``,
    ``error.txt`` (one line), ``traceback.txt``), and the error is returned.

    Returns
    -------
    dict with ``run_id``, ``status`` (ok | failed), ``error`` (one line or None), ``metrics``,
    ``traceback``, ``wall_s`` and ``host``.
    """
    import socket

    import yaml

    from lpguide_cli import main  # looked up at call time: tests replace main.run_scenario
    from sim.scenario import validate

    out = Path(run_dir)
    t0 = time.monotonic()
    result = {"run_id": run_id, "status": "ok", "error": None, "metrics": None, "traceback": None,
              "host": socket.gethostname()}
    try:
        scenario = validate(yaml.safe_load(scenario_yaml), where=run_id)
        result["metrics"] = main.run_scenario(scenario, out)
    except Exception as err:  # a failed run is recorded, the sweep goes on
        result.update(status="failed", error=_one_line(err), traceback=traceback.format_exc())
        _write_failure(out, scenario_yaml, result["error"], result["traceback"])
    result["wall_s"] = round(time.monotonic() - t0, 2)
    return result


def _scenario_matches(run_dir: Path, scenario: dict) -> bool:
    import yaml

    from sim.scenario import validate

    try:
        return validate(yaml.safe_load((run_dir / "scenario.yaml").read_text())) == scenario
    except (OSError, yaml.YAMLError, LpguideError):
        return False


def _read_metrics(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None


def existing_result(run: Run, run_dir: Path) -> dict | None:
    """The result of an earlier, finished run (metrics.json beside a matching scenario.yaml), or None."""
    if not _scenario_matches(run_dir, run.scenario):
        return None
    metrics = _read_metrics(run_dir)
    if metrics is None:
        return None
    return {"run_id": run.run_id, "status": "skipped", "error": None, "metrics": metrics}


def _record_locally(result: dict, run_dir: Path, scenario_yaml: str) -> None:
    """Keep a record of a remote run here when the workers do not share this file system."""
    if existing_result_files(run_dir, result):
        return
    if result["status"] == "ok" and result["metrics"] is not None:
        from lpguide_cli.main import RUN_KIND

        with atomic_output_dir(run_dir, RUN_KIND) as tmp:
            (tmp / "scenario.yaml").write_text(scenario_yaml)
            (tmp / "metrics.json").write_text(dumps_json(result["metrics"]))
    elif result["status"] == "failed":
        _write_failure(run_dir, scenario_yaml, result["error"] or "failed", result.get("traceback"))


def existing_result_files(run_dir: Path, result: dict) -> bool:
    """The run folder already holds this result's files (a worker on a shared file system)."""
    name = "metrics.json" if result["status"] == "ok" else "error.txt"
    return (run_dir / name).is_file() and (run_dir / "scenario.yaml").is_file()


def _local_cluster(workers: int):
    import logging

    from dask.distributed import LocalCluster

    # no memory limit: a dask nanny would otherwise kill a run that peaks above its share
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, memory_limit=0,
                        dashboard_address=None, silence_logs=logging.ERROR)


def _connect(address: str):
    """A Dask client of the scheduler at ``address``; a one-line error when it cannot be reached."""
    from dask.distributed import Client

    try:
        return Client(address, timeout="15s")
    except (OSError, TimeoutError, ValueError) as err:
        raise UsageError(f"--scheduler {address}: cannot connect to a Dask scheduler ({_one_line(err)})") from None


def run_sweep(sweep: Sweep, out: Path, *, workers: int | None = None, scheduler: str | None = None) -> list[dict]:
    """Run every run of ``sweep`` not finished yet into ``out/runs/``; returns one result per run.

    Parameters
    ----------
    sweep : the expanded sweep (:func:`load_sweep`).
    out : sweep output folder; ``out/sweep.yaml`` keeps a copy of the sweep file.
    workers : local worker processes (default: the number of CPUs); 0 runs in this process, one
        after another (for debugging).
    scheduler : address of a running Dask scheduler (``tcp://HOST:8786``); its workers should see
        ``out`` on a shared file system, otherwise the results are copied back here.
    """
    import contextlib

    from lpguide.progress import progress
    from sim.scenario import render_yaml

    inputs = [sweep.path, sweep.base_path]
    check_output_dir(out, SWEEP_KIND, inputs=inputs)
    runs_dir = out / "runs"
    results: dict[str, dict] = {}
    todo: list[Run] = []
    for run in sweep.runs:
        done = existing_result(run, runs_dir / run.run_id)
        if done is not None:
            results[run.run_id] = done
        else:
            todo.append(run)
    if results:
        _say(f"sweep: {len(results)} of {len(sweep.runs)} runs already done, skipped")
    texts = {run.run_id: render_yaml(run.scenario) for run in todo}
    tty = sys.stderr.isatty()

    def finished(result: dict, i: int) -> None:
        results[result["run_id"]] = result
        if not tty:
            extra = f": {result['error']}" if result["error"] else ""
            _say(f"[{i}/{len(todo)}] {result['run_id']} {result['status']} "
                 f"({result.get('wall_s', 0):.0f} s){extra}")

    with contextlib.ExitStack() as stack:
        client = None
        if todo and scheduler is not None:
            client = stack.enter_context(_connect(scheduler))  # connect before writing anything
        elif todo and workers != 0:
            from dask.distributed import Client

            n = min(workers or os.cpu_count() or 1, len(todo))
            client = stack.enter_context(Client(stack.enter_context(_local_cluster(n))))
        resumable_output_dir(out, SWEEP_KIND, inputs=inputs)  # after connecting: nothing written before
        runs_dir.mkdir(exist_ok=True)
        if sweep.text:
            atomic_write(out / "sweep.yaml", sweep.text)
        if client is None:
            for i, run in enumerate(progress(todo, desc="sweep", total=len(todo), unit="run"), 1):
                finished(run_task(run.run_id, str(runs_dir / run.run_id), texts[run.run_id]), i)
        elif todo:
            from dask.distributed import as_completed

            token = hashlib.sha1(f"{out.resolve()}{time.time()}".encode()).hexdigest()[:6]
            futures = {client.submit(run_task, run.run_id, str((runs_dir / run.run_id).resolve()),
                                     texts[run.run_id], key=f"lpguide-{run.run_id}-{token}",
                                     pure=False): run for run in todo}
            done_iter = as_completed(futures)
            for i, fut in enumerate(progress(done_iter, desc="sweep", total=len(todo), unit="run"), 1):
                run = futures[fut]
                if fut.status == "finished":
                    result = fut.result()
                else:  # the worker died (e.g. out of memory) or the task was cancelled
                    exc = fut.exception() if fut.status == "error" else None
                    result = {"run_id": run.run_id, "status": "failed",
                              "error": _one_line(exc) if exc else f"task {fut.status}",
                              "metrics": None, "traceback": None}
                _record_locally(result, runs_dir / run.run_id, texts[run.run_id])
                finished(result, i)
    return [results[run.run_id] for run in sweep.runs]


def collect_results(sweep: Sweep, out: Path) -> list[dict]:
    """The results of the runs already in ``out/runs/`` (for ``--report-only``).

    Status: ok (metrics.json beside a matching scenario.yaml), failed (error.txt), missing (not run).
    """
    results = []
    for run in sweep.runs:
        run_dir = out / "runs" / run.run_id
        done = existing_result(run, run_dir)
        if done is not None:
            results.append({**done, "status": "ok"})
        elif _scenario_matches(run_dir, run.scenario) and (run_dir / "error.txt").exists():
            error = (run_dir / "error.txt").read_text().strip().splitlines() or ["failed"]
            results.append({"run_id": run.run_id, "status": "failed", "error": error[0], "metrics": None})
        else:
            results.append({"run_id": run.run_id, "status": "missing", "error": None, "metrics": None})
    return results


# --------------------------------------------------------------------------------------------------
# the table, the plots and the report


def flatten_metrics(metrics: dict, prefix: str = "") -> dict[str, Any]:
    """Scalar metrics with nested dicts flattened as ``key.subkey``; lists are left out."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, name + "."))
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[name] = v
    return out


def _table_value(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def results_table(sweep: Sweep, results: list[dict]):
    """One row per run: run_id, status, error, the axis values (dotted keys), every scalar metric."""
    import pandas as pd

    by_id = {r["run_id"]: r for r in results}
    rows = []
    for run in sweep.runs:
        r = by_id[run.run_id]
        row = {"run_id": run.run_id, "status": r["status"], "error": r.get("error")}
        row.update({k: _table_value(run.values[k]) for k in sweep.axis_keys})
        row.update(flatten_metrics(r.get("metrics") or {}))
        rows.append(row)
    columns = ["run_id", "status", "error", *sweep.axis_keys]
    df = pd.DataFrame(rows)
    for c in columns:
        if c not in df:
            df[c] = None
    df = df[columns + [c for c in df.columns if c not in columns]]
    df["error"] = df["error"].astype(object)
    return df


def write_table(df, out: Path) -> None:
    """``out/results.csv`` and ``out/results.parquet``, each written completely or not at all."""
    atomic_write(out / "results.csv", lambda p: df.to_csv(p, index=False))
    atomic_write(out / "results.parquet", lambda p: df.to_parquet(p, index=False))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def plot_metrics(sweep: Sweep, df, plots_dir: Path) -> list[Path]:
    """The plots (:func:`draw_plots`) as one folder, replaced whole: ``plots_dir`` holds the new
    set or the previous one, never a mix, and nothing else in it is ever deleted."""
    with atomic_output_dir(plots_dir, "sweep-plots") as tmp:
        drawn = draw_plots(sweep, df, tmp)
    return [plots_dir / p.name for p in drawn]


def draw_plots(sweep: Sweep, df, plots_dir: Path) -> list[Path]:
    """One PNG per main metric: a panel per axis, mean over the other axes and seeds with the spread.

    Grid sweeps: the line is the mean over all runs at each axis value, the light band their min-max,
    the dark band +-1 std over seeds (averaged over the other axes). Random sweeps: one point per
    draw (mean over seeds) with the seeds' min-max as error bars.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import pandas as pd

    axes = [k for k in sweep.axis_keys if k != SEED_AXIS]
    if not axes or df.empty:
        return []
    usable = df[df["status"].isin(["ok", "skipped"])]
    paths = []
    for metric in MAIN_METRICS:
        if metric not in usable or pd.to_numeric(usable[metric], errors="coerce").notna().sum() == 0:
            continue
        fig, panels = plt.subplots(1, len(axes), figsize=(3.6 * len(axes) + 0.6, 3.2), sharey=True,
                                   squeeze=False)
        for ax, key in zip(panels[0], axes):
            d = usable[[key, metric] + ([SEED_AXIS] if SEED_AXIS in usable else [])].copy()
            d[metric] = pd.to_numeric(d[metric], errors="coerce")
            d = d.dropna(subset=[metric])
            numeric_x = all(_is_number(v) for v in d[key])
            order = sorted(d[key].unique(), key=lambda v: (v if numeric_x else str(v)))
            xs = np.array(order, dtype=float) if numeric_x else np.arange(len(order), dtype=float)
            if sweep.mode == "random":
                others = [k for k in axes if k in usable]
                per_draw = usable.assign(**{metric: pd.to_numeric(usable[metric], errors="coerce")})
                g = per_draw.groupby(others, dropna=False)[metric].agg(["mean", "min", "max"]).reset_index()
                gx = g[key].map({v: x for v, x in zip(order, xs)}).astype(float)
                ax.errorbar(gx, g["mean"], yerr=[(g["mean"] - g["min"]).clip(lower=0), (g["max"] - g["mean"]).clip(lower=0)], fmt="o",
                            ms=4, capsize=2, color="C0", label="mean over seeds (min-max)")
            else:
                g = d.groupby(key)[metric].agg(["mean", "min", "max"]).reindex(order)
                ax.fill_between(xs, g["min"], g["max"], color="C0", alpha=0.15, label="min-max (all runs)")
                if SEED_AXIS in d and d[SEED_AXIS].nunique() > 1:
                    others = [k for k in axes if k in usable]  # seed std per configuration, then its mean
                    cfg = usable.assign(**{metric: pd.to_numeric(usable[metric], errors="coerce")})
                    std = cfg.groupby(others, dropna=False)[metric].std().reset_index()
                    sd = std.groupby(key)[metric].mean().reindex(order)
                    ax.fill_between(xs, g["mean"] - sd, g["mean"] + sd, color="C0", alpha=0.35,
                                    label="mean +- seed std")
                ax.plot(xs, g["mean"], "o-", color="C0", ms=4, label="mean")
            if not numeric_x:
                ax.set_xticks(xs, [str(v) for v in order], rotation=30)
            ax.set_xlabel(key)
            ax.grid(alpha=0.3)
        panels[0][0].set_ylabel(metric)
        panels[0][-1].legend(fontsize=7, loc="best")
        fig.suptitle(metric + (" (timing)" if is_timing_key(metric) else ""), fontsize=10)
        fig.tight_layout()
        path = plots_dir / f"{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(sweep: Sweep, df, plots: list[Path], out: Path) -> Path:
    """``out/report.html``: the sweep description and file, the table and the plots (embedded)."""
    import base64

    counts = df["status"].value_counts().to_dict() if not df.empty else {}
    summary = ", ".join(f"{v} {k}" for k, v in counts.items())
    table = df.to_html(index=False, na_rep="", float_format=lambda x: f"{x:.4g}", border=0,
                       classes="runs", escape=True)
    figs = "\n".join(
        f'<figure><img alt="{html.escape(p.stem)}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"></figure>' for p in plots)
    timing = ", ".join(c for c in df.columns if is_timing_key(c))
    name = sweep.path.name if sweep.path else "sweep"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>lpguide sweep: {html.escape(name)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
pre {{ background: #f4f4f4; padding: 0.6em; }}
.scroll {{ overflow-x: auto; max-height: 40em; }}
table.runs {{ border-collapse: collapse; font-size: 0.78em; }}
table.runs td, table.runs th {{ padding: 2px 6px; border-bottom: 1px solid #ddd; white-space: nowrap; }}
figure img {{ max-width: 100%; }}
</style></head><body>
<h1>lpguide sweep: {html.escape(name)}</h1>
<p>{html.escape(sweep.description or "")}</p>
<p>{len(sweep.runs)} runs ({html.escape(sweep.mode)}; axes {html.escape(", ".join(sweep.axis_keys) or "none")}):
{html.escape(summary)}. Timing columns (machine dependent): {html.escape(timing or "none")}.</p>
<h2>Sweep file</h2>
<pre>{html.escape(sweep.text)}</pre>
<h2>Plots</h2>
{figs or "<p>no plots (no axis besides the seed, or no finished run)</p>"}
<h2>Runs</h2>
<div class="scroll">{table}</div>
</body></html>
"""
    path = out / "report.html"
    atomic_write(path, page)
    return path


def build_outputs(sweep: Sweep, results: list[dict], out: Path):
    """Write the table (CSV, Parquet), the plots and report.html; returns the table."""
    df = results_table(sweep, results)
    write_table(df, out)
    plots = plot_metrics(sweep, df, out / "plots")
    write_report(sweep, df, plots, out)
    return df


# --------------------------------------------------------------------------------------------------
# the command


def add_parser(sub) -> None:
    """Register the ``sweep`` subcommand on the CLI's subparsers."""
    sw = sub.add_parser(
        "sweep", help="run a sweep of scenarios (grid or random axes) locally or on a Dask cluster",
        description="Expand a sweep file (a base scenario plus axes of dotted scenario keys, grid or "
                    "random) into runs, run each (simulate, process, score) into OUT/runs/<run_id>/, "
                    "skip runs already finished, and write OUT/results.csv, OUT/results.parquet, "
                    "OUT/plots/ and OUT/report.html.")
    sw.add_argument("sweep", type=Path, help="sweep file (YAML), e.g. sweeps/noise_gain_depth.yaml")
    sw.add_argument("--out", required=True, type=Path, help="sweep output folder")
    sw.add_argument("--workers", type=int, default=None, metavar="N",
                    help="local worker processes (default: one per CPU; 0 = in this process, one after another)")
    sw.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                    help="run on a Dask cluster (workers with --nthreads 1 and lpguide installed)")
    sw.add_argument("--report-only", action="store_true",
                    help="rebuild the table, plots and report from the runs already in OUT")


def cmd_sweep(args: argparse.Namespace) -> int:
    """``lpguide sweep``: validate every run first, then run, then write the table and the report."""
    if args.workers is not None and args.workers < 0:
        raise UsageError(f"--workers {args.workers}: must be >= 0")
    if args.scheduler is not None and args.report_only:
        raise UsageError("--scheduler and --report-only: choose one")
    sweep = load_sweep(args.sweep)
    out: Path = args.out
    inputs = [args.sweep] + ([sweep.base_path] if sweep.base_path else [])
    if args.report_only:
        if not (out / "runs").is_dir():
            raise InputError(out, "no runs found (run the sweep first)")
        if output_kind(out) != SWEEP_KIND:
            raise InputError(out, "not a folder written by `lpguide sweep` (no sweep marker); "
                                  "its table and report are not replaced")
        results = collect_results(sweep, out)
    else:
        check_output_dir(out, SWEEP_KIND, inputs=inputs)
        _say(f"sweep {args.sweep}: {len(sweep.runs)} runs ({sweep.mode}) -> {out}")
        results = run_sweep(sweep, out, workers=args.workers, scheduler=args.scheduler)
    df = build_outputs(sweep, results, out)
    counts = df["status"].value_counts().to_dict()
    print(f"sweep: {len(df)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items())
          + f"; table {out / 'results.csv'}, report {out / 'report.html'}")
    failed = df.loc[df["status"] == "failed", "run_id"].tolist()
    if failed and not args.report_only:
        raise LpguideError(f"{len(failed)} of {len(df)} runs failed (first: {out / 'runs' / failed[0] / 'error.txt'})")
    return 0


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
