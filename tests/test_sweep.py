"""``lpguide sweep``: expansion, validation, resume, failures, table, report, local vs cluster."""

import json
from pathlib import Path

import pandas as pd
import pytest
import yaml

import experiments.run as runner
from experiments.sweep import is_timing_key, load_sweep, make_run_id
from lpguide_cli.main import main

REPO = Path(__file__).resolve().parents[1]
TINY_BASE = {"phantom": {"name": "ssm-mean"}, "mri": {"voxel_mm": [1.0, 1.0, 1.5]},
             "ultrasound": {"lines": 64, "samples": 400},
             "protocol": {"dynamic_frames": 2, "frame_rate_hz": 0.25, "landmark_captures": ["L2", "L3", "L4"]}}


def write_sweep(tmp_path: Path, content: dict, name: str = "sweep.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(content, sort_keys=False))
    return path


def fake_run_scenario(scenario: dict, out: Path) -> dict:
    """A fast stand-in for run_scenario: metrics from the scenario, fails when the gain is 90;
    writes its run folder as one unit, as the real one does."""
    from lpguide.io_utils import atomic_output_dir
    from sim.scenario import render_yaml

    s = scenario
    gain, noise = s["ultrasound"]["gain"], s["tracking"]["marker_noise_mm"]
    if gain == 90:
        raise RuntimeError(f"simulated failure at gain {gain}")
    metrics = {"tre_mm_median": round(noise + gain / 100 + 0.01 * s["seed"], 6),
               "tre_mm_per_target": {"L3/L4": noise, "L4/L5": gain / 100},
               "iou_after_mean": 0.9 - noise / 10, "frame_ms_p95": 12.3, "registration_s": 1.0}
    with atomic_output_dir(out, "run") as tmp:
        (tmp / "scenario.yaml").write_text(render_yaml(s))
        (tmp / "metrics.json").write_text(json.dumps(metrics))
    return metrics


@pytest.fixture
def fake_runs(monkeypatch):
    """Replace run_scenario with the fake and record which scenarios it ran."""
    calls = []

    def fake(scenario, out):
        calls.append(Path(out).name)
        return fake_run_scenario(scenario, out)

    monkeypatch.setattr(runner, "run_scenario", fake)
    return calls


GRID = {"description": "noise x gain", "base": TINY_BASE, "mode": "grid",
        "axes": {"tracking.marker_noise_mm": [0, 0.5], "ultrasound.gain": [30, 90]}, "seeds": [0, 1]}


def test_grid_expansion(tmp_path):
    """A grid is the Cartesian product of the axes and the seeds; run ids are stable and unique."""
    sweep = load_sweep(write_sweep(tmp_path, GRID))
    assert len(sweep.runs) == 2 * 2 * 2
    assert sweep.axis_keys == ["tracking.marker_noise_mm", "ultrasound.gain", "seed"]
    ids = [r.run_id for r in sweep.runs]
    assert len(set(ids)) == len(ids)
    assert ids == [r.run_id for r in load_sweep(write_sweep(tmp_path, GRID, "again.yaml")).runs]
    run = sweep.runs[-1]
    assert run.values == {"tracking.marker_noise_mm": 0.5, "ultrasound.gain": 90.0, "seed": 1}
    assert run.scenario["tracking"]["marker_noise_mm"] == 0.5 and run.scenario["seed"] == 1
    assert run.scenario["phantom"]["name"] == "ssm-mean"  # the base is kept
    assert make_run_id({"ultrasound.gain": 30.0}) != make_run_id({"ultrasound.gain": 31.0})


def test_shipped_sweeps_expand():
    """The sweep files in sweeps/ are valid; noise_gain_depth has the 81 runs the README promises."""
    assert len(load_sweep(REPO / "sweeps" / "noise_gain_depth.yaml").runs) == 81
    assert len(load_sweep(REPO / "sweeps" / "smoke.yaml").runs) == 2
    assert len(load_sweep(REPO / "sweeps" / "thesis-realistic.yaml").runs) == 10  # the sim-to-real check
    safety = load_sweep(REPO / "sweeps" / "safety.yaml")
    assert len(safety.runs) == 3 * len(safety.cases)
    from sim.faults import TRACKING_FAULTS  # the matrix holds every tracking fault

    injected = {f for r in safety.runs for f in r.scenario["faults"]["tracking"]}
    assert injected == set(TRACKING_FAULTS)


CASES = {"base": TINY_BASE, "mode": "cases", "seeds": [0, 1],
         "cases": {"plain": {}, "noisy": {"tracking.marker_noise_mm": 1.0, "ultrasound.gain": 30},
                   "thesis": {"pipeline.registration": "thesis", "pipeline.gate.recover_frames": 2},
                   "swapped": {"faults.tracking": ["swap-m1-m2"]}}}


def test_cases_expansion(tmp_path):
    """Mode cases: each named case's keys on the base, crossed with the seeds; the axis is the case."""
    sweep = load_sweep(write_sweep(tmp_path, CASES))
    assert sweep.axis_keys == ["case", "seed"] and len(sweep.runs) == 8
    by = {(r.values["case"], r.values["seed"]): r.scenario for r in sweep.runs}
    assert by[("noisy", 1)]["tracking"]["marker_noise_mm"] == 1.0 and by[("noisy", 1)]["seed"] == 1
    assert by[("noisy", 0)]["ultrasound"]["gain"] == 30
    assert by[("plain", 0)]["tracking"]["marker_noise_mm"] != 1.0
    assert by[("plain", 0)]["ultrasound"]["gain"] == 60  # the base, untouched by the other cases
    assert by[("thesis", 0)]["pipeline"]["gate"]["recover_frames"] == 2
    assert by[("swapped", 0)]["faults"]["tracking"] == ["swap-m1-m2"]


@pytest.mark.parametrize("content, needle", [
    ({**CASES, "cases": {"a": {"ultrasound.gian": 1}}}, "cases: a: unknown scenario key 'ultrasound.gian'"),
    ({**CASES, "cases": {"a": {"faults.tracking": ["typo"]}}}, "'typo'"),
    ({**CASES, "cases": {"a b": {}}}, "a case name"),
    ({**CASES, "cases": []}, "mode cases needs"),
    ({**CASES, "axes": {"ultrasound.gain": [30]}}, "mode cases takes its keys from cases"),
    ({**GRID, "cases": {"a": {}}}, "cases: only for mode cases"),
])
def test_invalid_cases(tmp_path, capsys, fake_runs, content, needle):
    out = tmp_path / "out"
    assert main(["sweep", str(write_sweep(tmp_path, content)), "--out", str(out), "--workers", "0"]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], lines
    assert not out.exists() and fake_runs == []


def test_random_draws_are_reproducible(tmp_path):
    """Random mode: n draws from lists and ranges, the same for the same sweep_seed, crossed with seeds."""
    content = {"base": TINY_BASE, "mode": "random", "n": 5, "sweep_seed": 7, "seeds": [0, 1],
               "axes": {"ultrasound.gain": {"low": 20, "high": 80}, "ultrasound.depth_in": [4, 6],
                        "ultrasound.lines": {"low": 32, "high": 64}}}
    a = load_sweep(write_sweep(tmp_path, content, "a.yaml"))
    b = load_sweep(write_sweep(tmp_path, content, "b.yaml"))
    c = load_sweep(write_sweep(tmp_path, {**content, "sweep_seed": 8}, "c.yaml"))
    assert [r.values for r in a.runs] == [r.values for r in b.runs]
    assert [r.values for r in a.runs] != [r.values for r in c.runs]
    assert len(a.runs) == 10
    for r in a.runs:
        assert 20 <= r.values["ultrasound.gain"] <= 80 and r.values["ultrasound.depth_in"] in (4, 6)
        assert isinstance(r.values["ultrasound.lines"], int)


@pytest.mark.parametrize("content, needle", [
    ({**GRID, "axis": {}}, "'axis'"),
    ({**GRID, "axes": {"ultrasound.gian": [1, 2]}}, "ultrasound.gian"),
    ({**GRID, "axes": {"ultrasound.gain": [60, 150]}}, "ultrasound.gain = 150"),
    ({**GRID, "axes": {"ultrasound.depth_in": [5, 7]}}, "ultrasound.depth_in = 7"),
    ({**GRID, "axes": {"ultrasound.gain": {"low": 0, "high": 50}}}, "ultrasound.gain"),
    ({**GRID, "seeds": [0, -1]}, "seed = -1"),
    ({**GRID, "mode": "random"}, "n = None"),
    ({**GRID, "base": {"ultrasound": {"gain": "high"}}}, "ultrasound.gain"),
])
def test_invalid_sweep_exits_2_naming_the_key(tmp_path, capsys, fake_runs, content, needle):
    """A bad sweep file is one line naming the key, exit 2, before any run starts."""
    out = tmp_path / "out"
    assert main(["sweep", str(write_sweep(tmp_path, content)), "--out", str(out), "--workers", "0"]) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("lpguide: error:") and needle in lines[0], lines
    assert not out.exists() and fake_runs == []


def test_failures_recorded_table_written_and_resume(tmp_path, capsys, fake_runs):
    """A failed run leaves error.txt and the sweep goes on; a restart skips the finished runs."""
    path, out = write_sweep(tmp_path, GRID), tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "0"]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("lpguide: error: 4 of 8 runs failed")
    assert len(fake_runs) == 8
    df = pd.read_csv(out / "results.csv")
    assert list(df.columns[:6]) == ["run_id", "status", "error", "tracking.marker_noise_mm", "ultrasound.gain", "seed"]
    assert {"tre_mm_median", "tre_mm_per_target.L3/L4", "tre_mm_per_target.L4/L5", "frame_ms_p95"} <= set(df.columns)
    assert (df["status"] == (df["ultrasound.gain"] == 90).map({True: "failed", False: "ok"})).all()
    failed = df[df["status"] == "failed"].iloc[0]
    assert "simulated failure at gain 90" in failed["error"]
    run_dir = out / "runs" / failed["run_id"]
    assert (run_dir / "error.txt").read_text().count("\n") == 1
    assert "Traceback" in (run_dir / "traceback.txt").read_text()
    assert (run_dir / "scenario.yaml").exists() and not (run_dir / "metrics.json").exists()
    pq = pd.read_parquet(out / "results.parquet")
    assert list(pq.columns) == list(df.columns) and len(pq) == 8
    ok = df[df["status"] == "ok"].iloc[0]
    assert ok["tre_mm_median"] == pytest.approx(ok["tracking.marker_noise_mm"] + ok["ultrasound.gain"] / 100
                                                + 0.01 * ok["seed"])
    assert "data:image/png;base64," in (out / "report.html").read_text()
    assert (out / "plots" / "tre_mm_median.png").exists()

    fake_runs.clear()  # restart: the finished runs are skipped, the failed ones are tried again
    assert main(["sweep", str(path), "--out", str(out), "--workers", "0"]) == 1
    df2 = pd.read_csv(out / "results.csv")
    assert sorted(df2["status"].unique()) == ["failed", "skipped"]
    assert sorted(fake_runs) == sorted(df.loc[df["status"] == "failed", "run_id"])

    fake_runs.clear()  # a changed base scenario: same run ids, different scenario.yaml -> run again
    changed = {**GRID, "base": {**TINY_BASE, "motion": {"drift_mm_per_min": 1.0}}}
    assert main(["sweep", str(write_sweep(tmp_path, changed)), "--out", str(out), "--workers", "0"]) == 1
    assert len(fake_runs) == 8


