"""Bad input, as a user meets it: every fault is a one-line error or a frame withheld with its reason.

Each case works on a copy of one small simulated dataset (ssm-mean, 8 dynamic frames) with the
fault injected as a broken tracker, a wrong export or a slip of the hand would leave it
(:mod:`sim.faults`). For every case: the exact outcome (a one-line error naming the file or key,
a non-zero exit, no traceback, nothing written; or the affected frames withheld with the
reason and the warning printed), and nothing outside the command's own output touched: the
input copy and a neighbouring folder are hashed before and after. Commands run in this process
through ``lpguide_cli.main.main`` (what the ``lpguide`` entry point calls), so an uncaught
exception would fail the test.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from lpguide_cli.main import main
from sim.faults import copy_dataset, inject

pytestmark = [pytest.mark.shared_data]

TINY = {"phantom": {"name": "ssm-mean"}, "mri": {"voxel_mm": [1.5, 1.5, 2.0]},
        "ultrasound": {"lines": 48, "samples": 300},
        "protocol": {"dynamic_frames": 8, "frame_rate_hz": 0.15, "landmark_captures": ["L2", "L3", "L4"]}}


def tree(root: Path, skip: Path | None = None) -> dict[str, str]:
    """Every file under ``root`` except under ``skip`` -> sha1 (hidden files included)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not (skip is not None and (p == skip or skip in p.parents)):
            out[str(p.relative_to(root))] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """The small simulated dataset every case copies (with its truth sidecar)."""
    from sim.scenario import validate
    from sim.session import simulate_scenario

    ds = tmp_path_factory.mktemp("src") / "ds"
    simulate_scenario(validate(TINY), ds, show_progress=False)
    return ds


@pytest.fixture
def work(tmp_path, source):
    """A fresh copy of the dataset, and a neighbouring folder with a user's file in it."""
    ds = copy_dataset(source, tmp_path / "ds")
    (tmp_path / "neighbour").mkdir()
    (tmp_path / "neighbour" / "notes.txt").write_text("a user's notes")
    return tmp_path, ds


def run(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def assert_one_line_error(code: int, err: str, *needles: str) -> str:
    assert code != 0
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip().startswith("lpguide: error:")]
    assert len(lines) == 1 and err.strip().splitlines()[-1] == lines[0], err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# --------------------------------------------------------------------------------------------------
# Faults in the dataset: refused with one line, before any work

DATASET_ERRORS = [
    # (fault(s), file named, words of the message)
    ("swap-m1-m2", "poses.csv", ["marker distance", "look swapped"]),
    ("metres", "poses.csv", ["look like metres", "must be in mm"]),
    ("stale-pose", "poses.csv", ["ms older than the image"]),
    ("pose-time-old", "poses.csv", ["10000 ms older than the image"]),
    ("pose-time-new", "poses.csv", ["3000 ms newer than the image"]),
    ("nan-cell", "poses.csv", ["column m2_y_mm", "'nan' is not a number"]),
    ("phase-typo", "session.json", ["protocol.phase[", "'Dynamic'"]),
    ("landmark-past-end", "session.json", ["protocol.landmark_frames.", "outside the dataset"]),
    ("two-markers", "session.json", ["marker_names has 2 entries"]),
    ("depth-7", "session.json", ["settings.depth_in = 7"]),
    ("calibration-text", "session.json", ["'field_width_mm'", "'abc'"]),
    ("calibration-nan", "session.json", ["'probetip_T_image'", "NaN"]),
    ("sweep-half", "session.json", ["protocol.registration_sweep", "expected"]),
]


@pytest.mark.parametrize("fault, named, words", DATASET_ERRORS, ids=[c[0] for c in DATASET_ERRORS])
def test_dataset_fault_is_one_line_and_writes_nothing(work, capsys, fault, named, words):
    """process on the faulty dataset: exit non-zero, one line naming the file and the problem."""
    root, ds = work
    inject(ds, fault)
    before = tree(root)
    out = root / "res"
    code, _, err = run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)
    line = assert_one_line_error(code, err, *words)
    assert named in line
    assert not out.exists() and tree(root) == before


