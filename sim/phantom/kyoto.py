"""Procedural lumbar bones of a Kyoto Kagaku Lumbar Puncture Simulator IIA-like phantom.

Vertebrae L1-L5 and the top of the sacrum (S1), each an implicit signed distance function (a
smooth union of rounded primitives with the vertebral foramen cut out as a through hole), meshed
by marching cubes and simplified without losing manifoldness. Adjacent parts never touch: the
lower part of every pair is carved ``facet.gap_mm`` clear of the upper one, which also shapes
congruent facet joints. Parameters: ``phantoms/kyoto-lp2a.yaml``.

Frame: ``mri`` = DICOM patient LPS, mm: +x patient's left, +y posterior (spinous processes point
to +y), +z superior. Midline x = 0 (before scoliosis), L3 body centre at the origin. Each
vertebra is built in its own *local* frame (x left, y posterior, z along its cranial axis, origin
at the body centre) and placed by a rotation ``R`` and origin ``c``: ``p_mri = c + R @ q_local``.
"""

from __future__ import annotations

import copy
import math
import warnings
from pathlib import Path

import numpy as np
import trimesh
import yaml

from lpguide.paths import PHANTOMS_DIR, REPO_ROOT

DEFAULT_PARAMS_PATH = PHANTOMS_DIR / "kyoto-lp2a.yaml"
LUMBAR = ("L1", "L2", "L3", "L4", "L5")
LEVELS = (*LUMBAR, "S1")
_BLOCK = 4  # fine voxels per coarse block edge (narrow-band evaluation)
_BAND_MM = 2.5  # least narrow band: blocks whose centre is nearer the surface are sampled finely


# ------------------------------------------------------------------------------------ parameters
def load_kyoto_params(path: str | Path | None = None) -> dict:
    """Read the kyoto-lp2a parameter file.

    Parameters
    ----------
    path : YAML file; default ``phantoms/kyoto-lp2a.yaml`` (relative paths are resolved against
        the repository root).

    Returns
    -------
    dict of parameters (mm, degrees).
    """
    p = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    if not p.is_absolute():
        p = REPO_ROOT / p
    return yaml.safe_load(p.read_text()) or {}


def _deep_update(base: dict, over: dict | None) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        out[k] = _deep_update(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _arr(x, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, float).ravel()
    if n is not None and a.size == 1:
        a = np.full(n, float(a[0]))
    if n is not None and a.size != n:
        raise ValueError(f"expected {n} values, got {a.size}: {x}")
    return a


def _draw_variation(p: dict, seed: int | None) -> tuple[dict, dict]:
    """Apply the seeded variation to a copy of the parameters; return it and the drawn values."""
    p = copy.deepcopy(p)
    if seed is None:
        return p, {"seed": None, "scale": 1.0, "lordosis_factor": 1.0, "scoliosis_cobb_add_deg": 0.0,
                   "disc_jitter_mm": [0.0] * 5, "gap_jitter_mm": [0.0] * 5}
    v = p.get("variation", {}) or {}
    rng = np.random.default_rng(seed)
    # all draws first, in a fixed order (same seed -> same parameters)
    u_scale, u_lord, u_scol = rng.uniform(-1.0, 1.0, 3)
    u_disc = rng.uniform(-1.0, 1.0, 5)
    u_gap = rng.uniform(-1.0, 1.0, 5)
    scale = 1.0 + float(v.get("scale_pct", 0.0)) / 100.0 * u_scale
    lord = 1.0 + float(v.get("lordosis_pct", 0.0)) / 100.0 * u_lord
    scol = float(v.get("scoliosis_cobb_deg", 0.0)) * u_scol
    dj = float(v.get("disc_height_jitter_mm", 0.0)) * u_disc
    gj = float(v.get("gap_jitter_mm", 0.0)) * u_gap
    p["lordosis"]["total_deg"] = float(p["lordosis"]["total_deg"]) * lord
    p.setdefault("scoliosis", {})
    p["scoliosis"]["cobb_deg"] = float(p["scoliosis"].get("cobb_deg", 0.0)) + scol
    p["disc_height_mm"] = (np.maximum(_arr(p["disc_height_mm"], 5) + dj, 5.0)).tolist()
    p["interspinous_gap_mm"] = np.clip(_arr(p["interspinous_gap_mm"], 5) + gj, 10.5, 29.5).tolist()
    drawn = {"seed": int(seed), "scale": scale, "lordosis_factor": lord, "scoliosis_cobb_add_deg": scol,
             "disc_jitter_mm": dj.tolist(), "gap_jitter_mm": gj.tolist()}
    return p, drawn


# ------------------------------------------------------------------------------ SDF primitives
def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blend radius ``k`` mm); exact min where |a - b| >= k."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (0.25 * k)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


def _sd_ellipse(x: np.ndarray, y: np.ndarray, a: float, b: float) -> np.ndarray:
    """Approximate signed distance to an ellipse with semi-axes ``a`` (x) and ``b`` (y)."""
    k0 = np.hypot(x / a, y / b)
    k1 = np.hypot(x / (a * a), y / (b * b))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = k0 * (k0 - 1.0) / k1
    return np.where(k1 < 1e-9, -min(a, b), d)


