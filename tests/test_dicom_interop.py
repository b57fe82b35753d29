"""Our DICOM series as an independent reader (ITK/GDCM, what 3D Slicer uses) sees it."""

import numpy as np
import pytest

from lpguide.geometry.transforms import from_euler_deg
from lpguide.mri.dicom_io import read_dicom_series, write_dicom_series

sitk = pytest.importorskip("SimpleITK")


def _geometry(spacing, R, origin):
    T = np.eye(4)
    T[:3, :3] = R @ np.diag(spacing)
    T[:3, 3] = origin
    return T


@pytest.mark.parametrize("angles", [(0, 0, 0), (12.0, -7.0, 25.0)])
def test_itk_reads_one_volume_with_our_geometry(tmp_path, angles):
    """ITK groups the files into one series and reads spacing, origin, direction and voxels as written."""
    rng = np.random.default_rng(0)
    vol = rng.integers(0, 4000, size=(7, 12, 10)).astype(np.uint16)  # [k, j, i]
    R = from_euler_deg(angles)[:3, :3]
    T = _geometry((0.293, 0.4, 1.0), R, (-20.5, 13.25, 101.0))
    write_dicom_series(tmp_path, vol, T, series_description="interop", uid_seed="interop")
    ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(tmp_path))
    assert len(ids) == 1
    files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(tmp_path), ids[0])
    img = sitk.ReadImage(files)
    np.testing.assert_allclose(img.GetSpacing(), (0.293, 0.4, 1.0), atol=1e-5)
    np.testing.assert_allclose(img.GetOrigin(), T[:3, 3], atol=1e-4)
    np.testing.assert_allclose(np.array(img.GetDirection()).reshape(3, 3), R, atol=1e-5)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img), vol)
    ours = read_dicom_series(tmp_path)
    np.testing.assert_allclose(ours.mri_T_voxel, T, atol=1e-5)
