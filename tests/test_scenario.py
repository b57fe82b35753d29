"""Scenario files: defaults in one place, every file valid, bad keys named with exit code 2."""

from pathlib import Path

import pytest
import yaml

from lpguide.errors import UsageError
from lpguide.paths import SCENARIOS_DIR
from sim.scenario import defaults, load_scenario, render_yaml, validate


def test_default_file_is_the_defaults():
    """scenarios/default.yaml spells out exactly the documented defaults."""
    assert load_scenario(SCENARIOS_DIR / "default.yaml") == defaults()
    assert (SCENARIOS_DIR / "default.yaml").read_text() == render_yaml()


@pytest.mark.parametrize("path", sorted(SCENARIOS_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_scenario_is_valid(path):
    """Every scenario in scenarios/ loads."""
    load_scenario(path)


@pytest.mark.parametrize("raw, needle", [
    ({"ultrasound": {"gainn": 60}}, "unknown key 'ultrasound.gainn'"),
    ({"bogus": 1}, "unknown key 'bogus'"),
    ({"ultrasound": {"gain": 140}}, "ultrasound.gain = 140: out of range"),
    ({"ultrasound": {"depth_in": 7}}, "ultrasound.depth_in = 7: not allowed"),
    ({"tracking": {"rate_hz": "fast"}}, "tracking.rate_hz = 'fast': wrong type"),
    ({"protocol": {"registration_sweep": 1}}, "protocol.registration_sweep = 1: wrong type"),
    ({"mri": {"voxel_mm": [0.3, 0.3]}}, "mri.voxel_mm"),
    ({"tracking": 3}, "tracking = 3"),
    ({"capture": {"jpeg_quality": 101}}, "capture.jpeg_quality = 101: out of range"),
    ({"capture": {"source_lines": 100}}, "capture.source_lines = 100: a video output has 240 lines"),
])
def test_invalid_scenarios_name_the_key(raw, needle):
    """Unknown keys, wrong types and out-of-range values raise UsageError (exit 2) naming the key."""
    with pytest.raises(UsageError) as err:
        validate(raw, "s.yaml")
    assert needle in str(err.value) and err.value.exit_code == 2
    assert "\n" not in str(err.value)


def test_partial_file_takes_defaults(tmp_path):
    """A file with one key differs from the defaults in that key only."""
    p = Path(tmp_path) / "s.yaml"
    p.write_text(yaml.safe_dump({"tracking": {"marker_noise_mm": 0.5}}))
    s = load_scenario(p)
    d = defaults()
    d["tracking"]["marker_noise_mm"] = 0.5
    assert s == d


def test_defaults_have_one_source():
    """The default scenario builds exactly the simulator, tracker and MRI that the parameter
    classes build by default: a simulator made directly (benchmarks, tests) is the demo's."""
    from sim.mri_params import MRIParams
    from sim.scenario import defaults
    from sim.session import ultrasound_params_from_scenario
    from sim.tracking import TrackingParams, tracking_params_from_scenario
    from sim.ultrasound import UltrasoundParams

    s = defaults()
    assert ultrasound_params_from_scenario(s, 7) == UltrasoundParams(seed=7)
    assert tracking_params_from_scenario(s, seed=7) == TrackingParams(seed=7)
    m = MRIParams()
    assert (tuple(s["mri"]["voxel_mm"]), s["mri"]["noise_sigma"], s["mri"]["bias_field"]) == \
        (m.voxel_mm, m.noise_sigma, m.bias_field)


def test_calibration_error_is_seeded_and_turns_about_the_probe_face():
    """tracking.calibration_error_*: 0 is no error; the error's rotation keeps the probe face
    where it is, and its spread over seeds is the stated sigma."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from lpguide.geometry.transforms import apply
    from sim.session import calibration_error

    none = {"tracking": {"calibration_error_mm": 0.0, "calibration_error_deg": 0.0}}
    assert np.allclose(calibration_error(none, 3), np.eye(4))
    rot = {"tracking": {"calibration_error_mm": 0.0, "calibration_error_deg": 1.0}}
    face = np.array([[26.5, 0.0, 0.0]])
    assert np.allclose(apply(calibration_error(rot, 3), face), face)
    assert np.allclose(calibration_error(rot, 3), calibration_error(rot, 3))
    degs = np.array([np.degrees(Rotation.from_matrix(calibration_error(rot, s)[:3, :3]).as_rotvec())
                     for s in range(400)])
    assert degs.std() == pytest.approx(1.0, rel=0.1)
    move = {"tracking": {"calibration_error_mm": 0.5, "calibration_error_deg": 0.0}}
    t = np.array([calibration_error(move, s)[:3, 3] for s in range(400)])
    assert t.std() == pytest.approx(0.5, rel=0.1)
