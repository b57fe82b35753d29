"""The patient reference (lpguide.integrity.reference and its users): the probe tracked relative to
the patient, its checks, the twin's reference and the recorder's averaging of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lpguide.calibration import ProbeCalibration, centroid_frame, markers_in_world, world_T_image
from lpguide.config import PipelineConfig, TrackingLimits
from lpguide.dataset import Dataset, open_dataset
from lpguide.errors import InputError
from lpguide.geometry.transforms import apply, invert, make_transform
from lpguide.integrity.bound import reference_covariance
from lpguide.integrity.reference import (
    ReferenceGuard,
    patient_reference,
    probe_only,
    reference_step,
)
from lpguide.integrity.tracking import check_dataset_tracking

CAL = ProbeCalibration()
#: a reference triad on the patient, world mm (sides about 60, 67 and 55 mm)
REF = np.array([[60.0, 20.0, 935.0], [35.0, 20.0, 880.0], [90.0, 20.0, 875.0]])


def patient_moves(n: int) -> np.ndarray:
    """(n, 4, 4): the patient (and the reference with him) turning and sliding over the table."""
    R = Rotation.from_rotvec(np.outer(np.linspace(0, np.radians(8), n), [0.3, 0.2, 0.93])).as_matrix()
    return np.stack([make_transform(r, [0.4 * k, -0.3 * k, 0.1 * k]) for k, r in enumerate(R)])


def dataset_with_reference(n: int = 30, sigma: float = 0.0, seed: int = 0, names=("R1", "R2", "R3"),
                           session=None) -> tuple[Dataset, np.ndarray, np.ndarray]:
    """Six markers per row (the cuff's P1-P3, then the reference's): the probe holds still on the
    patient while the patient moves. Returns (dataset, world_T_patient, patient_T_probetip)."""
    rng = np.random.default_rng(seed)
    M = patient_moves(n)
    patient_T_probe = make_transform(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0, 0, 960.0])
    probe = markers_in_world(M @ patient_T_probe, CAL)
    ref = np.einsum("nij,kj->nki", M[:, :3, :3], REF) + M[:, None, :3, 3]
    pos = np.concatenate([probe, ref], axis=1) + rng.normal(0, sigma, (n, 6, 3))
    t = np.arange(n) * 2.0 + 10.0
    s = {"reference_markers": list(names)} if session is None else session
    ds = Dataset(path=Path("ds"), session=s, marker_names=("P1", "P2", "P3", "R1", "R2", "R3"),
                 frame=np.arange(n), image_files=tuple(f"images/{i:06d}.png" for i in range(n)),
                 image_time_s=t, pose_time_s=t - 0.004, tracker_frame=np.arange(n, dtype=np.int64) * 200 + 1000,
                 positions_mm=pos, occluded=np.zeros((n, 6), bool))
    return ds, M, patient_T_probe


def test_the_patient_moving_with_the_reference_cancels():
    """A probe still on a moving patient: in world it moves by centimetres, in the reference's
    frame not at all (exactly, without noise); the cuff's checks pass on the converted markers."""
    ds, M, _ = dataset_with_reference()
    ref = patient_reference(ds)
    assert ref is not None and ref.names == ("R1", "R2", "R3") and ref.probe_names == ("P1", "P2", "P3")
    probe = ref.probe_dataset(ds)
    assert probe.marker_names == ("P1", "P2", "P3")
    T_world = world_T_image(ds.positions_mm[:, :3], CAL)
    T_ref = world_T_image(probe.positions_mm, CAL)
    assert np.linalg.norm(T_world[-1, :3, 3] - T_world[0, :3, 3]) > 10.0  # the patient moved
    np.testing.assert_allclose(T_ref, np.broadcast_to(T_ref[0], T_ref.shape), atol=1e-9)
    # every frame's probe pose is the world one taken into its reference's frame
    np.testing.assert_allclose(T_ref, invert(ref.world_T_reference) @ T_world, atol=1e-9)
    assert check_dataset_tracking(probe, CAL).usable.all()
    assert all(r == "" for r in ref.reasons)


