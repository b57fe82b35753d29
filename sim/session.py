"""Simulate a scenario into a dataset: the twin's screen grabber and Vicon through the real recorder.

What the rig would record goes into the dataset (``images/``, ``poses.csv``, ``session.json``, and
``phantom/`` holding only the MRI DICOM series and its landmarks, the clinician's planning data);
what only the twin knows goes into the truth sidecar ``truth/`` (true poses, true ``world_T_mri(t)``,
true bone surface and masks per frame, the scenario and every seed, and in ``truth/phantom/`` the
true meshes, the phantom's parameters, the MRI's generation record and the true landmarks). The
pipeline never reads ``truth/``: a dataset without it processes to the same results.

Seeds: the scenario's master ``seed`` is split with :class:`numpy.random.SeedSequence` into one
stream per purpose (ultrasound speckle and noise, tracking, motion, each trajectory), so that
changing one part leaves the draws of the others unchanged; the derived seeds are recorded.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lpguide.calibration import GE_9L_FIELD_WIDTH_MM, ProbeCalibration
from lpguide.hardware.screen_layout import LOGIQ_E9
from lpguide.hardware.types import ScreenFrame
from lpguide.io_utils import MARKER_NAME, atomic_output_dir, check_output_dir, to_jsonable
from lpguide.progress import progress
from lpguide.recorder import record
from sim.capture import CaptureParams, capture, capture_params_from_scenario
from sim.faults import inject
from sim.motion import PatientMotion, motion_params_from_scenario
from sim.phantom.library import build_phantom
from sim.phantom.model import Phantom
from sim.pressure import ProbePressure, PushedMotion, pressure_params_from_scenario
from sim.reference import PatientReferenceModel, ReferenceParams, reference_markers_mri
from sim.tracking import SimPoseSource, tracking_params_from_scenario
from sim.trajectory import Trajectory, dynamic_sweep, registration_sweep, world_pose_fn
from sim.ultrasound import UltrasoundParams, UltrasoundSimulator
from sim.ultrasound.screen import compose_screen

SEED_PURPOSES = ("ultrasound", "tracking", "motion", "registration_sweep", "dynamic_sweep", "calibration",
                 "reference", "planning", "pressure")
SWEEP_GAP_S = 10.0  # between the registration sweep and the dynamic sweep
DATASET_KIND = "simulated-dataset"  # the output kind of ``lpguide simulate`` (io_utils markers)


def derived_seeds(seed: int) -> dict[str, int]:
    """One 32-bit seed per purpose, derived from the master seed."""
    children = np.random.SeedSequence(seed).spawn(len(SEED_PURPOSES))
    return {p: int(c.generate_state(1)[0]) for p, c in zip(SEED_PURPOSES, children)}


def phantom_from_scenario(s: dict) -> Phantom:
    """Build the scenario's phantom (name or mesh path, skin depth, variation, scoliosis)."""
    ph = s["phantom"]
    overrides: dict = {"tissue": {"skin_depth_mm": ph["skin_depth_mm"]}}
    if ph["name"] == "kyoto-lp2a" and ph["scoliosis_cobb_deg"]:
        overrides["scoliosis"] = {"cobb_deg": ph["scoliosis_cobb_deg"]}
    if ph["name"] == "kyoto-lp2a":
        overrides["vertebrae"] = ph["vertebrae"]
    return build_phantom(ph["name"], seed=ph["seed"], overrides=overrides, levels=ph["levels"])


def ultrasound_params_from_scenario(s: dict, seed: int) -> UltrasoundParams:
    """Scanner settings of the scenario's ``ultrasound`` section (its ``appearance`` first, then
    the section's own keys, which it never sets: :mod:`sim.ultrasound.appearance`)."""
    from sim.ultrasound.appearance import appearance_overrides

    u = s["ultrasound"]
    nf = u["noise_floor"]
    return UltrasoundParams(
        **appearance_overrides(u["appearance"]),
        depth_in=u["depth_in"], gain=float(u["gain"]), frequency_mhz=float(u["frequency_mhz"]),
        lines=u["lines"], samples=u["samples"], dynamic_range_db=float(u["dynamic_range_db"]),
        tgc_db=tuple(u["tgc_db"]), tissue_echogenicity=float(u["speckle"]),
        noise_floor_db=UltrasoundParams().noise_floor_db + (20 * math.log10(nf) if nf > 0 else -96.0),
        reverberation=float(u["reverberation"]), seed=seed,
        tissue_sound_speed_m_s=float(u["tissue_sound_speed_m_s"]),
        fat_sound_speed_m_s=float(u["fat_sound_speed_m_s"]), fat_thickness_mm=float(u["fat_thickness_mm"]),
    )


