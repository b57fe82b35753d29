"""The pipeline end to end on a simulated dataset, scored against the truth sidecar."""

import json

import pytest

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]


@pytest.fixture(scope="module")
def metrics(small_run):
    m, run = small_run
    assert json.loads((run / "metrics.json").read_text()) == m
    return {**m, "_out": run}


def test_metrics_keys(metrics):
    """metrics.json carries the documented keys with values."""
    for k in ["iou_before_mean", "iou_after_mean", "tre_mm_median", "tre_mm_p95", "tre_mm_per_target",
              "tre_mm_median_after_local", "rotation_error_deg", "translation_error_mm", "edge_error_mm_mean",
              "edge_recall", "edge_precision", "frame_ms_p50", "frame_ms_p95", "registration_s",
              "n_frames_dynamic", "n_frames_registration", "overlay_dice_mean", "needle_target_error_mm",
              "needle_bone_hits", "n_frames_withheld"]:
        assert metrics[k] is not None, k
    assert metrics["n_frames_dynamic"] == 8


def test_registration_lands_near_truth(metrics):
    """The registration from simulated ultrasound puts the interspinous targets within 1.5 mm of the truth."""
    assert metrics["registration_fitness"] > 0.6
    assert metrics["tre_mm_median"] < 1.5  # the project target for the default scenario


def test_local_optimisation_keeps_the_images_consistent(metrics):
    """The local step fits MRI edges to US edges, so the thesis' US-vs-MRI IoU does not drop."""
    assert metrics["iou_after_mean"] >= metrics["iou_before_mean"] - 0.01


def test_guidance_drawn_where_the_truth_puts_it(metrics):
    """The drawn safe region matches the one drawn with the true transform; no recommended path hits bone."""
    # measured: 0.81 on this small ssm-mean run (8 frames, 0.6 mm MRI); 0.975 on the default scenario
    assert metrics["overlay_dice_mean"] > 0.75
    assert metrics["needle_bone_hits"] == 0
    assert metrics["n_frames_withheld"] < metrics["n_frames_dynamic"]


def test_broken_registration_withholds_guidance(metrics, tmp_path, monkeypatch):
    """A registration broken on purpose (poor fit, wrong pose): no frame shows a region, each says why."""
    import dataclasses

    import cv2
    import numpy as np

    import lpguide.pipeline as pipeline
    from lpguide.geometry.transforms import from_axis_angle

    real_register = pipeline.register

    def broken(*a, **k):
        r = real_register(*a, **k)
        T = r.world_T_mri @ from_axis_angle([0, 0, 1], 15.0)
        return dataclasses.replace(r, world_T_mri=T, fitness=0.2, inlier_rmse_mm=6.0)

    monkeypatch.setattr(pipeline, "register", broken)
    run = metrics["_out"]
    pipeline.process(run / "dataset", run / "dataset" / "phantom", tmp_path / "res", show_progress=False)
    with np.load(tmp_path / "res" / "estimates.npz") as z:
        assert (z["status"] == "withheld").all()
        assert all("fitness" in r or "RMSE" in r or "registration" in r for r in z["reasons"])
        assert not np.unpackbits(z["drawn_mask"]).any()
    for png in (tmp_path / "res" / "overlay").glob("*.png"):
        img = cv2.imread(str(png)).astype(int)
        green = (img[..., 1] > img[..., 2] + 40) & (img[..., 1] > img[..., 0] + 40)
        red_banner = (img[:20, :, 2] > 150) & (img[:20, :, 1] < 80)
        assert not green.any() and red_banner.mean() > 0.5