def test_no_reference_means_world_and_probe_only_keeps_the_cuff():
    ds, _, _ = dataset_with_reference(session={})
    assert patient_reference(ds) is None
    ds2, _, _ = dataset_with_reference()
    p = probe_only(ds2)
    assert p.marker_names == ("P1", "P2", "P3") and p.positions_mm.shape[1] == 3
    np.testing.assert_array_equal(p.positions_mm, ds2.positions_mm[:, :3])  # still world


@pytest.mark.parametrize("names, needle", [
    (["R1", "R2"], "must list the patient reference's 3 marker names"),
    ("R1,R2,R3", "must list"),
    (["R1", "R2", "X9"], "X9 not among marker_names"),
    (["R1", "R1", "R2"], "must list"),
])
def test_a_malformed_reference_list_is_one_line_naming_session_json(names, needle):
    ds, _, _ = dataset_with_reference(session={"reference_markers": names})
    with pytest.raises(InputError) as e:
        patient_reference(ds)
    assert "session.json" in str(e.value) and needle in str(e.value) and "\n" not in str(e.value)


def test_a_reference_never_seen_is_refused():
    ds, _, _ = dataset_with_reference()
    ds.occluded[:, 3] = True
    ds.positions_mm[:, 3] = np.nan
    with pytest.raises(InputError, match="never all visible"):
        patient_reference(ds)


def test_reference_faults_give_the_frame_no_pose_with_the_reason():
    """An occluded reference marker, a reference marker moved 15 mm (a ghost): those rows have no
    pose in the reference's frame, and their reason names the reference and the marker."""
    ds, _, _ = dataset_with_reference(sigma=0.15)
    ds.occluded[4, 5] = True
    ds.positions_mm[4, 5] = np.nan
    ds.positions_mm[9, 3] += [0.0, 0.0, 15.0]
    ref = patient_reference(ds)
    assert ref.reasons[4] == "no pose: patient reference marker R3 occluded"
    assert ref.reasons[9].startswith("tracking fault: patient reference marker distance R1-")
    assert sum(1 for r in ref.reasons if r) == 2
    probe = ref.probe_dataset(ds)
    assert np.isnan(probe.positions_mm[[4, 9]]).all() and np.isfinite(probe.positions_mm[0]).all()
    merged = ref.merge_reasons(check_dataset_tracking(probe, CAL).reasons)
    assert merged[4] == ref.reasons[4] and merged[9] == ref.reasons[9] and merged[0] == ""
    # the measured noise: 0.15 mm per axis, from the reference's own distances
    assert 0.1 < ref.guard.marker_sigma_mm < 0.2


def test_reference_guard_geometry():
    g = ReferenceGuard(np.array([60.0, 67.0, 55.0]), 1.0, names=("A", "B", "C"))
    ok = np.array([[0, 0, 0], [60.0, 0, 0], [0, 67.0, 0]], float)
    g2 = ReferenceGuard(np.linalg.norm(ok[[0, 0, 1]] - ok[[1, 2, 2]], axis=1), 1.0, names=("A", "B", "C"))
    assert g2.check(ok) == ""
    bad = ok.copy()
    bad[1, 0] += 3.0
    assert "marker distance A-B 63.0 mm" in g2.check(bad)
    assert g.check(ok, np.array([False, True, False])) == "no pose: patient reference marker B occluded"


def test_reference_step_known_answer():
    """A pure 4 mm shift moves any point 4 mm, 0 deg; a 2 deg turn about the reference's origin moves
    a point 100 mm away by 100 * 2 sin(1 deg) = 3.49 mm."""
    W0 = centroid_frame(REF)
    mm, deg = reference_step(W0, make_transform(np.eye(3), [4.0, 0, 0]) @ W0, np.array([0.0, 0.0, 900.0]))
    assert mm == pytest.approx(4.0) and deg == pytest.approx(0.0, abs=1e-6)
    R = Rotation.from_rotvec([0, 0, np.radians(2.0)]).as_matrix()
    turn = make_transform(R, W0[:3, 3] - R @ W0[:3, 3])
    p = W0[:3, 3] + [100.0, 0, 0]
    mm, deg = reference_step(W0, turn @ W0, p)
    assert deg == pytest.approx(2.0) and mm == pytest.approx(200 * np.sin(np.radians(1.0)), rel=1e-6)


