"""The 6-DoF filter of the dynamic phase: ``world_T_mri`` kept over a window of frames (a MAP
estimate with a random-walk motion model), beyond the thesis' in-plane Algorithm 1."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from lpguide.config import Local6DofConfig
from lpguide.geometry.transforms import invert
from lpguide.registration.in_plane import LocalResult
from lpguide.registration.kernels import gauss_newton_step

# -----------------------------------------------------------------------------------------------
# 6 degrees of freedom from a window of recent frames, fused with the registration (a filter)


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
    (``pose_sigma_* / sqrt(n)``, at least 0.1 mm and 0.05 deg). ``t_registration_s``, the time
    the registration holds for (its sweep's mean frame time), starts the motion model's clock, so
    that the patient's motion between the sweep and the first dynamic frame is allowed for.
    ``prior_extra`` (6, 6) is added to that prior and ``process_rate`` (6,) raises the motion
    model's per-second variances: both as measured from the sweep
    (:func:`lpguide.registration.repeatability.split_sweep`).
    """

    def __init__(self, world_T_mri: np.ndarray, surface_points_mri: np.ndarray,
                 surface_normals_mri: np.ndarray, pivot_mri: np.ndarray,
                 config: Local6DofConfig | None = None, registration_frames: int | None = None,
                 t_registration_s: float | None = None, prior_extra: np.ndarray | None = None,
                 process_rate: np.ndarray | None = None):
        self.cfg = config or Local6DofConfig()
        self.process_rate = process_rate
        self.T = np.asarray(world_T_mri, float).copy()
        self.q_mri = np.asarray(surface_points_mri, float)
        self.n_mri = np.asarray(surface_normals_mri, float)
        self.tree = cKDTree(self.q_mri)
        self.pivot_world = (self.T @ np.append(np.asarray(pivot_mri, float), 1.0))[:3]
        self.P = self.prior_covariance(self.cfg, registration_frames)
        if prior_extra is not None:
            self.P = self.P + np.asarray(prior_extra, float)
        self.window: list[np.ndarray] = []
        self.t_last: float | None = t_registration_s
        self.rejections = 0
        # load the compiled step now, not on the first frame
        z = np.zeros((1, 3))
        gauss_newton_step(z, z, z, self.T, self.pivot_world, 1.0, 1.0, 1, np.eye(6), np.eye(6), np.zeros(6))

    @staticmethod
    def prior_covariance(c: Local6DofConfig, registration_frames: int | None = None) -> np.ndarray:
        """(6, 6) covariance of the registration (rotation rad about the pivot, translation mm):
        ``prior_sigma_*``, or with ``registration_frames`` the tracking error averaged over the
        sweep's frames (``pose_sigma_* / sqrt(n)``, at least 0.1 mm and 0.05 deg)."""
        sd_deg, sd_mm = c.prior_sigma_deg, c.prior_sigma_mm
        if registration_frames:
            # a sweep of n frames averages n independent tracking errors
            k = np.sqrt(float(registration_frames))
            sd_deg, sd_mm = max(c.pose_sigma_deg / k, 0.05), max(c.pose_sigma_mm / k, 0.1)
        return np.diag([np.radians(sd_deg) ** 2] * 3 + [sd_mm**2] * 3)

    @staticmethod
    def process_covariance(c: Local6DofConfig, dt_s: float, rate: np.ndarray | None = None) -> np.ndarray:
        """(6, 6) covariance the random-walk motion model adds over ``dt_s`` seconds; ``rate`` (6,)
        per-second variances (rad^2/s, mm^2/s) measured from the data raise it where larger."""
        q = np.array([np.radians(c.process_deg_per_sqrt_s) ** 2] * 3 + [c.process_mm_per_sqrt_s**2] * 3)
        if rate is not None:
            q = np.maximum(q, np.asarray(rate, float))
        return np.diag(q) * max(0.0, float(dt_s))

    def state(self) -> tuple:
        """A copy of what :meth:`update` changes (estimate, covariance, window, clock, rejections)."""
        return self.T.copy(), self.P.copy(), list(self.window), self.t_last, self.rejections

    def restore(self, state: tuple) -> None:
        """Go back to a :meth:`state`."""
        T, P, window, t_last, rejections = state
        self.T, self.P, self.window = T.copy(), P.copy(), list(window)
        self.t_last, self.rejections = t_last, rejections

    @property
    def lost(self) -> bool:
        """True after ``lost_after_rejections`` rejected updates in a row."""
        return self.rejections >= self.cfg.lost_after_rejections

    def _predict(self, t_s: float) -> None:
        dt = 0.0 if self.t_last is None else max(0.0, t_s - self.t_last)
        self.t_last = t_s
        self.P = self.P + self.process_covariance(self.cfg, dt, self.process_rate)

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
            step, msd, H = gauss_newton_step(np.ascontiguousarray(p[ok]), self.q_mri[idx[ok]],
                                             self.n_mri[idx[ok]], T, self.pivot_world, var, c.huber_mm,
                                             K, C_pose, P_inv, total)
            if np.isnan(msd0):
                msd0 = msd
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