def _sweep_levels(phantom: Phantom) -> dict[str, str]:
    """The levels the registration sweep runs between (cranial to caudal), as ``session.json`` says."""
    from lpguide.landmarks import level_sort_key

    levels = sorted(phantom.landmarks.alignment_centres, key=level_sort_key)
    return {"from": levels[0], "to": levels[-1]}


def protocol_trajectory(phantom: Phantom, s: dict, seeds: dict[str, int]) -> Trajectory:
    """The scenario's probe path: registration sweep (horizontal), then dynamic sweep (vertical)."""
    p = s["protocol"]
    parts = []
    if p["registration_sweep"]:
        levels = [lv for lv in p["landmark_captures"] if lv in phantom.landmarks.alignment_centres]
        parts.append(registration_sweep(phantom, frame_rate_hz=p["frame_rate_hz"], landmark_levels=levels,
                                        speed_mm_s=float(p["sweep_speed_mm_s"]),
                                        dwell_frames=2, seed=seeds["registration_sweep"],
                                        return_pass=p["registration_return"],
                                        landmark_offset_mm=float(p["landmark_capture_offset_mm"])))
    if p["dynamic_frames"] > 0:
        parts.append(dynamic_sweep(phantom, n_frames=p["dynamic_frames"], frame_rate_hz=p["frame_rate_hz"],
                                   seed=seeds["dynamic_sweep"], transverse_every=p["dynamic_transverse_every"]))
    if not parts:
        raise ValueError("the scenario's protocol has neither a registration sweep nor dynamic frames")
    return Trajectory.concatenate(parts, gap_s=SWEEP_GAP_S) if len(parts) > 1 else parts[0]


class SimFrameSource:
    """The twin's capture card: a simulated Logiq E9 screen at each scheduled frame time, through
    the card's capture path (:mod:`sim.capture`: scaling, MJPEG, levels; lossless by default).

    Keeps the :class:`~lpguide.hardware.protocols.FrameSource` contract. The truth of every
    delivered frame (the simulator's :class:`~sim.ultrasound.SimFrame`) is kept in :attr:`truth`.
    """

    def __init__(self, simulator: UltrasoundSimulator, trajectory: Trajectory, motion: PatientMotion,
                 show_progress: bool = False, capture_params: CaptureParams | None = None):
        self.sim = simulator
        self.capture = capture_params if capture_params is not None else CaptureParams()
        self.traj = trajectory
        self.motion = motion
        p = simulator.params
        self.layout = LOGIQ_E9[p.depth_in]
        self.calibration = _crop_calibration(simulator)  # what the rig's calibration file would say
        self.truth: list = []
        self.keep_truth = True  # False: :attr:`truth` stays empty (a live session's hour of frames)
        self._i = 0
        self._closed = False
        self._bar = progress(range(len(trajectory.times_s)), desc="simulate frames", unit="frame") if show_progress else None
        self._bar_iter = iter(self._bar) if self._bar is not None else None

    def read(self) -> ScreenFrame | None:
        if self._closed or self._i >= len(self.traj.times_s):
            return None
        i = self._i
        f = self.sim.simulate(self.traj.poses[i], frame_index=i)
        p = self.sim.params
        screen = compose_screen(f.bmode, self.layout, depth_in=p.depth_in, gain=p.gain,
                                frequency_mhz=p.frequency_mhz, dynamic_range_db=p.dynamic_range_db,
                                focus_mm=p.focus_mm)
        screen = capture(screen, self.capture)  # what the capture card delivers (sim/capture.py)
        if self.keep_truth:
            self.truth.append(f)
        self._i += 1
        if self._bar_iter is not None:
            next(self._bar_iter, None)
        return ScreenFrame(image=screen, timestamp_s=float(self.traj.times_s[i]), index=i)

    def describe(self) -> dict:
        p = self.sim.params
        return {"kind": "sim", "device": "digital twin (GE Logiq E9 + 9L, simulated)",
                "size_px": list(self.layout.screen_size_px),
                "requested_rate_hz": None, "n_frames": len(self.traj.times_s),
                "ultrasound": p.to_dict(),
                "capture": asdict(self.capture)}

    def close(self) -> None:
        self._closed = True


