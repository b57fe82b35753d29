"""The ``lpguide`` command: one entry point for the twin (:mod:`sim`) and the pipeline (:mod:`lpguide`).

This package is the only place where the two meet; :mod:`lpguide` itself never imports :mod:`sim`.
Every subcommand prints a one-line error and exits non-zero on bad input, never a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from lpguide import __version__
from lpguide.config import EDGE_METHODS, LOCAL_MODES, REGISTRATION_VARIANTS
from lpguide.errors import LpguideError, UsageError
from lpguide.io_utils import dumps_json
from sim.mri_params import THESIS_VOXEL_MM


def _voxel(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"voxel size '{text}': expected three numbers in mm, e.g. 0.293,0.293,1.0") from None
    if len(v) != 3 or min(v) <= 0:
        raise argparse.ArgumentTypeError(f"voxel size '{text}': expected three positive numbers in mm")
    return v  # type: ignore[return-value]


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': expected a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v}: must be at least 1")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': expected a number") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text}: must be a positive number")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}': expected a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v}: a port is 0-65535 (0: any free port)")
    return v


def _levels(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand (``lpguide SUBCOMMAND --help``)."""
    p = argparse.ArgumentParser(prog="lpguide", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"lpguide {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    ph = sub.add_parser("phantom", help="build and list phantoms (bone meshes, landmarks, MRI)")
    phs = ph.add_subparsers(dest="phantom_command", metavar="SUBCOMMAND", required=True)
    phs.add_parser("list", help="list the named phantoms", description="List the named phantoms.")
    b = phs.add_parser("build", help="build a phantom: meshes (STL), landmarks JSON, DICOM MR series",
                       description="Build a phantom into DIR: bones/*.stl, bone.stl, skin.stl, tissue.stl, "
                                   "dural_sac.stl, landmarks.json, phantom.json, mri/ (DICOM MR series) and mri.json.")
    b.add_argument("name", help="kyoto-lp2a | visible-human | ssm-mean | totalseg-ct | a mesh file (STL/OBJ/PLY)")
    b.add_argument("--out", required=True, type=Path, help="output folder (replaced only on success)")
    b.add_argument("--seed", type=int, default=None, help="seeded anatomical variation (kyoto-lp2a); none = nominal")
    b.add_argument("--skin-depth", type=float, default=None, metavar="MM", help="skin to spinous tips, mm (default from the phantom file)")
    b.add_argument("--levels", type=_levels, default=None, help="level names of a mesh file's parts, cranial first, e.g. L2,L3,L4,L5")
    b.add_argument("--voxel", type=_voxel, default=THESIS_VOXEL_MM, metavar="I,J,K",
                   help=f"MRI voxel size in mm (default {','.join(map(str, THESIS_VOXEL_MM))})")
    b.add_argument("--no-mri", action="store_true", help="skip the synthetic MRI")
    b.add_argument("--mri-seed", type=int, default=0, help="seed of the MRI noise")

    mri = sub.add_parser("mri", help="MRI ground-truth path: DICOM -> bone mesh -> point cloud")
    mris = mri.add_subparsers(dest="mri_command", metavar="SUBCOMMAND", required=True)
    s = mris.add_parser("segment", help="segment bone in a DICOM series into bone.stl and bone.pcd",
                        description="Load a DICOM series, threshold bone (automatic unless --threshold), remove "
                                    "islands, marching cubes -> bone.stl (LPS mm), point cloud with normals -> bone.pcd. "
                                    "The bone's contrast is measured (--contrast auto): bright to its surface (CT, "
                                    "an ideal MRI) or bright marrow in a dark cortical shell (a T1-weighted MRI), "
                                    "whose outer boundary is then the surface.")
    s.add_argument("dicom_dir", type=Path, help="folder holding one DICOM series")
    s.add_argument("--out", required=True, type=Path, help="output folder (replaced only on success)")
    s.add_argument("--threshold", type=_positive_float, default=None, help="bone intensity threshold (default: automatic)")
    s.add_argument("--contrast", choices=("auto", "bright", "cortex"), default="auto",
                   help="where the bone surface is: auto (measured, the default), bright (the iso-surface at "
                        "the threshold) or cortex (the outer boundary of the dark shell around the marrow)")

    sm = sub.add_parser("simulate", help="simulate a scenario into a dataset (the twin through the real recorder)",
                        description="Simulate SCENARIO (YAML; see scenarios/ and 'lpguide scenario defaults') into "
                                    "DATASET: images/, poses.csv, session.json, phantom/ (MRI DICOM + landmarks) "
                                    "and the truth sidecar truth/ (never read by the pipeline).")
    sm.add_argument("scenario", type=Path, help="scenario YAML file, e.g. scenarios/default.yaml")
    sm.add_argument("--out", required=True, type=Path, help="dataset folder (replaced only on success)")
    sm.add_argument("--no-mri", action="store_true", help="skip the phantom's synthetic MRI")

    rc = sub.add_parser("record", help="record frames paired with tracker poses into a dataset",
                        description="Pair a frame source with a pose source and record the dataset layout of "
                                    "conventions.md. Sources: rig[:DEVICE|HOST], sim[:SCENARIO], replay:PATH "
                                    "(a dataset folder or a PLUS .igs.mha/.seq.nrrd file).")
    rc.add_argument("--frames", required=True, help="rig[:DEVICE] | sim[:SCENARIO.yaml] | replay:PATH")
    rc.add_argument("--poses", required=True, help="rig[:HOST[:PORT]] | sim[:SCENARIO.yaml] | replay:PATH")
    rc.add_argument("--out", required=True, type=Path, help="new dataset folder")
    rc.add_argument("--pairing", choices=("latest", "interpolate"), default="latest",
                    help="latest: the newest pose at each frame (the thesis' rule); interpolate: between the bracketing samples")
    rc.add_argument("--max-frames", type=_positive_int, default=None, help="stop after N frames (default: until the source ends or Ctrl-C)")
    rc.add_argument("--calibration", type=Path, default=None, help="probe calibration file (JSON/YAML) stored in session.json")
    rc.add_argument("--reference", default=None, metavar="SUBJECT:M1,M2,M3",
                    help="rig only: a patient reference tracked with the probe (its Vicon subject and three "
                         "marker names); the pipeline then tracks the probe relative to the patient")

    ins = sub.add_parser("inspect", help="counts, rates, gaps, occlusions and time offsets of a dataset or PLUS file",
                         description="Summarise a recorded dataset (counts, frame and tracker rates, gaps, "
                                     "occlusions per marker, frame-pose time offsets, tracking checks) or a PLUS "
                                     "sequence file (.igs.mha, .seq.mha, .seq.nrrd: frames, rate, image size, "
                                     "transforms with their OK/INVALID counts, timestamps).")
    ins.add_argument("dataset", type=Path, help="dataset folder or PLUS sequence file")
    ins.add_argument("--json", action="store_true", help="print the summary as JSON")

    ex = sub.add_parser("export-plus", help="export a dataset as a PLUS sequence file (3D Slicer opens it)",
                        description="Write the dataset's B-mode images (cropped from the screens) with per-frame "
                                    "ProbeToTracker, ImageToProbe and ImageToTracker transforms as a PLUS sequence "
                                    "file (.igs.mha or .seq.nrrd).")
    ex.add_argument("dataset", type=Path)
    ex.add_argument("--out", required=True, type=Path, help="output .igs.mha or .seq.nrrd file")

    pl = sub.add_parser("plan", help="plan from a patient's own data: landmarks, targets, entry points, for 3D Slicer",
                        description="Read the planning source (a DICOM series, a NIfTI or NRRD image or label "
                                    "map, a 3D Slicer segmentation .seg.nrrd, or vertebra meshes: STL/PLY/OBJ/VTK/VTP, one "
                                    "file or one per level), compute the landmarks, the interspinous targets, their "
                                    "midline paths, bone-free cones and entry points, and write a plan folder "
                                    "(models, Slicer point lists, plan.json, landmarks.json) that 3D Slicer and "
                                    "'lpguide process --plan PLAN' read.")
    pl.add_argument("source", type=Path, help="DICOM folder, .nii/.nii.gz/.nrrd/.seg.nrrd, or a mesh file / folder "
                                              "of L1.stl ...")
    pl.add_argument("--out", required=True, type=Path, help="the plan folder")
    pl.add_argument("--labels-map", type=Path, default=None, metavar="LABELS",
                    help="a label map or Slicer segmentation of the vertebrae beside the image SOURCE (the "
                         "image then gives the skin)")
    pl.add_argument("--labels", default=None, metavar="V=LEVEL,...",
                    help="what a label map's values are, e.g. 5=L3,6=L4 (default: TotalSegmentator's numbers)")
    pl.add_argument("--landmarks", type=Path, action="append", default=[], metavar="MRK_JSON",
                    help="a 3D Slicer point list (.mrk.json) whose landmarks (L3: spinous tip, 'L3 centre', "
                         "L3/L4: target) replace the computed ones; may be given more than once")
    pl.add_argument("--levels", type=_levels, default=None, help="names of the vertebra parts head to foot, e.g. L2,L3,L4,L5")
    pl.add_argument("--first-level", default=None, help="name of the topmost part; the others follow")
    pl.add_argument("--units", default="auto", choices=("auto", "mm", "m"), help="meshes' units (default: from their size)")
    pl.add_argument("--space", default="auto", metavar="CODE",
                    help="meshes' coordinate system: LPS, RAS or where +x,+y,+z point (e.g. ALS); default the "
                         "file's SPACE= header, else LPS")

    pr = sub.add_parser("process", help="run the guidance pipeline on a dataset",
                        description="Bone edges -> ultrasound cloud -> registration to the MRI bone -> per-frame "
                                    "local optimisation. Writes us_cloud.pcd, registration.json, estimates.npz.")
    pr.add_argument("dataset", type=Path)
    planning = pr.add_mutually_exclusive_group(required=True)
    planning.add_argument("--mri", type=Path, help="folder with mri/ (DICOM) and landmarks.json, e.g. DATASET/phantom; "
                                                 "without landmarks.json, or any source lpguide plan reads, it is "
                                                 "planned as lpguide plan would")
    planning.add_argument("--plan", type=Path, dest="mri", help="a plan folder (lpguide plan)")
    pr.add_argument("--out", required=True, type=Path)
    pr.add_argument("--config", type=Path, default=None, metavar="YAML",
                    help="pipeline settings: a scenario file (its pipeline section) or a mapping of the "
                         "pipeline.* keys of 'lpguide scenario defaults'; the options below override it")
    pr.add_argument("--edge-method", default=None, choices=EDGE_METHODS, help="default dp")
    pr.add_argument("--registration", default=None, choices=REGISTRATION_VARIANTS, help="default robust")
    pr.add_argument("--local", default=None, choices=LOCAL_MODES,
                    help="per-frame refinement: off, in-plane (thesis Algorithm 1) or 6dof (default)")
    pr.add_argument("--marker-tolerance", type=_positive_float, default=None, metavar="MM",
                    help="allowed error of each cuff marker distance, mm (default: 5x the tracker noise "
                         "measured in the data, 1-5 mm)")
    pr.add_argument("--max-pose-offset", type=_positive_float, default=None, metavar="MS",
                    help="largest image time minus pose time, ms (default: one tracker period + the "
                         "stated latency + 2 ms)")

    lv = sub.add_parser(
        "live", help="live guidance: the pipeline on a live stream, to 3D Slicer (OpenIGTLink) and a browser",
        description="Run the pipeline on frames and poses as they come: the registration sweep, the "
                    "registration, then guidance on every new frame (the newest first; a stale frame is "
                    "skipped), published to 3D Slicer over OpenIGTLink (Image, Overlay, ProbeToReference, "
                    "ImageToReference, MriToReference, Status, MriBone, SafePaths) and to a browser view. "
                    "Sources as in 'lpguide record': the twin (sim:SCENARIO, its protocol drives the session), "
                    "a replay (replay:DATASET or a PLUS file) or the rig. Ctrl-C ends it cleanly.")
    lv.add_argument("--frames", required=True, help="rig[:DEVICE] | sim[:SCENARIO.yaml] | replay:PATH")
    lv.add_argument("--poses", required=True, help="rig[:HOST[:PORT]] | sim[:SCENARIO.yaml] | replay:PATH")
    lplan = lv.add_mutually_exclusive_group()
    lplan.add_argument("--mri", type=Path, default=None,
                       help="planning data as for 'lpguide process --mri' (default: the twin's phantom MRI, or "
                            "a replayed dataset's phantom/)")
    lplan.add_argument("--plan", type=Path, dest="mri", help="a plan folder (lpguide plan)")
    lv.add_argument("--config", type=Path, default=None, metavar="YAML", help="pipeline settings, as for process")
    lv.add_argument("--igtl-port", type=_port, default=None, metavar="PORT",
                    help="serve OpenIGTLink on PORT (18944: PLUS's and Slicer's default); none: no server")
    lv.add_argument("--igtl-host", default="127.0.0.1", metavar="ADDR",
                    help="address to listen on (default 127.0.0.1, this machine only; 0.0.0.0: every interface)")
    lv.add_argument("--http-port", type=_port, default=None, metavar="PORT", help="serve the browser view on PORT (localhost)")
    lv.add_argument("--record", type=Path, default=None, metavar="OUT",
                    help="record the session into the new dataset folder OUT (frames, poses, live.csv)")
    lv.add_argument("--rate", type=_positive_float, default=None, metavar="HZ",
                    help="pace of the twin or a replay, frames/s (default: their own rate; the data keep their clock)")
    lv.add_argument("--duration", type=_positive_float, default=None, metavar="S", help="stop after S seconds")
    lv.add_argument("--max-age", type=_positive_float, default=100.0, metavar="MS",
                    help="skip a frame older than this when the pipeline gets to it (default 100 ms)")
    lv.add_argument("--calibration", type=Path, default=None, help="probe calibration file (rig, PLUS replays)")
    lv.add_argument("--reference", default=None, metavar="SUBJECT:M1,M2,M3", help="rig only: the patient reference")
    lv.add_argument("--depth-in", type=int, default=5, choices=(4, 5, 6), help="rig: the console's depth setting, inches (default 5)")

    rn = sub.add_parser("run", help="simulate a scenario, process it and score it against the truth",
                        description="simulate SCENARIO into OUT/dataset, process it into OUT/results and write "
                                    "OUT/metrics.json (scored against the truth sidecar) and OUT/report.html.")
    rn.add_argument("scenario", type=Path)
    rn.add_argument("--out", required=True, type=Path)

    sc = sub.add_parser("scenario", help="scenario files: print the defaults, check a file")
    scs = sc.add_subparsers(dest="scenario_command", metavar="SUBCOMMAND", required=True)
    scs.add_parser("defaults", help="every scenario key with its default and allowed values",
                   description="Print every scenario key with its default and what is allowed.")
    chk = scs.add_parser("check", help="validate a scenario file", description="Validate a scenario file (exit 2 naming the bad key).")
    chk.add_argument("scenario", type=Path)

    d = sub.add_parser("demo", help="the main job: the default scenario end to end, scored against the truth",
                       description="Simulate the default scenario, run the pipeline on it, score it against the "
                                   "truth sidecar and print a summary table (metrics.json in --out).")
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    d.add_argument("--scenario", type=Path, default=None, help="scenario file (default scenarios/default.yaml)")

    sw = sub.add_parser(
        "sweep", help="run a sweep of scenarios (grid or random axes) locally or on a Dask cluster",
        description="Expand a sweep file (a base scenario plus axes of dotted scenario keys, grid or "
                    "random) into runs, run each (simulate, process, score) into OUT/runs/<run_id>/, "
                    "skip runs already finished, and write OUT/results.csv, OUT/results.parquet, "
                    "OUT/plots/ and OUT/report.html.")
    sw.add_argument("sweep", type=Path, help="sweep file (YAML), e.g. sweeps/noise_gain_depth.yaml")
    sw.add_argument("--out", required=True, type=Path, help="sweep output folder")
    sw.add_argument("--workers", type=int, default=None, metavar="N",
                    help="local worker processes (default: one per CPU; 0 = in this process, one after another)")
    sw.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                    help="run on a Dask cluster (workers with --nthreads 1 and lpguide installed)")
    sw.add_argument("--report-only", action="store_true",
                    help="rebuild the table, plots and report from the runs already in OUT")

    ca = sub.add_parser(
        "cache", help="the cache of results runs repeat (phantoms, MRI segmentations, safe regions)",
        description="Show the cache's location, size limit and entries by kind (lpguide.cache: "
                    "$LPGUIDE_CACHE, default <repo>/.cache; limit $LPGUIDE_CACHE_MAX_GB, default 10; "
                    "$LPGUIDE_CACHE_KINDS, comma-separated, keeps only the kinds it names).")
    cas = ca.add_subparsers(dest="cache_command", metavar="SUBCOMMAND")
    cas.add_parser("clear", help="remove the cache's entries (nothing else in the folder)",
                   description="Remove every entry lpguide.cache wrote, the twin's MRI series too; "
                               "they are built again when next needed. (Before, the MRI series were "
                               "kept in <cache>/mri, outside the entries: that folder is left as it "
                               "is, and may be deleted by hand.)")

    bn = sub.add_parser(
        "bench", help="the benchmark suite: each figure beside a baseline from the same run",
        description="The benchmark suite (experiments/bench): by default the simulator (frames/s and "
                    "stages), the per-frame guidance (Algorithm 2, p50/p95), the registration and "
                    "the nearest-neighbour search, each beside a baseline measured in the same run; "
                    "with --only or --all also edges, edges-real, plus, realism, foundation, memory, live, run. Prints a "
                    "table and merges the results into benchmarks/results/bench.json. Timings are "
                    "reported, never asserted.")
    bn.add_argument("--quick", action="store_true", help="fewer frames and repeats (under a minute)")
    bn.add_argument("--out", type=Path, default=None,
                    help="JSON file to write (default benchmarks/results/bench.json)")
    bn.add_argument("--only", default=None, metavar="NAME,...",
                    help="run these benchmarks (sim, guidance, registration, nn: the default set; "
                         "edges, edges-real, plus, realism, foundation, memory, live, run)")
    bn.add_argument("--all", action="store_true", help="run every benchmark (tens of minutes)")
    bn.add_argument("--pictures", action="store_true",
                    help="also redraw the pictures in docs/ (edges, edges-real, plus, realism)")
    bn.add_argument("--seed", type=int, default=0, help="seed of the simulated frames (default 0)")
    return p


