"""Per-vertebra meshes from the real TotalSegmentator CT label map (3 mm), in LPS mm."""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.errors import InputError
from lpguide.mri.labelmap import labelmap_to_meshes, read_labelmap
from lpguide.paths import shared_data_dir

LABELS = shared_data_dir() / "totalsegmentator-ct" / "example_ct_totalseg_labels.nii.gz"
needs_data = pytest.mark.skipif(not LABELS.is_file(), reason=f"shared data not found: {LABELS}")
LUMBAR = ["L1", "L2", "L3", "L4", "L5"]


@pytest.fixture(scope="module")
def meshes():
    return labelmap_to_meshes(LABELS, labels=LUMBAR)


@needs_data
def test_lumbar_meshes_are_watertight_and_plausible(meshes):
    """L1..L5: watertight, outward, 30-110 mm extents and 35-90 cm^3 volumes (adult lumbar)."""
    assert list(meshes) == LUMBAR
    for name, m in meshes.items():
        assert m.is_watertight and m.volume > 0, name
        assert np.all(m.extents >= 30) and np.all(m.extents <= 110), (name, m.extents)
        assert 35e3 <= m.volume <= 90e3, (name, m.volume)


@needs_data
def test_levels_ordered_cranial_to_caudal(meshes):
    """In LPS +z is superior: L1 lies above L2 ... above L5, about one vertebra (25-45 mm) apart."""
    z = np.array([meshes[k].centroid[2] for k in LUMBAR])
    steps = -np.diff(z)
    assert np.all(steps > 25) and np.all(steps < 45), z


@needs_data
def test_meshes_stay_within_the_mask_in_lps(meshes):
    """The RAS->LPS mapping is right: mesh vertices fall on (or next to) the label's voxels."""
    data, mri_T_voxel = read_labelmap(LABELS)
    voxel_T_mri = np.linalg.inv(mri_T_voxel)
    m = meshes["L3"]
    ijk = np.rint(m.vertices @ voxel_T_mri[:3, :3].T + voxel_T_mri[:3, 3]).astype(int)
    from scipy import ndimage

    near = ndimage.binary_dilation(data == 29, iterations=1)
    assert near[tuple(ijk.T)].mean() > 0.99


@needs_data
def test_default_labels_are_all_vertebrae_present():
    """labels=None returns every TotalSegmentator vertebra present, cranial to caudal."""
    got = labelmap_to_meshes(LABELS, upsample=2)
    assert list(got) == ["T11", "T12", "L1", "L2", "L3", "L4", "L5", "S1"]


def test_bad_label_map_inputs(tmp_path):
    """A missing path, a non-NIfTI file and an absent label each give a one-line InputError."""
    with pytest.raises(InputError, match="no such file"):
        labelmap_to_meshes(tmp_path / "missing.nii.gz")
    bad = tmp_path / "labels.nii.gz"
    bad.write_bytes(b"this is not a NIfTI file")
    with pytest.raises(InputError, match="labels.nii.gz") as err:
        labelmap_to_meshes(bad)
    assert "\n" not in str(err.value)
    if LABELS.is_file():
        with pytest.raises(InputError, match="not present"):
            labelmap_to_meshes(LABELS, labels={99: "L9"})
