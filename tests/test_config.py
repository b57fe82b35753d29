"""The pipeline's settings in one place (lpguide.config): declared once, documented, settable from a
scenario's ``pipeline`` section or ``lpguide process --config``, checked with one-line errors."""

import pytest

from lpguide.config import (
    GateThresholds,
    Local6DofConfig,
    PipelineConfig,
    load_pipeline_config,
    pipeline_schema,
)
from lpguide.errors import InputError, UsageError
from sim.scenario import SPEC, describe_defaults, validate
from tests.conftest import run_cli


def test_the_scenario_schema_is_the_pipelines_own():
    """Every pipeline setting is a scenario key with the pipeline's default, and the twin adds none."""
    schema = {f"pipeline.{e['key']}": e for e in pipeline_schema()}
    assert {k for k in SPEC if k.startswith("pipeline.")} == set(schema)
    sections = {k.split(".")[1] for k in schema if k.count(".") == 2}
    assert sections == {"icp", "sweep", "tracking", "tracker", "integrity", "error_model", "gate"}
    for key, e in schema.items():
        assert SPEC[key].default == e["default"], key
        assert key in describe_defaults()
    assert SPEC["pipeline.gate.recover_frames"].default == GateThresholds().recover_frames
    assert SPEC["pipeline.tracker.gate_chi2"].default == Local6DofConfig().gate_chi2


def test_a_scenario_sets_a_nested_setting():
    s = validate({"pipeline": {"gate": {"recover_frames": 3, "max_jump_deg": 2.5},
                               "tracker": {"window_frames": 6}, "registration": "thesis"}})
    cfg = PipelineConfig.from_dict(s["pipeline"])
    assert cfg.gate.recover_frames == 3 and cfg.gate.max_jump_deg == 2.5
    assert cfg.gate.min_fitness == GateThresholds().min_fitness  # the rest stay the defaults
    assert cfg.tracker.window_frames == 6 and cfg.registration == "thesis"
    assert PipelineConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("raw, needles", [
    ({"pipeline": {"gate": {"recover_frames": 0}}}, ["pipeline.gate.recover_frames", "0"]),
    ({"pipeline": {"gate": {"recover_frames": 2.5}}}, ["pipeline.gate.recover_frames"]),
    ({"pipeline": {"tracker": {"sigma_point_mm": "big"}}}, ["pipeline.tracker.sigma_point_mm"]),
    ({"pipeline": {"gate": {"bogus": 1}}}, ["pipeline.gate.bogus", "pipeline.gate.recover_frames"]),
    ({"pipeline": {"gate": 5}}, ["pipeline.gate"]),
    ({"pipeline": {"edge_method": "sobel"}}, ["pipeline.edge_method", "sobel"]),
])
def test_bad_scenario_settings_name_the_key(raw, needles):
    with pytest.raises(UsageError) as err:
        validate(raw)
    for n in needles:
        assert n in str(err.value), (n, str(err.value))


@pytest.mark.parametrize("d, needle", [
    ({"gate": {"bogus": 1}}, "pipeline.gate.bogus"),
    ({"gate": {"max_rmse_mm": -1}}, "pipeline.gate.max_rmse_mm"),
    ({"tracking": {"min_marker_tolerance_mm": 6.0}}, "min_marker_tolerance_mm"),
    ({"icp": []}, "pipeline.icp"),
    ({"local_optimisation": "7dof"}, "pipeline.local_optimisation"),
])
def test_bad_settings_are_usage_errors(d, needle):
    with pytest.raises(UsageError, match=needle.replace(".", r"\.")):
        PipelineConfig.from_dict(d)


