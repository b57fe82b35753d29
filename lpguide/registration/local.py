"""Per-frame local optimisation of the registration (the thesis' Algorithm 1), in the image plane.

For a dynamic frame with tracked pose ``world_T_image`` and the current ``world_T_mri``:

1. *Virtual probe*: cut the MRI bone model along the image plane: for every scan line (image
   column) cast a ray down the beam from the transducer face and keep the first bone hit, giving
   the MRI's bone surface row per column (and below it the MRI slice's bone-and-shadow mask).
2. Find the bone edges in the ultrasound frame (any detector of :mod:`lpguide.imaging`).
3. Minimise the mean squared distance between the two edge sets (thesis Eq. 3.6) over the rigid
   motions of the image plane (rotation about the image normal, two translations): a 2-D ICP with
   trimmed nearest-neighbour correspondences, each step a closed-form 2-D Kabsch fit.
4. Move the MRI model by that in-plane motion:
   ``world_T_mri <- world_T_image @ D @ image_T_world @ world_T_mri``. A frame without bone edges
   (or with too few matches) leaves ``world_T_mri`` unchanged.

In-plane motion keeps the plane, so the model's cut moves rigidly with it and the rays need not be
cast again during the iterations. Coordinates inside are image-plane millimetres
``(u * su, v * sv)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import invert


@dataclass
class LocalResult:
    """Outcome of one frame's local optimisation."""

    world_T_mri: np.ndarray
    image_D: np.ndarray  # (4, 4) in-plane motion applied, image-mm frame
    msd_before_mm2: float
    msd_after_mm2: float
    n_pairs: int
    updated: bool
    reason: str = ""


def virtual_probe_rows(bone: MeshScene, mri_T_image: np.ndarray, spacing_mm: tuple[float, float],
                       image_shape: tuple[int, int], column_step: int = 1) -> np.ndarray:
    """First MRI bone surface row (fractional, px) per image column; NaN where the line misses bone.

    ``mri_T_image`` maps image-plane mm ``(u * su, v * sv, 0)`` into the mri frame.
    """
    h, w = image_shape
    su, sv = spacing_mm
    cols = np.arange(0, w, column_step)
    origins_img = np.stack([cols * su, np.zeros(len(cols)), np.zeros(len(cols))], 1)
    R, t = mri_T_image[:3, :3], mri_T_image[:3, 3]
    origins = origins_img @ R.T + t
    beam = R[:, 1] / np.linalg.norm(R[:, 1])
    dist, _ = bone.first_hit(origins, beam)
    rows = np.full(w, np.nan)
    ok = dist <= h * sv
    rows[cols[ok]] = dist[ok] / sv
    return rows


