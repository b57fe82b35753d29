"""Tests of lpguide.calibration: the marker-triad frame and the markers -> probetip -> image chain."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from lpguide import calibration as cal
from lpguide.calibration import CalibrationError, MarkerGeometryError, ProbeCalibration
from lpguide.errors import InputError, LpguideError
from lpguide.geometry import transforms as tf

SETTINGS = settings(max_examples=30, deadline=None)
seeds = st.integers(0, 2**32 - 1)

#: A triad given in its own centroid frame: mean at 0, marker 1 on +x, plane z = 0, and
#: (m2 - m1) x (m3 - m1) along +z.
CANONICAL_TRIAD = np.array([[40.0, 0.0, 0.0], [-15.0, 30.0, 0.0], [-25.0, -30.0, 0.0]])


def _pose(seed: int, max_translation_mm: float = 1000.0) -> np.ndarray:
    return tf.random_transform(np.random.default_rng(seed), 180.0, max_translation_mm)


def _markers(seed: int) -> np.ndarray:
    """A random, well-spread triad of markers within +-60 mm."""
    rng = np.random.default_rng(seed)
    while True:
        m = rng.uniform(-60, 60, size=(3, 3))
        e = np.cross(m[1] - m[0], m[2] - m[0])
        if np.linalg.norm(e) > 400.0:
            return m


# ---- centroid frame


@SETTINGS
@given(seeds)
def test_centroid_frame_recovers_ground_truth_pose(seed):
    """Markers placed by a known transform from their canonical frame give back that transform."""
    world_T_centroid = _pose(seed)
    est = cal.centroid_frame(tf.apply(world_T_centroid, CANONICAL_TRIAD))
    np.testing.assert_allclose(est, world_T_centroid, atol=1e-9)


@SETTINGS
@given(seeds, seeds)
def test_centroid_frame_is_rigid_and_equivariant(seed_m, seed_T):
    """centroid_frame is rigid and centroid_frame(apply(T, m)) == T @ centroid_frame(m)."""
    m = _markers(seed_m)
    T = _pose(seed_T)
    F = cal.centroid_frame(m)
    assert tf.is_rigid(F)
    np.testing.assert_allclose(cal.centroid_frame(tf.apply(T, m)), T @ F, atol=1e-9)


def test_centroid_frame_axes_follow_definition():
    """Origin is the mean of all three markers, x points to marker 1, z along (m2-m1) x (m3-m1)."""
    m = _markers(1)
    F = cal.centroid_frame(m)
    origin, x, y, z = F[:3, 3], F[:3, 0], F[:3, 1], F[:3, 2]
    np.testing.assert_allclose(origin, m.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(x, (m[0] - origin) / np.linalg.norm(m[0] - origin), atol=1e-12)
    n = np.cross(m[1] - m[0], m[2] - m[0])
    np.testing.assert_allclose(z, n / np.linalg.norm(n), atol=1e-12)
    np.testing.assert_allclose(y, np.cross(z, x), atol=1e-12)
    # in its own frame, every marker lies in the z = 0 plane
    np.testing.assert_allclose(tf.apply(tf.invert(F), m)[:, 2], 0.0, atol=1e-9)


def test_centroid_frame_stack_matches_single_and_handles_nan():
    """A (T, 3, 3) stack gives the per-frame results; NaN frames raise, or give NaN with allow_nan."""
    stack = np.stack([tf.apply(_pose(s), _markers(s)) for s in range(6)])
    Fs = cal.centroid_frame(stack)
    assert Fs.shape == (6, 4, 4)
    for i in range(6):
        np.testing.assert_allclose(Fs[i], cal.centroid_frame(stack[i]), atol=1e-12)
    stack[2, 1] = np.nan
    with pytest.raises(MarkerGeometryError, match="frame 2"):
        cal.centroid_frame(stack)
    Fs_nan = cal.centroid_frame(stack, allow_nan=True)
    assert np.all(np.isnan(Fs_nan[2]))
    np.testing.assert_allclose(np.delete(Fs_nan, 2, axis=0), np.delete(Fs, 2, axis=0), atol=1e-12)


@pytest.mark.parametrize(
    "markers, fragment",
    [
        (np.array([[0.0, 0, 0], [10, 10, 10], [20, 20, 20]]), "collinear"),
        (np.array([[0.0, 0, 0], [50, 0, 0], [100, 0.01, 0]]), "collinear"),
        (np.full((3, 3), 7.0), "coincide"),
    ],
)
def test_centroid_frame_rejects_degenerate_markers(markers, fragment):
    """Collinear or coincident markers raise a one-line MarkerGeometryError."""
    with pytest.raises(MarkerGeometryError, match=fragment) as info:
        cal.centroid_frame(markers)
    assert isinstance(info.value, LpguideError) and "\n" not in str(info.value)


# ---- calibration record


def test_default_calibration_is_consistent():
    """Defaults: rigid proper probetip_T_image, pixel spacing from width/depth, 5 in == 127 mm."""
    c = ProbeCalibration()
    assert tf.is_rigid(c.probetip_T_image) and np.linalg.det(c.probetip_T_image[:3, :3]) > 0
    assert tf.is_rigid(c.centroid_T_probetip)
    w, h = c.image_size_px
    assert c.pixel_spacing_mm == pytest.approx((53.0 / w, c.depth_mm / h))
    assert cal.depth_in_to_mm(5) == 127.0
    # markers sit up the handle (negative y) at distinct heights and distinct mutual distances
    assert np.all(c.markers_probetip[:, 1] < -30) and len(set(c.markers_probetip[:, 1])) == 3
    d = [
        np.linalg.norm(c.markers_probetip[i] - c.markers_probetip[j])
        for i, j in ((0, 1), (0, 2), (1, 2))
    ]
    assert min(abs(a - b) for a, b in ((d[0], d[1]), (d[0], d[2]), (d[1], d[2]))) > 3.0


@SETTINGS
@given(seeds)
def test_world_T_probetip_recovers_true_pose(seed):
    """Markers placed by a true probe pose give back that pose (single and stacked)."""
    c = ProbeCalibration()
    true = np.stack([_pose(seed + k) for k in range(3)])
    markers = cal.markers_in_world(true, c)
    assert markers.shape == (3, 3, 3)
    np.testing.assert_allclose(cal.world_T_probetip(markers, c), true, atol=1e-9)
    np.testing.assert_allclose(cal.world_T_probetip(markers[0], c), true[0], atol=1e-9)
    np.testing.assert_allclose(cal.world_T_image(markers, c), true @ c.probetip_T_image, atol=1e-9)


@SETTINGS
@given(seeds)
def test_pixels_world_pixels_round_trip(seed):
    """pixel -> world -> pixel returns the pixel, with zero out-of-plane distance."""
    rng = np.random.default_rng(seed)
    c = ProbeCalibration()
    world_T_image = _pose(seed) @ c.probetip_T_image
    w, h = c.image_size_px
    uv = rng.uniform([0, 0], [w, h], size=(50, 2))
    pts = cal.pixels_to_world(uv, world_T_image, c.pixel_spacing_mm)
    uv_back, off = cal.world_to_pixels(pts, world_T_image, c.pixel_spacing_mm)
    np.testing.assert_allclose(uv_back, uv, atol=1e-8)
    np.testing.assert_allclose(off, 0.0, atol=1e-9)


def test_world_to_pixels_reports_out_of_plane_distance():
    """A point 3 mm along probetip +z projects onto the same pixel, 3 mm out of plane."""
    c = ProbeCalibration()
    world_T_probetip = _pose(29)
    world_T_image = world_T_probetip @ c.probetip_T_image
    p_probetip = np.array([[5.0, 40.0, 3.0], [-5.0, 20.0, -2.0]])
    uv, off = cal.world_to_pixels(
        tf.apply(world_T_probetip, p_probetip), world_T_image, c.pixel_spacing_mm
    )
    np.testing.assert_allclose(off, [3.0, -2.0], atol=1e-9)
    back = cal.pixels_to_image_mm(uv, c.pixel_spacing_mm)
    np.testing.assert_allclose(
        tf.apply(c.probetip_T_image, back), p_probetip * [1, 1, 0], atol=1e-9
    )


def test_top_centre_pixel_is_probe_tip_and_depth_runs_along_beam():
    """Pixel (w/2, 0) maps to the probe tip; pixel (w/2, d/sv) lies d mm along +y; edges at +-26.5 mm."""
    c = ProbeCalibration()
    w, h = c.image_size_px
    su, sv = c.pixel_spacing_mm
    world_T_probetip = _pose(31)
    world_T_image = world_T_probetip @ c.probetip_T_image
    tip = cal.pixels_to_world([w / 2, 0.0], world_T_image, c.pixel_spacing_mm)
    np.testing.assert_allclose(tip, world_T_probetip[:3, 3], atol=1e-9)
    beam = world_T_probetip[:3, 1]
    for d in (1.0, 37.5, c.depth_mm):
        p = cal.pixels_to_world([w / 2, d / sv], world_T_image, c.pixel_spacing_mm)
        np.testing.assert_allclose(p, tip + d * beam, atol=1e-9)
    edges = tf.apply(
        c.probetip_T_image, cal.pixels_to_image_mm([[0, 0], [w, 0]], c.pixel_spacing_mm)
    )
    np.testing.assert_allclose(edges, [[-26.5, 0, 0], [26.5, 0, 0]], atol=1e-9)


# ---- (de)serialisation


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_calibration_file_round_trip(tmp_path, suffix):
    """save/load (JSON and YAML) and to_dict/from_dict preserve every value."""
    c = ProbeCalibration(
        markers_probetip=cal.DEFAULT_MARKERS_PROBETIP + 1.0,
        probetip_T_image=tf.from_axis_angle([0, 0, 1], 1.0, [-26.0, 0.5, 0.0]),
        image_size_px=(640, 480),
        depth_mm=cal.depth_in_to_mm(3),
    )
    path = tmp_path / f"calib{suffix}"
    c.save(path)
    for back in (ProbeCalibration.load(path), ProbeCalibration.from_dict(c.to_dict())):
        np.testing.assert_array_equal(back.markers_probetip, c.markers_probetip)
        np.testing.assert_allclose(back.probetip_T_image, c.probetip_T_image, atol=1e-15)
        assert back.image_size_px == (640, 480) and back.depth_mm == pytest.approx(76.2)
        assert back.field_width_mm == 53.0


def test_stated_accuracy_round_trips_and_is_optional():
    """error_mm / error_deg (the calibration's stated accuracy) are kept when given, absent when not."""
    c = ProbeCalibration(error_mm=0.4, error_deg=0.3)
    back = ProbeCalibration.from_dict(c.to_dict())
    assert (back.error_mm, back.error_deg) == (0.4, 0.3)
    assert "error_mm" not in ProbeCalibration().to_dict()
    assert ProbeCalibration.from_dict(ProbeCalibration().to_dict()).error_mm is None


def test_from_dict_defaults_and_depth_in():
    """Missing keys take the defaults; depth may be given in inches."""
    c = ProbeCalibration.from_dict({"depth_in": 5, "image_size_px": [500, 1000]})
    assert c.depth_mm == 127.0 and c.pixel_spacing_mm == pytest.approx((0.106, 0.127))
    np.testing.assert_array_equal(c.markers_probetip, cal.DEFAULT_MARKERS_PROBETIP)
    np.testing.assert_allclose(c.probetip_T_image, cal.default_probetip_T_image(53.0))
    changed = dataclasses.replace(c, depth_mm=50.0)
    assert changed.pixel_spacing_mm[1] == pytest.approx(0.05)


@pytest.mark.parametrize(
    "key, value",
    [
        ("markers_probetip", [[0, 0, 0], [1, 1, 1]]),
        ("markers_probetip", [[0, 0, 0], [10, 10, 10], [20, 20, 20]]),
        ("probetip_T_image", np.diag([0.1, 0.1, 1, 1]).tolist()),
        ("probetip_T_image", "identity"),
        ("image_size_px", [640]),
        ("image_size_px", [640.5, 480]),
        ("field_width_mm", -53),
        ("depth_mm", "deep"),
        ("depth_in", 0),
        ("units", "m"),
        ("pixel_spacing", [0.1, 0.1]),
        ("error_mm", -0.5),
        ("error_deg", "small"),
    ],
)
def test_bad_calibration_dict_names_the_key(key, value):
    """A malformed or unknown key raises CalibrationError whose one-line message names that key."""
    with pytest.raises(CalibrationError) as info:
        ProbeCalibration.from_dict({key: value})
    assert info.value.key == key and repr(key) in str(info.value) and "\n" not in str(info.value)


def test_load_reports_path_and_key(tmp_path):
    """load() turns missing files, bad syntax and bad keys into InputError naming the path."""
    with pytest.raises(InputError, match="no such calibration file"):
        ProbeCalibration.load(tmp_path / "missing.json")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        ProbeCalibration.load(bad_json)
    bad_key = tmp_path / "bad.yaml"
    bad_key.write_text(yaml.safe_dump({"depth_mm": 0}))
    with pytest.raises(InputError, match="bad.yaml.*'depth_mm'"):
        ProbeCalibration.load(bad_key)
    conflict = tmp_path / "conflict.json"
    conflict.write_text(json.dumps({"depth_mm": 100, "depth_in": 5}))
    with pytest.raises(InputError, match="'depth_in'"):
        ProbeCalibration.load(conflict)
