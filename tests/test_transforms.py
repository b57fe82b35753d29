"""Tests of lpguide.geometry.transforms: rigid 4x4 transforms, fits, errors and the frame graph."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from lpguide.errors import LpguideError
from lpguide.geometry import transforms as tf
from lpguide.geometry.transforms import (
    DegenerateGeometryError,
    FrameGraph,
    FrameGraphError,
    NotRigidError,
)

ATOL = 1e-9
SETTINGS = settings(max_examples=40, deadline=None)

_unit = st.floats(-1.0, 1.0, allow_nan=False)
_coord = st.floats(-500.0, 500.0, allow_nan=False)


@st.composite
def rigid_transforms(draw) -> np.ndarray:
    """Rigid transforms from a random unit quaternion (any angle, incl. ~180 deg) and translation."""
    q = np.array([draw(_unit) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    t = [draw(_coord) for _ in range(3)]
    return tf.make_transform(Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), t)


def _points(seed: int, n: int = 20, scale: float = 100.0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3))


# ---- algebra


@SETTINGS
@given(rigid_transforms(), st.integers(0, 2**16))
def test_apply_then_inverse_round_trip(a_T_b, seed):
    """Applying a transform then its inverse returns the original points."""
    p = _points(seed)
    np.testing.assert_allclose(tf.apply(tf.invert(a_T_b), tf.apply(a_T_b, p)), p, atol=1e-9)


@SETTINGS
@given(rigid_transforms())
def test_invert_twice_is_identity_map(a_T_b):
    """invert(invert(T)) == T."""
    np.testing.assert_allclose(tf.invert(tf.invert(a_T_b)), a_T_b, atol=ATOL)


@SETTINGS
@given(rigid_transforms())
def test_invert_matches_numpy_inverse(a_T_b):
    """The closed-form inverse equals the general matrix inverse."""
    np.testing.assert_allclose(tf.invert(a_T_b), np.linalg.inv(a_T_b), atol=1e-9)


@SETTINGS
@given(rigid_transforms(), rigid_transforms(), rigid_transforms())
def test_compose_is_associative(a, b, c):
    """compose(compose(a, b), c) == compose(a, compose(b, c)) == compose(a, b, c)."""
    abc = tf.compose(a, b, c)
    np.testing.assert_allclose(tf.compose(tf.compose(a, b), c), abc, atol=1e-9)
    np.testing.assert_allclose(tf.compose(a, tf.compose(b, c)), abc, atol=1e-9)


@SETTINGS
@given(rigid_transforms())
def test_compose_with_inverse_is_identity(a_T_b):
    """compose(T, invert(T)) and compose(invert(T), T) are the identity."""
    np.testing.assert_allclose(tf.compose(a_T_b, tf.invert(a_T_b)), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(tf.compose(tf.invert(a_T_b), a_T_b), np.eye(4), atol=1e-9)


def test_compose_reads_left_to_right():
    """compose(a_T_b, b_T_c) maps c points into a like a_T_b @ (b_T_c @ p)."""
    rng = np.random.default_rng(1)
    a_T_b, b_T_c = tf.random_transform(rng, 180, 100), tf.random_transform(rng, 180, 100)
    p_c = _points(2)
    np.testing.assert_allclose(
        tf.apply(tf.compose(a_T_b, b_T_c), p_c), tf.apply(a_T_b, tf.apply(b_T_c, p_c)), atol=1e-9
    )


@SETTINGS
@given(rigid_transforms(), rigid_transforms(), st.integers(0, 2**16))
def test_every_transform_output_is_rigid(a, b, seed):
    """invert, compose, from_*, orthonormalize, random_transform and kabsch all return rigid transforms."""
    rng = np.random.default_rng(seed)
    p = _points(seed)
    outputs = [
        tf.invert(a),
        tf.compose(a, b, tf.invert(a)),
        tf.from_axis_angle(rng.normal(size=3), rng.uniform(-360, 360), rng.normal(size=3)),
        tf.from_euler_deg(rng.uniform(-180, 180, 3), "ZYX", rng.normal(size=3)),
        tf.orthonormalize(a + rng.normal(scale=0.1, size=(4, 4))),
        tf.random_transform(rng, 180.0, 50.0),
        tf.kabsch(p, tf.apply(a, p) + rng.normal(scale=1.0, size=p.shape)),
    ]
    for T in outputs:
        assert tf.is_rigid(T), T


def test_stacks_broadcast():
    """invert, compose and apply work on (T, 4, 4) stacks like per-transform calls."""
    rng = np.random.default_rng(3)
    Ts = np.stack([tf.random_transform(rng, 180, 100) for _ in range(5)])
    p = _points(4, n=7)
    inv = tf.invert(Ts)
    out = tf.apply(Ts, p)
    assert out.shape == (5, 7, 3)
    for i in range(5):
        np.testing.assert_allclose(inv[i], tf.invert(Ts[i]), atol=1e-12)
        np.testing.assert_allclose(out[i], tf.apply(Ts[i], p), atol=1e-12)
    np.testing.assert_allclose(tf.compose(Ts, inv), np.broadcast_to(np.eye(4), Ts.shape), atol=1e-9)


# ---- apply


def test_apply_single_point_and_vectors():
    """apply takes (3,) or (N, 3); apply_vectors rotates but ignores the translation."""
    T = tf.from_axis_angle([0, 0, 1], 90, [10, 20, 30])
    np.testing.assert_allclose(tf.apply(T, [1, 0, 0]), [10, 21, 30], atol=1e-12)
    np.testing.assert_allclose(
        tf.apply(T, [[1, 0, 0], [0, 1, 0]]), [[10, 21, 30], [9, 20, 30]], atol=1e-12
    )
    np.testing.assert_allclose(tf.apply_vectors(T, [1, 0, 0]), [0, 1, 0], atol=1e-12)
    assert tf.apply(T, np.zeros((0, 3))).shape == (0, 3)


# ---- rigidity checks


@pytest.mark.parametrize(
    "bad, fragment",
    [
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.array([[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "orthonormal"),
        (np.vstack([np.eye(4)[:3], [0.1, 0, 0, 1]]), "last row"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.eye(3), "shape"),
    ],
)
def test_check_rigid_rejects_with_one_line_message(bad, fragment):
    """Non-rigid matrices are refused with a one-line message naming the transform and the problem."""
    assert not tf.is_rigid(bad)
    with pytest.raises(NotRigidError) as info:
        tf.check_rigid(bad, name="probetip_T_image")
    msg = str(info.value)
    assert "probetip_T_image" in msg and fragment in msg and "\n" not in msg
    assert isinstance(info.value, LpguideError)


def test_check_rigid_tolerance():
    """Tiny rounding noise passes, larger drift fails."""
    T = tf.random_transform(np.random.default_rng(0), 180, 10)
    assert tf.is_rigid(T + 1e-9)
    assert not tf.is_rigid(T + np.pad(np.full((3, 3), 1e-3), ((0, 1), (0, 1))))


# ---- errors between transforms


@SETTINGS
@given(rigid_transforms(), rigid_transforms())
def test_rotation_error_symmetric_and_bounded(a, b):
    """rotation_error_deg(a, b) == rotation_error_deg(b, a), in [0, 180], and 0 for a vs a."""
    e = tf.rotation_error_deg(a, b)
    assert 0.0 <= e <= 180.0
    assert e == pytest.approx(tf.rotation_error_deg(b, a), abs=1e-9)
    assert tf.rotation_error_deg(a, a) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("angle", [1e-6, 1e-3, 0.5, 45.0, 90.0, 135.0, 179.5, 179.9999, 180.0])
def test_rotation_error_known_angles(angle):
    """The error of a rotation by a known angle about a random axis is that angle, also near 0 and 180."""
    rng = np.random.default_rng(5)
    a = tf.random_transform(rng, 180, 100)
    b = tf.compose(a, tf.from_axis_angle(rng.normal(size=3), angle))
    assert tf.rotation_error_deg(a, b) == pytest.approx(angle, abs=1e-9, rel=1e-6)


def test_translation_and_transform_error():
    """translation_error_mm is the distance between origins; transform_error returns (deg, mm)."""
    a = tf.from_axis_angle([1, 0, 0], 30, [1, 2, 3])
    b = tf.from_axis_angle([1, 0, 0], 40, [4, 6, 3])
    assert tf.translation_error_mm(a, b) == pytest.approx(5.0)
    deg, mm = tf.transform_error(a, b)
    assert deg == pytest.approx(10.0) and mm == pytest.approx(5.0)
    assert tf.translation_error_mm(a, b) == pytest.approx(
        np.linalg.norm(tf.translation(tf.invert(a) @ b))
    )


# ---- parametrisations


def test_axis_angle_and_euler_match_scipy():
    """from_axis_angle and from_euler_deg agree with scipy, and to_euler_deg inverts from_euler_deg."""
    R = tf.rotation(tf.from_axis_angle([0, 0, 2], 90))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    angles = [10.0, -20.0, 30.0]
    for seq in ("xyz", "ZYX"):
        T = tf.from_euler_deg(angles, seq, t=[1, 2, 3])
        np.testing.assert_allclose(
            T[:3, :3], Rotation.from_euler(seq, angles, degrees=True).as_matrix()
        )
        np.testing.assert_allclose(tf.to_euler_deg(T, seq), angles, atol=1e-9)
    with pytest.raises(DegenerateGeometryError):
        tf.from_axis_angle([0, 0, 0], 10)


def test_orthonormalize_nearest_proper_rotation():
    """orthonormalize returns the true rotation for a slightly perturbed one and never a reflection."""
    rng = np.random.default_rng(7)
    R = tf.rotation(tf.random_transform(rng, 180))
    R_noisy = R + rng.normal(scale=1e-4, size=(3, 3))
    R_fix = tf.orthonormalize(R_noisy)
    assert tf.rotation_error_deg(tf.make_transform(R), tf.make_transform(R_fix)) < 0.02
    assert np.linalg.det(tf.orthonormalize(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_random_transform_bounds_and_seeding():
    """random_transform respects its angle and translation bounds and repeats for a seed."""
    rng = np.random.default_rng(11)
    Ts = np.stack([tf.random_transform(rng, 20.0, 5.0) for _ in range(200)])
    assert np.all(tf.rotation_error_deg(np.eye(4), Ts) <= 20.0 + 1e-9)
    assert np.all(np.linalg.norm(Ts[:, :3, 3], axis=1) <= 5.0 + 1e-9)
    np.testing.assert_array_equal(
        tf.random_transform(np.random.default_rng(3), 90, 9),
        tf.random_transform(np.random.default_rng(3), 90, 9),
    )


# ---- kabsch


@SETTINGS
@given(rigid_transforms(), st.integers(0, 2**16))
def test_kabsch_recovers_transform_without_noise(dst_T_src, seed):
    """With exact correspondences kabsch returns the generating transform."""
    src = _points(seed, n=8)
    est = tf.kabsch(src, tf.apply(dst_T_src, src))
    np.testing.assert_allclose(est, dst_T_src, atol=1e-8)


def test_kabsch_minimal_three_points():
    """Three non-collinear points suffice for an exact fit."""
    T = tf.random_transform(np.random.default_rng(2), 180, 200)
    src = np.array([[0.0, 0, 0], [50, 0, 0], [0, 30, 0]])
    np.testing.assert_allclose(tf.kabsch(src, tf.apply(T, src)), T, atol=1e-9)


def test_kabsch_with_noise_within_tolerance():
    """With 0.5 mm marker noise on 50 points over +-100 mm the fit is within 0.5 deg and 0.5 mm."""
    rng = np.random.default_rng(13)
    T = tf.random_transform(rng, 180, 200)
    src = rng.uniform(-100, 100, size=(50, 3))
    dst = tf.apply(T, src) + rng.normal(scale=0.5, size=src.shape)
    deg, mm = tf.transform_error(tf.kabsch(src, dst), T)
    assert deg < 0.5 and mm < 0.5


def test_kabsch_weights_ignore_outlier():
    """A zero-weight outlier does not move the fit; with equal weights it does."""
    rng = np.random.default_rng(17)
    T = tf.random_transform(rng, 90, 50)
    src = rng.uniform(-50, 50, size=(10, 3))
    dst = tf.apply(T, src)
    dst[0] += 100.0
    w = np.ones(10)
    w[0] = 0.0
    np.testing.assert_allclose(tf.kabsch(src, dst, w), T, atol=1e-8)
    assert tf.translation_error_mm(tf.kabsch(src, dst), T) > 1.0


def test_kabsch_never_reflects():
    """Fitting a mirrored point set still gives a proper rotation (det +1)."""
    src = _points(19, n=10)
    T = tf.kabsch(src, src * [1, 1, -1])
    assert tf.is_rigid(T)


@pytest.mark.parametrize(
    "src",
    [
        np.array([[0.0, 0, 0], [1, 1, 1]]),
        np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]),
        np.zeros((5, 3)),
    ],
)
def test_kabsch_rejects_degenerate(src):
    """Fewer than three points, collinear or coincident points raise DegenerateGeometryError."""
    with pytest.raises(DegenerateGeometryError):
        tf.kabsch(src, src + 1.0)


# ---- frame graph


def _graph() -> tuple[FrameGraph, dict[str, np.ndarray]]:
    rng = np.random.default_rng(23)
    T = {k: tf.random_transform(rng, 180, 100) for k in ("w_c", "c_p", "p_i", "w_m")}
    g = FrameGraph()
    g.add("world", "centroid", T["w_c"]).add("centroid", "probetip", T["c_p"])
    g.add("image", "probetip", tf.invert(T["p_i"]))  # stored the other way round on purpose
    g.add("world", "mri", T["w_m"])
    return g, T


def test_frame_graph_chains_and_inverts():
    """get() composes along the chain and inverts edges as needed."""
    g, T = _graph()
    world_T_image = T["w_c"] @ T["c_p"] @ T["p_i"]
    np.testing.assert_allclose(g.get("world", "image"), world_T_image, atol=1e-9)
    np.testing.assert_allclose(g.get("image", "world"), tf.invert(world_T_image), atol=1e-9)
    np.testing.assert_allclose(
        g.get("mri", "image"), tf.invert(T["w_m"]) @ world_T_image, atol=1e-9
    )
    np.testing.assert_allclose(g.get("probetip", "image"), T["p_i"], atol=1e-12)
    np.testing.assert_array_equal(g.get("mri", "mri"), np.eye(4))
    assert set(g.frames) == {"world", "centroid", "probetip", "image", "mri"}


def test_frame_graph_replaces_edge():
    """Adding an existing edge (either direction) replaces it."""
    g, T = _graph()
    new = tf.from_axis_angle([0, 1, 0], 10, [1, 2, 3])
    g.add("probetip", "centroid", new)
    np.testing.assert_allclose(g.get("centroid", "probetip"), tf.invert(new), atol=1e-12)


def test_frame_graph_errors_name_frames():
    """Unknown frames and disconnected frames give errors that name them."""
    g, _ = _graph()
    g.add("table", "phantom", np.eye(4))
    with pytest.raises(FrameGraphError, match="'phantom'.*'world'"):
        g.get("world", "phantom")
    with pytest.raises(FrameGraphError, match="unknown frame 'nowhere'"):
        g.get("nowhere", "world")
    assert not g.has_path("world", "table") and g.has_path("mri", "image")
    g.remove("table", "phantom")
    assert "table" not in g


def test_frame_graph_refuses_non_rigid():
    """add() refuses a scaled matrix and names the edge."""
    g = FrameGraph()
    with pytest.raises(NotRigidError, match="probetip_T_image"):
        g.add("probetip", "image", np.diag([0.1, 0.1, 1.0, 1.0]))
    assert g.frames == []
