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
              "needle_bone_hits", "n_frames_withheld", "mri_surface_assd_mm", "mri_surface_p95_mm"]:
        assert metrics[k] is not None, k
    assert metrics["n_frames_dynamic"] == 8
    assert metrics["mri_surface_assd_mm"] < 0.3  # the ideal MRI segments to sub-voxel accuracy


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


def test_each_level_is_drawn_only_within_its_own_bound(metrics):
    """Every level has its own predicted bound; a shown frame draws a level only when that bound is
    within the margin, a withheld frame draws none, and the frame's bound is its nearest level's."""
    import numpy as np

    from lpguide.config import load_pipeline_config

    run = metrics["_out"]
    limit = load_pipeline_config(run / "scenario.yaml").gate.max_predicted_error_mm
    with np.load(run / "results" / "estimates.npz") as z:
        est = {k: z[k] for k in z.files if k != "drawn_mask"}
    bounds, drawn, shown = est["level_bound_mm"], est["level_drawn"], est["status"] == "valid"
    assert bounds.shape == drawn.shape == (len(shown), len(est["levels"]))
    assert not drawn[~shown].any()
    assert np.all(bounds[drawn] <= limit)
    assert np.array_equal(drawn[shown], bounds[shown] <= limit)
    frame = est["check_predicted_error_mm"]
    ok = np.isfinite(frame)
    assert np.all(np.any(np.isclose(bounds[ok], frame[ok, None]), axis=1))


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
    # without the correction by a better hypothesis (which would refit it: tested below)
    cfg = pipeline.PipelineConfig.from_dict({"integrity": {"take_better_alternative": False}})
    pipeline.process(run / "dataset", run / "dataset" / "phantom", tmp_path / "res", cfg, show_progress=False)
    with np.load(tmp_path / "res" / "estimates.npz") as z:
        assert (z["status"] == "withheld").all()
        assert all("fitness" in r or "RMSE" in r or "registration" in r for r in z["reasons"])
        assert not np.unpackbits(z["drawn_mask"]).any()
    for png in (tmp_path / "res" / "overlay").glob("*.png"):
        img = cv2.imread(str(png)).astype(int)
        green = (img[..., 1] > img[..., 2] + 40) & (img[..., 1] > img[..., 0] + 40)
        red_banner = (img[:20, :, 2] > 150) & (img[:20, :, 1] < 80)
        assert not green.any() and red_banner.mean() > 0.5


def _wrong_registration(kind: str, targets):
    """A motion (mri frame) that makes the registration wrong in one way, about the targets."""
    import numpy as np

    from lpguide.geometry.transforms import from_axis_angle, make_transform

    P = np.array(list(targets.values()))
    c = P.mean(0)
    about = lambda R: make_transform(t=c) @ R @ make_transform(t=-c)  # noqa: E731
    if kind == "flip":
        return about(from_axis_angle([0, 0, 1], 180.0))
    if kind == "roll":
        return about(from_axis_angle([0, 0, 1], 15.0))
    if kind == "shift":
        return make_transform(t=[0, 0, float(np.median(np.abs(np.diff(P[:, 2]))))])
    raise ValueError(kind)


@pytest.fixture(scope="module")
def wrong_runs(metrics, tmp_path_factory):
    """The small run processed again with its registration made wrong (flip, 15 deg roll,
    one-level shift) but its fitness and RMSE kept, with and without the correction by a better
    hypothesis: ``(kind, take_better) -> (results folder, the unperturbed registration)``."""
    import dataclasses

    import lpguide.pipeline as pipeline
    from lpguide.config import PipelineConfig
    from lpguide.landmarks import Landmarks

    run = metrics["_out"]
    lm = Landmarks.load(run / "dataset" / "phantom" / "landmarks.json")
    real_register = pipeline.register
    out, original = {}, {}
    mp = pytest.MonkeyPatch()
    try:
        for kind in ("flip", "roll", "shift"):
            M = _wrong_registration(kind, lm.interspinous_targets)

            def wrong(*a, _M=M, **k):
                r = real_register(*a, **k)
                original["T"] = r.world_T_mri
                return dataclasses.replace(r, world_T_mri=r.world_T_mri @ _M)

            mp.setattr(pipeline, "register", wrong)
            for take in (False, True):
                res = tmp_path_factory.mktemp(f"wrong-{kind}") / "res"
                cfg = PipelineConfig.from_dict({"integrity": {"take_better_alternative": take},
                                                "gate": {"max_predicted_error_mm": 3.0}})  # as the small run
                pipeline.process(run / "dataset", run / "dataset" / "phantom", res, cfg, show_progress=False)
                out[kind, take] = res, original["T"]
    finally:
        mp.undo()
    return out, lm


