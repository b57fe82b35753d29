"""The predicted error of what a frame draws: a 95 % bound on each target's true position.

A drawn target sits at ``inv(world_T_image_tracked) @ world_T_mri_frame @ p`` in the image; it
truly is at ``inv(world_T_image_true) @ world_T_mri_true @ p``. Its error, in the image frame
(``x`` along the array, ``y`` down the beam, ``z`` out of the plane), has three independent parts,
each propagated linearly to a covariance:

1. **the estimate** ``world_T_mri``: the 6-DoF filter's covariance ``P`` of (rotation about its
   pivot, translation), in ``world`` (:class:`lpguide.registration.Local6DofTracker`; without the
   filter, the registration's prior grown by the same random-walk motion model since the
   registration: what nothing observes grows with time, so the gate knows when it is blind),
   mapped to the target by ``J = [-skew(p - pivot), I]``;
2. **this frame's tracking**: the markers' noise (per marker and axis, measured from the data's
   marker distances when it can be) through the cuff's geometry and the calibration to the point
   (the exact Jacobian of the image point with respect to the nine marker coordinates);
3. **the patient reference** (when the session has one, :mod:`lpguide.integrity.reference`): its
   markers' noise through its own geometry, which moves every point drawn in its frame
   (:func:`reference_covariance`);
4. **the probe calibration**: a fixed error of ``probetip_T_image`` (``calibration_sigma_mm`` /
   ``_deg``: the setting, else the accuracy the session's calibration states, else 0.5 mm and
   0.5 deg, about what a PLUS calibration achieves), rotating about the probe face.

When the frame's in-plane refinement ran, the target's in-plane position was re-estimated from
the frame's own edges: its in-plane block becomes ``in_plane_sigma_mm`` (the edge and
segmentation error), and only the out-of-plane part of 1-4 remains. The speed of sound is not the
scanner's 1540 m/s (``sound_speed_sigma``, relative): the image is stretched in depth, which a
rigid fit to the edges cannot take up, so each target is off in the plane by about that share of
its distance from the edges' centroid (per axis: the stretch moves it in depth, and the fit's
rotation, pulled by the stretched sloping surfaces, about as much across). Measured on the
safety matrix's sound-speed case (15 mm of fat at 1450 m/s over muscle at 1580 m/s) on the
procedural vertebrae: the targets lay 30 mm (median) below the edges' centroid and were
0.44 / 0.52 mm (median, across / in depth) off: their rms z-score per axis 1.3-1.4 without this
term, 1.0-1.1 with it at 0.01 (the default), 0.7 at 0.02. On the real-shape vertebrae the same
case reads 1.29-1.33 along the array and 0.99-1.09 in depth at 0.01 (``predicted_error_z_rms_*``
in metrics.json): the term is short along the array there. So the frame's own edges are asked
too: beside the rigid fit, a depth scale is fitted to its correspondences
(:func:`lpguide.registration.in_plane.depth_stretch`, with a jackknife standard error); the
median over the recent frames (:func:`pooled_stretch`, ``stretch_frames``: the speed is one bias
of the session, and one frame's scale is easily pulled by a shape the MRI does not share) beyond
its standard error joins the prior in quadrature. The target is not moved by it: a fat layer
adds an offset in depth as well as a stretch, and a scale about the probe face would push the
target the wrong way (measured: the error in depth doubled). How far the refinement moved the
target (its step, where the filter's estimate and the frame's edges disagree) is evidence
that one of them is wrong by about that much: ``in_plane_step_share`` of the step joins the
in-plane error as one more standard deviation per axis. (Measured on the safety matrix's shown
frames: after a step of 1-2 mm the in-plane error was 0.83 mm rms, against 0.25 mm after steps
under 0.25 mm.) The bound is the 95 %
quantile of the error's length under that Gaussian (the caller adds, out of the plane, the drift
carried on unseen, the drawn estimate's jitter and its unconfirmed move along the normal:
:meth:`lpguide.pipeline.DynamicGuidance.predicted_errors`) (:func:`quantile_norm`, from fixed normal
samples). Settings: :class:`lpguide.config.ErrorModel`.
"""

