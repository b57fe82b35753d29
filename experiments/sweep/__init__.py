"""Sweeps: run a sweep of scenarios (grid or random axes) locally or on a Dask cluster.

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

In ``mode: cases`` the sweep lists named cases instead of axes, each a mapping of dotted scenario
keys applied to the base (a matrix of unlike conditions, e.g. ``sweeps/safety.yaml``)::

    mode: cases
    cases:
      default: {}
      thesis-pipeline: {pipeline.registration: thesis, pipeline.local_optimisation: in-plane}
      swapped-markers: {faults.tracking: [swap-m1-m2]}
    seeds: [0, 1, 2]

The table's axis column is then ``case``.

Each run is one task (:func:`run_task`, the same function in this process, in a local Dask cluster
and on a remote one) that writes ``OUT/runs/<run_id>/scenario.yaml`` (the fully expanded scenario)
and calls :func:`experiments.run.run_scenario`, which writes ``metrics.json`` there. A run whose
``metrics.json`` exists beside a matching ``scenario.yaml`` is skipped on a restart; a failed run
leaves ``error.txt`` (one line) and ``traceback.txt`` and the sweep goes on. The table of all runs
is written to ``OUT/results.csv`` and ``OUT/results.parquet``, the plots to ``OUT/plots/`` and a
self-contained ``OUT/report.html``.

Timing keys (:func:`is_timing_key`: ``frame_ms_*`` and every key ending in ``_s``) depend on the
machine and its load; every other number is a function of the scenario alone, so the same sweep
gives the same numbers on this machine and on a cluster.
"""

from __future__ import annotations

from pathlib import Path

from experiments.sweep.execute import collect_results, existing_result, run_sweep, run_task
from experiments.sweep.outputs import (
    build_outputs,
    draw_plots,
    flatten_metrics,
    plot_metrics,
    results_table,
    write_report,
    write_table,
)
from experiments.sweep.spec import (
    MAIN_METRICS,
    SEED_AXIS,
    SWEEP_KIND,
    Run,
    Sweep,
    is_timing_key,
    load_sweep,
    make_run_id,
    parse_sweep,
)
from lpguide.errors import InputError, LpguideError, UsageError
from lpguide.io_utils import check_output_dir, output_kind

__all__ = [
    "MAIN_METRICS", "SEED_AXIS", "SWEEP_KIND", "Run", "Sweep", "build_outputs", "collect_results",
    "draw_plots", "existing_result", "flatten_metrics", "is_timing_key", "load_sweep",
    "make_run_id", "parse_sweep", "plot_metrics", "results_table", "run_sweep", "run_task",
    "sweep_command", "write_report", "write_table",
]


def sweep_command(path: Path, out: Path, *, workers: int | None = None, scheduler: str | None = None,
                  report_only: bool = False, say=lambda msg: None):
    """``lpguide sweep``: validate every run first, then run (or, ``report_only``, collect the runs
    already there), then write the table, the plots and the report; returns the table.

    Raises
    ------
    LpguideError
        After writing the table, when any run failed (how many, and the first one's error file).
    """
    if workers is not None and workers < 0:
        raise UsageError(f"--workers {workers}: must be >= 0")
    if scheduler is not None and report_only:
        raise UsageError("--scheduler and --report-only: choose one")
    sweep = load_sweep(path)
    inputs = [path] + ([sweep.base_path] if sweep.base_path else [])
    if report_only:
        if not (out / "runs").is_dir():
            raise InputError(out, "no runs found (run the sweep first)")
        if output_kind(out) != SWEEP_KIND:
            raise InputError(out, "not a folder written by `lpguide sweep` (no sweep marker); "
                                  "its table and report are not replaced")
        results = collect_results(sweep, out)
    else:
        check_output_dir(out, SWEEP_KIND, inputs=inputs)
        say(f"sweep {path}: {len(sweep.runs)} runs ({sweep.mode}) -> {out}")
        results = run_sweep(sweep, out, workers=workers, scheduler=scheduler)
    df = build_outputs(sweep, results, out)
    failed = df.loc[df["status"] == "failed", "run_id"].tolist()
    if failed and not report_only:
        counts = df["status"].value_counts().to_dict()
        say(f"sweep: {len(df)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items())
            + f"; table {out / 'results.csv'}, report {out / 'report.html'}")
        raise LpguideError(f"{len(failed)} of {len(df)} runs failed (first: "
                           f"{out / 'runs' / failed[0] / 'error.txt'})")
    return df
