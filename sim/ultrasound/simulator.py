"""Ray-traced B-mode simulator of a linear array over a phantom (see :mod:`sim.ultrasound`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numba
import numpy as np
import open3d as o3d

from lpguide.calibration import ProbeCalibration, default_probetip_T_image
from sim.phantom.model import Phantom
from sim.ultrasound.params import SPEED_OF_SOUND_MM_PER_US, UltrasoundParams
from sim.ultrasound.speckle import ScattererField

__all__ = ["SimFrame", "UltrasoundSimulator", "MEDIA"]

#: Media codes along a ray (index into the per-medium tables); higher codes win where meshes overlap.
MEDIA = ("gel", "tissue", "csf", "bone")
GEL, TISSUE, CSF, BONE = range(4)

_LN10_20 = math.log(10.0) / 20.0


@dataclass
class SimFrame:
    """One simulated B-mode frame and its ground truth.

    Attributes
    ----------
    bmode : (samples, lines) uint8
        The image in the ``image`` frame: row v = axial sample (depth ``v * sv`` mm below the
        transducer face), column u = scan line (lateral ``u * su - field_width_mm / 2`` mm in
        probetip x). Pixel ``(u, v)`` sits at ``(u * su, v * sv, 0)`` mm, as in
        :func:`lpguide.calibration.default_probetip_T_image`.
    pixel_spacing_mm : (su, sv), mm per column and per row.
    mri_T_probetip : (4, 4) the probe pose that was imaged.
    mri_T_image : (4, 4) ``mri_T_probetip @ probetip_T_image``.
    bone_surface_px : (lines,) float, row coordinate v (fractional, ``depth / sv``) of the first
        bone surface on each line's central (in-plane) ray; NaN where the line meets no bone
        within the depth.
    bone_surface_uv : (n, 2) float, ``(u, v)`` pixel coordinates of those surface points.
    bone_mask : (samples, lines) bool, the truth bone region: on each line, the pixels from the
        first bone surface down to where the ray leaves that bone (the bone's thickness along the
        beam; pixels below the exit are not included). The IoU metric's reference.
    shadow_mask : (samples, lines) bool, all pixels at and below the first bone surface.
    frame_index : the noise realisation index used.
    seed : the simulator's seed.
    timings_s : wall time of the stages, s (``raycast``, ``physics``, ``total``).
    """

    bmode: np.ndarray
    pixel_spacing_mm: tuple[float, float]
    mri_T_probetip: np.ndarray
    mri_T_image: np.ndarray
    bone_surface_px: np.ndarray
    bone_surface_uv: np.ndarray
    bone_mask: np.ndarray
    shadow_mask: np.ndarray
    frame_index: int = 0
    seed: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)


def _gauss_kernel(sigma: float) -> np.ndarray:
    """Gaussian kernel with unit energy (sum of squares 1), float32 column (n, 1)."""
    sigma = max(float(sigma), 1e-3)
    half = max(1, int(math.ceil(3.0 * sigma)))
    x = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= np.sqrt(np.sum(k**2))
    return k.astype(np.float32).reshape(-1, 1)


class _SceneData:
    """The labelled Open3D scene and the per-geometry tables (shared between simulators)."""

    def __init__(self, phantom: Phantom):
        self.scene = o3d.t.geometry.RaycastingScene()
        medium, normals, offsets = [], [], []
        count = 0
        parts = [(phantom.tissue, TISSUE), (phantom.dural_sac, CSF)]
        parts += [(phantom.bones[k], BONE) for k in phantom.levels]
        for mesh, code in parts:
            gid = self.scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)),
            )
            assert int(gid) == len(medium)
            medium.append(code)
            offsets.append(count)
            n = np.asarray(mesh.face_normals, np.float64)
            normals.append(n)
            count += len(n)
        self.medium_of_geom = np.array(medium, np.int8)
        self.face_offset = np.array(offsets, np.int64)
        self.normals = np.vstack(normals)


class UltrasoundSimulator:
    """B-mode frames of a phantom seen by a linear array at a given probe pose.

    Parameters
    ----------
    phantom : Phantom
        Meshes in the ``mri`` frame (mm); tissue, dural sac and bones are ray cast together.
    params : UltrasoundParams, optional
        Scanner settings (defaults: GE 9L, 256 lines x 1000 samples, 5 in, 6 MHz, gain 60).

    Notes
    -----
    The scene and the scatterer lattice are built once (about a second); :meth:`replace` makes
    a simulator with other settings that shares them. :attr:`calibration` is the
    :class:`~lpguide.calibration.ProbeCalibration` of the produced images.
    """

    def __init__(self, phantom: Phantom, params: UltrasoundParams | None = None, *,
                 _scene: _SceneData | None = None, _field: ScattererField | None = None):
        self.phantom = phantom
        self.params = p = params if params is not None else UltrasoundParams()
        self._sd = _scene if _scene is not None else _SceneData(phantom)
        fkey = (p.seed, p.speckle_spacing_mm, p.speckle_cells, p.scatterer_fraction,
                p.speckle_smoothing_mm)
        if _field is not None and getattr(_field, "_key", None) == fkey:
            self._field = _field
        else:
            self._field = ScattererField(p.seed, p.speckle_spacing_mm, p.speckle_cells,
                                         p.scatterer_fraction, p.speckle_smoothing_mm)
            self._field._key = fkey
        self._texture = self._texture_field(p, _field)
        self._relief = self._relief_field(p, _field)
        self._setup()

    # ---------------------------------------------------------------------------------------
    # set-up (once per settings)

    @staticmethod
    def _smooth_field(shared: ScattererField | None, name: str, seed: int, length_mm: float,
                      cells: int) -> ScattererField:
        """A band-limited lattice of correlation length ``length_mm`` (spacing half of it), kept
        on the shared speckle field as ``_<name>`` so that :meth:`replace` reuses it."""
        key = (name, seed, length_mm)
        cached = getattr(shared, f"_{name}", None)
        if cached is not None and getattr(cached, "_key", None) == key:
            return cached
        f = ScattererField(seed, 0.5 * length_mm, cells, smoothing_mm=length_mm)
        f._key = key
        if shared is not None:
            setattr(shared, f"_{name}", f)
        return f

    @classmethod
    def _texture_field(cls, p: UltrasoundParams, shared: ScattererField | None) -> ScattererField | None:
        """The tissue-structure field (:attr:`UltrasoundParams.tissue_texture_db`), or None.

        A second scatterer lattice, its own seed, band-limited to the texture's correlation
        length (lattice spacing half of it, 96 cells: it repeats every 48 correlation lengths
        along its own rotated axes)."""
        if p.tissue_texture_db <= 0:
            return None
        return cls._smooth_field(shared, "texture", p.seed ^ 0x7E47, p.tissue_texture_mm, 96)

    @classmethod
    def _relief_field(cls, p: UltrasoundParams, shared: ScattererField | None) -> ScattererField | None:
        """The bone surface's relief and echo variation (:attr:`UltrasoundParams.bone_roughness_mm`,
        ``bone_echo_variation_db``): a complex lattice of their correlation length, its real part
        the relief, its imaginary part the amplitude (independent); None when both are off."""
        if p.bone_roughness_mm <= 0 and p.bone_echo_variation_db <= 0:
            return None
        return cls._smooth_field(shared, "relief", p.seed ^ 0xB0E5, p.bone_roughness_corr_mm, 64)

    def replace(self, **changes: Any) -> UltrasoundSimulator:
        """A simulator with some settings changed, sharing this one's scene (and lattice)."""
        return UltrasoundSimulator(self.phantom, self.params.replace(**changes),
                                   _scene=self._sd, _field=self._field)

    @property
    def calibration(self) -> ProbeCalibration:
        """The probe calibration of the images: size ``(lines, samples)``, field and depth."""
        p = self.params
        return ProbeCalibration(image_size_px=(p.lines, p.samples),
                                field_width_mm=p.field_width_mm, depth_mm=p.depth_mm)

    def lateral_fwhm_mm(self, depth_mm: np.ndarray) -> np.ndarray:
        """Two-way lateral beam width (FWHM, mm) at the given depths (mm).

        Transmit: a focused Gaussian beam, ``w0 * sqrt(1 + ((d - F) / DOF)**2)`` with
        ``w0 = 1.02 lambda F / D`` and ``DOF = 7 lambda (F / D)**2``. Receive: dynamic focusing
        at ``receive_f_number`` until the aperture ``D`` is reached, ``1.02 lambda d / D_rx(d)``.
        The two-way beam is their product: ``1/w^2 = 1/w_tx^2 + 1/w_rx^2``.
        """
        p = self.params
        lam, F, D = p.wavelength_mm, p.focus_depth_mm, p.aperture_mm
        d = np.maximum(np.asarray(depth_mm, float), 0.1)
        w0 = 1.02 * lam * F / D
        dof = 7.0 * lam * (F / D) ** 2
        w_tx = w0 * np.sqrt(1.0 + ((d - F) / dof) ** 2)
        d_rx = np.minimum(d / p.receive_f_number, D)
        w_rx = 1.02 * lam * d / d_rx
        return 1.0 / np.sqrt(1.0 / w_tx**2 + 1.0 / w_rx**2)

    def axial_fwhm_mm(self) -> float:
        """Axial resolution: the echo envelope's FWHM, ``pulse_cycles * wavelength / 2``, mm."""
        return self.params.pulse_cycles * self.params.wavelength_mm / 2.0

    def _setup(self) -> None:
        p = self.params
        L, S = p.lines, p.samples
        su, sv = p.pixel_spacing_mm
        self._su, self._dz = su, sv
        self._x_lines = np.arange(L) * su - 0.5 * p.field_width_mm  # probetip x of each line, mm
        # elevation rays: offsets across the slice, weighted by a Gaussian elevation profile
        E = p.elevation_rays
        if E == 1 or p.elevation_thickness_mm == 0:
            z = np.zeros(1)
        else:
            z = np.linspace(-0.5, 0.5, E) * p.elevation_thickness_mm
        sig = max(p.elevation_thickness_mm / 2.3548, 1e-6)
        w = np.exp(-0.5 * (z / sig) ** 2)
        if not np.any(z == 0):  # a central ray for the truth only
            z, w = np.append(z, 0.0), np.append(w, 0.0)
        self._z_rays = z
        self._w_rays = (w / w.sum()).astype(np.float32)
        self._center_ray = int(np.flatnonzero(z == 0)[0])
        ns = p.speckle_elevation_samples
        zs = np.linspace(-0.5, 0.5, ns) * p.elevation_thickness_mm if ns > 1 else np.zeros(1)
        ws = np.exp(-0.5 * (zs / sig) ** 2)
        ws = ws / np.sqrt(np.sum(ws**2))  # keep the RMS ~1 for independent planes
        self._speckle_planes = [(float(a), np.float32(b)) for a, b in zip(zs, ws)]
        E1 = len(z)
        local = np.zeros((E1, L, 3))
        local[:, :, 0] = self._x_lines[None, :]
        local[:, :, 1] = -p.ray_standoff_mm
        local[:, :, 2] = z[:, None]
        self._local_origins = local.reshape(-1, 3)
        # per-medium tables
        f = p.frequency_mhz
        self._alpha = np.array([0.0, p.attenuation_db_cm_mhz, p.csf_attenuation_db_cm_mhz,
                                p.bone_attenuation_db_cm_mhz]) * f  # dB/cm one way
        self._amp = np.array([0.0, p.tissue_echogenicity, p.csf_echogenicity, p.bone_echogenicity])
        self._lnamp = np.log(np.maximum(self._amp, math.exp(-50.0)))  # zero backscatter -> e**-50
        self._Z = np.array([p.impedance_gel_mrayl, p.impedance_tissue_mrayl, p.impedance_csf_mrayl,
                            p.impedance_bone_mrayl])
        c0 = SPEED_OF_SOUND_MM_PER_US * 1000.0
        self._speed_errors = (p.tissue_sound_speed_m_s != c0
                              or (p.fat_thickness_mm > 0 and p.fat_sound_speed_m_s != c0))
        # PSF kernels (unit energy, so the speckle RMS stays 1 for unit echogenicity)
        self._k_ax = _gauss_kernel(self.axial_fwhm_mm() / 2.3548 / sv)
        depths = np.arange(S) * sv
        n_bands = min(16, S)
        edges = np.linspace(0, S, n_bands + 1).round().astype(int)
        self._bands = []
        for a, b in zip(edges[:-1], edges[1:]):
            if b <= a:
                continue
            fw = float(self.lateral_fwhm_mm(depths[(a + b - 1) // 2]))
            self._bands.append((int(a), int(b), _gauss_kernel(fw / 2.3548 / su).ravel().copy()))
        self._speckle_row_scale = self._speckle_normalisation(S, L, su, sv)
        k_lat_focus = _gauss_kernel(float(self.lateral_fwhm_mm(p.focus_depth_mm)) / 2.3548 / su)
        # echo of a planar R = 1 interface at the focus: specular_echo_db above the speckle RMS
        self._spec_scale = 10 ** (p.specular_echo_db / 20) / (float(self._k_ax.max()) * float(k_lat_focus.sum()))
        # display: gray = a * ln(power) + b[row]
        tgc_auto = np.minimum(p.tgc_compensation * 2.0 * p.attenuation_db_cm_mhz * f * depths / 10.0,
                              p.tgc_max_db)
        slider_depths = (np.arange(8) + 0.5) / 8.0 * p.depth_mm
        tgc = tgc_auto + np.interp(depths, slider_depths, np.asarray(p.tgc_db))
        floor_db = p.white_level_db - p.dynamic_range_db
        scale = 255.0 / p.dynamic_range_db
        self._disp_a = np.float32(scale * 10.0 / math.log(10.0))
        self._disp_b = ((p.gain_db + tgc - floor_db) * scale + 0.5).astype(np.float32)[:, None]
        # electronic noise bank (complex Gaussian), referred to the TGC output: RMS
        # noise_floor_db (re the speckle RMS) after the depth gain, the same at every depth
        rng = np.random.default_rng(np.random.SeedSequence([p.seed, 0x0415E]))
        nrms = (10 ** ((p.noise_floor_db - tgc) / 20) / math.sqrt(2.0)).astype(np.float32)[:, None]
        self._noise = [rng.standard_normal((2, S, L), dtype=np.float32) * nrms
                       for _ in range(p.noise_frames)]
        self._rows = np.arange(S, dtype=np.float64)[:, None] * sv

    def _speckle_normalisation(self, S: int, L: int, su: float, sv: float) -> np.ndarray:
        """Per-row factor making the speckle RMS after the PSF 1 (unit echogenicity), (S, 1).

        The scatterer field is correlated over ~``speckle_smoothing_mm``, so the PSF's gain on it
        depends on the sampling; it is measured once on a fixed plane through the lattice.
        """
        re, im = self._field.sample_plane(np.zeros(3), np.array([su, 0.0, 0.0]),
                                          np.array([0.0, sv, 0.0]), (S, L))
        one = np.ones(1, np.float32)
        power = np.zeros((S, L), np.float32)
        for plane in (re, im):
            iq = cv2.sepFilter2D(plane, -1, one, self._k_ax, borderType=cv2.BORDER_REFLECT)
            for a, b, kx in self._bands:
                iq[a:b] = cv2.sepFilter2D(iq[a:b], -1, kx, one, borderType=cv2.BORDER_REFLECT)
            power += iq * iq
        centers, rms = [], []
        for a, b, _ in self._bands:
            centers.append(0.5 * (a + b - 1))
            rms.append(np.sqrt(power[a:b].mean()))
        scale = 1.0 / np.interp(np.arange(S), centers, rms)
        return scale.astype(np.float32)[:, None]

    # ---------------------------------------------------------------------------------------
    # per frame: the stages of :meth:`simulate`, each its own method

    def simulate(self, mri_T_probetip: np.ndarray, frame_index: int = 0) -> SimFrame:
        """Simulate the B-mode frame seen from a probe pose.

        The stages, in order (``timings_s`` reports each): :meth:`_cast` (one batched Embree ray
        cast), :meth:`_crossings` (the media along each ray), :meth:`_profiles` (diffuse echo
        level per sample, with attenuation), :meth:`_specular` (interface echoes and their
        reverberations), :meth:`_speckle` (the scatterer field on the plane),
        :meth:`_tissue_texture` (the tissue's structure, when on), :meth:`_echo_power` (the PSF,
        noise), :meth:`_display`
        (gain, TGC, log compression, 8 bit) and :meth:`_truth` (bone surface and masks).

        Parameters
        ----------
        mri_T_probetip : (4, 4) array_like
            Rigid pose of the probetip frame in the ``mri`` frame (mm).
        frame_index : int
            Picks the electronic-noise realisation (``frame_index % noise_frames``).

        Returns
        -------
        SimFrame
        """
        t0 = time.perf_counter()
        T = np.asarray(mri_T_probetip, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("mri_T_probetip must be a finite (4, 4) matrix")
        p = self.params
        hits, beam = self._cast(T)
        t1 = time.perf_counter()
        cr = self._crossings(*hits, beam, T=T)
        tk = {"sparse": time.perf_counter()}
        diffuse, levels = self._profiles(cr)
        tk["profiles"] = time.perf_counter()
        idx2, a2 = self._specular(cr, levels)
        tk["specular"] = time.perf_counter()
        f_re, f_im = self._speckle(T)
        tk["speckle"] = time.perf_counter()
        if self._texture is not None:  # the tissue's structure (tissue_texture_db > 0)
            diffuse *= self._tissue_texture(T)
            tk["texture"] = time.perf_counter()
        power = self._echo_power(f_re, f_im, diffuse, idx2, a2, frame_index)
        tk["psf"] = time.perf_counter()
        bmode = self._display(power)
        t2 = time.perf_counter()
        surf, uv, bone_mask, shadow = self._truth(cr)
        t3_ = time.perf_counter()
        tk["display"] = t2
        names, prev = list(tk), t1
        stages = {}
        for k in names:
            stages[f"physics_{k}"] = tk[k] - prev
            prev = tk[k]
        return SimFrame(
            bmode=bmode, pixel_spacing_mm=(self._su, self._dz), mri_T_probetip=T.copy(),
            mri_T_image=T @ default_probetip_T_image(p.field_width_mm),
            bone_surface_px=surf, bone_surface_uv=uv, bone_mask=bone_mask, shadow_mask=shadow,
            frame_index=int(frame_index), seed=p.seed,
            timings_s={"raycast": t1 - t0, "physics": t2 - t1, "truth": t3_ - t2,
                       "total": t3_ - t0, **stages},
        )

    def _cast(self, T: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        """Every ray of the frame cast at once: (t_hit, ray, geometry, primitive) and the beam."""
        R3, t3 = T[:3, :3], T[:3, 3]
        beam = R3[:, 1] / np.linalg.norm(R3[:, 1])
        origins = self._local_origins @ R3.T + t3
        rays = np.empty((len(origins), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = beam
        ans = self._sd.scene.list_intersections(o3d.core.Tensor(rays))
        hits = (ans["t_hit"].numpy().astype(np.float64), ans["ray_ids"].numpy().astype(np.int64),
                ans["geometry_ids"].numpy().astype(np.int64),
                ans["primitive_ids"].numpy().astype(np.int64))
        return hits, beam

    def _crossings(self, t_hit: np.ndarray, ray: np.ndarray, gid: np.ndarray, prim: np.ndarray,
                   beam: np.ndarray, T: np.ndarray | None = None) -> _Crossings:
        """The crossings along each ray, in order, with the media on both sides (``T``, the
        probe pose, places them in the mri frame for the bone's relief; needed when it is on)."""
        p = self.params
        L, S = p.lines, p.samples
        keep = t_hit <= p.ray_standoff_mm + p.depth_mm + 1.0
        t_hit, ray, gid, prim = t_hit[keep], ray[keep], gid[keep], prim[keep]
        order = np.lexsort((t_hit, ray))
        t_hit, ray, gid, prim = t_hit[order], ray[order], gid[order], prim[order]
        nrm = self._sd.normals[self._sd.face_offset[gid] + prim]
        dot = nrm @ beam
        # a ray through a shared edge or vertex can report the same crossing twice: keep one
        dup = np.zeros(len(t_hit), bool)
        dup[1:] = ((ray[1:] == ray[:-1]) & (gid[1:] == gid[:-1]) & (t_hit[1:] - t_hit[:-1] < 1e-4)
                   & (np.sign(dot[1:]) == np.sign(dot[:-1])))
        if dup.any():
            t_hit, ray, gid, dot = t_hit[~dup], ray[~dup], gid[~dup], dot[~dup]
        n = len(t_hit)
        med_geom = self._sd.medium_of_geom[gid]
        sign = np.where(dot < 0, 1, -1)  # outward normals: entering where the normal faces the beam
        first = np.ones(n, bool)
        first[1:] = ray[1:] != ray[:-1]
        start = np.maximum.accumulate(np.where(first, np.arange(n), 0))
        med_after = np.zeros(n, np.int64)
        for code in (TISSUE, CSF, BONE):  # priority: a later code overrides
            s = np.where(med_geom == code, sign, 0)
            c = np.cumsum(s)
            inside = c - (c - s)[start]
            med_after[inside > 0] = code
        med_before = np.zeros(n, np.int64)
        med_before[1:] = med_after[:-1]
        med_before[first] = GEL
        depth = t_hit - p.ray_standoff_mm
        e_idx, l_idx = np.divmod(ray, L)
        changed = med_before != med_after
        Z1, Z2 = self._Z[med_before], self._Z[med_after]
        rc = (Z2 - Z1) / (Z2 + Z1)
        # first entry into tissue per ray: skin (dermis band, fascia layers)
        skin = changed & (med_before == GEL) & (med_after == TISSUE)
        skin_first = skin & (np.cumsum(skin) - (np.cumsum(skin) - skin)[start] == 1)
        shown = depth
        if self._speed_errors:
            shown = self._displayed_depth(depth, ray, first, med_before, skin_first)
        bone_gain = np.ones(n)
        if self._relief is not None:
            if T is None:
                raise ValueError("the bone's relief needs the probe pose T")
            shown, bone_gain = self._bone_relief(shown, t_hit, ray, first, med_before, med_after, beam, T)
        ks = np.clip(np.ceil(shown / self._dz), 0, S).astype(np.int64)
        return _Crossings(n=n, ray=ray, depth=shown, ks=ks, e_idx=e_idx, l_idx=l_idx,
                          med_before=med_before, med_after=med_after, changed=changed, rc=rc,
                          cosang=np.abs(dot), skin_first=skin_first, true_depth=depth,
                          bone_gain=bone_gain)

    def _bone_relief(self, shown: np.ndarray, t_hit: np.ndarray, ray: np.ndarray, first: np.ndarray,
                     med_before: np.ndarray, med_after: np.ndarray, beam: np.ndarray,
                     T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each bone entry moved along the beam by the relief at its point (kept between the
        crossings before and after it on its ray), and its echo's amplitude factor."""
        p = self.params
        n = len(shown)
        entry = np.flatnonzero((med_after == BONE) & (med_before != BONE))
        gain = np.ones(n)
        if entry.size == 0:
            return shown, gain
        pts = self._local_origins[ray[entry]] @ T[:3, :3].T + T[:3, 3] + t_hit[entry, None] * beam
        re, im = self._relief.sample_points(pts)
        out = shown.copy()
        if p.bone_roughness_mm > 0:
            d = shown[entry] + p.bone_roughness_mm * math.sqrt(2.0) * re.astype(np.float64)
            last = np.append(first[1:], True)  # the ray's last crossing
            lo = np.where(first[entry], -np.inf, shown[np.maximum(entry - 1, 0)] + 1e-3)
            hi = np.where(last[entry], np.inf, shown[np.minimum(entry + 1, n - 1)] - 1e-3)
            out[entry] = np.clip(d, lo, np.maximum(lo, hi))
        if p.bone_echo_variation_db > 0:
            k = p.bone_echo_variation_db * _LN10_20
            gain[entry] = np.exp(k * math.sqrt(2.0) * im.astype(np.float64) - k * k)  # mean power 1
        return out, gain

    def _displayed_depth(self, depth: np.ndarray, ray: np.ndarray, first: np.ndarray,
                         med_before: np.ndarray, skin_first: np.ndarray) -> np.ndarray:
        """Where the scanner shows each crossing: the echo's travel time times 1540 m/s / 2, i.e.
        the sum over the segments above it (below the transducer face) of their length times
        1540 / c, c the speed of sound of the segment's medium (in tissue: the fat's for the
        first ``fat_thickness_mm`` under the skin, the tissue's below)."""
        p = self.params
        c0 = SPEED_OF_SOUND_MM_PER_US * 1000.0  # m/s the scanner assumes
        below = np.maximum(depth, 0.0)
        prev = np.empty_like(below)
        prev[0] = 0.0
        prev[1:] = below[:-1]
        prev[first] = 0.0  # each ray's first segment starts at the face
        shown = below - prev  # gel, CSF and bone keep 1540 m/s (nothing below bone shows)
        tissue = med_before == TISSUE
        if np.any(tissue):
            # the ray's skin depth (+inf where it never enters tissue), for every crossing
            skin_at = np.full(int(ray.max()) + 1, np.inf)
            skin_at[ray[skin_first]] = depth[skin_first]
            ds = skin_at[ray]
            a, b = prev[tissue], below[tissue]
            fat = np.clip(np.minimum(b, ds[tissue] + p.fat_thickness_mm) - np.maximum(a, ds[tissue]), 0.0, None)
            shown[tissue] = fat * (c0 / p.fat_sound_speed_m_s) + (b - a - fat) * (c0 / p.tissue_sound_speed_m_s)
        # a cumulative sum per ray
        cum = np.cumsum(shown)
        start = np.maximum.accumulate(np.where(first, np.arange(len(depth)), 0))
        out = cum - (cum - shown)[start]
        return np.where(depth > 0.0, out, depth)

    def _profile_events(self, cr: _Crossings) -> tuple[np.ndarray, ...]:
        """The jumps of the log diffuse level along each ray: ``(rows, cols, dP, dQ)``.

        With c = ln(10) / 20, the log diffuse level of sample s on a ray (a column, ``col`` =
        elevation ray * lines + line) is ``Q(s) - (s + 1) P(s) + ln(amp_gel)``, where P and Q
        are the sums of the jumps at rows <= s: P the jump of c * attenuation rate (dB/sample),
        Q the jump of ln(amp) + c * (rate * ks - loss); the skin's dermis band and the
        subcutaneous band add a jump of ln(amp) where they start and take it back where they end.
        """
        p = self.params
        L, S = p.lines, p.samples
        dz = self._dz
        col = cr.e_idx * L + cr.l_idx
        ks, depth = cr.ks, cr.depth
        c_ln = _LN10_20
        rate = (self._alpha[cr.med_after] - self._alpha[cr.med_before]) * (2.0 * dz / 10.0)
        with np.errstate(divide="ignore"):
            loss = -20.0 * np.log10(np.maximum(1.0 - cr.rc**2, 1e-12))  # two-way transmission loss, dB
        lnamp = self._lnamp[cr.med_after] - self._lnamp[cr.med_before]
        dens = ks < S
        rows, cols = [ks[dens]], [col[dens]]
        dP, dQ = [(c_ln * rate)[dens]], [(lnamp + c_ln * (rate * ks - loss))[dens]]
        bands = []
        if p.skin_echogenicity > 0 and p.skin_thickness_mm > 0:
            jump = math.log1p(p.skin_echogenicity / max(p.tissue_echogenicity, 1e-6))
            bands.append((0.0, p.skin_thickness_mm, jump))
        if p.subcutaneous_echogenicity_db != 0 and p.subcutaneous_mm > 0:
            # the band under the dermis: its echogenicity relative to the tissue below
            bands.append((p.skin_thickness_mm, p.skin_thickness_mm + p.subcutaneous_mm,
                          p.subcutaneous_echogenicity_db * c_ln))
        sf = cr.skin_first
        for d0, d1, jump in bands:
            for dd, sign in ((d0, 1.0), (d1, -1.0)):
                kb = ks[sf] if dd == 0.0 else np.clip(np.ceil((depth[sf] + dd) / dz), 0, S).astype(np.int64)
                inside = kb < S
                rows.append(kb[inside])
                cols.append(col[sf][inside])
                dP.append(np.zeros(int(inside.sum())))
                dQ.append(np.full(int(inside.sum()), sign * jump))
        return (np.concatenate(rows), np.concatenate(cols), np.concatenate(dP), np.concatenate(dQ))

    def _level_queries(self, cr: _Crossings) -> tuple[np.ndarray, np.ndarray]:
        """Where :meth:`_specular` needs the log diffuse level: just above each crossing, then at
        each fascia layer under the skin (one block per layer); ``(rows, cols)``."""
        p = self.params
        L, S = p.lines, p.samples
        col = cr.e_idx * L + cr.l_idx
        rows, cols = [np.clip(cr.ks - 1, 0, S - 1)], [col]
        if p.layer_reflection > 0 and p.layer_depths_mm:
            sf = cr.skin_first & (self._w_rays[cr.e_idx] > 0)
            for dl in p.layer_depths_mm:
                rows.append(np.clip(np.ceil((cr.depth[sf] + dl) / self._dz), 0, S - 1).astype(np.int64))
                cols.append(col[sf])
        return np.concatenate(rows), np.concatenate(cols)

    def _profiles(self, cr: _Crossings) -> tuple[np.ndarray, np.ndarray]:
        """The diffuse echo level of every sample, ``diffuse (S, L)`` (the elevation rays'
        weighted sum, times the speckle normalisation), and the log level at
        :meth:`_level_queries`.

        One compiled pass (:func:`_walk_profiles`) down the rows: each ray's P and Q change only
        at its :meth:`_profile_events`; between them the level falls by the constant factor
        ``exp(-P)`` per sample. :meth:`_profiles_numpy` is the same with column sums of a dense
        event image (the reference the tests hold it to)."""
        p = self.params
        L, S = p.lines, p.samples
        EL = len(self._z_rays) * L
        ev = self._profile_events(cr)
        q_rows, q_cols = self._level_queries(cr)
        diffuse = np.empty((S, L), np.float32)
        levels = np.empty(len(q_rows), np.float64)
        _walk_profiles(*ev, S, EL, L, self._w_rays, float(self._lnamp[GEL]),
                       self._speckle_row_scale.ravel(), q_rows, q_cols, diffuse, levels)
        return diffuse, levels

    def _profiles_numpy(self, cr: _Crossings) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_profiles` in numpy (the reference of the compiled pass; slower): the events
        scattered into a dense image (rows = samples, columns = (P or Q, elevation ray, line)),
        summed down the columns in float64, the level exponentiated at every sample."""
        p = self.params
        L, S = p.lines, p.samples
        E1 = len(self._z_rays)
        EL = E1 * L
        rows, cols, dP, dQ = self._profile_events(cr)
        D = np.zeros((S, 2 * EL), np.float64)
        np.add.at(D, (rows, cols), dP)
        np.add.at(D, (rows, EL + cols), dQ)
        cum = np.cumsum(D, axis=0)
        P, Q = cum[:, :EL], cum[:, EL:]
        s1 = np.arange(1, S + 1, dtype=np.float64)[:, None]
        logd = np.maximum(Q - s1 * P + self._lnamp[GEL], -60.0)
        expo = np.exp(logd)
        diffuse = np.zeros((S, L))
        for e in range(E1):
            if self._w_rays[e] > 0:
                diffuse += expo[:, e * L : (e + 1) * L] * float(self._w_rays[e])
        diffuse *= self._speckle_row_scale
        q_rows, q_cols = self._level_queries(cr)
        levels = Q[q_rows, q_cols] - (q_rows + 1) * P[q_rows, q_cols] + self._lnamp[GEL]
        return diffuse.astype(np.float32), levels

    def _specular(self, cr: _Crossings, levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Specular echoes (and their reverberations), splatted at sub-sample depth: the flat
        image indices and amplitudes to add. ``levels``: the log diffuse level at
        :meth:`_level_queries` (from :meth:`_profiles`)."""
        p = self.params
        L, S = p.lines, p.samples
        dz = self._dz
        depth, l_idx = cr.depth, cr.l_idx
        # two-way path attenuation (as an amplitude factor) to each crossing: exp(-c A)
        n = cr.n
        g = np.exp(np.minimum(levels[:n] - self._lnamp[cr.med_before], 0.0))
        wr = self._w_rays[cr.e_idx]
        cos_n = cr.cosang ** p.specular_exponent
        if p.bone_diffuse_fraction > 0:  # a rough bone surface scatters part of its echo diffusely
            bone = cr.changed & ((cr.med_after == BONE) | (cr.med_before == BONE))
            d = p.bone_diffuse_fraction
            cos_n = np.where(bone, (1.0 - d) * cos_n + d * cr.cosang, cos_n)
        sel = cr.changed & (wr > 0)
        ech_d = [depth[sel]]
        ech_a = [self._spec_scale * cr.rc[sel] * cos_n[sel] * g[sel] * wr[sel] * cr.bone_gain[sel]]
        ech_l = [l_idx[sel]]
        ech_g = [g[sel]]
        if p.layer_reflection > 0 and p.layer_depths_mm:
            sf = cr.skin_first & (wr > 0)  # as in _level_queries
            m = int(sf.sum())
            for i, dl in enumerate(p.layer_depths_mm):
                dd = depth[sf] + dl
                # the layer's echo follows the local diffuse level (none in gel, weak in CSF)
                gl = np.exp(np.minimum(levels[n + i * m : n + (i + 1) * m], 10.0)) / self._amp[TISSUE]
                ech_d.append(dd)
                ech_a.append(self._spec_scale * math.sqrt(p.layer_reflection) * cos_n[sf] * gl * wr[sf])
                ech_l.append(l_idx[sf])
                ech_g.append(gl)
        d_all, a_all, l_all = np.concatenate(ech_d), np.concatenate(ech_a), np.concatenate(ech_l)
        if p.reverberation > 0 and p.reverberation_orders > 0:
            g_all = np.concatenate(ech_g)
            parts_d, parts_a, parts_l = [d_all], [a_all], [l_all]
            for k in range(2, 2 + p.reverberation_orders):
                parts_d.append(d_all * k)
                parts_a.append(a_all * (p.reverberation * g_all) ** (k - 1))
                parts_l.append(l_all)
            d_all, a_all, l_all = (np.concatenate(parts_d), np.concatenate(parts_a),
                                   np.concatenate(parts_l))
        pos = d_all / dz
        ok = (pos >= 0) & (pos < S - 1) & (a_all != 0)
        pos, a_all, l_all = pos[ok], a_all[ok], l_all[ok]
        s0 = np.floor(pos).astype(np.int64)
        fr = pos - s0
        idx0 = s0 * L + l_all
        idx2 = np.concatenate([idx0, idx0 + L])
        w2 = np.concatenate([1.0 - fr, fr])
        a2 = (np.concatenate([a_all, a_all]) * w2).astype(np.float32)
        return idx2, a2

    def _speckle(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The scatterer field on the image plane (real and imaginary parts, (S, L))."""
        p = self.params
        R3, t3 = T[:3, :3], T[:3, 3]
        o_mri = R3 @ np.array([self._x_lines[0], 0.0, 0.0]) + t3
        f_re = f_im = None
        for z_e, w_e in self._speckle_planes:
            a_re, a_im = self._field.sample_plane(o_mri + z_e * R3[:, 2], R3[:, 0] * self._su,
                                                  R3[:, 1] * self._dz, (p.samples, p.lines))
            if f_re is None:
                f_re, f_im = a_re * w_e, a_im * w_e
            else:
                f_re += a_re * w_e
                f_im += a_im * w_e
        return f_re, f_im

    def _tissue_texture(self, T: np.ndarray) -> np.ndarray:
        """The tissue structure's amplitude factor on the image plane, (S, L), mean power 1."""
        p = self.params
        R3, t3 = T[:3, :3], T[:3, 3]
        o_mri = R3 @ np.array([self._x_lines[0], 0.0, 0.0]) + t3
        stretch = np.array([1.0, p.tissue_texture_anisotropy, 1.0])  # short along mri y (depth)
        # smooth on the pixel scale: sampled within half a lattice cell (a quarter of its
        # smoothing) and interpolated, 0.5-0.8 % RMS of the field from the full sampling
        g = self._texture.sample_smooth_plane(o_mri * stretch, R3[:, 0] * self._su * stretch,
                                              R3[:, 1] * self._dz * stretch, (p.samples, p.lines),
                                              max_step_cells=0.5)
        k = np.float32(p.tissue_texture_db * _LN10_20)
        g *= np.float32(math.sqrt(2.0)) * k  # the real part has variance 1/2
        g -= k * k  # E[exp(2 k g)] = exp(2 k^2): keep the mean power
        return cv2.exp(g)

    def _echo_power(self, f_re: np.ndarray, f_im: np.ndarray, diffuse: np.ndarray,
                    idx2: np.ndarray, a2: np.ndarray, frame_index: int) -> np.ndarray:
        """Reflectivity (speckle x diffuse level + specular echoes) through the PSF (baseband IQ),
        plus electronic noise; returns the detected power (S, L)."""
        p = self.params
        noise = self._noise[frame_index % p.noise_frames]
        one = np.ones(1, np.float32)
        power = None
        for plane, spec, nz in ((f_re, a2, noise[0]), (f_im, None, noise[1])):
            plane *= diffuse
            if spec is not None:  # specular echoes in phase (real), see the module notes
                _add_at(plane.reshape(-1), idx2, spec)
            iq = cv2.sepFilter2D(plane, -1, one, self._k_ax, borderType=cv2.BORDER_REFLECT)
            for a, b, kx in self._bands:
                iq[a:b] = cv2.sepFilter2D(iq[a:b], -1, kx, one, borderType=cv2.BORDER_REFLECT)
            iq += nz
            if power is None:
                power = cv2.multiply(iq, iq)
            else:
                power += cv2.multiply(iq, iq)
        return power

    def _display(self, power: np.ndarray) -> np.ndarray:
        """Detection, gain, TGC, log compression, 8 bit."""
        power += np.float32(1e-30)
        gray = cv2.log(power)
        gray *= self._disp_a
        gray += self._disp_b
        np.clip(gray, 0.0, 255.0, out=gray)
        return gray.astype(np.uint8)

    def _truth(self, cr: _Crossings) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Truth on the central ray of each line: bone surface row, its (u, v), bone and shadow masks."""
        p = self.params
        L, n = p.lines, cr.n
        med_after, med_before, depth = cr.med_after, cr.med_before, cr.true_depth  # the geometry
        c = self._center_ray
        on_c = cr.e_idx == c
        entry = on_c & cr.changed & (med_after == BONE) & (med_before != BONE)
        d_en = np.full(L, np.inf)
        d_ex = np.full(L, np.inf)
        if np.any(entry):
            idx = np.flatnonzero(entry)
            lines_e = cr.l_idx[idx]
            uniq, firsts = np.unique(lines_e, return_index=True)
            ie = idx[firsts]
            d_en[uniq] = depth[ie]
            nonbone = np.where(med_after != BONE, np.arange(n), n)
            nxt = np.minimum.accumulate(nonbone[::-1])[::-1]
            j = np.append(nxt, n)[ie + 1]
            valid = j < n
            valid[valid] &= cr.ray[j[valid]] == cr.ray[ie[valid]]
            d_ex[uniq[valid]] = depth[j[valid]]
        in_view = (d_en >= 0) & (d_en < p.depth_mm)
        d_en[~in_view] = np.inf
        surf = np.where(in_view, d_en / self._dz, np.nan)
        cols = np.flatnonzero(in_view)
        uv = np.stack([cols.astype(float), surf[cols]], axis=1)
        shadow = self._rows >= d_en[None, :]
        bone_mask = shadow & (self._rows < d_ex[None, :])
        return surf, uv, bone_mask, shadow


@dataclass
class _Crossings:
    """The ordered ray-mesh crossings of one frame (one entry per crossing)."""

    n: int
    ray: np.ndarray  # ray index = elevation ray * lines + line
    depth: np.ndarray  # below the transducer face, mm
    ks: np.ndarray  # first sample at or below the crossing
    e_idx: np.ndarray  # elevation ray
    l_idx: np.ndarray  # scan line
    med_before: np.ndarray  # medium code before the crossing
    med_after: np.ndarray
    changed: np.ndarray  # the medium changes (an interface)
    rc: np.ndarray  # amplitude reflection coefficient
    cosang: np.ndarray  # |cos| of the incidence angle
    skin_first: np.ndarray  # the ray's first entry into tissue (the skin)
    true_depth: np.ndarray  # the geometric depth (``depth`` is where the scanner shows it)
    bone_gain: np.ndarray  # the bone echo's amplitude factor (bone_echo_variation_db; 1 elsewhere)


@numba.njit(cache=True, nogil=True)
def _add_at(flat, idx, values):  # pragma: no cover - compiled
    """``numpy.add.at(flat, idx, values)``: added one by one in order (the same float32 sums; 30x
    faster than numpy's for the ~10^4 specular echoes of a frame)."""
    for i in range(idx.size):
        flat[idx[i]] += values[i]


@numba.njit(cache=True)
def _bucket_by_row(rows, S):  # pragma: no cover - compiled
    """A counting sort by row: ``order[start[s]:start[s + 1]]`` are the indices with row ``s``."""
    start = np.zeros(S + 1, np.int64)
    for i in range(rows.size):
        start[rows[i] + 1] += 1
    for s in range(S):
        start[s + 1] += start[s]
    order = np.empty(rows.size, np.int64)
    fill = start[:-1].copy()
    for i in range(rows.size):
        r = rows[i]
        order[fill[r]] = i
        fill[r] += 1
    return start, order


@numba.njit(cache=True)
def _walk_profiles(ev_rows, ev_cols, ev_dp, ev_dq, S, EL, L, w_rays, ln_gel, row_scale, q_rows, q_cols,
                   diffuse, levels):  # pragma: no cover - compiled
    """:meth:`UltrasoundSimulator._profiles` in one pass down the rows (see there): the events
    bucketed by row, each column's P and Q updated at its events, the level ``exp(Q - (s + 1) P
    + ln_gel)`` (floored at ``e**-60``) recomputed there and carried down by the factor
    ``exp(-P)`` in between; ``diffuse[s, l]`` the elevation rays' weighted sum times
    ``row_scale[s]``, ``levels[i]`` the (unfloored) log level at ``(q_rows[i], q_cols[i])``."""
    floor_ln = -60.0
    floor = math.exp(floor_ln)
    ev_start, ev_order = _bucket_by_row(ev_rows, S)
    q_start, q_order = _bucket_by_row(q_rows, S)
    E1 = EL // L
    P = np.zeros(EL)
    Q = np.zeros(EL)
    level = np.full(EL, math.exp(max(ln_gel, floor_ln)))  # every ray starts in the gel
    step = np.ones(EL)
    acc = np.empty(L)
    for s in range(S):
        if s > 0:  # between events the log level falls by P per sample (branch-free: vectorised)
            for c in range(EL):
                level[c] = max(level[c] * step[c], floor)
        for j in range(ev_start[s], ev_start[s + 1]):
            c = ev_cols[ev_order[j]]
            P[c] += ev_dp[ev_order[j]]
            Q[c] += ev_dq[ev_order[j]]
        for j in range(ev_start[s], ev_start[s + 1]):  # where an event fell: the exact level
            c = ev_cols[ev_order[j]]
            level[c] = math.exp(max(Q[c] - (s + 1) * P[c] + ln_gel, floor_ln))
            step[c] = math.exp(-P[c])
        for j in range(q_start[s], q_start[s + 1]):
            i = q_order[j]
            c = q_cols[i]
            levels[i] = Q[c] - (s + 1) * P[c] + ln_gel
        for u in range(L):
            acc[u] = 0.0
        for e in range(E1):
            w = w_rays[e]
            if w > 0:
                for u in range(L):
                    acc[u] += w * level[e * L + u]
        rs = row_scale[s]
        for u in range(L):
            diffuse[s, u] = acc[u] * rs
