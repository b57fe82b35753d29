"""The procedural kyoto-lp2a bones: closed parts, clearances, gaps, canal, curves, seeds."""

from __future__ import annotations

import manifold3d
import numpy as np
import pytest
from scipy.spatial import cKDTree

from lpguide.anatomy import spinous_tip
from lpguide.geometry.raycast import MeshScene
from sim.phantom.kyoto import (
    LEVELS,
    build_kyoto_bones,
    kyoto_canal_centreline,
    kyoto_layout,
    load_kyoto_params,
)

COARSE = {"mesh": {"voxel_mm": 1.2}}  # fast meshes for the seed tests (same code path)


@pytest.fixture(scope="module")
def nominal():
    """The nominal model at full resolution, with its layout."""
    return build_kyoto_bones(), kyoto_layout()


def _manifold(m) -> manifold3d.Manifold:
    return manifold3d.Manifold(manifold3d.Mesh(np.asarray(m.vertices, np.float32),
                                               np.asarray(m.faces, np.uint32)))


def _local(lay: dict, i: int, p: np.ndarray) -> np.ndarray:
    """mri points -> local frame of part ``i`` (unscaled mm)."""
    return (p - lay["origin"][i]) @ lay["rotation"][i] / lay["scale"]


def test_params_file():
    """The parameter file loads, is nominal by default and lists the six levels."""
    p = load_kyoto_params()
    assert p["seed"] is None and p["levels"] == list(LEVELS)
    assert len(p["interspinous_gap_mm"]) == 5 and "variation" in p


def test_parts_closed(nominal):
    """All six parts are watertight, outward-oriented, one component, with a sane size."""
    bones, _ = nominal
    assert list(bones) == list(LEVELS)
    for k, m in bones.items():
        assert m.is_watertight and m.is_winding_consistent, k
        assert m.volume > 0 and m.body_count == 1, k
        assert 1e4 < m.volume < 2e5 and 1e4 < len(m.faces) < 1e5, k


def test_parts_do_not_touch(nominal):
    """Adjacent parts do not intersect and keep the facet joint gap (1-3 mm) between them."""
    bones, lay = nominal
    gap = lay["params"]["facet"]["gap_mm"]
    ms = [_manifold(bones[k]) for k in LEVELS]
    for a, b in zip(ms[:-1], ms[1:], strict=True):
        assert (a ^ b).volume() < 1e-6
        assert gap - 0.2 < a.min_gap(b, 5.0) < 3.0
    for i in range(4):  # next-but-one parts are far apart
        assert ms[i].min_gap(ms[i + 2], 5.0) >= 5.0


def test_interspinous_gaps(nominal):
    """Spinous gaps on the meshes match the design, lie in 10-30 mm and widen caudally."""
    bones, lay = nominal
    want = np.asarray(lay["params"]["interspinous_gap_mm"])
    regions = []
    for i, k in enumerate(LEVELS):
        v = bones[k].vertices
        regions.append(v[_local(lay, i, v)[:, 1] >= lay["gap_from_y_mm"][i]])
    got = np.array([cKDTree(b).query(a)[0].min() for a, b in zip(regions[:-1], regions[1:], strict=True)])
    np.testing.assert_allclose(got, want, atol=0.6)
    assert np.all((got > 10.0) & (got < 30.0))
    assert np.all(np.diff(got) > -0.3)
    assert np.all((lay["spinous_height_mm"] > 10.0) & (lay["spinous_height_mm"] < 22.0))


