"""Per-vertebra registration: each lumbar level refined on its own, after the rigid registration.

The spine is not rigid between the MRI (supine, neutral) and the puncture (flexed): 7-14 deg per
level over flexion-extension (Hayes 1989), so one ``world_T_mri`` cannot fit every level. In the
spirit of group-wise articulated registration (Gill et al. 2009, Rasoulian et al. 2013), in its
simplest form:

1. the posterior-visible MRI surface is split into one part per vertebra by slabs along the
   spine's axis, with the boundaries half-way between consecutive levels' alignment centres
   (no per-vertebra segmentation is needed; the boundary falls in the interspinous gap, where
   the probe sees almost no bone anyway);
2. the sweep's bone points are assigned to the part they lie on under the rigid registration
   (within ``assign_mm`` of its surface);
3. each vertebra is refined by the same robust ICP (point-to-plane, Tukey, coarse to fine down
   to ``max_corr_mm``) on its own points and surface: first the level the rigid registration
   explains best, from the rigid registration, then outward, each level from its inner
   neighbour's result (flexion accumulates joint by joint); an end level a target names without
   a landmark (S1 of "L5/S1") gets a slab one level spacing beyond its neighbour;
4. the articulation prior: a vertebra's motion relative to the rigid registration is pulled
   toward its neighbours' in proportion to how little its own points say
   (``prior_points / (prior_points + n)``); a vertebra with fewer than ``min_points`` points
   takes its neighbours' motion (interpolated, or the nearest one's at the ends);
5. each interspinous target moves half-way between its two vertebrae (rotation by slerp).

The result is a ``world_T_vertebra`` per level and a ``world_T_target`` per interspinous target,
all in the MRI's neutral coordinates: ``world_T_target[L3/L4] @ p`` is where the target ``p``
(MRI mm) lies at the puncture.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import trimesh
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from lpguide.geometry.transforms import apply, invert, make_transform
from lpguide.landmarks import level_sort_key
from lpguide.registration.icp import icp

__all__ = ["PerVertebra", "blend_transforms", "register_per_vertebra", "vertebra_slabs"]


@dataclass
class PerVertebra:
    """Per-level transforms after the rigid registration (module docstring)."""

    world_T_vertebra: dict[str, np.ndarray]
    world_T_target: dict[str, np.ndarray]
    n_points: dict[str, int]
    notes: list[str] = field(default_factory=list)
    centres: dict[str, np.ndarray] = field(default_factory=dict)  # the levels' slab centres, MRI mm
    world_T_mri: np.ndarray | None = None  # the rigid registration it started from

    def correction_mm(self, targets: Mapping[str, ArrayLike]) -> dict[str, float]:
        """How far each target moves from the rigid registration to its own level's transform, mm."""
        T0 = self.world_T_mri
        return {k: float(np.linalg.norm(apply(self.world_T_target[k], np.asarray(p, float)[None])[0]
                                        - apply(T0, np.asarray(p, float)[None])[0]))
                for k, p in targets.items() if k in self.world_T_target}

    def deform(self, mesh: trimesh.Trimesh, targets: Mapping[str, ArrayLike]
               ) -> tuple[trimesh.Trimesh, dict[str, np.ndarray]]:
        """The MRI's bone and targets moved into the procedure's shape, in the rigid
        registration's frame (so that ``world_T_mri`` of the rigid fit maps them into ``world``):
        each vertex by its level's motion (the slabs), each target by its own."""
        T0inv = invert(self.world_T_mri)
        levels = sorted(self.centres, key=level_sort_key)
        motion = np.stack([T0inv @ self.world_T_vertebra[k] for k in levels])
        v = np.asarray(mesh.vertices, float)
        lv = vertebra_slabs(v, self.centres)
        moved = np.einsum("nij,nj->ni", motion[lv, :3, :3], v) + motion[lv, :3, 3]
        out = trimesh.Trimesh(moved, np.asarray(mesh.faces), process=False)
        t = {k: apply(T0inv @ self.world_T_target[k], np.asarray(p, float)[None])[0] if k in self.world_T_target
             else np.asarray(p, float) for k, p in targets.items()}
        return out, t

    def to_dict(self) -> dict:
        return {"world_T_vertebra": {k: v.tolist() for k, v in self.world_T_vertebra.items()},
                "world_T_target": {k: v.tolist() for k, v in self.world_T_target.items()},
                "n_points": self.n_points, "notes": self.notes}


def blend_transforms(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """The rigid motion ``w`` of the way from ``a`` to ``b`` (rotation by slerp, translation linear)."""
    R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))(float(w)).as_matrix()
    return make_transform(R, (1.0 - w) * a[:3, 3] + w * b[:3, 3])


def _with_end_levels(centres: Mapping[str, ArrayLike], targets: Mapping[str, ArrayLike]) -> dict:
    """The levels' centres, plus an end level a target names but the landmarks do not (S1 of
    "L5/S1"): extrapolated one level spacing beyond its neighbour."""
    out = {k: np.asarray(v, float) for k, v in centres.items()}
    for name in targets:
        a, _, b = name.partition("/")
        levels = sorted(out, key=level_sort_key)
        if a in out and b and b not in out and len(levels) >= 2 and a == levels[-1]:
            out[b] = 2 * out[a] - out[levels[-2]]
        elif b in out and a and a not in out and len(levels) >= 2 and b == levels[0]:
            out[a] = 2 * out[b] - out[levels[1]]
    return out