def cmd_phantom_list(args: argparse.Namespace) -> int:
    from sim.phantom.library import NAMED, load_params

    for name in NAMED:
        first = (load_params(name).get("description") or "").strip().splitlines()
        print(f"{name:15s} {first[0] if first else ''}")
    return 0


def cmd_phantom_build(args: argparse.Namespace) -> int:
    from sim.phantom.export import build_phantom_folder

    summary = build_phantom_folder(args.name, args.out, seed=args.seed, skin_depth=args.skin_depth,
                                   levels=args.levels, voxel=args.voxel, with_mri=not args.no_mri,
                                   mri_seed=args.mri_seed)
    print(f"phantom {summary['phantom']} ({', '.join(summary['levels'])}) written to {args.out}")
    for k, v in (summary.get("target_cone_half_angle_deg") or {}).items():
        print(f"  target {k:6s} bone-free cone half-angle {v:5.1f} deg")
    return 0


def _label_values(text: str | None) -> dict[int, str] | None:
    if text is None:
        return None
    out = {}
    for item in text.split(","):
        v, _, name = item.partition("=")
        try:
            out[int(v)] = name.strip()
        except ValueError:
            raise UsageError(f"--labels: {item!r} is not VALUE=LEVEL (e.g. 29=L3)") from None
    return out


