"""One scenario end to end: simulate, process, score and report, written as one unit (``lpguide run``)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from lpguide.config import PipelineConfig
from lpguide.errors import InputError
from lpguide.io_utils import atomic_output_dir, check_output_dir, dumps_json

__all__ = ["RUN_KIND", "run_scenario", "run_warnings"]

#: The output kind of a run's folder (:mod:`lpguide.io_utils` markers): ``run``, ``demo`` and
#: every run of a sweep.
RUN_KIND = "run"


def run_scenario(scenario: Path | dict, out: Path, *, report: bool = True,
                 extra_metrics: Callable[[Path], dict] | None = None) -> dict:
    """simulate + process + score one scenario into ``out``, as one unit; returns the metrics.

    ``out`` receives ``scenario.yaml`` (the scenario with every default filled in), ``dataset/``,
    ``results/``, ``metrics.json`` and (unless ``report`` is False) ``report.html`` together: all
    are built in a partial folder beside ``out`` and swapped in at the end
    (:func:`lpguide.io_utils.atomic_output_dir`), so an interrupted run leaves the previous run
    whole, and a folder that is not a previous run is never touched. ``scenario`` is a file or an
    already validated dict; ``extra_metrics(folder)`` may add keys from the finished run's files.
    """
    from lpguide.evaluation import score_run
    from lpguide.pipeline import process
    from sim.scenario import load_scenario, render_yaml
    from sim.session import scenario_inputs, simulate_scenario

    s = load_scenario(scenario) if isinstance(scenario, (str, Path)) else scenario
    inputs = ([scenario] if isinstance(scenario, (str, Path)) else []) + scenario_inputs(s)
    cfg = PipelineConfig.from_dict(s["pipeline"])
    check_output_dir(out, RUN_KIND, inputs=inputs)
    with atomic_output_dir(out, RUN_KIND, inputs=inputs) as tmp:
        (tmp / "scenario.yaml").write_text(render_yaml(s))
        sim = simulate_scenario(s, tmp / "dataset")
        try:
            summary = process(tmp / "dataset", tmp / "dataset" / "phantom", tmp / "results", cfg)
        except InputError as err:  # name the run's file, not the partial folder it was built in
            if not err.path.is_relative_to(tmp):
                raise
            raise InputError(Path(out) / err.path.relative_to(tmp), err.problem) from None
        scores = score_run(tmp / "dataset", tmp / "results", tmp / "dataset" / "phantom")
        metrics = scores.metrics
        metrics["simulate_s"] = sim["total_s"]
        metrics["n_warnings"] = len(summary.get("warnings") or [])
        if extra_metrics is not None:
            metrics.update(extra_metrics(tmp))
        (tmp / "metrics.json").write_text(dumps_json(metrics))
        if report:
            from lpguide.report import write_report

            write_report(tmp / "dataset", tmp / "results", tmp / "dataset" / "phantom", metrics,
                         tmp / "report.html", per_frame=scores.per_frame, bone_mesh=scores.bone_mesh)
    return metrics


def run_warnings(out: Path) -> list[str]:
    """The warnings ``process`` raised about a run's dataset (``results/registration.json``)."""
    try:
        return json.loads((out / "results" / "registration.json").read_text()).get("warnings") or []
    except (OSError, ValueError):
        return []
