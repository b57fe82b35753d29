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


def test_settings_are_checked_before_any_work(tmp_path, capsys, monkeypatch):
    """--set without --reprocess, a malformed item, an unknown setting and a used folder each get
    one line and exit 2, before any run is processed or any folder made."""
    monkeypatch.setattr(bc, "reprocess", lambda *a: pytest.fail("work started before the check"))
    run = tmp_path / "sweep" / "runs" / "caseA-seed0-abc"
    (run / "dataset").mkdir(parents=True)
    (run / "results").mkdir()
    (run / "results" / "estimates.npz").write_bytes(b"")
    (run / "scenario.yaml").write_text("pipeline: {}\n")
    sweep, new = str(tmp_path / "sweep"), tmp_path / "new"
    cases = [([sweep, "--set", "error_model.stretch_frames=0"], "give --reprocess"),
             ([sweep, "--reprocess", str(new), "--set", "stretch_frames"], "give KEY=VALUE"),
             ([sweep, "--reprocess", str(new), "--set", "error_model.stretch_framez=0"], "stretch_framez: unknown setting"),
             ([sweep, "--reprocess", str(new), "--set", "error_model.stretch_frames=-1"], "out of range"),
             ([sweep, "--reprocess", sweep], "not an empty folder"),
             ([sweep, sweep, "--reprocess", str(new)], "in more than one of the sweeps")]
    for argv, words in cases:
        assert bc.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err, err
        assert not new.exists()


@pytest.mark.shared_data
@pytest.mark.slow
def test_a_real_run_is_processed_again_with_a_setting(small_run, tmp_path, capsys):
    """The small run processed again with the measured stretch off: the registration is the
    run's own, no frame pooled a stretch, and the run itself is not touched."""
    import numpy as np

    metrics, run = small_run
    (tmp_path / "sweep" / "runs").mkdir(parents=True)
    (tmp_path / "sweep" / "runs" / "casesmall-seed0-abc").symlink_to(run, target_is_directory=True)
    before = sorted(p.name for p in run.rglob("*"))
    out = tmp_path / "again"
    assert bc.main([str(tmp_path / "sweep"), "--reprocess", str(out), "--set", "error_model.stretch_frames=0",
                    "--out", str(tmp_path / "m.json")]) == 0
    again = json.loads((tmp_path / "m.json").read_text())["casesmall-seed0-abc"]
    assert again["tre_mm_median"] == metrics["tre_mm_median"]
    with np.load(out / "runs" / "casesmall-seed0-abc" / "results" / "estimates.npz") as z:
        assert np.isnan(z["check_depth_stretch_pooled"]).all()
        assert np.isfinite(z["check_depth_stretch"]).any()  # still measured, only not used
    with np.load(run / "results" / "estimates.npz") as z:
        assert np.isfinite(z["check_depth_stretch_pooled"]).any()
    assert sorted(p.name for p in run.rglob("*")) == before
    assert bc.run_folders(out) == [out / "runs" / "casesmall-seed0-abc"]  # itself a sweep to re-score