def test_reference_covariance_matches_monte_carlo():
    """The linearised covariance of a drawn point from the reference's marker noise against 4000
    noisy reference poses: within 10 % on every axis."""
    rng = np.random.default_rng(3)
    W0 = centroid_frame(REF)
    world_T_img = make_transform(Rotation.from_euler("xyz", [170, 10, 5], degrees=True).as_matrix(), [40, 10, 960])
    ref_T_image = invert(W0) @ world_T_img
    pts_ref = apply(invert(W0), np.array([[50.0, 15.0, 890.0], [120.0, -20.0, 850.0]]))
    sigma = 0.2
    C = reference_covariance(REF, ref_T_image, pts_ref, sigma)
    q = []
    for _ in range(4000):
        Wn = centroid_frame(REF + rng.normal(0, sigma, (3, 3)))
        q.append(apply(invert(world_T_img) @ Wn, pts_ref))
    q = np.array(q)
    for k in range(2):
        emp = np.cov(q[:, k].T)
        np.testing.assert_allclose(np.sqrt(np.diag(C[k])), np.sqrt(np.diag(emp)), rtol=0.1)
    # farther from the reference, a larger error (its rotation noise levered)
    assert np.trace(C[1]) > np.trace(C[0])


# -- the twin --------------------------------------------------------------------------------------

def test_sim_pose_source_reference_keeps_the_cuffs_draws():
    """Adding a reference adds three named markers after the cuff's, with their own noise, and
    leaves the cuff's noise and occlusions exactly as without it."""
    from sim.tracking import SimPoseSource, TrackingParams

    def pose_fn(t):
        return np.stack([make_transform(np.eye(3), [0.1 * x, 0, 900]) for x in np.atleast_1d(t)])

    p = TrackingParams(marker_noise_mm=0.2, occlusion_rate=0.1, seed=5)
    a = SimPoseSource(pose_fn, CAL, p, 0.0, 2.0)
    b = SimPoseSource(pose_fn, CAL, p, 0.0, 2.0, reference_fn=lambda t: np.broadcast_to(REF, (len(t), 3, 3)))
    A, B = a.arrays(), b.arrays()
    assert b.marker_names == ("P1", "P2", "P3", "R1", "R2", "R3")
    assert b.describe()["reference_markers"] == ["R1", "R2", "R3"] and "reference_markers" not in a.describe()
    np.testing.assert_array_equal(A["positions_mm"], B["positions_mm"][:, :3])
    np.testing.assert_array_equal(A["occluded"], B["occluded"][:, :3])
    seen = ~B["occluded"][:, 3:]
    err = (B["positions_mm"][:, 3:] - REF)[seen]
    assert 0.15 < err.std() < 0.25


def test_twin_reference_follows_drift_not_all_breathing():
    """The twin's reference moves with the patient's drift exactly, with a fraction of its
    breathing, and slides at the set rate."""
    from sim.motion import MotionParams, PatientMotion
    from sim.reference import PatientReferenceModel, ReferenceParams

    motion = PatientMotion(MotionParams(drift_mm_per_min=6.0, breathing_amplitude_mm=2.0,
                                        breathing_period_s=4.0, breathing_phase_deg=90.0, seed=1))
    markers = np.array([[60.0, 40.0, -50.0], [35.0, 40.0, -105.0], [90.0, 40.0, -110.0]])
    still = PatientReferenceModel(markers, motion, ReferenceParams(breathing_fraction=1.0, slip_mm_per_min=0.0))
    half = PatientReferenceModel(markers, motion, ReferenceParams(breathing_fraction=0.5, slip_mm_per_min=0.0))
    slip = PatientReferenceModel(markers, motion, ReferenceParams(breathing_fraction=1.0, slip_mm_per_min=3.0))
    t = np.array([0.0, 1.0, 60.0])
    W = motion.world_T_mri(t)
    np.testing.assert_allclose(still(t), np.einsum("nij,kj->nki", W[:, :3, :3], markers) + W[:, None, :3, 3])
    # at t = 0 the breathing is at its peak (phase 90 deg): half of it is 1 mm less; at t = 1 s
    # (phase 180 deg) it is at its mean, where both agree
    assert np.linalg.norm(half(t)[0, 0] - still(t)[0, 0]) == pytest.approx(1.0, abs=1e-6)
    assert np.linalg.norm(half(t)[1, 0] - still(t)[1, 0]) == pytest.approx(0.0, abs=1e-6)
    # 3 mm/min for 60 s: 3 mm of slip along the skin
    assert np.linalg.norm(slip(t)[2, 0] - still(t)[2, 0]) == pytest.approx(3.0, abs=1e-6)


