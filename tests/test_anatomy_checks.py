"""The anatomy plausibility checks (lpguide.integrity.anatomy) on a flat synthetic back.

The MRI (DICOM LPS, mm) is a patient lying prone whose skin is the plane y = 50 (posterior = +y),
sampled every 1 mm; the spine runs along z (cranial = +z). A probe on the back has its beam (image
+v) pointing anterior (-y) and its face centre on the skin. ``world_T_mri`` is the identity unless
a test turns it, so poses in ``world`` are poses in ``mri``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from lpguide.config import IntegrityLimits
from lpguide.geometry.transforms import from_axis_angle, make_transform
from lpguide.integrity.anatomy import (
    FramePlausibility,
    RegistrationIntegrity,
    check_registration,
    face_image_mm,
    probe_in_mri,
    targets_moved_mm,
)

SKIN_Y = 50.0
WIDTH = 40.0  # probe field width, mm
FACE = np.array([WIDTH / 2, 0.0, 0.0])
LIMITS = IntegrityLimits(max_probe_tilt_deg=60.0, max_skin_gap_mm=10.0, max_cranial_angle_deg=45.0)
#: image x -> mri x, image y (beam) -> mri -y (anterior), image z -> mri -z
IMAGE_AXES_IN_MRI = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T


def flat_skin(half_x: float = 30.0, half_z: float = 80.0) -> trimesh.Trimesh:
    """The plane y = SKIN_Y as a 1 mm grid of triangles."""
    x, z = np.arange(-half_x, half_x + 1), np.arange(-half_z, half_z + 1)
    X, Z = np.meshgrid(x, z, indexing="ij")
    v = np.column_stack([X.ravel(), np.full(X.size, SKIN_Y), Z.ravel()])
    nz = len(z)
    i = (np.arange(len(x) - 1)[:, None] * nz + np.arange(nz - 1)[None, :]).ravel()
    faces = np.vstack([np.column_stack([i, i + 1, i + nz]), np.column_stack([i + 1, i + nz + 1, i + nz])])
    return trimesh.Trimesh(v, faces, process=False)


@pytest.fixture(scope="module")
def plaus() -> FramePlausibility:
    return FramePlausibility(flat_skin(), FACE, LIMITS)


def probe(z: float = 0.0, lift_mm: float = 0.0, tilt_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """``world_T_image`` of a probe whose face centre is at (0, SKIN_Y + lift_mm, z), its beam
    tilted by ``tilt_deg`` about the spine's axis (z) from straight anterior, and turned by
    ``yaw_deg`` about its beam."""
    R = (from_axis_angle([0, 0, 1], tilt_deg)[:3, :3] @ from_axis_angle([0, 1, 0], yaw_deg)[:3, :3]
         @ IMAGE_AXES_IN_MRI)
    face = np.array([0.0, SKIN_Y + lift_mm, z])
    return make_transform(R, face - R @ FACE)


def sweep(z_from: float, z_to: float, n: int = 5, **kw) -> np.ndarray:
    """(n, 4, 4) probe poses moving along the spine from ``z_from`` to ``z_to``."""
    return np.stack([probe(z, **kw) for z in np.linspace(z_from, z_to, n)])


def limits(**kw) -> IntegrityLimits:
    return IntegrityLimits(**{"max_probe_tilt_deg": 60.0, "max_skin_gap_mm": 10.0,
                              "max_cranial_angle_deg": 45.0, **kw})


# --------------------------------------------------------------------------------------------------
# Probe geometry


def test_face_image_mm_is_the_middle_of_the_top_row():
    """The probe face centre is half the field width along u, on the top row (v = 0)."""
    assert np.array_equal(face_image_mm(SimpleNamespace(field_width_mm=38.0)), [19.0, 0.0, 0.0])


def test_probe_in_mri_places_the_face_and_the_beam_through_the_registration():
    """Under a registration shifted 10 mm along x, the face (on the world skin at x = 0) is at
    x = -10 in the MRI; the beam is unit and points anterior."""
    world_T_mri = make_transform(t=[10.0, 0.0, 0.0])
    faces, beams = probe_in_mri(world_T_mri, probe()[None], FACE)
    assert np.allclose(faces, [[-10.0, SKIN_Y, 0.0]])
    assert np.allclose(beams, [[0.0, -1.0, 0.0]])


def test_probe_in_mri_beams_are_unit_even_for_a_scaled_pose():
    """The beam direction is normalised: a pose whose image axes carry a 0.2 mm/px scale still
    gives a unit beam."""
    T = probe()
    T[:3, :3] *= 0.2
    _, beams = probe_in_mri(np.eye(4), T[None], FACE)
    assert np.allclose(beams, [[0.0, -1.0, 0.0]])


def test_measure_gives_tilt_and_skin_gap_per_image(plaus):
    """A probe on the skin: 0 deg, 0 mm; tilted 30 deg: 30 deg; lifted 7 mm off the back: 7 mm."""
    tilt, gap = plaus.measure(np.eye(4), np.stack([probe(), probe(tilt_deg=30.0), probe(lift_mm=7.0)]))
    assert np.allclose(tilt, [0.0, 30.0, 0.0], atol=1e-6)
    assert np.allclose(gap, [0.0, 0.0, 7.0], atol=1e-6)


def test_an_empty_skin_mesh_makes_every_face_as_far_as_the_origin(plaus):
    """Without skin vertices the skin is the single point at the origin (no crash)."""
    p = FramePlausibility(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)), FACE, LIMITS)
    _, gap = p.measure(np.eye(4), probe()[None])
    assert gap[0] == pytest.approx(SKIN_Y)


def test_skin_samples_include_the_triangle_centres():
    """The skin is sampled at its vertices and its triangle centres: a face over the middle of one
    large triangle is near the skin even when every vertex is far."""
    big = trimesh.Trimesh([[-300.0, SKIN_Y, -300.0], [300.0, SKIN_Y, -300.0], [0.0, SKIN_Y, 600.0]],
                          [[0, 1, 2]], process=False)
    p = FramePlausibility(big, FACE, LIMITS)
    _, gap = p.measure(np.eye(4), probe(z=0.0)[None])
    assert gap[0] == pytest.approx(0.0, abs=1e-6)


# --------------------------------------------------------------------------------------------------
# Per frame


def test_a_probe_on_the_back_is_plausible(plaus):
    """The probe on the skin, beam anterior, under the right registration: no problem."""
    assert plaus.problem(np.eye(4), probe()) == ""


def test_a_spine_flipped_about_its_axis_is_implausible_for_a_frame(plaus):
    """Turning the registration 180 deg about the spine puts the beam posterior: 180 deg."""
    flipped = from_axis_angle([0, 0, 1], 180.0)
    assert plaus.problem(flipped, probe()) == (
        "implausible registration: the probe's beam is 180 deg from the spine's posterior "
        "(limit 60 deg)")


def test_a_probe_deep_in_the_body_is_implausible_for_a_frame(plaus):
    """A registration that puts the probe face 20 mm under the skin fails the skin check."""
    assert plaus.problem(np.eye(4), probe(lift_mm=-20.0)) == (
        "implausible registration: the probe face lies 20 mm from the MRI skin (limit 10 mm)")


def test_problem_of_limits_are_inclusive(plaus):
    """A tilt or a gap exactly at its limit passes; just past it fails."""
    assert plaus.problem_of(60.0, 10.0) == ""
    assert plaus.problem_of(60.01, 0.0).startswith("implausible registration: the probe's beam")
    assert plaus.problem_of(0.0, 10.01).startswith("implausible registration: the probe face")


def test_the_tilt_is_reported_before_the_gap(plaus):
    """When both fail, the frame's problem names the tilt (checked first)."""
    assert "beam is 90 deg" in plaus.problem_of(90.0, 30.0)


