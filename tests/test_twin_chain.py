"""The twin feeds the real recorder; its frames and poses agree with its truth through the real chain."""

import json

import numpy as np
import pytest
import yaml

from lpguide.calibration import ProbeCalibration, pixels_to_world, world_T_image
from lpguide.dataset import open_dataset
from lpguide.geometry.transforms import apply
from lpguide.hardware.screen_layout import LOGIQ_E9, crop_bmode
from sim.scenario import validate
from sim.session import simulate_scenario
from tests.conftest import run_cli

pytestmark = pytest.mark.shared_data

SMALL = {"phantom": {"name": "ssm-mean"}, "protocol": {"dynamic_frames": 5, "landmark_captures": ["L2", "L3"]},
         "tracking": {"marker_noise_mm": 0.0}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("twin") / "ds"
    simulate_scenario(validate(SMALL), out, show_progress=False, with_mri=False)
    return out


def test_layout_and_no_truth_in_session(dataset):
    """The dataset has the conventions' layout; session.json holds no ground truth."""
    ds = open_dataset(dataset)
    assert len(ds) == len(list((dataset / "images").glob("*.png")))
    session = json.loads((dataset / "session.json").read_text())
    text = json.dumps(session)
    for secret in ("world_T_mri", "placement", "motion", "mri_T_probetip", "bone_mask"):
        assert secret not in text
    assert session["protocol"]["landmark_frames"].keys() == {"L2", "L3"}
    assert (dataset / "truth" / "frames.npz").is_file()


def test_truth_bone_points_through_the_pipeline_chain(dataset):
    """True bone pixels, mapped crop -> image -> probetip -> world from poses.csv markers, land on the true surface."""
    ds = open_dataset(dataset)
    truth = np.load(dataset / "truth" / "frames.npz")
    meta = json.loads((dataset / "truth" / "truth.json").read_text())
    su_sim, sv_sim = meta["bmode_pixel_spacing_mm"]
    calib = ProbeCalibration.from_dict(ds.session["calibration"])
    spacing = calib.pixel_spacing_mm
    errors = []
    for i in range(len(ds)):
        v = truth["bone_surface_px"][i]
        u = np.flatnonzero(np.isfinite(v))
        if len(u) == 0:
            continue
        x = u * su_sim - calib.field_width_mm / 2
        y = v[u] * sv_sim
        uv_crop = np.stack([(x + calib.field_width_mm / 2) / spacing[0], y / spacing[1]], 1)
        est = pixels_to_world(uv_crop, world_T_image(ds.positions_mm[i], calib), spacing)
        pts_probe = np.stack([x, y, np.zeros_like(x)], 1)
        true = apply(truth["world_T_mri"][i] @ truth["mri_T_probetip"][i], pts_probe)
        errors.append(np.linalg.norm(est - true, axis=1))
    err = np.concatenate(errors)
    assert err.max() < 1e-3  # mm, zero marker noise


def test_shadow_starts_where_truth_says(dataset):
    """In the cropped screen image the acoustic shadow starts just below the true bone surface (crop and axes agree)."""
    ds = open_dataset(dataset)
    truth = np.load(dataset / "truth" / "frames.npz")
    meta = json.loads((dataset / "truth" / "truth.json").read_text())
    su_sim, sv_sim = meta["bmode_pixel_spacing_mm"]
    layout = LOGIQ_E9[ds.session["settings"]["depth_in"]]
    su, sv = layout.scale_mm_per_px
    win = int(round(3.0 / sv))  # 3 mm windows above and below
    errs = []
    for i in range(len(ds)):
        img = crop_bmode(ds.load_image(i), layout).astype(float)
        v = truth["bone_surface_px"][i]
        for u in np.flatnonzero(np.isfinite(v))[::8]:
            c = int(round((u + 0.5) * su_sim / su))
            col = img[:, max(c - 2, 0) : c + 3].mean(axis=1)
            cs = np.concatenate([[0.0], np.cumsum(col)])
            r = np.arange(win, len(col) - win)
            above = (cs[r] - cs[r - win]) / win
            below = (cs[r + win] - cs[r]) / win
            onset = r[np.argmax(above - below)]  # strongest bright-to-dark step
            errs.append(onset * sv - v[u] * sv_sim)  # signed: + = below the surface
    errs = np.asarray(errs)
    print(f"shadow onset - true surface: median {np.median(errs):.2f} mm, "
          f"within 2 mm: {np.mean(np.abs(errs) < 2):.0%}")
    assert len(errs) > 20
    # the bright-to-dark step sits at the bottom of the bone echo: a pulse length below the surface
    assert 0.0 <= np.median(errs) < 1.5
    assert np.mean(np.abs(errs) < 2.0) > 0.75


def test_cli_simulate_inspect_export(tmp_path):
    """lpguide simulate, inspect and export-plus run as a user would run them."""
    scen = tmp_path / "s.yaml"
    scen.write_text(yaml.safe_dump({**SMALL, "protocol": {"dynamic_frames": 3, "registration_sweep": False}}))
    ds = tmp_path / "ds"
    res = run_cli("simulate", str(scen), "--out", str(ds), "--no-mri")
    assert res.returncode == 0, res.stderr
    res = run_cli("inspect", str(ds))
    assert res.returncode == 0 and "frames" in res.stdout and "3" in res.stdout
    res = run_cli("export-plus", str(ds), "--out", str(tmp_path / "ds.igs.mha"))
    assert res.returncode == 0, res.stderr
    from lpguide.plus.sequence import read_plus_sequence

    seq = read_plus_sequence(tmp_path / "ds.igs.mha")
    assert seq.images.shape[0] == 3 and "ImageToTracker" in seq.transforms


def test_cli_record_sim(tmp_path):
    """lpguide record pairs the twin's screen grabber with its Vicon."""
    scen = tmp_path / "s.yaml"
    scen.write_text(yaml.safe_dump({**SMALL, "protocol": {"dynamic_frames": 3, "registration_sweep": False}}))
    out = tmp_path / "rec"
    res = run_cli("record", "--frames", f"sim:{scen}", "--poses", f"sim:{scen}", "--out", str(out),
                  "--pairing", "interpolate")
    assert res.returncode == 0, res.stderr
    ds = open_dataset(out)
    assert len(ds) == 3 and np.isfinite(ds.positions_mm).all()
    assert ds.session["calibration"]["image_size_px"] == list(LOGIQ_E9[5].image_rect_px[2:])
