"""Running a sweep: one task per run (:func:`run_task`, the same function in this process, in a
local Dask cluster and on a remote one), resumable, failures recorded."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import traceback
from pathlib import Path

from experiments.run import RUN_KIND
from experiments.sweep.spec import SWEEP_KIND, Run, Sweep
from lpguide.errors import LpguideError, UsageError
from lpguide.io_utils import (
    atomic_output_dir,
    atomic_write,
    check_output_dir,
    dumps_json,
    resumable_output_dir,
)

# --------------------------------------------------------------------------------------------------
# running: one task per run, the same function everywhere


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _one_line(err: BaseException) -> str:
    msg = " ".join(str(err).split())
    return f"{type(err).__name__}: {msg}" if msg else type(err).__name__


def _write_failure(run_dir: Path, scenario_yaml: str, error: str, tb: str | None) -> None:
    """A failed run's record (``scenario.yaml``, ``error.txt``, ``traceback.txt``), written as
    one unit in place of the run folder (which holds only a previous run, if anything)."""
    with atomic_output_dir(run_dir, RUN_KIND) as tmp:
        (tmp / "scenario.yaml").write_text(scenario_yaml)
        (tmp / "error.txt").write_text(error + "\n")
        if tb:
            (tmp / "traceback.txt").write_text(tb)


def run_task(run_id: str, run_dir: str, scenario_yaml: str) -> dict:
    """Run one scenario into ``run_dir``: the task the sweep submits, locally and on a cluster.

    Calls :func:`experiments.run.run_scenario`, which writes the whole run (``scenario.yaml``,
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

    from experiments import run as runner  # looked up at call time: tests replace run_scenario
    from sim.scenario import validate

    out = Path(run_dir)
    t0 = time.monotonic()
    result = {"run_id": run_id, "status": "ok", "error": None, "metrics": None, "traceback": None,
              "host": socket.gethostname()}
    try:
        scenario = validate(yaml.safe_load(scenario_yaml), where=run_id)
        result["metrics"] = runner.run_scenario(scenario, out)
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
