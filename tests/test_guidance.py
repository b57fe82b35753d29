"""The safe insertion region (Algorithm 2), its image overlay and the guidance trust gate."""

from __future__ import annotations

import time

import numpy as np
import pytest

from lpguide.anatomy import free_cone
from lpguide.calibration import default_probetip_T_image
from lpguide.geometry.raycast import MeshScene
from lpguide.geometry.transforms import apply, from_axis_angle, make_transform, random_transform
from lpguide.guidance import (
    GateThresholds,
    GuidanceGate,
    draw_overlay,
    entry_in_image,
    insertion_angles,
    nearest_target,
    path_in_world,
    precompute_safe_regions,
    project_region,
    project_regions,
    region_in_image,
)

SPACING = (53.0 / 256, 127.0 / 1000)  # 256 columns x 1000 rows at 5 in depth, mm per pixel
SHAPE = (1000, 256)


@pytest.fixture(scope="module")
def phantom(kyoto_coarse):
    return kyoto_coarse


@pytest.fixture(scope="module")
def regions(phantom):
    return precompute_safe_regions(phantom.bones, phantom.skin,
                                   phantom.landmarks.interspinous_targets)


@pytest.fixture(scope="module")
def bone_scene(phantom):
    return MeshScene(phantom.bones)


def _mri_T_image(phantom, level="L3/L4", lateral_offset_mm=0.0):
    from sim.ultrasound import probe_pose_over

    mri_T_probetip = probe_pose_over(phantom, level, "vertical",
                                     lateral_offset_mm=lateral_offset_mm)
    return mri_T_probetip @ default_probetip_T_image(53.0)


def _green(img):
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return (g > r + 40) & (g > b + 40)


def _yellow(img):
    """The path's yellow, blended at its anti-aliased edges (BGR)."""
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return (r > 100) & (g > 100) & (b < 90)


def test_every_target_has_a_wide_safe_cone(phantom, regions):
    """Every kyoto target gets a non-empty safe region whose inscribed cone exceeds 5 deg."""
    assert set(regions) == set(phantom.landmarks.interspinous_targets)
    for k, r in regions.items():
        assert not r.empty and r.safe_fraction > 0.1, k
        assert r.cone_half_angle_deg > 5.0, (k, r.cone_half_angle_deg)
        assert np.allclose(r.target, phantom.landmarks.interspinous_targets[k])


def test_cone_without_clearance_agrees_with_free_cone(phantom, bone_scene):
    """With zero clearance the inscribed cone matches lpguide.anatomy.free_cone within 3 deg."""
    skin = MeshScene(phantom.skin)
    t = phantom.landmarks.interspinous_targets["L3/L4"]
    r = precompute_safe_regions(bone_scene, skin, {"L3/L4": t}, needle_radius_mm=0.0,
                                margin_mm=0.0, n_dirs=6000)["L3/L4"]
    half, _, frac = free_cone(bone_scene, t, n_dirs=3000, skin=skin)
    assert abs(r.cone_half_angle_deg - half) < 3.0
    assert frac - 0.06 < r.safe_fraction <= frac + 0.01  # paths that miss the skin are not safe


def test_safe_paths_miss_bone_with_clearance(regions, bone_scene):
    """Dense points along sampled safe paths stay outside bone, near the requested clearance."""
    rng = np.random.default_rng(0)
    s = np.linspace(0.0, 1.0, 161)  # about every 0.5 mm
    for k, r in regions.items():
        idx = rng.choice(np.flatnonzero(r.safe), 200, replace=False)
        pts = (r.target + (r.ends[idx] - r.target)[:, None, :] * s[None, :, None]).reshape(-1, 3)
        assert not bone_scene.inside(pts).any(), k
        sd = bone_scene.signed_distance(pts)
        assert sd.min() >= 0.85 * r.clearance_mm, (k, sd.min())  # 8 rays on the clearance circle