# --------------------------------------------------------------------------------------------------
# Over the registration sweep


def test_the_right_registration_of_a_sweep_passes_and_reports_its_measures(plaus):
    """A sweep along the back from L1 to L5 under the true registration: ok, tilt 0, gap 0,
    cranial angle 0 against the declared sweep direction."""
    lm = {"L1": [0.0, 0.0, 60.0], "L5": [0.0, 0.0, -60.0]}
    r = check_registration(np.eye(4), sweep(60.0, -60.0), plaus, landmarks_mri=lm,
                           sweep={"from": "L1", "to": "L5"})
    assert r.ok and r.problems == [] and r.warnings == []
    assert r.details == {"probe_tilt_deg_median": 0.0, "skin_gap_mm_median": 0.0, "cranial_angle_deg": 0.0}
    assert r.problem == ""
    assert r.to_dict() == {"ok": True, "problems": [], "warnings": [], **r.details}


def test_no_usable_frame_only_warns():
    """Without tracked registration frames nothing can be checked: a warning, no problem."""
    r = check_registration(np.eye(4), np.zeros((0, 4, 4)), FramePlausibility(flat_skin(), FACE, LIMITS))
    assert r.ok and r.details == {}
    assert r.warnings == ["no registration frame with a usable pose: the anatomy checks were not made"]


