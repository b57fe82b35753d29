"""``lpguide bench``: it runs, prints its table, writes its JSON; the brute-force baseline is exact.

Timings are reported by the benchmark, never asserted here.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.bench import Row
from experiments.bench.registration import (
    nearest_brute_force,
    nearest_ckdtree,
    nearest_open3d,
    same_neighbours,
)
from tests.conftest import run_cli


@pytest.mark.slow
def test_bench_quick_runs_and_writes_json(tmp_path):
    """`lpguide bench --quick --only sim,guidance,nn` exits 0, prints the table, writes every key."""
    out = tmp_path / "bench.json"
    r = run_cli("bench", "--quick", "--only", "sim,guidance,nn", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "baseline value" in r.stdout and "speed-up" in r.stdout
    assert "sim: frames/s" in r.stdout and "nn: Open3D KD-tree" in r.stdout
    doc = json.loads(out.read_text())
    assert doc["quick"] is True and doc["benchmarks_run"] == ["sim", "guidance", "nn"]
    for key in ("platform", "cpu_count", "python", "numpy", "open3d", "date_utc", "git_commit"):
        assert key in doc["machine"]
    assert {r["benchmark"] for r in doc["rows"]} == {"sim", "guidance", "nn"}
    for row in doc["rows"]:
        assert {"name", "value", "unit", "baseline", "baseline_value", "speedup"} <= set(row)
        assert row["value"] > 0
        if row["baseline"] is not None:
            assert row["baseline_value"] > 0 and row["speedup"] > 0
    assert all(r["baseline"] for r in doc["rows"] if r["benchmark"] == "nn"
               or r["benchmark"] == "sim" and not r["name"].startswith(("stage", "truth")))
    assert {r["name"].split(" p50")[0] for r in doc["rows"] if r["name"].startswith("stage")} >= {
        "stage sparse", "stage profiles", "stage specular", "stage speckle", "stage psf", "stage display"}
    assert set(doc["results"]) == {"sim", "guidance", "nn"}  # the merged file: one entry each
    assert any(r["baseline"] == "thesis per-pixel-loop edges" for r in doc["rows"])
    g = doc["details"]["guidance"]
    assert {"p50_ms", "p95_ms", "baseline", "local_optimisation"} <= set(g)
    assert g["baseline"]["thesis_loop_rows_identical_to_vectorised"] is True
    assert doc["details"]["sim"]["identical_frames"] is True
    assert doc["details"]["nn"]["identical_neighbours"] == {"open3d": True, "ckdtree": True}


def test_bench_rejects_unknown_name(tmp_path):
    """--only with an unknown benchmark exits 2 and names the choices."""
    r = run_cli("bench", "--only", "sim,warp", "--out", str(tmp_path / "b.json"))
    assert r.returncode == 2
    assert "warp" in r.stderr and "registration" in r.stderr
    assert not (tmp_path / "b.json").exists()


def test_brute_force_and_kd_trees_find_the_same_neighbours():
    """Chunked brute force, Open3D's and SciPy's KD-trees give identical neighbours."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-50, 50, (5000, 3))
    q = np.vstack([rng.uniform(-60, 60, (700, 3)), pts[:50] + 1e-3])
    bf = nearest_brute_force(q, pts, chunk=64)
    for other in (nearest_open3d(q, pts), nearest_ckdtree(q, pts)):
        assert same_neighbours(bf, other)
        np.testing.assert_array_equal(bf[0], other[0])
    np.testing.assert_array_equal(bf[0][-50:], np.arange(50))


def test_speedup_direction():
    """Speed-up is baseline / value for times and value / baseline for rates."""
    assert Row("x", "t", 2.0, "ms", "slow", 10.0).speedup == 5.0
    assert Row("x", "r", 50.0, "frames/s", "slow", 10.0, higher_is_better=True).speedup == 5.0
    assert Row("x", "t", 2.0, "ms").speedup is None