# -- the recorder ----------------------------------------------------------------------------------

class _Poses:
    """A 100 Hz pose source with a noisy reference (markers R1-R3) and a moving cuff."""

    def __init__(self, n: int = 600, sigma: float = 0.3):
        from lpguide.hardware.types import TrackerSample

        rng = np.random.default_rng(0)
        self.samples = []
        for k in range(n):
            cuff = CAL.markers_probetip + [0.5 * k, 0.0, 900.0]
            pos = np.concatenate([cuff, REF + rng.normal(0, sigma, (3, 3))])
            self.samples.append(TrackerSample(frame_number=k, timestamp_s=k / 100.0,
                                              marker_names=("P1", "P2", "P3", "R1", "R2", "R3"),
                                              positions_mm=pos, occluded=np.zeros(6, bool)))
        self.i = 0

    def read(self):
        self.i += 1
        return self.samples[self.i - 1] if self.i <= len(self.samples) else None

    def describe(self):
        return {"kind": "test", "marker_names": ["P1", "P2", "P3", "R1", "R2", "R3"],
                "reference_markers": ["R1", "R2", "R3"]}

    def close(self):
        pass


def test_recorder_averages_the_reference_not_the_probe(tmp_path):
    """Each row's reference markers are their mean over the last 0.5 s of samples (noise down by
    about sqrt(50)); the cuff's are the latest sample; session.json names the reference."""
    from lpguide.recorder import record
    from tests.fakes import ListFrameSource

    frames = ListFrameSource([1.0 + 0.5 * k for k in range(8)])
    record(frames, _Poses(), tmp_path / "d", fsync=False)
    ds = open_dataset(tmp_path / "d")
    assert ds.session["reference_markers"] == ["R1", "R2", "R3"] and ds.session["reference_averaging_s"] == 0.5
    err = ds.positions_mm[:, 3:] - REF
    assert err.std() < 0.3 / np.sqrt(50) * 1.6
    # the cuff: the sample at or just before the frame (its x is 0.5 mm per sample)
    k = np.round(ds.pose_time_s * 100).astype(int)
    np.testing.assert_allclose(ds.positions_mm[:, :3, 0] - CAL.markers_probetip[:, 0],
                               np.repeat(0.5 * k[:, None], 3, axis=1))
    ref = patient_reference(ds)
    assert ref is not None and not any(ref.reasons)


# -- the pipeline ----------------------------------------------------------------------------------

def _guidance_with_reference():
    """A DynamicGuidance on a tiny synthetic scene, with a reference guard."""
    import trimesh

    from lpguide.pipeline import DynamicGuidance

    bone = trimesh.creation.box((40, 20, 60))
    bone.apply_translation([0, 0, 40])
    skin = trimesh.creation.box((120, 1, 120))
    cfg = PipelineConfig()
    guard = ReferenceGuard(np.linalg.norm(REF[[0, 0, 1]] - REF[[1, 2, 2]], axis=1), 1.0, 0.05)
    return DynamicGuidance(np.eye(4), 0.9, 0.5, bone, skin, {"L3/L4": np.array([0.0, 0.0, 30.0])}, CAL, cfg,
                           registration_frames=40, reference=guard)


