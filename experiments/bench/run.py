"""``run``: the wall time and peak memory of one ``lpguide run`` of a scenario, with the cache
(:mod:`lpguide.cache`) empty, warm, and off.

Three runs of the same scenario, each in its own process, on a cache folder of their own:

1. empty cache: the twin's MRI is synthesised and every cache entry is built (a first run);
2. cache off but for the MRI series (``LPGUIDE_CACHE_KINDS=mri-series``, the series already
   made): the baseline, what every run of a sweep did before :mod:`lpguide.cache` (the phantom
   built, the MRI segmented, the visible surface, the safe regions and the surface distances
   computed again);
3. warm cache: what every later run of a sweep over the same phantom does.

The three runs' metrics are compared (the timing keys aside): a cache that changed a result
would show here (``details.run.metrics_differ``).

    lpguide bench --only run [--quick]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from experiments.bench.core import ROOT, Context, Row, run_measured

SCENARIO = ROOT / "scenarios" / "default.yaml"
#: --quick: the small ssm-mean run of the tests (seconds instead of a minute)
QUICK = {"phantom": {"name": "ssm-mean"}, "protocol": {"dynamic_frames": 8, "landmark_captures": ["L2", "L3", "L4"]},
         "mri": {"voxel_mm": [0.6, 0.6, 1.0]}}


def bench_run(ctx: Context) -> tuple[list[Row], dict]:
    """Empty, off and warm: wall time (s) and peak memory of ``lpguide run``."""
    import yaml

    from experiments.sweep.spec import is_timing_key
    from lpguide.errors import LpguideError

    with tempfile.TemporaryDirectory() as work:
        work_p = Path(work)
        scenario = SCENARIO
        if ctx.quick:
            scenario = work_p / "quick.yaml"
            scenario.write_text(yaml.safe_dump(QUICK))
        cache = str(work_p / "cache")
        steps = {"empty": {"LPGUIDE_CACHE": cache}, "off": {"LPGUIDE_CACHE": cache, "LPGUIDE_CACHE_KINDS": "mri-series"},
                 "warm": {"LPGUIDE_CACHE": cache}}
        results: dict = {"scenario": str(scenario.relative_to(ROOT)) if not ctx.quick else QUICK}
        metrics = {}
        for step, env in steps.items():
            out = work_p / f"run-{step}"
            res = run_measured([sys.executable, "-m", "lpguide_cli.main", "run", str(scenario), "--out", str(out)],
                               env=env)
            if res["returncode"] != 0:
                raise LpguideError(f"benchmark run: the {step} run failed: "
                                   f"{res['stderr'].strip().splitlines()[-1:] or res['returncode']}")
            metrics[step] = json.loads((out / "metrics.json").read_text())
            results[step] = {"wall_s": res["wall_s"], "peak_rss_mib": res["peak_rss_mib"],
                             **{k: v for k, v in metrics[step].items() if is_timing_key(k)}}
    same = {k: v for k, v in metrics["off"].items() if not is_timing_key(k)}
    results["metrics_differ"] = {step: sorted(k for k in same if metrics[step].get(k) != same[k])
                                 for step in ("empty", "warm")}
    off = results["off"]
    rows = [Row("run", "scenario run, warm cache: wall time", results["warm"]["wall_s"], "s",
                "cache off (MRI series made)", off["wall_s"]),
            Row("run", "scenario run, empty cache (MRI synthesised, entries built): wall time",
                results["empty"]["wall_s"], "s", "cache off (MRI series made)", off["wall_s"], ratio=False),
            Row("run", "scenario run, warm cache: peak memory", results["warm"]["peak_rss_mib"], "MiB",
                "cache off", off["peak_rss_mib"], ratio=False),
            Row("run", "scenario run, warm cache: metrics that differ from cache off",
                len(results["metrics_differ"]["warm"]), "keys", "empty cache",
                len(results["metrics_differ"]["empty"]), ratio=False)]
    return rows, results
