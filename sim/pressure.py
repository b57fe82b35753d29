"""Probe pressure: the operator presses the probe into the back, the tissue gives and the patient moves.

A sonographer holds the probe against the skin with a force that keeps the contact, and the skin
and the fat and muscle under it give way: the face sits a few millimetres below where the skin
was (the ultrasound depth of the epidural space reads a few millimetres shorter than the depth
the needle finds, compression among the causes). The patient, lying on a soft support, is pushed
too. Of an indentation ``d(t)`` along the beam the twin splits:

- ``push_share * d``: the whole patient (``world_T_mri``) moves along the probe's beam, and
- ``(1 - push_share) * d``: the tissue between the probe and the bone is compressed; the probe face
  sits that far below the phantom's skin, so the bone shows that much shallower (the phantom is
  rigid: the tissue above the face is left out, not squeezed; its speckle keeps its scale).

The operator's probe, as tracked, went ``d`` into the undisturbed patient; the image and the truth
(``world_T_mri(t)``, ``mri_T_probetip``) agree with it. The indentation varies slowly with the
operator's force: ``d(t) = max(0, press_mm + variation_mm * s(t))``, ``s`` a sum of three seeded
sinusoids with periods of 4-15 s, scaled to unit RMS. Off (nothing changes) when both ``press_mm``
and ``variation_mm`` are 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from sim.motion import PatientMotion
from sim.trajectory import Trajectory

__all__ = ["PressureParams", "ProbePressure", "PushedMotion", "pressure_params_from_scenario"]

#: The slow variation's periods are drawn from this range, s.
PERIODS_S = (4.0, 15.0)


@dataclass(frozen=True)
class PressureParams:
    """``press_mm``: mean indentation of the probe face into the skin, mm; ``variation_mm``: RMS of
    its slow variation, mm; ``push_share``: the share of it that moves the whole patient (the rest
    compresses the tissue under the probe); ``seed`` draws the variation."""

    press_mm: float = 0.0
    variation_mm: float = 0.0
    push_share: float = 0.0
    seed: int = 0

    @property
    def is_off(self) -> bool:
        return self.press_mm == 0.0 and self.variation_mm == 0.0


def pressure_params_from_scenario(scenario: Mapping[str, Any], seed: int) -> PressureParams:
    """The scenario's ``protocol.probe_press_mm``, ``protocol.probe_press_variation_mm`` and
    ``motion.probe_push_share``."""
    return PressureParams(press_mm=float(scenario["protocol"]["probe_press_mm"]),
                          variation_mm=float(scenario["protocol"]["probe_press_variation_mm"]),
                          push_share=float(scenario["motion"]["probe_push_share"]), seed=int(seed))


class ProbePressure:
    """The indentation ``d(t)`` (module doc) and what it does to a probe path."""

    def __init__(self, params: PressureParams):
        self.params = params
        rng = np.random.default_rng([params.seed, 7])
        self.periods_s = rng.uniform(*PERIODS_S, 3)
        self.phases = rng.uniform(0.0, 2.0 * np.pi, 3)
        self.weights = rng.uniform(0.5, 1.0, 3)
        # unit RMS over a long time: each sinusoid contributes weight^2 / 2
        self.weights = self.weights / np.sqrt(0.5 * np.sum(self.weights ** 2))

    def depth_mm(self, t: float | ArrayLike) -> np.ndarray:
        """Indentation of the probe face below the undisturbed skin at time(s) ``t``, mm (>= 0)."""
        tt = np.asarray(t, float)
        s = np.sum(self.weights * np.sin(2.0 * np.pi * tt[..., None] / self.periods_s + self.phases), axis=-1)
        return np.maximum(0.0, self.params.press_mm + self.params.variation_mm * s)

    def pressed(self, trajectory: Trajectory) -> Trajectory:
        """``trajectory`` with each pose moved along its beam (probetip +y) by the compressed part
        of the indentation: where the probe sits in the (rigid) phantom."""
        d = (1.0 - self.params.push_share) * self.depth_mm(trajectory.times_s)
        poses = trajectory.poses.copy()
        poses[:, :3, 3] += poses[:, :3, 1] * d[:, None]
        params = dict(trajectory.params, probe_pressure=self.draw_params())
        return Trajectory(trajectory.times_s.copy(), poses, list(trajectory.tags), params)

    def draw_params(self) -> dict[str, Any]:
        p = self.params
        return {"press_mm": p.press_mm, "variation_mm": p.variation_mm, "push_share": p.push_share,
                "periods_s": self.periods_s.tolist(), "phases": self.phases.tolist(),
                "weights": self.weights.tolist()}


class PushedMotion:
    """A :class:`~sim.motion.PatientMotion` with the patient also pushed along the probe's beam by
    ``push_share`` of the indentation (the beam of ``trajectory``, the probe's path in the mri
    frame). Has the same interface (``world_T_mri(t, breathing_scale)``, ``draw_params``)."""

    def __init__(self, motion: PatientMotion, pressure: ProbePressure, trajectory: Trajectory):
        self.motion, self.pressure, self.trajectory = motion, pressure, trajectory

    def world_T_mri(self, t: float | ArrayLike, breathing_scale: float = 1.0) -> np.ndarray:
        T = np.array(self.motion.world_T_mri(t, breathing_scale=breathing_scale), float)
        beam = self.trajectory.at(t)[..., :3, 1]  # mri frame
        push = self.pressure.params.push_share * self.pressure.depth_mm(t)
        # world_T_mri @ translate(beam * push): the patient moved along the beam, in its own frame
        T[..., :3, 3] += np.einsum("...ij,...j->...i", T[..., :3, :3], beam * np.asarray(push)[..., None])
        return T

    def draw_params(self) -> dict[str, Any]:
        return {**self.motion.draw_params(), "probe_pressure": self.pressure.draw_params()}
