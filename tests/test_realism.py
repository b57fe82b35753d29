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


def test_the_realism_table_says_where_the_twin_lies():
    from experiments.bench.realism import markdown_table, realism_table

    real = {"A": dict.fromkeys(STATISTICS, 10.0), "B": dict.fromkeys(STATISTICS, 20.0)}
    twin = dict.fromkeys(STATISTICS, 22.0)
    twin["gray_p50"] = 40.0
    twin["speckle_snr"] = float("nan")
    rows = {r["statistic"]: r for r in realism_table(twin, real)}
    assert rows["gray_p10"]["target"] == pytest.approx([8.5, 23.0]) and rows["gray_p10"]["inside"]
    assert not rows["gray_p50"]["inside"] and not rows["speckle_snr"]["inside"]
    md = markdown_table(list(rows.values()), ["A", "B"])
    assert "| `gray_p50` | 0-255 | 40.00 | 10.00 | 20.00 | 8.50 .. 23.00 | **no** |" in md
    assert md.count("\n") == len(STATISTICS) + 1