def test_a_bumped_reference_withholds_and_counts_its_move_as_error():
    """The reference jumps 6 mm between two frames (bumped, or the patient moved): that frame is
    withheld with the reason, and the move is added to the estimate's covariance."""
    g = _guidance_with_reference()
    img = np.zeros((CAL.image_size_px[1], CAL.image_size_px[0]), np.uint8)
    cuff = markers_in_world(make_transform(np.eye(3), [0, 0, 60.0]), CAL)
    f0 = g.frame_markers(img, cuff, None, 10.0, 9.996, reference_mm=REF)
    assert "patient reference" not in f0.reason and f0.world_T_reference is not None
    P0 = g.tracker.P.copy()
    f1 = g.frame_markers(img, cuff, None, 12.0, 11.996, reference_mm=REF + [6.0, 0, 0])
    assert f1.status == "withheld" and f1.reason.startswith("patient reference moved 6.0 mm / 0.0 deg")
    assert np.all(np.diag(g.tracker.P)[3:] >= np.diag(P0)[3:] + 30.0)
    # a reference frame without its markers has no pose
    f2 = g.frame_markers(img, cuff, None, 14.0, 13.996)
    assert f2.reason.startswith("no pose: patient reference not tracked")


def test_jitter_along_an_unseen_normal_is_all_of_it():
    """Sagittal frames only: the jitter along their (lateral) normal is all the jitter seen
    (E|d|^2 / 2), and so is the in-plane part; with a transverse frame in the window the part
    along the normal is what that frame measured."""
    g = _guidance_with_reference()
    lateral, axial = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    # the drawn pivot moves 1 mm back and forth along y (in the sagittal planes), still along x
    g._drawn_pivots = [(np.array([0.0, (-1.0) ** k, 0.0]), lateral) for k in range(6)]
    var_xy, var_z = g._jitter_variances(lateral)
    assert var_xy == pytest.approx(2.0) and var_z == pytest.approx(2.0)  # E d^2 / 2 = 4 / 2
    # a transverse frame (normal along the spine) that puts the pivot 0.5 mm off laterally
    g._drawn_pivots[-1] = (np.array([0.5, 1.0, 0.0]), axial)
    var_xy, var_z = g._jitter_variances(lateral)
    assert var_z == pytest.approx(0.25)  # the one pair with a frame that saw x: (0.5)^2
    assert var_xy > 1.5  # in the plane it still counts in full


def test_a_frame_refined_in_its_plane_counts_its_step_there_not_the_jitter():
    """An estimate that follows breathing jitters by the breathing, which is not its error: when
    the frame's in-plane refinement placed the targets, the in-plane jitter is not counted and
    the refinement's step at the target is (a share of it per axis); without the refinement the
    jitter counts in full. Out of the plane nothing changes."""
    from lpguide.calibration import world_T_image

    g = _guidance_with_reference()
    cuff = markers_in_world(make_transform(np.eye(3), [0, 0, 60.0]), CAL)
    wTi = world_T_image(cuff, CAL)
    T = np.eye(4)
    lateral = wTi[:3, 2]
    start = g.state()

    def covariance(in_plane: bool, D=None) -> np.ndarray:
        g.restore(start)
        g._drawn_pivots = [(g.pivot_mri + [0.0, 2.0 * (-1) ** k, 0.0], lateral) for k in range(6)]
        _, C, k = g.predicted_errors(T, wTi, 10.0, in_plane, D)
        assert k == 0
        return C[0]

    jittered, refined = covariance(False), covariance(True)
    floor = g.config.error_model.in_plane_sigma_mm ** 2
    assert refined[0, 0] == pytest.approx(floor) and refined[1, 1] == pytest.approx(floor)
    assert jittered[0, 0] > 1.0  # the 2 mm back-and-forth, counted
    assert refined[2, 2] == pytest.approx(jittered[2, 2])
    D = make_transform(np.eye(3), [1.2, -1.6, 0.0])  # a 2 mm step in the plane
    stepped = covariance(True, D)
    assert stepped[0, 0] == pytest.approx(floor + (g.config.error_model.in_plane_step_share * 2.0) ** 2)