def test_recommended_path_misses_bone_and_ends_at_target(regions, bone_scene, phantom):
    """The recommended path runs bone-free from its skin entry to the target."""
    skin = MeshScene(phantom.skin)
    for k, r in regions.items():
        needle = r.target - r.recommended_entry
        assert np.isclose(np.linalg.norm(needle), r.depth_mm)
        assert np.allclose(-needle / r.depth_mm, r.recommended_direction, atol=1e-6)
        pts = r.recommended_entry + needle * np.linspace(0, 1, 300)[:, None]
        assert np.allclose(pts[-1], r.target)
        assert bone_scene.signed_distance(pts).min() > 0.85 * r.clearance_mm, k
        assert abs(skin.distance(r.recommended_entry[None])[0]) < 0.1  # the entry is on the skin
        ceph, left = insertion_angles(needle)
        assert np.isclose(ceph, r.cephalad_deg) and np.isclose(left, r.left_deg)


def test_insertion_angle_signs():
    """Needle straight anterior is (0, 0); tip toward the head is +cephalad, to the left +left."""
    c, left = insertion_angles(np.array([[0, -1.0, 0], [0, -1.0, 1.0], [1.0, -1.0, 0]]))
    assert np.allclose(c, [0, 45, 0]) and np.allclose(left, [0, 0, 45])


def test_region_in_vertical_image_above_target(phantom, regions):
    """Over L3/L4 the in-plane region is non-empty, inside the image and above the target."""
    mri_T_image = _mri_T_image(phantom)
    r = regions["L3/L4"]
    mask = region_in_image(r, mri_T_image, SPACING, SHAPE)
    assert mask.shape == SHAPE and mask.dtype == bool and mask.sum() > 1000
    out = project_region(r, mri_T_image, SPACING, SHAPE)
    target_v = out.path.target_uv[1]
    assert 0 < target_v < SHAPE[0] and 0 <= out.path.target_uv[0] < SHAPE[1]
    rows = np.flatnonzero(mask.any(axis=1))
    assert rows.max() <= target_v + 1.5 and rows.min() < 0.2 * target_v
    # the in-plane path drawn in the fan: a needle in the sagittal plane (left tilt ~ 0)
    assert out.path.kind == "in-plane" and abs(out.path.left_deg) < 3.0
    # the recommended (paramedian) entry is out of this plane
    assert entry_in_image(r, mri_T_image, SPACING, SHAPE) is None


def test_region_out_of_plane_is_empty(phantom, regions):
    """A probe plane 20 mm lateral of the target shows no L3/L4 region and no path."""
    mri_T_image = _mri_T_image(phantom, lateral_offset_mm=20.0)
    out = project_region(regions["L3/L4"], mri_T_image, SPACING, SHAPE)
    assert not out.mask.any() and out.path is None


def test_recommended_entry_in_its_own_plane(phantom, regions):
    """An image plane through the recommended path shows its entry at the skin, above the target."""
    r = regions["L3/L4"]
    n = -r.recommended_direction
    x = np.cross(n, [0.0, 0.0, 1.0])  # array across, beam along the needle
    x /= np.linalg.norm(x)
    z = np.cross(x, n)
    probetip = make_transform(np.stack([x, n, z], axis=1), r.recommended_entry)
    mri_T_image = probetip @ default_probetip_T_image(53.0)
    uv = entry_in_image(r, mri_T_image, SPACING, SHAPE)
    assert uv is not None and np.allclose(uv, [128.0, 0.0], atol=1e-6)
    out = project_region(r, mri_T_image, SPACING, SHAPE)
    assert out.path.kind == "recommended" and out.mask[int(out.path.target_uv[1]) - 20, 128]


def test_path_in_world(phantom, regions):
    """The recommended path maps into the world; its angles to a vertical probe are consistent."""
    r = regions["L3/L4"]
    world_T_mri = random_transform(np.random.default_rng(1), max_angle_deg=30, max_translation_mm=200)
    from sim.ultrasound import probe_pose_over

    world_T_probetip = world_T_mri @ probe_pose_over(phantom, "L3/L4", "vertical")
    p = path_in_world(r, world_T_mri, world_T_probetip)
    assert np.allclose(p.entry_world, apply(world_T_mri, r.recommended_entry))
    assert np.allclose(p.target_world, apply(world_T_mri, r.target))
    assert np.isclose(np.linalg.norm(p.target_world - p.entry_world), r.depth_mm)
    n = -r.recommended_direction  # beam is mri -y: off-beam angle = angle to -y
    assert np.isclose(p.off_beam_deg, np.degrees(np.arccos(-n[1])), atol=1e-6)
    # probe x = mri -z, probe z = mri -x
    assert np.isclose(p.in_plane_deg, np.degrees(np.arctan2(-n[2], -n[1])), atol=1e-6)
    assert np.isclose(p.out_of_plane_deg, np.degrees(np.arctan2(-n[0], -n[1])), atol=1e-6)


