"""The benchmark suite (``lpguide bench``): every figure beside a baseline measured in the same run.

One runner, one registry (:data:`BENCHMARKS`), one results file. The default set times the twin
and the per-frame pipeline; the others, which take minutes or real data, run with ``--only`` or
``--all``:

``sim`` (:mod:`.twin`)
    Simulator frames/s at 256 lines x 1000 samples, and each stage of
    :meth:`sim.ultrasound.UltrasoundSimulator.simulate`; baseline: one Embree call per scan line
    instead of one batched call (bit-identical frames, checked).
``guidance`` (:mod:`.guidance`)
    Per dynamic frame, the pipeline's work (Algorithm 2: dp edges, the local update, the trust
    gate, the safe regions in the image plane, the overlay), p50/p95; baselines: the thesis edge
    method as its per-pixel loop, and the safe regions ray-cast again per frame.
``registration``, ``nn`` (:mod:`.registration`)
    :func:`lpguide.registration.register`, robust beside thesis, with its error against the
    truth; one ICP nearest-neighbour pass, Open3D's and SciPy's KD-trees beside brute force
    (identical neighbours, checked).
``robustness`` (:mod:`.registration`)
    Registration success over seeded trials with the landmark captures displaced by up to
    20 mm / 20 deg, and whether each failure is caught by the integrity checks (withheld).
``edges`` (:mod:`.edges`)
    Every edge detector on seeded twin frames against the truth; the thesis loop vs vectorised.
``edges-real`` (:mod:`.edges_real`)
    Every edge detector on the real PLUS spine-phantom frames against the project's hand
    annotation, beside the same detectors on twin frames of each appearance.
``plus`` (:mod:`.plus`)
    Real PLUS data: detected bone points through PLUS's chain onto PLUS's own reconstruction.
``realism`` (:mod:`.realism`)
    Twin frames beside the real PLUS spine-phantom frames, statistic by statistic.
``foundation`` (:mod:`.foundation`)
    Phantom build, MRI synthesis, segmentation, scoring: seconds and peak memory per stage.
``memory`` (:mod:`.memory`)
    Peak memory of ``lpguide process`` at 100 and at 1000 dynamic frames.
``run`` (:mod:`.run`)
    ``lpguide run`` of the default scenario with the cache (:mod:`lpguide.cache`) empty, warm,
    and off (the baseline), each in its own process: wall time, peak memory, and whether any
    metric differs.

Results go to ``benchmarks/results/bench.json`` (or ``--out``): each benchmark's latest rows and
details with the machine, date and commit of its run; running a subset replaces only those
entries. ``--pictures`` also redraws the pictures in ``docs/`` that ``edges``, ``edges-real``,
``plus`` and ``realism`` make. Nothing here asserts a time: timings are reported, never asserted.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.bench.core import (
    DEFAULT_OUT,
    PHANTOM,
    ROOT,
    Context,
    Row,
    format_table,
    machine_info,
)

__all__ = ["BENCHMARKS", "DEFAULT_SET", "Context", "Row", "bench_command", "format_table",
           "is_bench_json", "machine_info", "run_benchmarks"]
from lpguide.errors import UsageError
from lpguide.io_utils import atomic_write, check_output_file

#: name -> "module:function" (imported when run: some need optional libraries or real data).
BENCHMARKS: dict[str, str] = {
    "sim": "twin:bench_sim",
    "guidance": "guidance:bench_guidance",
    "registration": "registration:bench_registration",
    "nn": "registration:bench_nn",
    "robustness": "registration:bench_robustness",
    "edges": "edges:bench_edges",
    "edges-real": "edges_real:bench_edges_real",
    "plus": "plus:bench_plus",
    "realism": "realism:bench_realism",
    "foundation": "foundation:bench_foundation",
    "memory": "memory:bench_memory",
    "live": "live:bench_live",
    "run": "run:bench_run",
}
#: What ``lpguide bench`` runs without ``--only`` / ``--all`` (about a minute).
DEFAULT_SET = ("sim", "guidance", "registration", "nn")


def _function(name: str) -> Callable[[Context], tuple[list[Row], dict[str, Any]]]:
    import importlib

    module, fn = BENCHMARKS[name].split(":")
    return getattr(importlib.import_module(f"experiments.bench.{module}"), fn)


def run_benchmarks(names: list[str], quick: bool, seed: int = 0,
                   say: Callable[[str], None] | None = None,
                   pictures: bool = False) -> tuple[list[Row], dict[str, Any]]:
    """Run the named benchmarks; returns the table rows and the JSON document of this run."""
    ctx = Context(quick, seed, pictures)
    rows: list[Row] = []
    details: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()
    for name in names:
        if say:
            say(f"bench: {name} ...")
        t0 = time.perf_counter()
        r, d = _function(name)(ctx)
        seconds[name] = round(time.perf_counter() - t0, 2)
        rows += r
        details[name] = d
    doc = {
        "benchmark": "lpguide bench",
        "quick": quick, "seed": seed, "benchmarks_run": names,
        "phantom": f"{PHANTOM} (1 mm mesh)",
        "machine": machine_info(),
        "note": "timings are reported, never asserted; speedup = baseline / value for times, "
                "value / baseline for rates",
        "rows": [r.to_dict() for r in rows],
        "details": details,
        "setup_s": ctx.build_s,
        "seconds": seconds,
        "total_s": round(time.perf_counter() - t_all, 2),
    }
    return rows, doc


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def is_bench_json(path: Path) -> bool:
    """An earlier ``lpguide bench`` result (which may be replaced), not someone else's file."""
    try:
        return json.loads(path.read_text()).get("benchmark") == "lpguide bench"
    except (OSError, ValueError, AttributeError):
        return False


def bench_command(only: str | None, quick: bool, seed: int, out: Path | None, *,
                  run_all: bool = False, pictures: bool = False,
                  say: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True)):
    """``lpguide bench``: check the names and the output file, run, merge the results into the
    JSON file (this run's benchmarks replace their earlier entries); returns ``(rows, doc, out)``."""
    if only and run_all:
        raise UsageError("--only and --all: choose one")
    names = list(BENCHMARKS) if run_all else list(DEFAULT_SET)
    if only:
        names = [s.strip() for s in only.split(",") if s.strip()]
        bad = [s for s in names if s not in BENCHMARKS]
        if bad or not names:
            raise UsageError(f"--only: unknown benchmark {', '.join(bad) or '(none)'}; "
                             f"choose from {', '.join(BENCHMARKS)}")
    if out is None:
        out = (ROOT / DEFAULT_OUT) if (ROOT / "benchmarks").is_dir() else DEFAULT_OUT
    check_output_file(out, owned=is_bench_json)
    rows, doc = run_benchmarks(names, quick, seed, say=say, pictures=pictures)
    merged = _merge(out, doc)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, json.dumps(_jsonable(merged), indent=2, allow_nan=False) + "\n")
    return rows, doc, out


def _merge(out: Path, doc: dict) -> dict:
    """The results file after this run: ``doc`` on top, and under ``results`` every benchmark's
    latest entry (its rows, details, seconds, quick flag, machine and date)."""
    earlier: dict = {}
    if out.is_file():
        try:
            earlier = json.loads(out.read_text()).get("results") or {}
        except (OSError, ValueError):
            earlier = {}
    results = dict(earlier)
    for name in doc["benchmarks_run"]:
        results[name] = {"rows": [r for r in doc["rows"] if r["benchmark"] == name],
                         "details": doc["details"][name], "seconds": doc["seconds"][name],
                         "quick": doc["quick"], "seed": doc["seed"], "machine": doc["machine"]}
    return {**doc, "results": results}
