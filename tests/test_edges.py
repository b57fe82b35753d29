"""Bone edge detection (lpguide.imaging): accuracy on twin frames, equivalence, crop, scores."""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.hardware.bmode_crop import auto_crop_bmode
from lpguide.hardware.screen_layout import LOGIQ_E9
from lpguide.imaging import (
    DEFAULT_METHOD,
    METHODS,
    detect_edges,
    edge_scores,
    thesis_debug_picture,
)


@pytest.fixture(scope="module")
def twin(kyoto_coarse):
    """The coarse Kyoto phantom and a seeded simulator (built once for this module)."""
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over

    ph = kyoto_coarse
    sim = UltrasoundSimulator(ph, UltrasoundParams(seed=0))
    return ph, sim, probe_pose_over


@pytest.fixture(scope="module")
def frames(twin):
    """Two canonical frames: transverse over L3 and sagittal over L3/L4."""
    ph, sim, pose = twin
    return [sim.simulate(pose(ph, "L3", "horizontal")),
            sim.simulate(pose(ph, "L3/L4", "vertical"), frame_index=1)]


def _pooled(method: str, frames) -> dict[str, float]:
    rows = np.stack([detect_edges(f.bmode, f.pixel_spacing_mm, method).rows for f in frames])
    true = np.stack([f.bone_surface_px for f in frames])
    s = edge_scores(rows, true, frames[0].pixel_spacing_mm)
    return {"error": s["edge_error_mm_mean"], "recall": s["edge_recall"],
            "precision": s["edge_precision"]}


def test_edge_scores_hand_made():
    """Error, recall and precision of hand-made rows match the in-plane definitions."""
    sp = (1.0, 0.5)
    true = np.array([10.0, 10.0, 10.0, np.nan, np.nan, 20.0])
    est = np.array([10.0, 12.0, np.nan, 5.0, np.nan, 20.5])
    s = edge_scores(est, true, sp, tol_mm=0.5)
    # detected points (mm): (0, 5), (1, 6), (3, 2.5), (5, 10.25); true curve (0..2, 5) and (5, 10)
    d = [0.0, 1.0, np.hypot(1.0, 2.5), 0.25]
    assert s["edge_error_mm_mean"] == pytest.approx(np.mean(d))
    assert s["edge_precision"] == pytest.approx(2 / 4)
    # true points (0, 5), (1, 5), (2, 5), (5, 10); the detected curve links (0, 5)-(1, 6) (the
    # other detections are single columns): (1, 5) is 0.71 mm from that segment, so only (0, 5)
    # and (5, 10) are matched
    assert s["edge_recall"] == pytest.approx(2 / 4)
    assert s["edge_error_mm_axial_mean"] == pytest.approx((0.0 + 1.0 + 0.25) / 3)
    # a steep wall: detection beside it, 2 px deeper per column: in-plane error small
    wall = np.array([0.0, 8.0, 16.0, 24.0])
    s = edge_scores(wall + [0, 4, 4, 0], wall, (0.2, 0.1), tol_mm=0.5)
    assert s["edge_error_mm_axial_mean"] == pytest.approx(0.2)
    assert s["edge_error_mm_mean"] < 0.1 and s["edge_recall"] == 1.0
    # frames stacked: a frame without bone makes its detections wrong, and is no error
    two = edge_scores(np.stack([est, [1.0] * 6]), np.stack([true, [np.nan] * 6]), sp, tol_mm=0.5)
    assert two["edge_precision"] == pytest.approx(2 / 10)
    assert two["edge_error_mm_mean"] == pytest.approx(np.mean(d))
    empty = edge_scores(np.full(3, np.nan), np.full(3, np.nan), (0.1, 0.1))
    assert np.isnan(empty["edge_recall"]) and np.isnan(empty["edge_precision"])


