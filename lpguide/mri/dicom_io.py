"""Read and write single-frame DICOM image series (one file per slice) in the ``mri`` frame.

Geometry follows the DICOM convention: Image Orientation (Patient) holds the LPS direction of
increasing column index ``i`` (first three numbers), then of increasing row index ``j``; Pixel
Spacing is ``[row spacing, column spacing]`` = ``[spacing along j, spacing along i]`` in mm; Image
Position (Patient) is the LPS position (mm) of the centre of the first transmitted pixel
``(i, j) = (0, 0)`` of each slice. A :class:`~lpguide.mri.volume.Volume` carries the same geometry
as one 4x4 ``mri_T_voxel``.

The writer streams: it takes the slices one at a time (any iterable of 2-D arrays) so that a large
synthetic volume never has to exist in memory. The reader validates the folder and names the file
and the problem in an :class:`~lpguide.errors.InputError` for every inconsistency.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pydicom
from pydicom.dataset import FileMetaDataset
from pydicom.errors import InvalidDicomError
from pydicom.uid import (
    PYDICOM_IMPLEMENTATION_UID,
    CTImageStorage,
    ExplicitVRLittleEndian,
    MRImageStorage,
    generate_uid,
)
from pydicom.valuerep import format_number_as_ds

from lpguide.errors import InputError, UsageError
from lpguide.mri.volume import Volume

__all__ = ["read_dicom_series", "write_dicom_series", "DEFAULT_MR_PARAMS"]

#: MR acquisition attributes written by default: a T1-weighted 3-D turbo spin echo at 3 T.
DEFAULT_MR_PARAMS: dict = {
    "ScanningSequence": "SE",
    "SequenceVariant": "SK",
    "ScanOptions": "",
    "MRAcquisitionType": "3D",
    "SequenceName": "T1_TSE3D_TWIN",
    "RepetitionTime": 600.0,  # ms
    "EchoTime": 12.0,  # ms
    "EchoTrainLength": 4,
    "InversionTime": None,
    "FlipAngle": 90.0,  # deg
    "MagneticFieldStrength": 3.0,  # T
    "ImagingFrequency": 127.74,  # MHz
    "ImagedNucleus": "1H",
    "NumberOfAverages": 1.0,
    "PixelBandwidth": 200.0,  # Hz/px
    "ReceiveCoilName": "SPINE",
}

_ORIENT_TOL = 1e-4  # direction cosines
_SPACING_TOL = 1e-4  # mm
_POS_TOL = 1e-3  # mm, slice positions


def _ds(x: float) -> str:
    """A float as a valid DICOM Decimal String (at most 16 characters, full precision if it fits)."""
    s = repr(float(x))
    return s if len(s) <= 16 else format_number_as_ds(float(x))


def _check_geometry(mri_T_voxel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split ``mri_T_voxel`` into unit direction cosines (3, 3), spacing (3,), origin (3,)."""
    m = np.asarray(mri_T_voxel, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise UsageError("mri_T_voxel must be a finite 4x4 matrix")
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    if np.any(spacing <= 0):
        raise UsageError(f"mri_T_voxel has a zero voxel size: {spacing.tolist()}")
    d = m[:3, :3] / spacing
    if abs(d[:, 0] @ d[:, 1]) > 1e-6:
        raise UsageError("mri_T_voxel: the i and j axes (row and column directions) are not orthogonal")
    normal = np.cross(d[:, 0], d[:, 1])
    if abs(abs(normal @ d[:, 2]) - 1.0) > 1e-6:
        raise UsageError("mri_T_voxel: the slice axis k is not normal to the image plane (sheared)")
    return d, spacing, m[:3, 3].copy()


def _uid(seed: str | None, *parts: object) -> str:
    if seed is None:
        return generate_uid()
    return generate_uid(entropy_srcs=[str(seed), *map(str, parts)])


def write_dicom_series(
    out_dir: str | Path,
    slices: np.ndarray | Iterable[np.ndarray],
    mri_T_voxel: np.ndarray,
    *,
    series_description: str,
    modality: str = "MR",
    n_slices: int | None = None,
    patient_name: str = "Twin^Lumbar",
    patient_id: str = "LPGUIDE-TWIN",
    patient_sex: str = "O",
    patient_birth_date: str = "",
    patient_position: str = "HFS",
    study_description: str = "lpguide lumbar spine",
    study_id: str = "1",
    series_number: int = 1,
    study_uid: str | None = None,
    series_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    uid_seed: str | None = None,
    rescale_slope: float = 1.0,
    rescale_intercept: float = 0.0,
    window: tuple[float, float] | None = None,
    mr_params: dict | None = None,
    manufacturer: str = "lpguide",
    content_datetime: _dt.datetime | None = None,
    file_prefix: str = "IM",
    progress: bool = False,
) -> list[Path]:
    """Write a volume as one single-frame DICOM file per slice (Explicit VR Little Endian, uint16).

    Parameters
    ----------
    out_dir : folder to write into; created if missing, must not already hold files.
    slices : a 3-D array indexed ``[k, j, i]``, or any iterable yielding the 2-D slices ``[j, i]``
        in order of increasing ``k`` (consumed one at a time, so memory stays bounded). Values are
        physical intensities; the stored value is ``round((value - intercept) / slope)`` clipped to
        ``0..65535``.
    mri_T_voxel : (4, 4) maps voxel ``(i, j, k, 1)`` to LPS mm. Its i and j columns must be
        orthogonal and its k column along the slice normal (either sign).
    series_description : DICOM Series Description.
    modality : ``"MR"`` (MR Image Storage, with the MR acquisition attributes) or ``"CT"``.
    n_slices : number of slices when ``slices`` is an iterator (for the progress bar only).
    uid_seed : if given, every UID is derived from it deterministically (reproducible output);
        otherwise UIDs are random (:func:`pydicom.uid.generate_uid`). Explicit ``study_uid``,
        ``series_uid`` and ``frame_of_reference_uid`` take precedence.
    rescale_slope, rescale_intercept : Rescale Slope / Intercept (physical = stored * slope +
        intercept). Written for CT always; for MR only when not the identity.
    window : (center, width) of the display window, in physical units. If None it is set from the
        0.5 and 99.5 percentiles of the data (for an iterator: by patching the files afterwards).
    mr_params : MR attributes overriding :data:`DEFAULT_MR_PARAMS` (keyword -> value, None drops).
    content_datetime : Study/Series/Content date and time (default: now).
    file_prefix : file names are ``{file_prefix}{k+1:05d}.dcm``.
    progress : show a tqdm progress bar.

    Returns
    -------
    The written file paths, in slice order.
    """
    out_dir = Path(out_dir)
    d, spacing, origin = _check_geometry(mri_T_voxel)
    modality = modality.upper()
    if modality not in ("MR", "CT"):
        raise UsageError(f"modality must be 'MR' or 'CT', got {modality!r}")
    if rescale_slope == 0 or not np.isfinite(rescale_slope):
        raise UsageError("rescale_slope must be a non-zero finite number")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise InputError(out_dir, "output folder is not empty; refusing to mix series")
    out_dir.mkdir(parents=True, exist_ok=True)

    is_array = isinstance(slices, np.ndarray)
    if is_array:
        if slices.ndim != 3:
            raise UsageError(f"slices: expected a 3-D array [k, j, i], got shape {slices.shape}")
        n_slices = slices.shape[0]
        if window is None:
            window = _window_from_values(slices[:: max(1, slices.shape[0] // 32)])
    header = _series_header(
        modality, d, spacing, content_datetime or _dt.datetime.now(), mr_params,
        study_uid=study_uid or _uid(uid_seed, "study"), series_uid=series_uid or _uid(uid_seed, "series"),
        for_uid=frame_of_reference_uid or _uid(uid_seed, "frame-of-reference"),
        manufacturer=manufacturer, study_description=study_description,
        series_description=series_description, patient=(patient_name, patient_id,
                                                        patient_birth_date, patient_sex),
        patient_position=patient_position, study_id=study_id, series_number=series_number,
        window=window, rescale=(rescale_slope, rescale_intercept))
    hist = np.zeros(65536, np.int64) if window is None else None

    it: Iterable[np.ndarray] = slices
    if progress:
        from lpguide.progress import progress as progress_bar

        it = progress_bar(slices, total=n_slices, desc="write DICOM", unit="slice")

    step = mri_T_voxel[:3, :3] @ np.array([0.0, 0.0, 1.0])
    normal = np.cross(d[:, 0], d[:, 1])
    paths: list[Path] = []
    shape = None
    for k, sl in enumerate(it):
        sl = np.asarray(sl)
        if sl.ndim != 2:
            raise UsageError(f"slice {k}: expected a 2-D array [j, i], got shape {sl.shape}")
        if shape is None:
            shape = sl.shape
        elif sl.shape != shape:
            raise UsageError(f"slice {k}: shape {sl.shape} differs from the first slice's {shape}")
        stored = np.rint((sl.astype(np.float64, copy=False) - rescale_intercept) / rescale_slope)
        stored = np.clip(stored, 0, 65535).astype(np.uint16)
        if hist is not None:
            hist += np.bincount(stored.ravel(), minlength=65536)
        ipp = origin + k * step
        sop_uid = _uid(uid_seed, "sop", k) if uid_seed is not None else generate_uid()
        ds = _slice_dataset(header, k, stored, ipp, ipp @ normal, sop_uid)
        path = out_dir / f"{file_prefix}{k + 1:05d}.dcm"
        pydicom.dcmwrite(path, ds, enforce_file_format=True)
        paths.append(path)

    if not paths:
        raise UsageError("write_dicom_series: no slices given")
    if hist is not None:
        _patch_window(paths, hist, rescale_slope, rescale_intercept)
    return paths


def _series_header(modality: str, d: np.ndarray, spacing: np.ndarray, when: _dt.datetime,
                   mr_params: dict | None, *, study_uid: str, series_uid: str, for_uid: str,
                   manufacturer: str, study_description: str, series_description: str,
                   patient: tuple[str, str, str, str], patient_position: str, study_id: str,
                   series_number: int, window: tuple[float, float] | None,
                   rescale: tuple[float, float]) -> dict:
    """The attributes every slice of the series shares, in the order they are set."""
    date, time = when.strftime("%Y%m%d"), when.strftime("%H%M%S")
    sop_class = MRImageStorage if modality == "MR" else CTImageStorage
    patient_name, patient_id, birth_date, sex = patient
    h: dict = {
        "SpecificCharacterSet": "ISO_IR 100",
        "ImageType": ["DERIVED", "PRIMARY", "OTHER"] if modality == "MR" else ["DERIVED", "PRIMARY", "AXIAL"],
        "SOPClassUID": sop_class,
        "StudyDate": date, "SeriesDate": date, "AcquisitionDate": date, "ContentDate": date,
        "StudyTime": time, "SeriesTime": time, "AcquisitionTime": time, "ContentTime": time,
        "AccessionNumber": "", "Modality": modality, "Manufacturer": manufacturer,
        "InstitutionName": "lpguide", "ReferringPhysicianName": "",
        "StudyDescription": study_description, "SeriesDescription": series_description,
        "ManufacturerModelName": "lpguide digital twin", "PatientName": patient_name,
        "PatientID": patient_id, "PatientBirthDate": birth_date, "PatientSex": sex,
        "BodyPartExamined": "LSPINE", "SliceThickness": _ds(spacing[2]),
        "SpacingBetweenSlices": _ds(spacing[2]),
    }
    if modality == "MR":
        mr = dict(DEFAULT_MR_PARAMS)
        mr.update(mr_params or {})
        h.update({key: (_ds(value) if isinstance(value, float) else value)
                  for key, value in mr.items() if value is not None})
    else:
        h["KVP"] = "120"
    h.update({
        "PatientPosition": patient_position, "StudyInstanceUID": study_uid,
        "SeriesInstanceUID": series_uid, "StudyID": study_id, "SeriesNumber": int(series_number),
        "AcquisitionNumber": 1,
        "ImageOrientationPatient": [_ds(x) for x in np.concatenate([d[:, 0], d[:, 1]])],
        "FrameOfReferenceUID": for_uid, "PositionReferenceIndicator": "",
        "SamplesPerPixel": 1, "PhotometricInterpretation": "MONOCHROME2",
        "PixelSpacing": [_ds(spacing[1]), _ds(spacing[0])],  # [row spacing (j), column spacing (i)]
        "BitsAllocated": 16, "BitsStored": 16, "HighBit": 15, "PixelRepresentation": 0,
    })
    if window is not None:
        h["WindowCenter"] = _ds(window[0])
        h["WindowWidth"] = _ds(max(window[1], 1e-6))
    slope, intercept = rescale
    if modality == "CT" or slope != 1.0 or intercept != 0.0:
        h["RescaleIntercept"] = _ds(intercept)
        h["RescaleSlope"] = _ds(slope)
        h["RescaleType"] = "HU" if modality == "CT" else "US"
    return h


def _slice_dataset(header: dict, k: int, stored: np.ndarray, ipp: np.ndarray, location: float,
                   sop_uid: str) -> pydicom.Dataset:
    """One slice's file: the series header, its position, instance number and pixels."""
    ds = pydicom.Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID = header["SOPClassUID"]
    ds.file_meta.MediaStorageSOPInstanceUID = sop_uid
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds.file_meta.ImplementationVersionName = "LPGUIDE_0_1"
    ds.preamble = b"\0" * 128
    for key, value in header.items():
        setattr(ds, key, value)
    ds.SOPInstanceUID = sop_uid
    ds.InstanceNumber = k + 1
    ds.ImagePositionPatient = [_ds(x) for x in ipp]
    ds.SliceLocation = _ds(location)
    ds.Rows, ds.Columns = int(stored.shape[0]), int(stored.shape[1])
    ds.PixelData = np.ascontiguousarray(stored).astype("<u2", copy=False).tobytes()
    return ds


def _patch_window(paths: list[Path], hist: np.ndarray, slope: float, intercept: float) -> None:
    """The display window from the stored values' 0.5 and 99.5 percentiles, written into every
    file (for series streamed from an iterator, whose values were not known in advance)."""
    cdf = np.cumsum(hist) / hist.sum()
    lo, hi = np.searchsorted(cdf, [0.005, 0.995])
    lo_v, hi_v = lo * slope + intercept, hi * slope + intercept
    center, width = (lo_v + hi_v) / 2.0, max(abs(hi_v - lo_v), 1.0)
    for path in paths:
        ds = pydicom.dcmread(path)
        ds.WindowCenter = _ds(center)
        ds.WindowWidth = _ds(width)
        pydicom.dcmwrite(path, ds, enforce_file_format=True)


def _window_from_values(values: np.ndarray) -> tuple[float, float]:
    lo, hi = np.percentile(np.asarray(values, float), [0.5, 99.5])
    return float((lo + hi) / 2.0), float(max(hi - lo, 1.0))


# ----------------------------------------------------------------------------------------- reader

_GEOMETRY_TAGS = ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns")


def _read_header(path: Path) -> tuple[pydicom.Dataset, tuple] | None:
    """Read one file's attributes (pixel data deferred) and parsed geometry; None for a DICOMDIR."""
    try:
        ds = pydicom.dcmread(path, defer_size="4 KB")
    except InvalidDicomError:
        raise InputError(path, "not a DICOM file (no DICM prefix in the file header)") from None
    except Exception as err:  # noqa: BLE001 - pydicom raises many kinds on corrupt files
        raise InputError(path, f"unreadable DICOM file ({err.__class__.__name__}: {err})") from None
    if ds.get("SOPClassUID", "") == "1.2.840.10008.1.3.10" or path.name.upper() == "DICOMDIR":
        return None
    if "PixelData" not in ds:
        raise InputError(path, "no pixel data (not an image)")
    missing = [t for t in _GEOMETRY_TAGS if t not in ds or ds.get(t) in (None, "")]
    if missing:
        raise InputError(path, f"no image geometry (missing {', '.join(missing)})")
    if int(ds.get("NumberOfFrames", 1) or 1) > 1:
        raise InputError(path, "multi-frame DICOM is not supported (expected one file per slice)")
    if int(ds.get("SamplesPerPixel", 1)) != 1:
        raise InputError(path, "not a grey-scale image (SamplesPerPixel != 1)")
    try:
        iop = np.asarray([float(x) for x in ds.ImageOrientationPatient], float)
        ipp = np.asarray([float(x) for x in ds.ImagePositionPatient], float)
        ps = np.asarray([float(x) for x in ds.PixelSpacing], float)
    except (TypeError, ValueError) as err:
        raise InputError(path, f"malformed image geometry ({err})") from None
    if iop.shape != (6,) or ipp.shape != (3,) or ps.shape != (2,) or np.any(ps <= 0):
        raise InputError(path, "malformed image geometry (Image Orientation / Position / Pixel Spacing)")
    r, c = iop[:3], iop[3:]
    if (abs(np.linalg.norm(r) - 1) > 1e-3 or abs(np.linalg.norm(c) - 1) > 1e-3
            or abs(r @ c) > 1e-3):
        raise InputError(path, f"invalid Image Orientation (Patient) {iop.tolist()}: not two orthonormal directions")
    return ds, (iop, ipp, ps)


def read_dicom_series(folder: str | Path, *, progress: bool = False) -> Volume:
    """Read a folder holding one single-frame DICOM image series into a :class:`Volume`.

    Any orientation (axial, sagittal, oblique) is accepted. Slices are sorted by their position
    along the slice normal ``n = row_cosines x column_cosines`` (file names and Instance Numbers
    are ignored), so ``k`` increases along ``+n``. Hidden files and a DICOMDIR are skipped.

    Parameters
    ----------
    folder : folder with the ``.dcm`` files (not searched recursively).
    progress : show a tqdm progress bar while reading pixels.

    Returns
    -------
    Volume whose ``array`` is **float32** ``[k, j, i]`` after applying each slice's Rescale Slope
    and Intercept (physical units), ``mri_T_voxel`` the LPS geometry (mm), and ``meta`` with the
    sorted file names, UIDs, description and the stored dtype.

    Raises
    ------
    InputError
        Missing or empty folder, a non-DICOM file, a file without pixel data or image geometry,
        two series mixed (different Series Instance UID, orientation, pixel spacing or size: both
        files named), slices not stacked along the normal, duplicate slice positions, a missing
        slice or otherwise non-uniform slice spacing, undecodable pixel data.
    """
    folder = Path(folder)
    headers = _series_headers(folder)
    _check_one_series(folder, headers)
    headers, ipps, normal, step = _stack(folder, headers)
    f0, ds0, (iop0, _, ps0) = headers[0]
    array, stored_dtype = _read_pixels(headers, progress)

    row, col = iop0[:3], iop0[3:]
    mri_T_voxel = np.eye(4)
    mri_T_voxel[:3, 0] = row * ps0[1]  # i: along a row, column spacing
    mri_T_voxel[:3, 1] = col * ps0[0]  # j: down a column, row spacing
    mri_T_voxel[:3, 2] = normal * step
    mri_T_voxel[:3, 3] = ipps[0]
    meta = {
        "folder": str(folder),
        "files": [f.name for f, _, _ in headers],
        "modality": str(ds0.get("Modality", "")),
        "series_description": str(ds0.get("SeriesDescription", "")),
        "series_instance_uid": str(ds0.get("SeriesInstanceUID", "")),
        "study_instance_uid": str(ds0.get("StudyInstanceUID", "")),
        "frame_of_reference_uid": str(ds0.get("FrameOfReferenceUID", "")),
        "patient_id": str(ds0.get("PatientID", "")),
        "slice_thickness_mm": float(ds0.get("SliceThickness", 0) or 0) or None,
        "rescale_slope": float(ds0.get("RescaleSlope", 1.0) or 1.0),
        "rescale_intercept": float(ds0.get("RescaleIntercept", 0.0) or 0.0),
        "stored_dtype": stored_dtype,
        "dtype": "float32",
    }
    return Volume(array=array, mri_T_voxel=mri_T_voxel, meta=meta)


_Header = tuple  # (path, header dataset, (orientation (6,), position (3,), pixel spacing (2,)))


def _series_headers(folder: Path) -> list[_Header]:
    """Every DICOM image file's header in the folder (hidden files and a DICOMDIR skipped)."""
    if not folder.exists():
        raise InputError(folder, "no such folder")
    if not folder.is_dir():
        raise InputError(folder, "not a folder (expected a folder of DICOM slice files)")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise InputError(folder, "empty folder: no DICOM files")
    headers: list[_Header] = []
    for f in files:
        got = _read_header(f)
        if got is not None:
            headers.append((f, *got))
    if not headers:
        raise InputError(folder, "no DICOM image files (only a DICOMDIR)")
    return headers


def _check_one_series(folder: Path, headers: list[_Header]) -> None:
    """One series: the same Series Instance UID, orientation, pixel spacing and size (two files named)."""
    f0, ds0, (iop0, _, ps0) = headers[0]
    uid0 = str(ds0.get("SeriesInstanceUID", ""))
    size0 = (int(ds0.Rows), int(ds0.Columns))
    for f, ds, (iop, _, ps) in headers[1:]:
        uid = str(ds.get("SeriesInstanceUID", ""))
        if uid != uid0:
            raise InputError(folder, f"two series mixed: {f0.name} (SeriesInstanceUID {uid0}) and "
                                     f"{f.name} (SeriesInstanceUID {uid})")
        if np.max(np.abs(iop - iop0)) > _ORIENT_TOL:
            raise InputError(folder, f"two series mixed: {f0.name} and {f.name} have different Image "
                                     f"Orientation (Patient) {_fmt(iop0)} vs {_fmt(iop)}")
        if np.max(np.abs(ps - ps0)) > _SPACING_TOL:
            raise InputError(folder, f"two series mixed: {f0.name} and {f.name} have different Pixel "
                                     f"Spacing {_fmt(ps0)} vs {_fmt(ps)} mm")
        size = (int(ds.Rows), int(ds.Columns))
        if size != size0:
            raise InputError(folder, f"two series mixed: {f0.name} and {f.name} have different image "
                                     f"size (rows x columns) {size0} vs {size}")


def _stack(folder: Path, headers: list[_Header]) -> tuple[list[_Header], np.ndarray, np.ndarray, float]:
    """The slices sorted along the normal, checked to form one evenly spaced stack: the sorted
    headers, their positions (K, 3), the unit normal and the slice step (mm)."""
    _, ds0, (iop0, _, ps0) = headers[0]
    row, col = iop0[:3], iop0[3:]
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    ipps = np.array([geom[1] for _, _, geom in headers])
    pos = ipps @ normal
    order = np.argsort(pos, kind="stable")
    headers = [headers[o] for o in order]
    ipps, pos = ipps[order], pos[order]
    names = [f.name for f, _, _ in headers]

    steps = np.diff(pos)
    dup = np.flatnonzero(steps < _POS_TOL)
    if dup.size:
        a = dup[0]
        raise InputError(folder, f"duplicate slice position {pos[a]:.3f} mm along the slice normal: "
                                 f"{names[a]} and {names[a + 1]}")
    offsets = ipps - ipps[0] - np.outer(pos - pos[0], normal)
    off = np.linalg.norm(offsets, axis=1)
    bad = np.flatnonzero(off > max(0.01, 1e-3 * float(ps0.min())))
    if bad.size:
        b = bad[0]
        raise InputError(headers[b][0], f"slice is shifted {off[b]:.3f} mm in-plane from {names[0]} "
                                        "(not one stack: sheared, gantry-tilted or two stacks mixed)")
    if not steps.size:
        return headers, ipps, normal, float(ds0.get("SpacingBetweenSlices", 0)
                                            or ds0.get("SliceThickness", 0) or 1.0)
    expected = float(steps.min())
    tol = max(_POS_TOL, 0.01 * expected)
    badk = np.flatnonzero(np.abs(steps - expected) > tol)
    if badk.size:
        a = int(badk[0])
        ratio = steps[a] / expected
        m = int(round(ratio))
        if m >= 2 and abs(ratio - m) * expected <= tol * m:
            raise InputError(folder, f"missing slice: {m - 1} slice(s) missing between positions "
                                     f"{pos[a]:.3f} and {pos[a + 1]:.3f} mm ({names[a]} and "
                                     f"{names[a + 1]}); spacing {steps[a]:.3f} mm instead of "
                                     f"{expected:.3f} mm, first missing slice index {a + 1}")
        raise InputError(folder, f"non-uniform slice spacing: {steps[a]:.3f} mm between positions "
                                 f"{pos[a]:.3f} and {pos[a + 1]:.3f} mm ({names[a]} and "
                                 f"{names[a + 1]}), elsewhere {expected:.3f} mm")
    return headers, ipps, normal, float((pos[-1] - pos[0]) / (len(pos) - 1))


def _read_pixels(headers: list[_Header], progress: bool) -> tuple[np.ndarray, str | None]:
    """The slices' pixels in physical units (each slice's Rescale Slope / Intercept), float32
    ``[k, j, i]``, and the stored dtype."""
    ds0 = headers[0][1]
    nk, nj, ni = len(headers), int(ds0.Rows), int(ds0.Columns)
    array = np.empty((nk, nj, ni), np.float32)
    stored_dtype = None
    it = enumerate(headers)
    if progress:
        from lpguide.progress import progress as progress_bar

        it = progress_bar(it, total=nk, desc="read DICOM", unit="slice")
    for k, (f, ds, _) in it:
        try:
            px = pydicom.dcmread(f).pixel_array  # fresh read: the pixel bytes are not retained
        except Exception as err:  # noqa: BLE001 - decoders raise many kinds
            raise InputError(f, f"cannot decode pixel data ({err.__class__.__name__}: {err})") from None
        if px.shape != (nj, ni):
            raise InputError(f, f"pixel data shape {px.shape} does not match Rows x Columns {(nj, ni)}")
        stored_dtype = stored_dtype or str(px.dtype)
        slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
        intercept = float(ds.get("RescaleIntercept", 0.0) or 0.0)
        sl = px.astype(np.float32)
        if slope != 1.0:
            sl *= np.float32(slope)
        if intercept != 0.0:
            sl += np.float32(intercept)
        array[k] = sl
    return array, stored_dtype


def _fmt(a: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in a) + "]"
