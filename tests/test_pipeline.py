"""The pipeline end to end on a simulated dataset, scored against the truth sidecar."""

import json

import pytest
import yaml

from lpguide_cli.main import run_scenario

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]


@pytest.fixture(scope="module")
def metrics(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    scen = out / "s.yaml"
    scen.write_text(yaml.safe_dump({"phantom": {"name": "ssm-mean"},
                                    "protocol": {"dynamic_frames": 8, "landmark_captures": ["L2", "L3", "L4"]},
                                    "mri": {"voxel_mm": [0.6, 0.6, 1.0]}}))
    m = run_scenario(scen, out / "r")
    assert json.loads((out / "r" / "metrics.json").read_text()) == m
    return m


def test_metrics_keys(metrics):
    """metrics.json carries the documented keys with values."""
    for k in ["iou_before_mean", "iou_after_mean", "tre_mm_median", "tre_mm_p95", "tre_mm_per_target",
              "tre_mm_median_after_local", "rotation_error_deg", "translation_error_mm", "edge_error_mm_mean",
              "edge_recall", "edge_precision", "frame_ms_p50", "frame_ms_p95", "registration_s",
              "n_frames_dynamic", "n_frames_registration"]:
        assert metrics[k] is not None, k
    assert metrics["n_frames_dynamic"] == 8


def test_registration_lands_near_truth(metrics):
    """The registration from simulated ultrasound puts the interspinous targets within 1.5 mm of the truth."""
    assert metrics["registration_fitness"] > 0.6
    assert metrics["tre_mm_median"] < 1.5  # the project target for the default scenario


def test_local_optimisation_keeps_the_images_consistent(metrics):
    """The local step fits MRI edges to US edges, so the thesis' US-vs-MRI IoU does not drop."""
    assert metrics["iou_after_mean"] >= metrics["iou_before_mean"] - 0.01