def cmd_plan(args: argparse.Namespace) -> int:
    from lpguide.planning import format_plan, make_plan, read_planning_source, write_plan

    inp = read_planning_source(args.source, units=args.units, space=args.space, levels=args.levels,
                               first_level=args.first_level, labels=_label_values(args.labels),
                               labels_path=args.labels_map)
    plan = make_plan(inp, args.landmarks)
    out = write_plan(plan, args.out)
    print(format_plan(plan, out))
    return 0


def cmd_mri_segment(args: argparse.Namespace) -> int:
    from lpguide.mri.segment import segment_dicom_to_files

    info = segment_dicom_to_files(args.dicom_dir, args.out, threshold=args.threshold, progress=True,
                                  contrast=args.contrast)
    print(f"bone surface written to {args.out}/bone.stl and {args.out}/bone.pcd "
          f"(threshold {info['threshold']:.1f}, {info.get('threshold_source', '')}; "
          f"contrast {info['contrast']})")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from sim.scenario import load_scenario
    from sim.session import simulate_scenario

    summary = simulate_scenario(load_scenario(args.scenario), args.out, with_mri=not args.no_mri)
    print(f"dataset written to {args.out}: {summary['n_frames']} frames "
          f"({summary['n_frames_registration']} registration, {summary['n_frames_dynamic']} dynamic), "
          f"landmark captures {', '.join(summary['landmark_frames']) or 'none'}; truth in {args.out / 'truth'}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from lpguide.calibration import ProbeCalibration
    from lpguide.io_utils import check_output_dir
    from lpguide.recorder import record
    from lpguide_cli.sources import frame_source, pose_source, source_paths

    check_output_dir(args.out, "recording", inputs=source_paths(args.frames, args.poses) + [args.calibration])
    session = {}
    if args.calibration is not None:
        session["calibration"] = ProbeCalibration.load(args.calibration)
    frames = frame_source(args.frames)
    try:
        poses = pose_source(args.poses, reference=args.reference)
        if args.calibration is None and getattr(frames, "calibration", None) is not None:
            session["calibration"] = frames.calibration
        try:
            summary = record(frames, poses, args.out, pairing=args.pairing, max_frames=args.max_frames,
                             session=session)
        finally:
            poses.close()
    finally:
        frames.close()
    print(f"recorded {summary['n_frames']} frames into {args.out} ({summary['stopped_by']}; "
          f"{summary['n_frames_without_pose']} without pose)")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from lpguide.recorder import format_inspection, inspect_dataset, inspect_plus

    is_plus = args.dataset.name.lower().endswith((".mha", ".mhd", ".nrrd", ".nhdr"))
    info = inspect_plus(args.dataset) if is_plus else inspect_dataset(args.dataset)
    print(dumps_json(info).rstrip() if args.json else format_inspection(info))
    return 0


def cmd_export_plus(args: argparse.Namespace) -> int:
    from lpguide.export import export_plus_sequence

    info = export_plus_sequence(args.dataset, args.out)
    print(f"PLUS sequence written to {args.out}: {info['n_frames']} frames {info['size_px'][0]}x{info['size_px'][1]} px, "
          f"{info['n_frames_invalid']} without a valid pose")
    return 0


def print_process_summary(summary: dict, out: Path) -> None:
    """What ``process`` did, every withheld frame's reason group and every warning (stderr)."""
    print(f"registered ({summary['registration_method']}): fitness {summary['fitness']:.3f}, inlier RMSE "
          f"{summary['inlier_rmse_mm']:.2f} mm, {summary['n_cloud_points']} US points from "
          f"{summary['n_frames_registration_used']} of {summary['n_frames_registration']} sweep frames; "
          f"{summary['n_frames_dynamic']} dynamic frames -> {out}")
    withheld = summary.get("withheld_by_reason") or {}
    n = summary["n_frames_dynamic"]
    if withheld:
        print(f"guidance withheld on {sum(withheld.values())} of {n} dynamic frames: "
              + "; ".join(f"{v} {k}" for k, v in sorted(withheld.items(), key=lambda kv: -kv[1])))
    else:
        print(f"guidance shown on all {n} dynamic frames")
    warnings = summary.get("warnings") or []
    for w in warnings:
        print(f"lpguide: warning: {w}", file=sys.stderr)
    if warnings:
        print(f"{len(warnings)} warning(s): the dataset is not clean; see above and {out / 'registration.json'}")


def cmd_process(args: argparse.Namespace) -> int:
    from lpguide.config import load_pipeline_config
    from lpguide.pipeline import process

    cfg = load_pipeline_config(args.config, {
        "edge_method": args.edge_method, "registration": args.registration, "local_optimisation": args.local,
        "tracking.marker_tolerance_mm": args.marker_tolerance, "tracking.max_pose_offset_ms": args.max_pose_offset})
    summary = process(args.dataset, args.mri, args.out, cfg)
    print_process_summary(summary, args.out)
    return 0


def cmd_live(args: argparse.Namespace) -> int:
    import threading

    from lpguide.config import load_pipeline_config
    from lpguide.io_utils import check_output_dir
    from lpguide.live.app import run_session
    from lpguide.live.report import format_live_summary
    from lpguide_cli.live import live_inputs, terminal_controls
    from lpguide_cli.sources import source_paths

    cfg = load_pipeline_config(args.config, {})
    if args.record is not None:
        check_output_dir(args.record, "recording", inputs=source_paths(args.frames, args.poses)
                         + [p for p in (args.mri, args.calibration) if p is not None])
    inputs = live_inputs(args, cfg)
    cleanup = inputs.pop("cleanup")
    stop = threading.Event()
    try:
        summary = run_session(**inputs, config=cfg, igtl_port=args.igtl_port, igtl_host=args.igtl_host,
                              http_port=args.http_port, record=args.record, duration_s=args.duration,
                              max_age_s=args.max_age / 1e3, stop=stop,
                              on_session=lambda s: terminal_controls(s, stop) if not inputs["auto_accept"] else None,
                              log=lambda m: print(f"lpguide live: {m}", file=sys.stderr, flush=True))
    finally:
        cleanup()
    print(format_live_summary(summary))
    if args.record is not None:
        print(f"  recorded: {args.record} ({summary['recorded_frames']} frames; "
              f"lpguide process {args.record} --mri ... reproduces the statuses)")
    return 130 if summary["stopped_by"] == "interrupt" else 0


def print_run_warnings(out: Path) -> None:
    """The warnings ``process`` raised in a run (stderr), so that a run is never shown as clean
    when its dataset was not."""
    from experiments.run import run_warnings

    warnings = run_warnings(out)
    for w in warnings:
        print(f"lpguide: warning: {w}", file=sys.stderr)
    if warnings:
        print(f"  {len(warnings)} warning(s): the dataset is not clean (results/registration.json)")


def cmd_run(args: argparse.Namespace) -> int:
    from experiments.run import run_scenario

    metrics = run_scenario(args.scenario, args.out)
    for k, v in metrics.items():
        if not isinstance(v, dict):
            print(f"  {k:36s} {v}")
    print_run_warnings(args.out)
    print(f"  metrics: {args.out / 'metrics.json'}")
    print(f"  report:  {args.out / 'report.html'}")
    return 0


def cmd_scenario_defaults(args: argparse.Namespace) -> int:
    from sim.scenario import describe_defaults

    print(describe_defaults())
    return 0


def cmd_scenario_check(args: argparse.Namespace) -> int:
    from sim.scenario import load_scenario

    load_scenario(args.scenario)
    print(f"{args.scenario}: valid")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from experiments.demo import format_summary, run_demo
    from lpguide.paths import SCENARIOS_DIR

    scenario = args.scenario or SCENARIOS_DIR / "default.yaml"
    metrics = run_demo(args.out, scenario)
    print(format_summary(metrics, scenario.name, args.out))
    print_run_warnings(args.out)
    print(f"  all metrics: {args.out / 'metrics.json'}")
    print(f"  report:      {args.out / 'report.html'}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from experiments.sweep import sweep_command

    df = sweep_command(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                       report_only=args.report_only, say=_say)
    counts = df["status"].value_counts().to_dict()
    print(f"sweep: {len(df)} runs: " + ", ".join(f"{v} {k}" for k, v in counts.items())
          + f"; table {args.out / 'results.csv'}, report {args.out / 'report.html'}")
    return 0


def cmd_cache(args: argparse.Namespace) -> int:
    from lpguide.cache import KINDS, cache_limit_bytes, cached_kinds, clear_cache, entries
    from lpguide.paths import cache_dir

    if args.cache_command == "clear":
        n, size = clear_cache()
        print(f"cache {cache_dir()}: removed {n} entries ({size / 1e6:.1f} MB)")
        return 0
    found = entries()
    limit = cache_limit_bytes()
    print(f"cache {cache_dir()}: {len(found)} entries, {sum(e.size_bytes for e in found) / 1e6:.1f} MB "
          + (f"(limit {limit / 1e9:g} GB, $LPGUIDE_CACHE_MAX_GB)" if limit else "(off: $LPGUIDE_CACHE_MAX_GB=0)"))
    only = cached_kinds()
    if limit and only != set(KINDS):
        print(f"  caching only {', '.join(sorted(only))} ($LPGUIDE_CACHE_KINDS)")
    kinds: dict[str, list] = {}
    for e in found:
        kinds.setdefault(e.kind, []).append(e)
    for kind, es in sorted(kinds.items()):
        print(f"  {kind:20s} {len(es):4d} entries {sum(e.size_bytes for e in es) / 1e6:9.1f} MB"
              + (f"  {KINDS[kind]}" if kind in KINDS else ""))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from experiments.bench import bench_command, format_table

    rows, doc, out = bench_command(args.only, args.quick, args.seed, args.out, run_all=args.all,
                                   pictures=args.pictures, say=_say)
    print(format_table(rows))
    print(f"written {out} ({doc['total_s']:.0f} s)")
    return 0


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


MEMORY_HINTS = {
    ("phantom", "build"): "try a coarser --voxel",
    ("simulate", None): "try a coarser mri.voxel_mm in the scenario",
    ("run", None): "try a coarser mri.voxel_mm in the scenario",
    ("demo", None): "try a coarser mri.voxel_mm in the scenario",
    ("sweep", None): "try a coarser mri.voxel_mm in the sweep's base scenario, or fewer --workers",
}

COMMANDS = {
    ("phantom", "list"): cmd_phantom_list,
    ("phantom", "build"): cmd_phantom_build,
    ("mri", "segment"): cmd_mri_segment,
    ("plan", None): cmd_plan,
    ("simulate", None): cmd_simulate,
    ("record", None): cmd_record,
    ("inspect", None): cmd_inspect,
    ("export-plus", None): cmd_export_plus,
    ("process", None): cmd_process,
    ("live", None): cmd_live,
    ("run", None): cmd_run,
    ("scenario", "defaults"): cmd_scenario_defaults,
    ("scenario", "check"): cmd_scenario_check,
    ("demo", None): cmd_demo,
    ("sweep", None): cmd_sweep,
    ("bench", None): cmd_bench,
    ("cache", None): cmd_cache,
    ("cache", "clear"): cmd_cache,
}


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the process exit code."""
    args = build_parser().parse_args(argv)
    key = (args.command, getattr(args, f"{args.command.replace('-', '_')}_command", None))
    try:
        return COMMANDS[key](args)
    except LpguideError as err:
        print(f"lpguide: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("lpguide: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"lpguide: error: out of memory ({MEMORY_HINTS.get(key, 'try a smaller input')})",
              file=sys.stderr)
        return 1


def _entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    _entry()
