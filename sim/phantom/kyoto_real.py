"""kyoto-lp2a with real vertebra shapes: the Visible Human L1-L5 and sacrum, fitted to the model.

The procedural kyoto-lp2a (:mod:`sim.phantom.kyoto`) draws its vertebrae from boxes, cones and
extruded outlines: flat-topped spinous processes with vertical walls, block laminae. Its
*layout* is kept here: every vertebra's body centre and axes on the lordotic (and scoliotic)
curve after the seeded variation, and its dimensions. The *shapes* are the real Visible Human
vertebrae of ../shared/data/lumbar-visible-human (BSD-3-Clause, Robin Remus): rounded spinous
processes with their tubercles, sloping laminae, facets, transverse processes, the sacrum.

Each real vertebra is measured the way ``phantoms/kyoto-lp2a.yaml`` states its dimensions
(:func:`vertebra_frame`: the body's width, depth and height through its centre, found by casting
rays from inside the body; the body's posterior wall to the spinous tip) and mapped into its
kyoto frame by a scale per axis: left-right by the body width ratio, cranio-caudal by the body
height ratio, antero-posterior by the ratio of body depth plus body-to-tip. The sacrum goes with
L5 (L5's map, so the real lumbosacral joint is kept) and is cut where the kyoto sacrum ends.

A real pair's facets fit its own curve, not another: wherever two adjacent parts come closer than
``facet.gap_mm`` after the mapping, the upper part and all above it move up along the upper
part's axis until they clear it (:func:`_clear`; each move is recorded). The interspinous gaps are
what the real shapes give on the layout (measured, not designed: ``interspinous_gap_mm`` and
``gap_jitter_mm`` of the parameter file do not apply).
"""

from __future__ import annotations

import numpy as np
import trimesh

from lpguide.anatomy import estimate_canal, spinous_tip
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import make_transform
from sim.phantom.kyoto import LEVELS, LUMBAR, _resolve

__all__ = ["build_kyoto_real_bones", "vertebra_frame"]

_AXES = np.eye(3)


def vertebra_frame(mesh: trimesh.Trimesh, canal_centre: np.ndarray, cranial: np.ndarray,
                   iterations: int = 3) -> dict:
    """A lumbar vertebra's body frame and dimensions, measured as the kyoto parameters state them.

    ``cranial``: the spine's cranial direction at this level (e.g. along the canal's centreline);
    ``canal_centre``: the canal's centre (posterior of the body). Returns ``centre`` (3,) (the body
    centre: the midpoint of the body's walls along the three axes), ``F`` (3, 3) (columns: left,
    posterior, cranial, unit), ``width``, ``depth``, ``height`` (through the centre along each
    axis) and ``body_to_tip`` (from the body's posterior wall to the spinous tip along the
    posterior axis), mm."""
    v = np.asarray(mesh.vertices, float)
    z = np.asarray(cranial, float) / np.linalg.norm(cranial)
    centre = v[(v - canal_centre) @ _posterior(canal_centre - v.mean(0), z) < -10.0].mean(0)
    scene = MeshScene(mesh)
    for _ in range(iterations):
        y = _posterior(canal_centre - centre, z)
        F = np.stack([np.cross(y, z), y, z], 1)
        z = _endplate_axis(scene, centre, F)
        y = _posterior(canal_centre - centre, z)
        F = np.stack([np.cross(y, z), y, z], 1)
        dirs = np.vstack([F.T, -F.T])  # +x, +y, +z, -x, -y, -z
        t, _ = scene.first_hit(np.repeat(centre[None], 6, 0), dirs)
        if not np.all(np.isfinite(t)):
            raise ValueError("the body centre is not inside the vertebra")
        centre = centre + F @ (0.5 * (t[:3] - t[3:]))  # the midpoint of opposite walls
    t, _ = scene.first_hit(np.repeat(centre[None], 6, 0), dirs)
    width, depth, height = t[:3] + t[3:]
    tip = float((spinous_tip(mesh) - centre) @ F[:, 1])
    return {"centre": centre, "F": F, "width": float(width), "depth": float(depth),
            "height": float(height), "body_to_tip": tip - 0.5 * float(depth)}