def _crop_calibration(sim: UltrasoundSimulator) -> ProbeCalibration:
    """Calibration of the B-mode image as the pipeline crops it from the screen."""
    lay = LOGIQ_E9[sim.params.depth_in]
    _, _, w, h = lay.image_rect_px
    return ProbeCalibration(image_size_px=(w, h), field_width_mm=lay.field_width_mm, depth_mm=lay.depth_mm)


def calibration_error(scenario: dict, seed: int) -> np.ndarray:
    """(4, 4) the error of the rig's calibration, in the image frame: the recorded
    ``probetip_T_image`` is the true one times this. Each axis' rotation (about the probe face,
    deg) and translation (mm) drawn from N(0, ``tracking.calibration_error_deg`` / ``_mm``)."""
    from scipy.spatial.transform import Rotation

    from lpguide.geometry.transforms import make_transform

    tr = scenario["tracking"]
    rng = np.random.default_rng(seed)
    rot = rng.normal(0.0, float(tr["calibration_error_deg"]), 3)
    t = rng.normal(0.0, float(tr["calibration_error_mm"]), 3)
    R = Rotation.from_rotvec(np.radians(rot)).as_matrix()
    face = np.array([0.5 * GE_9L_FIELD_WIDTH_MM, 0.0, 0.0])  # rotate about the face centre
    return make_transform(R, face - R @ face + t)


def _recorded_calibration(true: ProbeCalibration, error: np.ndarray) -> ProbeCalibration:
    """What the rig's calibration file says: the true calibration with its error."""
    import dataclasses

    return dataclasses.replace(true, probetip_T_image=true.probetip_T_image @ error)


def _stated_calibration(calib: ProbeCalibration, scenario: dict) -> ProbeCalibration:
    """The calibration file with the accuracy it states (the twin states its drawn error's sigma)."""
    import dataclasses

    tr = scenario["tracking"]
    return dataclasses.replace(calib, error_mm=float(tr["calibration_error_mm"]),
                               error_deg=float(tr["calibration_error_deg"]))


@dataclass
class SimRun:
    """Everything one simulated run is made of (built by :func:`build_sim_run`)."""

    scenario: dict
    seeds: dict[str, int]
    phantom: Phantom
    motion: PatientMotion | PushedMotion
    trajectory: Trajectory
    simulator: UltrasoundSimulator
    frames: SimFrameSource
    poses: SimPoseSource
    session: dict
    phantom_s: float
    anatomy: Phantom | None = None  # the spine as the probe meets it (flexed); None: the phantom's
    posture: dict | None = None  # vertebra -> mri_T_flexed (sim/posture.py); None: rigid
    calibration_true: ProbeCalibration | None = None  # the rig's true calibration (the session's has its error)
    calibration_error: np.ndarray | None = None  # recorded probetip_T_image = true @ this
    reference: PatientReferenceModel | None = None  # the patient reference, when the rig has one