def test_the_median_over_the_sweep_decides_not_one_odd_frame(plaus):
    """One frame of three tilted 90 deg does not fail the sweep; two of three do."""
    one = np.stack([probe(10.0), probe(0.0, tilt_deg=90.0), probe(-10.0)])
    assert check_registration(np.eye(4), one, plaus).ok
    two = np.stack([probe(10.0, tilt_deg=90.0), probe(0.0, tilt_deg=90.0), probe(-10.0)])
    r = check_registration(np.eye(4), two, plaus)
    assert r.problems == [
        "implausible registration: over the sweep the probe's beam is 90 deg from the registered "
        "spine's posterior (limit 60 deg): the spine is flipped or turned"]
    assert r.details["probe_tilt_deg_median"] == 90.0


def test_sweep_tilt_limit_is_inclusive():
    """A sweep tilted exactly at the limit passes; a limit just below the tilt fails it."""
    skin = flat_skin()
    poses = sweep(10.0, -10.0, 3, tilt_deg=50.0)
    tilt = float(np.median(FramePlausibility(skin, FACE, LIMITS).measure(np.eye(4), poses)[0]))
    assert check_registration(np.eye(4), poses, FramePlausibility(skin, FACE, limits(max_probe_tilt_deg=tilt))).ok
    assert not check_registration(np.eye(4), poses,
                                  FramePlausibility(skin, FACE, limits(max_probe_tilt_deg=tilt - 0.01))).ok


def test_a_sweep_off_the_skin_is_implausible(plaus):
    """A registration 15 mm off the back (the probe in the air) fails; its gap is reported."""
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3, lift_mm=15.0), plaus)
    assert r.problems == ["implausible registration: over the sweep the probe face lies 15 mm from the "
                          "registered MRI's skin (limit 10 mm)"]
    assert r.details["skin_gap_mm_median"] == 15.0
    assert r.problem == r.problems[0]


def test_sweep_gap_limit_is_inclusive(plaus):
    """A sweep exactly at the gap limit (10 mm) passes."""
    assert check_registration(np.eye(4), sweep(10.0, -10.0, 3, lift_mm=10.0), plaus).ok


def test_measures_are_rounded_for_the_report(plaus):
    """Tilt is reported to 0.1 deg, the gap to 0.01 mm, the cranial angle to 0.1 deg."""
    lm = {"L1": [0.0, 0.0, 60.0], "L5": [0.0, 0.0, -60.0]}
    caps = {"L1": [0.0, 0.0, 60.0], "L5": [0.0, 3.0, -60.0]}  # a 1.43 deg slant
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3, lift_mm=3.456, tilt_deg=12.34), plaus,
                           landmarks_us=caps, landmarks_mri=lm)
    assert r.details["probe_tilt_deg_median"] == 12.3
    assert r.details["skin_gap_mm_median"] == pytest.approx(3.46, abs=1e-12)
    assert r.details["cranial_angle_deg"] == 1.4


def test_both_problems_are_listed_and_joined(plaus):
    """A flipped spine off the skin: both problems, joined with '; ' in :attr:`problem`."""
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3, lift_mm=30.0, tilt_deg=180.0), plaus)
    assert len(r.problems) == 2 and not r.ok
    assert r.problem == r.problems[0] + "; " + r.problems[1]
    assert r.to_dict()["ok"] is False


def test_integrity_without_problems_is_ok():
    """A fresh outcome has no problems and is ok; one problem makes it not ok."""
    r = RegistrationIntegrity()
    assert r.ok and r.problem == ""
    r.problems.append("x")
    assert not r.ok and r.problem == "x"


# --------------------------------------------------------------------------------------------------
# Cranial direction


MRI_LM = {"T12": [0.0, 0.0, 90.0], "L1": [0.0, 0.0, 60.0], "L2": [0.0, 0.0, 30.0],
          "L4": [0.0, 0.0, -30.0], "L5": [0.0, 0.0, -60.0]}


def test_captures_running_the_right_way_pass(plaus):
    """Captures of T12 and L4 where the MRI has them (cranial = +z): angle 0, ok."""
    caps = {"L4": [0.0, 0.0, -30.0], "T12": [0.0, 0.0, 90.0]}
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=MRI_LM)
    assert r.ok and r.details["cranial_angle_deg"] == 0.0