@pytest.mark.parametrize("kind", ["flip", "roll", "shift"])
def test_a_wrong_registration_that_fits_well_is_never_shown(wrong_runs, kind):
    """Each wrong answer keeps the real registration's fitness and RMSE, so the fit-based gate
    alone would show it: the integrity checks must withhold every frame, and say which check."""
    import numpy as np

    res, _ = wrong_runs[0][kind, False]
    reg = json.loads((res / "registration.json").read_text())
    assert reg["fitness"] > 0.6  # the fit says good
    assert not reg["integrity"]["ok"] and reg["integrity"]["corrected"] is None
    with np.load(res / "estimates.npz") as z:
        assert (z["status"] == "withheld").all()
        words = {"flip": "implausible", "roll": "roll", "shift": "shift"}[kind]
        assert all(words in r for r in z["reasons"]), set(z["reasons"])
        assert not np.unpackbits(z["drawn_mask"]).any()


@pytest.mark.parametrize("kind", ["flip", "roll", "shift"])
def test_a_clearly_better_hypothesis_is_taken_and_verified(wrong_runs, kind):
    """With the correction on (the default), the hypothesis that undoes the error is taken: the
    registration comes back to within 1 mm of the unperturbed one at every target, passes the
    checks again, and guidance is shown."""
    import numpy as np

    from lpguide.geometry.transforms import apply

    (res, T_orig), lm = wrong_runs[0][kind, True], wrong_runs[1]
    reg = json.loads((res / "registration.json").read_text())
    assert reg["integrity"]["ok"] and reg["integrity"]["corrected"]["ok"], reg["integrity"]
    P = np.array(list(lm.interspinous_targets.values()))
    moved = np.linalg.norm(apply(np.array(reg["world_T_mri"]), P) - apply(T_orig, P), axis=1)
    assert moved.max() < 1.0, moved
    with np.load(res / "estimates.npz") as z:
        assert (z["status"] == "valid").any()


def test_the_planning_folder_is_what_a_clinician_has_and_the_truth_is_never_read(metrics, tmp_path):
    """``phantom/`` holds the MRI series and the landmarks only (the true meshes, the phantom's
    parameters and the MRI's generation record are in ``truth/phantom/``), and a copy of the
    dataset without ``truth/`` processes to the same registration, estimates and overlays
    (the frames shown, withheld and why)."""
    import shutil

    import numpy as np

    import lpguide.pipeline as pipeline
    from lpguide.config import load_pipeline_config

    run = metrics["_out"]
    ds = run / "dataset"
    assert sorted(p.name for p in (ds / "phantom").iterdir()) == ["landmarks.json", "mri"]
    assert {"bone.stl", "bones", "skin.stl", "phantom.json", "mri.json", "landmarks.json"} <= {
        p.name for p in (ds / "truth" / "phantom").iterdir()}
    copy = tmp_path / "dataset"
    shutil.copytree(ds, copy, ignore=shutil.ignore_patterns("truth"))
    assert not (copy / "truth").exists()
    cfg = load_pipeline_config(run / "scenario.yaml")
    pipeline.process(copy, copy / "phantom", tmp_path / "res", cfg, show_progress=False)
    a = json.loads((run / "results" / "registration.json").read_text())
    b = json.loads((tmp_path / "res" / "registration.json").read_text())
    # the same up to the order of multithreaded sums (1e-15 mm)
    assert np.allclose(a["world_T_mri"], b["world_T_mri"], rtol=0, atol=1e-9)
    with np.load(run / "results" / "estimates.npz") as za, np.load(tmp_path / "res" / "estimates.npz") as zb:
        assert set(za.files) == set(zb.files)
        for k in za.files:
            if k.endswith("_ms") or "_ms_" in k:  # timings
                continue
            if za[k].dtype.kind in "fc":
                assert np.allclose(za[k], zb[k], rtol=1e-9, atol=1e-9, equal_nan=True), k
            else:
                assert np.array_equal(za[k], zb[k]), k
    overlays = sorted((run / "results" / "overlay").glob("*.png"))
    assert overlays and all((tmp_path / "res" / "overlay" / p.name).read_bytes() == p.read_bytes()
                            for p in overlays)