def build_sim_run(scenario: dict, *, show_progress: bool = True) -> SimRun:
    """Phantom, motion, probe path, simulator and the twin's two sources for a validated scenario."""
    import sys

    t0 = time.perf_counter()
    seeds = derived_seeds(scenario["seed"])
    print(f"building phantom {scenario['phantom']['name']} ...", file=sys.stderr, flush=True)
    phantom = phantom_from_scenario(scenario)
    anatomy, posture = phantom, None
    if scenario["posture"]["flexion_deg_per_level"]:  # the MRI keeps the neutral spine
        from sim.posture import flexed_phantom

        anatomy, posture = flexed_phantom(phantom, float(scenario["posture"]["flexion_deg_per_level"]))
    t_phantom = time.perf_counter() - t0
    motion = PatientMotion(motion_params_from_scenario(scenario, seed=seeds["motion"]))
    traj = protocol_trajectory(anatomy, scenario, seeds)
    pressure = ProbePressure(pressure_params_from_scenario(scenario, seeds["pressure"]))
    if not pressure.params.is_off:  # the probe pressed in: the patient pushed, the tissue compressed
        motion = PushedMotion(motion, pressure, traj)
        traj = pressure.pressed(traj)
    sim = UltrasoundSimulator(anatomy, ultrasound_params_from_scenario(scenario, seeds["ultrasound"]))
    calib_true = _crop_calibration(sim)
    calib_error = calibration_error(scenario, seeds["calibration"])
    calib_crop = _stated_calibration(_recorded_calibration(calib_true, calib_error), scenario)
    frames = SimFrameSource(sim, traj, motion, show_progress=show_progress,
                            capture_params=capture_params_from_scenario(scenario))
    frames.calibration = calib_crop
    margin = 1.0  # tracker runs a little before the first and after the last frame, s
    reference = None
    tr = scenario["tracking"]
    if tr["patient_reference"]:  # on the patient's skin, placed on the MRI's (neutral) patient
        rp = ReferenceParams(breathing_fraction=float(tr["reference_breathing_fraction"]),
                             slip_mm_per_min=float(tr["reference_slip_mm_per_min"]), seed=seeds["reference"])
        targets = np.array(list(phantom.landmarks.interspinous_targets.values()))
        reference = PatientReferenceModel(reference_markers_mri(phantom.skin, targets, rp), motion, rp)
    poses = SimPoseSource(world_pose_fn(traj, motion), calib_true,
                          tracking_params_from_scenario(scenario, seed=seeds["tracking"]),
                          t_start=traj.t_start_s - margin, t_end=traj.t_end_s + margin,
                          reference_fn=reference)
    protocol = {
        "phase": [("dynamic" if t == "dynamic" else "registration") for t in traj.tags],
        "landmark_frames": {lv: [int(i) for i in idx] for lv, idx in traj.landmark_captures().items()},
        "frame_rate_hz": scenario["protocol"]["frame_rate_hz"],
        **({"registration_sweep": _sweep_levels(phantom)} if scenario["protocol"]["registration_sweep"] else {}),
    }
    session = {
        "settings": {"machine": "GE Logiq E9 (simulated)", "probe": "9L", "screen_layout": "LOGIQ_E9",
                     "depth_in": sim.params.depth_in, "gain": sim.params.gain,
                     "frequency_mhz": sim.params.frequency_mhz, "lines": sim.params.lines,
                     "dynamic_range_db": sim.params.dynamic_range_db},
        "calibration": calib_crop,
        "protocol": protocol,
    }
    return SimRun(scenario, seeds, phantom, motion, traj, sim, frames, poses, session, t_phantom,
                  anatomy, posture, calib_true, calib_error, reference)


def sim_sources(scenario: dict) -> tuple[SimFrameSource, SimPoseSource]:
    """The twin's frame and pose sources for a scenario (for ``lpguide record --frames sim``)."""
    run = build_sim_run(scenario)
    return run.frames, run.poses


