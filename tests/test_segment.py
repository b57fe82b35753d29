"""Synthetic MRI of a hand-made phantom -> bone segmentation, checked against the true bone mesh."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from lpguide.errors import UsageError
from lpguide.geometry.surface_distance import surface_distances
from lpguide.landmarks import Landmarks
from lpguide.mri.dicom_io import read_dicom_series
from lpguide.mri.segment import (
    bone_surface_mesh,
    bone_threshold_auto,
    mesh_to_point_cloud,
    segment_bone,
    segment_dicom_to_files,
)
from sim.mri import _NarrowBandSDF, _ramp, _strides, mri_geometry, mri_series_cached, synthesize_mri
from sim.phantom.model import Phantom


def _ellipsoid(center, radii, subdivisions=4) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    m.apply_scale(radii)
    m.apply_translation(center)
    return m


def small_phantom() -> Phantom:
    """A 70 x 60 x 50 mm tissue box with four convex 'bones' and a cylindrical dural sac."""
    tissue = trimesh.creation.box(extents=(70, 60, 50))
    skin = tissue.submesh([np.flatnonzero(tissue.face_normals[:, 1] > 0.9)], append=True)
    sac = trimesh.creation.cylinder(radius=5.0, height=40.0, sections=96)
    sac.apply_translation((0, 2, 0))
    spinous = trimesh.creation.capsule(height=10.0, radius=3.0, count=[48, 48])
    spinous.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    spinous.apply_translation((0, 17, 2))
    bones = {
        "L2": _ellipsoid((10, 5, 8), (4, 3, 5), 3),
        "L3": _ellipsoid((0, -14, 0), (14, 9, 10)),  # 2 mm from the dural sac
        "L4": spinous,
        "L5": _ellipsoid((-10, 5, -8), (4, 3, 5), 3),
    }
    return Phantom(name="test-small", bones=bones, tissue=tissue, skin=skin, dural_sac=sac,
                   landmarks=Landmarks(), params={"kind": "unit-test"})


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return small_phantom()


@pytest.fixture(scope="module")
def mri(phantom, tmp_path_factory):
    out = tmp_path_factory.mktemp("mri") / "small"
    series = synthesize_mri(phantom, out, progress=False)
    return series, read_dicom_series(series), json.loads((out / "mri.json").read_text())


def test_synthetic_mri_geometry_and_classes(phantom, mri):
    """Default voxel size, FOV = tissue + margin, and air < CSF < soft tissue < bone at class cores."""
    _, vol, info = mri
    np.testing.assert_allclose(vol.spacing, [0.293, 0.293, 1.0], atol=1e-9)
    lo, hi = vol.bounds_mri()
    assert np.all(lo <= phantom.tissue.bounds[0] - 4.7) and np.all(hi >= phantom.tissue.bounds[1] + 4.7)
    a = vol.array

    def at(p):
        i, j, k = np.rint(vol.mri_to_voxel(p)).astype(int)
        return float(np.median(a[k - 1:k + 2, j - 3:j + 4, i - 3:i + 4]))

    air, csf, soft, bone = at([0, 0, 27]), at([0, 2, 0]), at([-25, -10, 10]), at([0, -14, 0])
    assert air < 0.1 * soft and csf < 0.5 * soft and bone > 1.6 * soft, (air, csf, soft, bone)
    classes = info["intensity_model"]["classes"]
    assert classes["bone"] > classes["soft_tissue"] > classes["csf"] > classes["air"]
    assert info["noise"]["sigma"] == 20.0 and info["params"]["spacing"] == [0.293, 0.293, 1.0]


def test_narrow_band_equals_brute_force_signed_distance(phantom):
    """The coarse-to-fine narrow band gives the same ramp as the exact SDF at every voxel."""
    m, (ni, nj, nk) = mri_geometry(phantom)
    w = 2.0
    for mesh in (phantom.bones["L3"], phantom.bones["L4"], phantom.tissue):
        nb = _NarrowBandSDF(mesh, m)
        for k in range(2, nk, 13):
            full = np.full((nj, ni), 1e6, np.float32)
            got = nb.slice_values(k, (nj, ni), w / 2, _strides(0.293))
            if got is not None:
                j0, i0, v = got
                full[j0:j0 + v.shape[0], i0:i0 + v.shape[1]] = v
            jj, ii = np.meshgrid(np.arange(nj), np.arange(ni), indexing="ij")
            pts = np.stack([ii * nb.h[0], jj * nb.h[1], np.full(ii.shape, k * nb.h[2])], -1)
            sd = nb.scene.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32)),
                                                  nsamples=5).numpy()
            np.testing.assert_allclose(_ramp(full, w), _ramp(sd, w), atol=1e-5)
            if mesh is phantom.tissue:  # the optional interpolated skin stays close
                fast = np.full((nj, ni), 1e6, np.float32)
                got = nb.slice_values(k, (nj, ni), w / 2, _strides(0.293), interpolate_last=True)
                if got is not None:
                    j0, i0, v = got
                    fast[j0:j0 + v.shape[0], i0:i0 + v.shape[1]] = v
                err = np.abs(_ramp(fast, w) - _ramp(sd, w)) * w  # mm
                assert err.max() < 0.5 and err.mean() < 0.01


def test_auto_threshold_between_soft_tissue_and_bone(mri):
    """The automatic threshold lies between the soft-tissue and bone classes, near their midpoint."""
    _, vol, info = mri
    c = info["intensity_model"]["classes"]
    t = bone_threshold_auto(vol)
    assert c["soft_tissue"] < t < c["bone"]
    assert abs(t - (c["soft_tissue"] + c["bone"]) / 2) < 0.05 * (c["bone"] - c["soft_tissue"])


def test_segmented_surface_matches_true_bone(phantom, mri):
    """Marching cubes at the auto threshold: ASSD <= 0.3 mm, p95 <= 1.0 mm, watertight, outward."""
    _, vol, _ = mri
    mesh = bone_surface_mesh(vol)
    assert mesh.is_watertight and mesh.volume > 0
    d = surface_distances(mesh, phantom.bone_mesh(), n_samples=100_000)
    assert d["assd_mm"] <= 0.3 and d["p95_mm"] <= 1.0, d
    assert abs(mesh.volume - phantom.bone_mesh().volume) < 0.03 * phantom.bone_mesh().volume


def test_island_removal_drops_a_speck(mri):
    """A small bright speck in soft tissue is removed from the mask and from the surface."""
    _, vol, _ = mri
    v2 = type(vol)(vol.array.copy(), vol.mri_T_voxel, dict(vol.meta))
    i, j, k = np.rint(v2.mri_to_voxel([-25.0, -10.0, 10.0])).astype(int)
    v2.array[k - 1:k + 2, j - 5:j + 6, i - 5:i + 6] = 1200.0  # ~3 x 3.2 x 3.2 mm = 27 mm^3
    speck = np.zeros(v2.array.shape, bool)
    speck[k - 1:k + 2, j - 5:j + 6, i - 5:i + 6] = True
    mask, t = segment_bone(v2, min_island_mm3=50.0)
    assert not mask[speck].any() and mask.sum() > 1000
    mask0, _ = segment_bone(v2, t, min_island_mm3=0.0)
    assert mask0[speck].all()
    mesh = bone_surface_mesh(v2, t, min_island_mm3=50.0)
    assert np.linalg.norm(mesh.vertices - [-25.0, -10.0, 10.0], axis=1).min() > 5.0


def test_segment_dicom_to_files_writes_outputs(mri, tmp_path):
    """bone.stl, bone.pcd (points with normals) and segment.json are written."""
    series, _, _ = mri
    info = segment_dicom_to_files(series, tmp_path / "seg", progress=False)
    assert {p.name for p in (tmp_path / "seg").iterdir()} == {"bone.stl", "bone.pcd", "segment.json",
                                                          ".lpguide-output.json"}
    assert info["threshold_source"] == "auto" and info["voxel_size_mm"] == pytest.approx([0.293, 0.293, 1.0])
    pcd = o3d.io.read_point_cloud(str(tmp_path / "seg" / "bone.pcd"))
    assert pcd.has_normals() and abs(len(pcd.points) - info["surface_area_mm2"]) < 0.02 * info["surface_area_mm2"]
    again = segment_dicom_to_files(series, tmp_path / "seg", threshold=900.0, progress=False)
    assert again["threshold_source"] == "override" and again["threshold"] == 900.0


def test_point_cloud_normals_point_outward():
    """Sampled normals of a sphere point away from its centre."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    pcd = mesh_to_point_cloud(sphere, spacing_mm=1.0)
    p, n = np.asarray(pcd.points), np.asarray(pcd.normals)
    assert len(p) == pytest.approx(sphere.area, rel=0.05)
    assert np.all(np.einsum("ij,ij->i", p, n) > 0)