def test_captures_running_the_wrong_way_fail(plaus):
    """Captures whose T12 lies caudal of L4 run against the registered spine: 180 deg, a problem
    naming the cranial-most and caudal-most captures."""
    caps = {"T12": [0.0, 0.0, -90.0], "L4": [0.0, 0.0, 30.0]}  # T12 captured caudal of L4
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=MRI_LM)
    assert r.problems == ["implausible registration: the registered spine runs 180 deg from the cranial "
                          "direction of landmark captures T12 and L4 (limit 45 deg)"]


def test_cranial_angle_measured_through_the_registration(plaus):
    """The MRI's cranial direction is turned by ``world_T_mri``: captures along world +x agree
    with a registration that turns mri +z onto world +x."""
    T = from_axis_angle([0, 1, 0], 90.0)  # mri +z -> world +x
    caps = {"L1": [60.0, 0.0, 0.0], "L4": [-30.0, 0.0, 0.0]}
    poses = np.stack([T @ probe(z) for z in (10.0, 0.0, -10.0)])
    r = check_registration(T, poses, plaus, landmarks_us=caps, landmarks_mri=MRI_LM)
    assert r.details["cranial_angle_deg"] == 0.0 and r.ok


def test_the_outermost_captures_decide_not_the_middle_one(plaus):
    """With three captures the direction is from the cranial-most to the caudal-most: a middle
    capture 60 mm off to the side does not matter."""
    caps = {"L2": [60.0, 0.0, 30.0], "L1": [0.0, 0.0, 60.0], "L5": [0.0, 0.0, -60.0]}
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=MRI_LM)
    assert r.ok and r.details["cranial_angle_deg"] == 0.0


def test_captures_without_an_mri_landmark_are_ignored(plaus):
    """Only captures of levels the MRI has count: one common level is not enough, a warning."""
    caps = {"L1": [0.0, 0.0, 60.0], "L3": [0.0, 0.0, 0.0]}  # the MRI has no L3
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=MRI_LM)
    assert r.ok and r.details["cranial_angle_deg"] is None
    assert r.warnings == ["the registered spine's cranial direction was not checked (no two landmark "
                          "captures and no protocol.registration_sweep in session.json)"]


def test_cranial_limit_is_inclusive():
    """Captures at right angles to the registered spine pass a 90 deg limit and fail one just
    below it."""
    caps = {"L1": [60.0, 0.0, 0.0], "L5": [0.0, 0.0, 0.0]}  # captured cranial direction: +x
    skin = flat_skin()
    for lim, ok in ((90.0, True), (89.99, False)):
        r = check_registration(np.eye(4), sweep(10.0, -10.0, 3),
                               FramePlausibility(skin, FACE, limits(max_cranial_angle_deg=lim)),
                               landmarks_us=caps, landmarks_mri=MRI_LM)
        assert r.ok is ok and r.details["cranial_angle_deg"] == 90.0


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_captures_at_one_point_give_no_direction_and_fail(plaus):
    """Two captures at the same place have no direction: the check fails rather than passes (and
    without dividing by the zero length)."""
    caps = {"L1": [0.0, 0.0, 0.0], "L4": [0.0, 0.0, 0.0]}
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=MRI_LM)
    assert not r.ok and r.details["cranial_angle_deg"] is not None
    assert "landmark captures L1 and L4" in r.problem


def test_the_direction_check_works_at_any_scale(plaus):
    """Captures and MRI landmarks only 0.5 mm apart still have a direction: right is right."""
    caps = {"L1": [0.0, 0.0, 0.5], "L4": [0.0, 0.0, 0.0]}
    lm = {"L1": [0.0, 0.0, 0.3], "L4": [0.0, 0.0, -0.2]}
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=lm)
    assert r.ok and r.details["cranial_angle_deg"] == 0.0


@pytest.mark.parametrize("sign, angle", [(1.0, 0.0), (-1.0, 180.0)])
def test_parallel_directions_give_exact_angles_despite_rounding(plaus, sign, angle):
    """Captured and registered directions exactly (anti)parallel give 0 (180) deg, although their
    computed cosine rounds to just past +-1."""
    a = np.array([-26.8, 18.1, 65.2])
    b = sign * 3.0 * a
    assert abs(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))) > 1.0  # the rounding this is about
    caps = {"L1": a, "L4": [0.0, 0.0, 0.0]}
    lm = {"L1": b, "L4": [0.0, 0.0, 0.0]}
    r = check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=lm)
    assert r.details["cranial_angle_deg"] == angle and r.ok is (angle == 0.0)