def simulate_scenario(scenario: dict, out: str | Path, *, show_progress: bool = True,
                      with_mri: bool = True) -> dict:
    """Simulate a validated scenario into the dataset folder ``out`` (written atomically).

    Returns a summary: frame counts, seeds, timings (s) and the recorder's summary.
    """
    t0 = time.perf_counter()
    inputs = scenario_inputs(scenario)
    check_output_dir(out, DATASET_KIND, inputs=inputs)  # before the work, not after it
    run = build_sim_run(scenario, show_progress=show_progress)
    session = dict(run.session, mri="phantom/mri" if with_mri else None, landmarks="phantom/landmarks.json")
    with atomic_output_dir(out, DATASET_KIND, inputs=inputs) as tmp:
        t1 = time.perf_counter()
        # one thread encodes the PNGs while the next frame is simulated (the same files)
        rec = record(run.frames, run.poses, tmp / "dataset.partial", pairing=scenario["protocol"]["pairing"],
                     session=session, encode_workers=1)
        t_record = time.perf_counter() - t1
        if rec["stopped_by"] == "interrupt":
            raise KeyboardInterrupt  # the recorder keeps a cut-short recording; a simulation is void
        # the recorder wants a fresh folder; its contents become the dataset's top level
        (tmp / "dataset.partial" / MARKER_NAME).unlink()
        for item in (tmp / "dataset.partial").iterdir():
            item.rename(tmp / item.name)
        (tmp / "dataset.partial").rmdir()
        for name in scenario["faults"]["tracking"]:  # as a faulty rig or export would leave them
            inject(tmp, name)
        write_truth(tmp / "truth", run)
        timings = export_planning(run, tmp / "phantom", tmp / "truth", with_mri=with_mri)
        phase = run.session["protocol"]["phase"]
        summary = {"n_frames": rec["n_frames"], "n_frames_registration": phase.count("registration"),
                   "n_frames_dynamic": phase.count("dynamic"),
                   "landmark_frames": run.session["protocol"]["landmark_frames"], "seeds": run.seeds,
                   "faults_injected": list(scenario["faults"]["tracking"]),
                   "phantom_s": round(run.phantom_s, 2), "simulate_record_s": round(t_record, 2),
                   **timings, "total_s": round(time.perf_counter() - t0, 2)}
        (tmp / "truth" / "summary.json").write_text(json.dumps(summary, indent=2, default=to_jsonable) + "\n")
    return summary


def export_planning(run: SimRun, planning: Path, truth: Path, *, with_mri: bool = True) -> dict:
    """The planning data of a run as a clinician would get it: the phantom's MRI (DICOM) and its
    planning landmarks (with the scenario's marking error) in ``planning``; what only the twin
    knows (true meshes and landmarks, the marking error) in ``truth/phantom`` (``truth`` is made
    when missing). Returns the export's timings (s)."""
    from sim.phantom.export import export_phantom

    scenario = run.scenario
    timings = export_phantom(run.phantom, planning, voxel=scenario["mri"]["voxel_mm"],
                             mri_seed=scenario["seed"],
                             mri_params={"noise_sigma": scenario["mri"]["noise_sigma"],
                                         "bias_field": scenario["mri"]["bias_field"],
                                         **_mri_appearance(scenario["mri"])},
                             with_mri=with_mri)
    truth.mkdir(parents=True, exist_ok=True)
    move_truth_out_of_planning(planning, truth)
    mark_planning_landmarks(planning / "landmarks.json", float(scenario["mri"]["landmark_error_mm"]),
                            run.seeds["planning"], truth / "planning_error.json")
    return timings


def _mri_appearance(mri: dict) -> dict:
    """The synthetic MRI's appearance parameters (none for the ideal one, whose cached series keep
    their keys)."""
    if mri["appearance"] == "ideal":
        return {}
    return {"appearance": mri["appearance"], "cortex_mm": float(mri["cortex_mm"])}


#: What export_phantom writes that a clinician would not have: the true meshes, the phantom's
#: parameters and the synthetic MRI's generation record (its true intensity classes).
TRUTH_ONLY = ("bones", "bone.stl", "skin.stl", "tissue.stl", "dural_sac.stl", "phantom.json", "mri.json")


def move_truth_out_of_planning(planning: Path, truth: Path) -> None:
    """Leave in ``planning`` (the dataset's ``phantom/``) only the MRI series and the planning
    landmarks; the rest (:data:`TRUTH_ONLY`) moves to ``truth/phantom/``, beside a copy of the
    true landmarks (the planning ones may carry an error)."""
    dest = truth / "phantom"
    dest.mkdir()
    for name in TRUTH_ONLY:
        if (planning / name).exists():
            (planning / name).rename(dest / name)
    shutil.copy2(planning / "landmarks.json", dest / "landmarks.json")