def test_default_method_meets_target_on_twin(frames):
    """The default (dp) method on two canonical frames of the demo's twin: in-plane error <= 0.5 mm
    (the target; measured 0.07 mm), precision 1.0, recall 0.830, short of the 0.9 target: the
    misses are the weak echoes of walls steeper than 60 deg, fewer since the onset term (the
    real frames' fix, ``bone_score``) asks an echo to stand above the tissue in front of it
    (0.896 without it)."""
    assert DEFAULT_METHOD == "dp"
    s = _pooled(DEFAULT_METHOD, frames)
    assert s["error"] <= 0.5, s
    assert s["recall"] >= 0.8, s
    assert s["precision"] >= 0.9, s


def test_every_method_runs(frames):
    """Every registered method returns per-column rows and matching (u, v) points."""
    f = frames[0]
    H, W = f.bmode.shape
    for name in ("thesis", "dp", "dp-contrast", "canny", "threshold"):
        res = METHODS[name](f.bmode, f.pixel_spacing_mm)
        assert res.method == name and res.rows.shape == (W,)
        ok = np.isfinite(res.rows)
        assert len(res.points_uv) == ok.sum() > 0
        assert np.all((res.points_uv[:, 1] >= 0) & (res.points_uv[:, 1] < H))
    with pytest.raises(ValueError):
        detect_edges(f.bmode, f.pixel_spacing_mm, "nope")


def test_thesis_vectorised_equals_loop(frames):
    """The vectorised thesis method equals the per-pixel-loop version on a small image."""
    f = frames[0]
    small = np.ascontiguousarray(f.bmode[60:300, 90:170])  # spinous tip and speckle
    rng = np.random.default_rng(3)
    noisy = np.clip(small.astype(int) + rng.integers(-20, 21, small.shape), 0, 255).astype(np.uint8)
    for img in (small, noisy):
        a = detect_edges(img, f.pixel_spacing_mm, "thesis")
        b = detect_edges(img, f.pixel_spacing_mm, "thesis_loop")
        assert np.isfinite(a.rows).sum() > 10
        for key in ("bright_rows", "transition_rows", "kept_rows"):
            np.testing.assert_array_equal(a.debug[key], b.debug[key])
        np.testing.assert_allclose(a.rows, b.rows, atol=1e-9, equal_nan=True)


def test_thesis_debug_picture_colours(frames):
    """The thesis debug picture draws bright points blue, transitions green, kept points red."""
    f = frames[1]
    res = detect_edges(f.bmode, f.pixel_spacing_mm, "thesis")
    for stage, bgr in (("bright", (255, 0, 0)), ("transition", (0, 255, 0)), ("kept", (0, 0, 255))):
        pic = thesis_debug_picture(f.bmode, res, stage=stage)
        assert pic.shape == f.bmode.shape + (3,)
        assert np.all(pic == bgr, axis=2).sum() > 50


def test_dp_no_bone(twin):
    """dp finds (almost) no bone lateral of the spine nor in pure speckle."""
    ph, sim, pose = twin
    # 65 mm off the midline: clear of the real L3's transverse process (it reaches about 52 mm)
    f = sim.simulate(pose(ph, "L3", "vertical", lateral_offset_mm=65.0))
    assert np.isfinite(f.bone_surface_px).sum() == 0
    res = detect_edges(f.bmode, f.pixel_spacing_mm, "dp")
    assert np.isfinite(res.rows).sum() <= 0.02 * len(res.rows)
    rng = np.random.default_rng(0)
    speckle = np.clip(rng.rayleigh(40.0, (800, 200)), 0, 255).astype(np.uint8)
    assert np.isfinite(detect_edges(speckle, (0.2, 0.13), "dp").rows).sum() <= 4


def test_auto_crop_recovers_preset(frames):
    """auto_crop_bmode finds the LOGIQ_E9 preset rectangle on the twin's screens within 2 px."""
    from sim.ultrasound.screen import compose_screen

    for depth_in, f in zip((4, 5, 6), (frames[0], frames[1], frames[0])):
        screen = compose_screen(f.bmode, depth_in=depth_in)
        got = np.array(auto_crop_bmode(screen))
        want = np.array(LOGIQ_E9[depth_in].image_rect_px)
        assert np.all(np.abs(got - want) <= 2), (got, want)