def test_oblique_synthetic_mri_segments_accurately(phantom, tmp_path):
    """An oblique acquisition segments as accurately (geometry via mri_T_voxel)."""
    rot = Rotation.from_euler("xyz", [15.0, -20.0, 30.0], degrees=True).as_matrix()
    box = np.array([[-20.0, -27.0, -14.0], [20.0, 28.0, 14.0]])
    series = synthesize_mri(phantom, tmp_path / "obl", orientation=rot, fov_box=box, progress=False)
    vol = read_dicom_series(series)
    np.testing.assert_allclose(vol.direction, rot, atol=1e-9)
    inside = [phantom.bones["L3"], phantom.bones["L4"]]  # fully inside the box
    mesh = bone_surface_mesh(vol)
    parts = [p for p in mesh.split(only_watertight=False) if abs(p.volume) > 300]
    d = surface_distances(trimesh.util.concatenate(parts), trimesh.util.concatenate(inside),
                          n_samples=50_000)
    assert d["assd_mm"] <= 0.3 and d["p95_mm"] <= 1.0, d


def test_cache_reuses_and_keys_on_parameters(phantom, tmp_path):
    """The cache returns the same complete entry for the same parameters and a new one otherwise."""
    kw = dict(spacing=(1.0, 1.0, 1.0), noise_sigma=5.0, progress=False)
    a = mri_series_cached(phantom, tmp_path, **kw)
    stamp = (a.parent / "mri.json").stat().st_mtime_ns
    assert mri_series_cached(phantom, tmp_path, **kw) == a
    assert (a.parent / "mri.json").stat().st_mtime_ns == stamp
    b = mri_series_cached(phantom, tmp_path, **{**kw, "noise_sigma": 6.0})
    assert b != a and (b.parent / "mri.json").is_file()
    assert not [p for p in tmp_path.rglob("*") if ".partial-" in p.name or ".building-" in p.name]
    # entries of the project's cache: listed, in its size limit, removed by ``lpguide cache clear``
    from lpguide import cache

    assert sorted(e.kind for e in cache.entries(tmp_path)) == ["mri-series", "mri-series"]
    assert cache.clear_cache(tmp_path) and not a.exists() and not b.exists()