# --------------------------------------------------------------------------------------------------
# Faults in some frames: those frames withheld with the reason, the warning printed


def _estimates(out: Path) -> dict:
    with np.load(out / "estimates.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("fault", ["marker-jump", "marker-jump-normal"])
def test_marker_moved_in_two_frames_is_withheld_with_the_reason(work, capsys, fault):
    """Marker 1 moved 15 mm in two dynamic frames (along a side, or normal to the marker plane):
    exactly those frames are withheld as tracking faults, and the summary says so."""
    root, ds = work
    inject(ds, fault)
    before = tree(root)
    out = root / "res"
    code, stdout, err = run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)
    assert code == 0, err
    est = _estimates(out)
    faulty = [j for j, r in enumerate(est["reasons"]) if r.startswith("tracking fault: marker distance")]
    dyn = list(est["dynamic_rows"])
    session = json.loads((ds / "session.json").read_text())
    first = [i for i, p in enumerate(session["protocol"]["phase"]) if p == "dynamic"][len(dyn) // 2]
    assert [dyn[j] for j in faulty] == [first, first + 1]
    assert all(est["status"][j] == "withheld" for j in faulty)
    assert "tracking fault: marker geometry" in stdout and "lpguide: warning:" in err
    assert "not clean" in stdout
    reg = json.loads((out / "registration.json").read_text())
    assert reg["withheld_by_reason"]["tracking fault: marker geometry"] == 2 and reg["warnings"]
    assert tree(root, skip=out) == before


def test_half_the_marker_samples_occluded(work, capsys):
    """Occlusion 0.5: the lost sweep frames and landmark captures are listed as warnings, every
    occluded dynamic frame is withheld as having no pose, and the summary is not clean."""
    root, ds = work
    inject(ds, "occlusion-0.5")
    before = tree(root)
    out = root / "res"
    code, stdout, err = run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)
    if code != 0:  # too few frames left to register: that is one line too
        assert_one_line_error(code, err, "registration frames have a usable pose")
        assert not out.exists()
    else:
        est = _estimates(out)
        from lpguide.dataset import open_dataset

        occ = open_dataset(ds).occluded[est["dynamic_rows"]].any(axis=1)
        assert occ.any()
        assert all(r.startswith("no pose: marker") for r in est["reasons"][occ])
        assert (est["status"][occ] == "withheld").all()
        assert "registration sweep:" in err and "unusable" in err and "not clean" in stdout
    assert tree(root, skip=out) == before


@pytest.mark.parametrize("faults, warning", [
    (["no-protocol", "truncated-last-row"], "incomplete last row ignored"),
    (["truncated-last-row"], "the recording was cut short"),
])
def test_truncated_recording_is_processed_with_a_warning(work, capsys, faults, warning):
    """A last row cut short (a killed recording) is dropped with a printed warning, with or
    without a protocol; never silently."""
    root, ds = work
    for f in faults:
        inject(ds, f)
    out = root / "res"
    code, stdout, err = run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)
    assert code == 0, err
    assert warning in err and "not clean" in stdout
    assert any(warning in w for w in json.loads((out / "registration.json").read_text())["warnings"])


def test_clean_dataset_has_no_warnings_and_strict_json(work, capsys):
    """The unmodified dataset: no warning, every frame's tracking usable, and valid JSON files
    (no NaN in safe_regions.json)."""
    root, ds = work
    out = root / "res"
    code, stdout, err = run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)
    assert code == 0, err
    assert "warning" not in err and "not clean" not in stdout
    reg = json.loads((out / "registration.json").read_text())
    assert reg["warnings"] == [] and reg["tracking"]["faults"] == {}
    def no_constants(c):
        raise AssertionError(f"non-standard JSON constant {c}")

    for name in ("registration.json", "safe_regions.json", ".lpguide-output.json"):
        json.loads((out / name).read_text(), parse_constant=no_constants)
    assert not [p for p in out.iterdir() if p.name.startswith(".drawn")]