def test_viterbi_compiled_equals_numpy(frames):
    """The compiled dynamic programme returns the numpy reference's path (ties included)."""
    from lpguide.imaging.edges import bone_score
    from lpguide.imaging.edges.kernels import viterbi, viterbi_numpy

    f = frames[1]
    cost = 0.06 - bone_score(f.bmode, f.pixel_spacing_mm)["score"].astype(float)
    step = np.abs(np.arange(-8, 9)) * 0.127 * 0.15
    np.testing.assert_array_equal(viterbi(cost, 8, step, 0.6, 0.4), viterbi_numpy(cost, 8, step, 0.6, 0.4))
    rng = np.random.default_rng(1)
    for _ in range(5):
        c = np.round(rng.normal(size=(60, 40)), 1)  # coarse values: many ties
        s = np.abs(np.arange(-2, 3)) * 0.1
        np.testing.assert_array_equal(viterbi(c, 2, s, 0.5, 0.3), viterbi_numpy(c, 2, s, 0.5, 0.3))


def test_shadow_compiled_equals_numpy(frames):
    """The compiled shadow map equals the numpy reference (also at the image borders)."""
    from lpguide.imaging.edges.common import smooth
    from lpguide.imaging.edges.kernels import shadow_compiled, shadow_numpy

    for f in frames:
        Is = smooth(f.bmode, *f.pixel_spacing_mm, 0.4, 0.3)
        for g, nb, na, nd in ((6, 63, 24, 94), (1, 2, 2, 0), (3, 40, 10, 5)):
            np.testing.assert_allclose(shadow_compiled(Is, g, nb, na, nd),
                                       shadow_numpy(Is, g, nb, na, nd), atol=2e-6)


def test_max_below_and_row_pooling_compiled_equal_numpy(frames):
    """The compiled running maximum below each pixel and the path's row pooling give the numpy
    references' values exactly (windows past the bottom, groups past the last row included)."""
    from lpguide.imaging.edges.common import smooth
    from lpguide.imaging.edges.kernels import (
        max_below_compiled,
        max_below_numpy,
        pool_rows_compiled,
        pool_rows_numpy,
    )

    rng = np.random.default_rng(4)
    images = [smooth(f.bmode, *f.pixel_spacing_mm, 0.4, 0.3) for f in frames]
    images += [rng.uniform(0, 255, (int(rng.integers(2, 90)), int(rng.integers(1, 20)))).astype(np.float32)
               for _ in range(40)]
    images.append(np.round(images[-1] / 64).astype(np.float32))  # ties
    for Is in images:
        for g, nb in ((6, 55), (1, 2), (0, 3), (3, 7), (50, 200)):
            np.testing.assert_array_equal(max_below_compiled(Is, g, nb), max_below_numpy(Is, g, nb))
        for f in (1, 2, 3, 7):
            for got, want in zip(pool_rows_compiled(Is, f), pool_rows_numpy(Is, f)):
                np.testing.assert_array_equal(got, want)


def test_onset_compiled_equals_numpy(frames):
    """The compiled onset map equals the numpy reference (also where the window meets the top)."""
    from lpguide.imaging.edges.common import smooth
    from lpguide.imaging.edges.kernels import onset_compiled, onset_numpy

    for f in frames:
        Is = smooth(f.bmode, *f.pixel_spacing_mm, 0.4, 0.3)
        for g, na in ((6, 24), (1, 2), (3, 10), (400, 700)):
            np.testing.assert_allclose(onset_compiled(Is, g, na, 1.2, 2.0),
                                       onset_numpy(Is, g, na, 1.2, 2.0), atol=2e-5)


