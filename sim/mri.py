"""The twin's synthetic T1-weighted MRI of a :class:`~sim.phantom.model.Phantom`, written as DICOM.

Intensity model (physical units = stored DICOM values, Rescale Slope 1, Intercept 0)
------------------------------------------------------------------------------------
Every structure ``s`` (the tissue block, the dural sac, the union of the bones: the minimum of the
per-vertebra signed distances, so vertebrae may touch) contributes a
partial-volume fraction ``f_s = clip(1/2 - d_s / w, 0, 1)``, a linear ramp of the exact signed
distance ``d_s`` (mm, negative inside) to its watertight mesh, ``w = ramp_mm`` wide (default
2.0 mm). The noiseless signal is::

    g      = clip((d_bone - w/2) / (w/2), 0, 1)        # a thin soft-tissue sleeve (dura,
                                                       # epidural fat) around bone: no CSF there
    I_in   = soft + g * f_csf * (csf - soft)
    I_in   = I_in + f_bone * (bone - I_in)
    I      = air + f_tissue * (I_in - air)

so that across every bone surface ``I = soft + (bone - soft) * f_bone`` is exactly linear in
``d_bone`` over ``|d_bone| <= w/2`` and its level ``(soft + bone) / 2`` is the bone surface.
Marching cubes interpolates linearly along voxel edges (at most 1 mm long, so both samples of a
crossing edge are within 1 mm of the surface, i.e. on the linear part when ``w >= 2 mm``): the
iso-surface then reproduces the mesh to sub-voxel accuracy. T1-like default classes:
air 0, CSF 200, soft tissue 600, bone (fatty marrow) 1200.

The signal is multiplied by a smooth bias field ``1 + bias_field * p(u, v, w)`` (``p`` a random
quadratic polynomial of the normalised grid coordinates, scaled to ``max |p| = 1`` over the field of
view; default ``bias_field = 0.10``, i.e. +-10 %), then Rician noise is added: the magnitude of the
complex signal ``(I + n1) + i n2`` with ``n1, n2 ~ N(0, noise_sigma^2)`` (default 20, SNR 30 in soft
tissue). Air therefore reads about ``noise_sigma * sqrt(pi / 2)`` (Rayleigh). Under a local bias
factor ``b`` a global threshold at ``(soft + bone) / 2`` finds the bone surface displaced outward by
``w * (1/2 - ((soft + bone) / (2 b) - soft) / (bone - soft))``: about 0.14 mm at b = 1.05 and
0.27 mm at b = 1.10 with the defaults (mean over the bones of the test phantoms: < 0.1 mm).

Exact signed distances come from Open3D's ``RaycastingScene`` (distance to the triangles, inside
from ray-parity occupancy with 3 rays), but only in a narrow band: each slice is evaluated on a
coarse-to-fine pyramid (strides ~4.7 mm, ~1.2 mm, 1 voxel in-plane); since a distance function is
1-Lipschitz, a coarse node with ``|d| = D`` proves that every point closer than ``D - w/2`` to it
lies on the saturated part of the ramp (and on the same side), so exact queries are only made for
the voxels within ``w/2`` of a surface. Slices are computed one at a time and streamed into
:func:`lpguide.mri.dicom_io.write_dicom_series`, so memory stays at a few slices.

Outputs: ``out_dir/dicom/IM00001.dcm ...`` (the series) and ``out_dir/mri.json`` (every parameter,
the true intensity classes, the noise and bias models, geometry, timings). The pipeline must not
read ``mri.json``; it is truth for scoring.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from lpguide.errors import InputError, LpguideError, UsageError
from lpguide.io_utils import atomic_output_dir, to_jsonable
from lpguide.mri.dicom_io import write_dicom_series
from sim.mri_params import APPEARANCES, DEFAULT_CORTEX_MM, MRIParams
from sim.phantom.model import Phantom

__all__ = [
    "MRI_CODE_VERSION",
    "DEFAULT_INTENSITIES",
    "synthesize_mri",
    "mri_series_cached",
    "mri_geometry",
]

_DEF = MRIParams()  # voxel size, noise and bias defaults (one place: sim/mri_params.py)

#: The version of ``mri.json``'s layout (the cache's key follows the code itself,
#: :data:`MRI_CODE`).
MRI_CODE_VERSION = "mri-1"

#: The modules whose code makes :func:`synthesize_mri`'s series (the cache's code version).
MRI_CODE = ("sim.mri",)

#: The study, series and content date of every synthetic series: fixed, so that a series is the
#: same file for file wherever and whenever it is synthesized (the segmentation's cache keys on
#: the files; concurrent sweep workers then share its entries).
SERIES_DATETIME = datetime.datetime(2024, 1, 1, 9, 0, 0)

#: T1-like class intensities (stored units).
DEFAULT_INTENSITIES: dict[str, float] = {
    "air": 0.0,
    "csf": 200.0,
    "soft_tissue": 600.0,
    "bone": 1200.0,
}

#: ``appearance: t1``: a T1-weighted spin echo's typical relative signal, scaled so that muscle
#: (the soft tissue) reads the ideal model's 600. Fatty marrow about twice muscle (adult lumbar
#: marrow is about half fat), CSF well below muscle, cortical bone a signal void (its T2* is well
#: under a millisecond, so it returns nothing at a clinical echo time); air 0.
T1_INTENSITIES: dict[str, float] = {
    "air": 0.0,
    "csf": 250.0,
    "soft_tissue": 600.0,
    "cortex": 40.0,
    "marrow": 1250.0,
}

_ORIENTATIONS = {
    # columns: LPS directions of increasing i (row direction), j (column direction), k (normal)
    "axial": np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
    "coronal": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),  # i +x, j -z, k +y
    "sagittal": np.array([[0, 0, -1.0], [1.0, 0, 0], [0, -1.0, 0]]),  # i +y, j -z, k -x
}


def _rotation(orientation: str | np.ndarray | None) -> np.ndarray:
    """(3, 3) orthonormal right-handed direction matrix (columns = LPS directions of i, j, k)."""
    if orientation is None:
        return _ORIENTATIONS["axial"].copy()
    if isinstance(orientation, str):
        try:
            return _ORIENTATIONS[orientation.lower()].copy()
        except KeyError:
            raise UsageError(f"orientation must be one of {sorted(_ORIENTATIONS)} or a 3x3 matrix, "
                             f"got {orientation!r}") from None
    r = np.asarray(orientation, float)
    if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6):
        raise UsageError("orientation: expected a 3x3 orthonormal matrix whose columns are the LPS "
                         "directions of the i, j and k axes")
    if np.linalg.det(r) < 0:
        raise UsageError("orientation: the matrix must be right-handed (k = i x j)")
    return r


def mri_geometry(
    phantom: Phantom,
    *,
    spacing: tuple[float, float, float] = _DEF.voxel_mm,
    margin_mm: float = 5.0,
    orientation: str | np.ndarray | None = None,
    fov_box: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Grid of the synthetic MRI: ``(mri_T_voxel (4, 4), (ni, nj, nk))``.

    The field of view is the box, aligned with the image axes, holding the tissue mesh plus
    ``margin_mm`` on every side; or, if ``fov_box`` ((2, 3) LPS mm min/max corners) is given, the
    image-aligned box holding that box (no margin).
    """
    h = np.asarray(spacing, float).reshape(3)
    if np.any(h <= 0):
        raise UsageError(f"spacing must be positive, got {spacing}")
    r = _rotation(orientation)
    if fov_box is not None:
        box = np.asarray(fov_box, float).reshape(2, 3)
        corners = np.array([[box[a, 0], box[b, 1], box[c, 2]]
                            for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        local = corners @ r
        lo, hi = local.min(0), local.max(0)
    else:
        local = np.asarray(phantom.tissue.vertices, float) @ r
        lo, hi = local.min(0) - margin_mm, local.max(0) + margin_mm
    n = np.ceil((hi - lo) / h - 1e-9).astype(int) + 1
    m = np.eye(4)
    m[:3, :3] = r * h
    m[:3, 3] = r @ lo
    return m, (int(n[0]), int(n[1]), int(n[2]))


def _check_watertight(name: str, part: str, mesh: trimesh.Trimesh) -> None:
    if len(mesh.faces) == 0 or not mesh.is_watertight:
        raise InputError(f"phantom {name}: {part}", "mesh is not watertight (needed for signed distances)")


def _strides(h_inplane: float) -> list[int]:
    """In-plane pyramid strides (voxels), coarse to fine, each dividing the previous."""
    mid = max(1, int(round(1.2 / h_inplane)))
    top = mid * max(1, int(round(4.7 / (mid * h_inplane))))
    return [s for s in dict.fromkeys([top, mid, 1])]


def _propagate(v: np.ndarray, r: int, step_j: float, step_i: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower bounds of |d| and their signs on a grid r times finer than the nodes ``v``.

    ``v`` (nJ, nI) holds signed distances or signed lower bounds (|true d| >= |v|). For a child
    point p and a parent corner c at distance e, |d(p)| >= |v(c)| - e (1-Lipschitz); the best of
    the 4 surrounding corners is kept. Where the bound is > 0, p lies on the same side as c.
    ``step_j``, ``step_i`` are the child spacings (mm).
    """
    nj, ni = v.shape
    a = np.abs(v).astype(np.float32)
    s = np.sign(v).astype(np.float32)
    pa = np.full((nj + 1, ni + 1), -np.inf, np.float32)
    ps = np.zeros((nj + 1, ni + 1), np.float32)
    pa[:nj, :ni], ps[:nj, :ni] = a, s
    off = np.arange(r, dtype=np.float32)
    best = np.full((nj, r, ni, r), -np.inf, np.float32)
    bsign = np.zeros((nj, r, ni, r), np.float32)
    for cj in (0, 1):
        for ci in (0, 1):
            e = np.sqrt(((off - cj * r) * step_j)[:, None] ** 2 + ((off - ci * r) * step_i)[None, :] ** 2)
            cand = pa[cj:cj + nj, ci:ci + ni][:, None, :, None] - e[None, :, None, :]
            upd = cand > best
            best = np.where(upd, cand, best)
            bsign = np.where(upd, ps[cj:cj + nj, ci:ci + ni][:, None, :, None], bsign)
    nj_c, ni_c = (nj - 1) * r + 1, (ni - 1) * r + 1
    return (best.reshape(nj * r, ni * r)[:nj_c, :ni_c],
            bsign.reshape(nj * r, ni * r)[:nj_c, :ni_c])


def _upsample_bilinear(v: np.ndarray, r: int) -> np.ndarray:
    """Bilinear interpolation of node values ``v`` (nJ, nI) onto a grid r times finer."""
    nj, ni = v.shape
    p = np.empty((nj + 1, ni + 1), np.float32)
    p[:nj, :ni] = v
    p[nj, :ni] = v[-1]
    p[:, ni] = p[:, ni - 1]
    t = (np.arange(r, dtype=np.float32) / r)
    tj, ti = t[None, :, None, None], t[None, None, None, :]
    out = ((1 - tj) * (1 - ti) * p[:nj, :ni][:, None, :, None]
           + (1 - tj) * ti * p[:nj, 1:][:, None, :, None]
           + tj * (1 - ti) * p[1:, :ni][:, None, :, None]
           + tj * ti * p[1:, 1:][:, None, :, None])
    return out.reshape(nj * r, ni * r)[:(nj - 1) * r + 1, :(ni - 1) * r + 1]


class _NarrowBandSDF:
    """Exact signed distance to one watertight mesh, evaluated only in a narrow band per slice.

    Works in the *grid* frame: voxel (i, j, k) sits at (i*hi, j*hj, k*hk) mm (a rigid transform
    of the ``mri`` frame), so an image slice is a plane z = const.
    """

    def __init__(self, mesh: trimesh.Trimesh, mri_T_voxel: np.ndarray, *, nsamples: int = 3):
        h = np.linalg.norm(mri_T_voxel[:3, :3], axis=0)
        r = mri_T_voxel[:3, :3] / h
        verts = (np.asarray(mesh.vertices, float) - mri_T_voxel[:3, 3]) @ r
        self.lo, self.hi = verts.min(0), verts.max(0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                                 o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
        self.h = h
        self.nsamples = nsamples
        self.n_exact = 0

    def _exact(self, pts: np.ndarray, need_sign: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        t = o3d.core.Tensor(np.ascontiguousarray(pts, np.float32))
        d = self.scene.compute_distance(t).numpy()
        self.n_exact += len(pts)
        if need_sign is None:
            occ = self.scene.compute_occupancy(t, nsamples=self.nsamples).numpy()
            return d, np.where(occ > 0.5, -1.0, 1.0).astype(np.float32)
        sign = np.ones(len(pts), np.float32)
        if need_sign.any():
            t2 = o3d.core.Tensor(np.ascontiguousarray(pts[need_sign], np.float32))
            occ = self.scene.compute_occupancy(t2, nsamples=self.nsamples).numpy()
            sign[need_sign] = np.where(occ > 0.5, -1.0, 1.0)
        return d, sign

    def slice_values(self, k: int, shape_ji: tuple[int, int], band: float | np.ndarray,
                     strides: list[int], *, interpolate_last: bool = False):
        """Signed distances (mm) on slice k where within ``band`` of the surface.

        Returns None if the slice is entirely farther than ``band`` outside, else
        ``(j0, i0, values)``: a (nj', ni') float32 block starting at voxel (i0, j0) holding exact
        signed distances where ``|d| < band`` and signed lower bounds (``|v| >= band``, same sign
        as d) elsewhere. Outside the block every voxel is farther than ``band`` outside.

        With ``interpolate_last`` the voxel level is bilinearly interpolated from the exact values
        of the next coarser lattice instead of queried (error ~ h^2 * curvature / 8, h ~ 1.2 mm);
        the saturated region is still exact (all four corners of such a cell are >= band away).
        """
        nj, ni = shape_ji
        hi_, hj, hk = self.h
        band_max = float(np.max(band))
        z = k * hk
        if z < self.lo[2] - band_max or z > self.hi[2] + band_max:
            return None
        i_lo = max(0, math.floor((self.lo[0] - band_max) / hi_))
        i_hi = min(ni - 1, math.ceil((self.hi[0] + band_max) / hi_))
        j_lo = max(0, math.floor((self.lo[1] - band_max) / hj))
        j_hi = min(nj - 1, math.ceil((self.hi[1] + band_max) / hj))
        if i_lo > i_hi or j_lo > j_hi:
            return None
        s0 = strides[0]
        ia, ja = (i_lo // s0) * s0, (j_lo // s0) * s0
        n_i = -(-(i_hi - ia) // s0) + 1
        n_j = -(-(j_hi - ja) // s0) + 1

        def points(jj: np.ndarray, ii: np.ndarray) -> np.ndarray:
            return np.stack([ii * hi_, jj * hj, np.full(ii.shape, z)], axis=-1)

        jj, ii = np.meshgrid(ja + s0 * np.arange(n_j), ia + s0 * np.arange(n_i), indexing="ij")
        d, sgn = self._exact(points(jj, ii).reshape(-1, 3), None)
        v = (d * sgn).reshape(n_j, n_i)
        for lev in range(1, len(strides)):
            r = strides[lev - 1] // strides[lev]
            s = strides[lev]
            if s == 1 and interpolate_last:
                oj, oi = j_lo - ja, i_lo - ia
                v = _upsample_bilinear(v, r)[oj:oj + j_hi - j_lo + 1, oi:oi + i_hi - i_lo + 1]
                return j_lo, i_lo, v.astype(np.float32, copy=False)
            lb, sgn = _propagate(v, r, s * hj, s * hi_)
            n_j, n_i = lb.shape
            if s == 1:
                # crop to the block and use the per-voxel band
                oj, oi = j_lo - ja, i_lo - ia
                lb = lb[oj:oj + j_hi - j_lo + 1, oi:oi + i_hi - i_lo + 1]
                sgn = sgn[oj:oj + j_hi - j_lo + 1, oi:oi + i_hi - i_lo + 1]
                if np.ndim(band):
                    thr = np.asarray(band, np.float32)[j_lo:j_hi + 1, i_lo:i_hi + 1]
                else:
                    thr = np.float32(band)
                need = lb < thr
                j0, i0 = j_lo, i_lo
            else:
                need = lb < band_max + s * math.hypot(hi_, hj)
                j0, i0 = ja, ia
            v = sgn * lb
            if need.any():
                jn, in_ = np.nonzero(need)
                pts = points((j0 + jn * s).astype(float), (i0 + in_ * s).astype(float))
                d, sg = self._exact(pts, lb[need] <= 0)
                known = lb[need] > 0
                sg = np.where(known, sgn[need], sg)
                v[need] = d * sg
        return j_lo, i_lo, v.astype(np.float32, copy=False)


def _ramp(v: np.ndarray, w: float) -> np.ndarray:
    """Partial-volume fraction of a structure: 1 inside, 0 outside, linear over |d| < w/2."""
    return np.clip(0.5 - v / np.float32(w), 0.0, 1.0)


def _bias_coefficients(seed: int) -> np.ndarray:
    """Random quadratic polynomial coefficients (9 terms) normalised to max |p| = 1 on [-1, 1]^3."""
    rng = np.random.default_rng([seed, 1])
    c = rng.uniform(-1.0, 1.0, 9)
    g = np.linspace(-1, 1, 17)
    u, v, w = np.meshgrid(g, g, g, indexing="ij")
    pmax = np.abs(_poly(c, u, v, w)).max()
    return c / pmax


def _poly(c: np.ndarray, u, v, w):
    return (c[0] * u + c[1] * v + c[2] * w + c[3] * u * u + c[4] * v * v + c[5] * w * w
            + c[6] * u * v + c[7] * u * w + c[8] * v * w)


def _normalise_params(
    spacing=_DEF.voxel_mm,
    noise_sigma: float = _DEF.noise_sigma,
    bias_field: float = _DEF.bias_field,
    seed: int = 0,
    margin_mm: float = 5.0,
    orientation: str | np.ndarray | None = None,
    fov_box=None,
    ramp_mm: float = 2.0,
    intensities: dict | None = None,
    exact_skin: bool = True,
    appearance: str = "ideal",
    cortex_mm: float = DEFAULT_CORTEX_MM,
) -> dict:
    if appearance not in APPEARANCES:
        raise UsageError(f"mri appearance {appearance!r}: choose one of {list(APPEARANCES)}")
    ints = dict(DEFAULT_INTENSITIES if appearance == "ideal" else T1_INTENSITIES)
    ints.update(intensities or {})
    if isinstance(orientation, str) or orientation is None:
        orient = orientation
    else:
        orient = np.asarray(orientation, float).round(12).tolist()
    return {
        "spacing": [float(x) for x in spacing],
        "noise_sigma": float(noise_sigma),
        "bias_field": float(bias_field),
        "seed": int(seed),
        "margin_mm": float(margin_mm),
        "orientation": orient,
        "fov_box": None if fov_box is None else np.asarray(fov_box, float).round(9).tolist(),
        "ramp_mm": float(ramp_mm),
        "intensities": {k: float(v) for k, v in sorted(ints.items())},
        "exact_skin": bool(exact_skin),
        # (only when not the ideal model, so that the ideal series' cache keys stay as they were)
        **({"appearance": appearance, "cortex_mm": float(cortex_mm)} if appearance != "ideal" else {}),
    }


def synthesize_mri(
    phantom: Phantom,
    out_dir: str | Path,
    *,
    spacing: tuple[float, float, float] = _DEF.voxel_mm,
    noise_sigma: float = _DEF.noise_sigma,
    bias_field: float = _DEF.bias_field,
    seed: int = 0,
    margin_mm: float = 5.0,
    orientation: str | np.ndarray | None = None,
    fov_box: np.ndarray | None = None,
    ramp_mm: float = 2.0,
    intensities: dict | None = None,
    exact_skin: bool = True,
    appearance: str = "ideal",
    cortex_mm: float = DEFAULT_CORTEX_MM,
    progress: bool = True,
) -> Path:
    """Write a synthetic T1-weighted MRI of ``phantom`` as a DICOM series (see the module doc).

    Parameters
    ----------
    phantom : phantom with watertight ``tissue``, ``dural_sac`` and ``bones`` meshes (mri frame, mm).
    out_dir : output folder; receives ``dicom/`` (the series) and ``mri.json``. Written atomically:
        a failed or killed run leaves no (partial) ``out_dir``.
    spacing : voxel size (mm) along i, j (in-plane) and k (slice direction).
    noise_sigma : standard deviation of each Gaussian component of the Rician noise (stored units).
    bias_field : amplitude of the multiplicative bias field (0.1 = +-10 %); 0 disables it.
    seed : seeds the bias polynomial and the noise.
    margin_mm : margin around the tissue block's bounding box (ignored with ``fov_box``).
    orientation : None or ``"axial"`` (i = +x L, j = +y P, slices stacked along +z S),
        ``"coronal"``, ``"sagittal"``, or a right-handed orthonormal 3x3 matrix whose columns are
        the LPS directions of i, j, k (oblique).
    fov_box : optional (2, 3) LPS box (mm) to image instead of the whole tissue block.
    ramp_mm : width w of the partial-volume ramp (mm); keep >= 2 x the largest voxel size. With
        ``appearance: t1`` it is the skin's and the dural sac's only; the bone's partial volume
        is the voxel's own (see the module doc).
    intensities : overrides of :data:`DEFAULT_INTENSITIES` (keys air, csf, soft_tissue, bone), or
        with ``appearance: t1`` of :data:`T1_INTENSITIES` (air, csf, soft_tissue, cortex, marrow).
    appearance : ``"ideal"`` (bright bone, the module doc's first model) or ``"t1"`` (a dark
        cortical shell over bright marrow, the voxel's own partial volume).
    cortex_mm : the cortical shell's thickness with ``appearance: t1``, mm.
    exact_skin : if False, the tissue/air (skin) distances are exact only on the ~1.2 mm in-plane
        lattice and bilinearly interpolated to the voxels: about 1/3 faster on large phantoms,
        error ~0.01 mm mean, up to ~0.4 mm at sharp edges of the block. Bones and the dural sac
        are always exact.
    progress : show a progress bar.

    Returns
    -------
    Path of the DICOM series folder (``out_dir / "dicom"``); ``mri.json`` is its sibling.
    """
    params = _normalise_params(spacing, noise_sigma, bias_field, seed, margin_mm, orientation,
                               fov_box, ramp_mm, intensities, exact_skin, appearance, cortex_mm)
    ints = params["intensities"]
    w = params["ramp_mm"]
    if w <= 0:
        raise UsageError(f"ramp_mm must be positive, got {ramp_mm}")
    if noise_sigma < 0:
        raise UsageError(f"noise_sigma must be >= 0, got {noise_sigma}")
    if not cortex_mm > 0:
        raise UsageError(f"cortex_mm must be positive, got {cortex_mm}")
    _check_watertight(phantom.name, "tissue", phantom.tissue)
    _check_watertight(phantom.name, "dural_sac", phantom.dural_sac)
    if not phantom.bones:
        raise InputError(f"phantom {phantom.name}", "has no bones")
    for lab in phantom.levels:
        _check_watertight(phantom.name, f"bones/{lab}", phantom.bones[lab])

    t0 = time.perf_counter()
    mri_T_voxel, shape = mri_geometry(phantom, spacing=spacing, margin_mm=margin_mm,
                                      orientation=orientation, fov_box=fov_box)
    coef = _bias_coefficients(seed)
    t1 = appearance == "t1"
    slices = _Slices(phantom, mri_T_voxel, shape, spacing, ints, w, bias_field, coef, noise_sigma,
                     seed, exact_skin, cortex_mm if t1 else None)
    window_lo, window_hi = ints["air"], max(v for v in ints.values()) * (1 + abs(bias_field))
    with atomic_output_dir(Path(out_dir), "mri-cache") as tmp:
        files = write_dicom_series(
            tmp / "dicom", iter(slices), mri_T_voxel,
            series_description=f"T1 synthetic MRI ({phantom.name}{', t1 appearance' if t1 else ''})",
            n_slices=shape[2], uid_seed=f"lpguide-mri:{phantom.name}:{seed}:{_key(phantom, params)}",
            window=((window_lo + window_hi) / 2.0, window_hi - window_lo),
            patient_name=f"Twin^{phantom.name}", patient_id=f"TWIN-{phantom.name}"[:64],
            progress=progress, content_datetime=SERIES_DATETIME,
        )
        info = _mri_info(phantom, params, ints, w, mri_T_voxel, shape, len(files), coef, bias_field,
                         noise_sigma, time.perf_counter() - t0, slices)
        (tmp / "mri.json").write_text(json.dumps(info, indent=2, default=to_jsonable) + "\n")
    return Path(out_dir) / "dicom"


class _Slices:
    """The volume's axial slices ``[j, i]``, composed one at a time (what
    :func:`~lpguide.mri.dicom_io.write_dicom_series` consumes): exact narrow-band distances to
    the tissue block, the dural sac and the bones, partial-volume ramps, the bias field and
    Rician noise. Iterate once."""

    def __init__(self, phantom: Phantom, mri_T_voxel: np.ndarray, shape: tuple[int, int, int],
                 spacing, ints: dict, w: float, bias_field: float, coef: np.ndarray,
                 noise_sigma: float, seed: int, exact_skin: bool, cortex_mm: float | None = None):
        self.shape = shape
        self.h = tuple(float(x) for x in spacing)
        self.cortex = None if cortex_mm is None else np.float32(cortex_mm)
        ni, nj, _ = shape
        self.strides = _strides(float(min(spacing[0], spacing[1])))
        self.tissue = _NarrowBandSDF(phantom.tissue, mri_T_voxel)
        self.sac = _NarrowBandSDF(phantom.dural_sac, mri_T_voxel)
        self.bones = [_NarrowBandSDF(phantom.bones[lab], mri_T_voxel) for lab in phantom.levels]
        self.coef32 = coef.astype(np.float32)
        self.rng = np.random.default_rng([seed, 2])
        self.air, self.csf, self.soft = (np.float32(ints[k]) for k in ("air", "csf", "soft_tissue"))
        if self.cortex is None:
            self.bone = np.float32(ints["bone"])
        else:
            self.cortex_level, self.marrow = np.float32(ints["cortex"]), np.float32(ints["marrow"])
        self.sigma = np.float32(noise_sigma)
        self.w, self.half, self.bias_field, self.exact_skin = w, w / 2.0, bias_field, exact_skin
        self.uu = (2.0 * np.arange(ni) / max(ni - 1, 1) - 1.0).astype(np.float32)[None, :]
        self.vv = (2.0 * np.arange(nj) / max(nj - 1, 1) - 1.0).astype(np.float32)[:, None]
        self.timing = {"distance_s": 0.0, "compose_s": 0.0}

    @property
    def n_exact(self) -> int:
        """Exact distance queries made so far (all meshes)."""
        return int(sum(s.n_exact for s in [self.tissue, self.sac, *self.bones]))

    @staticmethod
    def _paste(dst: np.ndarray, got, reduce_min: bool) -> None:
        if got is None:
            return
        j0, i0, vals = got
        sub = dst[j0:j0 + vals.shape[0], i0:i0 + vals.shape[1]]
        if reduce_min:
            np.minimum(sub, vals, out=sub)
        else:
            sub[...] = vals

    def _distances(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances (clipped to the narrow bands) to the tissue, the sac and the bones."""
        ni, nj, _ = self.shape
        big, half, w = np.float32(1e6), self.half, self.w
        vt = np.full((nj, ni), big, np.float32)
        self._paste(vt, self.tissue.slice_values(k, (nj, ni), half, self.strides,
                                                 interpolate_last=not self.exact_skin), False)
        vc = np.full((nj, ni), big, np.float32)
        self._paste(vc, self.sac.slice_values(k, (nj, ni), half, self.strides), False)
        fc = _ramp(vc, w)
        # bones: exact out to w (not w/2) where CSF is present, for the soft-tissue sleeve
        band_b = np.where(fc > 0, np.float32(w), np.float32(half))
        if self.cortex is not None:  # and inside, through the cortex and the voxel's partial volume
            band_b = np.maximum(band_b, self.cortex + np.float32(0.5 * sum(self.h)) + np.float32(0.1))
        vb = np.full((nj, ni), big, np.float32)
        for b in self.bones:
            self._paste(vb, b.slice_values(k, (nj, ni), band_b, self.strides), True)
        return vt, fc, vb

    def _compose(self, k: int, vt: np.ndarray, fc: np.ndarray, vb: np.ndarray) -> np.ndarray:
        """Intensities from the ramps, then the bias field and the Rician noise."""
        ni, nj, nk = self.shape
        w, half = self.w, self.half
        ft = _ramp(vt, w)
        g = np.clip((vb - np.float32(half)) / np.float32(half), 0.0, 1.0)
        sig = self.soft + g * fc * (self.csf - self.soft)
        if self.cortex is None:
            fb = _ramp(vb, w)
            sig += fb * (self.bone - sig)
        else:  # the cortical shell over the marrow, each with the voxel's own partial volume
            wv = self._voxel_ramp(vb)
            f_out = _ramp(vb, wv)
            f_in = _ramp(vb + self.cortex, wv)
            sig = sig * (1 - f_out) + self.cortex_level * (f_out - f_in) + self.marrow * f_in
        sig = self.air + ft * (sig - self.air)
        if self.bias_field:
            wk = np.float32(2.0 * k / max(nk - 1, 1) - 1.0)
            sig *= np.float32(1.0) + np.float32(self.bias_field) * _poly(self.coef32, self.uu, self.vv, wk)
        if self.sigma > 0:
            n1 = self.rng.standard_normal((nj, ni), dtype=np.float32)
            n2 = self.rng.standard_normal((nj, ni), dtype=np.float32)
            sig = np.sqrt((sig + self.sigma * n1) ** 2 + (self.sigma * n2) ** 2)
        return sig

    def _voxel_ramp(self, vb: np.ndarray) -> np.ndarray:
        """Per voxel, the width (mm) over which a plane surface with the bone's local normal
        crosses the voxel: ``hi |n_i| + hj |n_j| + hk |n_k|``, ``n`` the distance's gradient (its
        in-plane part by finite differences on the slice; ``|n_k| = sqrt(1 - n_i^2 - n_j^2)``). A
        ramp of that width is the voxel's partial volume of the plane (exact when one axis
        dominates): 1 mm wide across a surface facing the slices, 0.3 mm across one along them.
        Where the distance is not exact (beyond the narrow band) the width is not used."""
        hi_, hj, hk = self.h
        near = np.abs(vb) < 50.0  # outside the band the stored values are far away: a flat field
        v = np.where(near, vb, np.float32(50.0))
        gj, gi = np.gradient(v, np.float32(hj), np.float32(hi_))
        gi, gj = np.clip(np.abs(gi), 0, 1), np.clip(np.abs(gj), 0, 1)
        gk = np.sqrt(np.clip(1.0 - gi * gi - gj * gj, 0.0, 1.0))
        return (np.float32(hi_) * gi + np.float32(hj) * gj + np.float32(hk) * gk
                ).astype(np.float32) + np.float32(1e-3)

    def __iter__(self) -> Iterator[np.ndarray]:
        for k in range(self.shape[2]):
            ta = time.perf_counter()
            vt, fc, vb = self._distances(k)
            tb = time.perf_counter()
            sig = self._compose(k, vt, fc, vb)
            tc = time.perf_counter()
            self.timing["distance_s"] += tb - ta
            self.timing["compose_s"] += tc - tb
            yield sig


def _intensity_model(params: dict, ints: dict, w: float) -> dict:
    """``mri.json``'s description of the intensity model in use."""
    common = {"classes": ints, "soft_tissue_sleeve_mm": w / 2.0}
    if params.get("appearance", "ideal") == "ideal":
        return {**common, "appearance": "ideal",
                "bone_surface_level": (ints["soft_tissue"] + ints["bone"]) / 2.0,
                "partial_volume": "linear ramp of exact signed distance, f = clip(1/2 - d/w, 0, 1)",
                "ramp_mm": w,
                "composition": "I = air + f_tissue*(I_in - air); I_in = soft + g*f_csf*(csf - soft); "
                               "I_in += f_bone*(bone - I_in); g = clip((d_bone - w/2)/(w/2), 0, 1)"}
    return {**common, "appearance": "t1", "cortex_mm": params["cortex_mm"],
            "bone_surface_level": (ints["soft_tissue"] + ints["cortex"]) / 2.0,
            "partial_volume": "bone: linear ramp of exact signed distance over the voxel's own width "
                              "along the surface normal, w_v = hi|n_i| + hj|n_j| + hk|n_k|; skin and "
                              "dural sac: ramp of width ramp_mm",
            "ramp_mm": w,
            "composition": "I_in = soft + g*f_csf*(csf - soft); I_in = I_in*(1 - f_out) + "
                           "cortex*(f_out - f_in) + marrow*f_in, f_out = ramp(d_bone, w_v), "
                           "f_in = ramp(d_bone + cortex_mm, w_v); I = air + f_tissue*(I_in - air)"}


def _mri_info(phantom: Phantom, params: dict, ints: dict, w: float, mri_T_voxel: np.ndarray,
              shape: tuple[int, int, int], n_files: int, coef: np.ndarray, bias_field: float,
              noise_sigma: float, elapsed: float, slices: _Slices) -> dict:
    """``mri.json``: every parameter, the true intensity classes, the noise and bias models."""
    return {
        "what": "synthetic T1-weighted MRI of a phantom (truth for scoring; the pipeline must not read this)",
        "frame": "mri (DICOM LPS)",
        "units": "mm",
        "code_version": MRI_CODE_VERSION,
        "phantom": {"name": phantom.name, "params": phantom.params, "levels": list(phantom.levels)},
        "params": params,
        "series_dir": "dicom",
        "n_files": n_files,
        "mri_T_voxel": mri_T_voxel.tolist(),
        "shape_ijk": list(shape),
        "intensity_model": _intensity_model(params, ints, w),
        "bias_field": {
            "model": "1 + amplitude * p(u, v, w), p quadratic in normalised grid coords "
                     "u = 2i/(ni-1)-1, v = 2j/(nj-1)-1, w = 2k/(nk-1)-1; max |p| = 1 on the cube",
            "amplitude": float(bias_field),
            "terms": ["u", "v", "w", "u^2", "v^2", "w^2", "uv", "uw", "vw"],
            "coefficients": coef.tolist(),
        },
        "noise": {"model": "rician: |I + n1 + i*n2|, n1, n2 ~ N(0, sigma^2)",
                  "sigma": float(noise_sigma)},
        "timings_s": {"total": round(elapsed, 3),
                      "distance": round(slices.timing["distance_s"], 3),
                      "compose_noise": round(slices.timing["compose_s"], 3)},
        "exact_distance_queries": slices.n_exact,
    }


def _geometry_digest(phantom: Phantom) -> str:
    h = hashlib.sha256()
    for mesh in [phantom.tissue, phantom.dural_sac, *(phantom.bones[k] for k in phantom.levels)]:
        h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
        h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    return h.hexdigest()


def _key(phantom: Phantom, params: dict) -> str:
    """A digest of the phantom (name, parameters, mesh geometry) and the MRI parameters: the seed
    of the series' DICOM UIDs (the same series gets the same UIDs wherever it is synthesized), and
    what :func:`mri_series_cached` keys its entries on."""
    blob = json.dumps({"name": phantom.name, "params": phantom.params, "mri": params,
                       "code": MRI_CODE_VERSION, "geometry": _geometry_digest(phantom)},
                      sort_keys=True, default=to_jsonable)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def mri_series_cached(phantom: Phantom, cache_root: str | Path | None = None, *,
                      scratch: str | Path | None = None, **mri_params) -> Path:
    """The DICOM series folder of ``synthesize_mri(phantom, ..., **mri_params)``, built once.

    An entry of the project's cache (:func:`lpguide.cache.cached`, kind ``mri-series``, in
    ``cache_root`` or :func:`lpguide.cache.cache_dir`): keyed by the phantom's name, params and
    mesh geometry, the (defaulted) MRI parameters and the synthesis' code, counted in the cache's
    size limit and removed by ``lpguide cache clear``. Concurrent sweep workers asking for the same
    series get one entry, the same files. The entry holds ``series/dicom/`` (returned) and
    ``series/mri.json``; callers link or copy the files, never edit them. With the cache off
    (``LPGUIDE_CACHE_MAX_GB=0``, or a cache folder that cannot be written) the series is
    synthesized into ``scratch`` (the caller's folder, which must not exist yet; required then).
    ``progress`` is passed through and not part of the key.
    """
    from lpguide.cache import cached

    progress = mri_params.pop("progress", True)
    params = _normalise_params(**mri_params)
    key = {"series": _key(phantom, params)}  # the phantom, its geometry and the MRI's parameters

    def build(folder: Path) -> None:
        synthesize_mri(phantom, folder / "series", progress=progress, **mri_params)

    def load(folder: Path) -> Path:
        series = folder / "series"
        if not (series / "mri.json").is_file() or not any((series / "dicom").glob("*.dcm")):
            raise OSError(f"{series}: incomplete MRI series")
        return series / "dicom"

    got = cached("mri-series", key, build, load, code=MRI_CODE, root=cache_root)
    if got is not None:
        return got
    if scratch is None:
        raise LpguideError("the twin's MRI cache is off or cannot be written, and no scratch folder was given")
    return synthesize_mri(phantom, Path(scratch), progress=progress, **mri_params)