def test_scenario_rejects_a_reference_fault_without_a_reference():
    from lpguide.errors import UsageError
    from sim.scenario import validate

    with pytest.raises(UsageError, match="needs tracking.patient_reference: true"):
        validate({"faults": {"tracking": ["reference-bump"]}}, "s.yaml")
    validate({"faults": {"tracking": ["reference-bump"]}, "tracking": {"patient_reference": True}}, "s.yaml")


def test_tracking_limits_have_the_reference_step():
    lim = TrackingLimits()
    assert lim.max_reference_step_mm == 3.0 and lim.max_reference_step_deg == 2.0


def test_record_reference_option_is_checked():
    """``lpguide record --reference SUBJECT:M1,M2,M3``: parsed for the rig's Vicon, refused for the
    twin and replays (which say themselves whether they have a reference), one line when malformed."""
    from lpguide.errors import UsageError
    from lpguide_cli.sources import parse_reference, pose_source

    assert parse_reference("Patient:R1,R2,R3") == ("Patient", ("R1", "R2", "R3"))
    assert parse_reference(None) == (None, ())
    for bad in ("Patient", "Patient:R1,R2", ":R1,R2,R3"):
        with pytest.raises(UsageError, match="expected SUBJECT:M1,M2,M3"):
            parse_reference(bad)
    with pytest.raises(UsageError, match="--reference is for the rig"):
        pose_source("replay:somewhere", reference="Patient:R1,R2,R3")


@pytest.mark.shared_data  # the small run's phantom is the real SSM mean shape
@pytest.mark.slow
def test_pipeline_with_a_reference_cancels_the_patients_drift(tmp_path):
    """End to end on the twin (ssm-mean, 8 dynamic frames): a patient drifting 20 mm/min. Tracked
    in world, the targets land millimetres off in the dynamic frames; tracked relative to the
    reference on his skin, within about a millimetre, scored against the truth; the outputs say
    which frame the registration was found in."""
    import json

    import yaml

    from experiments.run import run_scenario
    from tests.conftest import SMALL_RUN

    errs = {}
    for ref in (False, True):
        scen = {**SMALL_RUN, "motion": {"drift_mm_per_min": 20.0, "breathing_amplitude_mm": 0.0},
                "tracking": {"patient_reference": ref}, "seed": 3}
        (tmp_path / f"s{ref}.yaml").write_text(yaml.safe_dump(scen))
        m = run_scenario(tmp_path / f"s{ref}.yaml", tmp_path / f"r{ref}")
        errs[ref] = m["tre_image_mm_median_before_local"]
        reg = json.loads((tmp_path / f"r{ref}" / "results" / "registration.json").read_text())
        assert (reg["patient_reference"] is not None) == ref
        assert m["unsafe_frames_shown"] == 0
    assert errs[False] > 3.0 and errs[True] < 1.5, errs
    # exported for Slicer with PLUS's reference transforms, consistent with the tracker's
    from lpguide.export import export_plus_sequence
    from lpguide.plus.sequence import read_plus_sequence

    export_plus_sequence(tmp_path / "rTrue" / "dataset", tmp_path / "r.igs.mha")
    seq = read_plus_sequence(tmp_path / "r.igs.mha")
    T = seq.transforms
    np.testing.assert_allclose(T["ReferenceToTracker"] @ T["ProbeToReference"], T["ProbeToTracker"], atol=1e-6)


