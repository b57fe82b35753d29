"""The trust gate as a state machine, against a model of what it must do (Hypothesis).

Hypothesis drives the gate through arbitrary sequences of frames: good ones, frames with a local
problem (an integrity check, a lost filter, a tracking fault), a poor fit, a large RMSE, no pose,
a registration jump, no bone edges, and changes of the frame rate. After every frame the gate's
status must be what the model says: withheld on any frame with a problem, and valid exactly
when at least ``recover_frames`` good frames have come since the last problem; a frame without
bone edges neither counts nor resets, until there have been too many of them or too long; a
frame with a frame-only problem (too imprecise to draw) is withheld, counts like a good frame
toward the verification and does not reset it.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from lpguide.config import GateThresholds
from lpguide.geometry.transforms import make_transform
from lpguide.guidance import GuidanceGate

TH = GateThresholds(recover_frames=3, max_frames_without_bone=4, max_seconds_without_bone=2.0)
TARGETS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 60.0]])


class GateMachine(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.gate = GuidanceGate(TH, ref_points_mri=TARGETS)
        self.t = 0.0
        self.T = np.eye(4)
        # the model
        self.good_run = 0  # good frames with bone edges since the last problem
        self.last_bone_t: float | None = None
        self.no_bone = 0  # consecutive frames without bone edges
        self.problem = False  # the last frame had a problem
        self.frame_only = False  # the last frame had a frame-only problem and no other
        self.status, self.reason = "withheld", "awaiting registration"

    # ---- feeding one frame

    def _feed(self, *, T="same", fitness=0.9, rmse=0.5, bone=True, local="", dt=0.5, frame=""):
        self.t += dt
        if isinstance(T, str):
            T = self.T
        finite = T is not None and bool(np.all(np.isfinite(T)))
        prev = getattr(self, "_prev", None)
        self._prev = T if finite else None
        if bone:
            self.last_bone_t, self.no_bone = self.t, 0
        else:
            self.no_bone += 1
        jumped = (prev is not None and finite and
                  (np.abs(T[:3, 3] - prev[:3, 3]).max() > 0 or not np.allclose(T[:3, :3], prev[:3, :3])))
        problem = bool(local) or not finite or fitness < TH.min_fitness or rmse > TH.max_rmse_mm \
            or self.last_bone_t is None or self.no_bone > TH.max_frames_without_bone \
            or self.t - self.last_bone_t > TH.max_seconds_without_bone or jumped
        if finite:
            self.T = T
        if problem:
            self.good_run = 0
        elif bone:
            self.good_run += 1
        self.problem = problem
        self.frame_only = bool(frame) and not problem
        self.status, self.reason = self.gate.update(self.t, T, fitness, rmse, bone, local, frame)

    @rule()
    def good(self):
        self._feed()

    @rule(why=st.sampled_from(["implausible registration: ...", "MRI and ultrasound disagree: ...",
                               "predicted error 3.1 mm > 2 mm", "local refinement lost the registration",
                               "marker distances wrong"]))
    def local_problem(self, why):
        self._feed(local=why)

    @rule(bone=st.booleans())
    def too_imprecise(self, bone):
        self._feed(frame="predicted error 3.1 mm > 2 mm", bone=bone)

    @rule(fitness=st.floats(0.0, 0.49))
    def poor_fit(self, fitness):
        self._feed(fitness=fitness)

    @rule(rmse=st.floats(2.01, 50.0))
    def large_rmse(self, rmse):
        self._feed(rmse=rmse)

    @rule()
    def no_pose(self):
        self._feed(T=None)

    @rule(mm=st.floats(5.5, 100.0))
    def jump(self, mm):
        self._feed(T=make_transform(t=self.T[:3, 3] + [mm, 0.0, 0.0]))

    @rule(dt=st.sampled_from([0.05, 0.5, 1.5]))
    def no_bone_edges(self, dt):
        self._feed(bone=False, dt=dt)

    @precondition(lambda self: self.status == "valid")
    @rule()
    def nan_registration(self):
        self._feed(T=np.full((4, 4), np.nan))

    # ---- what must hold after every frame

    @invariant()
    def withheld_on_every_problem(self):
        if self.problem:
            assert self.status == "withheld" and self.reason and not self.reason.startswith("verifying")

    @invariant()
    def withheld_with_its_reason_when_too_imprecise(self):
        if self.frame_only:
            assert (self.status, self.reason) == ("withheld", "predicted error 3.1 mm > 2 mm")

    @invariant()
    def valid_exactly_after_enough_good_frames(self):
        expected = self.good_run >= TH.recover_frames and not self.frame_only
        assert (self.status == "valid") == expected, (self.good_run, self.reason)

    @invariant()
    def valid_has_no_reason(self):
        assert (self.status == "valid") == (self.reason == "")


GateMachine.TestCase.settings = settings(max_examples=150, stateful_step_count=40, deadline=None)
test_gate_state_machine = GateMachine.TestCase


def test_reset_starts_over():
    """After reset the gate needs recover_frames good frames again, from a clean count."""
    g = GuidanceGate(TH, ref_points_mri=TARGETS)
    for i in range(TH.recover_frames):
        g.update(0.5 * i, np.eye(4), 0.9, 0.5, True)
    assert g.status == "valid"
    g.reset()
    assert (g.status, g.reason) == ("withheld", "awaiting registration")
    for i in range(TH.recover_frames - 1):
        assert g.update(10 + 0.5 * i, np.eye(4), 0.9, 0.5, True)[0] == "withheld"
    assert g.update(20.0, np.eye(4), 0.9, 0.5, True)[0] == "valid"
    # a frame without bone right after a reset is a problem (nothing seen yet), not a free pass
    g.reset()
    assert g.update(30.0, np.eye(4), 0.9, 0.5, False) == ("withheld", "no bone edges seen yet")


def test_jump_is_the_largest_move_of_any_reference_point():
    """1 mm across plus 3 deg about the first target: the first moves 1 mm, the second also by
    the rotation's arc; the jump is the larger of the two, not a sum over the points."""
    from lpguide.geometry.transforms import from_axis_angle

    g = GuidanceGate(GateThresholds(recover_frames=1, max_jump_deg=90.0), ref_points_mri=TARGETS)
    b = make_transform(t=[1.0, 0.0, 0.0]) @ from_axis_angle([1.0, 0.0, 0.0], 3.0)  # about TARGETS[0]
    mm, deg = g.jump(np.eye(4), b)
    arc = 60.0 * 2 * np.sin(np.radians(1.5))
    assert mm == pytest.approx(np.hypot(1.0, arc), rel=1e-6) and deg == pytest.approx(3.0)


def test_valid_stays_valid_without_reason_through_a_short_gap_in_bone():
    g = GuidanceGate(TH, ref_points_mri=TARGETS)
    for i in range(TH.recover_frames):
        g.update(0.5 * i, np.eye(4), 0.9, 0.5, True)
    assert g.update(3.0, np.eye(4), 0.9, 0.5, False) == ("valid", "")
