"""Is the predicted error bound honest, axis by axis? Every run of one or more sweeps, re-scored
from its own dataset and results, as a table per case.

    .venv/bin/python -m experiments.bound_calibration out/sweeps/safety [out/sweeps/safety-seeds ...]
        [--out FILE.json] [--workers N]

For each run folder of each sweep (``runs/<run>/dataset`` and ``runs/<run>/results``, as
``lpguide sweep`` writes them; a refused run has no results and is left out) the scoring of
:func:`lpguide.evaluation.score_run` is run again with the code of today, so that a run made before
a metric existed gets it: per image axis the rms z-score of the nearest target's error against the
predicted sigma (``predicted_error_z_rms_x`` / ``_y`` / ``_z``), the share of all frames and of the
shown frames within the bound, and the frames shown and shown while wrong (with every drawn target
in the view held to the margin). Runs are grouped by case (``case<name>-seed<N>-<hash>``; a grid
sweep's run by its id without the seed); each cell is the median over the seeds (range), the
counts are sums. Nothing in the sweep folders is written; ``--out`` writes every run's metrics
as JSON. Needs the runs' datasets (``lpguide sweep`` keeps them).

With ``--reprocess DIR`` each run's dataset is first processed again, by the pipeline of today
with the run's own pipeline settings and any ``--set KEY=VALUE`` on top (a pipeline setting's
dotted key, e.g. ``error_model.stretch_frames=0``), into ``DIR/runs/<run>/results`` (beside it
``dataset``, a link to the run's own), and scored from there: a pipeline-only change measured on
a sweep's datasets without simulating them again. ``DIR`` must be new (or empty); every
setting is checked before any work.

    .venv/bin/python -m experiments.bound_calibration out/sweeps/safety --reprocess out/reprocessed
        --set error_model.stretch_frames=0 --workers 2
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

#: (metric, column title); the last two are summed over the seeds, the others are medians
COLUMNS: tuple[tuple[str, str], ...] = (
    ("predicted_error_z_rms_x", "z rms x (along the array)"),
    ("predicted_error_z_rms_y", "z rms y (depth)"),
    ("predicted_error_z_rms_z", "z rms z (out of plane)"),
    ("predicted_error_calibration_all_frames", "within bound, all frames"),
    ("predicted_error_calibration", "within bound, shown"),
    ("n_frames_shown", "frames shown"),
    ("unsafe_frames_shown", "unsafe shown"),
)
SUMMED = {"n_frames_shown", "unsafe_frames_shown"}
_RUN = re.compile(r"^(?:case(?P<case>.+)|(?P<grid>.+?))-seed(?P<seed>\d+)-[0-9a-f]+$")


def run_folders(sweep: Path) -> list[Path]:
    """The sweep's run folders that have results (a refused run has none), sorted."""
    runs = sweep / "runs"
    return sorted(p for p in runs.iterdir() if (p / "results" / "estimates.npz").is_file()
                  and (p / "dataset").is_dir())


def case_and_seed(name: str) -> tuple[str, int]:
    """``case<name>-seed<N>-<hash>`` -> (name, N); a grid run's id -> (id without the seed, N)."""
    m = _RUN.match(name)
    if m is None:
        return name, 0
    return m.group("case") or m.group("grid"), int(m.group("seed"))


def rescore(run: Path) -> dict:
    """The run's metrics, scored again from its dataset and results."""
    from lpguide.evaluation.score import score_run

    return score_run(run / "dataset", run / "results", run / "dataset" / "phantom").metrics  # as run_scenario


def pipeline_settings(run: Path, overrides: dict) -> dict:
    """The run's pipeline settings (its ``scenario.yaml``'s ``pipeline``) with ``overrides``
    (dotted key -> value) on top."""
    import yaml

    settings = (yaml.safe_load((run / "scenario.yaml").read_text()) or {}).get("pipeline") or {}
    for key, value in overrides.items():
        node = settings
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return settings


def reprocess(run: Path, out: Path, config) -> Path:
    """``run``'s dataset processed again with ``config`` (a :class:`lpguide.config.PipelineConfig`)
    into ``out / run.name`` (``results/``, and ``dataset`` linked to the run's own); returns that
    folder, laid out as a sweep's run."""
    from lpguide.pipeline import process

    folder = out / run.name
    folder.mkdir(parents=True)
    (folder / "dataset").symlink_to((run / "dataset").resolve(), target_is_directory=True)
    process(run / "dataset", run / "dataset" / "phantom", folder / "results", config, show_progress=False)
    return folder


def _one(job: tuple) -> dict:
    run, out, config = job
    return rescore(run if out is None else reprocess(run, out, config))