def test_report_only_rebuilds_from_runs(tmp_path, capsys, fake_runs):
    """--report-only rebuilds the table and report from the runs folder without running anything."""
    content = {**GRID, "axes": {"tracking.marker_noise_mm": [0, 0.5], "ultrasound.gain": [30, 60]}}
    path, out = write_sweep(tmp_path, content), tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "0"]) == 0
    first = pd.read_csv(out / "results.csv")
    for name in ("results.csv", "results.parquet", "report.html"):
        (out / name).unlink()
    fake_runs.clear()
    assert main(["sweep", str(path), "--out", str(out), "--report-only"]) == 0
    assert fake_runs == []
    again = pd.read_csv(out / "results.csv")
    pd.testing.assert_frame_equal(first, again)
    assert (again["status"] == "ok").all() and (out / "report.html").exists()
    assert "8 ok" in capsys.readouterr().out


def test_timing_keys():
    """Timing keys are recognised, accuracy keys are not."""
    assert all(map(is_timing_key, ["frame_ms_p50", "frame_ms_p95", "registration_s", "simulate_s", "total_s"]))
    assert not any(map(is_timing_key, ["tre_mm_median", "tre_mm_per_target.L3/L4", "n_frames_dynamic"]))


@pytest.mark.shared_data
@pytest.mark.slow
def test_local_and_cluster_give_identical_numbers(tmp_path):
    """Two real tiny runs: local worker processes and a Dask cluster (--scheduler) agree on every non-timing number."""
    from dask.distributed import LocalCluster

    smoke = REPO / "sweeps" / "smoke.yaml"
    assert main(["sweep", str(smoke), "--out", str(tmp_path / "local"), "--workers", "2"]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert main(["sweep", str(smoke), "--out", str(tmp_path / "cluster"), "--scheduler",
                     cluster.scheduler_address]) == 0
    a, b = (pd.read_csv(tmp_path / d / "results.csv") for d in ("local", "cluster"))
    assert (a["status"] == "ok").all() and (b["status"] == "ok").all()
    keep = [c for c in a.columns if not is_timing_key(c)]
    assert {"tre_mm_median", "iou_after_mean", "edge_recall"} <= set(keep)
    pd.testing.assert_frame_equal(a[keep], b[keep])
    assert a["tre_mm_median"].notna().all()
