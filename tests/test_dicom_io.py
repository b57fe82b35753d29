"""DICOM series writing and reading: exact geometry, slice sorting, and a one-line error per bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pydicom
import pytest
from pydicom.uid import generate_uid
from scipy.spatial.transform import Rotation

from lpguide.errors import InputError
from lpguide.mri.dicom_io import read_dicom_series, write_dicom_series
from lpguide.mri.segment import segment_dicom_to_files

SHAPE = (6, 10, 12)  # k, j, i


def _geometry(rotation: np.ndarray, spacing=(0.293, 0.4, 1.0), origin=(-10.5, 20.25, -100.125)):
    m = np.eye(4)
    m[:3, :3] = rotation * np.asarray(spacing)
    m[:3, 3] = origin
    return m


def _volume(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 4000, SHAPE).astype(np.float32)


def _write(folder, seed=0, rotation=None, **kw):
    rot = np.eye(3) if rotation is None else rotation
    m = kw.pop("mri_T_voxel", None)
    m = _geometry(rot) if m is None else m
    arr = _volume(seed)
    write_dicom_series(folder, arr, m, series_description="test", **kw)
    return arr, m


OBLIQUE = Rotation.from_euler("xyz", [20.0, -35.0, 50.0], degrees=True).as_matrix()


@pytest.mark.parametrize("rotation", [np.eye(3), OBLIQUE], ids=["axial", "oblique"])
def test_round_trip_geometry_and_pixels(tmp_path, rotation):
    """Spacing, origin, orientation and pixel values read back exactly (axial and oblique)."""
    arr, m = _write(tmp_path / "s", rotation=rotation)
    vol = read_dicom_series(tmp_path / "s")
    np.testing.assert_allclose(vol.mri_T_voxel, m, atol=1e-9)
    np.testing.assert_allclose(vol.spacing, [0.293, 0.4, 1.0], atol=1e-12)
    np.testing.assert_allclose(vol.direction, rotation, atol=1e-12)
    np.testing.assert_allclose(vol.origin, [-10.5, 20.25, -100.125], atol=1e-12)
    assert vol.array.dtype == np.float32 and vol.shape_ijk == (12, 10, 6)
    np.testing.assert_array_equal(vol.array, arr)
    ijk = np.array([[3.0, 4.0, 5.0]])
    np.testing.assert_allclose(vol.mri_to_voxel(vol.voxel_to_mri(ijk)), ijk, atol=1e-9)


def test_dicom_tags_follow_the_convention(tmp_path):
    """Orientation is (row dir = +i, column dir = +j), Pixel Spacing is [j, i], MR fields present."""
    rot = OBLIQUE
    _write(tmp_path / "s", rotation=rot)
    ds = pydicom.dcmread(sorted((tmp_path / "s").iterdir())[1])
    np.testing.assert_allclose([float(x) for x in ds.ImageOrientationPatient],
                               np.concatenate([rot[:, 0], rot[:, 1]]), atol=1e-13)
    assert [float(x) for x in ds.PixelSpacing] == [0.4, 0.293]
    assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
    assert ds.SOPClassUID == pydicom.uid.MRImageStorage and ds.InstanceNumber == 2
    assert (ds.Rows, ds.Columns) == (10, 12) and ds.BitsAllocated == 16
    for key in ("RepetitionTime", "EchoTime", "MagneticFieldStrength", "ScanningSequence",
                "SpacingBetweenSlices", "SliceThickness", "SliceLocation", "WindowCenter"):
        assert key in ds, key


def test_streamed_slices_with_rescale(tmp_path):
    """An iterator of slices writes the same series; Rescale Slope/Intercept are applied on read."""
    arr = _volume(1) * 0.5 - 100.0
    m = _geometry(np.eye(3))
    write_dicom_series(tmp_path / "s", (s for s in arr), m, series_description="stream",
                       n_slices=len(arr), rescale_slope=0.5, rescale_intercept=-100.0)
    vol = read_dicom_series(tmp_path / "s")
    np.testing.assert_allclose(vol.array, arr, atol=1e-4)
    assert "WindowWidth" in pydicom.dcmread(next((tmp_path / "s").iterdir()))


def test_slices_sorted_by_position_not_name(tmp_path):
    """Shuffled, renamed files are sorted along the slice normal."""
    arr, m = _write(tmp_path / "s", rotation=OBLIQUE)
    files = sorted((tmp_path / "s").iterdir())
    perm = np.random.default_rng(3).permutation(len(files))
    for f, p in zip(files, perm, strict=True):
        f.rename(f.with_name(f"x{p:03d}_{generate_uid()[-6:]}"))
    vol = read_dicom_series(tmp_path / "s")
    np.testing.assert_allclose(vol.mri_T_voxel, m, atol=1e-9)
    np.testing.assert_array_equal(vol.array, arr)


def test_reversed_stack_reads_as_the_same_geometry(tmp_path):
    """A stack written along -normal reads back with k along +normal and the same LPS voxels."""
    m = _geometry(np.eye(3))
    m[:3, 2] *= -1
    arr, _ = _write(tmp_path / "s", mri_T_voxel=m)
    vol = read_dicom_series(tmp_path / "s")
    np.testing.assert_array_equal(vol.array, arr[::-1])
    np.testing.assert_allclose(vol.voxel_to_mri([0, 0, 0]), m[:3, :3] @ [0, 0, 5] + m[:3, 3], atol=1e-9)


# ---------------------------------------------------------------------------- bad inputs


def _edit(path, **changes):
    ds = pydicom.dcmread(path)
    for key, value in changes.items():
        if value is None:
            delattr(ds, key)
        else:
            setattr(ds, key, value)
    ds.save_as(path, enforce_file_format=True)


def _case_missing_folder(d):
    shutil.rmtree(d)
    return d.name


def _case_empty_folder(d):
    for f in d.iterdir():
        f.unlink()
    return d.name


def _case_not_dicom(d):
    (d / "notes.txt").write_text("not an image\n")
    return "notes.txt"


def _case_no_pixel_data(d):
    _edit(d / "IM00003.dcm", PixelData=None)
    return "IM00003.dcm"


def _case_no_geometry(d):
    _edit(d / "IM00002.dcm", ImagePositionPatient=None)
    return "IM00002.dcm"


def _case_other_series(d):
    _write(d.parent / "other", seed=5)
    shutil.copy(d.parent / "other" / "IM00002.dcm", d / "zz_other.dcm")
    return "zz_other.dcm"


def _case_other_orientation(d):
    _edit(d / "IM00004.dcm", ImageOrientationPatient=[1, 0, 0, 0, 0.8, 0.6])
    return "IM00004.dcm"


def _case_other_spacing(d):
    _edit(d / "IM00005.dcm", PixelSpacing=[0.5, 0.5])
    return "IM00005.dcm"


def _case_other_size(d):
    uid = pydicom.dcmread(d / "IM00001.dcm").SeriesInstanceUID
    arr = np.zeros((2, 8, 8), np.float32)
    write_dicom_series(d.parent / "small", arr, _geometry(np.eye(3)), series_description="x",
                       series_uid=uid)
    shutil.copy(d.parent / "small" / "IM00001.dcm", d / "zz_small.dcm")
    return "zz_small.dcm"


def _case_missing_slice(d):
    (d / "IM00003.dcm").unlink()
    return "IM00002.dcm"


def _case_duplicate_position(d):
    shutil.copy(d / "IM00004.dcm", d / "dup.dcm")
    _edit(d / "dup.dcm", SOPInstanceUID=generate_uid())
    return "dup.dcm"


BAD = {
    "missing folder": (_case_missing_folder, "no such folder"),
    "empty folder": (_case_empty_folder, "empty"),
    "not DICOM": (_case_not_dicom, "not a DICOM file"),
    "no pixel data": (_case_no_pixel_data, "no pixel data"),
    "no geometry": (_case_no_geometry, "ImagePositionPatient"),
    "two series": (_case_other_series, "two series mixed"),
    "orientation": (_case_other_orientation, "Orientation"),
    "pixel spacing": (_case_other_spacing, "Pixel Spacing"),
    "image size": (_case_other_size, "image size"),
    "missing slice": (_case_missing_slice, "missing slice"),
    "duplicate": (_case_duplicate_position, "duplicate slice position"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_raises_one_line_input_error(tmp_path, case):
    """Each bad series gives an InputError naming the file/folder; segmentation leaves no output."""
    make, problem = BAD[case]
    d = tmp_path / "series"
    _write(d, rotation=OBLIQUE if case == "missing slice" else None)
    name = make(d)
    with pytest.raises(InputError) as err:
        read_dicom_series(d)
    msg = str(err.value)
    assert "\n" not in msg and name in msg and problem in msg, msg
    out = tmp_path / "seg"
    with pytest.raises(InputError):
        segment_dicom_to_files(d, out, progress=False)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".seg")]
