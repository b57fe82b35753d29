"""The capture card's path (sim.capture): off by default, and each setting doing what it says."""

from __future__ import annotations

import numpy as np

from lpguide.hardware.screen_layout import LOGIQ_E9, crop_bmode
from sim.capture import CaptureParams, capture, capture_params_from_scenario
from sim.scenario import validate
from sim.ultrasound.screen import compose_screen


def _screen(seed: int = 0) -> np.ndarray:
    """A console screen holding a speckle-like B-mode with one bright horizontal echo."""
    lay = LOGIQ_E9[5]
    _, _, w, h = lay.image_rect_px
    rng = np.random.default_rng(seed)
    bmode = np.clip(rng.rayleigh(30.0, (h, w)), 0, 255).astype(np.uint8)
    bmode[h // 2 : h // 2 + 6] = 230
    return compose_screen(bmode, lay, depth_in=5)


def _blockiness(gray: np.ndarray) -> float:
    """Mean |horizontal step| across 8-pixel block boundaries over the mean elsewhere."""
    d = np.abs(np.diff(gray.astype(float), axis=1)).mean(axis=0)
    at = d[7::8].mean()
    return float(at / np.delete(d, np.s_[7::8]).mean())


def test_the_default_path_is_lossless_and_the_scenario_default():
    screen = _screen()
    assert CaptureParams().is_off and capture_params_from_scenario(validate({})) == CaptureParams()
    assert capture(screen, CaptureParams()) is screen


def test_mjpeg_blocks_the_bmode_more_at_lower_quality():
    """The B-mode crop of an MJPEG capture: the image changes, 8-pixel block edges appear (the
    crop's origin is not on the block grid, so measured on the whole screen), and quality 50 is
    further from the console's image than quality 95."""
    screen = _screen()
    lay = LOGIQ_E9[5]
    ref = crop_bmode(screen, lay).astype(float)
    err, block = {}, {}
    for q in (95, 50):
        out = capture(screen, CaptureParams(jpeg_quality=q))
        assert out.shape == screen.shape and out.dtype == np.uint8
        err[q] = float(np.abs(crop_bmode(out, lay).astype(float) - ref).mean())
        block[q] = _blockiness(out[..., 0])
    assert 0 < err[95] < err[50]
    assert block[50] > block[95] > 0.9 and block[50] > 1.05
    assert _blockiness(screen[..., 0]) < 1.05


def test_a_scaled_video_output_blurs_without_moving_anything():
    """A 720-line output scaled to 1080 by the card: the screen keeps its size, the echo stays
    at its row (the geometry is the card's whole-frame scale), and the speckle loses contrast."""
    screen = _screen()
    lay = LOGIQ_E9[5]
    out = capture(screen, CaptureParams(source_lines=720))
    assert out.shape == screen.shape
    a, b = crop_bmode(screen, lay).astype(float), crop_bmode(out, lay).astype(float)
    h = a.shape[0]
    assert np.argmax(b.mean(axis=1)) in range(h // 2 - 1, h // 2 + 7)
    assert b[: h // 3].std() < 0.9 * a[: h // 3].std()


def test_limited_range_compresses_the_levels_into_16_235():
    screen = _screen()
    out = capture(screen, CaptureParams(limited_range=True))
    assert out.min() >= 16 and out.max() <= 235
    assert int(out[screen == 0].max(initial=16)) == 16 and int(out[screen == 255].min(initial=235)) == 235


def test_the_twin_records_what_the_card_delivers():
    """The sim frame source applies the scenario's capture path, and says so in describe()."""
    import pytest

    from lpguide.paths import shared_data_dir
    from sim.session import sim_sources

    if not (shared_data_dir() / "lumbar-ssm-mean").is_dir():
        pytest.skip(f"shared data not found: {shared_data_dir() / 'lumbar-ssm-mean'}")
    base = {"phantom": {"name": "ssm-mean"}, "protocol": {"registration_sweep": False, "dynamic_frames": 2}}
    plain, _ = sim_sources(validate(base))
    jpeg, _ = sim_sources(validate({**base, "capture": {"jpeg_quality": 60}}))
    a, b = plain.read().image, jpeg.read().image
    assert a.shape == b.shape and not np.array_equal(a, b)
    assert jpeg.describe()["capture"]["jpeg_quality"] == 60 and plain.describe()["capture"]["jpeg_quality"] == 0