def test_cache_off_synthesizes_the_same_series_into_the_callers_scratch(phantom, tmp_path, monkeypatch):
    """With the cache off the series is made in the caller's scratch folder, file for file the
    cached one (the UIDs too); without a scratch folder, a one-line error."""
    from lpguide.errors import LpguideError

    kw = dict(spacing=(1.0, 1.0, 1.0), noise_sigma=5.0, progress=False)
    cached_series = mri_series_cached(phantom, tmp_path / "cache", **kw)
    monkeypatch.setenv("LPGUIDE_CACHE_MAX_GB", "0")
    with pytest.raises(LpguideError, match="scratch"):
        mri_series_cached(phantom, tmp_path / "off", **kw)
    got = mri_series_cached(phantom, tmp_path / "off", scratch=tmp_path / "scratch", **kw)
    assert got == tmp_path / "scratch" / "dicom" and not (tmp_path / "off").exists()
    names = sorted(p.name for p in cached_series.iterdir())
    assert names == sorted(p.name for p in got.iterdir()) and names
    assert all((cached_series / n).read_bytes() == (got / n).read_bytes() for n in names)


def test_surface_distances_of_concentric_spheres():
    """Spheres of radius 10 and 11 mm are 1 mm apart everywhere."""
    a = trimesh.creation.icosphere(subdivisions=5, radius=10.0)
    b = trimesh.creation.icosphere(subdivisions=5, radius=11.0)
    d = surface_distances(a, b, n_samples=20_000)
    assert d["assd_mm"] == pytest.approx(1.0, abs=0.02)
    assert d["hausdorff_mm"] == pytest.approx(1.0, abs=0.05) and d["p95_mm"] <= d["hausdorff_mm"]
    assert set(d) >= {"assd_mm", "p95_mm", "hausdorff_mm", "a_to_b_mean_mm", "b_to_a_mean_mm"}


# -----------------------------------------------------------------------------------------------
# the T1 appearance: bright marrow in a dark cortical shell


@pytest.fixture(scope="module")
def mri_t1(phantom, tmp_path_factory):
    out = tmp_path_factory.mktemp("mri") / "small-t1"
    series = synthesize_mri(phantom, out, appearance="t1", progress=False)
    return series, read_dicom_series(series), json.loads((out / "mri.json").read_text())