def test_settings_file_and_overrides(tmp_path):
    bare = tmp_path / "bare.yaml"
    bare.write_text("registration: thesis\ngate:\n  recover_frames: 2\n")
    cfg = load_pipeline_config(bare, {"gate.max_jump_mm": 3.0, "edge_method": None})
    assert (cfg.registration, cfg.gate.recover_frames, cfg.gate.max_jump_mm) == ("thesis", 2, 3.0)
    assert cfg.edge_method == "dp"
    scen = tmp_path / "scenario.yaml"  # a scenario file: only its pipeline section is read
    scen.write_text("seed: 4\npipeline:\n  local_optimisation: in-plane\n")
    assert load_pipeline_config(scen).local_optimisation == "in-plane"
    assert load_pipeline_config(None, {"tracking.max_pose_offset_ms": 40.0}).tracking.max_pose_offset_ms == 40.0
    # keys dotted as `lpguide scenario defaults` prints them, in a scenario or a bare mapping
    (tmp_path / "dotted.yaml").write_text("seed: 1\npipeline.tracker.window_frames: 2\n"
                                          "pipeline:\n  tracker:\n    huber_mm: 2.0\n")
    cfg = load_pipeline_config(tmp_path / "dotted.yaml")
    assert (cfg.tracker.window_frames, cfg.tracker.huber_mm) == (2, 2.0)
    (tmp_path / "bare-dotted.yaml").write_text("gate.recover_frames: 4\ngate:\n  max_jump_mm: 2.5\n")
    cfg = load_pipeline_config(tmp_path / "bare-dotted.yaml")
    assert (cfg.gate.recover_frames, cfg.gate.max_jump_mm) == (4, 2.5)
    (tmp_path / "dotted-bad.yaml").write_text("pipeline.tracker.window: 2\n")
    with pytest.raises(UsageError, match=r"dotted-bad\.yaml: pipeline\.tracker\.window: unknown"):
        load_pipeline_config(tmp_path / "dotted-bad.yaml")
    (tmp_path / "dotted-leaf.yaml").write_text("registration: thesis\nregistration.x: 2\n")
    with pytest.raises(UsageError, match=r"dotted-leaf\.yaml: pipeline\.registration: expected a mapping"):
        load_pipeline_config(tmp_path / "dotted-leaf.yaml")
    with pytest.raises(InputError, match="no such settings file"):
        load_pipeline_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("gate: [1, 2\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_pipeline_config(tmp_path / "bad.yaml")
    (tmp_path / "unknown.yaml").write_text("gate:\n  recover: 2\n")
    with pytest.raises(UsageError, match=r"unknown\.yaml: pipeline\.gate\.recover"):
        load_pipeline_config(tmp_path / "unknown.yaml")


def test_process_config_errors_are_one_line(tmp_path):
    """A bad --config stops `lpguide process` before any work: exit 2, one line naming the key."""
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("tracker:\n  window_frames: 0\n")
    res = run_cli("process", str(tmp_path / "no-dataset"), "--mri", str(tmp_path), "--out",
                  str(tmp_path / "out"), "--config", str(cfg))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("lpguide: error:")
    assert "pipeline.tracker.window_frames" in res.stderr
    assert not (tmp_path / "out").exists()


def test_run_passes_the_scenarios_settings_to_the_pipeline(tmp_path, monkeypatch):
    """`lpguide run` hands the scenario's whole pipeline section to process (not just the methods)."""
    import lpguide.pipeline
    import sim.session
    from experiments.run import run_scenario

    seen = {}

    class Stop(Exception):
        pass

    def fake_process(dataset, mri, out, config, **kw):
        seen["config"] = config
        raise Stop

    monkeypatch.setattr(sim.session, "simulate_scenario", lambda s, out: {"total_s": 0.0})
    monkeypatch.setattr(lpguide.pipeline, "process", fake_process)
    s = validate({"pipeline": {"gate": {"recover_frames": 2}, "icp": {"max_corr_mm": 4.0}}})
    with pytest.raises(Stop):
        run_scenario(s, tmp_path / "run")
    assert seen["config"].gate.recover_frames == 2 and seen["config"].icp.max_corr_mm == 4.0
    assert not (tmp_path / "run").exists()