def _sd_polygon(x: np.ndarray, y: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Exact signed distance to a simple 2D polygon (vertices (n, 2), either winding)."""
    d2 = np.full(x.shape, np.inf)
    inside = np.zeros(x.shape, bool)
    n = len(verts)
    for i in range(n):
        ax, ay = verts[i]
        bx, by = verts[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        wx, wy = x - ax, y - ay
        t = np.clip((wx * ex + wy * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        d2 = np.minimum(d2, (wx - ex * t) ** 2 + (wy - ey * t) ** 2)
        if ay != by:
            cross = (ay > y) != (by > y)
            xint = ax + (y - ay) * ex / ey
            inside ^= cross & (x < xint)
    return np.where(inside, -1.0, 1.0) * np.sqrt(d2)


def _round_extrude(d2: np.ndarray, dz: np.ndarray, r: float) -> np.ndarray:
    """Combine a cross-section distance and an axial distance into a body with rounded rims."""
    w1, w2 = d2 + r, dz + r
    return (np.minimum(np.maximum(w1, w2), 0.0)
            + np.hypot(np.maximum(w1, 0.0), np.maximum(w2, 0.0)) - r)


def _sd_round_box(q: np.ndarray, half: np.ndarray, r: float) -> np.ndarray:
    """Rounded box centred at the origin of ``q`` (box frame), half extents ``half``."""
    d = np.abs(q) - (np.asarray(half) - r)
    return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0) - r


def _sd_round_cone(q: np.ndarray, a: np.ndarray, b: np.ndarray, r1: float, r2: float) -> np.ndarray:
    """Exact distance to a round cone: spheres r1 at ``a`` and r2 at ``b`` and their hull."""
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = q - a
    y = pa @ ba
    z = y - l2
    x2 = np.sum((pa * l2 - y[:, None] * ba) ** 2, axis=1)
    y2, z2 = y * y * l2, z * z * l2
    k = math.copysign(1.0, rr) * rr * rr * x2
    d_mid = (np.sqrt(np.maximum(x2 * a2 * il2, 0.0)) + y * rr) * il2 - r1
    d_b = np.sqrt(x2 + z2) * il2 - r2
    d_a = np.sqrt(x2 + y2) * il2 - r1
    return np.where(np.sign(z) * a2 * z2 > k, d_b, np.where(np.sign(y) * a2 * y2 < k, d_a, d_mid))


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------- elements (dicts)
# Each element is a dict with "kind", "frame" (index of the level whose local frame its numbers are
# in) and its numbers. _eval_element evaluates it at points given in that frame.
def _eval_element(e: dict, q: np.ndarray) -> np.ndarray:
    kind = e["kind"]
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    if kind == "body":
        a, b = e["a"], e["b"]
        zc, hz = 0.5 * (e["zt"] + e["zb"]), 0.5 * (e["zt"] - e["zb"])
        t = np.clip((z - zc) / hz, -1.0, 1.0)
        s = 1.0 - (e["waist"] / a) * (1.0 - t * t)
        xs, ys = x / s, y / s
        d2 = _sd_ellipse(xs, ys, a, b) * s
        if e["concavity"] > 0:
            rn = 0.45 * a
            dn = np.hypot(xs, ys - (b + rn - e["concavity"])) - rn
            d2 = _smax(d2, -dn, 2.0)
        tw = math.tan(math.radians(e["wedge"]) / 2.0)
        dz = np.maximum(z - (e["zt"] - y * tw), (e["zb"] + y * tw) - z)
        return _round_extrude(d2, dz, e["r"])
    if kind == "ellcyl_y":  # elliptic cylinder along y (pedicle)
        d2 = _sd_ellipse(x - e["x0"], z - e["z0"], e["ax"], e["az"])
        dy = np.abs(y - 0.5 * (e["y0"] + e["y1"])) - 0.5 * (e["y1"] - e["y0"])
        return _round_extrude(d2, dy, e["r"])
    if kind == "rbox":
        qb = _lin(q, e["M"], -e["c"] @ e["M"])
        return _sd_round_box(qb, e["half"], e["r"])
    if kind == "cone":  # round cone, flattened along its frame's second axis
        qb = _lin(q, e["M"], -e["a"] @ e["M"])
        qb[:, 1] *= e["flatten"]
        return _sd_round_cone(qb, np.zeros(3), np.array([e["length"], 0.0, 0.0]), e["r1"], e["r2"]) / e["flatten"]
    if kind == "spinous":  # extruded (x) tapered quadrilateral profile in (y, z)
        d2 = _sd_polygon(y, z, e["poly"]) - e["r"]  # profile: the core polygon rounded by r
        f = np.clip((y - e["y_base"]) / (e["y_tip"] - e["y_base"]), 0.0, 1.0)
        half = e["half_base"] + (e["half_tip"] - e["half_base"]) * f
        return _round_extrude(d2, np.abs(x) - half, min(2.0, 0.9 * e["half_base"]))
    raise ValueError(kind)


def _canal_sdf(c: dict, q: np.ndarray) -> np.ndarray:
    """Signed distance to the canal prism (along local z): oval blended with a rounded triangle."""
    x, y = q[:, 0], q[:, 1]
    hw, y0, y1, tri = c["half_width"], c["y0"], c["y1"], c["tri"]
    de = _sd_ellipse(x, y - 0.5 * (y0 + y1), hw, 0.5 * (y1 - y0))
    if tri <= 0:
        return de
    v = np.array([[-hw, y0], [hw, y0], [0.0, y1]])
    la, lb, lc = (np.linalg.norm(v[1] - v[2]), np.linalg.norm(v[2] - v[0]), np.linalg.norm(v[0] - v[1]))
    inc = (la * v[0] + lb * v[1] + lc * v[2]) / (la + lb + lc)
    area = 0.5 * abs((v[1, 0] - v[0, 0]) * (v[2, 1] - v[0, 1]) - (v[2, 0] - v[0, 0]) * (v[1, 1] - v[0, 1]))
    rho = 2.0 * area / (la + lb + lc)
    rr = min(3.0, 0.5 * rho)
    core = inc + (v - inc) * (1.0 - rr / rho)
    dt = _sd_polygon(x, y, core) - rr
    return (1.0 - tri) * de + tri * dt


# ---------------------------------------------------------------------------------- the layout
def _resolve(params: dict | None, seed: int | None) -> dict:
    """All derived numbers: parameters after variation, poses, elements, spinous heights."""
    base = load_kyoto_params()
    p = _deep_update(base, params) if params is not None else base
    seed = seed if seed is not None else p.get("seed")
    p, drawn = _draw_variation(p, None if seed is None else int(seed))
    n = 5
    W, D, H = (_arr(p["body"][k], n) for k in ("width_mm", "depth_mm", "height_mm"))
    wedge = _arr(p["body"]["wedge_deg"], n)
    disc = _arr(p["disc_height_mm"], n)
    sac = p["sacrum"]
    Hs = float(sac["height_mm"])
    Hall = np.append(H, Hs)
    wall = np.append(wedge, 0.0)  # S1's frame is its upper endplate's
    # --- sagittal / coronal chain, built from L1 downward ---
    lw = _arr(p["lordosis"]["segment_weights"], n)
    total = float(p["lordosis"]["total_deg"])
    seg_lord = np.radians((total - wedge[0] / 2.0) * lw / lw.sum())
    sw = _arr(p["scoliosis"].get("segment_weights", [0.25, 0.25, 0.25, 0.25, 0.0]), n)
    cobb = math.radians(float(p["scoliosis"].get("cobb_deg", 0.0)))
    seg_scol = cobb * sw / max(sw[:4].sum(), 1e-9)
    Rs, cs = [np.eye(3)], [np.zeros(3)]
    for j in range(n):
        R, c = Rs[-1], cs[-1]
        p_low = c + R @ np.array([0.0, 0.0, -Hall[j] / 2.0])
        disc_ang = seg_lord[j] - math.radians(wall[j] + wall[j + 1]) / 2.0
        half = _rot_x(math.radians(wall[j]) / 2.0 + disc_ang / 2.0) @ _rot_y(seg_scol[j] / 2.0)
        p_up = p_low + R @ half @ np.array([0.0, 0.0, -disc[j]])
        Rn = R @ _rot_x(seg_lord[j]) @ _rot_y(seg_scol[j])
        cs.append(p_up - Rn @ np.array([0.0, 0.0, Hall[j + 1] / 2.0]))
        Rs.append(Rn)
    Rs, cs = np.array(Rs), np.array(cs)
    # align: L1-L5 chord vertical in the sagittal plane, L1-S1 chord vertical in the coronal plane
    d = cs[0] - cs[4]
    G = _rot_x(math.radians(float(p["lordosis"].get("tilt_deg", 0.0)))) @ _rot_x(math.atan2(d[1], d[2]))
    cs, Rs = cs @ G.T, np.einsum("ij,njk->nik", G, Rs)
    e = cs[0] - cs[5]
    G = _rot_y(math.atan2(-e[0], e[2]))
    cs, Rs = cs @ G.T, np.einsum("ij,njk->nik", G, Rs)
    cs = cs - np.array([cs[0, 0], cs[2, 1], cs[2, 2]])
    lay = {"params": p, "variation": drawn, "seed": seed, "R": Rs, "c": cs, "H": Hall,
           "disc": disc, "seg_lordosis_deg": np.degrees(seg_lord), "seg_scoliosis_deg": np.degrees(seg_scol)}
    _build_elements(lay)
    _solve_spinous(lay)
    return lay


def _frame_of(lay: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
    return lay["R"][i], lay["c"][i]


def _lin(q: np.ndarray, M: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """``q @ M + t`` for (N, 3) points, column by column (faster than matmul for 3 x 3)."""
    M = np.asarray(M, q.dtype)
    out = q[:, 0:1] * M[0] + q[:, 1:2] * M[1] + q[:, 2:3] * M[2]
    if t is not None:
        out += np.asarray(t, q.dtype)
    return out


def _to_frame(lay: dict, i_from: int, i_to: int, q: np.ndarray) -> np.ndarray:
    """Local points of level ``i_from`` expressed in the local frame of ``i_to``."""
    if i_from == i_to:
        return q
    Ra, ca = _frame_of(lay, i_from)
    Rb, cb = _frame_of(lay, i_to)
    return _lin(q, Ra.T @ Rb, (ca - cb) @ Rb)


def _element_box(e: dict) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (in the element's frame) that contains the element."""
    k = e["kind"]
    if k == "body":
        tw = abs(math.tan(math.radians(e["wedge"]) / 2.0)) * e["b"]
        lo, hi = [-e["a"], -e["b"], e["zb"] - tw], [e["a"], e["b"], e["zt"] + tw]
    elif k == "ellcyl_y":
        lo = [e["x0"] - e["ax"], e["y0"], e["z0"] - e["az"]]
        hi = [e["x0"] + e["ax"], e["y1"], e["z0"] + e["az"]]
    elif k == "rbox":
        ext = np.abs(e["M"]) @ e["half"]
        lo, hi = e["c"] - ext, e["c"] + ext
    elif k == "cone":
        b = e["a"] + e["M"][:, 0] * e["length"]
        r = max(e["r1"], e["r2"])
        lo, hi = np.minimum(e["a"], b) - r, np.maximum(e["a"], b) + r
    elif k == "spinous":
        h = max(e["half_base"], e["half_tip"])
        lo = [-h, e["poly"][:, 0].min() - e["r"], e["poly"][:, 1].min() - e["r"]]
        hi = [h, e["poly"][:, 0].max() + e["r"], e["poly"][:, 1].max() + e["r"]]
    else:
        raise ValueError(k)
    return np.asarray(lo, float), np.asarray(hi, float)


def _build_elements(lay: dict) -> None:
    """Primitive elements of every part (local frames, mm), canals and facet joints."""
    p = lay["params"]
    n = 5
    W, D, H = (_arr(p["body"][k], n) for k in ("width_mm", "depth_mm", "height_mm"))
    wedge = _arr(p["body"]["wedge_deg"], n)
    bp = p["body"]
    ca = p["canal"]
    c_ap, c_w, c_tri = _arr(ca["ap_mm"], n), _arr(ca["width_mm"], n), _arr(ca["triangularity"], n)
    pe = p["pedicle"]
    pl, pw, ph = _arr(pe["length_mm"], n), _arr(pe["width_mm"], n), _arr(pe["height_mm"], n)
    la = p["lamina"]
    lt, lslope, ldrop = float(la["thickness_mm"]), math.radians(float(la["slope_deg"])), float(la["drop_mm"])
    sp = p["spinous"]
    fa = p["facet"]
    fx, fang = _arr(fa["x_mm"], 6), np.radians(_arr(fa["angle_deg"], 6))
    tp = p["transverse"]
    sac = p["sacrum"]
    q = dict(n=n, W=W, D=D, H=H, wedge=wedge, bp=bp, ca=ca, c_ap=c_ap, c_w=c_w, c_tri=c_tri, pe=pe,
             pl=pl, pw=pw, ph=ph, la=la, lt=lt, lslope=lslope, ldrop=ldrop, sp=sp, fa=fa, fx=fx,
             fang=fang, tp=tp, sac=sac)
    elements: list[list[dict]] = [[] for _ in range(6)]
    canals: list[dict] = []
    spinous: list[dict] = []
    info: list[dict] = []
    for i in range(n):
        _lumbar_elements(i, q, elements, canals, spinous, info)
    _sacrum_elements(q, elements, canals, spinous, info)
    joints = _facet_joints(lay, q, elements, info)
    lay.update({"elements": elements, "canals": canals, "spinous": spinous, "info": info, "joints": joints})


def _lumbar_elements(i: int, q: dict, elements: list, canals: list, spinous: list, info: list) -> None:
    """Level ``i`` (L1-L5): body, canal, pedicles, laminae, transverse and spinous processes."""
    n, W, D, H, wedge, bp, ca, c_ap, c_w, c_tri, pl, pw, ph, la, lt, lslope, ldrop, sp, tp = (q[k] for k in ('n', 'W', 'D', 'H', 'wedge', 'bp', 'ca', 'c_ap', 'c_w', 'c_tri', 'pl', 'pw', 'ph', 'la', 'lt', 'lslope', 'ldrop', 'sp', 'tp'))
    a, b, h = W[i] / 2.0, D[i] / 2.0, H[i] / 2.0
    elements[i].append({"kind": "body", "frame": i, "a": a, "b": b, "zt": h, "zb": -h, "wedge": wedge[i],
                        "concavity": float(bp["posterior_concavity_mm"]), "waist": float(bp["waist_mm"]),
                        "r": float(bp["edge_radius_mm"])})
    y0, y1 = b, b + c_ap[i]
    canals.append({"half_width": c_w[i] / 2.0, "y0": y0, "y1": y1, "tri": float(c_tri[i]),
                   "blend": float(ca["edge_blend_mm"])})
    xp = c_w[i] / 2.0 + pw[i] / 2.0 - 1.0
    zp = h - ph[i] / 2.0 - 1.0
    yp1 = b + pl[i]
    z_top = zp + ph[i] / 2.0 - float(la.get("top_below_pedicle_mm", 0.0))  # lamina upper edge
    z_bot = -h - ldrop  # lamina lower edge
    z_piv = 0.5 * z_top
    for s in (1.0, -1.0):
        elements[i].append({"kind": "ellcyl_y", "frame": i, "x0": s * xp, "z0": zp, "ax": pw[i] / 2.0,
                            "az": ph[i] / 2.0, "y0": b - 5.0, "y1": yp1, "r": 1.5})
        # lamina: from the pedicle's posterior end to just across the midline, behind the canal
        p0 = np.array([s * xp, yp1 - 2.0])
        p1 = np.array([-s * 1.5, y1 + lt / 2.0])
        u = np.append((p1 - p0) / np.linalg.norm(p1 - p0), 0.0)
        v = np.array([-u[1], u[0], 0.0])  # thickness axis, pointing posterior
        if v[1] < 0:
            v = -v
        zc = 0.5 * (z_top + z_bot)
        # tilt about u: lower edge posterior; pivot at z_piv (lamina inner face = canal back there)
        w = np.array([0.0, 0.0, 1.0])
        vt = math.cos(lslope) * v + math.sin(lslope) * w
        wt = -math.sin(lslope) * v + math.cos(lslope) * w
        wt = wt / np.linalg.norm(wt)
        vt = vt / np.linalg.norm(vt)
        mid = np.append(0.5 * (p0 + p1), z_piv)
        cen = mid + (zc - z_piv) / math.cos(lslope) * wt
        half = [0.5 * np.linalg.norm(p1 - p0) + 1.5, lt / 2.0, 0.5 * (z_top - z_bot) / math.cos(lslope)]
        elements[i].append({"kind": "rbox", "frame": i, "c": cen, "M": np.stack([u, vt, wt], 1),
                            "half": np.array(half), "r": 2.0})
        # transverse process
        tb = np.array([s * (xp + 1.0), b + 0.5 * pl[i], zp])
        tt = np.array([s * _arr(tp["half_span_mm"], n)[i], tb[1] + _arr(tp["posterior_offset_mm"], n)[i],
                       zp + _arr(tp["rise_mm"], n)[i]])
        elements[i].append(_cone(tb, tt, _arr(tp["base_radius_mm"], n)[i], _arr(tp["tip_radius_mm"], n)[i],
                                 float(tp["flatten"]), i))
    # spinous process: profile in (y, z); the lower tip corner is solved in _solve_spinous
    r = float(sp["edge_radius_mm"])
    yb = y1 + 1.0
    yt = b + _arr(sp["body_to_tip_mm"], n)[i]
    zt0 = _arr(sp["top_base_z_mm"], n)[i]
    zt1 = zt0 - (yt - yb) * math.tan(math.radians(_arr(sp["top_angle_deg"], n)[i]))
    lam_back = y1 + lt + (z_piv - z_bot) * math.tan(lslope)  # lamina's lower posterior edge
    spinous.append({"kind": "spinous", "frame": i, "y_base": yb, "y_tip": yt - r, "r": r,
                    "top": (zt0 - r, zt1 - r), "bot_base": z_bot + r + 1.0,
                    "bot_slope": math.tan(math.radians(_arr(sp["bottom_angle_deg"], n)[i])),
                    "half_base": float(sp["thickness_base_mm"]) / 2.0,
                    "half_tip": float(sp["thickness_tip_mm"]) / 2.0,
                    "y_meas": lam_back + float(sp["gap_beyond_lamina_mm"])})
    info.append({"xp": xp, "zp": zp, "z_top": z_top, "z_bot": z_bot, "y_canal_back": y1, "b": b})


def _sacrum_elements(q: dict, elements: list, canals: list, spinous: list, info: list) -> None:
    """S1: body, canal, pedicles, alae, lateral masses, fused laminae and the median crest."""
    bp, ca, lt, sp, sac = (q[k] for k in ('bp', 'ca', 'lt', 'sp', 'sac'))
    i = 5
    a, b, h = float(sac["width_mm"]) / 2.0, float(sac["depth_mm"]) / 2.0, float(sac["height_mm"]) / 2.0
    zc_ = float(sac["cut_z_mm"])
    elements[i].append({"kind": "body", "frame": i, "a": a, "b": b, "zt": h, "zb": zc_ - 6.0, "wedge": 0.0,
                        "concavity": float(bp["posterior_concavity_mm"]), "waist": 0.0,
                        "r": float(bp["edge_radius_mm"])})
    y0, y1 = b, b + float(sac["canal_ap_mm"])
    cw = float(sac["canal_width_mm"])
    canals.append({"half_width": cw / 2.0, "y0": y0, "y1": y1, "tri": float(sac["canal_triangularity"]),
                   "blend": float(ca["edge_blend_mm"])})
    spw, sph, spl = (float(sac[k]) for k in ("pedicle_width_mm", "pedicle_height_mm", "pedicle_length_mm"))
    xp = cw / 2.0 + spw / 2.0 - 1.0
    zp = h - sph / 2.0 - 1.0
    ztl = float(sac["lamina_top_z_mm"])
    ay0, ay1 = (float(v) for v in sac["ala_depth_mm"])
    for s in (1.0, -1.0):
        elements[i].append({"kind": "ellcyl_y", "frame": i, "x0": s * xp, "z0": zp, "ax": spw / 2.0,
                            "az": sph / 2.0, "y0": b - 5.0, "y1": b + spl, "r": 1.5})
        # ala: lateral wing, upper surface sloping down laterally
        span = float(sac["ala_span_mm"])
        ax0 = a - 8.0
        hx = 0.5 * (span - ax0)
        M = _rot_y(-s * math.radians(12.0))
        top = float(sac["ala_top_z_mm"])
        hz = 0.5 * (top - (zc_ - 8.0))
        elements[i].append({"kind": "rbox", "frame": i, "c": np.array([s * (ax0 + hx), 0.5 * (ay0 + ay1), top - hz]),
                            "M": M, "half": np.array([hx, 0.5 * (ay1 - ay0), hz]), "r": 7.0})
        # lateral mass: joins ala, pedicle and the posterior wall
        lx0, lx1 = xp - 4.0, xp + 14.0
        elements[i].append({"kind": "rbox", "frame": i, "c": np.array([s * 0.5 * (lx0 + lx1), 0.5 * (b + y1 + 6.0), 0.5 * (ztl + zc_ - 8.0)]),
                            "M": np.eye(3), "half": np.array([0.5 * (lx1 - lx0), 0.5 * (y1 + 6.0 - b), 0.5 * (ztl - zc_ + 8.0)]),
                            "r": 6.0})
        # fused laminae: posterior wall of the sacral canal
        p0 = np.array([s * xp, b + spl - 1.0])
        p1 = np.array([-s * 1.5, y1 + lt / 2.0])
        u = np.append((p1 - p0) / np.linalg.norm(p1 - p0), 0.0)
        v = np.array([-u[1], u[0], 0.0])
        if v[1] < 0:
            v = -v
        zc = 0.5 * (ztl + zc_ - 8.0)
        elements[i].append({"kind": "rbox", "frame": i, "c": np.append(0.5 * (p0 + p1), zc),
                            "M": np.stack([u, v, np.array([0.0, 0.0, 1.0])], 1),
                            "half": np.array([0.5 * np.linalg.norm(p1 - p0) + 1.5, lt / 2.0, 0.5 * (ztl - zc_ + 8.0)]),
                            "r": 2.0})
    r = float(sp["edge_radius_mm"])
    yb = y1 + 1.0
    yt = float(sac["crest_tip_y_mm"])
    ct0, ct1 = (float(v) for v in sac["crest_top_z_mm"])
    zb = zc_ - 8.0
    spinous.append({"kind": "spinous", "frame": i, "y_base": yb, "y_tip": yt - r, "r": r,
                    "poly": np.array([[yb, ct0 - r], [yt - r, ct1 - r], [yt - r, zb + r], [yb, zb + r]]),
                    "top": (ct0 - r, ct1 - r), "half_base": float(sac["crest_thickness_mm"]) / 2.0,
                    "half_tip": float(sac["crest_thickness_mm"]) / 2.0,
                    "y_meas": y1 + lt + float(sp["gap_beyond_lamina_mm"])})
    info.append({"xp": xp, "zp": zp, "z_top": ztl, "z_bot": zc_, "y_canal_back": y1, "b": b, "cut": zc_})


def _facet_joints(lay: dict, q: dict, elements: list, info: list) -> list[dict]:
    """Facet joint k between level k-1 (inferior process) and k (superior process)."""
    fa, fx, fang = (q[k] for k in ('fa', 'fx', 'fang'))
    g_ov = float(fa["overlap_mm"])
    hh = float(fa["half_height_mm"])
    L = float(fa["length_mm"])
    ts, ti = float(fa["superior_thickness_mm"]), float(fa["inferior_thickness_mm"])
    joints = []
    for k in range(6):
        lo = k  # level owning the superior articular process (frame of the joint)
        inf_ = info[lo]
        fy = inf_["y_canal_back"] + float(fa["y_from_canal_back_mm"])
        fz = lay["H"][lo] / 2.0 + float(fa["z_above_endplate_mm"])
        disc_above = lay["disc"][k - 1] if k > 0 else lay["disc"][0]
        # joint axes: the lower level's axes turned half-way toward the upper level's
        half = np.eye(3)
        if k > 0:
            from scipy.spatial.transform import Rotation

            rel = lay["R"][lo].T @ lay["R"][k - 1]
            half = Rotation.from_rotvec(0.5 * Rotation.from_matrix(rel).as_rotvec()).as_matrix()
        for s in (1.0, -1.0):
            ph_ = fang[k]
            uu = np.array([-s * math.cos(ph_), math.sin(ph_), 0.0])  # joint normal: SAP -> IAP
            vv = np.array([s * math.sin(ph_), math.cos(ph_), 0.0])
            ww = np.array([0.0, 0.0, 1.0])
            M = half @ np.stack([uu, vv, ww], 1)
            cj = np.array([s * fx[k], fy, fz])
            # superior articular process of the lower level: from the pedicle up to the joint top
            z_lo = inf_["zp"] - fz
            sap_c = cj + M @ np.array([0.5 * (g_ov - ts), 0.0, 0.5 * (hh + z_lo)])
            elements[lo].append({"kind": "rbox", "frame": lo, "c": sap_c, "M": M,
                                 "half": np.array([0.5 * (ts + g_ov), L / 2.0, 0.5 * (hh - z_lo)]), "r": 3.0})
            # its root: a bar from the pedicle's posterior end into the process
            root_a = np.array([s * inf_["xp"], inf_["b"] + 4.0, inf_["zp"]])
            root_b = cj + M @ np.array([-0.5 * ts, 0.0, -0.3 * hh])
            elements[lo].append(_cone(root_a, root_b, 4.5, 3.5, 1.0, lo))
            if k > 0:  # inferior articular process of the upper level (numbers in the lower frame)
                z_hi = disc_above + 8.0
                iap_c = cj + M @ np.array([0.5 * (ti - g_ov), 0.0, 0.5 * (z_hi - hh)])
                elements[k - 1].append({"kind": "rbox", "frame": lo, "c": iap_c, "M": M,
                                        "half": np.array([0.5 * (ti + g_ov), L / 2.0 - 1.0, 0.5 * (z_hi + hh)]),
                                        "r": 3.0})
            joints.append({"joint": k, "side": s, "centre": cj, "frame": lo})
    return joints


def _cone(a: np.ndarray, b: np.ndarray, r1: float, r2: float, flatten: float, frame: int) -> dict:
    """A round cone from ``a`` to ``b`` flattened along its horizontal normal (mm)."""
    e = b - a
    length = float(np.linalg.norm(e))
    e = e / length
    v = np.cross([0.0, 0.0, 1.0], e)
    v = v / np.linalg.norm(v) if np.linalg.norm(v) > 1e-6 else np.array([0.0, 1.0, 0.0])
    w = np.cross(e, v)
    return {"kind": "cone", "frame": frame, "a": np.asarray(a, float), "M": np.stack([e, v, w], 1),
            "length": length, "r1": float(r1), "r2": float(r2), "flatten": float(flatten)}


def _spinous_poly(sp: dict, z_bot_tip: float) -> np.ndarray:
    """Core profile (y, z): upper edge fixed, lower edge through the tip corner at its slope."""
    zb0 = min(z_bot_tip + (sp["y_tip"] - sp["y_base"]) * sp["bot_slope"], sp["top"][0] - 2.0)
    zb0 = max(zb0, sp["bot_base"])
    return np.array([[sp["y_base"], sp["top"][0]], [sp["y_tip"], sp["top"][1]],
                     [sp["y_tip"], z_bot_tip], [sp["y_base"], zb0]])


def _outline_world(lay: dict, i: int, poly: np.ndarray, y_min: float = -np.inf, edges=None,
                   n_per_edge: int = 120) -> np.ndarray:
    """Mid-sagittal outline of a spinous core polygon (local y >= ``y_min``) in the mri frame."""
    t = np.linspace(0.0, 1.0, n_per_edge, endpoint=False)[:, None]
    edges = range(len(poly)) if edges is None else edges
    pts = np.vstack([poly[j] + t * (poly[(j + 1) % len(poly)] - poly[j]) for j in edges])
    pts = pts[pts[:, 0] >= y_min]
    q = np.column_stack([np.zeros(len(pts)), pts])
    R, c = _frame_of(lay, i)
    return q @ R.T + c


def _min_dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).min()))


