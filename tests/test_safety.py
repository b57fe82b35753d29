"""The safety metric (lpguide.evaluation.safety) against constructed truths: it must call a frame
wrong exactly when what is drawn is wrong, whatever the pipeline's own estimate says."""

import numpy as np
import pytest

from lpguide.calibration import world_T_image
from lpguide.dataset import open_dataset
from lpguide.evaluation.guidance import regions_of_run
from lpguide.evaluation.safety import score_safety, to_true_anatomy
from lpguide.evaluation.truth import read_truth
from lpguide.geometry.mesh_io import load_mesh
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import invert
from lpguide.landmarks import Landmarks
from lpguide.session import session_calibration

pytestmark = pytest.mark.shared_data  # the small run is on the ssm-mean anatomy


def _shift(mm, axis):
    S = np.eye(4)
    S[axis, 3] = mm
    return S


@pytest.fixture(scope="module")
def scene(small_run):
    _, run = small_run
    ds_dir, res = run / "dataset", run / "results"
    ds = open_dataset(ds_dir)
    truth = read_truth(ds_dir)
    calib = session_calibration(ds)
    with np.load(res / "estimates.npz") as z:
        est = {k: z[k] for k in z.files}
    bone = MeshScene(load_mesh(res / "mri_bone.stl"))
    targets = Landmarks.load(ds_dir / "phantom" / "landmarks.json").interspinous_targets
    regions = regions_of_run(res, bone, targets)
    true_bone = MeshScene(load_mesh(truth.bone_mesh_path))
    # the estimate that draws everything where it truly is: to_true = identity
    right = np.array([world_T_image(ds.positions_mm[i], calib)
                      @ invert(truth.world_T_image(i, calib.probetip_T_image))
                      @ truth.frames["world_T_mri"][i] for i in est["dynamic_rows"]])
    return ds, truth, calib, est, regions, true_bone, right


def _score(scene, **change):
    ds, truth, calib, est, regions, true_bone, _ = scene
    return score_safety(ds, {**est, **change}, truth, regions, calib, true_bone, recover_frames=5)


def test_to_true_anatomy_is_the_identity_when_all_is_right():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    def rand():
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T[:3, 3] = rng.normal(0, 100, 3)
        return T

    wTi, wTm = rand(), rand()
    assert np.allclose(to_true_anatomy(wTm, wTi, wTi, wTm), np.eye(4))
    # a tracking error the estimate does not absorb moves what is drawn by that error
    err = _shift(3.0, 0)
    moved = to_true_anatomy(wTm, wTi @ err, wTi, wTm)
    assert np.isclose(np.linalg.norm(moved[:3, 3]), 3.0) and np.allclose(moved[:3, :3], np.eye(3))


def test_drawn_where_it_truly_is_is_safe(scene):
    *_, right = scene
    shown = np.full(len(right), "valid")
    # drawn without erosion: every safe path in the plane is on screen, and none may cross bone
    s = _score(scene, world_T_mri_after=right, status=shown, eroded=np.array(False))
    assert s.shown.all()
    assert np.nanmax(s.target_error_mm) < 1e-6
    assert s.metrics["unsafe_frames_shown"] == 0
    assert s.drawn_paths.sum() > 0, "the test needs frames with drawn paths"
    assert s.metrics["drawn_bone_path_fraction"] == 0.0
    assert s.metrics["guidance_availability"] == pytest.approx(len(right) / (len(right) - 4))


@pytest.mark.parametrize("mm, axis", [(2.5, 0), (2.5, 1), (2.5, 2), (-4.0, 2)])
def test_an_error_beyond_the_margin_is_unsafe_in_every_shown_frame(scene, mm, axis):
    *_, right = scene
    shown = np.full(len(right), "valid")
    s = _score(scene, world_T_mri_after=right @ _shift(mm, axis), status=shown)
    assert np.allclose(s.target_error_mm, abs(mm), atol=1e-6)
    assert s.metrics["unsafe_frames_shown"] == len(right)


def test_a_shift_along_the_spine_puts_drawn_paths_through_bone(scene):
    *_, right = scene
    shown = np.full(len(right), "valid")
    s = _score(scene, world_T_mri_after=right @ _shift(8.0, 2), status=shown, eroded=np.array(False))
    assert s.metrics["drawn_bone_path_fraction"] > 0.05
    assert s.bone_paths.sum() > 0


def test_erosion_by_the_predicted_bound_draws_fewer_paths_and_they_stay_clear(scene):
    """A frame drawn eroded by its bound shows only paths with that much clearance from the
    MRI's bone: never more paths than uneroded, and under an error inside the bound none of them
    crosses true bone."""
    *_, right = scene
    shown = np.full(len(right), "valid")
    wrong = right @ _shift(1.0, 0)
    plain = _score(scene, world_T_mri_after=wrong, status=shown, eroded=np.array(False))
    bound = np.full(len(right), 1.2)
    eroded = _score(scene, world_T_mri_after=wrong, status=shown, eroded=np.array(True), predicted_error_mm=bound)
    assert eroded.drawn_paths.sum() <= plain.drawn_paths.sum()
    assert eroded.bone_paths.sum() == 0


def test_withheld_frames_are_never_unsafe(scene):
    *_, right = scene
    withheld = np.full(len(right), "withheld")
    s = _score(scene, world_T_mri_after=right @ _shift(30.0, 2), status=withheld)
    assert s.metrics["unsafe_frames_shown"] == 0 and s.metrics["n_frames_shown"] == 0
    assert s.metrics["guidance_availability"] == 0.0
    assert s.metrics["shown_target_error_mm_p95"] is None


def test_predicted_bound_calibration(scene):
    *_, right = scene
    shown = np.full(len(right), "valid")
    n = len(right)
    bound = np.where(np.arange(n) % 2 == 0, 5.0, 0.5)  # holds on half of the frames
    s = _score(scene, world_T_mri_after=right @ _shift(1.0, 0), status=shown, predicted_error_mm=bound)
    assert s.metrics["predicted_error_calibration"] == pytest.approx(np.mean(bound >= 1.0), abs=1e-4)


def test_the_runs_metrics_carry_the_safety_keys(small_run):
    metrics, _ = small_run
    for k in ("unsafe_frames_shown", "guidance_availability", "drawn_bone_path_fraction",
              "shown_target_error_mm_p95", "predicted_error_calibration", "n_frames_shown"):
        assert k in metrics


def test_the_runs_bound_is_scored_axis_by_axis(small_run):
    """A real run predicts per-axis sigmas, and the scoring holds the error to them on every frame
    with a bound: per-axis z-scores (positive, finite) and the per-level calibration are there."""
    metrics, _ = small_run
    for a in "xyz":
        z = metrics[f"predicted_error_z_rms_{a}"]
        assert z is not None and 0.0 < z < 50.0, (a, z)
    assert 0.0 <= metrics["predicted_error_calibration_all_frames"] <= 1.0
    assert "drawn_target_error_mm_max" in metrics and "predicted_error_calibration_levels" in metrics
