"""The trust gate's individual checks (lpguide.guidance.gate), one at a time and at their limits.

Each limit of :class:`lpguide.config.GateThresholds` is inclusive of the good side: a frame exactly
at the limit is good, one just past it withholds. The gate's reason is what the screen shows when
guidance is withheld, so the tests also check that it names the failed check and its numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.config import GateThresholds
from lpguide.geometry.transforms import from_axis_angle, make_transform, rotation_error_deg
from lpguide.guidance import GuidanceGate

GOOD = dict(fitness=0.9, rmse_mm=0.5, has_bone_edges=True)


def feed(gate: GuidanceGate, n: int, t0: float = 0.0, dt: float = 0.1, T=None, **kw):
    """Feed ``n`` frames (good ones unless ``kw`` says otherwise); the last (status, reason)."""
    T = np.eye(4) if T is None else T
    out = None
    for i in range(n):
        out = gate.update(t0 + i * dt, T, **{**GOOD, **kw})
    return out


def verified_gate(k: int = 3, **th) -> GuidanceGate:
    """A gate that has just become valid after ``k`` good frames at t = 0, 0.1, ... s."""
    gate = GuidanceGate(GateThresholds(recover_frames=k, **th))
    assert feed(gate, k) == ("valid", "")
    return gate


# --------------------------------------------------------------------------------------------------
# Start, verification and reset


def test_a_new_gate_is_withheld_awaiting_registration():
    """Before any frame the gate shows nothing and says it awaits a registration."""
    gate = GuidanceGate()
    assert (gate.status, gate.reason) == ("withheld", "awaiting registration")


def test_valid_exactly_on_the_recover_frames_th_good_frame():
    """Frames 1..k-1 are withheld with a count of the verification; frame k is shown."""
    gate = GuidanceGate(GateThresholds(recover_frames=4))
    for i in range(1, 4):
        assert gate.update(0.1 * i, np.eye(4), **GOOD) == (
            "withheld", f"verifying registration: {i}/4 good frames")
    assert gate.update(0.4, np.eye(4), **GOOD) == ("valid", "")
    assert feed(gate, 3, t0=0.5) == ("valid", "")


def test_recover_frames_one_shows_the_first_good_frame():
    """With ``recover_frames=1`` the first good frame is already shown."""
    gate = GuidanceGate(GateThresholds(recover_frames=1))
    assert gate.update(0.0, np.eye(4), **GOOD) == ("valid", "")


def test_reset_forgets_the_verification_the_last_pose_and_the_bone_edges():
    """After :meth:`reset` the gate is as new: withheld, needing k good frames again, with no
    previous pose to measure a jump from and no bone edges seen."""
    gate = verified_gate(3)
    gate.reset()
    assert (gate.status, gate.reason) == ("withheld", "awaiting registration")
    # no bone edges seen since the reset, although the old gate saw them 0.1 s ago
    assert gate.update(0.3, np.eye(4), 0.9, 0.5, False) == ("withheld", "no bone edges seen yet")
    gate.reset()
    far = make_transform(t=[50.0, 0.0, 0.0])  # a jump from the old pose, but the old pose is gone
    assert gate.update(0.4, far, **GOOD) == ("withheld", "verifying registration: 1/3 good frames")
    assert feed(gate, 2, t0=0.5, T=far) == ("valid", "")


# --------------------------------------------------------------------------------------------------
# Registration quality


def test_fitness_at_the_limit_is_good_below_it_withholds():
    """``min_fitness`` itself passes; just below, or NaN, withholds and names the fitness."""
    th = GateThresholds(recover_frames=1, min_fitness=0.5)
    assert GuidanceGate(th).update(0.0, np.eye(4), 0.5, 0.5, True) == ("valid", "")
    assert GuidanceGate(th).update(0.0, np.eye(4), 0.49, 0.5, True) == (
        "withheld", "registration fitness 0.49 < 0.50")
    assert GuidanceGate(th).update(0.0, np.eye(4), np.nan, 0.5, True)[0] == "withheld"


def test_rmse_at_the_limit_is_good_above_it_withholds():
    """``max_rmse_mm`` itself passes; just above, or NaN, withholds and names the RMSE."""
    th = GateThresholds(recover_frames=1, max_rmse_mm=2.0)
    assert GuidanceGate(th).update(0.0, np.eye(4), 0.9, 2.0, True) == ("valid", "")
    assert GuidanceGate(th).update(0.0, np.eye(4), 0.9, 2.01, True) == (
        "withheld", "inlier RMSE 2.01 mm > 2.00 mm")
    assert GuidanceGate(th).update(0.0, np.eye(4), 0.9, np.nan, True)[0] == "withheld"


@pytest.mark.parametrize("T", [None, np.full((4, 4), np.nan)])
def test_no_registration_withholds_and_restarts_verification(T):
    """A frame without a (finite) registration withholds a verified gate; k good frames are then
    needed again."""
    gate = verified_gate(3)
    assert gate.update(0.3, T, **GOOD) == ("withheld", "no registration")
    assert feed(gate, 2, t0=0.4) == ("withheld", "verifying registration: 2/3 good frames")
    assert feed(gate, 1, t0=0.6) == ("valid", "")


def test_a_new_registration_after_none_is_not_a_jump():
    """The pose before a frame without registration is forgotten: the next registration, 50 mm
    away, is verified, not rejected as a jump."""
    gate = verified_gate(2)
    gate.update(0.2, None, **GOOD)
    far = make_transform(t=[50.0, 0.0, 0.0])
    assert gate.update(0.3, far, **GOOD) == ("withheld", "verifying registration: 1/2 good frames")
    assert gate.update(0.4, far, **GOOD) == ("valid", "")


# --------------------------------------------------------------------------------------------------
# Bone edges


def test_no_bone_edges_seen_yet_withholds_a_good_registration():
    """Until a frame with bone edges has come, a registration is not shown, however good."""
    gate = GuidanceGate(GateThresholds(recover_frames=1))
    assert gate.update(0.0, np.eye(4), 0.9, 0.5, False) == ("withheld", "no bone edges seen yet")
    assert gate.update(0.1, np.eye(4), 0.9, 0.5, True) == ("valid", "")


def test_frames_without_bone_keep_a_verified_gate_valid_up_to_the_limit():
    """A verified gate stays valid for ``max_frames_without_bone`` frames without bone edges; the
    next one withholds, naming the count."""
    gate = verified_gate(1, max_frames_without_bone=3, max_seconds_without_bone=100.0)
    assert feed(gate, 3, t0=0.1, has_bone_edges=False) == ("valid", "")
    assert feed(gate, 1, t0=0.4, has_bone_edges=False) == ("withheld", "no bone edges for 4 frames")


def test_a_frame_with_bone_edges_restarts_the_count_without_bone():
    """Bone edges in between reset the count: 3 + 3 frames without bone at a limit of 3 pass."""
    gate = verified_gate(1, max_frames_without_bone=3, max_seconds_without_bone=100.0)
    feed(gate, 3, t0=0.1, has_bone_edges=False)
    feed(gate, 1, t0=0.4)
    assert feed(gate, 3, t0=0.5, has_bone_edges=False) == ("valid", "")


def test_time_without_bone_at_the_limit_is_good_beyond_it_withholds():
    """Exactly ``max_seconds_without_bone`` since the last bone edges passes; longer withholds."""
    gate = verified_gate(1, max_seconds_without_bone=1.0, max_frames_without_bone=100)
    feed(gate, 1, t0=2.0)  # bone edges last seen at t = 2 s
    assert gate.update(3.0, np.eye(4), 0.9, 0.5, False) == ("valid", "")
    assert gate.update(3.5, np.eye(4), 0.9, 0.5, False) == ("withheld", "no bone edges for 1.5 s")


def test_frames_without_bone_do_not_count_toward_verification():
    """During verification a frame without bone edges neither counts nor resets the count."""
    gate = GuidanceGate(GateThresholds(recover_frames=3))
    feed(gate, 2)
    assert gate.update(0.2, np.eye(4), 0.9, 0.5, False) == (
        "withheld", "verifying registration: 2/3 good frames")
    assert gate.update(0.3, np.eye(4), **GOOD) == ("valid", "")


# --------------------------------------------------------------------------------------------------
# Jumps


def test_jump_reports_translation_at_the_reference_points_and_rotation():
    """A 90 deg turn about z moves a reference point 10 mm from the axis by 10 sqrt(2) mm."""
    gate = GuidanceGate(ref_points_mri=[[10.0, 0.0, 0.0]])
    mm, deg = gate.jump(np.eye(4), from_axis_angle([0, 0, 1], 90.0))
    assert mm == pytest.approx(10.0 * np.sqrt(2.0))
    assert deg == pytest.approx(90.0)
    # without reference points the jump is that of the mri origin: a pure turn does not move it
    mm, deg = GuidanceGate().jump(np.eye(4), from_axis_angle([0, 0, 1], 90.0))
    assert mm == pytest.approx(0.0, abs=1e-9) and deg == pytest.approx(90.0)


def test_jump_is_the_largest_move_over_the_reference_points():
    """The jump is the worst reference point's move, not a typical one's."""
    gate = GuidanceGate(ref_points_mri=np.array([[50.0, 0, 0], [0, 0, 0], [100.0, 0, 0]]))
    mm, _ = gate.jump(np.eye(4), from_axis_angle([0, 0, 1], 2.0))
    assert mm == pytest.approx(100.0 * 2 * np.sin(np.radians(1.0)))  # the 100 mm point's move


def test_translation_jump_at_the_limit_is_good_beyond_it_withholds():
    """A 5 mm move at a 5 mm limit passes; 5.5 mm withholds and restarts the verification."""
    gate = verified_gate(2, max_jump_mm=5.0)
    assert gate.update(0.2, make_transform(t=[5.0, 0, 0]), **GOOD) == ("valid", "")
    assert gate.update(0.3, make_transform(t=[10.5, 0, 0]), **GOOD) == (
        "withheld", "registration jumped 5.5 mm / 0.0 deg")
    assert gate.update(0.4, make_transform(t=[10.5, 0, 0]), **GOOD)[0] == "withheld"
    assert gate.update(0.5, make_transform(t=[10.5, 0, 0]), **GOOD) == ("valid", "")


def test_rotation_jump_at_the_limit_is_good_beyond_it_withholds():
    """A turn exactly at ``max_jump_deg`` passes; a larger one withholds (translation-free:
    reference point at the rotation centre)."""
    R = from_axis_angle([0, 0, 1], 3.0)
    gate = verified_gate(1, max_jump_deg=rotation_error_deg(np.eye(4), R))
    assert gate.update(0.1, R, **GOOD) == ("valid", "")
    status, reason = gate.update(0.2, from_axis_angle([0, 0, 1], 6.5), **GOOD)
    assert status == "withheld" and reason == "registration jumped 0.0 mm / 3.5 deg"


def test_a_small_turn_far_from_the_axis_is_a_translation_jump():
    """With the targets 200 mm from the rotation centre a 2 deg turn moves them ~7 mm: withheld."""
    gate = GuidanceGate(GateThresholds(recover_frames=1), ref_points_mri=[[200.0, 0.0, 0.0]])
    feed(gate, 1)
    status, reason = gate.update(0.1, from_axis_angle([0, 0, 1], 2.0), **GOOD)
    assert status == "withheld" and reason.startswith("registration jumped 7.0 mm")


# --------------------------------------------------------------------------------------------------
# Distrust (local_problem) and frame-only problems (frame_problem)


def test_a_local_problem_withholds_and_restarts_verification():
    """A distrust from the local refinement withholds with its own reason and restarts the count."""
    gate = verified_gate(3)
    assert gate.update(0.3, np.eye(4), **GOOD, local_problem="updates rejected") == (
        "withheld", "updates rejected")
    assert feed(gate, 2, t0=0.4) == ("withheld", "verifying registration: 2/3 good frames")
    assert feed(gate, 1, t0=0.6) == ("valid", "")


def test_a_local_problem_is_reported_before_the_gates_own():
    """When both the gate's checks and the refinement object, the refinement's reason is shown."""
    gate = GuidanceGate(GateThresholds(recover_frames=1))
    assert gate.update(0.0, None, **GOOD, local_problem="filter lost") == ("withheld", "filter lost")


def test_a_frame_problem_withholds_one_frame_of_a_verified_gate():
    """A frame-only problem withholds that frame; the next clean frame is shown at once."""
    gate = verified_gate(3)
    assert gate.update(0.3, np.eye(4), **GOOD, frame_problem="bound 3.1 mm > 2 mm") == (
        "withheld", "bound 3.1 mm > 2 mm")
    assert feed(gate, 1, t0=0.4) == ("valid", "")


def test_frame_problems_count_toward_the_verification_but_are_not_shown():
    """During verification, a frame withheld for a frame-only problem (too imprecise to draw, its
    checks passed) counts toward the k good frames and is itself withheld; one without bone edges
    does not count; the first frame without a problem once k are counted is shown."""
    gate = GuidanceGate(GateThresholds(recover_frames=3))
    assert feed(gate, 1) == ("withheld", "verifying registration: 1/3 good frames")
    assert gate.update(0.1, np.eye(4), 0.9, 0.5, False, frame_problem="bound") == ("withheld", "bound")
    assert gate._good_run == 1  # no bone edges: not counted
    for i in range(2):
        assert gate.update(0.2 + 0.1 * i, np.eye(4), **GOOD, frame_problem="bound") == ("withheld", "bound")
    assert gate._verified
    assert feed(gate, 1, t0=0.4) == ("valid", "")


def test_a_frame_problem_does_not_shorten_the_verification():
    """k - 1 counted frames and a frame-only problem leave the gate one frame short of shown."""
    gate = GuidanceGate(GateThresholds(recover_frames=3))
    feed(gate, 1)
    gate.update(0.1, np.eye(4), **GOOD, frame_problem="bound")
    assert feed(gate, 1, t0=0.2) == ("valid", "")
    gate = GuidanceGate(GateThresholds(recover_frames=3))
    gate.update(0.0, np.eye(4), **GOOD, frame_problem="bound")
    assert feed(gate, 1, t0=0.1) == ("withheld", "verifying registration: 2/3 good frames")


def test_a_distrust_outranks_a_frame_problem_and_restarts():
    """A frame with both a distrust and a frame-only problem shows the distrust and restarts."""
    gate = verified_gate(2)
    assert gate.update(0.2, np.eye(4), 0.1, 0.5, True, frame_problem="bound") == (
        "withheld", "registration fitness 0.10 < 0.50")
    assert feed(gate, 1, t0=0.3) == ("withheld", "verifying registration: 1/2 good frames")


def test_a_frame_problem_with_a_gate_problem_in_the_next_frame_still_restarts():
    """A frame-only problem does not shield the registration from a later distrust."""
    gate = verified_gate(2)
    gate.update(0.2, np.eye(4), **GOOD, frame_problem="bound")
    gate.update(0.3, np.eye(4), **GOOD, local_problem="updates rejected")
    assert feed(gate, 1, t0=0.4) == ("withheld", "verifying registration: 1/2 good frames")