def _solve_spinous(lay: dict) -> None:
    """Place each lumbar spinous process' lower edge so the gap below it is as requested.

    The gap is the least mid-sagittal distance between the rounded profiles of adjacent
    spinous processes (the lower one: the S1 crest for L5/S1), posterior of the laminae.
    """
    from scipy.optimize import brentq

    p = lay["params"]
    gaps = _arr(p["interspinous_gap_mm"], 5)
    hmin = float(p["spinous"].get("min_height_mm", 8.0))
    heights, achieved = [], []
    for i in range(5):
        sp, below = lay["spinous"][i], lay["spinous"][i + 1]
        r, rb = sp["r"], below["r"]
        # the lower process' upper edge (first edge), posterior of its laminae
        lower = _outline_world(lay, i + 1, below["poly"] if i == 4 else _spinous_poly(below, below["top"][1] - 30.0),
                               below["y_meas"], edges=[0])

        def gap(zb: float, sp=sp, lower=lower, r=r, rb=rb, i=i) -> float:
            up = _outline_world(lay, i, _spinous_poly(sp, zb), sp["y_meas"])
            return _min_dist(up, lower) - r - rb

        z_hi = sp["top"][1] - (hmin - 2 * r)
        z_lo = sp["top"][1] - 45.0
        g_hi, g_lo = gap(z_hi), gap(z_lo)
        target = gaps[i]
        if g_hi < target:
            warnings.warn(f"kyoto: {LEVELS[i]}/{LEVELS[i + 1]} gap {target:.1f} mm not reachable "
                          f"(at most {g_hi:.1f} mm with a {hmin:.0f} mm spinous tip)", stacklevel=3)
            zb = z_hi
        elif g_lo > target:
            zb = z_lo
        else:
            zb = brentq(lambda z, target=target: gap(z) - target, z_lo, z_hi, xtol=1e-3)
        sp["poly"] = _spinous_poly(sp, zb)
        heights.append(sp["top"][1] - zb + 2 * r)
        achieved.append(gap(zb))
    lay["spinous_height_mm"] = np.array(heights)
    lay["gap_design_mm"] = np.array(achieved)
    for i, sp in enumerate(lay["spinous"]):
        lay["elements"][i].append(sp)