def test_overlay_withheld_has_no_region_and_red_banner(phantom, regions):
    """Withheld: no green region pixels at all, a red banner; valid: the green region shows."""
    masks, paths = project_regions(regions, _mri_T_image(phantom), SPACING, SHAPE)
    assert masks["L3/L4"].any()
    bmode = np.random.default_rng(0).integers(0, 255, SHAPE, dtype=np.uint8)
    withheld = draw_overlay(bmode, masks, paths, "withheld", "registration jumped 7 mm")
    assert withheld.shape == SHAPE + (3,) and withheld.dtype == np.uint8
    assert not _green(withheld).any()
    b, g, rch = (withheld[:20, :, i].astype(int) for i in range(3))
    assert ((rch > 150) & (g < 60) & (b < 60)).mean() > 0.5  # the banner
    assert np.array_equal(withheld[200:], np.repeat(bmode[200:, :, None], 3, axis=2))
    valid = draw_overlay(bmode, masks, paths, "valid")
    # below the text lines, the region is green where the yellow needle path is not drawn over it
    # (the path takes 15 % of the real L3/L4 gap's region here)
    inside = masks["L3/L4"][100:]
    green = _green(valid)[100:][inside]
    assert green.mean() > 0.75
    assert (green | _yellow(valid)[100:][inside]).mean() > 0.98


def _fill_whole_image(bmode: np.ndarray, union: np.ndarray, alpha: float = 0.35) -> np.ndarray:
    """The overlay's green fill and outline done over the whole image (the reference for the
    bounding-box version in :func:`draw_overlay`)."""
    import cv2

    from lpguide.guidance.overlay import GREEN

    out = cv2.cvtColor(bmode, cv2.COLOR_GRAY2BGR)
    u8 = union.astype(np.uint8)
    green = np.empty_like(out)
    green[:] = GREEN
    cv2.copyTo(cv2.addWeighted(out, 1 - alpha, green, alpha, 0.0), u8, out)
    contours, _ = cv2.findContours(u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, GREEN, 1, cv2.LINE_AA)
    return out


@pytest.mark.parametrize("where", ["middle", "top-left corner", "bottom-right corner", "whole width", "two blobs"])
def test_overlay_fill_in_its_bounding_box_equals_the_whole_image(where):
    """The region is blended and outlined inside its bounding box only: the same pixels as over
    the whole image, regions on the borders included."""
    import cv2

    rng = np.random.default_rng(3)
    bmode = rng.integers(0, 255, (300, 200), dtype=np.uint8)
    m = np.zeros((300, 200), np.uint8)
    centre, axes = {"middle": ((100, 150), (40, 60)), "top-left corner": ((0, 0), (50, 70)),
                    "bottom-right corner": ((199, 299), (60, 40)), "whole width": ((100, 150), (150, 30)),
                    "two blobs": ((50, 60), (20, 30))}[where]
    cv2.ellipse(m, centre, axes, 15, 0, 360, 1, -1)
    masks = {"L3/L4": m.astype(bool)}
    if where == "two blobs":
        m2 = np.zeros_like(m)
        cv2.ellipse(m2, (150, 250), (30, 20), 0, 0, 360, 1, -1)
        masks["L4/L5"] = m2.astype(bool)
    union = np.logical_or.reduce(list(masks.values()))
    got = draw_overlay(bmode, masks, {}, "valid")
    # the text lines are drawn last, over both; compare below them
    ref = _fill_whole_image(bmode, union)
    top = 80
    assert np.array_equal(got[top:], ref[top:])


