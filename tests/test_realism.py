"""The realism statistics (sim/ultrasound/realism.py) on images whose answer is known, and on the
real PLUS recordings the twin is compared with (experiments/bench/realism.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from sim.ultrasound.realism import (
    GRID_MM,
    STATISTICS,
    autocorrelation_half_width_mm,
    echo_fwhm_mm,
    frame_statistics,
    target_range,
    to_grid,
)


def test_to_grid_keeps_the_top_45_mm_in_square_pixels():
    fine = np.zeros((800, 400), np.uint8)  # 0.075 mm axial, 0.1 mm lateral: 60 x 40 mm
    g = to_grid(fine, (0.1, 0.075))
    assert g.shape == (300, 267)  # 45 mm / 0.15, 40 mm / 0.15
    coarse = np.full((300, 100), 7, np.uint8)  # 0.2 x 0.2 mm: 60 x 20 mm, interpolated up
    g = to_grid(coarse, (0.2, 0.2))
    assert g.shape == (300, 133) and np.allclose(g, 7)


@pytest.mark.parametrize("sigma_px", [(2.0, 4.0), (3.0, 1.5)])
def test_speckle_half_width_of_filtered_noise(sigma_px):
    """White noise smoothed by a Gaussian of sigma s has the autocorrelation of a Gaussian of
    sigma s * sqrt(2): its half-width at half maximum is s * sqrt(2) * sqrt(2 ln 2)."""
    rng = np.random.default_rng(3)
    patch = gaussian_filter(rng.standard_normal((600, 600)), sigma_px)
    for axis, s in enumerate(sigma_px):
        expect = s * np.sqrt(2.0) * np.sqrt(2.0 * np.log(2.0)) * GRID_MM
        assert autocorrelation_half_width_mm(patch, axis) == pytest.approx(expect, rel=0.08)
    assert np.isnan(autocorrelation_half_width_mm(np.ones((20, 20)), 0))


def test_echo_fwhm_of_a_gaussian_echo_over_a_floor():
    rows = np.arange(200, dtype=float)
    profile = 20.0 + 180.0 * np.exp(-0.5 * ((rows - 100.0) / 4.0) ** 2)
    assert echo_fwhm_mm(profile, 101) == pytest.approx(2.0 * np.sqrt(2.0 * np.log(2.0)) * 4.0 * GRID_MM, rel=0.02)
    # an echo that does not fall to half inside the window has no width
    assert np.isnan(echo_fwhm_mm(np.full(200, 50.0), 100))


def test_frame_statistics_of_a_bone_echo_over_a_shadow():
    """A flat bone echo at 20 mm over a shadow, speckle-free tissue falling 1 gray level per
    mm: the depth slope is -10 / 255 * 60 dB/cm, the echo is where it was put, the shadow darker
    than the tissue."""
    depth_mm = np.arange(300) * GRID_MM
    col = 120.0 - depth_mm  # 1 gray level per mm
    img = np.repeat(col[:, None], 200, axis=1)
    r = int(round(20.0 / GRID_MM))
    img[r - 3 : r + 4] = 240.0
    img[r + 4 :] = 5.0
    s = frame_statistics(img, 60.0)
    assert set(s) == set(STATISTICS)
    assert s["bone_columns_fraction"] > 0.9
    assert s["echo_to_tissue_db"] > 20.0 and s["shadow_to_tissue_db"] < -20.0
    assert 0.7 < s["bone_echo_fwhm_mm"] < 1.4  # 7 rows of 0.15 mm, smoothed edges
    flat = frame_statistics(np.repeat(col[:, None], 200, axis=1), 60.0)
    assert flat["depth_slope_db_per_cm"] == pytest.approx(-10.0 / 255.0 * 60.0, rel=1e-6)
    assert np.isnan(flat["bone_echo_fwhm_mm"]) and flat["bone_columns_fraction"] == 0.0


def test_target_range_moves_each_end_out_by_15_percent():
    assert target_range([2.0, 10.0]) == pytest.approx((1.7, 11.5))
    assert target_range([-23.0, -7.0]) == pytest.approx((-26.45, -5.95))


@pytest.mark.shared_data
def test_the_real_recordings_are_read_with_their_calibrated_spacing():
    from experiments.bench.realism import REAL_RECORDINGS, real_recording
    from sim.ultrasound.realism import recording_statistics

    spacing = {"SpinePhantomFreehand": (0.0854, 0.0790), "BoneUltrasound_L14": (0.0854, 0.0854)}
    for name in REAL_RECORDINGS:
        rec = real_recording(name)
        assert len(rec.frames) == 21 and np.allclose(rec.spacing_mm, spacing[name], atol=5e-4)
        assert rec.frames[0].min() >= 0 and (rec.frames[0] > 0).mean() > 0.9  # the B-mode region only
        stats = recording_statistics(rec.grid()[::5], rec.dynamic_range_db)
        assert all(np.isfinite(v) for v in stats.values()), stats


def test_the_realism_table_says_where_each_twin_lies():
    from experiments.bench.realism import markdown_table, realism_table

    real = {"A": dict.fromkeys(STATISTICS, 10.0), "B": dict.fromkeys(STATISTICS, 20.0)}
    twin = dict.fromkeys(STATISTICS, 22.0)
    twin["gray_p50"] = 40.0
    twin["speckle_snr"] = float("nan")
    rows = {r["statistic"]: r for r in realism_table({"ideal": twin, "fit": dict.fromkeys(STATISTICS, 15.0)}, real)}
    assert rows["gray_p10"]["target"] == pytest.approx([8.5, 23.0]) and rows["gray_p10"]["inside"]["ideal"]
    assert not rows["gray_p50"]["inside"]["ideal"] and not rows["speckle_snr"]["inside"]["ideal"]
    assert all(r["inside"]["fit"] for r in rows.values())
    md = markdown_table(list(rows.values()))
    assert "| statistic | unit | twin, ideal | twin, fit | A | B | target |" in md
    assert "| `gray_p50` | 0-255 | **40.00** | 15.00 | 10.00 | 20.00 | 8.50 .. 23.00 |" in md
    assert md.count("\n") == len(STATISTICS) + 1


# -- appearances -----------------------------------------------------------------------------------

def test_the_fitted_appearance_is_valid_and_says_where_it_came_from():
    import json

    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import (
        APPEARANCE_DIR,
        BOUNDS,
        appearance_names,
        appearance_overrides,
    )

    assert appearance_names()[0] == "ideal" and "plus-fit" in appearance_names()
    assert appearance_overrides("ideal") == {}
    over = appearance_overrides("plus-fit")
    assert set(over) <= set(BOUNDS) and all(BOUNDS[k][0] <= v <= BOUNDS[k][1] for k, v in over.items())
    UltrasoundParams(**over)  # a valid scanner
    doc = json.loads((APPEARANCE_DIR / "plus-fit.json").read_text())
    assert doc["loss_after"] < doc["loss_before"] and doc["command"].startswith("python -m experiments.fit_appearance")
    assert set(doc["fitted_to"]) == {"SpinePhantomFreehand", "BoneUltrasound_L14"}
    # on the fit's own frames more statistics lie in the real range than before, and the loss
    # fell five-fold (which ones stay out is in the README)
    def inside(stats: dict) -> int:
        return sum(target_range([r[k] for r in doc["statistics_real"].values()])[0] <= stats[k]
                   <= target_range([r[k] for r in doc["statistics_real"].values()])[1] for k in STATISTICS)

    assert set(doc["statistics_after"]) == set(STATISTICS)
    assert inside(doc["statistics_after"]) > inside(doc["statistics_before"])
    assert doc["loss_after"] < 0.2 * doc["loss_before"]
    with pytest.raises(ValueError, match="unknown ultrasound appearance 'nope'"):
        appearance_overrides("nope")


def test_an_appearance_file_may_only_set_appearance_settings(tmp_path, monkeypatch):
    import sim.ultrasound.appearance as A

    monkeypatch.setattr(A, "APPEARANCE_DIR", tmp_path)
    (tmp_path / "odd.json").write_text('{"params": {"white_level_db": 40, "depth_in": 6}}')
    assert A.appearance_names() == ("ideal", "odd")
    with pytest.raises(ValueError, match=r"params \['depth_in'\] are not appearance settings"):
        A.appearance_overrides("odd")


def test_the_loss_is_zero_outside_nothing_and_the_fit_finds_a_known_optimum():
    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import appearance_loss, fit_appearance

    real = {"A": dict.fromkeys(STATISTICS, 10.0), "B": dict.fromkeys(STATISTICS, 20.0)}
    lo, hi = target_range([10.0, 20.0])
    mid, width = 0.5 * (lo + hi), hi - lo
    assert appearance_loss(dict.fromkeys(STATISTICS, mid), real) == pytest.approx(0.0)
    inside = appearance_loss(dict.fromkeys(STATISTICS, hi - 0.01), real)
    assert 0.0 < inside < 0.03 * len(STATISTICS)  # only the pull to the middle
    assert appearance_loss(dict.fromkeys(STATISTICS, hi + width), real) > len(STATISTICS)
    assert appearance_loss(dict.fromkeys(STATISTICS, float("nan")), real) == pytest.approx(len(STATISTICS))

    # statistics that sit at the middle when the white level is 50 dB, whatever else
    def statistics_of(p: UltrasoundParams) -> dict:
        return dict.fromkeys(STATISTICS, mid + (p.white_level_db - 50.0) * width / 10.0)

    fit = fit_appearance(statistics_of, UltrasoundParams(), real, max_evaluations=400)
    assert fit.params["white_level_db"] == pytest.approx(50.0, abs=0.1)
    assert fit.loss_after < 1e-3 < fit.loss_before


def test_a_scenario_picks_an_appearance():
    from lpguide.errors import UsageError
    from sim.scenario import validate
    from sim.session import ultrasound_params_from_scenario
    from sim.ultrasound.appearance import appearance_overrides

    s = validate({"ultrasound": {"appearance": "plus-fit"}}, "s.yaml")
    p = ultrasound_params_from_scenario(s, seed=0)
    assert all(getattr(p, k) == v for k, v in appearance_overrides("plus-fit").items())
    assert ultrasound_params_from_scenario(validate({}, "s.yaml"), seed=0).white_level_db == 34.0
    with pytest.raises(UsageError, match="ultrasound.appearance = 'x'"):
        validate({"ultrasound": {"appearance": "x"}}, "s.yaml")
