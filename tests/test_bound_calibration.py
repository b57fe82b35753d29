"""experiments.bound_calibration: its folders checked before any work, its grouping and table, and
a real run re-scored to the figures the run itself wrote."""

from __future__ import annotations

import json

import pytest

from experiments import bound_calibration as bc


def test_a_folder_that_is_not_a_sweep_gets_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(bc, "rescore", lambda run: pytest.fail("work started before the check"))
    assert bc.main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert "nope" in err and "not a sweep output folder" in err and "\n" not in err
    (tmp_path / "empty" / "runs" / "caseA-seed0-abc").mkdir(parents=True)  # a refused run: no results
    assert bc.main([str(tmp_path / "empty")]) == 2
    assert "no run with a dataset and results" in capsys.readouterr().err


def test_runs_are_grouped_by_case_and_seed():
    assert bc.case_and_seed("casepatient-motion-transverse-seed4-7f8b99cb") == ("patient-motion-transverse", 4)
    assert bc.case_and_seed("marker_noise_mm1-gain90-depth_in6-seed0-6568ef79") == (
        "marker_noise_mm1-gain90-depth_in6", 0)
    assert bc.case_and_seed("odd") == ("odd", 0)


def test_the_table_takes_medians_and_sums():
    m = {f"caseA-seed{s}-00{s}": {"predicted_error_z_rms_x": z, "predicted_error_z_rms_y": 0.3,
                                  "predicted_error_z_rms_z": None, "predicted_error_calibration_all_frames": 1.0,
                                  "predicted_error_calibration": None, "n_frames_shown": n, "unsafe_frames_shown": 0}
         for s, z, n in ((0, 0.4, 10), (1, 0.6, 5), (2, 0.5, 0))}
    md = bc.markdown(m).splitlines()
    assert len(md) == 3 and md[0].startswith("| case | seeds | z rms x")
    assert md[2] == "| A | 3 (0-2) | 0.50 (0.40-0.60) | 0.30 (0.30-0.30) | - | 1.00 (1.00-1.00) | - | 15 | 0 |"


@pytest.mark.shared_data
@pytest.mark.slow
def test_a_real_run_is_rescored_to_its_own_figures(small_run, tmp_path, capsys):
    """The small run, laid out as a sweep's run: re-scored, its row carries the run's own counts
    and the per-axis figures, and nothing is written into the run."""
    metrics, run = small_run
    (tmp_path / "sweep" / "runs").mkdir(parents=True)
    (tmp_path / "sweep" / "runs" / "casesmall-seed0-abc").symlink_to(run, target_is_directory=True)
    before = sorted(p.name for p in run.rglob("*"))
    assert bc.main([str(tmp_path / "sweep"), "--out", str(tmp_path / "m.json")]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| small |")][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[-2:] == [str(metrics["n_frames_shown"]), str(metrics["unsafe_frames_shown"])]
    again = json.loads((tmp_path / "m.json").read_text())["casesmall-seed0-abc"]
    for k in ("unsafe_frames_shown", "n_frames_shown", "tre_mm_median", "predicted_error_calibration"):
        assert again[k] == metrics[k], k
    assert again["predicted_error_z_rms_x"] is not None
    assert sorted(p.name for p in run.rglob("*")) == before


def test_a_bad_worker_count_is_refused(tmp_path, capsys):
    assert bc.main([str(tmp_path), "--workers", "0"]) == 2
    assert "--workers 0" in capsys.readouterr().err