def _feed(gate, n, t0, dt=1 / 30, T=None, fitness=0.9, rmse=1.0, bone=True):
    out = None
    for i in range(n):
        out = gate.update(t0 + i * dt, np.eye(4) if T is None else T, fitness, rmse, bone)
    return out, t0 + n * dt


def test_gate_jump_withholds_until_k_good_frames():
    """good -> jump -> withheld -> K good frames -> valid (hysteresis)."""
    gate = GuidanceGate(GateThresholds(recover_frames=5))
    (status, reason), t = _feed(gate, 4, 0.0)
    assert status == "withheld" and "verifying" in reason  # starts withheld
    (status, _), t = _feed(gate, 1, t)
    assert status == "valid"
    jumped = make_transform(np.eye(3), [6.0, 0, 0])
    (status, reason), t = _feed(gate, 1, t, T=jumped)
    assert status == "withheld" and "jumped" in reason
    (status, _), t = _feed(gate, 4, t, T=jumped)
    assert status == "withheld"
    (status, reason), t = _feed(gate, 1, t, T=jumped)
    assert (status, reason) == ("valid", "")
    rotated = from_axis_angle([0, 0, 1], 6.0)
    (status, reason), t = _feed(gate, 1, t, T=rotated)
    assert status == "withheld" and "deg" in reason


def test_gate_jump_measured_at_reference_points():
    """A 2 deg turn about a far origin moves the targets, not the origin: reference points count."""
    T = from_axis_angle([0, 0, 1], 2.0)
    far = GuidanceGate(GateThresholds(recover_frames=1), ref_points_mri=np.array([[200.0, 0, 0]]))
    near = GuidanceGate(GateThresholds(recover_frames=1))
    for gate, expect in ((far, "withheld"), (near, "valid")):
        _feed(gate, 2, 0.0)
        assert gate.update(1.0, T, 0.9, 1.0, True)[0] == expect


def test_gate_without_bone_edges_withholds():
    """No bone edges for more than N frames, or more than T s, withholds."""
    th = GateThresholds(max_frames_without_bone=10, max_seconds_without_bone=1.0,
                        recover_frames=3)
    gate = GuidanceGate(th)
    (status, _), t = _feed(gate, 3, 0.0)
    assert status == "valid"
    (status, _), t = _feed(gate, 10, t, bone=False)
    assert status == "valid"  # short dropouts are tolerated
    (status, reason), t = _feed(gate, 1, t, bone=False)
    assert status == "withheld" and "11 frames" in reason
    (status, _), t = _feed(gate, 2, t)
    assert status == "withheld"
    (status, _), t = _feed(gate, 1, t)
    assert status == "valid"
    status, reason = gate.update(t + 1.5, np.eye(4), 0.9, 1.0, False)  # one frame, 1.5 s later
    assert status == "withheld" and "s" in reason and "1.5" in reason


def test_gate_fitness_rmse_and_missing_registration():
    """Low fitness, high RMSE or no registration each withhold with a reason."""
    for kwargs, word in (({"fitness": 0.3}, "fitness"), ({"rmse": 2.5}, "RMSE")):
        gate = GuidanceGate(GateThresholds(recover_frames=2))
        _feed(gate, 2, 0.0)
        (status, reason), _ = _feed(gate, 1, 1.0, **kwargs)
        assert status == "withheld" and word in reason
    gate = GuidanceGate(GateThresholds(recover_frames=1))
    _feed(gate, 1, 0.0)
    assert gate.update(0.1, None, 0.9, 1.0, True) == ("withheld", "no registration")
    assert gate.update(0.2, np.full((4, 4), np.nan), 0.9, 1.0, True)[0] == "withheld"
    gate.reset()
    assert gate.status == "withheld"