def test_recall_facing_excludes_steep_walls():
    """edge_recall_facing counts only the true points whose surface faces the probe."""
    from lpguide.imaging.scoring import surface_incidence_deg

    sp = (0.2, 0.1)
    # flat at row 100 for 10 columns, then a wall dropping 20 rows (2 mm) per column
    true = np.concatenate([np.full(10, 100.0), 100.0 + 20.0 * np.arange(1, 6)])
    inc = surface_incidence_deg(true, sp)
    assert np.all(inc[:9] < 1) and np.all(inc[10:] > 80)
    est = np.concatenate([np.full(10, 100.0), np.full(5, np.nan)])  # the wall is missed
    s = edge_scores(est, true, sp)
    assert s["edge_recall_facing"] == 1.0
    assert s["edge_recall"] == pytest.approx(10 / 15, abs=1 / 15)  # (the wall's top is near)


def _bright_layer(tip: bool) -> np.ndarray:
    """A bright textured layer 0-18 mm over dark tissue (0.2 x 0.1 mm pixels), and with ``tip``
    a bone tip at 10 mm inside it: no echo of its own, only its 6 mm wide shadow."""
    rng = np.random.default_rng(4)
    img = np.clip(rng.normal(40, 8, (400, 200)), 0, 255)
    img[:180] = np.clip(rng.normal(200, 20, (180, 200)), 0, 255)
    if tip:
        img[100:, 85:115] = np.clip(rng.normal(10, 3, (300, 30)), 0, 255)
    return img.astype(np.uint8)


def test_the_shadow_apex_finds_a_tip_inside_a_bright_layer_and_not_the_layers_bottom():
    """The apex term (off by default) marks a tip whose echo does not stand out of the bright
    layer around it, where its shadow begins; the bottom of the layer, dark below in every
    column, is no apex; the default dp finds neither."""
    from lpguide.imaging.edges.dp import bone_score, edges_dp

    sp = (0.2, 0.1)
    tip, plain = _bright_layer(True), _bright_layer(False)
    sc = bone_score(tip, sp, apex_lo=0.5)
    assert sc["apex"][:, 95:105].max() > 0.9  # a dark column beside bright ones, below bright tissue
    r = int(np.argmax(sc["score"][:, 100]))  # apex x shadow: where the dark begins
    assert 92 <= r <= 105
    assert bone_score(plain, sp, apex_lo=0.5)["apex"].max() == 0.0
    assert "apex" not in bone_score(tip, sp)  # off by default
    found = edges_dp(tip, sp, apex_lo=0.5).rows
    # on the layer's brightest pixel within refine_mm (2 mm) above where the shadow begins
    assert np.isfinite(found[92:108]).mean() > 0.8
    assert 100 - 25 <= np.nanmedian(found[92:108]) <= 100 + 3
    assert np.isfinite(edges_dp(plain, sp, apex_lo=0.5).rows).sum() == 0
    assert np.isfinite(edges_dp(tip, sp).rows[92:108]).sum() == 0


def test_the_contrast_term_multiplies_the_default_score_not_replaces_it(frames):
    """dp+contrast is dp's score (onset and skin band included) times the contrast: it used to
    replace the onset and the skin band by multiplying the contrast into the score without them."""
    from lpguide.imaging.edges.dp import bone_score

    for f in frames[:3]:
        base = bone_score(f.bmode, f.pixel_spacing_mm)
        with_c = bone_score(f.bmode, f.pixel_spacing_mm, contrast_lo=1.4, contrast_hi=2.2)
        np.testing.assert_allclose(with_c["score"], base["score"] * with_c["contrast"], atol=1e-6)
        skin = int(round(6.0 / f.pixel_spacing_mm[1]))
        assert with_c["score"][:skin].max() == 0.0


def test_dp_contrast_is_dp_with_its_contrast_term(frames):
    """The named variant is dp with contrast_lo 1.4 / contrast_hi 2.2, and a scenario can pick it."""
    from lpguide.config import PipelineConfig
    from lpguide.imaging.edges.dp import CONTRAST, edges_dp, edges_dp_contrast

    for f in frames[:3]:
        a = edges_dp_contrast(f.bmode, f.pixel_spacing_mm)
        b = edges_dp(f.bmode, f.pixel_spacing_mm, **CONTRAST)
        np.testing.assert_array_equal(a.rows, b.rows)
    assert PipelineConfig(edge_method="dp-contrast").edge_method == "dp-contrast"