def vertebra_slabs(points_mri: np.ndarray, centres: Mapping[str, ArrayLike]) -> np.ndarray:
    """The level index (into the levels sorted cranial to caudal) of each MRI point: slabs along
    the spine axis, boundaries half-way between consecutive levels' centres."""
    levels = sorted(centres, key=level_sort_key)
    C = np.array([np.asarray(centres[k], float) for k in levels])
    axis = C[-1] - C[0]
    axis /= np.linalg.norm(axis)  # cranial -> caudal
    s = C @ axis
    bounds = 0.5 * (s[1:] + s[:-1])
    return np.searchsorted(bounds, np.asarray(points_mri, float) @ axis)


def register_per_vertebra(
    us_world: ArrayLike, mri_points: ArrayLike, mri_normals: ArrayLike, world_T_mri: ArrayLike,
    alignment_centres: Mapping[str, ArrayLike], targets: Mapping[str, ArrayLike], *,
    assign_mm: float = 4.0, max_corr_mm: float = 3.0, min_points: int = 150, prior_points: float = 300.0,
) -> PerVertebra:
    """Refine each vertebra from the rigid ``world_T_mri`` (module docstring).

    Parameters
    ----------
    us_world : (N, 3) the sweep's bone points, ``world``, mm.
    mri_points, mri_normals : (M, 3) the posterior-visible MRI surface and its normals, ``mri``.
    world_T_mri : the rigid registration.
    alignment_centres : level -> (3,) MRI landmarks (define the levels and their slabs).
    targets : "L3/L4" -> (3,) interspinous targets, MRI mm.
    """
    T0 = np.asarray(world_T_mri, float)
    centres = _with_end_levels(alignment_centres, targets)
    levels = sorted(centres, key=level_sort_key)
    pts, nrm = np.asarray(mri_points, float), np.asarray(mri_normals, float)
    if len(levels) < 2:
        return PerVertebra({k: T0.copy() for k in levels},
                           {k: T0.copy() for k in targets}, {k: 0 for k in levels},
                           ["fewer than two levels: the rigid registration is kept"], centres, T0)
    part = vertebra_slabs(pts, centres)
    us = np.asarray(us_world, float)
    tree = cKDTree(pts)

    def points_of(i: int, T: np.ndarray) -> np.ndarray:
        """The sweep points on level i's surface under T."""
        d, nn = tree.query(apply(invert(T), us), distance_upper_bound=assign_mm)
        ok = np.isfinite(d)
        sel = np.zeros(len(us), bool)
        sel[ok] = part[nn[ok]] == i
        return sel

    # from the level the rigid fit explains best outward, each level starting from its inner
    # neighbour's refinement (flexion accumulates joint by joint)
    start = int(np.argmax([points_of(i, T0).sum() for i in range(len(levels))]))
    order = [start] + [j for d in range(1, len(levels)) for j in (start - d, start + d) if 0 <= j < len(levels)]
    own: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    init: dict[int, np.ndarray] = {start: T0}
    for i in order:
        k = levels[i]
        inner = i + 1 if i < start else i - 1 if i > start else None
        T_init = init.get(i) if inner is None else (T0 @ own[levels[inner]] if levels[inner] in own
                                                     else init.get(inner, T0))
        init[i] = T_init
        sel = points_of(i, T_init)
        counts[k] = int(sel.sum())
        if counts[k] >= min_points and (part == i).sum() >= min_points:
            res = icp(us[sel], pts[part == i], nrm[part == i], T_init, method="point-to-plane",
                      robust_kernel="tukey", max_corr_mm=max_corr_mm)
            own[k] = invert(T0) @ res.world_T_mri  # the level's motion against the rigid fit
    notes = []
    motions: dict[str, np.ndarray] = {}
    for i, k in enumerate(levels):
        if k in own:
            continue
        # too few points: the neighbours' motion (interpolated between the nearest on each side)
        before = [j for j in range(i - 1, -1, -1) if levels[j] in own]
        after = [j for j in range(i + 1, len(levels)) if levels[j] in own]
        if before and after:
            a, b = before[0], after[0]
            motions[k] = blend_transforms(own[levels[a]], own[levels[b]], (i - a) / (b - a))
        elif before or after:
            motions[k] = own[levels[(before or after)[0]]]
        else:
            motions[k] = np.eye(4)
        notes.append(f"{k}: {counts[k]} points (< {min_points}), the neighbours' motion taken")
    # the articulation prior: each measured motion pulled toward its neighbours' mean
    for i, k in enumerate(levels):
        if k not in own:
            continue
        nb = [own.get(levels[j], motions.get(levels[j])) for j in (i - 1, i + 1) if 0 <= j < len(levels)]
        mean_nb = nb[0] if len(nb) == 1 else blend_transforms(nb[0], nb[1], 0.5)
        motions[k] = blend_transforms(own[k], mean_nb, prior_points / (prior_points + counts[k]))
    world_T_vertebra = {k: T0 @ motions[k] for k in levels}
    world_T_target = {}
    for name in targets:
        a, _, b = name.partition("/")
        if a in world_T_vertebra and b in world_T_vertebra:
            world_T_target[name] = blend_transforms(world_T_vertebra[a], world_T_vertebra[b], 0.5)
        else:  # e.g. L5/S1 with no S1 landmark: the lumbar side's
            world_T_target[name] = world_T_vertebra.get(a, world_T_vertebra.get(b, T0))
    return PerVertebra(world_T_vertebra, world_T_target, counts, notes, centres, T0)