def test_gate_frame_only_problem_withholds_one_frame_without_reverifying():
    """A frame too uncertain to show is withheld alone: the next good frame is shown at once, and
    during the verification such a frame counts (its checks passed) without being shown and does
    not restart the count; a distrust does."""
    gate = GuidanceGate(GateThresholds(recover_frames=3))
    (status, _), t = _feed(gate, 3, 0.0)
    assert status == "valid"
    status, reason = gate.update(t, np.eye(4), 0.9, 1.0, True, frame_problem="predicted error 2.5 mm")
    assert (status, reason) == ("withheld", "predicted error 2.5 mm")
    (status, reason), t = _feed(gate, 1, t + 0.1)
    assert (status, reason) == ("valid", "")
    status, _ = gate.update(t, np.eye(4), 0.9, 1.0, True, local_problem="lost")  # a distrust
    (status, reason), t = _feed(gate, 1, t + 0.1)
    assert status == "withheld" and "1/3" in reason
    assert gate.update(t, np.eye(4), 0.9, 1.0, True, frame_problem="too uncertain") == (
        "withheld", "too uncertain")  # counted (2/3), not shown
    (status, reason), t = _feed(gate, 1, t + 0.1)
    assert (status, reason) == ("valid", "")  # the third, not restarted
    gate.update(t, np.eye(4), 0.9, 1.0, True, local_problem="lost", frame_problem="too uncertain")
    assert gate.reason == "lost"  # the distrust is the reason given
    (status, reason), t = _feed(gate, 1, t + 0.1)
    assert "1/3" in reason


def test_nearest_target_is_the_one_in_the_field_of_view():
    """In a sagittal view every target lies near the plane: the one inside the image is the one
    shown, not a level far beyond its edge that happens to be closer to the plane; in a
    transverse view the level in the plane wins."""
    extent = (53.0, 127.0)
    sagittal = np.array([[-80.0, 40.0, 0.1], [20.0, 40.0, 1.5], [110.0, 40.0, 0.5]])
    assert nearest_target(sagittal, extent) == 1
    transverse = np.array([[26.0, 40.0, -30.0], [26.0, 40.0, 4.0], [26.0, 40.0, 38.0]])
    assert nearest_target(transverse, extent) == 1
    outside = np.array([[-10.0, 40.0, 0.0], [60.0, 40.0, 0.0]])  # 10 mm vs 7 mm beyond the edges
    assert nearest_target(outside, extent) == 1


def test_region_in_image_speed(phantom, regions):
    """Per-frame cost of projecting all levels (printed, not asserted)."""
    mri_T_image = _mri_T_image(phantom)
    project_regions(regions, mri_T_image, SPACING, SHAPE)
    n = 50
    t0 = time.perf_counter()
    for _ in range(n):
        project_regions(regions, mri_T_image, SPACING, SHAPE)
    ms = (time.perf_counter() - t0) / n * 1e3
    print(f"\nregion_in_image, {len(regions)} levels, {SHAPE[1]}x{SHAPE[0]} px: {ms:.2f} ms/frame")


def test_the_scorer_reads_what_each_level_was_drawn_with():
    """A run that kept a bound per level is scored level by level: only the levels it drew, each
    eroded by its own bound; a run without them falls back to the frame's bound for every level."""
    from lpguide.evaluation.safety import drawn_levels, drawn_spare

    est = {"levels": np.array(["L2/L3", "L3/L4"]), "level_bound_mm": np.array([[1.2, 2.6], [1.4, 1.1]]),
           "level_drawn": np.array([[True, False], [True, True]]), "check_predicted_error_mm": np.array([1.2, 1.1]),
           "eroded": np.array(True)}
    assert drawn_levels(est, 0, ["L2/L3", "L3/L4"]) == ["L2/L3"]
    assert drawn_levels(est, 1, ["L2/L3", "L3/L4"]) == ["L2/L3", "L3/L4"]
    assert drawn_spare(est, 1, "L2/L3") == 1.4 and drawn_spare(est, 1, "L3/L4") == 1.1
    assert drawn_spare({**est, "eroded": np.array(False)}, 1, "L2/L3") == 0.0
    old = {"check_predicted_error_mm": np.array([1.7]), "eroded": np.array(True)}
    assert drawn_levels(old, 0, ["L2/L3", "L3/L4"]) == ["L2/L3", "L3/L4"]
    assert drawn_spare(old, 0, "L3/L4") == 1.7
