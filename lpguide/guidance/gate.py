"""The trust gate: whether a frame's registration may be drawn (hysteresis over good frames)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from lpguide.config import GateThresholds
from lpguide.geometry.transforms import (
    apply,
    rotation_error_deg,
)

# --------------------------------------------------------------------------------------------------
# Trust


@dataclass
class GuidanceGate:
    """Per-frame trust logic: is the registration good enough to draw the safe region?

    Starts withheld; becomes valid after ``recover_frames`` consecutive good frames; any bad
    frame withholds at once, and the count starts again (hysteresis). A *good* frame has a
    registration with fitness and RMSE within limits, bone edges in the frame, and no jump.
    Frames without bone edges do not withhold while they last no longer than the limits, but do
    not count toward recovery.

    Two kinds of problem withhold. A *distrust* (``local_problem`` or any of the gate's own
    checks: evidence that the registration may be wrong) withholds and restarts the verification.
    A *frame-only* problem (``frame_problem``: e.g. this frame's predicted error bound is above
    the margin) withholds this frame alone: the registration stays verified and the next frame
    without a problem is shown at once. Such a frame still counts toward the verification when it
    has bone edges: its checks passed, so it is evidence for the registration, only too imprecise
    to draw.

    Parameters
    ----------
    thresholds : the limits.
    ref_points_mri : (K, 3) points (e.g. the targets), ``mri`` mm, whose displacement measures
        the translation jump (default: the ``mri`` origin).
    """

    thresholds: GateThresholds = field(default_factory=GateThresholds)
    ref_points_mri: np.ndarray | None = None
    status: str = field(default="withheld", init=False)
    reason: str = field(default="awaiting registration", init=False)
    _good_run: int = field(default=0, init=False, repr=False)
    _verified: bool = field(default=False, init=False, repr=False)
    _prev_T: np.ndarray | None = field(default=None, init=False, repr=False)
    _last_bone_t: float | None = field(default=None, init=False, repr=False)
    _frames_without_bone: int = field(default=0, init=False, repr=False)

    def reset(self) -> None:
        """Back to the initial, withheld state."""
        self.status, self.reason = "withheld", "awaiting registration"
        self._good_run, self._prev_T, self._verified = 0, None, False
        self._last_bone_t, self._frames_without_bone = None, 0

    def jump(self, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
        """(translation mm, rotation deg) between two ``world_T_mri`` at the reference points."""
        p = (np.zeros((1, 3)) if self.ref_points_mri is None
             else np.asarray(self.ref_points_mri, float).reshape(-1, 3))
        mm = float(np.linalg.norm(apply(a, p) - apply(b, p), axis=1).max())
        return mm, float(rotation_error_deg(a, b))

    def _problem(self, t_s, world_T_mri, fitness, rmse_mm, has_bone_edges) -> str:
        th = self.thresholds
        if has_bone_edges:
            self._last_bone_t, self._frames_without_bone = t_s, 0
        else:
            self._frames_without_bone += 1
        T = None if world_T_mri is None else np.asarray(world_T_mri, float)
        prev, self._prev_T = self._prev_T, T
        if T is None or not np.all(np.isfinite(T)):
            self._prev_T = None
            return "no registration"
        if not np.isfinite(fitness) or fitness < th.min_fitness:
            return f"registration fitness {fitness:.2f} < {th.min_fitness:.2f}"
        if not np.isfinite(rmse_mm) or rmse_mm > th.max_rmse_mm:
            return f"inlier RMSE {rmse_mm:.2f} mm > {th.max_rmse_mm:.2f} mm"
        if self._last_bone_t is None:
            return "no bone edges seen yet"
        if self._frames_without_bone > th.max_frames_without_bone:
            return f"no bone edges for {self._frames_without_bone} frames"
        if t_s - self._last_bone_t > th.max_seconds_without_bone:
            return f"no bone edges for {t_s - self._last_bone_t:.1f} s"
        if prev is not None:
            mm, deg = self.jump(prev, T)
            if mm > th.max_jump_mm or deg > th.max_jump_deg:
                return f"registration jumped {mm:.1f} mm / {deg:.1f} deg"
        return ""

    def update(self, t_s: float, world_T_mri: ArrayLike | None, fitness: float, rmse_mm: float,
               has_bone_edges: bool, local_problem: str = "",
               frame_problem: str = "") -> tuple[str, str]:
        """Feed one frame; returns ``(status, reason)``, status ``"valid"`` or ``"withheld"``.

        Parameters
        ----------
        t_s : frame time, s (monotonic clock).
        world_T_mri : (4, 4) this frame's registration, or None when there is none.
        fitness : registration fitness in [0, 1] (inlier fraction).
        rmse_mm : inlier RMSE, mm.
        has_bone_edges : whether bone edges were found in this frame.
        local_problem : non-empty when the per-frame refinement distrusts the registration
            (e.g. its updates keep being rejected); withholds like any other problem.
        frame_problem : non-empty when this frame alone must not be shown though the registration
            is not in doubt (e.g. its predicted error is too large); withholds this frame without
            restarting the verification.
        """
        problem = self._problem(float(t_s), world_T_mri, float(fitness), float(rmse_mm),
                                bool(has_bone_edges))
        problem = local_problem or problem
        k = self.thresholds.recover_frames
        if problem:
            self._good_run, self._verified = 0, False
            self.status, self.reason = "withheld", problem
            return self.status, self.reason
        if has_bone_edges and not self._verified:
            self._good_run += 1
            self._verified = self._good_run >= k
        if frame_problem:
            self.status, self.reason = "withheld", frame_problem
            return self.status, self.reason
        if self._verified:
            self.status, self.reason = "valid", ""
        else:
            self.status = "withheld"
            self.reason = f"verifying registration: {self._good_run}/{k} good frames"
        return self.status, self.reason
