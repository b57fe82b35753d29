"""Anatomy from labelled vertebra meshes: spinal canal, dural sac, landmarks, bone-free needle cones.

Everything works on any set of watertight vertebra meshes in the ``mri`` frame (DICOM LPS, mm:
+x left, +y posterior, +z superior), whether they come from the procedural phantom, real meshes or
a segmented MRI, so the same landmarks can be computed by the twin and by the pipeline.

Definitions (written down here once):

- *spinous tip*: the most posterior (max y) bone point of a vertebra within 15 mm of the midline.
- *alignment centre* (the thesis' initial-alignment landmark): the centroid of the vertebra's
  bone surface seen from posterior (first bone hit of rays cast anteriorly) within the probe's
  53 mm footprint across the midline.
- *canal centre*: per vertebra, the middle of the largest gap along the midline between the
  vertebral body's posterior wall and the arch (lamina), at mid-height of the canal.
- *interspinous target*: for adjacent vertebrae A/B, the point inside the dural sac, on the midline
  between the two canal centres, from which the widest cone of straight bone-free needle paths
  toward the skin opens (the thesis' "cone"; its half-angle is reported).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import ArrayLike
from scipy.interpolate import make_interp_spline

from lpguide.geometry.raycast import MeshScene, fibonacci_directions
from lpguide.landmarks import Landmarks, level_sort_key

PROBE_FOOTPRINT_MM = 53.0  # GE 9L field width: lateral extent seen by a horizontal probe
POSTERIOR = np.array([0.0, 1.0, 0.0])
S1_CANAL_SEARCH_MM = 35.0  # the S1 segment: top of a sacrum mesh
MIN_BODY_CHORD_MM = 15.0  # a midline chord this long through bone is the vertebral body


@dataclass
class Canal:
    """The spinal canal per vertebra, ``mri`` frame, mm.

    Attributes
    ----------
    levels : vertebra labels with a canal found, cranial to caudal.
    centres : (N, 3) canal centre per level.
    ap_mm : (N,) canal depth along y (body posterior wall to arch).
    width_mm : (N,) canal width along x at the centre.
    """

    levels: list[str]
    centres: np.ndarray
    ap_mm: np.ndarray
    width_mm: np.ndarray


def sorted_levels(bones: dict[str, trimesh.Trimesh]) -> list[str]:
    """Labels cranial to caudal (by name when known, else by centroid height)."""
    if all(level_sort_key(k) < 99 for k in bones):
        return sorted(bones, key=level_sort_key)
    return sorted(bones, key=lambda k: -bones[k].centroid[2])


def midline_x(mesh: trimesh.Trimesh) -> float:
    """Lateral centre of a vertebra: the middle of its x extent (mm)."""
    lo, hi = mesh.bounds[:, 0]
    return float(0.5 * (lo + hi))


def spinous_tip(mesh: trimesh.Trimesh, half_width_mm: float = 15.0) -> np.ndarray:
    """Most posterior vertex within ``half_width_mm`` of the vertebra's midline (mm)."""
    v = mesh.vertices
    near = np.abs(v[:, 0] - midline_x(mesh)) <= half_width_mm
    cand = v[near] if near.any() else v
    return cand[np.argmax(cand[:, 1])].astype(float)