def _kabsch_2d(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (2, 2) and translation (2,) that best map ``src`` onto ``dst`` (least squares)."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, d]) @ U.T
    return R, cd - R @ cs


def refine_in_plane(us_mm: np.ndarray, mri_mm: np.ndarray, *, max_iter: int = 30,
                    max_corr_mm: float = 6.0, trim: float = 0.9,
                    min_pairs: int = 10) -> tuple[np.ndarray, float, float, int]:
    """2-D rigid motion moving the MRI edge points onto the ultrasound edge points.

    Parameters
    ----------
    us_mm, mri_mm : (N, 2), (M, 2) edge points in image-plane mm.
    max_corr_mm : largest correspondence distance considered.
    trim : fraction of the closest correspondences kept each iteration (robust to outliers).

    Returns
    -------
    D : (3, 3) homogeneous 2-D transform (mri edges -> us edges), image-plane mm.
    msd_before, msd_after : mean squared distance (mm^2) of the kept pairs, before and after.
    n_pairs : number of pairs used at the end (0: not enough overlap; D is the identity).
    """
    D = np.eye(3)
    if len(us_mm) < min_pairs or len(mri_mm) < min_pairs:
        return D, np.nan, np.nan, 0
    # a rigid D moves the MRI points; equivalently the ultrasound points move by D^-1 against a
    # tree of the MRI points built once (distances are the same)
    tree = cKDTree(mri_mm)

    def pairs(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Di = np.linalg.inv(D)
        return tree.query(us_mm @ Di[:2, :2].T + Di[:2, 2], distance_upper_bound=max_corr_mm)

    msd0 = None
    msd = np.nan
    n = 0
    for _ in range(max_iter):
        dist, idx = pairs(D)
        ok = np.isfinite(dist)
        if ok.sum() < min_pairs:
            return np.eye(3), np.nan, np.nan, 0
        keep = np.flatnonzero(ok)
        keep = keep[np.argsort(dist[keep])[: max(min_pairs, int(trim * len(keep)))]]
        msd = float(np.mean(dist[keep] ** 2))
        if msd0 is None:
            msd0 = msd
        moved = mri_mm[idx[keep]] @ D[:2, :2].T + D[:2, 2]
        R, t = _kabsch_2d(moved, us_mm[keep])
        step = np.eye(3)
        step[:2, :2], step[:2, 2] = R, t
        D = step @ D
        n = len(keep)
        if np.hypot(*t) < 1e-3 and abs(np.arctan2(R[1, 0], R[0, 0])) < 1e-5:  # 1 um, 0.6 mdeg
            break
    dist, _ = pairs(D)
    ok = np.isfinite(dist)
    d = np.sort(dist[ok])[: max(min_pairs, int(trim * ok.sum()))]
    return D, float(msd0), float(np.mean(d**2)) if len(d) else msd, n


def local_update(world_T_mri: np.ndarray, world_T_image: np.ndarray, us_uv_px: np.ndarray,
                 bone: MeshScene, spacing_mm: tuple[float, float], image_shape: tuple[int, int],
                 *, max_step_mm: float = 10.0, max_step_deg: float = 10.0, **kw) -> LocalResult:
    """One frame of Algorithm 1: refine ``world_T_mri`` in the image plane from the frame's edges."""
    su, sv = spacing_mm
    if len(us_uv_px) == 0:
        return LocalResult(world_T_mri, np.eye(4), np.nan, np.nan, 0, False, "no bone edges")
    mri_T_image = invert(world_T_mri) @ world_T_image
    rows = virtual_probe_rows(bone, mri_T_image, spacing_mm, image_shape)
    cols = np.flatnonzero(np.isfinite(rows))
    if len(cols) == 0:
        return LocalResult(world_T_mri, np.eye(4), np.nan, np.nan, 0, False, "no MRI bone in the plane")
    mri_mm = np.stack([cols * su, rows[cols] * sv], 1)
    us_mm = np.asarray(us_uv_px, float) * [su, sv]
    D2, msd0, msd1, n = refine_in_plane(us_mm, mri_mm, **kw)
    if n == 0:
        return LocalResult(world_T_mri, np.eye(4), msd0, msd1, 0, False, "too few edge matches")
    step_mm = float(np.hypot(*D2[:2, 2]))
    step_deg = float(np.degrees(abs(np.arctan2(D2[1, 0], D2[0, 0]))))
    if step_mm > max_step_mm or step_deg > max_step_deg:
        return LocalResult(world_T_mri, np.eye(4), msd0, msd1, n, False,
                           f"step too large ({step_mm:.1f} mm, {step_deg:.1f} deg)")
    D = np.eye(4)
    D[:2, :2], D[:2, 3] = D2[:2, :2], D2[:2, 2]
    new = world_T_image @ D @ invert(world_T_image) @ world_T_mri
    return LocalResult(new, D, msd0, msd1, n, True)


def shadow_mask_from_rows(rows: np.ndarray, height: int) -> np.ndarray:
    """(H, W) bool: in each column, the pixels at and below the bone surface row (none where NaN)."""
    v = np.arange(height)[:, None]
    r = np.where(np.isfinite(rows), rows, np.inf)[None, :]
    return v >= np.floor(r)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


# -----------------------------------------------------------------------------------------------
# 6 degrees of freedom from a window of recent frames, fused with the registration (a filter)


@dataclass
class Local6DofConfig:
    """Settings of :class:`Local6DofTracker` (mm, deg, s).

    The defaults model a patient lying still on the table: the registration is trusted to about
    ``prior_sigma_mm`` / ``prior_sigma_deg``; the patient may creep by a random walk of
    ``process_mm_per_sqrt_s`` / ``process_deg_per_sqrt_s`` (about 0.8 mm and 0.15 deg a minute);
    each bone edge point is good to ``sigma_point_mm`` along the surface normal (edge error,
    segmentation, and the elevation slice's smear together); and every point of a frame shares
    that frame's tracking error, ``pose_sigma_mm`` / ``pose_sigma_deg`` (the marker noise
    levered out to the image), which bounds what a frame can tell however many points it has.
    """

    window_frames: int = 4
    sigma_point_mm: float = 1.0
    pose_sigma_mm: float = 0.5
    pose_sigma_deg: float = 0.3
    prior_sigma_mm: float = 0.5
    prior_sigma_deg: float = 0.5
    process_mm_per_sqrt_s: float = 0.1
    process_deg_per_sqrt_s: float = 0.02
    max_corr_mm: float = 5.0
    huber_mm: float = 1.0
    iterations: int = 8
    column_step: int = 4
    gate_chi2: float = 22.46  # chi-square, 6 dof, p = 0.999
    lost_after_rejections: int = 3


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _motion_about(delta: np.ndarray, pivot_world: np.ndarray) -> np.ndarray:
    """4x4 world motion ``x -> R(omega) (x - c) + c + t`` for ``delta = (omega rad, t mm)``."""
    w, t = delta[:3], delta[3:]
    th = float(np.linalg.norm(w))
    K = _skew(w / th) if th > 0 else np.zeros((3, 3))
    R = np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * K @ K
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = pivot_world - R @ pivot_world + t
    return M


class Local6DofTracker:
    """Per-frame refinement of ``world_T_mri`` in all six degrees of freedom.

    Beyond the thesis' Algorithm 1 (in the image plane only), the bone edge points of the last
    ``window_frames`` frames, each placed in ``world`` through its own tracked pose, are matched
    to the MRI bone surface in 3-D (point-to-plane, Huber-weighted, nearest surface point within
    ``max_corr_mm``); frames at different positions along the spine see differently oriented
    surfaces, which constrains the out-of-plane motion a single plane cannot. The fit is a
    maximum a posteriori estimate: the current estimate is a Gaussian prior (covariance ``P``,
    grown between frames by the random-walk motion model), the points are measurements; the
    posterior covariance becomes the next prior. Directions the points do not constrain stay at
    the prior instead of wandering, and a noisy frame moves the estimate only as much as its
    information warrants. The window's points give a data-only estimate with covariance
    ``window * H_data^-1 + pose covariance``: a point is used in ``window_frames`` fits, so each
    use carries 1/window of its information, and the frames' common tracking errors average over
    the window but are counted once per fit for the same reason.

    An update whose change from the prior has a Mahalanobis norm above ``gate_chi2`` is rejected
    (a jump: wrong edges, or a motion far beyond the model) and its frame's points leave the
    window; after ``lost_after_rejections``
    rejections in a row the tracker reports itself ``lost`` so that guidance is withheld.

    Parameters are in the mri frame: ``surface_points_mri`` (N, 3) and unit
    ``surface_normals_mri`` (N, 3) sample the MRI bone surface; ``pivot_mri`` is the point the
    rotations turn about (the interspinous targets' centroid: rotation and translation then
    decouple where it matters). The prior of the registration is ``prior_sigma_*``, or, given
    ``registration_frames`` (the sweep's frame count), the pose error averaged over the sweep
    (``pose_sigma_* / sqrt(n)``, at least 0.1 mm and 0.05 deg).
    """

    def __init__(self, world_T_mri: np.ndarray, surface_points_mri: np.ndarray,
                 surface_normals_mri: np.ndarray, pivot_mri: np.ndarray,
                 config: Local6DofConfig | None = None, registration_frames: int | None = None):
        self.cfg = config or Local6DofConfig()
        self.T = np.asarray(world_T_mri, float).copy()
        self.q_mri = np.asarray(surface_points_mri, float)
        self.n_mri = np.asarray(surface_normals_mri, float)
        self.tree = cKDTree(self.q_mri)
        self.pivot_world = (self.T @ np.append(np.asarray(pivot_mri, float), 1.0))[:3]
        c = self.cfg
        sd_deg, sd_mm = c.prior_sigma_deg, c.prior_sigma_mm
        if registration_frames:
            # a sweep of n frames averages n independent tracking errors
            k = np.sqrt(float(registration_frames))
            sd_deg, sd_mm = max(c.pose_sigma_deg / k, 0.05), max(c.pose_sigma_mm / k, 0.1)
        self.P = np.diag([np.radians(sd_deg) ** 2] * 3 + [sd_mm**2] * 3)
        self.window: list[np.ndarray] = []
        self.t_last: float | None = None
        self.rejections = 0

    @property
    def lost(self) -> bool:
        """True after ``lost_after_rejections`` rejected updates in a row."""
        return self.rejections >= self.cfg.lost_after_rejections

    def _predict(self, t_s: float) -> None:
        c = self.cfg
        dt = 0.0 if self.t_last is None else max(0.0, t_s - self.t_last)
        self.t_last = t_s
        q = np.array([np.radians(c.process_deg_per_sqrt_s) ** 2] * 3 + [c.process_mm_per_sqrt_s**2] * 3)
        self.P = self.P + np.diag(q) * dt

    def update(self, t_s: float, world_T_image: np.ndarray, us_uv_px: np.ndarray,
               spacing_mm: tuple[float, float]) -> LocalResult:
        """Fuse one frame's bone edges (pixels ``(u, v)``) taken at time ``t_s`` (s)."""
        c = self.cfg
        self._predict(t_s)
        uv = np.asarray(us_uv_px, float).reshape(-1, 2)
        if len(uv) == 0:
            return LocalResult(self.T, np.eye(4), np.nan, np.nan, 0, False, "no bone edges")
        uv = uv[:: max(1, c.column_step)]
        su, sv = spacing_mm
        img = np.stack([uv[:, 0] * su, uv[:, 1] * sv, np.zeros(len(uv)), np.ones(len(uv))], 1)
        self.window = ([*self.window, (img @ np.asarray(world_T_image, float).T)[:, :3]]
                       [-c.window_frames:])
        p = np.vstack(self.window)
        K = len(self.window)
        var = c.sigma_point_mm**2
        C_pose = np.diag([np.radians(c.pose_sigma_deg) ** 2] * 3 + [c.pose_sigma_mm**2] * 3)
        P_inv = np.linalg.inv(self.P)
        total = np.zeros(6)
        T = self.T
        H = P_inv
        msd0 = msd = np.nan
        n_used = 0
        for _ in range(c.iterations):
            Ti = invert(T)
            x_mri = p @ Ti[:3, :3].T + Ti[:3, 3]
            d, idx = self.tree.query(x_mri, distance_upper_bound=c.max_corr_mm)
            ok = np.isfinite(d)
            n_used = int(ok.sum())
            if n_used < 10:
                return LocalResult(self.T, np.eye(4), msd0, msd, n_used, False, "too few edge matches")
            R = T[:3, :3]
            q = self.q_mri[idx[ok]] @ R.T + T[:3, 3]
            n = self.n_mri[idx[ok]] @ R.T
            r = np.einsum("ij,ij->i", n, p[ok] - q)
            msd = float(np.mean(r**2))
            if np.isnan(msd0):
                msd0 = msd
            J = np.hstack([np.cross(q - self.pivot_world, n), n])
            a = np.abs(r)
            w = np.where(a <= c.huber_mm, 1.0, c.huber_mm / np.maximum(a, 1e-12))
            Jw = J * (w / var)[:, None]
            H_data = Jw.T @ J + 1e-9 * np.eye(6)
            delta_data = np.linalg.solve(H_data, Jw.T @ r)  # the points' own answer from here
            # its covariance: reuse over the window, plus the tracking error common to a frame;
            # poorly constrained directions get a huge variance and so no weight
            H_eff = np.linalg.inv(K * np.linalg.inv(H_data) + C_pose)
            H = P_inv + H_eff
            step = np.linalg.solve(H, H_eff @ delta_data - P_inv @ total)
            total = total + step
            T = _motion_about(step, self.pivot_world) @ T
            if np.linalg.norm(step[3:]) < 1e-3 and np.linalg.norm(step[:3]) < 1e-5:  # 1 um, 0.6 mdeg
                break
        maha = float(total @ P_inv @ total)
        D = T @ invert(self.T)
        if maha > c.gate_chi2:
            self.rejections += 1
            self.window.pop()  # an outlier frame: its points do not join later fits
            return LocalResult(self.T, np.eye(4), msd0, msd, n_used, False,
                               f"update rejected (Mahalanobis {maha:.0f} > {c.gate_chi2:.0f})")
        self.rejections = 0
        self.T = T
        self.P = np.linalg.inv(H)
        return LocalResult(self.T, D, msd0, msd, n_used, True)