def test_t1_mri_has_a_dark_cortex_over_bright_marrow(phantom, mri_t1):
    """Inside the large bone: marrow about twice the soft tissue in its core, the cortex (0.5 mm
    under the surface, facing along the slices' plane) darker than CSF; mri.json says so."""
    _, vol, info = mri_t1
    a = vol.array

    def at(p, dj=3):
        i, j, k = np.rint(vol.mri_to_voxel(p)).astype(int)
        return float(np.median(a[k, j - dj:j + dj + 1, i - 1:i + 2]))

    # L3: an ellipsoid at (0, -14, 0), radii (14, 9, 10): its surface along -y at y = -23
    soft, marrow, cortex, csf = at([-25, -10, 10]), at([0, -14, 0]), at([0, -22.5, 0], dj=0), at([0, 2, 0])
    assert marrow > 1.7 * soft and cortex < csf < 0.5 * soft, (soft, marrow, cortex, csf)
    model = info["intensity_model"]
    assert model["appearance"] == "t1" and model["cortex_mm"] == 1.0
    assert model["classes"]["marrow"] > model["classes"]["soft_tissue"] > model["classes"]["cortex"]
    assert info["params"]["appearance"] == "t1"


def test_the_bone_contrast_is_measured(mri, mri_t1):
    """The ideal MRI's bone is bright to its surface, the T1 one's marrow sits in a dark shell."""
    found = {}
    for name, (_, vol, _) in (("ideal", mri), ("t1", mri_t1)):
        stats = {}
        bone_surface_mesh(vol, stats=stats)
        found[name] = (stats["contrast"], stats["contrast_measure"])
    assert found["ideal"][0] == "bright" and found["ideal"][1] > 0.0, found
    assert found["t1"][0] == "cortex" and found["t1"][1] < -0.5, found


def test_t1_mri_segments_to_the_cortex_outer_surface(phantom, mri_t1):
    """On the T1 MRI the cortex method finds the true surface (measured: ASSD 0.09 mm, p95 0.20 mm;
    0.11 / 0.25 mm on kyoto-lp2a); the bright-bone iso-surface finds the marrow, a cortex inside,
    and loses the small bones whose marrow is under the island size (measured: ASSD 2.3 mm)."""
    _, vol, _ = mri_t1
    truth = phantom.bone_mesh()
    mesh = bone_surface_mesh(vol)
    assert mesh.is_watertight and mesh.volume > 0
    d = surface_distances(mesh, truth, n_samples=100_000)
    assert d["assd_mm"] <= 0.2 and d["p95_mm"] <= 0.5, d
    assert abs(mesh.volume - truth.volume) < 0.05 * truth.volume
    naive = surface_distances(bone_surface_mesh(vol, contrast="bright"), truth, n_samples=100_000)
    assert naive["assd_mm"] > 0.8, naive


def test_segment_dicom_to_files_records_the_contrast(mri_t1, tmp_path):
    """segment.json says which contrast was used and whether it was measured or asked for."""
    series, _, _ = mri_t1
    info = segment_dicom_to_files(series, tmp_path / "seg", progress=False)
    assert info["contrast"] == "cortex" and info["contrast_source"] == "measured"
    assert info["cortex_level"] < info["cortex_threshold"] < 600.0
    forced = segment_dicom_to_files(series, tmp_path / "seg2", progress=False, contrast="bright")
    assert forced["contrast"] == "bright" and forced["contrast_source"] == "override"
    assert forced["contrast_measure"] < -0.5  # measured even when set: the image contradicts it
    with pytest.raises(UsageError, match="bone contrast 'dark'"):
        bone_surface_mesh(read_dicom_series(series), contrast="dark")


def test_a_contrast_set_against_the_image_is_named(mri, mri_t1):
    """The marrow of a T1 MRI segmented as bright bone (pipeline.mri_contrast bright), and the
    ideal MRI segmented as a cortex, are problems; a measured contrast, a setting the measure
    agrees with, and a measure within the margin of the boundary are not."""
    from lpguide.mri.segment import CORTEX_BELOW, contrast_contradiction

    measures = {}
    for name, (_, vol, _) in (("ideal", mri), ("t1", mri_t1)):
        stats = {}
        bone_surface_mesh(vol, stats=stats, contrast="bright")
        measures[name] = stats["contrast_measure"]
    t1, ideal = measures["t1"], measures["ideal"]
    problem = contrast_contradiction("bright", t1, "setting")
    assert "segmented as bright bone" in problem and "marrow" in problem and "\n" not in problem
    assert "segmented as a cortex" in contrast_contradiction("cortex", ideal, "setting")
    assert contrast_contradiction("bright", t1, "measured") == ""
    assert contrast_contradiction("cortex", t1, "setting") == ""
    assert contrast_contradiction("bright", ideal, "setting") == ""
    assert contrast_contradiction("bright", CORTEX_BELOW - 0.1, "setting") == ""
    assert contrast_contradiction("bright", float("nan"), "setting") == ""


def test_unknown_mri_appearance_is_refused(phantom, tmp_path):
    with pytest.raises(UsageError, match="mri appearance 'pd'"):
        synthesize_mri(phantom, tmp_path / "x", appearance="pd", progress=False)
    assert not (tmp_path / "x").exists()