def test_mri_landmarks_at_one_point_give_no_direction_and_fail(plaus):
    """An MRI whose two landmarks coincide gives no registered direction: the check fails."""
    caps = {"L1": [0.0, 0.0, 60.0], "L4": [0.0, 0.0, -30.0]}
    lm = {"L1": [0.0, 0.0, 5.0], "L4": [0.0, 0.0, 5.0]}
    assert not check_registration(np.eye(4), sweep(10.0, -10.0, 3), plaus, landmarks_us=caps, landmarks_mri=lm).ok


def test_the_sweep_direction_is_checked_without_captures(plaus):
    """Without two captures the declared sweep (L1 to L5: caudal) is checked against the probe's
    travel: travelling caudally passes, travelling cranially fails naming the sweep."""
    decl = {"from": "L1", "to": "L5"}
    assert check_registration(np.eye(4), sweep(40.0, -40.0), plaus, landmarks_mri=MRI_LM, sweep=decl).ok
    r = check_registration(np.eye(4), sweep(-40.0, 40.0), plaus, landmarks_mri=MRI_LM, sweep=decl)
    assert r.details["cranial_angle_deg"] == 180.0
    assert r.problems == ["implausible registration: the registered spine runs 180 deg from the cranial "
                          "direction of the registration sweep from L1 to L5 (limit 45 deg)"]


def test_the_sweep_travel_is_that_of_the_probe_face(plaus):
    """The travel is measured at the probe face: turning the probe about its beam moves the image
    origin cranially (by 2 x 20 sin 60 mm) while the face itself moves 4 mm caudally: it passes."""
    a, b = probe(2.0, yaw_deg=-60.0), probe(-2.0, yaw_deg=60.0)
    assert b[2, 3] - a[2, 3] > 20.0  # the image origin travels cranially
    r = check_registration(np.eye(4), np.stack([a, b]), plaus, landmarks_mri=MRI_LM,
                           sweep={"from": "L1", "to": "L5"})
    assert r.ok and r.details["cranial_angle_deg"] == 0.0


def test_the_travel_is_from_the_first_frame_to_the_farthest(plaus):
    """The travel is from the first frame to the one farthest from it, whatever the frames in
    between do; a sweep that comes back (L1 -> L5 -> L1) counts by its way out."""
    decl = {"from": "L1", "to": "L5"}
    poses = np.stack([probe(20.0), probe(60.0), probe(-60.0), probe(-20.0)])
    assert check_registration(np.eye(4), poses, plaus, landmarks_mri=MRI_LM, sweep=decl).ok
    poses = np.stack([probe(-20.0), probe(-60.0), probe(60.0), probe(40.0)])  # farthest: 60, cranial
    r = check_registration(np.eye(4), poses, plaus, landmarks_mri=MRI_LM, sweep=decl)
    assert not r.ok and r.details["cranial_angle_deg"] == 180.0
    there_and_back = np.stack([probe(z) for z in (60.0, 0.0, -60.0, 0.0, 58.0)])
    r = check_registration(np.eye(4), there_and_back, plaus, landmarks_mri=MRI_LM, sweep=decl)
    assert r.ok and r.details["cranial_angle_deg"] == 0.0
    back_and_there = np.stack([probe(z) for z in (-60.0, 0.0, 60.0, 0.0, -58.0)])  # L5 -> L1 -> L5
    r = check_registration(np.eye(4), back_and_there, plaus, landmarks_mri=MRI_LM, sweep=decl)
    assert not r.ok and r.details["cranial_angle_deg"] == 180.0


@pytest.mark.parametrize("decl, lm, n", [
    ({"from": "L1", "to": "L3"}, MRI_LM, 3),  # the MRI has no L3
    ({"from": "L3", "to": "L5"}, MRI_LM, 3),
    ({"from": "L1", "to": "L5"}, None, 3),  # no MRI landmarks
    ({"from": "L1", "to": "L5"}, MRI_LM, 1),  # one frame: no travel
    (None, MRI_LM, 3),
])
def test_no_sweep_check_without_its_levels_or_travel(plaus, decl, lm, n):
    """The sweep check needs both declared levels in the MRI and two frames; else a warning."""
    r = check_registration(np.eye(4), sweep(-40.0, 40.0, n), plaus, landmarks_mri=lm, sweep=decl)
    assert r.ok and r.details["cranial_angle_deg"] is None and len(r.warnings) == 1


