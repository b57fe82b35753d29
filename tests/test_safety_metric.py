"""The safety metric (lpguide.evaluation.safety) on a small synthetic scene, without shared data.

The scene is built so that the MRI frame is the true image frame of every frame (true
``world_T_mri`` and true ``world_T_image`` both the identity): an MRI point ``(x, y, z)`` mm is at
image mm ``(u, v) = (x, y)``, ``z`` out of the plane. The image is 50 mm wide and 40 mm deep
(0.5 mm pixels); the skin is its top row (v = 0).

- level ``"A"``: target at (20, 30, 1), a fan of 25 in-plane paths up to the skin every 5 deg
  from -60 to +60 deg (0 = straight up, positive toward +u), plus 4 paths leaving the plane;
- level ``"B"``: target at (20, 30, -40), 41 mm out of the plane (never drawn);
- the bone: a 10 x 8 x 10 mm box centred at (32, 12, 0), up and to the right of target A, which
  blocks the fan's paths from about +18 to +50 deg.

A frame's estimate ``world_T_mri_after`` = ``S`` then draws every MRI point ``p`` truly at
``S p``: the identity draws everything where it truly is.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from lpguide.calibration import ProbeCalibration, markers_in_world
from lpguide.evaluation.safety import (
    PATHS_PER_LEVEL,
    SAFETY_MARGIN_MM,
    _crosses,
    drawn_bound,
    drawn_levels,
    drawn_spare,
    score_safety,
)
from lpguide.evaluation.truth import Truth
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import from_axis_angle, make_transform
from lpguide.guidance.regions import SafeRegion

#: markers whose own frame is the probetip frame and the image frame (so that a tracked pose of
#: round numbers is reconstructed exactly from its markers)
CALIB = ProbeCalibration(markers_probetip=np.array([[2.0, 0.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0]]),
                         probetip_T_image=np.eye(4), image_size_px=(100, 80), field_width_mm=50.0,
                         depth_mm=40.0)
NO_DATASET = Path(__file__).parent / "no-such-dataset"  # a truth without truth/landmarks.json
TARGET_A = np.array([20.0, 30.0, 1.0])
TARGET_B = np.array([20.0, 30.0, -40.0])
FAN_DEG = np.arange(-60.0, 60.1, 5.0)


def _bone_mesh() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=[10.0, 8.0, 10.0])
    box.apply_translation([32.0, 12.0, 0.0])
    return box


BONE = MeshScene(_bone_mesh())


def make_region(level: str, target: np.ndarray, spare_mm: np.ndarray | None = None) -> SafeRegion:
    """The level's region: the in-plane fan (``FAN_DEG``) and 4 paths up to the skin ending 2.5
    and 3 mm to either side of the image plane z = 0; safe where the path misses the bone."""
    a = np.radians(FAN_DEG)
    fan = np.column_stack([np.sin(a), -np.cos(a), np.zeros_like(a)])
    t_fan = target[1] / np.cos(a)  # to the skin at v = 0
    ends = target + t_fan[:, None] * fan
    off = np.array([[target[0], 0.0, z] for z in (2.5, -2.5, 3.0, -3.0)])
    ends = np.vstack([ends, off])
    d = ends - target
    t_skin = np.linalg.norm(d, axis=1)
    d = d / t_skin[:, None]
    t_bone, _ = BONE.first_hit(np.broadcast_to(target, d.shape), d)
    safe = t_bone > t_skin
    up = np.array([0.0, -1.0, 0.0])
    return SafeRegion(level=level, target=np.asarray(target, float), directions=d, safe=safe, t_skin=t_skin,
                      t_bone=t_bone, ends=ends, clearance_mm=1.0, max_angle_deg=60.0, axis=-up,
                      cone_half_angle_deg=15.0, cone_axis=up, recommended_direction=up,
                      recommended_entry=np.array([target[0], 0.0, target[2]]), depth_mm=float(target[1]),
                      cephalad_deg=0.0, left_deg=0.0,
                      spare_mm=None if spare_mm is None else np.where(safe, spare_mm, -1.0))


IN_PLANE_A = len(FAN_DEG) + 2  # the fan and the two paths ending 2.5 mm from the plane
REGIONS = {"A": make_region("A", TARGET_A), "B": make_region("B", TARGET_B)}
SAFE_DRAWN_A = int(REGIONS["A"].safe[:IN_PLANE_A].sum())


def about_target(deg: float, axis=(0, 0, 1), centre=TARGET_A) -> np.ndarray:
    """A turn by ``deg`` about ``axis`` through ``centre`` (the estimate's error)."""
    return make_transform(t=centre) @ from_axis_angle(axis, deg) @ make_transform(t=-np.asarray(centre))


class Scene:
    """``n`` dynamic frames at the true image pose ``poses[i]`` (default identity), tracked there
    too unless ``tracked`` says otherwise; truth ``world_T_mri`` the identity."""

    def __init__(self, n: int, poses=None, tracked=None, true_targets=None):
        poses = np.stack([np.eye(4)] * n) if poses is None else np.asarray(poses, float)
        tracked = poses if tracked is None else np.asarray(tracked, float)
        self.ds = SimpleNamespace(positions_mm=np.stack([markers_in_world(T, CALIB) for T in tracked]))
        self.truth = Truth(dataset=NO_DATASET, frames={"world_T_mri": np.stack([np.eye(4)] * n),
                                                               "world_T_probetip": poses})
        if true_targets is not None:
            self.truth.true_targets = lambda mri, **_: {k: true_targets.get(k, v) for k, v in mri.items()}
        self.n = n

    def score(self, estimates=None, status=None, regions=REGIONS, recover_frames=1,
              margin_mm=SAFETY_MARGIN_MM, paths_per_level=PATHS_PER_LEVEL, bone=BONE, **est):
        """The safety scores with per-frame estimates (default identity) and status (default all
        shown, False: no ``status`` key); ``est`` adds keys of ``estimates.npz``."""
        n = self.n
        e = {"dynamic_rows": np.arange(n),
             "world_T_mri_after": np.stack([np.eye(4)] * n) if estimates is None else np.asarray(estimates, float),
             **est}
        if status is not False:
            e["status"] = np.array(["valid"] * n if status is None else status)
        return score_safety(self.ds, e, self.truth, regions, CALIB, bone, recover_frames=recover_frames,
                            margin_mm=margin_mm, paths_per_level=paths_per_level)


def test_the_scene_is_as_described():
    """Check of the test's own construction: the fan is blocked on its right, straight up is safe."""
    a = REGIONS["A"]
    blocked = FAN_DEG[~a.safe[: len(FAN_DEG)]]
    assert blocked.min() >= 15.0 and blocked.max() <= 50.0 and len(blocked) >= 4
    assert a.safe[list(FAN_DEG).index(0.0)]
    assert a.safe[len(FAN_DEG):].all()


# --------------------------------------------------------------------------------------------------
# Target error and the margin


def test_drawn_where_it_truly_is_is_safe():
    """The identity estimate: no target error, every safe in-plane path of A drawn, none through bone."""
    s = Scene(3).score()
    assert s.shown.all() and not s.unsafe.any()
    assert np.allclose(s.target_error_mm, 0.0, atol=1e-9)
    assert np.array_equal(s.drawn_paths, [SAFE_DRAWN_A] * 3)
    assert np.array_equal(s.bone_paths, [0, 0, 0]) and not s.path_hits_bone.any()
    assert s.bone_paths.dtype.kind == s.drawn_paths.dtype.kind == "i"  # counts
    m = s.metrics
    assert m["unsafe_frames_shown"] == 0 and m["n_frames_shown"] == 3
    assert m["drawn_bone_path_fraction"] == 0.0 and m["recommended_paths_through_bone"] == 0
    assert m["safety_margin_mm"] == SAFETY_MARGIN_MM == 2.0


@pytest.mark.parametrize("mm, unsafe", [(2.5, True), (1.5, False), (-2.5, True)])
def test_a_shown_target_off_by_more_than_the_margin_is_unsafe(mm, unsafe):
    """Drawn 2.5 mm off (out of the plane, so that no drawn path moves) is unsafe; 1.5 mm is not."""
    s = Scene(1).score([make_transform(t=[0.0, 0.0, mm])])
    assert s.target_error_mm[0] == pytest.approx(abs(mm))
    assert bool(s.unsafe[0]) is unsafe
    assert s.metrics["unsafe_frames_shown"] == int(unsafe)


def test_an_error_exactly_at_the_margin_is_safe():
    """The margin is inclusive: an error equal to it is safe, one above it is not."""
    scene = Scene(1)
    err = scene.score([make_transform(t=[0.0, 0.0, 1.7])]).target_error_mm[0]
    at = scene.score([make_transform(t=[0.0, 0.0, 1.7])], margin_mm=err)
    below = scene.score([make_transform(t=[0.0, 0.0, 1.7])], margin_mm=err - 1e-6)
    assert not at.unsafe[0] and below.unsafe[0]
    assert at.metrics["safety_margin_mm"] == err


def test_the_frames_figure_is_its_nearest_targets():
    """A turn about target A (1 mm from the plane) moves B (41 mm out) by ~3.6 mm: the frame is
    judged by A, the target the clinician aims at in this image: error 0, safe."""
    turn = about_target(5.0, axis=(1, 0, 0))
    s = Scene(1).score([turn])
    assert s.target_error_mm[0] == pytest.approx(0.0, abs=1e-9)
    assert not s.unsafe[0]


def test_the_nearest_target_is_nearest_in_the_true_image():
    """With the true image plane through B (the probe moved 40 mm along z, tracked there too), B
    is the nearest target: a turn about A that moves B is unsafe."""
    pose = make_transform(t=[0.0, 0.0, -40.0])
    turn = about_target(5.0, axis=(1, 0, 0))
    s = Scene(1, poses=[pose]).score([turn])
    assert s.target_error_mm[0] == pytest.approx(41.0 * 2 * np.sin(np.radians(2.5)), rel=1e-6)
    assert s.unsafe[0]


def test_the_error_is_against_the_true_target_when_the_spine_flexed():
    """When the truth's target differs from the MRI's (a posture change), drawing the MRI's target
    exactly is wrong by the difference."""
    s = Scene(1, true_targets={"A": TARGET_A + [0.0, 3.0, 0.0]}).score()
    assert s.target_error_mm[0] == pytest.approx(3.0)
    assert s.unsafe[0]


def test_a_tracking_error_is_part_of_the_error():
    """The frame tracked 3 mm off its true pose, with an estimate that does not absorb it: the
    drawing is 3 mm off in the patient."""
    s = Scene(1, tracked=[make_transform(t=[0.0, 0.0, 3.0])]).score()
    assert s.target_error_mm[0] == pytest.approx(3.0)
    assert s.unsafe[0]


def test_shown_without_an_estimate_is_wrong_by_definition():
    """A shown frame with a NaN estimate has an infinite error: unsafe; the next frame is scored."""
    s = Scene(2).score([np.full((4, 4), np.nan), np.eye(4)])
    assert np.isinf(s.target_error_mm[0]) and s.unsafe[0] and not s.unsafe[1]
    assert s.drawn_paths[0] == 0 and s.drawn_paths[1] == SAFE_DRAWN_A
    assert s.metrics["shown_target_error_mm_max"] is None  # inf is not a number to report
    assert s.metrics["shown_target_error_mm_p95"] == 0.0  # over the finite errors


def test_withheld_frames_are_never_unsafe_and_not_scored():
    """A withheld frame drawn 30 mm off is not shown: not unsafe, no error, no paths."""
    s = Scene(2).score([make_transform(t=[30.0, 0, 0])] * 2, status=["withheld", "valid"])
    assert list(s.shown) == [False, True]
    assert np.isnan(s.target_error_mm[0]) and not s.unsafe[0] and s.drawn_paths[0] == 0
    assert s.unsafe[1]
    assert s.metrics["n_frames_shown"] == 1 and s.metrics["unsafe_frames_shown"] == 1


def test_without_a_status_nothing_was_shown():
    """An estimates file without ``status`` showed nothing."""
    s = Scene(2).score(status=False)
    assert not s.shown.any() and s.metrics["n_frames_shown"] == 0
    assert s.metrics["shown_target_error_mm_p95"] is None and s.metrics["shown_target_error_mm_max"] is None
    assert s.metrics["drawn_bone_path_fraction"] is None


def test_without_regions_only_paths_are_missing():
    """A run without safe regions has no target error to measure and no paths: a shown frame is safe."""
    s = Scene(1).score(regions={}, margin_mm=0.5)  # whatever the margin
    assert np.isnan(s.target_error_mm[0]) and not s.unsafe[0] and s.drawn_paths[0] == 0


# --------------------------------------------------------------------------------------------------
# Drawn paths through bone


def test_a_fan_turned_into_the_bone_has_drawn_paths_through_it():
    """Turned 10 deg about target A (no target error), the drawn safe paths next to the bone
    truly cross it: the frame is unsafe though its target is right and its recommended (vertical)
    path stays clear."""
    s = Scene(1).score([about_target(10.0)])
    assert s.target_error_mm[0] == pytest.approx(0.0, abs=1e-9)
    assert s.bone_paths[0] > 0 and not s.path_hits_bone[0]
    assert s.unsafe[0]
    assert s.metrics["drawn_bone_path_fraction"] == round(s.bone_paths[0] / s.drawn_paths[0], 5)


def test_the_bone_path_fraction_is_over_all_sampled_paths_of_the_run():
    """One frame drawn right (20 paths clear), one turned 5 deg (1 of its 19 paths through bone):
    1 / 39 of the drawn paths, reported to 5 decimals."""
    s = Scene(2).score([np.eye(4), about_target(5.0)])
    assert list(s.bone_paths) == [0, 1] and list(s.drawn_paths) == [20, 19]
    assert s.metrics["drawn_bone_path_fraction"] == 0.02564


def test_a_drawn_recommended_path_through_bone_is_counted():
    """Turned 35 deg, the drawn vertical path truly runs through the bone."""
    s = Scene(2).score([np.eye(4), about_target(35.0)])
    assert list(s.path_hits_bone) == [False, True] and s.unsafe[1]
    assert s.metrics["recommended_paths_through_bone"] == 1


def test_the_drawn_line_is_checked_in_the_image_plane():
    """The drawn line lies in the image plane (z = 0), though target A is 1 mm out of it: a true
    bone starting 0.5 mm beside the plane is not on the line, turned 35 deg into its shadow."""
    beside = trimesh.creation.box(extents=[10.0, 8.0, 5.0])
    beside.apply_translation([32.0, 12.0, 3.0])  # z from 0.5 to 5.5 mm
    s = Scene(1).score([about_target(35.0)], bone=MeshScene(beside))
    assert not s.path_hits_bone[0]
    assert s.bone_paths[0] > 0  # the sampled paths (at z = 1 mm, like A) do meet it


def test_segments_cross_the_bone_only_between_their_ends():
    """A segment through the bone crosses it; one stopping 1 mm short does not; a 0.5 mm segment
    across the surface does; a segment of no length does not."""
    x0 = 27.0  # the bone box's left face, at v = 12, z = 0
    a = np.array([[x0 - 10.0, 12, 0], [x0 - 3.0, 12, 0], [x0 - 0.25, 12, 0], [x0 - 1.0, 12, 0]])
    b = np.array([[x0 + 10.0, 12, 0], [x0 - 1.0, 12, 0], [x0 + 0.25, 12, 0], [x0 - 1.0, 12, 0]])
    assert list(_crosses(BONE, a, b)) == [True, False, True, False]


def test_a_recommended_path_through_bone_alone_makes_a_frame_unsafe():
    """With only the vertical path in the region (the fan out of view), a drawing turned 35 deg
    is unsafe only through the drawn path."""
    a = REGIONS["A"]
    only_up = SafeRegion(**{**a.__dict__, "safe": np.isin(np.arange(len(a.safe)), [list(FAN_DEG).index(0.0)])})
    s = Scene(1).score([about_target(35.0)], regions={"A": only_up}, paths_per_level=0)
    assert s.path_hits_bone[0] and s.bone_paths[0] == 0 and s.unsafe[0]


def test_paths_are_sampled_evenly_across_the_fan():
    """With 3 paths per level the first, middle and last drawn paths of the fan are sampled.
    Turned -40 deg, only the fan's last safe path (+60 deg, drawn at +20 deg) truly crosses the
    bone: the sample must include it."""
    a = REGIONS["A"]
    fan_only = SafeRegion(**{**a.__dict__, "safe": a.safe & (np.arange(len(a.safe)) < len(FAN_DEG))})
    every = Scene(1).score([about_target(-40.0)], regions={"A": fan_only})
    assert every.bone_paths[0] == 1 and not every.path_hits_bone[0]
    assert every.unsafe[0]  # one drawn path through bone is enough
    three = Scene(1).score([about_target(-40.0)], regions={"A": fan_only}, paths_per_level=3)
    assert three.drawn_paths[0] == 3 and three.bone_paths[0] == 1


def test_the_sample_includes_the_first_path_of_the_fan():
    """A true bone the MRI did not have, crossing only the fan's first path (-60 deg): drawn
    right, that path is sampled among 3 and found through bone."""
    a = REGIONS["A"]
    fan_only = SafeRegion(**{**a.__dict__, "safe": a.safe & (np.arange(len(a.safe)) < len(FAN_DEG))})
    extra = trimesh.creation.box(extents=[3.0, 3.0, 10.0])
    extra.apply_translation(TARGET_A + 40.0 * np.array([-np.sin(np.radians(60)), -np.cos(np.radians(60)), 0.0]))
    true_bone = MeshScene({"bone": _bone_mesh(), "extra": extra})
    every = Scene(1).score(regions={"A": fan_only}, bone=true_bone)
    assert every.bone_paths[0] == 1
    three = Scene(1).score(regions={"A": fan_only}, bone=true_bone, paths_per_level=3)
    assert three.bone_paths[0] == 1 and three.unsafe[0]


def test_at_most_paths_per_level_are_sampled():
    """Without a limit every safe in-plane path is sampled; the default limit is 50."""
    assert PATHS_PER_LEVEL == 50
    assert Scene(1).score(paths_per_level=SAFE_DRAWN_A).drawn_paths[0] == SAFE_DRAWN_A
    assert Scene(1).score(paths_per_level=SAFE_DRAWN_A - 1).drawn_paths[0] == SAFE_DRAWN_A - 1


def test_only_paths_in_the_slab_are_drawn():
    """Paths ending 2.5 mm from the image plane are drawn, those ending 3 mm away are not."""
    s = Scene(1).score()
    assert s.drawn_paths[0] == SAFE_DRAWN_A  # fan + the two at 2.5 mm, not the two at 3 mm


@pytest.mark.parametrize("dz, drawn", [(1.5, SAFE_DRAWN_A), (1.6, 0), (-1.6, SAFE_DRAWN_A)])
def test_a_target_beyond_the_slab_draws_nothing(dz, drawn):
    """The image 1.5 mm below the plane z = 0 puts A (z = 1) 2.5 mm from it: drawn (the fan, and
    the two paths then within the slab); at 2.6 mm nothing is; 1.6 mm above, A is 0.6 mm away."""
    pose = make_transform(t=[0.0, 0.0, -dz])
    s = Scene(1, poses=[pose]).score()
    assert s.drawn_paths[0] == drawn


@pytest.mark.parametrize("probe_u, drawn", [
    (32.0, 2),  # target 12 mm left of the image: only +55 and +60 deg enter it (at their skin entry)
    (28.0, 3),  # target 8 mm left: +15 deg too, its skin entry 0.04 mm inside the left edge
    (-40.0, 9),  # target 10 mm right of the image: the -20 to -60 deg paths enter it
    (-30.0, SAFE_DRAWN_A),  # the target on the image's right edge: in the image, all its paths drawn
])
def test_only_paths_crossing_the_image_are_drawn(probe_u, drawn):
    """With the probe moved along u the target leaves the 50 mm wide image: only the paths that
    cross the image (edges included) are on the screen."""
    s = Scene(1, poses=[make_transform(t=[probe_u, 0.0, 0.0])]).score()
    assert s.drawn_paths[0] == drawn


def test_only_safe_paths_are_drawn_and_none_from_an_empty_region():
    """Blocked paths are never drawn; a region without a safe path draws nothing."""
    a = REGIONS["A"]
    empty = SafeRegion(**{**a.__dict__, "safe": np.zeros_like(a.safe)})
    assert Scene(1).score(regions={"A": empty}).drawn_paths[0] == 0
    assert Scene(1).score().drawn_paths[0] == SAFE_DRAWN_A < IN_PLANE_A


# --------------------------------------------------------------------------------------------------
# The predicted bound: erosion and calibration


def spare_region() -> SafeRegion:
    """Region A where the safe paths keep 0, 1 or 2 mm of spare clearance (cycling)."""
    return make_region("A", TARGET_A, spare_mm=np.arange(len(REGIONS["A"].safe)) % 3 * 1.0)


def test_a_run_with_a_bound_draws_its_regions_eroded_by_it():
    """A predicted 1.5 mm bound erodes the region: only the paths keeping 2 mm spare are drawn."""
    r = spare_region()
    keep2 = int((r.safe & (r.spare_mm >= 1.5))[:IN_PLANE_A].sum())
    s = Scene(1).score(regions={"A": r}, predicted_error_mm=np.array([1.5]))
    assert 0 < s.drawn_paths[0] == keep2 < SAFE_DRAWN_A
    # told it did not erode, all the safe paths were drawn
    s = Scene(1).score(regions={"A": r}, predicted_error_mm=np.array([1.5]), eroded=np.array(False))
    assert s.drawn_paths[0] == SAFE_DRAWN_A


def test_the_drawn_line_is_that_of_the_eroded_region():
    """Eroded by a 1.5 mm bound, only the paths at -40 deg and beyond keep enough spare: the
    vertical recommended path is not drawn, the line is drawn in the eroded fan instead. Turned
    35 deg, that line stays clear of the bone, where the vertical one would have crossed it."""
    spare = np.where(np.arange(len(REGIONS["A"].safe)) < list(FAN_DEG).index(-35.0), 2.0, 0.0)
    r = make_region("A", TARGET_A, spare_mm=spare)
    s = Scene(1).score([about_target(35.0)], regions={"A": r}, predicted_error_mm=np.array([1.5]))
    assert s.drawn_paths[0] == 5 and s.bone_paths[0] == 0
    assert not s.path_hits_bone[0] and not s.unsafe[0]
    plain = Scene(1).score([about_target(35.0)], regions={"A": r})
    assert plain.path_hits_bone[0]


def test_every_levels_drawn_line_is_checked():
    """Two levels drawn in the frame: the first's line through bone is not undone by the second's
    clear one."""
    c = make_region("C", np.array([5.0, 30.0, 0.0]))
    s = Scene(1).score([about_target(35.0)], regions={**REGIONS, "C": c})
    assert s.path_hits_bone[0]


def test_drawn_spare_follows_the_bound_and_the_erosion_flag():
    """The spare clearance is the frame's bound when the run eroded, else 0 (also for a NaN bound)."""
    b = np.array([1.5, np.nan])
    assert drawn_spare({"predicted_error_mm": b}, 0) == 1.5
    assert drawn_spare({"predicted_error_mm": b}, 1) == 0.0
    assert drawn_spare({"predicted_error_mm": b, "eroded": np.array(False)}, 0) == 0.0
    assert drawn_spare({"check_predicted_error_mm": b, "eroded": np.array(True)}, 0) == 1.5
    assert drawn_spare({}, 0) == 0.0
    assert drawn_spare({"eroded": np.array(True)}, 0) == 0.0


def test_each_level_is_eroded_by_its_own_bound():
    """A run that kept one bound per level erodes each level's region by its own bound: A's
    1.5 mm draws only its paths keeping 2 mm spare, whatever the frame's bound (0 here)."""
    r = spare_region()
    keep2 = int((r.safe & (r.spare_mm >= 1.5))[:IN_PLANE_A].sum())
    per_level = dict(predicted_error_mm=np.array([0.0]), levels=np.array(["A", "B"]))
    s = Scene(1).score(regions={"A": r}, level_bound_mm=np.array([[1.5, 9.0]]), **per_level)
    assert s.drawn_paths[0] == keep2 < SAFE_DRAWN_A
    s = Scene(1).score(regions={"A": r}, level_bound_mm=np.array([[np.nan, 9.0]]), **per_level)
    assert s.drawn_paths[0] == SAFE_DRAWN_A  # no bound of its own: not eroded


def test_drawn_spare_per_level():
    """The level's own bound when the run kept one for it and eroded; else the frame's rule."""
    est = {"predicted_error_mm": np.array([0.5, 0.5]), "levels": np.array(["A", "B"]),
           "level_bound_mm": np.array([[1.0, 2.0], [np.nan, 3.0]])}
    assert drawn_spare(est, 0, "A") == 1.0 and drawn_spare(est, 0, "B") == 2.0
    assert drawn_spare(est, 1, "A") == 0.0  # NaN: none
    assert drawn_spare(est, 1, "C") == 0.5  # a level the run kept no bound for: the frame's
    assert drawn_spare(est, 1) == 0.5
    assert drawn_spare({**est, "eroded": np.array(False)}, 0, "B") == 0.0
    assert drawn_spare({k: v for k, v in est.items() if k != "levels"}, 0, "B") == 0.5


def test_drawn_levels_are_those_the_frame_drew():
    """Levels flagged ``level_drawn`` for the frame, in the given order; all without flags."""
    est = {"levels": np.array(["A", "B", "C"]), "level_drawn": np.array([[True, False, True]])}
    assert drawn_levels(est, 0, ["C", "B", "A", "D"]) == ["C", "A"]
    assert drawn_levels({"levels": est["levels"]}, 0, ["B", "A"]) == ["B", "A"]
    assert drawn_levels({"level_drawn": est["level_drawn"]}, 0, ["B", "A"]) == ["B", "A"]


def test_a_level_the_frame_did_not_draw_has_no_paths():
    """A level withheld in the frame (its bound over the margin) puts nothing through bone, however
    wrong: turned 35 deg, no sampled path and no drawn line; the target error still counts."""
    est = dict(levels=np.array(["A", "B"]), level_drawn=np.array([[False, True]]))
    s = Scene(1).score([about_target(35.0)], **est)
    assert s.drawn_paths[0] == 0 and not s.path_hits_bone[0] and not s.unsafe[0]
    s = Scene(1).score([about_target(35.0)], levels=est["levels"], level_drawn=np.array([[True, True]]))
    assert s.path_hits_bone[0] and s.unsafe[0]


def test_drawn_bound_prefers_the_given_bound():
    """``predicted_error_mm`` is the bound drawn with; ``check_predicted_error_mm`` only without it."""
    assert drawn_bound({}) is None
    assert np.array_equal(drawn_bound({"check_predicted_error_mm": [3.0]}), [3.0])
    assert np.array_equal(drawn_bound({"predicted_error_mm": [1.0], "check_predicted_error_mm": [3.0]}), [1.0])


def test_predicted_error_calibration_is_the_fraction_within_the_bound():
    """Four shown frames drawn 1 mm off: bounds 2, 0.5, 1 (exactly the error) and NaN: two of the
    three frames with a bound hold it; the withheld frame does not count."""
    scene = Scene(5)
    off = [make_transform(t=[0.0, 0.0, 1.0])] * 5
    err = scene.score(off).target_error_mm[0]
    bound = np.array([2.0, 0.5, err, np.nan, 5.0])
    s = scene.score(off, status=["valid"] * 4 + ["withheld"], predicted_error_mm=bound)
    assert np.array_equal(s.within_bound[:3], [1.0, 0.0, 1.0])
    assert np.isnan(s.within_bound[3]) and np.isnan(s.within_bound[4])
    assert s.metrics["predicted_error_calibration"] == pytest.approx(0.6667)
    assert np.array_equal(s.predicted_error_mm, bound, equal_nan=True)
    assert np.array_equal(s.per_frame()["predicted_error_mm"], bound, equal_nan=True)


def test_no_bound_no_calibration():
    """A run that predicts no bound has no calibration figure and no per-frame bound."""
    s = Scene(2).score()
    assert s.metrics["predicted_error_calibration"] is None
    assert s.predicted_error_mm is None and "predicted_error_mm" not in s.per_frame()
    assert set(s.per_frame()) == {"safety_shown", "safety_target_error_mm", "safety_bone_paths", "safety_unsafe"}


# --------------------------------------------------------------------------------------------------
# Availability and the error summary


@pytest.mark.parametrize("recover, expected", [(5, 3 / 6), (1, 3 / 10), (0, 3 / 10)])
def test_availability_excludes_the_gates_warm_up(recover, expected):
    """Of 10 frames, 3 shown: availability 3/6 after a 4-frame warm-up (recover_frames 5), 3/10
    without one."""
    status = ["withheld"] * 7 + ["valid"] * 3
    s = Scene(10).score(status=status, recover_frames=recover)
    assert s.metrics["guidance_availability"] == round(expected, 4)
    assert s.metrics["guidance_warm_up_frames"] == max(0, recover - 1)


@pytest.mark.parametrize("n, expected", [(3, None), (4, None), (5, 1.0)])
def test_availability_needs_a_frame_after_the_warm_up(n, expected):
    """A run no longer than the warm-up has no availability; with one frame after it, shown: 1."""
    s = Scene(n).score(status=["withheld"] * (n - 1) + ["valid"], recover_frames=5)
    assert s.metrics["guidance_availability"] == expected


def test_error_summary_over_shown_frames():
    """p95 and max of the nearest-target errors of the shown frames only, rounded to 0.1 um."""
    mm = np.array([0.1, 0.2, 0.3, 0.4, 9.0])
    scene = Scene(5)
    s = scene.score([make_transform(t=[0.0, 0.0, x]) for x in mm], status=["valid"] * 4 + ["withheld"])
    err = s.target_error_mm[:4]
    assert s.metrics["shown_target_error_mm_p95"] == round(float(np.percentile(err, 95)), 4)
    assert s.metrics["shown_target_error_mm_max"] == round(float(err.max()), 4) == 0.4


def test_shown_without_a_pose_is_wrong_by_definition():
    """A shown frame whose markers were lost (NaN in poses.csv) is unsafe, not a crash of the scorer."""
    sc = Scene(2)
    sc.ds.positions_mm[0, 1] = np.nan
    s = sc.score()
    assert np.isinf(s.target_error_mm[0]) and s.unsafe[0] and not s.unsafe[1]


def test_the_display_is_held_to_the_plan_and_the_plans_own_error_is_reported_apart(tmp_path):
    """With the planning landmarks marked off (truth/phantom/landmarks.json holds the true ones),
    the true target is the anatomy's, the planned one is the clinician's; after a posture change
    (truth/landmarks.json) the planned target moves with its true one, its planning error kept."""
    from lpguide.landmarks import Landmarks

    def lm(targets):
        return Landmarks(interspinous_targets={k: np.asarray(v, float) for k, v in targets.items()})

    truth_dir = tmp_path / "truth" / "phantom"
    truth_dir.mkdir(parents=True)
    lm({"L3/L4": [0, 0, 0], "L4/L5": [0, 0, -40]}).save(truth_dir / "landmarks.json")
    t = Truth(dataset=tmp_path, frames={})
    planned = {"L3/L4": np.array([2.0, 0.0, 0.0]), "L4/L5": np.array([0.0, 0.0, -40.0])}
    assert np.allclose(t.true_targets(planned)["L3/L4"], [0, 0, 0])  # the anatomy's
    assert np.allclose(t.true_targets(planned, planned=True)["L3/L4"], [2, 0, 0])  # the plan's
    assert t.planning_errors_mm(planned) == pytest.approx({"L3/L4": 2.0, "L4/L5": 0.0})
    lm({"L3/L4": [0, 5, 0], "L4/L5": [0, 7, -40]}).save(tmp_path / "truth" / "landmarks.json")  # flexed
    assert np.allclose(t.true_targets(planned)["L3/L4"], [0, 5, 0])
    assert np.allclose(t.true_targets(planned, planned=True)["L3/L4"], [2, 5, 0])
    assert np.allclose(t.true_targets(planned, planned=True)["L4/L5"], [0, 7, -40])
    old = Truth(dataset=tmp_path / "none", frames={})  # a dataset from before truth/phantom/
    assert old.planning_errors_mm(planned) == {"L3/L4": 0.0, "L4/L5": 0.0}
    assert np.allclose(old.true_targets(planned, planned=True)["L3/L4"], [2, 0, 0])


def test_bound_z_scores_per_axis_over_every_frame_with_a_bound():
    """Three frames drawn 1 mm off along world z, the middle one withheld, sigmas 0.5 / 1 / 2 mm on
    the image axes: each frame's z-score is its error in the image's own axes over the sigmas
    (withheld frames count), the rms per axis is that, and the calibration over all frames counts
    the frame whose bound (0.1 mm) the error exceeds."""
    scene = Scene(4)
    off = [make_transform(t=[0.0, 0.0, 1.0])] * 4
    sig = np.array([0.5, 1.0, 2.0])
    est = {f"check_predicted_sigma_{a}_mm": np.array([s, s, s, np.nan]) for a, s in zip("xyz", sig)}
    s = scene.score(off, status=["valid", "withheld", "valid", "valid"],
                    predicted_error_mm=np.array([5.0, 5.0, 0.1, 5.0]), **est)
    e_image = np.linalg.inv(CALIB.probetip_T_image)[:3, :3] @ [0.0, 0.0, 1.0]  # world z in the image
    assert np.allclose(s.bound_z[:3], e_image / sig, atol=1e-9)
    assert np.isnan(s.bound_z[3]).all()  # no sigmas: not scored
    m = s.metrics
    assert [m[f"predicted_error_z_rms_{a}"] for a in "xyz"] == pytest.approx(np.abs(e_image) / sig, abs=1e-3)
    assert m["predicted_error_calibration_all_frames"] == pytest.approx(0.6667)
    assert m["predicted_error_calibration"] == pytest.approx(0.6667)  # shown frames only: 0, 2 and 3
    assert np.array_equal(s.per_frame()["predicted_error_z"], s.bound_z, equal_nan=True)


def test_no_sigmas_no_z_scores():
    """A run with a bound but without per-axis sigmas (an older run) has no z-score metrics."""
    s = Scene(2).score(predicted_error_mm=np.array([1.0, 1.0]))
    assert s.bound_z is None and "predicted_error_z" not in s.per_frame()
    assert s.metrics["predicted_error_z_rms_x"] is None
    assert s.metrics["predicted_error_calibration_all_frames"] is None


# --------------------------------------------------------------------------------------------------
# Every drawn target in the view, not only the nearest

TARGET_C = np.array([40.0, 30.0, 1.5])  # a second gap in the same (sagittal-like) view, 20 mm from A
FAR_BONE = MeshScene(trimesh.creation.box(extents=[1.0, 1.0, 1.0]).apply_translation([500.0, 0, 0]))


def _two_in_view(deg: float, **est):
    """A and C both drawn, the estimate turned by ``deg`` in the image plane about A (A exact, C
    moved by 20 mm x the angle); no bone on any path, so only the targets can make it unsafe."""
    regions = {"A": REGIONS["A"], "C": make_region("C", TARGET_C)}
    est = {"levels": np.array(["A", "C"]), "level_drawn": np.array([[True, True]]), **est}
    return Scene(1).score([about_target(deg)], regions=regions, bone=FAR_BONE, **est)


def test_a_drawn_target_other_than_the_nearest_is_held_to_the_margin():
    """Turned 8 deg about A: the nearest target (A) is exact, C is drawn 2.8 mm off: unsafe."""
    s = _two_in_view(8.0)
    off_c = 20.0 * 2 * np.sin(np.radians(4.0))  # the chord of the turn at C
    assert s.target_error_mm[0] == pytest.approx(0.0, abs=1e-9)  # the frame's own (nearest) figure
    assert s.bone_paths[0] == 0 and not s.path_hits_bone[0]
    assert s.unsafe[0] and s.metrics["unsafe_frames_shown"] == 1
    assert s.metrics["drawn_target_error_mm_max"] == pytest.approx(off_c, abs=1e-3)
    assert not _two_in_view(4.0).unsafe[0]  # 1.4 mm at C: within the margin


def test_a_target_out_of_the_view_is_not_held():
    """C not drawn (its bound was over the margin): its error does not count; nor does a drawn
    target outside the view (B, 41 mm out of the plane)."""
    s = _two_in_view(8.0, level_drawn=np.array([[True, False]]))
    assert not s.unsafe[0] and s.metrics["drawn_target_error_mm_max"] == pytest.approx(0.0, abs=1e-9)
    regions = {"A": REGIONS["A"], "B": REGIONS["B"]}
    s = Scene(1).score([about_target(8.0, axis=(1, 0, 0))], regions=regions, bone=FAR_BONE,
                       levels=np.array(["A", "B"]), level_drawn=np.array([[True, True]]))
    assert not s.unsafe[0] and s.metrics["drawn_target_error_mm_max"] == pytest.approx(0.0, abs=1e-9)


def test_each_drawn_target_is_held_to_its_own_levels_bound():
    """A within its bound (exact), C 2.8 mm off against its own 3 mm bound (within) or 2 mm (not)."""
    s = _two_in_view(8.0, level_bound_mm=np.array([[1.0, 3.0]]))
    assert s.metrics["predicted_error_calibration_levels"] == 1.0
    s = _two_in_view(8.0, level_bound_mm=np.array([[1.0, 2.0]]))
    assert s.metrics["predicted_error_calibration_levels"] == 0.5
    assert _two_in_view(8.0).metrics["predicted_error_calibration_levels"] is None  # no level bounds