def _endplate_axis(scene: MeshScene, centre: np.ndarray, F: np.ndarray, half_angle_deg: float = 30.0) -> np.ndarray:
    """The body's axis: the mean of its two endplates' normals (planes fitted to where rays from
    the centre within ``half_angle_deg`` of the current axis leave the body), cranial."""
    a = np.radians(np.linspace(-half_angle_deg, half_angle_deg, 9))
    u, w = np.meshgrid(np.tan(a), np.tan(a))
    normals = []
    for sign in (1.0, -1.0):
        d = np.stack([u.ravel(), w.ravel(), np.full(u.size, sign)], 1)
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)) @ F.T
        t, _ = scene.first_hit(np.repeat(centre[None], len(d), 0), d)
        ok = np.isfinite(t)
        hits = centre + d[ok] * t[ok, None]
        _, _, Vt = np.linalg.svd(hits - hits.mean(0))
        n = Vt[2] * np.sign(Vt[2] @ F[:, 2])  # toward cranial
        normals.append(n)
    z = normals[0] + normals[1]
    return z / np.linalg.norm(z)


def _posterior(d: np.ndarray, z: np.ndarray) -> np.ndarray:
    d = d - float(d @ z) * z
    return d / np.linalg.norm(d)


def _min_distance(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Least distance from ``a``'s vertices to ``b``'s surface (negative: inside ``b``), mm."""
    return float(np.min(MeshScene(b).signed_distance(np.asarray(a.vertices, float))))


#: Directions of the small translations whose union dilates a part (an approximate Minkowski sum
#: with a ball: the 6 axes and the 8 diagonals; the least clearance is about 0.7 of the radius).
_DILATE = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
                   + [[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
_DILATE /= np.linalg.norm(_DILATE, axis=1, keepdims=True)


def _carve(upper: trimesh.Trimesh, lower: trimesh.Trimesh, gap_mm: float) -> tuple[trimesh.Trimesh, float]:
    """``upper`` without what lies within about ``gap_mm`` of ``lower`` (its inferior articular
    processes, where a real pair's facets overlap or touch): ``(carved, volume removed mm^3)``."""
    r = gap_mm / 0.7
    grown = trimesh.boolean.union([lower.copy()] + [lower.copy().apply_translation(r * d) for d in _DILATE],
                                  engine="manifold")
    out = trimesh.boolean.difference([upper, grown], engine="manifold")
    out = max(out.split(only_watertight=False), key=lambda m: abs(m.volume))
    return out, float(upper.volume - out.volume)


def _frames(bones: dict[str, trimesh.Trimesh]) -> list[dict]:
    """:func:`vertebra_frame` of L1-L5, the cranial axis along the canal's centreline."""
    canal = estimate_canal(bones)
    C = canal.centres
    out = []
    for k in LUMBAR:
        j = canal.levels.index(k)
        out.append(vertebra_frame(bones[k], C[j], C[max(j - 1, 0)] - C[min(j + 1, len(C) - 1)]))
    return out


def _rotate_about(parts: list[trimesh.Trimesh], idx: range, R: np.ndarray, about: np.ndarray) -> None:
    M = make_transform(R, about - R @ about)
    for j in idx:
        parts[j].apply_transform(M)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def build_kyoto_real_bones(params: dict | None = None, seed: int | None = None,
                           source: dict[str, trimesh.Trimesh] | None = None) -> tuple[dict, dict]:
    """The kyoto-lp2a bones with the real vertebrae's shapes (module docstring).

    Parameters
    ----------
    params : the kyoto-lp2a parameter dict (as :func:`sim.phantom.kyoto.build_kyoto_bones`).
    seed : the variation seed (same meaning; the same draws as the procedural model's).
    source : the real L1-L5 and S1 in the mri frame, assembled (default: the Visible Human
        meshes of ../shared/data, :func:`sim.phantom.library.visible_human_bones`).

    Returns
    -------
    ``(bones, fit)``: ``"L1"`` .. ``"L5"``, ``"S1"`` -> watertight meshes in the mri frame (LPS,
    mm; the L3 body centre at the origin, the L1-L5 chord vertical); ``fit``: what was measured
    and applied (the source's dimensions, the scale, the lordosis before and after, the moves
    that cleared adjacent parts), for the phantom's record.
    """
    if source is None:
        from sim.phantom.library import load_params, visible_human_bones

        source = visible_human_bones(load_params("visible-human"))
    lay = _resolve(params, seed)
    p, var = lay["params"], lay["variation"]
    frames = _frames(source)
    # one scale per axis for the whole spine: per-level scales would break the facets' fit
    want_w = np.asarray(p["body"]["width_mm"], float)
    want_h = np.asarray(p["body"]["height_mm"], float)
    want_y = np.asarray(p["body"]["depth_mm"], float) + np.asarray(p["spinous"]["body_to_tip_mm"], float)
    got = {n: np.array([f[n] for f in frames]) for n in ("width", "depth", "height", "body_to_tip")}
    scale = np.array([np.mean(want_w / got["width"]), np.mean(want_y / (got["depth"] + got["body_to_tip"])),
                      np.mean(want_h / got["height"])])
    S = np.diag(np.append(scale, 1.0))
    parts = [source[k].copy().apply_transform(S) for k in LEVELS]
    # measured again on the scaled shapes: the axes and heights the bending below works with
    scaled = _frames(dict(zip(LEVELS, parts)))
    centres = [f["centre"] for f in scaled]
    axes = [f["F"][:, 2] for f in scaled]
    heights = [f["height"] for f in scaled]

    def disc_centre(i: int) -> np.ndarray:  # between level i and i + 1 (lumbar)
        return 0.5 * (centres[i] - axes[i] * heights[i] / 2 + centres[i + 1] + axes[i + 1] * heights[i + 1] / 2)

    def move(idx: range, R: np.ndarray, about: np.ndarray) -> None:
        _rotate_about(parts, idx, R, about)
        for j in idx:
            if j < len(centres):
                centres[j] = R @ (centres[j] - about) + about
                axes[j] = R @ axes[j]

    # lordosis: the L1-L5 share of the model's (varied) total, spread by its segment weights
    def sagittal(a: np.ndarray) -> float:
        return float(np.degrees(np.arctan2(a[1], a[2])))

    w = np.asarray(p["lordosis"]["segment_weights"], float)
    target = float(p["lordosis"]["total_deg"]) * w[:4].sum() / w.sum()
    before = sagittal(axes[0]) - sagittal(axes[4])
    for i in range(4):  # rotate L1..L(i+1) about the disc below it, about the left axis
        d = (target - before) * w[i] / w[:4].sum()
        move(range(i + 1), _rot([1.0, 0.0, 0.0], -d), disc_centre(i))
    # scoliosis: the model's Cobb angle, about the antero-posterior axis, by its segment weights
    sw = np.asarray(p["scoliosis"].get("segment_weights", [0.25, 0.25, 0.25, 0.25, 0.0]), float)
    cobb = float(p["scoliosis"].get("cobb_deg", 0.0))
    for i in range(4):
        if cobb:
            move(range(i + 1), _rot([0.0, 1.0, 0.0], cobb * sw[i] / max(sw[:4].sum(), 1e-9)), disc_centre(i))
    # each disc's drawn height change: the levels above move along the lower one's axis
    for i, dj in enumerate(var["disc_jitter_mm"][:4]):
        if dj:
            for j in range(i + 1):
                parts[j].apply_translation(dj * axes[i + 1])
                centres[j] = centres[j] + dj * axes[i + 1]
    # the sacrum ends where the kyoto sacrum does: below S1's upper endplate
    sac_top = centres[4] - axes[4] * (heights[4] / 2 + float(p["disc_height_mm"][4]))
    cut = sac_top - axes[4] * (float(p["sacrum"]["height_mm"]) / 2 - float(p["sacrum"]["cut_z_mm"]))
    keep = trimesh.creation.box((400.0, 400.0, 400.0))
    T = np.eye(4)
    T[:3, 3] = cut + np.array([0.0, 0.0, 200.0])
    keep.apply_transform(T)
    sac = trimesh.boolean.intersection([parts[5], keep], engine="manifold")
    parts[5] = max(sac.split(only_watertight=False), key=lambda m: abs(m.volume))
    # the joints: where a real pair's facets overlap or touch, the upper part gives way
    carved = []
    for i in range(5):
        parts[i], v = _carve(parts[i], parts[i + 1], float(p["facet"]["gap_mm"]))
        carved.append(v)
    c_now = centres
    # place: the L1-L5 chord vertical in the sagittal plane, L3's body centre at the origin, scaled
    d = c_now[0] - c_now[4]
    R = _rot([1.0, 0.0, 0.0], float(np.degrees(np.arctan2(d[1], d[2]))))
    sv = float(var["scale"])
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = sv * R, -sv * R @ c_now[2]
    for m in parts:
        m.apply_transform(M)
    x_mid = float(np.median([spinous_tip(m)[0] for m in parts[:5]]))
    for m in parts:
        m.apply_translation([-x_mid, 0.0, 0.0])
    fit = {"source": "Visible Human L1-L5, S1 (lumbar-visible-human)",
           "source_mm": {n: got[n].round(2).tolist() for n in got},
           "scale": scale.round(4).tolist(), "lumbar_lordosis_deg": {"source": round(before, 2), "fitted": round(target, 2)},
           "carved_mm3": [round(v, 1) for v in carved]}
    return dict(zip(LEVELS, parts, strict=True)), fit