from __future__ import annotations

import numpy as np

from lpguide.calibration import centroid_frame, world_T_image
from lpguide.config import ErrorModel
from lpguide.geometry.transforms import apply, invert

__all__ = ["DEFAULT_CALIBRATION_SIGMA", "STRETCH_PLAUSIBLE", "ErrorModel", "calibration_covariance", "calibration_sigmas", "filter_covariance",
           "pooled_stretch", "predicted_bound", "predicted_covariances", "quantile_norm", "quantile_norms", "reference_covariance",
           "tracking_covariance"]

_Z = np.random.default_rng(20261215).standard_normal((4000, 3))


def quantile_norm(cov: np.ndarray, q: float = 0.95) -> float:
    """The ``q`` quantile of ``|e|`` for ``e ~ N(0, cov)`` (3-D), mm."""
    return float(quantile_norms(np.asarray(cov, float).reshape(1, 3, 3), q)[0])


def quantile_norms(covs: np.ndarray, q: float = 0.95) -> np.ndarray:
    """:func:`quantile_norm` of each of (K, 3, 3) covariances, (K,): the same samples (``_Z``)
    for all, one eigendecomposition and one quantile call for the frame's targets."""
    covs = np.asarray(covs, float).reshape(-1, 3, 3)
    if not len(covs):
        return np.zeros(0)
    w, V = np.linalg.eigh(0.5 * (covs + covs.transpose(0, 2, 1)))
    L = V * np.sqrt(np.clip(w, 0.0, None))[:, None, :]
    return np.quantile(np.stack([np.linalg.norm(_Z @ Lk.T, axis=1) for Lk in L]), q, axis=1)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


#: a frame's measured stretch beyond this (relative) is not the speed of sound: soft tissue's mean
#: speed lies within 1450-1640 m/s (Duck 1990), -6 % to +6 % of 1540; a larger fitted scale is the
#: frame's edges disagreeing with the MRI's in shape (seen on transverse frames: -50 % to +24 %)
STRETCH_PLAUSIBLE = 0.1


def pooled_stretch(stretches: np.ndarray, min_frames: int = 3) -> tuple[float, float]:
    """The session's stretch in depth from its recent frames' measurements: ``(median, its standard
    error)``, relative. ``stretches`` (N, 2): each frame's ``(s, sigma_s)``
    (:func:`lpguide.registration.in_plane.depth_stretch`); those not finite or beyond
    :data:`STRETCH_PLAUSIBLE` are left out. The speed of sound is one bias of the session's
    tissue, so the frames are pooled: one frame's fit is easily pulled by a shape the MRI does not
    share, the median of many is not. The standard error is the larger of the median's (1.25 x
    the robust spread, 1.4826 MAD, over sqrt(n)) and the frames' own median sigma over sqrt(n).
    NaN, NaN with fewer than ``min_frames`` usable frames."""
    a = np.asarray(stretches, float).reshape(-1, 2)
    a = a[np.isfinite(a).all(axis=1) & (np.abs(a[:, 0]) <= STRETCH_PLAUSIBLE)]
    if len(a) < max(min_frames, 1):
        return np.nan, np.nan
    med = float(np.median(a[:, 0]))
    spread = 1.4826 * float(np.median(np.abs(a[:, 0] - med)))
    se = max(1.2533 * spread, float(np.median(a[:, 1]))) / np.sqrt(len(a))
    return med, float(se)


def filter_covariance(P6: np.ndarray, pivot_world: np.ndarray, point_world: np.ndarray) -> np.ndarray:
    """(3, 3) world covariance of a point moved by a pose error ``(omega rad, t mm) ~ N(0, P6)``
    about ``pivot_world``."""
    J = np.hstack([-_skew(np.asarray(point_world, float) - pivot_world), np.eye(3)])
    return J @ np.asarray(P6, float) @ J.T


def _nudged(markers: np.ndarray, eps_mm: float) -> np.ndarray:
    """(9, 3, 3): the three markers nine times, each with one coordinate moved by ``eps_mm``
    (the finite differences of a pose's Jacobian, computed as one stack)."""
    dm = np.repeat(markers.reshape(1, 9), 9, axis=0)
    dm[np.arange(9), np.arange(9)] += eps_mm
    return dm.reshape(9, 3, 3)


