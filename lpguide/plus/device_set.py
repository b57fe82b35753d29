"""Read a PLUS device-set configuration (XML): coordinate definitions and image calibration.

``PlusConfiguration/CoordinateDefinitions/Transform From="A" To="B" Matrix="..."`` holds the
4x4 matrix that maps ``A`` coordinates into ``B`` coordinates, i.e. ``b_T_a`` in this project's
notation. PLUS's ``ImageToProbe`` (``probe_T_image``) maps pixel indices ``(u, v, 0)`` of the
``MF``-oriented image to Probe mm, so its columns carry the mm/px scaling; :func:`image_to_probe`
splits it into a rigid transform (image mm -> probe mm) and the pixel spacing, as the project's
``image`` frame convention wants (every ``a_T_b`` rigid, spacing kept beside it).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lpguide.errors import InputError
from lpguide.geometry.transforms import apply, kabsch, orthonormalize

__all__ = ["PlusDeviceSet", "read_device_set", "read_coordinate_definitions", "image_to_probe"]


@dataclass
class PlusDeviceSet:
    """What this project uses from a PLUS device-set XML.

    Attributes
    ----------
    transforms : dict[(str, str), (4, 4) ndarray]
        ``(from, to)`` -> ``to_T_from`` (mm, pixel scaling included where PLUS has it, e.g.
        ``("Image", "Probe")``).
    errors : dict[(str, str), float]
        The calibration ``Error`` attribute of each transform, where present (PLUS: mm).
    image_orientation : str or None
        ``PortUsImageOrientation`` of the video data source (``MF``...), if given.
    clip_rectangle_origin_px, clip_rectangle_size_px : tuple of int or None
        ``ClipRectangleOrigin`` / ``ClipRectangleSize`` of the video data source, or else of the
        ``VolumeReconstruction`` element, in px ``(u, v)``.
    reconstruction_spacing_mm : tuple of float or None
        ``VolumeReconstruction/@OutputSpacing``, mm.
    path : Path
    """

    transforms: dict[tuple[str, str], np.ndarray]
    errors: dict[tuple[str, str], float] = field(default_factory=dict)
    image_orientation: str | None = None
    clip_rectangle_origin_px: tuple[int, ...] | None = None
    clip_rectangle_size_px: tuple[int, ...] | None = None
    reconstruction_spacing_mm: tuple[float, ...] | None = None
    path: Path | None = None


def _parse(path: Path) -> ET.Element:
    if not path.is_file():
        raise InputError(path, "file not found" if not path.exists() else "not a file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise InputError(path, f"not well-formed XML ({e})") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    if root.tag != "PlusConfiguration":
        raise InputError(path, f"root element is <{root.tag}>, not <PlusConfiguration>")
    return root


def _numbers(path: Path, what: str, text: str | None, count: int | None, cast=float) -> tuple:
    try:
        vals = tuple(cast(float(x)) for x in (text or "").split())
    except ValueError:
        raise InputError(path, f"{what} = {text!r} is not a list of numbers") from None
    if count is not None and len(vals) != count:
        raise InputError(path, f"{what} has {len(vals)} numbers, expected {count}")
    return vals


def read_device_set(xml_path: str | Path) -> PlusDeviceSet:
    """Read coordinate definitions, video orientation and clip rectangle from a PLUS XML.

    Raises
    ------
    InputError
        Missing file, malformed XML, a ``Transform`` without ``From``/``To`` or whose ``Matrix``
        is not 16 finite numbers with last row ``0 0 0 1``, duplicated ``From``/``To`` pairs.
    """
    path = Path(xml_path)
    root = _parse(path)
    transforms: dict[tuple[str, str], np.ndarray] = {}
    errors: dict[tuple[str, str], float] = {}
    for el in root.findall("./CoordinateDefinitions/Transform"):
        a, b = el.get("From"), el.get("To")
        if not a or not b:
            raise InputError(path, "a CoordinateDefinitions/Transform lacks From or To")
        what = f"Transform From={a!r} To={b!r} Matrix"
        M = np.array(_numbers(path, what, el.get("Matrix"), 16)).reshape(4, 4)
        if not np.all(np.isfinite(M)) or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise InputError(path, f"{what} is not finite with last row 0 0 0 1")
        if (a, b) in transforms:
            raise InputError(path, f"Transform From={a!r} To={b!r} is defined twice")
        transforms[(a, b)] = M
        if el.get("Error") is not None:
            try:
                errors[(a, b)] = float(el.get("Error"))
            except ValueError:
                pass

    orientation = origin = size = None
    for ds in root.iter("DataSource"):
        if (ds.get("Type") or "").lower() == "video":
            orientation = ds.get("PortUsImageOrientation") or orientation
            if ds.get("ClipRectangleOrigin") is not None:
                origin = _numbers(path, "ClipRectangleOrigin", ds.get("ClipRectangleOrigin"), None, int)
            if ds.get("ClipRectangleSize") is not None:
                size = _numbers(path, "ClipRectangleSize", ds.get("ClipRectangleSize"), None, int)
            break
    spacing = None
    vr = root.find("./VolumeReconstruction")
    if vr is not None:
        if origin is None and vr.get("ClipRectangleOrigin") is not None:
            origin = _numbers(path, "ClipRectangleOrigin", vr.get("ClipRectangleOrigin"), None, int)
        if size is None and vr.get("ClipRectangleSize") is not None:
            size = _numbers(path, "ClipRectangleSize", vr.get("ClipRectangleSize"), None, int)
        if vr.get("OutputSpacing") is not None:
            spacing = _numbers(path, "OutputSpacing", vr.get("OutputSpacing"), 3)
    return PlusDeviceSet(transforms, errors, orientation, origin, size, spacing, path)


def read_coordinate_definitions(xml_path: str | Path) -> dict[tuple[str, str], np.ndarray]:
    """``{(from, to): to_T_from}`` (4x4, mm) for every ``CoordinateDefinitions/Transform``."""
    return read_device_set(xml_path).transforms


def image_to_probe(
    xml_path: str | Path,
    *,
    region_px: tuple[float, float, float, float] | None = None,
    max_shear_deg: float = 5.0,
) -> tuple[np.ndarray, tuple[float, float]]:
    """Split PLUS's ``ImageToProbe`` calibration into a rigid transform and the pixel spacing.

    PLUS's matrix ``probe_T_imagepx`` maps pixel indices ``(u, v, 0, 1)`` (``MF`` image, u right,
    v down, px; index = pixel centre) to Probe mm. The norms of its first two columns are the
    spacing ``(sx, sy)`` mm/px, and the rigid part satisfies, for in-plane points,

    ``probe_T_imagepx @ (u, v, 0, 1) ~= probe_T_image @ (u * sx, v * sy, 0, 1)``

    exactly when the calibration's u and v columns are orthogonal. A calibration with a small
    in-plane shear (PLUS fits a general affine; SpinePhantomFreehand's has 2.7 deg) has no exact
    rigid + spacing form; then ``probe_T_image`` is the least-squares rigid fit
    (:func:`~lpguide.geometry.transforms.kabsch`) over a grid of pixel centres covering
    ``region_px``, which halves the worst error compared with fixing pixel (0, 0). The third
    column (out-of-plane scale) does not act on image points and is only checked.

    Parameters
    ----------
    xml_path : str or Path
        PLUS device-set XML with ``Transform From="Image" To="Probe"``.
    region_px : (u0, v0, width, height), optional
        Image region the fit should serve, px. Default: the XML's clip rectangle
        (``ClipRectangleOrigin``/``ClipRectangleSize``) if given, else the polar decomposition
        about pixel (0, 0) (the rigid part then keeps PLUS's translation exactly).
    max_shear_deg : float
        Largest accepted deviation from 90 degrees between any two columns, degrees; a
        calibration beyond it is not "rotation times scale" and is rejected.

    Returns
    -------
    probe_T_image : (4, 4) ndarray
        Rigid (proper rotation), mm: image mm ``(u * sx, v * sy, 0)`` -> Probe mm.
    spacing_mm : (sx, sy)
        mm per px along u and v.

    Raises
    ------
    InputError
        No ImageToProbe transform, a zero column, shear beyond ``max_shear_deg``, or a
        reflection (left-handed axes).
    """
    path = Path(xml_path)
    ds = read_device_set(path)
    key = next((k for k in ds.transforms if k[0].lower() == "image" and k[1].lower() == "probe"),
               None)
    if key is None:
        raise InputError(path, 'no CoordinateDefinitions/Transform From="Image" To="Probe"')
    M = ds.transforms[key]
    A = M[:3, :3]
    norms = np.linalg.norm(A, axis=0)
    if np.any(norms < 1e-12):
        raise InputError(path, "ImageToProbe Matrix has a zero column (no scale)")
    C = A / norms
    cosines = np.abs(C.T @ C - np.eye(3))
    shear = float(np.degrees(np.arcsin(min(1.0, cosines.max()))))
    if shear > max_shear_deg or np.linalg.det(C) <= 0:
        raise InputError(path, f"ImageToProbe Matrix is not rotation x scale (columns off "
                               f"orthogonal by {shear:.2f} deg, det {np.linalg.det(C):.3g})")
    sx, sy = float(norms[0]), float(norms[1])
    if region_px is None and ds.clip_rectangle_size_px is not None:
        o = (ds.clip_rectangle_origin_px or (0, 0))[:2]
        region_px = (o[0], o[1], *ds.clip_rectangle_size_px[:2])
    if region_px is not None:
        u0, v0, w, h = (float(x) for x in region_px)
        if not (w >= 2 and h >= 2):
            raise ValueError(f"region_px {region_px} must be at least 2 x 2 px")
        uu, vv = np.meshgrid(np.linspace(u0, u0 + w - 1, 17), np.linspace(v0, v0 + h - 1, 17))
        px = np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])
        T = kabsch(px * [sx, sy, 0.0], apply(M, px))
        T[:3, :3] = orthonormalize(T[:3, :3])
        return T, (sx, sy)
    U, _, Vt = np.linalg.svd(C[:, :2], full_matrices=False)
    uv = U @ Vt
    R = np.column_stack([uv, np.cross(uv[:, 0], uv[:, 1])])
    T = np.eye(4)
    T[:3, :3] = orthonormalize(R)
    T[:3, 3] = M[:3, 3]
    return T, (sx, sy)