# --------------------------------------------------------------------------------- evaluation
def _groups(q: np.ndarray, g: int) -> tuple[np.ndarray, float]:
    """Centres and radius of consecutive groups of ``g`` points (culling is done per group)."""
    if g == 1:
        return q, 0.0
    qg = q.reshape(-1, g, 3)
    c = qg.mean(axis=1)
    # groups are congruent (rigidly moved grid blocks): the first one gives the radius
    return c, float(np.sqrt(((qg[0] - c[0]) ** 2).sum(-1)).max()) + 1e-3


def _select(cen: np.ndarray, lo: np.ndarray, hi: np.ndarray, g: int) -> np.ndarray:
    """Indices of the points whose group centre lies in the box [lo, hi]."""
    lo, hi = lo.astype(cen.dtype), hi.astype(cen.dtype)
    m = ((cen[:, 0] > lo[0]) & (cen[:, 0] < hi[0]) & (cen[:, 1] > lo[1]) & (cen[:, 1] < hi[1])
         & (cen[:, 2] > lo[2]) & (cen[:, 2] < hi[2]))
    gi = np.flatnonzero(m)
    if g == 1:
        return gi
    return (gi[:, None] * g + np.arange(g)[None, :]).ravel()


def _raw_sdf(lay: dict, i: int, q: np.ndarray, g: int = 1) -> np.ndarray:
    """Signed distance (mm, < 0 inside) of part ``i`` before carving, at its local points ``q``.

    ``q`` may be made of consecutive groups of ``g`` nearby points; elements are then culled per
    group. Each element is evaluated only near its box; elsewhere ``far`` stands for it, a lower
    bound of its distance, which leaves the field exact wherever it is below ``far - k``.
    """
    k = float(lay["params"]["mesh"]["blend_mm"])
    far = _band(lay) + 1.25 * k + 1.0
    cen, rad = _groups(q, g)
    cens = {i: cen}
    d = np.full(len(q), far, q.dtype)
    for e in lay["elements"][i]:
        f = e["frame"]
        if f not in cens:
            cens[f] = _to_frame(lay, i, f, cen)
        if "_box" not in e:
            e["_box"] = _element_box(e)
        lo, hi = e["_box"]
        sel = _select(cens[f], lo - far - rad, hi + far + rad, g)
        if len(sel):
            qf = q[sel] if f == i else _to_frame(lay, i, f, q[sel])
            d[sel] = _smin(d[sel], _eval_element(e, qf), k)
    c = lay["canals"][i]
    lo = np.array([-c["half_width"], c["y0"], -np.inf])
    hi = np.array([c["half_width"], c["y1"], np.inf])
    sel = _select(cen, lo - far - rad, hi + far + rad, g)
    if len(sel):
        d[sel] = _smax(d[sel], -_canal_sdf(c, q[sel]), c["blend"])
    if i == 5:
        d = _smax(d, lay["info"][5]["cut"] - q[:, 2], 1.0)
    return d


