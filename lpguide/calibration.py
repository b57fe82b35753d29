"""The calibration chain of the tracked probe: cuff markers -> centroid -> probe tip -> image.

Frames (see ``shared/conventions.md``):

- ``world``: the Vicon frame, mm.
- ``centroid``: the frame of the three cuff markers (thesis, Appendix A), built by
  :func:`centroid_frame`.
- ``probetip``: origin at the centre of the transducer face; +x lateral, along the array, toward
  increasing image column (screen right); +y along the beam, into the body; +z = x cross y, the
  elevation direction. Right handed.
- ``image``: the cropped B-mode image, in mm: u (column) to the right, v (row) down toward depth,
  z = u cross v (into the screen). A pixel ``(u, v)`` sits at ``(u * su, v * sv, 0)`` mm, where
  ``(su, sv)`` is the pixel spacing, kept beside the transform so that every ``a_T_b`` stays rigid.

The chain is::

    world_T_image = world_T_centroid @ centroid_T_probetip @ probetip_T_image

where ``world_T_centroid`` comes from the tracked markers each frame, ``centroid_T_probetip``
from the marker positions on the cuff (its CAD values, in the probetip frame) and
``probetip_T_image`` from the image crop (the probe calibration).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import ArrayLike

from lpguide.errors import InputError, LpguideError
from lpguide.geometry.transforms import NotRigidError, apply, check_rigid, invert, make_transform
from lpguide.io_utils import atomic_write

__all__ = [
    "CalibrationError",
    "MarkerGeometryError",
    "GE_9L_FIELD_WIDTH_MM",
    "DEFAULT_MARKERS_PROBETIP",
    "DEFAULT_IMAGE_SIZE_PX",
    "DEFAULT_DEPTH_MM",
    "depth_in_to_mm",
    "centroid_frame",
    "default_probetip_T_image",
    "ProbeCalibration",
    "world_T_probetip",
    "world_T_image",
    "markers_in_world",
    "pixels_to_image_mm",
    "pixels_to_world",
    "world_to_pixels",
]

MM_PER_INCH = 25.4

#: Lateral field of view of the GE 9L linear probe, mm.
GE_9L_FIELD_WIDTH_MM = 53.0

#: Default cuff marker positions (rows: markers 1, 2, 3) in the probetip frame, mm.
#: Placeholder CAD values, plausible for a cuff clamped around the 9L handle: the markers sit
#: 40, 52 and 88 mm up the handle (negative y, since +y is into the body), on short posts that
#: reach 12-20 mm out of the handle in elevation (z) and up to 30 mm laterally (x). The three
#: inter-marker distances differ (47.3, 52.4 and 61.4 mm), so the triad's labelling is
#: unambiguous. Replace them with the cuff's measured values for the rig.
DEFAULT_MARKERS_PROBETIP = np.array(
    [
        [30.0, -40.0, 12.0],
        [-15.0, -52.0, 20.0],
        [2.0, -88.0, -14.0],
    ]
)

#: Default size (width, height) in pixels of the cropped B-mode image: 0.125 mm square pixels
#: over the 53 mm field and the default 5 in depth. Set it from the real crop for the rig.
DEFAULT_IMAGE_SIZE_PX = (424, 1016)

#: Default imaging depth, mm: 5 in on the console, the thesis' choice.
DEFAULT_DEPTH_MM = 5 * MM_PER_INCH

_METADATA_KEYS = frozenset({"units", "description", "comment", "version"})


class CalibrationError(LpguideError):
    """A calibration value is missing or malformed; the message names the key."""

    def __init__(self, key: str, problem: str):
        self.key = key
        self.problem = problem
        super().__init__(f"calibration key {key!r}: {problem}")


class MarkerGeometryError(LpguideError):
    """Cuff markers that cannot define a frame: missing (NaN), coincident or collinear."""


def depth_in_to_mm(depth_in: float) -> float:
    """Convert a console depth setting in inches to mm (``depth_in_to_mm(5) == 127.0``)."""
    return float(depth_in) * MM_PER_INCH


# --------------------------------------------------------------------------------------------------
# The marker triad frame


def centroid_frame(
    markers: ArrayLike, *, min_flatness: float = 1e-3, allow_nan: bool = False
) -> np.ndarray:
    """Frame of three markers (thesis Appendix A): ``ref_T_centroid``.

    - origin: the mean of markers 1, 2 and 3 (the thesis' Eq. A.1 has a typo; it is the mean of
      all three);
    - x: from the origin toward marker 1;
    - z: normal to the marker plane, ``(m2 - m1) x (m3 - m1)`` normalised, so that seen from +z
      the markers 1 -> 2 -> 3 run counter-clockwise;
    - y: ``z x x``.

    Parameters
    ----------
    markers : (3, 3) or (..., 3, 3) array_like
        Marker positions in frame ``ref`` (e.g. ``world``), mm; rows are markers 1, 2, 3.
    min_flatness : float
        Markers whose ``2 * triangle area / longest side**2`` is below this (an equilateral
        triad gives 0.87) are rejected as collinear.
    allow_nan : bool
        If True, a frame with any non-finite marker coordinate (an occluded marker) gives an
        all-NaN transform instead of an error.

    Returns
    -------
    ref_T_centroid : (4, 4) or (..., 4, 4) ndarray
        Rigid transform mapping centroid-frame coordinates into ``ref``.

    Raises
    ------
    MarkerGeometryError
        Markers missing (NaN, unless ``allow_nan``), coincident or (nearly) collinear; the
        message gives the first bad frame index for a stack.
    """
    m = np.asarray(markers, dtype=float)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"markers must have shape (3, 3) or (..., 3, 3), got {m.shape}")
    lead = m.shape[:-2]
    M = m.reshape(-1, 3, 3)
    where = (lambda i: "") if not lead else (lambda i: f" in frame {i}")

    finite = np.all(np.isfinite(M), axis=(1, 2))
    if not allow_nan and not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise MarkerGeometryError(f"marker positions contain NaN or inf (occluded?){where(i)}")

    with np.errstate(invalid="ignore", divide="ignore"):
        origin = M.mean(axis=1)
        e12 = M[:, 1] - M[:, 0]
        e13 = M[:, 2] - M[:, 0]
        e23 = M[:, 2] - M[:, 1]
        normal = np.cross(e12, e13)
        normal_len = np.linalg.norm(normal, axis=-1)
        longest = np.linalg.norm(np.stack([e12, e13, e23], axis=1), axis=-1).max(axis=1)
        coincident = finite & (longest < 1e-9)
        flatness = normal_len / np.where(coincident, 1.0, longest) ** 2
        collinear = finite & ~coincident & (flatness < min_flatness)
        for bad, what in ((coincident, "coincide"), (collinear, "are (nearly) collinear")):
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                detail = (
                    ""
                    if what == "coincide"
                    else f" (flatness {flatness[i]:.2g} < {min_flatness:g})"
                )
                raise MarkerGeometryError(
                    f"the three markers {what}{where(i)}{detail}; they do not define a frame"
                )

        z = normal / normal_len[:, None]
        x = M[:, 0] - origin
        x -= np.sum(x * z, axis=-1, keepdims=True) * z  # in-plane already; removes rounding
        x /= np.linalg.norm(x, axis=-1, keepdims=True)
        y = np.cross(z, x)

    T = np.zeros((len(M), 4, 4))
    T[:, :3, 0] = x
    T[:, :3, 1] = y
    T[:, :3, 2] = z
    T[:, :3, 3] = origin
    T[:, 3, 3] = 1.0
    T[~finite] = np.nan
    return T.reshape(*lead, 4, 4)


# --------------------------------------------------------------------------------------------------
# Calibration record


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def default_probetip_T_image(field_width_mm: float = GE_9L_FIELD_WIDTH_MM) -> np.ndarray:
    """``probetip_T_image`` for a crop whose top row is the transducer face, centred on the probe.

    The image's u axis (right) is probetip +x (lateral), its v axis (down, depth) is probetip +y
    (the beam), so its z = u x v is probetip +z: the rotation is the identity (proper, det +1).
    The translation ``(-field_width_mm / 2, 0, 0)`` (``= -width_px / 2 * su``) puts the probe
    axis at column ``u = width_px / 2`` and the face at row ``v = 0``.

    Pixel coordinates are taken as is (pixel ``(u, v)`` sits at ``(u * su, v * sv, 0)`` mm, as
    in PLUS), so the lateral edges of the field, at ``u = 0`` and ``u = width_px``, map to
    ``-/+ field_width_mm / 2``. A crop that differs by a column or two is absorbed by the
    translation of a measured ``probetip_T_image``.
    """
    return make_transform(np.eye(3), [-0.5 * float(field_width_mm), 0.0, 0.0])


@dataclass(frozen=True, eq=False)
class ProbeCalibration:
    """Everything that maps a tracked cuff and an image pixel into the probe's frames.

    Attributes
    ----------
    markers_probetip : (3, 3) ndarray
        Cuff marker positions (rows: markers 1, 2, 3) in the probetip frame, mm (the cuff's CAD
        values). Default :data:`DEFAULT_MARKERS_PROBETIP`.
    probetip_T_image : (4, 4) ndarray
        Rigid transform mapping image-plane mm ``(u * su, v * sv, 0)`` into probetip, mm. ``None``
        at construction means :func:`default_probetip_T_image` for ``field_width_mm``.
    image_size_px : (int, int)
        ``(width, height)`` of the cropped B-mode image, pixels.
    field_width_mm : float
        Lateral extent of the cropped image, mm (53 for the GE 9L).
    depth_mm : float
        Depth covered by the cropped image's height, mm (see :func:`depth_in_to_mm`).
    error_mm, error_deg : float or None
        The calibration's stated accuracy (1 sigma per axis: translation mm, rotation deg of
        ``probetip_T_image``), e.g. from the calibration's own validation; None: not stated (the
        pipeline's error model then assumes its default).

    Notes
    -----
    The transform is rigid in mm; the pixel scaling lives beside it in :attr:`pixel_spacing_mm`.
    Instances are immutable; use :func:`dataclasses.replace` to change a value (pass
    ``probetip_T_image=None`` to regenerate the default after changing ``field_width_mm``).
    """

    markers_probetip: np.ndarray = dataclasses.field(
        default_factory=lambda: DEFAULT_MARKERS_PROBETIP.copy()
    )
    probetip_T_image: np.ndarray | None = None
    image_size_px: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX
    field_width_mm: float = GE_9L_FIELD_WIDTH_MM
    depth_mm: float = DEFAULT_DEPTH_MM
    error_mm: float | None = None
    error_deg: float | None = None

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("field_width_mm", _positive_number("field_width_mm", self.field_width_mm))
        set_("depth_mm", _positive_number("depth_mm", self.depth_mm))
        for name in ("error_mm", "error_deg"):
            v = getattr(self, name)
            if v is not None:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                    raise CalibrationError(name, f"must be a number >= 0 or null, got {v!r}")
                set_(name, float(v))
        set_("image_size_px", _image_size("image_size_px", self.image_size_px))

        markers = _finite_array("markers_probetip", self.markers_probetip, (3, 3))
        try:
            centroid_frame(markers)
        except MarkerGeometryError as err:
            raise CalibrationError("markers_probetip", str(err)) from None
        markers.setflags(write=False)
        set_("markers_probetip", markers)

        if self.probetip_T_image is None:
            T = default_probetip_T_image(self.field_width_mm)
        else:
            T = _finite_array("probetip_T_image", self.probetip_T_image, (4, 4))
            try:
                check_rigid(T, name="probetip_T_image")
            except NotRigidError as err:
                raise CalibrationError("probetip_T_image", str(err)) from None
        T.setflags(write=False)
        set_("probetip_T_image", T)

    # ---- derived values

    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        """``(su, sv)`` = ``(field_width_mm / width_px, depth_mm / height_px)``, mm per pixel."""
        w, h = self.image_size_px
        return self.field_width_mm / w, self.depth_mm / h

    @functools.cached_property
    def probetip_T_centroid(self) -> np.ndarray:
        """Marker-triad frame in the probetip frame: ``centroid_frame(markers_probetip)``
        (read-only; made once, as the markers it comes from are)."""
        return _read_only(centroid_frame(self.markers_probetip))

    @functools.cached_property
    def centroid_T_probetip(self) -> np.ndarray:
        """Maps probetip coordinates into the marker-triad (centroid) frame (read-only)."""
        return _read_only(invert(self.probetip_T_centroid))

    @property
    def image_T_probetip(self) -> np.ndarray:
        """Inverse of :attr:`probetip_T_image`."""
        return invert(self.probetip_T_image)

    # ---- (de)serialisation

    def to_dict(self) -> dict[str, Any]:
        """JSON/YAML-ready dict (plain lists and numbers; mm, pixels)."""
        return {
            "units": "mm",
            "markers_probetip": np.asarray(self.markers_probetip).tolist(),
            "probetip_T_image": np.asarray(self.probetip_T_image).tolist(),
            "image_size_px": list(self.image_size_px),
            "field_width_mm": self.field_width_mm,
            "depth_mm": self.depth_mm,
            **({"error_mm": self.error_mm} if self.error_mm is not None else {}),
            **({"error_deg": self.error_deg} if self.error_deg is not None else {}),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ProbeCalibration:
        """Build from a dict as written by :meth:`to_dict`.

        Missing keys take the defaults of the dataclass. The depth may be given as ``depth_mm``
        or as the console setting ``depth_in`` (inches), not both unless they agree. Metadata
        keys (``units``, which must be ``"mm"``, ``description``, ``comment``, ``version``) are
        accepted; any other key is an error.

        Raises
        ------
        CalibrationError
            Naming the first bad, unknown or conflicting key.
        """
        if not isinstance(d, Mapping):
            raise CalibrationError("<root>", f"expected a mapping of keys, got {type(d).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        for key in d:
            if key not in fields | _METADATA_KEYS | {"depth_in"}:
                known = ", ".join(sorted(fields | {"depth_in"}))
                raise CalibrationError(str(key), f"unknown key (expected one of: {known})")
        if "units" in d and d["units"] != "mm":
            raise CalibrationError("units", f"must be 'mm', got {d['units']!r}")
        kwargs = {k: d[k] for k in fields if k in d}
        if "depth_in" in d:
            depth = depth_in_to_mm(_positive_number("depth_in", d["depth_in"]))
            if "depth_mm" in d and not np.isclose(
                _positive_number("depth_mm", d["depth_mm"]), depth
            ):
                raise CalibrationError(
                    "depth_in", f"{d['depth_in']} in disagrees with depth_mm {d['depth_mm']}"
                )
            kwargs["depth_mm"] = depth
        return cls(**kwargs)

    @classmethod
    def load(cls, path: str | Path) -> ProbeCalibration:
        """Read a calibration file (``.json``, ``.yaml`` or ``.yml``).

        Raises
        ------
        InputError
            The file is missing, unreadable, not JSON/YAML, or has a bad key (named).
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".json", ".yaml", ".yml"):
            raise InputError(path, "calibration files must end in .json, .yaml or .yml")
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise InputError(path, "no such calibration file") from None
        except OSError as err:
            raise InputError(path, f"cannot read calibration file ({err.strerror})") from None
        try:
            d = json.loads(text) if suffix == ".json" else yaml.safe_load(text)
        except (ValueError, yaml.YAMLError) as err:
            first = str(err).splitlines()[0] if str(err) else err.__class__.__name__
            raise InputError(path, f"not valid {suffix[1:].upper()} ({first})") from None
        try:
            return cls.from_dict(d if d is not None else {})
        except CalibrationError as err:
            raise InputError(path, str(err)) from None

    def save(self, path: str | Path) -> None:
        """Write :meth:`to_dict` as JSON or YAML, chosen by the suffix of ``path``."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix == ".json":
            atomic_write(path, json.dumps(self.to_dict(), indent=2) + "\n")
        elif suffix in (".yaml", ".yml"):
            atomic_write(path, yaml.safe_dump(self.to_dict(), sort_keys=False))
        else:
            raise InputError(path, "calibration files must end in .json, .yaml or .yml")


def _positive_number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise CalibrationError(key, f"expected a positive number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise CalibrationError(key, f"expected a positive number, got {value!r}")
    return v


def _image_size(key: str, value: Any) -> tuple[int, int]:
    ok = (
        isinstance(value, (list, tuple, np.ndarray))
        and len(value) == 2
        and all(
            isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x > 0 for x in value
        )
    )
    if not ok:
        raise CalibrationError(
            key, f"expected [width, height] in positive whole pixels, got {value!r}"
        )
    return int(value[0]), int(value[1])


def _finite_array(key: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(key, f"expected numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise CalibrationError(key, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(key, "contains NaN or inf")
    return arr


# --------------------------------------------------------------------------------------------------
# Chain


def world_T_probetip(
    markers_world: ArrayLike, calib: ProbeCalibration, *, allow_nan: bool = False
) -> np.ndarray:
    """Probe pose from tracked markers: ``world_T_centroid @ centroid_T_probetip``.

    Parameters
    ----------
    markers_world : (3, 3) or (T, 3, 3) array_like
        Markers 1, 2, 3 in the world (Vicon) frame, mm; a stack gives one pose per frame.
    calib : ProbeCalibration
    allow_nan : bool
        As in :func:`centroid_frame`: frames with an occluded (NaN) marker give NaN poses.

    Returns
    -------
    world_T_probetip : (4, 4) or (T, 4, 4) ndarray
    """
    return centroid_frame(markers_world, allow_nan=allow_nan) @ calib.centroid_T_probetip


def world_T_image(
    markers_world: ArrayLike, calib: ProbeCalibration, *, allow_nan: bool = False
) -> np.ndarray:
    """``world_T_probetip(markers_world, calib) @ calib.probetip_T_image``; (4, 4) or (T, 4, 4)."""
    return world_T_probetip(markers_world, calib, allow_nan=allow_nan) @ calib.probetip_T_image


def markers_in_world(world_T_probetip: ArrayLike, calib: ProbeCalibration) -> np.ndarray:
    """Where the cuff markers are in the world for a probe pose (the twin's forward model).

    Parameters
    ----------
    world_T_probetip : (4, 4) or (T, 4, 4) array_like
    calib : ProbeCalibration

    Returns
    -------
    markers_world : (3, 3) or (T, 3, 3) ndarray, mm; rows are markers 1, 2, 3.
    """
    return apply(world_T_probetip, calib.markers_probetip)


def _as_uv(uv: ArrayLike) -> np.ndarray:
    a = np.asarray(uv, dtype=float)
    if a.shape[-1:] != (2,):
        raise ValueError(f"pixel coordinates must have shape (2,) or (..., N, 2), got {a.shape}")
    return a


def pixels_to_image_mm(uv: ArrayLike, spacing: tuple[float, float]) -> np.ndarray:
    """Pixel coordinates ``(u, v)`` to image-frame mm ``(u * su, v * sv, 0)``.

    Parameters
    ----------
    uv : (2,) or (..., N, 2) array_like
        Column ``u`` (right) and row ``v`` (down), pixels; fractional values allowed.
    spacing : (su, sv)
        Pixel spacing, mm per pixel (:attr:`ProbeCalibration.pixel_spacing_mm`).

    Returns
    -------
    points_image : (3,) or (..., N, 3) ndarray, mm in the image frame.
    """
    a = _as_uv(uv)
    su, sv = (float(s) for s in spacing)
    out = np.zeros(a.shape[:-1] + (3,))
    out[..., 0] = a[..., 0] * su
    out[..., 1] = a[..., 1] * sv
    return out


def pixels_to_world(
    uv: ArrayLike, world_T_image: ArrayLike, spacing: tuple[float, float]
) -> np.ndarray:
    """Pixel coordinates to world points, mm: ``apply(world_T_image, pixels_to_image_mm(uv))``.

    Parameters
    ----------
    uv : (2,) or (..., N, 2) array_like
        Pixel coordinates (u right, v down).
    world_T_image : (4, 4) or (..., 4, 4) array_like
        Image pose (a stack broadcasts against ``uv``'s leading axes).
    spacing : (su, sv)
        Pixel spacing, mm per pixel.

    Returns
    -------
    points_world : (3,) or (..., N, 3) ndarray, mm.
    """
    return apply(world_T_image, pixels_to_image_mm(uv, spacing))


def world_to_pixels(
    points_world: ArrayLike, world_T_image: ArrayLike, spacing: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into the image: pixel coordinates and distance from the image plane.

    Parameters
    ----------
    points_world : (3,) or (..., N, 3) array_like
        Points in the world frame, mm.
    world_T_image : (4, 4) or (..., 4, 4) array_like
    spacing : (su, sv)
        Pixel spacing, mm per pixel.

    Returns
    -------
    uv : (2,) or (..., N, 2) ndarray
        Pixel coordinates of the orthogonal projection onto the image plane (may fall outside
        the image).
    out_of_plane_mm : () or (..., N) ndarray
        Signed distance from the image plane along image +z (= probetip +z, elevation), mm.
    """
    p = apply(invert(world_T_image), points_world)
    su, sv = (float(s) for s in spacing)
    uv = np.stack([p[..., 0] / su, p[..., 1] / sv], axis=-1)
    return uv, p[..., 2]