def _canal_at(scene: MeshScene, mesh: trimesh.Trimesh, x_mid: float,
              top_only_mm: float | None = None) -> tuple[np.ndarray, float, float] | None:
    """Find the canal of one vertebra by midline rays cast posteriorly; None if there is none.

    Along each midline ray the canal is the gap after the vertebral body (the first bone chord of
    at least ``MIN_BODY_CHORD_MM`` and 60 % of the longest), from the body's posterior wall to
    the arch.
    Rays that slip through the interlaminar gap see a longer gap, so the level where the arch
    comes closest to the body (the smallest gap of at least 8 mm) is taken as the canal's depth.
    """
    (_, y0, z0), (_, _, z1) = mesh.bounds
    if top_only_mm is not None:
        z0 = max(z0, z1 - top_only_mm)
    zs = np.linspace(z0 + 0.1 * (z1 - z0), z1 - 0.1 * (z1 - z0), 41)
    origins = np.stack([np.full_like(zs, x_mid), np.full_like(zs, y0 - 5.0), zs], axis=1)
    hits = scene.all_hits(origins, POSTERIOR)
    rows = []  # (z, ap, y centre)
    longest = max((np.diff(t)[0::2].max() for t in hits if len(t) >= 2), default=0.0)
    min_chord = max(MIN_BODY_CHORD_MM, 0.6 * longest)
    for z, t in zip(zs, hits):
        seg = np.diff(t)[0::2]  # lengths of the bone segments along the ray
        body = np.flatnonzero(seg >= min_chord)
        if len(body) == 0 or len(t) < 2 * body[0] + 3:
            continue
        exit_, entry = t[2 * body[0] + 1], t[2 * body[0] + 2]
        if 8.0 <= entry - exit_ <= 40.0:
            rows.append((z, entry - exit_, y0 - 5.0 + 0.5 * (exit_ + entry)))
    if not rows:
        return None
    rows = np.asarray(rows)
    near_min = rows[rows[:, 1] <= rows[:, 1].min() + 1.0]
    z, ap, yc = np.median(near_min, axis=0)
    # width: lateral rays from the canal axis, over the vertebra's height; both walls within 20 mm
    zl = np.linspace(z0, z1, 41)
    cl = np.stack([np.full_like(zl, x_mid), np.full_like(zl, yc), zl], axis=1)
    t_left, _ = scene.first_hit(cl, np.array([1.0, 0.0, 0.0]))
    t_right, _ = scene.first_hit(cl, np.array([-1.0, 0.0, 0.0]))
    ok = (t_left < 20.0) & (t_right < 20.0)
    inside = scene.inside(cl)
    ok &= ~inside
    c = np.array([x_mid, yc, z])
    if ok.any():
        width = float(np.median(t_left[ok] + t_right[ok]))
        c[0] = x_mid + 0.5 * float(np.median(t_left[ok] - t_right[ok]))
    else:
        width = np.nan
    return c, float(ap), width


def estimate_canal(bones: dict[str, trimesh.Trimesh]) -> Canal:
    """Canal centre, depth and width of every vertebra whose arch closes a canal."""
    levels, centres, aps, widths = [], [], [], []
    for k in sorted_levels(bones):
        scene = MeshScene({k: bones[k]})
        # a sacrum mesh may hold all five sacral segments: look for its canal near the top only
        found = _canal_at(scene, bones[k], midline_x(bones[k]),
                          top_only_mm=S1_CANAL_SEARCH_MM if k == "S1" else None)
        if found is None:
            continue
        c, ap, w = found
        levels.append(k)
        centres.append(c)
        aps.append(ap)
        widths.append(w)
    if len(levels) < 2:
        raise ValueError("no spinal canal found in at least two vertebrae (is +y posterior?)")
    widths = np.asarray(widths, float)
    widths[~np.isfinite(widths)] = np.nanmedian(widths) if np.isfinite(widths).any() else 20.0
    return Canal(levels, np.asarray(centres, float), np.asarray(aps, float), widths)