# --------------------------------------------------------------------------------------------------
# Options: checked before any work


@pytest.fixture
def no_work(monkeypatch):
    """Fail loudly if the MRI, the simulation or the phantom build is touched."""
    import lpguide.pipeline
    import sim.session

    def boom(*a, **k):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(lpguide.pipeline, "load_mri", boom)
    monkeypatch.setattr(sim.session, "build_sim_run", boom)
    monkeypatch.setattr("sim.phantom.library.build_phantom", boom)
    monkeypatch.setattr("lpguide.mri.dicom_io.read_dicom_series", boom)


@pytest.mark.parametrize("args, needle", [
    (["process", "{ds}", "--mri", "{ds}/phantom", "--out", "{root}/r", "--edge-method", "bogus"],
     "--edge-method: invalid choice: 'bogus'"),
    (["process", "{ds}", "--mri", "{root}/nonexistent", "--out", "{root}/r"], "no such MRI folder"),
    (["record", "--frames", "replay:{ds}", "--poses", "replay:{ds}", "--out", "{root}/r",
      "--max-frames", "-3"], "--max-frames"),
    (["mri", "segment", "{ds}/phantom/mri", "--out", "{root}/r", "--threshold", "-5"], "--threshold"),
    (["mri", "segment", "{ds}/phantom/mri", "--out", "{root}/r", "--threshold", "nan"], "--threshold"),
], ids=["edge-method", "mri-missing", "max-frames", "threshold-negative", "threshold-nan"])
def test_bad_option_fails_before_any_work(work, capsys, no_work, args, needle):
    """A bad option value: exit 2 (or 1 for a missing input), one line naming it, nothing done."""
    root, ds = work
    before = tree(root)
    argv = [a.format(ds=ds, root=root) for a in args]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse rejects the value itself (exit 2, its own one line)
        code = e.code
    err = capsys.readouterr().err
    assert code != 0 and "Traceback" not in err and needle in err, err
    assert tree(root) == before


# --------------------------------------------------------------------------------------------------
# --out: never an existing folder that is not this command's previous output, never an input

OUT_COMMANDS = {  # command -> (argv for an output, does it read the dataset folder itself?)
    "process": (lambda ds, out: ["process", ds, "--mri", ds / "phantom", "--out", out], True),
    "simulate": (lambda ds, out: ["simulate", ds.parent / "s.yaml", "--out", out], False),
    "run": (lambda ds, out: ["run", ds.parent / "s.yaml", "--out", out], False),
    "mri-segment": (lambda ds, out: ["mri", "segment", ds / "phantom" / "mri", "--out", out], False),
    "phantom-build": (lambda ds, out: ["phantom", "build", "ssm-mean", "--out", out], False),
    "record": (lambda ds, out: ["record", "--frames", f"replay:{ds}", "--poses", f"replay:{ds}",
                                "--out", out], True),
}
OUT_TARGETS = {  # name -> (target from (root, ds), words of the error)
    "foreign-folder": (lambda root, ds: root / "neighbour", "was not written by lpguide"),
    "the-dataset": (lambda root, ds: ds, None),  # an input, or another kind of lpguide output
    "inside-the-dataset": (lambda root, ds: ds / "results", "inside the input"),
    "a-file": (lambda root, ds: root / "neighbour" / "notes.txt", "is not a folder"),
    "under-a-file": (lambda root, ds: root / "neighbour" / "notes.txt" / "sub", "is a file"),
    "proc": (lambda root, ds: Path("/proc/lpguide-test"), "cannot write"),
    "current-folder": (lambda root, ds: Path("."), "current folder"),
}