def tracking_covariance(markers_world: np.ndarray, calib, point_image_mm: np.ndarray,
                        marker_sigma_mm: float, eps_mm: float = 1e-3) -> np.ndarray:
    """(3, 3) image-frame covariance of where a fixed world point is drawn, from the markers'
    noise (``marker_sigma_mm`` per marker and axis, independent); for (K, 3) points, (K, 3, 3)."""
    m = np.asarray(markers_world, float).reshape(3, 3)
    wTi = world_T_image(m, calib)
    q0 = np.asarray(point_image_mm, float)
    x = apply(wTi, q0.reshape(-1, 3))
    # one perturbed pose per marker coordinate, applied to every point
    q = apply(invert(world_T_image(_nudged(m, eps_mm), calib)), x)  # (9, K, 3)
    J = np.moveaxis((q - q0.reshape(-1, 3)) / eps_mm, 0, -1)  # (K, 3, 9)
    C = marker_sigma_mm**2 * np.einsum("kij,klj->kil", J, J)
    return C[0] if q0.ndim == 1 else C


def reference_covariance(reference_world: np.ndarray, reference_T_image: np.ndarray,
                         points_reference: np.ndarray, marker_sigma_mm: float,
                         eps_mm: float = 1e-3) -> np.ndarray:
    """(K, 3, 3) image-frame covariances of where points fixed in the patient reference's frame
    (``points_reference`` (K, 3), mm) are drawn, from the noise of the reference's three markers
    (``reference_world`` (3, 3), ``marker_sigma_mm`` per marker and axis): a noisy reference pose
    takes the probe into the wrong place in the reference frame, so every drawn point moves.
    ``reference_T_image``: the frame's probe pose in the reference frame."""
    m = np.asarray(reference_world, float).reshape(3, 3)
    x = np.asarray(points_reference, float).reshape(-1, 3)
    world_T_img = centroid_frame(m) @ np.asarray(reference_T_image, float)
    image_T_world = invert(world_T_img)
    q0 = apply(invert(np.asarray(reference_T_image, float)), x)
    q = apply(image_T_world @ centroid_frame(_nudged(m, eps_mm)), x)  # (9, K, 3): one per coordinate
    J = np.moveaxis((q - q0) / eps_mm, 0, -1)  # (K, 3, 9)
    return marker_sigma_mm**2 * np.einsum("kij,klj->kil", J, J)


def calibration_covariance(point_image_mm: np.ndarray, face_image_mm: np.ndarray,
                           sigma_mm: float, sigma_deg: float) -> np.ndarray:
    """(3, 3) image-frame covariance from a calibration error: translation ``sigma_mm`` per axis,
    rotation ``sigma_deg`` per axis about the probe face; for (K, 3) points, (K, 3, 3)."""
    r = np.asarray(point_image_mm, float) - np.asarray(face_image_mm, float)
    S = np.stack([_skew(v) for v in r.reshape(-1, 3)])
    C = sigma_mm**2 * np.eye(3) + np.radians(sigma_deg) ** 2 * (S @ S.transpose(0, 2, 1))
    return C[0] if r.ndim == 1 else C


#: The calibration error assumed when neither the settings nor the calibration state one (mm, deg).
DEFAULT_CALIBRATION_SIGMA = (0.5, 0.5)


def calibration_sigmas(model: ErrorModel, calib) -> tuple[float, float]:
    """(mm, deg) of the calibration error: the setting, else the calibration's stated accuracy,
    else :data:`DEFAULT_CALIBRATION_SIGMA`."""
    mm = model.calibration_sigma_mm
    deg = model.calibration_sigma_deg
    mm = mm if mm is not None else calib.error_mm if calib.error_mm is not None else DEFAULT_CALIBRATION_SIGMA[0]
    deg = deg if deg is not None else calib.error_deg if calib.error_deg is not None else DEFAULT_CALIBRATION_SIGMA[1]
    return float(mm), float(deg)