def test_reference_faults_edit_only_the_reference_columns(tmp_path):
    """reference-bump shifts the reference's three markers 6 mm from the middle of the dynamic
    phase on and nothing else; reference-jump moves its first marker 15 mm toward its second in 2
    frames; on a dataset without a reference both say so."""
    from lpguide.recorder import record
    from sim.faults import copy_dataset, inject
    from tests.fakes import ListFrameSource

    phase = ["registration"] * 4 + ["dynamic"] * 6
    record(ListFrameSource([1.0 + 0.5 * k for k in range(10)]), _Poses(), tmp_path / "d", fsync=False,
           session={"protocol": {"phase": phase}})
    clean = open_dataset(tmp_path / "d").positions_mm
    for name in ("reference-bump", "reference-jump"):
        inject(copy_dataset(tmp_path / "d", tmp_path / name), name)
    d = open_dataset(tmp_path / "reference-bump").positions_mm - clean
    np.testing.assert_allclose(d[:7], 0.0, atol=1e-9)
    np.testing.assert_allclose(d[7:, 3:], np.broadcast_to([6.0, 0.0, 0.0], d[7:, 3:].shape), atol=1e-9)
    np.testing.assert_allclose(d[:, :3], 0.0, atol=1e-9)
    d = open_dataset(tmp_path / "reference-jump").positions_mm - clean
    moved = np.linalg.norm(d, axis=2) > 1e-9
    assert moved.sum() == 2 and moved[7, 3] and moved[8, 3]
    assert np.linalg.norm(d[7, 3]) == pytest.approx(15.0)
    with pytest.raises(ValueError, match="no patient reference"):
        other = tmp_path / "noref"
        copy_dataset(tmp_path / "d", other)
        s = (other / "session.json").read_text().replace('"reference_markers"', '"not_reference"')
        (other / "session.json").write_text(s)
        inject(other, "reference-bump")


def test_the_worst_reference_side_is_the_one_checked_and_the_tolerance_follows_the_noise():
    """A marker moved so that only the sides away from R1-R2 change is caught too (the largest
    deviation is the one judged); the tolerance is 5 x the measured distance noise within
    [1, 5] mm unless fixed; the marker noise is the distance noise / sqrt(2)."""
    ds, _, _ = dataset_with_reference(n=300, sigma=0.15)
    ref = patient_reference(ds)
    assert 0.13 < ref.guard.marker_sigma_mm < 0.17
    m = ds.positions_mm[5, 3:].copy()
    m[2] += 4.0 * (m[1] - m[2]) / np.linalg.norm(m[1] - m[2])  # R3 toward R2: R1-R2 unchanged
    why = ref.guard.check(m)
    assert why.startswith("tracking fault: patient reference marker distance R2-R3"), why
    noisy, _, _ = dataset_with_reference(n=300, sigma=0.5)
    r = patient_reference(noisy)
    assert r.guard.tolerance_mm == pytest.approx(5.0 * r.noise_mm) and 2.5 < r.guard.tolerance_mm < 5.0
    fixed = patient_reference(noisy, TrackingLimits(marker_tolerance_mm=2.5))
    assert fixed.guard.tolerance_mm == 2.5
    d = r.to_dict()
    assert d["markers"] == ["R1", "R2", "R3"] and d["probe_markers"] == ["P1", "P2", "P3"]
    assert d["marker_distance_noise_mm"] == pytest.approx(r.noise_mm, abs=1e-4) and d["n_frames_unusable"] >= 0


def test_a_reference_that_jumps_during_the_sweep_refuses_the_registration():
    """largest_step names the first pair of consecutive rows between which the reference moved
    beyond the limits (at the given point), and says nothing for a reference that only drifts."""
    ds, _, _ = dataset_with_reference(n=20)
    ref = patient_reference(ds)
    near = np.array([60.0, 0.0, 950.0])
    lim = TrackingLimits()
    assert ref.largest_step(range(20), near, lim) == ""  # the patient turns 8 deg over 20 frames
    assert ref.largest_step(range(20), near, TrackingLimits(max_reference_step_mm=0.5)) != ""
    ds.positions_mm[12:, 3:] += [0.0, 5.0, 0.0]  # knocked 5 mm at row 12
    ref = patient_reference(ds)
    why = ref.largest_step(range(20), near, lim)
    # (the patient's own turn between those frames adds to the knock at that point)
    assert why.startswith("patient reference moved ") and "between frames 11 and 12" in why
    assert "register again" in why
    assert ref.largest_step(range(12), near, lim) == ""  # before the knock
    assert ref.largest_step(range(20), near, TrackingLimits(max_reference_step_mm=6.0)) == ""
    last, _, _ = dataset_with_reference(n=20)
    last.positions_mm[19, 3:] += [0.0, 5.0, 0.0]  # knocked at the sweep's very last frame
    assert "between frames 18 and 19" in patient_reference(last).largest_step(range(20), near, lim)


