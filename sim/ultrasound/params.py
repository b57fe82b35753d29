"""Settings of the simulated B-mode scanner (GE Logiq E9 with the 9L linear probe by default).

Every field carries its unit in its name (``_mm``, ``_db``, ``_mhz``, ...); console-like
settings (``gain``, ``depth_in``, ``tgc_db``) use the console's own scales.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from lpguide.errors import LpguideError

__all__ = ["UltrasoundParamError", "UltrasoundParams"]

MM_PER_INCH = 25.4
SPEED_OF_SOUND_MM_PER_US = 1.54  # soft tissue, 1540 m/s


class UltrasoundParamError(LpguideError, ValueError):
    """An ultrasound setting is out of range or of the wrong type; the message names the key."""

    def __init__(self, key: str, problem: str):
        self.key = key
        super().__init__(f"ultrasound parameter {key!r}: {problem}")


@dataclass(frozen=True)
class UltrasoundParams:
    """Scanner, beam, tissue and display settings of :class:`~sim.ultrasound.UltrasoundSimulator`.

    Attributes
    ----------
    field_width_mm : lateral field of view of the linear array, mm (9L: 53).
    lines : scan lines (image columns).
    depth_in : console depth setting, inches: 4, 5 or 6 (``depth_mm = 25.4 * depth_in``).
    samples : axial samples per line (image rows).
    frequency_mhz : centre frequency, MHz (3-8).
    gain : console gain, 0-100; ``gain_db = gain_db_per_unit * (gain - 50)``.
    gain_db_per_unit : dB per console gain unit.
    tgc_db : 8 TGC slider values, dB, at depths ``(i + 0.5) / 8 * depth_mm`` (linear between).
    tgc_compensation : automatic depth gain, as a fraction of the two-way soft-tissue
        attenuation at the centre frequency (a console's default TGC curve), capped at
        ``tgc_max_db``.
    tgc_max_db : cap of the automatic depth gain, dB.
    dynamic_range_db : displayed dynamic range of the log compression, dB.
    white_level_db : echo level (dB re the speckle RMS of unit-echogenicity tissue, after gain and
        TGC) displayed as 255; ``white_level_db - dynamic_range_db`` is displayed as 0.
    attenuation_db_cm_mhz : soft-tissue attenuation, dB/(cm MHz); two-way loss to depth d is
        ``2 * alpha * f * d``.
    bone_attenuation_db_cm_mhz : attenuation inside bone, dB/(cm MHz) (cortical bone ~20).
    csf_attenuation_db_cm_mhz : attenuation in the dural sac (CSF ~ water).
    focus_mm : transmit focal depth, mm; ``None`` = ``depth_mm / 3``.
    aperture_mm : active aperture (transmit, and the receive aperture's upper limit), mm.
    receive_f_number : dynamic receive focusing f-number.
    pulse_cycles : transmit pulse length in cycles (the echo envelope's FWHM is
        ``pulse_cycles * wavelength / 2`` in depth).
    elevation_rays : rays per scan line spread across the slice thickness (their IQ averaged).
    elevation_thickness_mm : slice thickness (FWHM of the elevation beam), mm.
    speckle_spacing_mm : spacing of the scatterer lattice fixed in the mri frame, mm.
    speckle_cells : lattice points per side (16-160) of the periodic scatterer lattice
        (it repeats every ``speckle_cells * speckle_spacing_mm`` mm along its own axes).
    scatterer_fraction : fraction of lattice points holding a scatterer (1 = fully developed).
    speckle_smoothing_mm : Gaussian sigma of the lattice's one-time low-pass, mm (band-limits the
        scatterer field; also its correlation length across the slice).
    speckle_elevation_samples : planes across the slice thickness at which the scatterer field
        is sampled and averaged (complex, weighted like the elevation rays); 1 = the central
        plane only (fastest; each extra plane costs ~4 ms per frame).
    tissue_echogenicity, csf_echogenicity, bone_echogenicity : diffuse backscatter amplitude of
        each medium relative to soft tissue (bone's acts only in the first ~1 mm, where its
        attenuation has not yet extinguished the beam: the bright cortex).
    tissue_texture_db, tissue_texture_mm : soft-tissue structure. Real tissue is not one uniform
        scattering medium: fat lobules, septa and muscle fibres make the local echogenicity vary
        by several dB over about a millimetre, so real B-mode shows bright clusters and dark
        gaps beyond the speckle (non-Rayleigh statistics; the speckle SNR of real frames). The
        diffuse level is multiplied by ``10**(texture_db * g / 20)``, g a unit-variance Gaussian
        random field fixed in the mri frame with correlation length ``tissue_texture_mm``
        (mean power kept); ``tissue_texture_db`` is the standard deviation of the local
        echogenicity in dB (0 = uniform tissue, the ideal twin).
    tissue_texture_anisotropy : how many times longer the structures are along the skin than
        in depth (the mri frame's posterior-anterior axis, y): fat septa and fascia run parallel
        to the skin (1 = round blobs).
    skin_echogenicity : extra backscatter amplitude of the dermis band under the skin.
    subcutaneous_mm, subcutaneous_echogenicity_db : a band of that thickness under the dermis
        whose backscatter differs from the tissue below by that many dB (the subcutaneous
        layer: echogenic in many phantoms' skin-and-fat layer, darker in a lean patient's fat
        with bright septa; 0 dB = none).
    skin_thickness_mm : thickness of that band, mm.
    layer_depths_mm : depths below the skin of weak fascia-like layer echoes, mm.
    layer_reflection : intensity reflection coefficient of those layers.
    impedance_gel_mrayl, impedance_tissue_mrayl, impedance_csf_mrayl, impedance_bone_mrayl :
        acoustic impedances, MRayl, of the coupling gel (outside the body), soft tissue, CSF and
        cortical bone; interfaces reflect ``R = ((Z2 - Z1) / (Z2 + Z1))**2`` of the intensity and
        transmit ``1 - R``.
    specular_exponent : n in the specular echo amplitude ``sqrt(R) * cos(theta)**n``
        (theta: angle between the beam and the surface normal).
    bone_roughness_mm, bone_roughness_corr_mm : the bone surface's relief under the mesh (the
        cortex is not the smooth surface a segmentation gives): each bone entry's echo, and the
        bright cortex behind it, shown ``bone_roughness_mm`` (RMS) deeper or shallower, a
        Gaussian random field fixed in the mri frame with correlation length
        ``bone_roughness_corr_mm`` (0 = the mesh itself, the ideal twin). The truth stays on the
        mesh: the relief is the part of the echo's position no detector can know.
    bone_echo_variation_db : standard deviation (dB) of the bone echo's amplitude along the
        surface, from a second field of the same correlation length (mean power kept): a rough
        interface's echo is not a uniform line (Mattausch & Goksel 2016: rough interfaces
        reflect with a speckle-like amplitude).
    bone_diffuse_fraction : share d of the bone echo that a rough surface scatters diffusely,
        ``(1 - d) cos(theta)**n + d cos(theta)`` in place of ``cos(theta)**n``: the faint echo
        of steep flanks that a specular law misses.
    specular_echo_db : echo level of a planar, normally incident ``R = 1`` interface at the
        focus, dB re the tissue speckle RMS (before attenuation).
    reverberation : strength (0 = off, the default) of multiple reflections between the probe face and each
        specular reflector: an echo at depth d recurs at ``k * d`` (k = 2 .. 1 +
        ``reverberation_orders``) with amplitude times ``(reverberation * path_loss)**(k - 1)``.
    reverberation_orders : number of repeats.
    noise_floor_db : RMS of the electronic noise, dB re the speckle RMS, referred to the output
        of the depth gain (so the same at every depth; console gain still scales it); it sets how
        dark the shadows are (dark, but not zero).
    noise_frames : distinct noise realisations, picked by ``frame_index % noise_frames``.
    ray_standoff_mm : rays start this far behind the transducer face (the probe may press into
        the skin by less than this); the ray origin must lie outside every mesh.
    tissue_sound_speed_m_s : the speed of sound in the soft tissue under the fat (muscle about
        1580 m/s); the scanner places every echo as if sound went at 1540 m/s, so a different
        speed moves the echoes below it deeper or shallower (no refraction is modelled).
    fat_sound_speed_m_s, fat_thickness_mm : the subcutaneous fat, the first ``fat_thickness_mm``
        of tissue under the skin along each line (about 1450 m/s). Attenuation stays per
        displayed millimetre (an error of c / 1540, a few %, in the attenuation).
    seed : seeds the scatterer lattice and the noise; same seed + same pose = identical frames.
    """

    field_width_mm: float = 53.0
    lines: int = 256
    depth_in: int = 5
    samples: int = 1000
    frequency_mhz: float = 6.0
    gain: float = 60.0
    gain_db_per_unit: float = 0.5
    tgc_db: tuple[float, ...] = field(default=(0.0,) * 8)
    tgc_compensation: float = 0.5
    tgc_max_db: float = 30.0
    dynamic_range_db: float = 60.0
    white_level_db: float = 34.0
    attenuation_db_cm_mhz: float = 0.5
    bone_attenuation_db_cm_mhz: float = 20.0
    csf_attenuation_db_cm_mhz: float = 0.002
    focus_mm: float | None = None
    aperture_mm: float = 12.0
    receive_f_number: float = 3.0
    pulse_cycles: float = 3.0
    elevation_rays: int = 3
    elevation_thickness_mm: float = 2.0
    speckle_spacing_mm: float = 0.15
    speckle_cells: int = 64
    scatterer_fraction: float = 1.0
    speckle_smoothing_mm: float = 0.2
    speckle_elevation_samples: int = 1
    tissue_echogenicity: float = 1.0
    tissue_texture_db: float = 0.0
    tissue_texture_mm: float = 1.0
    tissue_texture_anisotropy: float = 1.0
    csf_echogenicity: float = 0.05
    bone_echogenicity: float = 3.0
    skin_echogenicity: float = 2.0
    skin_thickness_mm: float = 1.5
    subcutaneous_mm: float = 0.0
    subcutaneous_echogenicity_db: float = 0.0
    layer_depths_mm: tuple[float, ...] = (6.0, 14.0)
    layer_reflection: float = 0.0003
    impedance_gel_mrayl: float = 1.48
    impedance_tissue_mrayl: float = 1.63
    impedance_csf_mrayl: float = 1.50
    impedance_bone_mrayl: float = 7.8
    specular_exponent: float = 3.0
    specular_echo_db: float = 46.0
    bone_roughness_mm: float = 0.0
    bone_roughness_corr_mm: float = 1.0
    bone_echo_variation_db: float = 0.0
    bone_diffuse_fraction: float = 0.0
    reverberation: float = 0.0
    reverberation_orders: int = 2
    noise_floor_db: float = -24.0
    noise_frames: int = 4
    ray_standoff_mm: float = 60.0
    tissue_sound_speed_m_s: float = 1540.0
    fat_sound_speed_m_s: float = 1540.0
    fat_thickness_mm: float = 0.0
    seed: int = 0

    # ranges (inclusive) of the plain numbers; None = unbounded on that side
    _RANGES = {
        "field_width_mm": (1.0, 200.0), "lines": (8, 4096), "samples": (16, 8192),
        "frequency_mhz": (3.0, 8.0), "gain": (0.0, 100.0), "gain_db_per_unit": (0.0, 2.0),
        "tgc_compensation": (0.0, 2.0), "tgc_max_db": (0.0, 120.0),
        "dynamic_range_db": (10.0, 120.0), "white_level_db": (-100.0, 200.0),
        "attenuation_db_cm_mhz": (0.0, 10.0), "bone_attenuation_db_cm_mhz": (0.0, 100.0),
        "csf_attenuation_db_cm_mhz": (0.0, 10.0), "focus_mm": (1.0, 500.0),
        "aperture_mm": (1.0, 200.0), "receive_f_number": (0.5, 10.0),
        "pulse_cycles": (0.5, 10.0), "elevation_rays": (1, 15),
        "elevation_thickness_mm": (0.0, 20.0), "speckle_spacing_mm": (0.02, 2.0),
        "speckle_cells": (16, 160), "scatterer_fraction": (0.001, 1.0), "speckle_smoothing_mm": (0.0, 2.0),
        "speckle_elevation_samples": (1, 9),
        "tissue_echogenicity": (0.0, 100.0), "csf_echogenicity": (0.0, 100.0),
        "tissue_texture_db": (0.0, 30.0), "tissue_texture_mm": (0.1, 10.0),
        "tissue_texture_anisotropy": (1.0, 20.0),
        "bone_echogenicity": (0.0, 100.0), "skin_echogenicity": (0.0, 100.0),
        "skin_thickness_mm": (0.0, 20.0),
        "subcutaneous_mm": (0.0, 60.0), "subcutaneous_echogenicity_db": (-30.0, 30.0), "layer_reflection": (0.0, 1.0),
        "impedance_gel_mrayl": (0.01, 100.0), "impedance_tissue_mrayl": (0.01, 100.0),
        "impedance_csf_mrayl": (0.01, 100.0), "impedance_bone_mrayl": (0.01, 100.0),
        "specular_exponent": (0.0, 50.0), "specular_echo_db": (-100.0, 200.0),
        "bone_roughness_mm": (0.0, 2.0), "bone_roughness_corr_mm": (0.1, 10.0),
        "bone_echo_variation_db": (0.0, 20.0), "bone_diffuse_fraction": (0.0, 1.0),
        "reverberation": (0.0, 1.0), "reverberation_orders": (0, 10),
        "noise_floor_db": (-200.0, 100.0), "noise_frames": (1, 64),
        "ray_standoff_mm": (0.0, 1000.0), "tissue_sound_speed_m_s": (1300.0, 1800.0),
        "fat_sound_speed_m_s": (1300.0, 1800.0), "fat_thickness_mm": (0.0, 200.0),
    }
    _INTS = frozenset({"lines", "samples", "elevation_rays", "speckle_cells",
                       "reverberation_orders", "noise_frames", "speckle_elevation_samples", "depth_in", "seed"})

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        for f in dataclasses.fields(self):
            k, v = f.name, getattr(self, f.name)
            if k in ("tgc_db", "layer_depths_mm"):
                continue
            if k == "focus_mm" and v is None:
                continue
            if isinstance(v, bool) and k == "reverberation":
                v = 0.015 if v else 0.0  # reverberation=True means the default strength
            elif isinstance(v, bool):
                raise UltrasoundParamError(k, f"expected a number, got {v!r}")
            if k in self._INTS:
                if isinstance(v, bool) or not (isinstance(v, int) or (
                        isinstance(v, float) and float(v).is_integer())):
                    raise UltrasoundParamError(k, f"expected a whole number, got {v!r}")
                v = int(v)
            else:
                try:
                    v = float(v)
                except (TypeError, ValueError):
                    raise UltrasoundParamError(k, f"expected a number, got {v!r}") from None
                if not math.isfinite(v):
                    raise UltrasoundParamError(k, f"expected a finite number, got {v!r}")
            if k in self._RANGES:
                lo, hi = self._RANGES[k]
                if not lo <= v <= hi:
                    raise UltrasoundParamError(k, f"{v!r} is out of range [{lo}, {hi}]")
            set_(k, v)
        if self.depth_in not in (4, 5, 6):
            raise UltrasoundParamError("depth_in", f"must be 4, 5 or 6 (inches), got {self.depth_in!r}")
        set_("tgc_db", self._floats("tgc_db", self.tgc_db, exact=8, lo=-60.0, hi=60.0))
        set_("layer_depths_mm", self._floats("layer_depths_mm", self.layer_depths_mm, lo=0.0, hi=500.0))

    @staticmethod
    def _floats(key: str, value: Any, exact: int | None = None, lo: float = -math.inf,
                hi: float = math.inf) -> tuple[float, ...]:
        try:
            vals = tuple(float(x) for x in value)
        except (TypeError, ValueError):
            raise UltrasoundParamError(key, f"expected a list of numbers, got {value!r}") from None
        if exact is not None and len(vals) != exact:
            raise UltrasoundParamError(key, f"expected {exact} values, got {len(vals)}")
        if not all(math.isfinite(x) and lo <= x <= hi for x in vals):
            raise UltrasoundParamError(key, f"values must be finite and within [{lo}, {hi}], got {value!r}")
        return vals

    # ---- derived values

    @property
    def depth_mm(self) -> float:
        """Imaging depth, mm (``25.4 * depth_in``)."""
        return MM_PER_INCH * self.depth_in

    @property
    def focus_depth_mm(self) -> float:
        """Transmit focus, mm (``focus_mm`` or ``depth_mm / 3``)."""
        return float(self.focus_mm) if self.focus_mm is not None else self.depth_mm / 3.0

    @property
    def wavelength_mm(self) -> float:
        """Wavelength at the centre frequency in soft tissue, mm."""
        return SPEED_OF_SOUND_MM_PER_US / self.frequency_mhz

    @property
    def gain_db(self) -> float:
        """Console gain in dB: ``gain_db_per_unit * (gain - 50)``."""
        return self.gain_db_per_unit * (self.gain - 50.0)

    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        """(su, sv): lateral mm per column (``field_width_mm / lines``), axial mm per row."""
        return self.field_width_mm / self.lines, self.depth_mm / self.samples

    def replace(self, **changes: Any) -> UltrasoundParams:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields."""
        d = dataclasses.asdict(self)
        d["tgc_db"] = list(self.tgc_db)
        d["layer_depths_mm"] = list(self.layer_depths_mm)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> UltrasoundParams:
        """Build from a (partial) dict; an unknown key raises :class:`UltrasoundParamError`."""
        d = dict(d or {})
        names = {f.name for f in dataclasses.fields(cls)}
        for k in d:
            if k not in names:
                raise UltrasoundParamError(str(k), f"unknown key (expected one of: {', '.join(sorted(names))})")
        return cls(**d)