def predicted_bound(P6: np.ndarray, pivot_world: np.ndarray, world_T_mri: np.ndarray,
                    world_T_image_tracked: np.ndarray, calib, target_mri: np.ndarray,
                    face_image_mm: np.ndarray, model: ErrorModel, marker_sigma_mm: float,
                    in_plane_refined: bool) -> tuple[float, np.ndarray]:
    """The 95 % bound (mm) on the drawn target's error and its (3, 3) image-frame covariance."""
    C = predicted_covariances(P6, pivot_world, world_T_mri, world_T_image_tracked, calib,
                              np.asarray(target_mri, float).reshape(1, 3), face_image_mm, model,
                              marker_sigma_mm, in_plane_refined)[0]
    return quantile_norm(C), C


def predicted_covariances(P6: np.ndarray, pivot_world: np.ndarray, world_T_mri: np.ndarray,
                          world_T_image_tracked: np.ndarray, calib, targets_mri: np.ndarray,
                          face_image_mm: np.ndarray, model: ErrorModel, marker_sigma_mm: float,
                          in_plane_refined: bool, extra: np.ndarray | None = None,
                          in_plane_step_mm: np.ndarray | None = None,
                          edge_centroid_mm: np.ndarray | None = None,
                          stretch: tuple[float, float] | None = None) -> np.ndarray:
    """(K, 3, 3) image-frame covariances of the drawn targets' errors (module docstring; the
    bound of each is :func:`quantile_norm` of it). ``extra`` (K, 3, 3): further image-frame
    covariances of the same kind (e.g. :func:`reference_covariance`), added before the in-plane
    refinement takes over the in-plane part. ``in_plane_step_mm`` (K,): how far the refinement
    moved each target in the image plane (None: not known, nothing added). ``edge_centroid_mm``
    (2,): the centroid of the frame's edges in the image (x, y mm), where the speed of sound's
    stretch leaves the frame's fit right (None: no edges, the stretch counted from the probe face,
    along the beam). ``stretch`` ``(s, sigma_s)``: the depth stretch the recent frames' edges show
    (:func:`pooled_stretch`); its excess over its standard error joins ``sound_speed_sigma`` in
    quadrature (None or NaN: the prior alone).

    The tracking part does not depend on where the probe is (the cuff moves rigidly with the
    image), so it is computed with the cuff's markers in the probetip frame."""
    p_world = apply(world_T_mri, np.asarray(targets_mri, float).reshape(-1, 3))
    R = np.asarray(world_T_image_tracked, float)[:3, :3]
    q = apply(invert(world_T_image_tracked), p_world)
    C = np.stack([R.T @ filter_covariance(P6, pivot_world, p) @ R for p in p_world])
    if marker_sigma_mm > 0:
        C = C + tracking_covariance(calib.markers_probetip, calib, q, marker_sigma_mm)
    C = C + calibration_covariance(q, face_image_mm, *calibration_sigmas(model, calib))
    if extra is not None:
        C = C + np.asarray(extra, float).reshape(C.shape)
    if in_plane_refined:  # the in-plane position came from this frame's own edges
        z = C[:, 2, 2].copy()
        C = np.zeros_like(C)
        C[:, 0, 0] = C[:, 1, 1] = model.in_plane_sigma_mm**2
        C[:, 2, 2] = z
        if in_plane_step_mm is not None:
            v = (model.in_plane_step_share * np.asarray(in_plane_step_mm, float).reshape(-1)) ** 2
            C[:, 0, 0] += v
            C[:, 1, 1] += v
    sc = model.sound_speed_sigma
    if stretch is not None and np.all(np.isfinite(stretch)):
        s, s_sigma = (float(v) for v in stretch)
        sc = float(np.sqrt(sc**2 + max(s**2 - s_sigma**2, 0.0)))
    if sc > 0:  # the image stretched in depth by the speed of sound (module docstring)
        if edge_centroid_mm is not None:
            v = (sc * np.linalg.norm(q[:, :2] - np.asarray(edge_centroid_mm, float)[:2], axis=1)) ** 2
            C[:, 0, 0] += v
            C[:, 1, 1] += v
        else:
            C[:, 1, 1] += (sc * q[:, 1]) ** 2
    return C