def _sdf(lay: dict, i: int, q: np.ndarray, g: int = 1) -> np.ndarray:
    """Final signed distance of part ``i``: carved ``facet.gap_mm`` clear of the part above."""
    d = _raw_sdf(lay, i, q, g)
    if i == 0:
        return d
    gap = float(lay["params"]["facet"]["gap_mm"])
    lo, hi = lay["bbox"][i - 1]
    cen, rad = _groups(q, g)
    cu = _to_frame(lay, i, i - 1, cen)
    dmin = d.reshape(-1, g).min(axis=1)
    m = (dmin < gap + _band(lay) + 2.0) & np.all((cu > lo - gap - 2.0 - rad) & (cu < hi + gap + 2.0 + rad), axis=1)
    gi = np.flatnonzero(m)
    sel = gi if g == 1 else (gi[:, None] * g + np.arange(g)[None, :]).ravel()
    if len(sel):
        d[sel] = np.maximum(d[sel], gap - _raw_sdf(lay, i - 1, _to_frame(lay, i, i - 1, q[sel]), g))
    return d


def _band(lay: dict) -> float:
    """Narrow-band half width (mm): a marching-cubes cell with a sign change has all its corners
    in blocks whose centres are within 4.33 voxels of the surface (with margin for Lipschitz
    constants up to 1.2)."""
    return max(_BAND_MM, 5.2 * float(lay["params"]["mesh"]["voxel_mm"]) + 0.2)


