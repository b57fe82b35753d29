"""kyoto-lp2a with the real Visible Human vertebrae: closed parts, clear joints, the model's
dimensions and curves measured back from the meshes, seeds, and the measuring itself."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sim.phantom.kyoto import LEVELS, kyoto_layout, load_kyoto_params
from sim.phantom.kyoto_real import _frames, _min_distance, build_kyoto_real_bones, vertebra_frame

pytestmark = pytest.mark.shared_data


@pytest.fixture(scope="module")
def nominal():
    return build_kyoto_real_bones()


def test_parts_are_closed_and_apart(nominal):
    """Six watertight single parts, outward; every adjacent pair at least 1 mm apart (the source
    overlaps by up to 3.6 mm at its facets; the model asks 1.5 mm, the carving's dilation is
    approximate)."""
    bones, fit = nominal
    assert list(bones) == list(LEVELS)
    for k, m in bones.items():
        assert m.is_watertight and m.volume > 0 and len(m.split(only_watertight=False)) == 1, k
    for a, b in zip(LEVELS[:-1], LEVELS[1:]):
        assert min(_min_distance(bones[a], bones[b]), _min_distance(bones[b], bones[a])) >= 1.0, (a, b)
    assert all(v > 0 for v in fit["carved_mm3"])  # the source's joints did overlap


def test_fitted_to_the_models_dimensions_and_lordosis(nominal):
    """Measured back from the output meshes: the body widths, heights and depth + body-to-tip
    match the parameter file's on average within 3 % (one scale per axis for the whole spine, so
    each level keeps its own real proportions: within 15 % per level), and the L1-L5 lordosis is
    the model's share of its total within 1.5 deg."""
    bones, fit = nominal
    p = load_kyoto_params()
    f = _frames(bones)
    for got, want in ((np.array([x["width"] for x in f]), np.asarray(p["body"]["width_mm"], float)),
                      (np.array([x["height"] for x in f]), np.asarray(p["body"]["height_mm"], float)),
                      (np.array([x["depth"] + x["body_to_tip"] for x in f]),
                       np.asarray(p["body"]["depth_mm"], float) + np.asarray(p["spinous"]["body_to_tip_mm"], float))):
        assert np.mean(got / want) == pytest.approx(1.0, abs=0.03)
        assert np.all(np.abs(got / want - 1.0) < 0.15)
    z = [x["F"][:, 2] for x in f]
    lordosis = np.degrees(np.arctan2(z[0][1], z[0][2]) - np.arctan2(z[4][1], z[4][2]))
    w = np.asarray(p["lordosis"]["segment_weights"], float)
    assert lordosis == pytest.approx(p["lordosis"]["total_deg"] * w[:4].sum() / w.sum(), abs=1.5)
    assert fit["lumbar_lordosis_deg"]["source"] > 30.0  # the Visible Human's own was bent to it


def test_seeds_vary_the_real_spine_as_the_model(nominal):
    """A seed draws the procedural model's variation: the same seed gives the same meshes, the
    drawn scale shows in the L1-L5 length, and the drawn Cobb angle bends it sideways."""
    a, _ = build_kyoto_real_bones(seed=5)
    b, _ = build_kyoto_real_bones(seed=5)
    for k in LEVELS:
        assert np.array_equal(a[k].vertices, b[k].vertices)
    var = kyoto_layout(seed=5)["variation"]
    f0, f5 = _frames(nominal[0]), _frames(a)
    length = [np.linalg.norm(f[0]["centre"] - f[4]["centre"]) for f in (f0, f5)]
    assert length[1] / length[0] == pytest.approx(var["scale"] * 1.0, rel=0.04)
    lateral = abs(f5[0]["centre"][0] - f5[4]["centre"][0])
    assert (lateral > 2.0) == (abs(var["scoliosis_cobb_add_deg"]) > 3.0)


def test_vertebra_frame_measures_a_known_shape():
    """A box body 40 x 30 x 25 mm (x, y, z) and, behind a 15 mm canal, a bar 45 mm long (the
    spinous process), tilted 10 deg about x: the centre, the axes and the four dimensions come back."""
    body = trimesh.creation.box((40.0, 30.0, 25.0))
    bar = trimesh.creation.box((6.0, 45.0, 10.0))
    bar.apply_translation([0.0, 15.0 + 15.0 + 22.5, 0.0])
    m = trimesh.boolean.union([body, bar], engine="manifold").subdivide_to_size(2.0)  # vertices all over
    R = trimesh.transformations.rotation_matrix(np.radians(10.0), [1, 0, 0])
    R[:3, 3] = [1.0, 2.0, 3.0]
    m.apply_transform(R)
    axis = R[:3, :3] @ [0, 0, 1.0]
    canal = R[:3, :3] @ [0, 22.5, 0] + R[:3, 3]
    f = vertebra_frame(m, canal, axis + [0.0, 0.05, 0.0])  # a rough axis is refined
    assert f["centre"] == pytest.approx(R[:3, 3], abs=0.05)
    assert f["F"][:, 2] == pytest.approx(axis, abs=1e-3)
    assert (f["width"], f["depth"], f["height"], f["body_to_tip"]) == pytest.approx((40.0, 30.0, 25.0, 60.0), abs=0.05)
