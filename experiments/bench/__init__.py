"""The benchmark suite (``lpguide bench``): how fast the twin and the guidance run, each beside a baseline from the same run.

Four benchmarks. Each one times the project's method and a baseline on the same input in the same
process, so the two numbers were measured on the same machine under the same load:

``sim``
    Frames per second of the B-mode simulator (:class:`sim.ultrasound.UltrasoundSimulator`, 256
    lines x 1000 samples, over a probe sweep of the phantom). Baseline: the same simulator with
    its one batched Embree ``list_intersections`` call replaced by one call per scan line (the
    naive loop); both give bit-identical frames, which is checked.
``guidance``
    Per dynamic frame, the work of :func:`lpguide.pipeline.process` (the thesis' Algorithm 2)
    with its default settings: bone edges (``dp``), the local update (the pipeline's default
    ``PipelineConfig().local_optimisation``; the in-plane Algorithm 1 and the 6-DoF tracker are
    both timed), the trust gate, the safe regions cut by the image plane and the overlay
    drawing; p50 and p95 over simulated dynamic frames, per stage and in total. Baselines,
    replayed from the same state on the same frames: the thesis edge method written as the
    per-pixel loop it describes (``thesis_loop``; the vectorised ``thesis`` gives identical
    rows, which is checked), and the safe regions ray-cast again per frame instead of once per
    MRI. Image reading and the pose chain are not timed (they are I/O of the dataset).
``registration``
    :func:`lpguide.registration.register` of a simulated sweep cloud to the bone mesh: the
    ``robust`` variant (the pipeline's default) beside the ``thesis`` one (landmark Kabsch +
    point-to-point ICP); error against the true ``world_T_mri`` is recorded beside the time.
``nn``
    One nearest-neighbour pass of ICP (every ultrasound point to its closest MRI bone point):
    Open3D's KD-tree (and SciPy's ``cKDTree``) against a brute-force (chunked numpy) search;
    the neighbours must be identical, which is checked.

The phantom is ``kyoto-lp2a`` with a 1 mm mesh (built in a few seconds); the MRI side uses the
phantom's bone mesh directly (no DICOM, no segmentation: those are timed by
``benchmarks/foundation.py``). Nothing here asserts a time: timings are reported, never
asserted. Results are printed as one table and written as JSON with the machine's description.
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
from experiments.bench.guidance import bench_guidance
from experiments.bench.registration import bench_nn, bench_registration
from experiments.bench.twin import bench_sim

__all__ = ["BENCHMARKS", "Context", "Row", "bench_command", "format_table", "is_bench_json",
           "machine_info", "run_benchmarks"]
from lpguide.errors import UsageError
from lpguide.io_utils import atomic_write, check_output_file

BENCHMARKS: dict[str, Callable[[Context], tuple[list[Row], dict[str, Any]]]] = {
    "sim": bench_sim,
    "guidance": bench_guidance,
    "registration": bench_registration,
    "nn": bench_nn,
}


# --------------------------------------------------------------------------------------------------
# the suite


def run_benchmarks(names: list[str], quick: bool, seed: int = 0,
                   say: Callable[[str], None] | None = None) -> tuple[list[Row], dict[str, Any]]:
    """Run the named benchmarks; returns the table rows and the JSON document."""
    ctx = Context(quick, seed)
    rows: list[Row] = []
    details: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    t_all = time.perf_counter()
    for name in names:
        if say:
            say(f"bench: {name} ...")
        t0 = time.perf_counter()
        r, d = BENCHMARKS[name](ctx)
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


def bench_command(only: str | None, quick: bool, seed: int, out: Path | None,
                  say: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True)):
    """``lpguide bench``: check the names and the output file, run, write the JSON; returns
    ``(rows, doc, out)``."""
    names = list(BENCHMARKS)
    if only:
        names = [s.strip() for s in only.split(",") if s.strip()]
        bad = [s for s in names if s not in BENCHMARKS]
        if bad or not names:
            raise UsageError(f"--only: unknown benchmark {', '.join(bad) or '(none)'}; "
                             f"choose from {', '.join(BENCHMARKS)}")
    if out is None:
        out = (ROOT / DEFAULT_OUT) if (ROOT / "benchmarks").is_dir() else DEFAULT_OUT
    check_output_file(out, owned=is_bench_json)
    rows, doc = run_benchmarks(names, quick, seed, say=say)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n")
    return rows, doc, out
