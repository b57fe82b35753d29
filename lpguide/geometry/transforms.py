"""Rigid transforms as 4x4 homogeneous matrices (numpy float64), and a graph of named frames.

A transform is named ``a_T_b``: it maps coordinates given in frame ``b`` into frame ``a``, so
``p_a = a_T_b @ p_b`` (homogeneous column vectors). Chains read left to right:
``world_T_image = compose(world_T_probetip, probetip_T_image)``. Lengths are mm and angles are
degrees at every public interface; radians are used only inside functions.

Functions that take a transform also accept a stack of shape ``(..., 4, 4)`` where that is cheap
(``rotation``, ``translation``, ``invert``, ``compose``, ``apply``, ``apply_vectors``,
``rotation_error_deg``, ``translation_error_mm``); the rest take a single transform.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from lpguide.errors import LpguideError

__all__ = [
    "NotRigidError",
    "DegenerateGeometryError",
    "FrameGraphError",
    "make_transform",
    "rotation",
    "translation",
    "invert",
    "compose",
    "is_rigid",
    "check_rigid",
    "apply",
    "apply_vectors",
    "rotation_error_deg",
    "translation_error_mm",
    "transform_error",
    "from_axis_angle",
    "from_euler_deg",
    "to_euler_deg",
    "orthonormalize",
    "kabsch",
    "random_transform",
    "FrameGraph",
]


class NotRigidError(LpguideError):
    """A matrix that should be a rigid transform (proper rotation + translation) is not one."""


class DegenerateGeometryError(LpguideError):
    """Points too few, coincident or collinear to define a frame or a rigid fit."""


class FrameGraphError(LpguideError):
    """A frame is unknown to a :class:`FrameGraph`, or no chain of transforms connects two frames."""


# --------------------------------------------------------------------------------------------------
# Construction and access


def make_transform(R: ArrayLike | None = None, t: ArrayLike | None = None) -> np.ndarray:
    """Build a 4x4 homogeneous transform from a rotation and a translation.

    Parameters
    ----------
    R : (3, 3) array_like, optional
        Rotation matrix (identity if omitted). Not checked; see :func:`check_rigid`.
    t : (3,) array_like, optional
        Translation in mm (zero if omitted): the origin of the source frame ``b`` expressed in
        the target frame ``a``.

    Returns
    -------
    a_T_b : (4, 4) ndarray, float64
    """
    T = np.eye(4)
    if R is not None:
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must have shape (3, 3), got {R.shape}")
        T[:3, :3] = R
    if t is not None:
        t = np.asarray(t, dtype=float).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"translation must have 3 elements, got {t.size}")
        T[:3, 3] = t
    return T


def _as_transforms(T: ArrayLike, what: str = "transform") -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{what} must have shape (..., 4, 4), got {T.shape}")
    return T


def rotation(T: ArrayLike) -> np.ndarray:
    """Rotation part ``R`` (a copy) of ``a_T_b``, shape ``(..., 3, 3)``."""
    return _as_transforms(T)[..., :3, :3].copy()


def translation(T: ArrayLike) -> np.ndarray:
    """Translation part ``t`` (mm, a copy) of ``a_T_b``, shape ``(..., 3)``."""
    return _as_transforms(T)[..., :3, 3].copy()


def invert(a_T_b: ArrayLike) -> np.ndarray:
    """Inverse of a rigid transform in closed form: ``b_T_a = [R^T, -R^T t]``.

    Parameters
    ----------
    a_T_b : (..., 4, 4) array_like
        Rigid transform(s). Rigidity is assumed, not checked (the closed form is wrong for a
        matrix that is not rigid; use :func:`check_rigid` first if unsure).

    Returns
    -------
    b_T_a : (..., 4, 4) ndarray
    """
    T = _as_transforms(a_T_b)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts: ArrayLike) -> np.ndarray:
    """Chain transforms left to right: ``compose(a_T_b, b_T_c, c_T_d) -> a_T_d``.

    Stacks broadcast like :func:`numpy.matmul`. With no argument, returns the identity.
    """
    out = np.eye(4)
    for T in Ts:
        out = np.matmul(out, _as_transforms(T))
    return out


# --------------------------------------------------------------------------------------------------
# Rigidity


def _rigidity_problem(T: np.ndarray, atol: float) -> str | None:
    """Return a short description of why ``T`` (single or stack) is not rigid, or None."""
    if T.shape[-2:] != (4, 4):
        return f"shape {T.shape} is not (4, 4)"
    if not np.all(np.isfinite(T)):
        return "it contains NaN or inf"
    last = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    if last > atol:
        return f"last row is not [0 0 0 1] (max deviation {last:.3g})"
    R = T[..., :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    if ortho > atol:
        return f"rotation is not orthonormal (max |R^T R - I| = {ortho:.3g})"
    det = np.linalg.det(R)
    worst = np.abs(det - 1.0).max()
    if worst > atol:
        d = float(np.ravel(det)[np.argmax(np.abs(np.ravel(det) - 1.0))])
        return f"rotation determinant is {d:.6g}, not +1"
    return None


def is_rigid(T: ArrayLike, atol: float = 1e-6) -> bool:
    """True if ``T`` (or every transform of a ``(..., 4, 4)`` stack) is rigid.

    Rigid means: finite, rotation orthonormal (``|R^T R - I| <= atol``), ``det R = +1`` within
    ``atol`` (no reflection), last row ``[0, 0, 0, 1]`` within ``atol``. Translation is free.
    """
    return _rigidity_problem(np.asarray(T, dtype=float), atol) is None


def check_rigid(T: ArrayLike, name: str = "transform", atol: float = 1e-6) -> np.ndarray:
    """Return ``T`` as a float64 array, or raise :class:`NotRigidError` naming it and the problem.

    Parameters
    ----------
    T : (4, 4) or (..., 4, 4) array_like
    name : str
        How to call the transform in the message, e.g. ``"probetip_T_image"``.
    atol : float
        Tolerance, as in :func:`is_rigid`.
    """
    arr = np.asarray(T, dtype=float)
    problem = _rigidity_problem(arr, atol)
    if problem is not None:
        raise NotRigidError(f"{name} is not a rigid transform: {problem}")
    return arr


# --------------------------------------------------------------------------------------------------
# Applying transforms


def apply(a_T_b: ArrayLike, points_b: ArrayLike) -> np.ndarray:
    """Map points from frame ``b`` into frame ``a``: ``p_a = R p_b + t``.

    Parameters
    ----------
    a_T_b : (4, 4) or (..., 4, 4) array_like
        Rigid transform (a stack broadcasts against the points' leading axes).
    points_b : (3,) or (..., N, 3) array_like
        Points in frame ``b``, mm.

    Returns
    -------
    points_a : ndarray
        Same shape as ``points_b`` (broadcast with the transform stack), mm in frame ``a``.
    """
    T = _as_transforms(a_T_b)
    p = np.asarray(points_b, dtype=float)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (3,) or (..., N, 3), got {p.shape}")
    single = p.ndim == 1
    if single:
        p = p[None, :]
    out = p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]
    return out[..., 0, :] if single else out


def apply_vectors(a_T_b: ArrayLike, vectors_b: ArrayLike) -> np.ndarray:
    """Rotate direction vectors from frame ``b`` into frame ``a`` (translation ignored).

    Parameters
    ----------
    a_T_b : (4, 4) or (..., 4, 4) array_like
    vectors_b : (3,) or (..., N, 3) array_like

    Returns
    -------
    vectors_a : ndarray, same shape as ``vectors_b``.
    """
    T = _as_transforms(a_T_b)
    v = np.asarray(vectors_b, dtype=float)
    if v.shape[-1:] != (3,):
        raise ValueError(f"vectors must have shape (3,) or (..., N, 3), got {v.shape}")
    single = v.ndim == 1
    if single:
        v = v[None, :]
    out = v @ np.swapaxes(T[..., :3, :3], -1, -2)
    return out[..., 0, :] if single else out


# --------------------------------------------------------------------------------------------------
# Errors between transforms


def _rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """Rotation angle of ``(..., 3, 3)`` rotation matrices in [0, pi], accurate near 0 and pi.

    Uses ``atan2(|axis * sin|, cos)``: sine from the skew part (precise near 0), cosine from the
    trace (precise near pi); ``arccos`` alone loses half the digits at both ends.
    """
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin, cos)


def rotation_error_deg(a: ArrayLike, b: ArrayLike) -> float | np.ndarray:
    """Angle (degrees, in [0, 180]) of the rotation that takes ``a`` to ``b``, i.e. of ``a^-1 b``.

    ``a`` and ``b`` are two estimates of the same transform ``x_T_y`` (e.g. an estimate and the
    truth). Symmetric in ``a`` and ``b``. Stacks broadcast and give an array.
    """
    Ra = _as_transforms(a)[..., :3, :3]
    Rb = _as_transforms(b)[..., :3, :3]
    ang = np.degrees(_rotation_angle_rad(np.swapaxes(Ra, -1, -2) @ Rb))
    return float(ang) if np.ndim(ang) == 0 else ang


def translation_error_mm(a: ArrayLike, b: ArrayLike) -> float | np.ndarray:
    """Distance (mm) between the translations of ``a`` and ``b`` (estimates of one ``x_T_y``).

    This equals the length of the translation of ``a^-1 b`` (rotations preserve length): the
    distance between where ``a`` and ``b`` put the origin of frame ``y``.
    """
    d = np.linalg.norm(translation(a) - translation(b), axis=-1)
    return float(d) if np.ndim(d) == 0 else d


def transform_error(a: ArrayLike, b: ArrayLike) -> tuple[float, float]:
    """``(rotation_error_deg(a, b), translation_error_mm(a, b))`` for two single transforms."""
    return float(rotation_error_deg(a, b)), float(translation_error_mm(a, b))


# --------------------------------------------------------------------------------------------------
# Parametrisations


def from_axis_angle(axis: ArrayLike, angle_deg: float, t: ArrayLike | None = None) -> np.ndarray:
    """Rigid transform rotating by ``angle_deg`` (degrees, right hand) about ``axis``.

    Parameters
    ----------
    axis : (3,) array_like
        Rotation axis, any non-zero length.
    angle_deg : float
        Angle in degrees.
    t : (3,) array_like, optional
        Translation in mm (zero if omitted).

    Returns
    -------
    a_T_b : (4, 4) ndarray
    """
    axis = np.asarray(axis, dtype=float).reshape(-1)
    if axis.shape != (3,):
        raise ValueError(f"axis must have 3 elements, got {axis.size}")
    n = np.linalg.norm(axis)
    if not np.isfinite(n) or n < 1e-12:
        raise DegenerateGeometryError(f"rotation axis {axis.tolist()} has no direction")
    rotvec = axis / n * np.radians(angle_deg)
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), t)


def from_euler_deg(
    angles_deg: ArrayLike, seq: str = "xyz", t: ArrayLike | None = None
) -> np.ndarray:
    """Rigid transform from Euler angles in degrees (scipy convention).

    Parameters
    ----------
    angles_deg : (3,) array_like
        Angles in degrees, in the order of ``seq``.
    seq : str
        Axis sequence as in :meth:`scipy.spatial.transform.Rotation.from_euler`: lower case
        (``"xyz"``) is extrinsic (about the fixed axes), upper case (``"XYZ"``) intrinsic.
    t : (3,) array_like, optional
        Translation in mm.
    """
    R = Rotation.from_euler(seq, np.asarray(angles_deg, dtype=float), degrees=True).as_matrix()
    return make_transform(R, t)


def to_euler_deg(T: ArrayLike, seq: str = "xyz") -> np.ndarray:
    """Euler angles (degrees, order of ``seq``, scipy convention) of a transform's rotation."""
    R = _as_transforms(T)[:3, :3]
    return Rotation.from_matrix(R).as_euler(seq, degrees=True)


def orthonormalize(R: ArrayLike) -> np.ndarray:
    """Nearest proper rotation (Frobenius norm) to a 3x3 matrix, via SVD.

    A 4x4 input returns a 4x4 transform with its rotation block replaced and its translation
    kept (last row reset to ``[0, 0, 0, 1]``). A reflection is turned into the nearest proper
    rotation (``det = +1``).
    """
    M = np.asarray(R, dtype=float)
    if M.shape == (4, 4):
        return make_transform(orthonormalize(M[:3, :3]), M[:3, 3])
    if M.shape != (3, 3):
        raise ValueError(f"orthonormalize expects a (3, 3) or (4, 4) matrix, got {M.shape}")
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


# --------------------------------------------------------------------------------------------------
# Fitting


def kabsch(
    src: ArrayLike,
    dst: ArrayLike,
    weights: ArrayLike | None = None,
    *,
    rel_tol: float = 1e-6,
) -> np.ndarray:
    """Least-squares rigid transform taking ``src`` points onto ``dst`` points (Kabsch/Umeyama).

    Minimises ``sum_i w_i |R src_i + t - dst_i|^2`` over proper rotations ``R`` (``det = +1``,
    never a reflection) and translations ``t``; no scale.

    Parameters
    ----------
    src : (N, 3) array_like
        Points in frame ``src``, mm.
    dst : (N, 3) array_like
        The same points in frame ``dst``, mm, in the same order.
    weights : (N,) array_like, optional
        Non-negative weights (equal if omitted).
    rel_tol : float
        Point sets whose second singular value (of the weighted, centred coordinates) is below
        ``rel_tol`` times the first are rejected as collinear.

    Returns
    -------
    dst_T_src : (4, 4) ndarray
        Rigid transform with ``dst ~= apply(dst_T_src, src)``.

    Raises
    ------
    DegenerateGeometryError
        Fewer than 3 points with positive weight, or points coincident or collinear (the
        rotation about their line would be undetermined).
    """
    P = np.asarray(src, dtype=float)
    Q = np.asarray(dst, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise ValueError(f"src and dst must both have shape (N, 3), got {P.shape} and {Q.shape}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Q))):
        raise DegenerateGeometryError("kabsch: point sets contain NaN or inf")
    if weights is None:
        w = np.ones(len(P))
    else:
        w = np.asarray(weights, dtype=float).reshape(-1)
        if w.shape != (len(P),):
            raise ValueError(f"weights must have shape ({len(P)},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights must be finite and non-negative")
    n_used = int(np.count_nonzero(w > 0))
    if n_used < 3:
        raise DegenerateGeometryError(
            f"kabsch needs at least 3 points with positive weight, got {n_used}"
        )
    w = w / w.sum()
    mu_p = w @ P
    mu_q = w @ Q
    sw = np.sqrt(w)[:, None]
    Pc = (P - mu_p) * sw
    Qc = (Q - mu_q) * sw
    for name, X in (("src", Pc), ("dst", Qc)):
        s = np.linalg.svd(X, compute_uv=False)
        if s[0] <= 1e-12 or s[1] <= rel_tol * s[0]:
            raise DegenerateGeometryError(
                f"kabsch: {name} points are coincident or collinear; the rotation is undetermined"
            )
    H = Pc.T @ Qc  # 3x3 cross-covariance, src -> dst
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return make_transform(R, mu_q - R @ mu_p)


# --------------------------------------------------------------------------------------------------
# Random transforms


def random_transform(
    rng: np.random.Generator, max_angle_deg: float = 180.0, max_translation_mm: float = 0.0
) -> np.ndarray:
    """Draw a random rigid transform (for tests and the twin).

    The axis is uniform on the sphere, the angle uniform in ``[0, max_angle_deg]`` degrees, and
    the translation uniform in the ball of radius ``max_translation_mm`` mm. All draws come from
    ``rng``, so the same seed gives the same transform.
    """
    axis = rng.normal(size=3)
    while np.linalg.norm(axis) < 1e-9:  # practically never
        axis = rng.normal(size=3)
    angle = rng.uniform(0.0, max_angle_deg)
    direction = rng.normal(size=3)
    direction /= max(np.linalg.norm(direction), 1e-12)
    radius = max_translation_mm * rng.uniform() ** (1.0 / 3.0)
    return from_axis_angle(axis, angle, direction * radius)


# --------------------------------------------------------------------------------------------------
# Frame graph


class FrameGraph:
    """Named frames joined by rigid transforms; chains and inverts along the graph.

    Like pytransform3d's ``TransformManager``: ``add("world", "centroid", world_T_centroid)``
    stores the edge both ways, and ``get("world", "image")`` returns ``world_T_image`` by
    composing along the shortest chain of edges (breadth-first search). Adding an edge that
    already exists (either direction) replaces it. If the graph has a loop, the shortest chain
    is used; it is the caller's job to keep loops consistent.

    Parameters
    ----------
    atol : float
        Rigidity tolerance used by :meth:`add`.
    """

    def __init__(self, atol: float = 1e-6) -> None:
        self.atol = atol
        self._edges: dict[Hashable, dict[Hashable, np.ndarray]] = {}

    @property
    def frames(self) -> list[Hashable]:
        """Names of the frames known to the graph, in insertion order."""
        return list(self._edges)

    def __contains__(self, frame: Hashable) -> bool:
        return frame in self._edges

    def add(self, a: Hashable, b: Hashable, a_T_b: ArrayLike) -> FrameGraph:
        """Add (or replace) the transform ``a_T_b`` mapping frame ``b`` into frame ``a``.

        Raises :class:`NotRigidError` (naming the edge) if ``a_T_b`` is not rigid. Returns the
        graph, so calls can be chained.
        """
        if a == b:
            raise FrameGraphError(f"cannot add a transform from frame {b!r} to itself")
        T = check_rigid(a_T_b, name=f"{a}_T_{b}", atol=self.atol)
        if T.shape != (4, 4):
            raise ValueError(f"{a}_T_{b} must have shape (4, 4), got {T.shape}")
        T = T.copy()
        self._edges.setdefault(a, {})[b] = T
        self._edges.setdefault(b, {})[a] = invert(T)
        return self

    def remove(self, a: Hashable, b: Hashable) -> None:
        """Remove the edge between frames ``a`` and ``b`` (frames left without edges vanish)."""
        if b not in self._edges.get(a, {}):
            raise FrameGraphError(f"no transform between frames {a!r} and {b!r} to remove")
        del self._edges[a][b]
        del self._edges[b][a]
        for f in (a, b):
            if not self._edges[f]:
                del self._edges[f]

    def _path(self, a: Hashable, b: Hashable) -> list[Hashable] | None:
        """Frames on the shortest chain from ``a`` to ``b`` (both included), or None."""
        parent: dict[Hashable, Hashable | None] = {a: None}
        queue = deque([a])
        while queue:
            f = queue.popleft()
            if f == b:
                path = [f]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                return path[::-1]
            for g in self._edges[f]:
                if g not in parent:
                    parent[g] = f
                    queue.append(g)
        return None

    def has_path(self, a: Hashable, b: Hashable) -> bool:
        """True if a chain of transforms connects frames ``a`` and ``b``."""
        return a in self._edges and b in self._edges and self._path(a, b) is not None

    def get(self, a: Hashable, b: Hashable) -> np.ndarray:
        """Return ``a_T_b`` (maps frame ``b`` into frame ``a``), chaining and inverting edges.

        Raises
        ------
        FrameGraphError
            A frame is unknown, or no chain of transforms connects ``b`` to ``a``.
        """
        for f in (a, b):
            if f not in self._edges:
                known = ", ".join(repr(k) for k in self._edges) or "none"
                raise FrameGraphError(f"unknown frame {f!r} (known frames: {known})")
        if a == b:
            return np.eye(4)
        path = self._path(a, b)
        if path is None:
            raise FrameGraphError(
                f"no chain of transforms connects frame {b!r} to frame {a!r} ({a}_T_{b})"
            )
        return compose(*(self._edges[p][q] for p, q in zip(path[:-1], path[1:], strict=True)))