def _scored(runs: list[Path], workers: int, out: Path | None = None, configs: list | None = None):
    """Each run's metrics in order (:func:`rescore`, after :func:`reprocess` into ``out`` with
    its config when ``out`` is given), ``workers`` processes at once."""
    jobs = [(run, out, cfg) for run, cfg in zip(runs, configs or [None] * len(runs))]
    if workers == 1:
        yield from map(_one, jobs)
        return
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers) as pool:
        yield from pool.map(_one, jobs)


def _overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` items -> {dotted key: value parsed as YAML}; ValueError names a bad one."""
    import yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item}: give KEY=VALUE (a pipeline setting's dotted key)")
        out[key.strip()] = yaml.safe_load(value)
    return out


def markdown(metrics: dict[str, dict]) -> str:
    """The table: one row per case, ``metrics`` run name -> metrics."""
    by_case: dict[str, dict[int, dict]] = {}
    for name, m in metrics.items():
        case, seed = case_and_seed(name)
        by_case.setdefault(case, {})[seed] = m
    lines = ["| case | seeds | " + " | ".join(t for _, t in COLUMNS) + " |",
             "|" + " --- |" * (2 + len(COLUMNS))]
    for case in sorted(by_case):
        runs = by_case[case]
        seeds = sorted(runs)
        cells = []
        for key, _ in COLUMNS:
            vals = [runs[s].get(key) for s in seeds]
            if key in SUMMED:
                cells.append(str(sum(int(v or 0) for v in vals)))
                continue
            v = [float(x) for x in vals if x is not None]
            cells.append("-" if not v else f"{v[0]:.2f}" if len(v) == 1
                         else f"{np.median(v):.2f} ({min(v):.2f}-{max(v):.2f})")
        span = f"{len(seeds)} ({seeds[0]}-{seeds[-1]})" if len(seeds) > 1 else f"1 ({seeds[0]})"
        lines.append(f"| {case} | {span} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bound_calibration",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("sweeps", nargs="+", type=Path, help="sweep output folders (lpguide sweep --out)")
    ap.add_argument("--out", default=None, help="also write every run's metrics to this JSON file")
    ap.add_argument("--workers", type=int, default=1, help="runs scored at once, in processes (default 1)")
    ap.add_argument("--reprocess", type=Path, default=None, metavar="DIR",
                    help="process every run's dataset again into this new folder first, then score that")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="settings",
                    help="with --reprocess: a pipeline setting on top of each run's own (repeatable)")
    a = ap.parse_args(argv)
    if not 1 <= a.workers <= 64:
        print(f"error: --workers {a.workers}: give 1 to 64", file=sys.stderr)
        return 2
    try:
        overrides = _overrides(a.settings)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if overrides and a.reprocess is None:
        print("error: --set changes the pipeline: give --reprocess DIR too", file=sys.stderr)
        return 2
    if a.reprocess is not None and a.reprocess.exists() and (
            not a.reprocess.is_dir() or any(a.reprocess.iterdir())):
        print(f"error: {a.reprocess}: exists and is not an empty folder (give a new one)", file=sys.stderr)
        return 2
    for sweep in a.sweeps:  # every folder checked before any work
        if not (sweep / "runs").is_dir():
            print(f"error: {sweep}: not a sweep output folder (no runs/ in it)", file=sys.stderr)
            return 2
        if not run_folders(sweep):
            print(f"error: {sweep}: no run with a dataset and results in runs/", file=sys.stderr)
            return 2
    from lpguide.errors import LpguideError

    runs = [run for sweep in a.sweeps for run in run_folders(sweep)]
    out, configs = None, None
    names = [run.name for run in runs]
    if a.reprocess is not None and len(set(names)) < len(names):
        twice = sorted({n for n in names if names.count(n) > 1})[0]
        print(f"error: run {twice} is in more than one of the sweeps given: --reprocess keeps one folder "
              "per run name", file=sys.stderr)
        return 2
    if a.reprocess is not None:
        from lpguide.config import PipelineConfig

        try:  # every run's settings, with the overrides, checked before any work
            configs = [PipelineConfig.from_dict(pipeline_settings(run, overrides)) for run in runs]
        except (LpguideError, OSError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        out = a.reprocess / "runs"
        out.mkdir(parents=True, exist_ok=True)
    metrics: dict[str, dict] = {}
    try:
        for run, m in zip(runs, _scored(runs, a.workers, out, configs)):
            metrics[run.name] = m
            print(f"  {run.name}: {'processed and ' if out else ''}scored", file=sys.stderr, flush=True)
    except LpguideError as err:  # e.g. a run folder damaged since the sweep
        print(f"error: {err}", file=sys.stderr)
        return getattr(err, "exit_code", 1)
    if a.out:
        from lpguide.io_utils import atomic_write

        atomic_write(a.out, json.dumps(metrics, indent=1))
    print(markdown(metrics))
    return 0


if __name__ == "__main__":
    sys.exit(main())