def test_canal_is_a_hole(nominal):
    """Each part has one through hole; the canal centreline is clear, each ring closed."""
    bones, lay = nominal
    for k in LEVELS:
        assert _manifold(bones[k]).genus() == 1, k
    scene = MeshScene(bones)
    c = kyoto_canal_centreline()
    t = np.linspace(0.0, 1.0, 40)[:, None]
    line = np.vstack([a + t * (b - a) for a, b in zip(c[:-1], c[1:], strict=True)])
    assert scene.signed_distance(line).min() > 4.0  # outside all bone, >= 4 mm from it
    assert scene.signed_distance(lay["canal_centre"]).min() > 5.0
    for i, k in enumerate(LEVELS):  # rays across the canal at mid-height meet its own ring
        one = MeshScene(bones[k])
        R = lay["rotation"][i]
        dirs = np.array([R[:, 0], -R[:, 0], R[:, 1], -R[:, 1]])
        dist, _ = one.first_hit(np.repeat(lay["canal_centre"][i][None], 4, 0), dirs)
        assert np.all((dist > 5.0) & (dist < 25.0)), (k, dist)


def test_spinous_tips_and_lordosis(nominal):
    """Tips are the most posterior points, and tips and bodies trace a posteriorly concave curve."""
    bones, lay = nominal
    tips = np.array([spinous_tip(bones[k]) for k in LEVELS])
    for i, k in enumerate(LEVELS):
        assert tips[i, 1] >= bones[k].vertices[:, 1].max() - 1e-6
        assert abs(tips[i, 0]) < 3.0
    assert np.all(np.diff(tips[:, 2]) < 0)

    def sagitta(p):  # posterior offset of the chord L1-L5 from the L3 point (> 0: concave)
        f = (p[2, 2] - p[0, 2]) / (p[4, 2] - p[0, 2])
        return p[0, 1] + f * (p[4, 1] - p[0, 1]) - p[2, 1]

    assert sagitta(tips) > 1.5 and sagitta(lay["origin"]) > 4.0
    # the S1 endplate is tilted anteriorly (lordotic) relative to L1, by about the total
    z1, zs = lay["rotation"][0][:, 2], lay["rotation"][5][:, 2]
    assert zs[1] < z1[1]
    ang = np.degrees(np.arccos(np.clip(z1 @ zs, -1, 1)))
    assert abs(ang - lay["params"]["lordosis"]["total_deg"]) < 2.0


def test_seeds():
    """Same seed -> identical meshes; another seed -> different; variation within its ranges."""
    a = build_kyoto_bones(COARSE, seed=11)
    b = build_kyoto_bones(COARSE, seed=11)
    c = build_kyoto_bones(COARSE, seed=12)
    for k in LEVELS:
        assert a[k].is_watertight and a[k].body_count == 1
        np.testing.assert_array_equal(a[k].vertices, b[k].vertices)
        np.testing.assert_array_equal(a[k].faces, b[k].faces)
    assert any(a[k].vertices.shape != c[k].vertices.shape or not np.allclose(a[k].vertices, c[k].vertices)
               for k in LEVELS)
    v = [kyoto_layout(seed=s)["variation"] for s in range(8)]
    assert all(abs(x["scale"] - 1.0) <= 0.08 and abs(x["scoliosis_cobb_add_deg"]) <= 10.0 for x in v)
    assert len({round(x["scale"], 6) for x in v}) == 8
    assert kyoto_layout()["variation"]["scale"] == 1.0  # seed null = nominal


def test_scoliosis_moves_midline():
    """A Cobb angle bends the midline laterally toward +x (patient left) for positive angles."""
    flat = kyoto_layout()
    assert np.abs(flat["origin"][:, 0]).max() < 1e-9 and np.abs(flat["spinous_tip"][:, 0]).max() < 1e-9
    for cobb in (10.0, -10.0):
        lay = kyoto_layout({"scoliosis": {"cobb_deg": cobb}})
        assert np.sign(cobb) * lay["origin"][2, 0] > 2.0
        assert np.sign(cobb) * lay["spinous_tip"][2, 0] > 2.0
    bones = build_kyoto_bones(_merge(COARSE, {"scoliosis": {"cobb_deg": 10.0}}))
    assert spinous_tip(bones["L3"])[0] > 2.0


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    out.update(b)
    return out
