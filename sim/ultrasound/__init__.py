"""B-mode ultrasound simulator of the digital twin: a linear array (GE 9L) over a phantom.

Image geometry
--------------
A frame is ``lines`` scan lines x ``samples`` axial samples (default 256 x 1000). The B-mode
image has shape ``(samples, lines)``: row v is the axial sample at depth ``v * sv`` mm below the
transducer face, column u is the scan line at probetip ``x = u * su - field_width_mm / 2``, with
``(su, sv) = (field_width_mm / lines, depth_mm / samples)`` (0.207 x 0.127 mm at the defaults;
not square: the spacing is kept beside the image as everywhere in lpguide).
``UltrasoundSimulator.calibration`` is the matching :class:`lpguide.calibration.ProbeCalibration`
(``probetip_T_image`` = :func:`lpguide.calibration.default_probetip_T_image`). The screen
picture (:func:`sim.ultrasound.screen.compose_screen`) resizes it to square screen pixels.

Physics (each effect and its parameter in :class:`UltrasoundParams`)
--------------------------------------------------------------------
One batched ``list_intersections`` call of an Open3D ``RaycastingScene`` (Embree) holding the
tissue block (its posterior face is the skin), the dural sac and every vertebra casts
``elevation_rays`` rays per line (offsets across ``elevation_thickness_mm`` in probetip z) along
the beam. The ordered crossings give, per ray, the medium (gel outside, tissue, CSF, bone) of
every sample, the interfaces and the incidence angle (from the hit triangle's normal).

- Attenuation (``attenuation_db_cm_mhz``, ``bone_attenuation_db_cm_mhz``,
  ``csf_attenuation_db_cm_mhz``): frequency dependent, two-way: ``2 * alpha * f * path``,
  integrated along each ray through the media it crosses.
- Interfaces (``impedance_*_mrayl``): intensity reflection ``R = ((Z2 - Z1) / (Z2 + Z1))**2``
  (tissue 1.63 / bone 7.8 MRayl: R = 0.43) and transmission loss ``1 - R`` each way.
- Specular echo (``specular_exponent``, ``specular_echo_db``): amplitude ``sqrt(R) *
  cos(theta)**n`` times the path attenuation, theta the angle between beam and surface normal
  (from the hit triangle), placed at the sub-sample depth of the crossing (split between the two
  nearest samples). Specular echoes add in phase across lines and elevation rays: the carrier's
  interference along a surface is not modelled (a 0.2 mm line pitch would alias it); the
  angle dependence is carried by ``cos(theta)**n``.
- Acoustic shadow: below a bone entry the beam has lost ``1 - R`` and then ~24 dB/mm (two-way,
  6 MHz) inside the bone, so only the electronic noise remains (``noise_floor_db``, referred to
  the depth-gain output, so constant with depth; dark, not zero). The bone's own backscatter
  (``bone_echogenicity``) in the first ~0.5 mm, before its attenuation extinguishes the beam,
  gives the bright cortex that stays visible at oblique incidence.
- A rough bone surface (``bone_roughness_mm``, ``bone_roughness_corr_mm``,
  ``bone_echo_variation_db``, ``bone_diffuse_fraction``; off by default): each bone entry's echo
  moved along the beam by a relief field fixed in the ``mri`` frame, its amplitude varied by a
  second one, and a diffuse share following ``cos(theta)``; the truth stays on the mesh.
- Speckle (``speckle_spacing_mm``, ``speckle_cells``, ``scatterer_fraction``,
  ``*_echogenicity``): a lattice of complex Gaussian scatterers fixed in the ``mri`` frame
  (:class:`~sim.ultrasound.speckle.ScattererField`), sampled on the image plane and weighted by
  each sample's medium backscatter and two-way attenuation (averaged over the elevation rays).
  Convolved with the PSF, it is a complex Gaussian field: a Rayleigh envelope (SNR 1.91). The
  same tissue gives the same speckle when the probe returns; a 0.1 mm shift keeps it
  correlated, a few mm decorrelates it. (The lattice is sampled on the central plane; averaging
  more elevation samples would only give another complex Gaussian of the same statistics.)
- Point spread function, in baseband IQ: axially the Gaussian envelope of a ``pulse_cycles``
  pulse at ``frequency_mhz`` (FWHM ``pulse_cycles * lambda / 2``; the carrier itself is
  demodulated away: the scatterers' complex amplitudes carry the random phases); laterally a depth-dependent Gaussian (``focus_mm``, ``aperture_mm``,
  ``receive_f_number``: focused transmit beam times dynamic receive focusing, applied in 16
  depth bands); in elevation the slice thickness via the averaged elevation rays.
- Skin (``skin_echogenicity``, ``skin_thickness_mm``): the gel/tissue interface echo plus a
  brighter dermis band; ``layer_depths_mm`` / ``layer_reflection``: weak fascia echoes that
  follow the skin.
- Reverberation (``reverberation``, ``reverberation_orders``): each specular echo at depth d
  recurs at ``k * d`` with amplitude times ``(reverberation * path_loss)**(k - 1)``.
- Display: ``gain`` (console 0-100, ``gain_db_per_unit`` dB per unit around 50), automatic depth
  gain (``tgc_compensation``, ``tgc_max_db``) plus the 8 ``tgc_db`` sliders, log compression over
  ``dynamic_range_db`` below ``white_level_db``, 8-bit output.

Determinism: the lattice (rotation, offset, amplitudes) and the noise bank are drawn from
``numpy.random.default_rng`` seeded by ``seed`` only; the same seed, pose and ``frame_index``
give bit-identical frames.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from sim.ultrasound.params import UltrasoundParamError, UltrasoundParams

if TYPE_CHECKING:
    from sim.phantom.model import Phantom
    from sim.ultrasound.screen import compose_screen
    from sim.ultrasound.simulator import SimFrame, UltrasoundSimulator

# the simulator and the screen (Open3D, OpenCV) are imported when first used, so that reading
# the parameters (the scenario schema does) stays light
_LAZY = {"SimFrame": "sim.ultrasound.simulator", "UltrasoundSimulator": "sim.ultrasound.simulator",
         "compose_screen": "sim.ultrasound.screen"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "UltrasoundParamError",
    "UltrasoundParams",
    "SimFrame",
    "UltrasoundSimulator",
    "compose_screen",
    "pose_from_axes",
    "skin_point_above",
    "probe_pose_over",
]


def pose_from_axes(origin_mri: np.ndarray, x_axis: np.ndarray, y_axis: np.ndarray) -> np.ndarray:
    """``mri_T_probetip`` from the probe's lateral (x) and beam (y) axes in ``mri``.

    Parameters
    ----------
    origin_mri : (3,) centre of the transducer face, mm, in ``mri``.
    x_axis : (3,) array direction (image u), orthogonalised against ``y_axis``.
    y_axis : (3,) beam direction (into the body, image v).

    Returns
    -------
    mri_T_probetip : (4, 4), columns = probetip x, y, z = x cross y (right handed), origin.
    """
    y = np.asarray(y_axis, float)
    y = y / np.linalg.norm(y)
    x = np.asarray(x_axis, float)
    x = x - (x @ y) * y
    x = x / np.linalg.norm(x)
    z = np.cross(x, y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, np.asarray(origin_mri, float)
    return T


def skin_point_above(phantom: Phantom, point_mri: np.ndarray) -> np.ndarray:
    """Where a ray from ``point_mri`` in +y (posterior) meets the skin, (3,) mm in ``mri``.

    Raises ValueError if the ray misses the skin.
    """
    from lpguide.geometry.raycast import MeshScene

    p = np.asarray(point_mri, float)
    t, _ = MeshScene(phantom.skin).first_hit(p[None], np.array([[0.0, 1.0, 0.0]]))
    if not np.isfinite(t[0]):
        raise ValueError(f"no skin above {p.tolist()}")
    return p + np.array([0.0, t[0], 0.0])


def probe_pose_over(phantom: Phantom, level: str, orientation: str = "horizontal",
                    press_mm: float = 1.0, lateral_offset_mm: float = 0.0) -> np.ndarray:
    """A probe pose on the skin over a vertebra or an interspinous space, beam anterior (-y).

    Parameters
    ----------
    phantom : Phantom
    level : ``"L3"`` (over that spinous tip) or ``"L3/L4"`` (over that interspinous target).
    orientation : ``"horizontal"`` (transverse: array along +x, lateral) or ``"vertical"``
        (sagittal, in-plane with the spine: array along -z, so cranial is on the image's left).
    press_mm : the probe face sits this far inside the skin (it indents the tissue).
    lateral_offset_mm : shift of the probe along mri x (a paramedian placement).

    Returns
    -------
    mri_T_probetip : (4, 4)
    """
    lm = phantom.landmarks
    pt = lm.interspinous_targets[level] if "/" in level else lm.spinous_tips[level]
    pt = np.asarray(pt, float) + np.array([lateral_offset_mm, 0.0, 0.0])
    skin = skin_point_above(phantom, pt) - np.array([0.0, press_mm, 0.0])
    if orientation == "horizontal":
        x = np.array([1.0, 0.0, 0.0])
    elif orientation == "vertical":
        x = np.array([0.0, 0.0, -1.0])
    else:
        raise ValueError(f"orientation must be 'horizontal' or 'vertical', got {orientation!r}")
    return pose_from_axes(skin, x, np.array([0.0, -1.0, 0.0]))