def test_captures_outrank_the_sweep(plaus):
    """With two captures the sweep is not used: right captures pass a sweep travelling the wrong way."""
    caps = {"L1": [0.0, 0.0, 60.0], "L4": [0.0, 0.0, -30.0]}
    r = check_registration(np.eye(4), sweep(-40.0, 40.0), plaus, landmarks_us=caps, landmarks_mri=MRI_LM,
                           sweep={"from": "L1", "to": "L5"})
    assert r.ok


# --------------------------------------------------------------------------------------------------
# targets_moved_mm


def test_targets_moved_is_the_largest_displacement():
    """A 2 deg turn about the origin moves the target 100 mm out the most."""
    b = from_axis_angle([0, 0, 1], 2.0)
    P = np.array([[0.0, 0, 0], [100.0, 0, 0], [10.0, 0, 0]])
    assert targets_moved_mm(np.eye(4), b, P) == pytest.approx(200.0 * np.sin(np.radians(1.0)))
    assert targets_moved_mm(np.eye(4), b, np.zeros((0, 3))) == 0.0


def test_the_cranial_direction_from_integer_lists_and_none_without_levels():
    """Landmarks as JSON gives them (plain lists, here integers) measure the same angle; without
    two captures or a declared sweep there is no angle and no source."""
    from lpguide.integrity.anatomy import _cranial

    faces = np.zeros((0, 3))
    caps = {"L1": [0, 0, 60], "L4": [0, 0, -30]}
    mri = {"L1": [0, 0, 60], "L4": [0, 0, -30]}
    assert _cranial(np.eye(4), caps, mri, None, faces) == (0.0, "landmark captures L1 and L4")
    turned = from_axis_angle([1, 0, 0], 90.0)
    angle, _ = _cranial(turned, caps, mri, None, faces)
    assert angle == pytest.approx(90.0)
    assert _cranial(np.eye(4), {"L1": [0, 0, 60]}, mri, None, faces) == (None, "")


def test_a_correction_whose_refinement_slides_back_keeps_the_hypothesis(monkeypatch):
    """The better hypothesis is refined again on the whole cloud before it is taken; when that
    refinement slides back toward the wrong registration (seen under posture change, where no
    rigid answer fits well) and fits worse than the hypothesis did, the hypothesis is kept as its
    own refinement left it, not the slid-back answer."""
    import lpguide.pipeline as P
    from lpguide.calibration import ProbeCalibration
    from lpguide.config import PipelineConfig
    from lpguide.registration.alternatives import Alternative, AlternativesReport
    from lpguide.registration.result import RegistrationResult

    g = np.linspace(-40, 40, 60)
    x, y = np.meshgrid(g, g)
    surf = np.c_[x.ravel(), y.ravel(), (3 * np.sin(x / 4) + 2 * np.cos(y / 5)).ravel()]
    normals = np.tile([0.0, 0.0, 1.0], (len(surf), 1))
    cloud = surf[::3]  # the truth: world_T_mri = identity
    wrong = make_transform(t=[6.0, 0.0, 0.0])
    good = AlternativesReport(0.9, None)
    bad = AlternativesReport(0.3, None, problem="registration is not the best fit: ...",
                             better=Alternative("shift +1 level", np.eye(4), 0.9, 6.0, None, False))
    anatomy = SimpleNamespace(problems=[], warnings=[], to_dict=lambda: {})

    def verify_once(T, *args):
        return ([] if np.allclose(T, np.eye(4)) else [bad.problem]), [], anatomy, \
            (good if np.allclose(T, np.eye(4)) else bad)

    def slides_back(*a, **k):
        return RegistrationResult(wrong.copy(), 0.3, 1.5, 10, "icp", 0.0)

    monkeypatch.setattr(P, "_verify_once", verify_once)
    monkeypatch.setattr(P, "icp", slides_back)
    reg = RegistrationResult(wrong.copy(), 0.3, 1.5, 10, "robust", 0.0)
    out, integrity = P.verify_registration(reg, cloud, (surf, normals), trimesh.creation.box((10, 10, 10)),
                                           None, {}, np.tile(np.eye(4), (3, 1, 1)), None,
                                           ProbeCalibration(), PipelineConfig())
    np.testing.assert_allclose(out.world_T_mri, np.eye(4))
    assert integrity["ok"] and integrity["corrected"]["hypothesis"] == "shift +1 level"
    assert out.fitness > 0.9  # the kept hypothesis' own fit, not the slid-back one's
