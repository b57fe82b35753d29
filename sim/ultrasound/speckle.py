"""A complex scatterer field fixed in the phantom (``mri``) frame, sampled fast on image planes.

The field is a periodic 3-D lattice of complex Gaussian scatterer amplitudes (spacing
``spacing_mm``, ``cells`` per side), rotated by a fixed random rotation and shifted by a random
offset relative to the ``mri`` axes (so that no image plane parallel to the ``mri`` axes sees the
lattice's period repeat), and interpolated trilinearly between lattice points. Because it is a
function of the ``mri`` position only, the same tissue gives the same speckle whenever the probe
comes back; a sub-wavelength probe shift moves the sampling points by less than a lattice cell
and keeps the speckle correlated, a shift of a few mm samples other scatterers.

Speed: the lattice's z slices are stacked as tiles of one tall 2-D atlas (each with a one-cell
wrap border, and slice 0 repeated after the last), so a trilinear sample is two bilinear
``cv2.remap`` look-ups (slices ``floor(z)`` and ``floor(z) + 1``, one tile apart) blended by the
fractional z. The default 64^3 lattice (4 MB) stays in the CPU cache. On an image plane the
look-ups' coordinates and the z blend are each one compiled pass (numba, :func:`_plane_maps` and
:func:`_blend`), in float32 and in the order of :meth:`ScattererField._sample_lattice`'s numpy
(the reference, which arbitrary points use): the same values, bit for bit (tests check), in about
half the time of numpy's dozen passes over the plane.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.spatial.transform import Rotation

__all__ = ["ScattererField"]


class ScattererField:
    """Random complex scatterer amplitudes on a lattice fixed in the ``mri`` frame.

    Parameters
    ----------
    seed : int
        Seeds the amplitudes, the lattice rotation and its offset (``numpy.random.default_rng``).
    spacing_mm : float
        Lattice spacing, mm (0.15 by default: finer than the axial resolution at 6 MHz).
    cells : int
        Lattice points per side; the lattice repeats every
        ``cells * spacing_mm`` mm along its own (rotated) axes.
    fraction : float
        Fraction of lattice points that hold a scatterer (1 = fully developed speckle; small
        values give sparse, non-Rayleigh speckle).
    smoothing_mm : float
        Gaussian sigma, mm, of a periodic low-pass applied to the lattice once: it band-limits
        the field so that trilinear interpolation is smooth (a 0.1 mm shift changes it little)
        and stands in for the elevation averaging of the slice thickness.
    """

    def __init__(self, seed: int, spacing_mm: float = 0.15, cells: int = 64, fraction: float = 1.0,
                 smoothing_mm: float = 0.15):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5BEC1E]))
        n = int(cells)
        if n < 4:
            raise ValueError(f"cells must be at least 4, got {cells}")
        self.cells = n
        self.spacing_mm = float(spacing_mm)
        amp = rng.standard_normal((2, n, n, n), dtype=np.float32)
        if fraction < 1.0:
            amp *= (rng.random((1, n, n, n)) < fraction).astype(np.float32)
        if smoothing_mm > 0:  # band-limit the field (periodic Gaussian) so it interpolates smoothly
            sig = float(smoothing_mm) / self.spacing_mm
            amp = np.stack([gaussian_filter(a, sig, mode="wrap", truncate=3.0) for a in amp])
        self._rot = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        self._offset = rng.random(3) * n * self.spacing_mm
        # atlas: z slices stacked vertically as (n + 1) x (n + 1) tiles (one-cell wrap border),
        # plus a copy of slice 0 after the last one, so slice z + 1 is always one tile lower
        t = n + 1
        self._tile = t
        ext = np.concatenate([amp, amp[:, :1]], axis=1)  # (2, n + 1, n, n)
        ext = np.concatenate([ext, ext[:, :, :1]], axis=2)
        ext = np.concatenate([ext, ext[:, :, :, :1]], axis=3)  # (2, n + 1, t, t)
        self._atlas = [np.ascontiguousarray(ext[c].reshape((n + 1) * t, t)) for c in range(2)]
        # RMS of the interpolated field, measured once; folded into the atlas (RMS 1 after)
        p = rng.random((4096, 3)) * n * 3.0
        v = self._sample_lattice(p[:, 0:1], p[:, 1:2], p[:, 2:3])
        self.rms = float(np.sqrt(np.mean(v[0].astype(np.float64) ** 2 + v[1].astype(np.float64) ** 2)))
        self._atlas = [a * np.float32(1.0 / self.rms) for a in self._atlas]

    def lattice_coords(self, points_mri: np.ndarray) -> np.ndarray:
        """Continuous lattice coordinates (cells) of ``mri`` points, (..., 3)."""
        return ((np.asarray(points_mri, float) + self._offset) @ self._rot) / self.spacing_mm

    def sample_points(self, points_mri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The complex field (real, imaginary; float32, RMS 1 together) at ``mri`` points (n, 3)."""
        q = self.lattice_coords(np.asarray(points_mri, float).reshape(-1, 3))
        return self._sample_lattice(q[:, 0], q[:, 1], q[:, 2])

    def plane_coords(self, origin_mri: np.ndarray, du_mri: np.ndarray, dv_mri: np.ndarray,
                     shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lattice coordinates on a regular grid of an image plane, float32 (rows, cols) each.

        Grid point ``(row, col)`` is at ``origin_mri + col * du_mri + row * dv_mri`` (mm).
        """
        a, b = self._plane_axes(origin_mri, du_mri, dv_mri, shape)
        return tuple(np.add.outer(a[k], b[k]) for k in range(3))

    def _sample_lattice(self, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray,
                        parts: int = 2) -> tuple[np.ndarray, ...]:
        """Trilinear samples at lattice coordinates: (real, imag) float32 arrays of qx's shape
        (``parts=1``: the real part only, half the work)."""
        n = np.float32(self.cells)
        inv = np.float32(1.0 / self.cells)
        t = np.float32(self._tile)
        qx = np.asarray(qx, np.float32)
        qy = np.asarray(qy, np.float32)
        qz = np.asarray(qz, np.float32)
        mx = qx - np.floor(qx * inv) * n
        fz = np.floor(qz)
        wz = qz - fz
        fz -= np.floor(fz * inv) * n
        my0 = qy - np.floor(qy * inv) * n
        my0 += fz * t
        my1 = my0 + t
        out = []
        for atlas in self._atlas[:parts]:
            v0 = cv2.remap(atlas, mx, my0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            v1 = cv2.remap(atlas, mx, my1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            v1 -= v0
            v1 *= wz
            v1 += v0
            out.append(v1.reshape(qx.shape))
        return tuple(out)

    def _plane_axes(self, origin_mri: np.ndarray, du_mri: np.ndarray, dv_mri: np.ndarray,
                    shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`plane_coords` as its two parts, float32 (3, rows) and (3, cols): coordinate k
        at ``(row, col)`` is ``rows_part[k, row] + cols_part[k, col]`` (in float32)."""
        q0 = np.mod(self.lattice_coords(origin_mri), self.cells)  # periodic: keeps float32 precise
        qa = (np.asarray(du_mri, float) @ self._rot) / self.spacing_mm
        qb = (np.asarray(dv_mri, float) @ self._rot) / self.spacing_mm
        rows, cols = shape
        c = np.arange(cols, dtype=np.float64)
        r = np.arange(rows, dtype=np.float64)
        return (np.stack([(r * qb[k]).astype(np.float32) for k in range(3)]),
                np.stack([(q0[k] + c * qa[k]).astype(np.float32) for k in range(3)]))

    def sample_plane(self, origin_mri: np.ndarray, du_mri: np.ndarray, dv_mri: np.ndarray,
                     shape: tuple[int, int], *, real_only: bool = False) -> tuple[np.ndarray, ...]:
        """Complex field on an image-plane grid, RMS 1 (:meth:`plane_coords`' points sampled as
        :meth:`_sample_lattice` does, with its coordinates and blend compiled).

        Returns
        -------
        (real, imag) : two (rows, cols) float32 arrays; ``(real,)`` with ``real_only`` (a real
        Gaussian field of variance 1/2, at half the cost).
        """
        a, b = self._plane_axes(origin_mri, du_mri, dv_mri, shape)
        mx, my0, my1, wz = _plane_maps(a, b, np.float32(self.cells), np.float32(1.0 / self.cells),
                                       np.float32(self._tile))
        out = []
        for atlas in self._atlas[: 1 if real_only else 2]:
            v0 = cv2.remap(atlas, mx, my0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            v1 = cv2.remap(atlas, mx, my1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            out.append(_blend(v0, v1, wz))
        return tuple(out)

    def sample_smooth_plane(self, origin_mri: np.ndarray, du_mri: np.ndarray, dv_mri: np.ndarray,
                            shape: tuple[int, int], max_step_cells: float = 0.5) -> np.ndarray:
        """The real part on an image-plane grid, for a field smooth on the grid's scale: sampled
        every ``fr`` rows and ``fc`` columns (the largest factors keeping a step within
        ``max_step_cells`` lattice cells; the field's own smoothing is ``smoothing_mm /
        spacing_mm`` cells) and interpolated bilinearly between (``cv2.resize``). With factors 1
        it is :meth:`sample_plane`'s real part. Returns one (rows, cols) float32 array.
        """
        rows, cols = (int(v) for v in shape)
        du, dv = np.asarray(du_mri, float), np.asarray(dv_mri, float)
        f = [max(1, int(max_step_cells * self.spacing_mm / max(np.linalg.norm(d), 1e-12)))
             for d in (dv, du)]
        fr, fc = min(f[0], rows), min(f[1], cols)
        if fr == 1 and fc == 1:
            return self.sample_plane(origin_mri, du, dv, shape, real_only=True)[0]
        # coarse point j sits at fine position (f - 1) / 2 + (j - 1) f, one point beyond each
        # end, where cv2.resize's pixel-centre mapping puts it on the f-times larger grid
        nr, nc = -(-rows // fr) + 2, -(-cols // fc) + 2
        o = (np.asarray(origin_mri, float) + ((fc - 1) / 2 - fc) * du + ((fr - 1) / 2 - fr) * dv)
        (g,) = self.sample_plane(o, du * fc, dv * fr, (nr, nc), real_only=True)
        up = cv2.resize(g, (nc * fc, nr * fr), interpolation=cv2.INTER_LINEAR)
        return np.ascontiguousarray(up[fr : fr + rows, fc : fc + cols])


@numba.njit(cache=True, nogil=True)
def _plane_maps(a, b, n, inv, t):  # pragma: no cover - compiled
    """The look-up maps of :meth:`ScattererField._sample_lattice` on a plane whose coordinate k at
    ``(r, c)`` is ``a[k, r] + b[k, c]``: ``mx``, ``my0``, ``my1`` and ``wz`` (rows, cols) float32,
    each value computed by the same float32 operations in the same order as there."""
    rows, cols = a.shape[1], b.shape[1]
    mx = np.empty((rows, cols), np.float32)
    my0 = np.empty((rows, cols), np.float32)
    my1 = np.empty((rows, cols), np.float32)
    wz = np.empty((rows, cols), np.float32)
    for r in range(rows):
        for c in range(cols):
            qx = a[0, r] + b[0, c]
            qy = a[1, r] + b[1, c]
            qz = a[2, r] + b[2, c]
            mx[r, c] = qx - np.floor(qx * inv) * n
            fz = np.floor(qz)
            wz[r, c] = qz - fz
            fz -= np.floor(fz * inv) * n
            y = qy - np.floor(qy * inv) * n
            y += fz * t
            my0[r, c] = y
            my1[r, c] = y + t
    return mx, my0, my1, wz


@numba.njit(cache=True, nogil=True)
def _blend(v0, v1, w):  # pragma: no cover - compiled
    """``v0 + (v1 - v0) * w`` in float32, in that order (:meth:`ScattererField._sample_lattice`'s)."""
    out = np.empty_like(v0)
    for r in range(v0.shape[0]):
        for c in range(v0.shape[1]):
            out[r, c] = (v1[r, c] - v0[r, c]) * w[r, c] + v0[r, c]
    return out