def _out_cases():
    for command, (_, reads_dataset) in OUT_COMMANDS.items():
        for target in OUT_TARGETS:
            if target == "inside-the-dataset" and not reads_dataset:
                continue  # a new folder beside the dataset's own files: allowed
            if target == "the-dataset" and command == "simulate":
                continue  # a simulated dataset is simulate's own kind of output: replaced
            yield pytest.param(command, target, id=f"{command}-{target}")


@pytest.mark.parametrize("command, target", list(_out_cases()))
def test_out_never_destroys_or_hides_anything(work, capsys, monkeypatch, no_work, command, target):
    """Every command refuses an --out that would replace, mix into or hide what it did not
    write, with one line and before any work; the input and the neighbour survive byte for byte."""
    root, ds = work
    (root / "s.yaml").write_text(yaml.safe_dump(TINY))
    monkeypatch.chdir(root)
    make, needle = OUT_TARGETS[target]
    argv, reads_dataset = OUT_COMMANDS[command]
    if target == "the-dataset":
        needle = "is the input" if reads_dataset or command == "mri-segment" else \
            "holds an lpguide simulated-dataset output"
        if command == "mri-segment":
            needle = "contains the input"
    before = tree(root)
    code, _, err = run(capsys, *argv(ds, make(root, ds)))
    assert_one_line_error(code, err, needle)
    assert tree(root) == before
    assert not [p for p in root.rglob(".*partial*")]


EXPORT_TARGETS = {  # export-plus writes one file
    "foreign-file": (lambda root: root / "neighbour" / "theirs.igs.mha", "not written by lpguide"),
    "a-folder": (lambda root: root / "neighbour.igs.mha", "is a folder"),
    "wrong-suffix": (lambda root: root / "neighbour" / "notes.txt", "must end in"),
    "under-a-file": (lambda root: root / "neighbour" / "notes.txt" / "x.igs.mha", "is a file"),
    "proc": (lambda root: Path("/proc/lpguide-test.igs.mha"), "cannot write"),
}


@pytest.mark.parametrize("target", list(EXPORT_TARGETS))
def test_export_plus_out_never_replaces_a_foreign_file(work, capsys, target):
    """export-plus refuses, before reading a frame, a file it did not write, a folder, a wrong
    suffix and an unwritable place; everything survives byte for byte."""
    root, ds = work
    (root / "neighbour" / "theirs.igs.mha").write_text("someone's recording")
    (root / "neighbour.igs.mha").mkdir()
    make, needle = EXPORT_TARGETS[target]
    before = tree(root)
    code, _, err = run(capsys, "export-plus", ds, "--out", make(root))
    assert_one_line_error(code, err, needle)
    assert tree(root) == before


def test_rerun_replaces_only_its_own_output(work, capsys):
    """process twice into the same folder: the second replaces the first; export-plus twice
    replaces its own file but never someone else's."""
    root, ds = work
    out = root / "res"
    assert run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)[0] == 0
    first = json.loads((out / "registration.json").read_text())
    (out / "my-note.txt").write_text("added by hand")  # inside lpguide's own output: replaced
    assert run(capsys, "process", ds, "--mri", ds / "phantom", "--out", out)[0] == 0
    assert not (out / "my-note.txt").exists()
    second = json.loads((out / "registration.json").read_text())
    np.testing.assert_allclose(second["world_T_mri"], first["world_T_mri"], atol=1e-9)
    seq = root / "ds.igs.mha"
    assert run(capsys, "export-plus", ds, "--out", seq)[0] == 0
    assert run(capsys, "export-plus", ds, "--out", seq)[0] == 0
    assert sorted(p.name for p in root.iterdir() if p.name.startswith(".")) == []


# --------------------------------------------------------------------------------------------------
# Other one-line errors


def test_wrong_size_image_names_the_image(work, capsys):
    """A frame of another size than the session's screen layout: the PNG is named."""
    import cv2

    root, ds = work
    png = ds / "images" / "000003.png"
    cv2.imwrite(str(png), np.zeros((720, 1280, 3), np.uint8))
    code, _, err = run(capsys, "process", ds, "--mri", ds / "phantom", "--out", root / "r")
    assert_one_line_error(code, err, "000003.png", "1280x720")
    assert not (root / "r").exists()


