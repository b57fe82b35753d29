"""The soft-tissue block around a spine and its skin surface (``mri`` frame, mm).

The block is a slab whose posterior face (the skin of the back) is a smooth height field
``y = skin(x, z)``: it follows the spinous tips' lordotic curve at ``skin_depth_mm`` behind them,
drops off laterally like a convex back, and always stays at least ``min_cover_mm`` behind any bone.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter, maximum_filter

from lpguide.geometry.raycast import MeshScene


@dataclass
class TissueParams:
    """Soft-tissue block parameters (mm).

    skin_depth_mm : skin to spinous tips along y (15-30 mm normal habitus; 50-80 mm obese).
    lateral_margin_mm, cranial_margin_mm, anterior_margin_mm : block extent beyond the bones.
    back_drop_mm : how far the skin drops 60 mm lateral of the midline (convex back).
    min_cover_mm : least tissue over any bone.
    grid_mm : skin height-field sampling.
    """

    skin_depth_mm: float = 20.0
    lateral_margin_mm: float = 25.0
    cranial_margin_mm: float = 10.0
    anterior_margin_mm: float = 15.0
    back_drop_mm: float = 8.0
    min_cover_mm: float = 6.0
    grid_mm: float = 2.0

    @classmethod
    def from_dict(cls, d: dict | None) -> TissueParams:
        """Build from a (possibly partial) dict; unknown keys are an error."""
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown tissue parameter(s) {sorted(unknown)}; allowed: {sorted(cls.__dataclass_fields__)}")
        p = cls(**{k: float(v) for k, v in d.items()})
        if not 3.0 <= p.skin_depth_mm <= 120.0:
            raise ValueError(f"tissue.skin_depth_mm={p.skin_depth_mm} out of range 3-120 mm")
        return p

    def to_dict(self) -> dict:
        return asdict(self)


def _closed_heightfield(xs: np.ndarray, zs: np.ndarray, top: np.ndarray, y_bottom: float):
    """Closed slab mesh: top surface y = top[iz, ix], flat bottom at ``y_bottom``, vertical sides."""
    nz, nx = top.shape
    X, Z = np.meshgrid(xs, zs)
    vt = np.stack([X.ravel(), top.ravel(), Z.ravel()], 1)
    vb = np.stack([X.ravel(), np.full(X.size, y_bottom), Z.ravel()], 1)
    idx = np.arange(nz * nx).reshape(nz, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    top_f = np.vstack([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    off = nz * nx
    bot_f = top_f[:, ::-1] + off
    loop = np.concatenate([idx[0, :], idx[1:, -1], idx[-1, -2::-1], idx[-2:0:-1, 0]])
    l0, l1 = loop, np.roll(loop, -1)
    side = np.vstack([np.stack([l0, l1, l0 + off], 1), np.stack([l1, l1 + off, l0 + off], 1)])
    mesh = trimesh.Trimesh(np.vstack([vt, vb]), np.vstack([top_f, bot_f, side]), process=True)
    trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:
        mesh.invert()
    skin = trimesh.Trimesh(vt, top_f, process=True)
    skin.fix_normals()
    if skin.face_normals[:, 1].mean() < 0:  # skin normals point out of the body (posterior)
        skin.invert()
    return mesh, skin


def tissue_block(
    bones: dict[str, trimesh.Trimesh], spinous_tips: dict[str, np.ndarray], p: TissueParams
) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The closed soft-tissue block and its (open) skin surface around ``bones``.

    Returns
    -------
    tissue : watertight block mesh, outward normals.
    skin : the posterior face of the block, normals pointing posterior (out of the body).
    """
    allb = trimesh.util.concatenate(list(bones.values()))
    (x0, y0, z0), (x1, y1, z1) = allb.bounds
    g = p.grid_mm
    xs = np.arange(x0 - p.lateral_margin_mm, x1 + p.lateral_margin_mm + g, g)
    zs = np.arange(z0 - p.cranial_margin_mm, z1 + p.cranial_margin_mm + g, g)
    tips = np.array(sorted(spinous_tips.values(), key=lambda t: t[2]))
    y_tip = np.interp(zs, tips[:, 0 + 2], tips[:, 1])
    x_mid = np.interp(zs, tips[:, 2], tips[:, 0])
    y_tip = gaussian_filter(y_tip, sigma=10.0 / g, mode="nearest")
    X, Z = np.meshgrid(xs, zs)
    top = (y_tip + p.skin_depth_mm)[:, None] - p.back_drop_mm * ((X - x_mid[:, None]) / 60.0) ** 2
    # keep at least min_cover_mm over every bone: bone height map from rays cast anteriorly
    origins = np.stack([X.ravel(), np.full(X.size, y1 + 100.0), Z.ravel()], 1)
    t, _ = MeshScene(bones).first_hit(origins, np.array([0.0, -1.0, 0.0]))
    bone_top = np.where(np.isfinite(t), y1 + 100.0 - t, -np.inf).reshape(X.shape)
    r = int(np.ceil(p.min_cover_mm / g))
    bone_top = maximum_filter(bone_top, size=2 * r + 1)
    need = bone_top + p.min_cover_mm
    top = np.maximum(top, np.where(np.isfinite(need), need, top))
    top = gaussian_filter(top, sigma=2.0 / g, mode="nearest")
    top = np.maximum(top, np.where(np.isfinite(need), need, top))
    return _closed_heightfield(xs, zs, top, y0 - p.anterior_margin_mm)