def _local_bbox(lay: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Generous local bounding box of part ``i`` (mm)."""
    p = lay["params"]
    if i < 5:
        span = _arr(p["transverse"]["half_span_mm"], 5)[i] + 12.0
        b = _arr(p["body"]["depth_mm"], 5)[i] / 2.0
        tip = b + _arr(p["spinous"]["body_to_tip_mm"], 5)[i]
        h = lay["H"][i] / 2.0
        return np.array([-span, -b - 6.0, -h - 48.0]), np.array([span, tip + 6.0, h + 36.0])
    s = p["sacrum"]
    return (np.array([-s["ala_span_mm"] - 10.0, -s["depth_mm"] / 2.0 - 14.0, s["cut_z_mm"] - 6.0]),
            np.array([s["ala_span_mm"] + 10.0, s["crest_tip_y_mm"] + 8.0, s["height_mm"] / 2.0 + 36.0]))


def _mesh_part(lay: dict, i: int) -> trimesh.Trimesh:
    """Narrow-band sampled marching cubes of part ``i``; vertices returned in the mri frame.

    The field is sampled at block centres (``_BLOCK`` voxels apart) first; only blocks within
    the narrow band (:func:`_band`) are sampled at the full ``mesh.voxel_mm`` resolution.
    """
    from skimage.measure import marching_cubes

    h = float(lay["params"]["mesh"]["voxel_mm"])
    B = _BLOCK
    hc = h * B
    lo, hi = lay["bbox"][i]
    lo, hi = lo - _band(lay) - 2 * hc, hi + _band(lay) + 2 * hc
    nb = np.ceil((hi - lo) / hc).astype(int)
    ax = [lo[a] + hc * np.arange(nb[a]) + 0.5 * (B - 1) * h for a in range(3)]
    C = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    dc = _sdf(lay, i, C).reshape(nb)
    band = _band(lay)
    flag = np.abs(dc) < band
    if not flag.any():
        raise RuntimeError(f"kyoto: part {LEVELS[i]} is empty")
    idx = np.argwhere(flag)
    b0, b1 = idx.min(0), idx.max(0) + 1
    if np.any(b0 == 0) or np.any(b1 == nb):
        raise RuntimeError(f"kyoto: part {LEVELS[i]} reaches its bounding box; enlarge _local_bbox")
    b0, b1 = b0 - 1, b1 + 1
    dc, flag = dc[b0[0]:b1[0], b0[1]:b1[1], b0[2]:b1[2]], flag[b0[0]:b1[0], b0[1]:b1[1], b0[2]:b1[2]]
    origin = lo + hc * b0
    vol = np.repeat(np.repeat(np.repeat(np.where(dc < 0, -band, band).astype(np.float32), B, 0), B, 1), B, 2)
    blk = np.argwhere(flag)
    off = np.stack(np.meshgrid(*[np.arange(B)] * 3, indexing="ij"), -1).reshape(-1, 3)
    vi = (blk[:, None, :] * B + off[None, :, :]).reshape(-1, 3)  # block-major voxel indices
    vol[vi[:, 0], vi[:, 1], vi[:, 2]] = _sdf(lay, i, (origin + h * vi).astype(np.float32), g=B ** 3)
    verts, faces, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h), allow_degenerate=False)
    q = verts + origin
    R, c = _frame_of(lay, i)
    mesh = trimesh.Trimesh(q @ R.T + c, faces[:, ::-1], process=True)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    if labels.max() > 0:  # keep the bone; report fragments the carving may have cut off
        parts = sorted(mesh.split(only_watertight=False), key=lambda m: -abs(m.volume))
        lost = sum(abs(m.volume) for m in parts[1:])
        if lost > 1.0:
            warnings.warn(f"kyoto: {LEVELS[i]}: dropped {len(parts) - 1} fragment(s), {lost:.1f} mm^3", stacklevel=2)
        mesh = parts[0]
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _simplify(mesh: trimesh.Trimesh, tol: float) -> trimesh.Trimesh:
    """Manifold-preserving simplification (surfaces move < ``tol`` mm); the input on failure."""
    if tol <= 0:
        return mesh
    import manifold3d

    try:
        m = manifold3d.Manifold(manifold3d.Mesh(np.asarray(mesh.vertices, np.float32),
                                                np.asarray(mesh.faces, np.uint32)))
        out = m.simplify(tol).to_mesh()
        s = trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], float), np.asarray(out.tri_verts), process=True)
    except Exception:  # pragma: no cover - keep the exact mesh if manifold3d refuses it
        return mesh
    if not (s.is_watertight and s.is_winding_consistent and s.volume > 0 and s.body_count == 1):
        return mesh
    return s


# ------------------------------------------------------------------------------------ public API
def kyoto_layout(params: dict | None = None, seed: int | None = None) -> dict:
    """Poses and derived dimensions of the kyoto-lp2a model, without meshing (fast).

    Parameters
    ----------
    params : parameter dict (deep-merged over ``phantoms/kyoto-lp2a.yaml``); None = the file.
    seed : variation seed; None = ``params["seed"]`` (null = nominal).

    Returns
    -------
    dict with ``levels``; ``rotation`` (6, 3, 3), ``origin`` (6, 3) and ``scale``: the local
    -> mri map of every part, ``p = origin + scale * rotation @ q`` (mm); ``canal_centre``
    (6, 3) canal centre at each part's mid-height (mri, mm); ``spinous_tip`` (6, 3) designed
    most posterior point of every spinous process / the S1 crest (mri, mm);
    ``interspinous_gap_mm`` (5,) designed least distances between adjacent spinous processes
    (L1/L2 .. L5/S1) posterior of the laminae; ``gap_from_y_mm`` (6,) the local y beyond which
    that is measured; ``spinous_height_mm`` (5,) derived cranio-caudal tip heights;
    ``segment_lordosis_deg`` / ``segment_scoliosis_deg`` (5,) relative rotations of adjacent
    parts; ``variation`` (the drawn values) and ``params`` (after variation).
    """
    lay = _resolve(params, seed)
    return _public_layout(lay)


def _public_layout(lay: dict) -> dict:
    s = float(lay["variation"]["scale"])
    R, c = lay["R"], lay["c"] * s
    canal = np.array([c[i] + s * R[i] @ np.array([0.0, 0.5 * (cn["y0"] + cn["y1"]), 0.0])
                      for i, cn in enumerate(lay["canals"])])
    tips = []
    for i, sp in enumerate(lay["spinous"]):
        w = _outline_world(lay, i, sp["poly"]) * s
        j = int(np.argmax(w[:, 1]))
        tips.append(w[j] + np.array([0.0, sp["r"] * s, 0.0]))
    return {"levels": list(LEVELS), "rotation": R.copy(), "origin": c, "canal_centre": canal,
            "spinous_tip": np.array(tips), "interspinous_gap_mm": lay["gap_design_mm"] * s,
            "spinous_height_mm": lay["spinous_height_mm"] * s, "scale": s,
            "gap_from_y_mm": np.array([sp["y_meas"] for sp in lay["spinous"]]),
            "segment_lordosis_deg": lay["seg_lordosis_deg"], "segment_scoliosis_deg": lay["seg_scoliosis_deg"],
            "variation": lay["variation"], "params": lay["params"]}


def kyoto_canal_centreline(params: dict | None = None, seed: int | None = None) -> np.ndarray:
    """Canal centre points, cranial to caudal (mri frame, mm).

    Returns
    -------
    (11, 3) array: the canal centre at mid-height of L1, the L1/L2 disc level, L2, ..., L5, the
    L5/S1 disc level, S1. Disc-level points are midway between the neighbouring centres.
    """
    c = kyoto_layout(params, seed)["canal_centre"]
    out = [c[0]]
    for a, b in zip(c[:-1], c[1:], strict=True):
        out += [0.5 * (a + b), b]
    return np.array(out)


def build_kyoto_bones(params: dict | None = None, seed: int | None = None) -> dict[str, trimesh.Trimesh]:
    """Build the kyoto-lp2a bones.

    Parameters
    ----------
    params : parameter dict (deep-merged over ``phantoms/kyoto-lp2a.yaml``; unknown top-level
        sections such as ``tissue`` are ignored); None = the file.
    seed : variation seed (``numpy.random.default_rng``); None = ``params["seed"]``; when both are
        None the nominal model is built exactly. The same seed gives identical meshes.

    Returns
    -------
    dict ``"L1"`` .. ``"L5"``, ``"S1"`` -> watertight, outward-oriented, single-component
    triangle meshes in the ``mri`` frame (LPS, mm). Adjacent parts are at least ``facet.gap_mm``
    apart.
    """
    lay = _resolve(params, seed)
    lay["bbox"] = [_local_bbox(lay, i) for i in range(6)]
    s = float(lay["variation"]["scale"])
    tol = float(lay["params"]["mesh"].get("simplify_tolerance_mm", 0.0))

    def one(i: int) -> trimesh.Trimesh:
        m = _mesh_part(lay, i)
        if s != 1.0:
            m.apply_scale(s)
        return _simplify(m, tol)

    for e in (e for els in lay["elements"] for e in els):
        e["_box"] = _element_box(e)
    workers = max(1, min(int(lay["params"]["mesh"].get("threads", 1)), 6))
    if workers == 1:
        meshes = [one(i) for i in range(6)]
    else:  # numpy releases the GIL in the large array operations
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            meshes = list(ex.map(one, range(6)))
    return dict(zip(LEVELS, meshes, strict=True))