def _centreline(canal: Canal, extend_mm: float, step_mm: float = 1.0):
    """Smooth canal centreline sampled every ``step_mm``, extended at both ends; with dims."""
    c = canal.centres
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    k = min(3, len(c) - 1)
    spl = make_interp_spline(s, c, k=k)
    dims = make_interp_spline(s, np.stack([canal.width_mm, canal.ap_mm], 1), k=1)
    ss = np.arange(-extend_mm, s[-1] + extend_mm + 1e-9, step_mm)
    inner = np.clip(ss, 0, s[-1])
    pts = spl(inner)
    tan = spl(inner, 1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    pts = pts + tan * (ss - inner)[:, None]  # straight extension beyond the ends
    return pts, tan, dims(inner)


def dural_sac_mesh(
    bones: dict[str, trimesh.Trimesh],
    canal: Canal | None = None,
    fill: float = 0.75,
    clearance_mm: float = 0.8,
    extend_mm: float = 15.0,
    n_ring: int = 32,
) -> trimesh.Trimesh:
    """A watertight dural sac: an elliptic tube along the canal centreline, clear of bone.

    Each cross-section's semi-axes start at ``fill`` times half the canal's width and depth and
    shrink where the tube would come closer than ``clearance_mm`` to bone.
    """
    canal = canal or estimate_canal(bones)
    pts, tan, dims = _centreline(canal, extend_mm)
    scene = MeshScene(bones)
    # ring frame: lateral axis e1 (x made perpendicular to the tangent), e2 = tan x e1 (posterior)
    e1 = np.array([1.0, 0, 0]) - tan * tan[:, :1]
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(tan, e1)
    e2 *= np.sign(e2[:, 1:2] + 1e-12)
    ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    radii = fill * 0.5 * dims  # (M, 2): lateral, AP semi-axes
    for _ in range(12):
        ring = (pts[:, None, :] + radii[:, None, 0:1] * np.cos(ang)[None, :, None] * e1[:, None, :]
                + radii[:, None, 1:2] * np.sin(ang)[None, :, None] * e2[:, None, :])
        sd = scene.signed_distance(ring.reshape(-1, 3)).reshape(ring.shape[:2])
        bad = sd.min(axis=1) < clearance_mm
        if not bad.any():
            break
        radii[bad] *= 0.9
    # a tapered cap at each end keeps the tube closed
    n = len(pts)
    verts = ring.reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        a = i * n_ring + np.arange(n_ring)
        b = (i + 1) * n_ring + np.arange(n_ring)
        a1, b1 = np.roll(a, -1), np.roll(b, -1)
        faces += [np.stack([a, b, a1], 1), np.stack([a1, b, b1], 1)]
    cap0, cap1 = len(verts), len(verts) + 1
    verts = np.vstack([verts, pts[0] - tan[0] * 1.0, pts[-1] + tan[-1] * 1.0])
    a = np.arange(n_ring)
    b = (n - 1) * n_ring + np.arange(n_ring)
    faces += [np.stack([np.full(n_ring, cap0), a, np.roll(a, -1)], 1)]
    faces += [np.stack([np.full(n_ring, cap1), np.roll(b, -1), b], 1)]
    mesh = trimesh.Trimesh(verts, np.vstack(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def alignment_centre(scene: MeshScene, label_index: int, mesh: trimesh.Trimesh, x_mid: float,
                     step_mm: float = 1.0) -> np.ndarray:
    """Centroid of the vertebra's bone surface seen from posterior within the probe footprint."""
    (_, _, z0), (_, y1, z1) = mesh.bounds
    xs = np.arange(x_mid - PROBE_FOOTPRINT_MM / 2, x_mid + PROBE_FOOTPRINT_MM / 2 + 1e-9, step_mm)
    zs = np.arange(z0, z1 + 1e-9, step_mm)
    X, Z = np.meshgrid(xs, zs)
    origins = np.stack([X.ravel(), np.full(X.size, y1 + 50.0), Z.ravel()], axis=1)
    t, lab = scene.first_hit(origins, -POSTERIOR)
    mine = lab == label_index
    if not mine.any():
        return mesh.centroid.astype(float)
    hits = origins[mine] - POSTERIOR * t[mine, None]
    return hits.mean(axis=0)


def skin_contact_points(points: Mapping[str, ArrayLike], skin: trimesh.Trimesh | MeshScene,
                        direction: ArrayLike = POSTERIOR) -> dict[str, np.ndarray]:
    """Where the skin lies straight ``direction`` (default posterior) of each point (mm).

    The counterpart, in the MRI, of a landmark capture taken as the centre of the probe's face
    (``landmark_capture: skin-contact``): the operator holds the probe on the skin over the
    level, so the face's centre sits on the skin above the level's alignment centre. A point
    whose ray meets no skin (a skin segmentation that stops short) is left out.

    Parameters
    ----------
    points : mapping label -> (3,) array_like
        Points inside the body, ``mri`` frame, mm (the alignment centres).
    skin : trimesh.Trimesh or MeshScene
        The MRI's skin surface, ``mri`` frame, mm.
    direction : (3,) array_like
        Direction of the rays, toward the probe (``mri`` +y: posterior).

    Returns
    -------
    dict label -> (3,) ndarray
        The first skin hit of each point's ray, mm.
    """
    labels = list(points)
    if not labels:
        return {}
    scene = skin if isinstance(skin, MeshScene) else MeshScene(skin)
    d = np.asarray(direction, float).reshape(3)
    d = d / np.linalg.norm(d)
    origins = np.array([np.asarray(points[k], float).reshape(3) for k in labels])
    t, _ = scene.first_hit(origins, np.tile(d, (len(labels), 1)))
    return {k: origins[i] + t[i] * d for i, k in enumerate(labels) if np.isfinite(t[i])}


def free_cone(
    scene: MeshScene,
    target: np.ndarray,
    axis: np.ndarray = POSTERIOR,
    max_angle_deg: float = 60.0,
    n_dirs: int = 1500,
    max_dist_mm: float = np.inf,
    skin: MeshScene | None = None,
) -> tuple[float, np.ndarray, float]:
    """Largest cone of straight bone-free paths from ``target`` toward the skin.

    Directions within ``max_angle_deg`` of ``axis`` are cast from the target; one is free when it
    meets no bone before the skin (or before ``max_dist_mm``).

    Returns
    -------
    half_angle_deg : half-angle of the largest inscribed cone of free directions (0 if none).
    cone_axis : (3,) unit axis of that cone.
    free_fraction : fraction of the sampled directions that are free.
    """
    dirs = fibonacci_directions(n_dirs, axis, max_angle_deg)
    origins = np.broadcast_to(np.asarray(target, float), dirs.shape)
    t_bone, _ = scene.first_hit(origins, dirs)
    limit = np.full(len(dirs), max_dist_mm)
    if skin is not None:
        t_skin, _ = skin.first_hit(origins, dirs)
        limit = np.minimum(limit, t_skin)
    free = ~(t_bone < limit)
    if not free.any():
        return 0.0, np.asarray(axis, float), 0.0
    blocked = dirs[~free]
    cand = dirs[free]
    # the cone must stay inside the sampled cap: its edge bounds the half-angle like a blocked ray
    unit_axis = np.asarray(axis, float) / np.linalg.norm(axis)
    half = np.radians(max_angle_deg) - np.arccos(np.clip(cand @ unit_axis, -1, 1))
    if len(blocked):
        half = np.minimum(half, np.arccos(np.clip(cand @ blocked.T, -1, 1)).min(axis=1))
    best = int(np.argmax(half))
    return float(np.degrees(half[best])), cand[best], float(free.mean())


def interspinous_target(
    scene: MeshScene,
    sac: MeshScene,
    skin: MeshScene | None,
    c_upper: np.ndarray,
    c_lower: np.ndarray,
    n_z: int = 9,
    n_y: int = 4,
) -> tuple[np.ndarray, float]:
    """Best target between two canal centres: inside the sac, widest bone-free cone to the skin.

    Candidates lie on the segment between the canal centres (the canal axis) and posterior of it,
    up to 2 mm inside the sac's posterior wall. Returns the target and its cone half-angle (deg).
    """
    best = (None, -1.0)
    for f in np.linspace(0.2, 0.8, n_z):
        c = (1 - f) * c_upper + f * c_lower
        # distance from c to the sac's posterior wall along +y
        t_wall = sac.all_hits(c[None], POSTERIOR)[0]
        if len(t_wall) == 0:
            continue
        wall = t_wall[0]
        for dy in np.linspace(0.0, max(wall - 2.0, 0.0), n_y):
            p = c + POSTERIOR * dy
            if not sac.inside(p[None])[0] or scene.inside(p[None])[0]:
                continue
            half, _, _ = free_cone(scene, p, n_dirs=600, skin=skin)
            if half > best[1] + 1e-6:
                best = (p, half)
    if best[0] is None:
        return 0.5 * (c_upper + c_lower), 0.0
    return best[0], best[1]


def compute_landmarks(
    bones: dict[str, trimesh.Trimesh],
    dural_sac: trimesh.Trimesh,
    skin: trimesh.Trimesh | None = None,
    canal: Canal | None = None,
) -> tuple[Landmarks, dict[str, float]]:
    """All landmarks of a spine, and the bone-free cone half-angle (deg) at every target.

    Targets are made for each adjacent pair of levels among L1..L5 and S1 whose canal was found.
    """
    canal = canal or estimate_canal(bones)
    levels = sorted_levels(bones)
    scene = MeshScene({k: bones[k] for k in levels})
    sac = MeshScene(dural_sac)
    skin_scene = MeshScene(skin) if skin is not None else None
    lm = Landmarks()
    for i, k in enumerate(levels):
        m = bones[k]
        if k != "S1":
            lm.spinous_tips[k] = spinous_tip(m)
        if k != "S1":  # the thesis captures L1-L4; every lumbar level gets one
            lm.alignment_centres[k] = alignment_centre(scene, i, m, midline_x(m))
    cones: dict[str, float] = {}
    cen = dict(zip(canal.levels, canal.centres))
    for a, b in zip(canal.levels[:-1], canal.levels[1:]):
        if levels.index(b) - levels.index(a) != 1:
            continue
        name = f"{a}/{b}"
        p, half = interspinous_target(scene, sac, skin_scene, cen[a], cen[b])
        lm.interspinous_targets[name] = p
        cones[name] = half
    pts, tan, _ = _centreline(canal, extend_mm=0.0, step_mm=5.0)
    lm.midline_points = pts
    d = canal.centres[-1] - canal.centres[0]
    lm.midline_direction = d / np.linalg.norm(d)
    return lm, cones