def mark_planning_landmarks(path: Path, error_mm: float, seed: int, record_to: Path) -> None:
    """The clinician's landmarks: each spinous tip, alignment centre and interspinous target of
    the true ``landmarks.json`` at ``path`` moved by a seeded Gaussian error whose RMS over the
    three axes is ``error_mm`` (rewritten in place; nothing to do at 0). What each moved is
    written to ``record_to`` (truth)."""
    if error_mm <= 0:
        return
    from lpguide.landmarks import Landmarks

    lm = Landmarks.load(path)
    rng = np.random.default_rng(seed)
    sigma = error_mm / math.sqrt(3.0)
    moved: dict[str, dict[str, list[float]]] = {}
    for kind in ("spinous_tips", "alignment_centres", "interspinous_targets"):
        pts = getattr(lm, kind)
        d = {k: rng.normal(0.0, sigma, 3) for k in sorted(pts)}
        setattr(lm, kind, {k: np.asarray(v, float) + d[k] for k, v in pts.items()})
        moved[kind] = {k: [round(float(x), 4) for x in v] for k, v in d.items()}
    lm.save(path)
    record_to.write_text(json.dumps({"landmark_error_mm": error_mm, "seed": seed,
                                     "planning_minus_true_mm": moved}, indent=2) + "\n")


def scenario_inputs(scenario: dict) -> list[Path]:
    """The files a scenario reads (a phantom given as a mesh path): an output may not touch them."""
    name = scenario["phantom"]["name"]
    p = Path(name)
    return [p] if p.suffix and p.exists() else []


def write_truth(folder: Path, run: SimRun) -> None:
    """The truth sidecar: everything the twin knows, per frame and per run."""
    import yaml

    scenario, seeds, phantom, traj = run.scenario, run.seeds, run.phantom, run.trajectory
    motion, poses, frames = run.motion, run.poses, run.frames
    folder.mkdir(parents=True)
    n = len(frames.truth)
    t = traj.times_s[:n]
    world_T_mri = motion.world_T_mri(t)
    mri_T_probetip = np.stack([f.mri_T_probetip for f in frames.truth]) if n else np.zeros((0, 4, 4))
    (folder / "scenario.yaml").write_text(yaml.safe_dump(scenario, sort_keys=False))
    meta = {
        "frames": "per frame index of the dataset (images/NNNNNN.png)",
        "seeds": seeds,
        "motion": motion.draw_params(),
        "trajectory": traj.to_dict(),
        "tracking": poses.describe(),
        "ultrasound": frames.sim.params.to_dict(),
        "bmode_pixel_spacing_mm": list(frames.truth[0].pixel_spacing_mm) if n else None,
        "bmode_shape": list(frames.truth[0].bmode.shape) if n else None,
        "phantom": phantom.name,
        # the calibration as it truly is (the session's is the rig's file, with its error)
        "probetip_T_image": None if run.calibration_true is None else run.calibration_true.probetip_T_image,
        "calibration_error": run.calibration_error,
        "patient_reference": None if run.reference is None else run.reference.describe(),
    }
    if run.posture is not None:  # the procedure's spine differs from the MRI's: keep it
        from sim.posture import reference_level

        meta["posture"] = {"flexion_deg_per_level": float(scenario["posture"]["flexion_deg_per_level"]),
                           "reference_level": reference_level(phantom.levels),
                           "mri_T_flexed": run.posture,
                           "note": "world_T_mri is the reference vertebra's; vertebra k truly lies at "
                                   "world_T_mri @ mri_T_flexed[k]; bone.stl and landmarks.json here are "
                                   "the flexed spine in that frame"}
        run.anatomy.bone_mesh().export(folder / "bone.stl")
        run.anatomy.landmarks.save(folder / "landmarks.json")
    (folder / "truth.json").write_text(json.dumps(meta, indent=2, default=to_jsonable) + "\n")
    np.savez_compressed(
        folder / "frames.npz",
        time_s=t,
        world_T_mri=world_T_mri,
        mri_T_probetip=mri_T_probetip,
        world_T_probetip=world_T_mri @ mri_T_probetip if n else mri_T_probetip,
        bone_surface_px=np.stack([f.bone_surface_px for f in frames.truth]) if n else np.zeros((0, 0)),
        bone_mask=np.packbits(np.stack([f.bone_mask for f in frames.truth]), axis=-1) if n else np.zeros(0, np.uint8),
        shadow_mask=np.packbits(np.stack([f.shadow_mask for f in frames.truth]), axis=-1) if n else np.zeros(0, np.uint8),
        tags=np.array(traj.tags[:n]),
    )
    np.savez_compressed(folder / "tracker.npz", time_s=poses.true_times_s,
                        world_T_probetip=poses.true_world_T_probetip, markers_mm=poses.true_markers_mm)