@pytest.mark.parametrize("body, needle", [
    ("ultrasound: {gain: .nan}", "ultrasound.gain = nan"),
    ("mri: {voxel_mm: [0, 1, 1]}", "mri.voxel_mm = [0, 1, 1]"),
    ("phantom: {name: nosuch}", "phantom.name = 'nosuch'"),
    ("mri: {voxel_mm: [0.01, 0.01, 0.01]}", "mri.voxel_mm"),
    ("mri: {voxel_mm: [0.1, 0.1, 0.1]}", "of memory; this machine has"),
    ("phantom: {name: missing.stl}", "no such mesh file"),
])
def test_scenario_check_validates_what_simulate_validates(tmp_path, capsys, no_work, body, needle):
    """scenario check and simulate refuse the same scenario with the same line, at once."""
    scen = tmp_path / "s.yaml"
    scen.write_text(body + "\n")
    lines = []
    for args in (["scenario", "check", scen], ["simulate", scen, "--out", tmp_path / "ds"]):
        code, _, err = run(capsys, *args)
        assert code == 2
        lines.append(assert_one_line_error(code, err, needle))
    assert lines[0] == lines[1]
    assert not (tmp_path / "ds").exists()


def test_landmark_free_scenario_runs(tmp_path, capsys):
    """scenarios/landmarks-missing.yaml (no landmark captures) simulates without an error."""
    from lpguide.paths import SCENARIOS_DIR
    from sim.scenario import load_scenario, validate
    from sim.session import simulate_scenario

    s = load_scenario(SCENARIOS_DIR / "landmarks-missing.yaml")
    s = validate({**TINY, "protocol": {**TINY["protocol"], "landmark_captures": [],
                                       "dynamic_frames": 1}, "pipeline": s["pipeline"]})
    summary = simulate_scenario(s, tmp_path / "ds", show_progress=False)
    assert summary["landmark_frames"] == {} and summary["n_frames_registration"] > 5


@pytest.mark.shared_data
def test_inspect_reads_plus_files(capsys):
    """inspect on a PLUS sequence file summarises it like a dataset."""
    from lpguide.paths import shared_data_dir

    seq = shared_data_dir() / "plus-spine-us" / "SpinePhantomFreehand.igs.mha"
    code, out, err = run(capsys, "inspect", seq)
    assert code == 0, err
    assert "21 (0 with an INVALID image)" in out and "ProbeToTrackerTransform      21 OK, 0 INVALID" in out
    assert "820 x 616 px" in out
    code, out, _ = run(capsys, "inspect", seq, "--json")
    d = json.loads(out)
    assert d["kind"] == "plus" and d["transforms"]["ProbeToTracker"] == {"ok": 21, "invalid": 0}


def test_scenario_faults_are_injected_into_the_recording(tmp_path, source):
    """``faults.tracking`` in a scenario: the simulated recording carries the fault (poses.csv in
    metres here), its truth sidecar says so, and the truth itself is untouched."""
    import csv

    from sim.scenario import validate
    from sim.session import simulate_scenario

    out = tmp_path / "ds"
    summary = simulate_scenario(validate({**TINY, "faults": {"tracking": ["metres"]}}), out,
                                show_progress=False)
    assert summary["faults_injected"] == ["metres"]

    def col(ds, name):
        with open(ds / "poses.csv", newline="") as f:
            return np.array([float(r[name]) for r in csv.DictReader(f) if r[name]])

    assert np.allclose(col(out, "m1_x_mm"), col(source, "m1_x_mm") * 1e-3)
    with np.load(out / "truth" / "frames.npz") as a, np.load(source / "truth" / "frames.npz") as b:
        assert np.array_equal(a["world_T_probetip"], b["world_T_probetip"])