def _speeds(moves, times, n_now=(1.0, 0.0, 0.0)):
    """``drift_speed`` at each time, the maintained estimate moved by ``moves(t)`` (mm, world)
    from the registration (made at t = 0; the first dynamic frame is ``times[0]``)."""
    n_now = np.asarray(n_now, float)
    g = _guidance_with_reference()
    g.t_registration = 0.0
    out = []
    for t in times:
        g.tracker.T = make_transform(np.eye(3), moves(t))
        out.append(g.drift_speed(t, n_now))
    return np.array(out)


def test_the_new_views_settling_step_is_not_a_drift():
    """The first sagittal frames step the estimate 2.5 mm along the spine (what the transverse
    sweep saw least) and it stays there: once the settled reading exists, the drift carried on
    over the 140 s since the registration is under 0.1 mm, where the whole move would be 2.5 mm."""
    times = np.arange(60.0, 142.0, 2.0)
    v = _speeds(lambda t: [0.0, 0.0, 2.5], times)
    settle = PipelineConfig().error_model.drift_settle_s
    assert v[0] * times[0] == pytest.approx(2.5)  # before the anchor's baseline: the whole move
    later = times >= times[0] + 2 * settle
    assert np.all(v[later] * times[later] < 0.1)


def test_a_steady_drift_is_still_a_drift():
    """A patient drifting 3 mm/min in the frame's plane from the registration on, with or
    without a settling step on top: the speed is the drift's, from the first frame to the last."""
    times = np.arange(60.0, 142.0, 2.0)
    rate = 0.05
    steady = _speeds(lambda t: [0.0, 0.6 * rate * t, 0.8 * rate * t], times)
    assert steady == pytest.approx(rate, rel=1e-6)
    stepped = _speeds(lambda t: [0.0, 0.6 * rate * t, 0.8 * rate * t + (2.5 if t >= 60 else 0.0)], times)
    assert np.all(stepped >= rate - 1e-9)


def test_a_move_along_the_frames_normal_is_not_seen_drift():
    """The estimate moving along the frame's normal (laterally, under sagittal frames) is the
    filter reading the anatomy's shape, not a drift this view saw."""
    times = np.arange(60.0, 142.0, 2.0)
    v = _speeds(lambda t: [0.05 * t, 0.0, 0.0], times)
    assert np.all(v == 0.0)


def test_an_unseen_sideways_move_of_the_estimate_joins_its_out_of_plane_error():
    """Sagittal frames place the spine sideways only through its shape: when the drawn estimate
    has moved 1.5 mm along the frame's normal since the registration's sweep saw that direction,
    the move is one more standard deviation of the error along the normal; a move in the frame's
    plane adds nothing there, and once a frame whose plane holds the normal has drawn the moved
    estimate, nothing is unconfirmed any more."""
    g = _guidance_with_reference()
    g.t_registration = 0.0
    cuff = markers_in_world(make_transform(np.eye(3), [0, 0, 60.0]), CAL)
    wTi = world_T_image(cuff, CAL)
    n, u = wTi[:3, 2] / np.linalg.norm(wTi[:3, 2]), wTi[:3, 0] / np.linalg.norm(wTi[:3, 0])
    start = g.state()

    def zz(T, views=()) -> float:
        g.restore(start)
        g._normals = list(views)
        _, C, k = g.predicted_errors(T, wTi, 10.0, False)
        return float(C[k, 2, 2])

    T0 = g.T_registration
    base = zz(T0)
    sideways = make_transform(np.eye(3), 1.5 * n) @ T0
    assert zz(sideways) == pytest.approx(base + 1.5**2, abs=0.02)
    assert zz(make_transform(np.eye(3), 1.5 * u) @ T0) == pytest.approx(base, abs=0.02)
    seen = [(5.0, u.copy(), sideways)]  # a transverse frame (normal along u) drew the moved estimate
    assert zz(sideways, seen) == pytest.approx(base, abs=0.02)
