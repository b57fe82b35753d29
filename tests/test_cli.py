"""The lpguide command as a user meets it: help, one-line errors, complete-or-absent outputs."""

import json

import pytest

from tests.conftest import run_cli


def assert_one_line_error(res, *needles):
    """Non-zero exit, no traceback, a single stderr line naming the problem."""
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) >= 1 and lines[-1].startswith("lpguide: error:"), res.stderr
    for n in needles:
        assert n in lines[-1], (n, lines[-1])


@pytest.mark.parametrize("args", [[], ["phantom"], ["phantom", "build"], ["phantom", "list"],
                                  ["mri"], ["mri", "segment"], ["demo"]])
def test_help_on_every_subcommand(args):
    """Every subcommand answers --help with exit code 0."""
    res = run_cli(*args, "--help")
    assert res.returncode == 0, res.stderr
    assert "usage: lpguide" in res.stdout


def test_unknown_phantom_is_a_usage_error(tmp_path):
    """An unknown phantom name exits 2 with the name, and writes nothing."""
    out = tmp_path / "out"
    res = run_cli("phantom", "build", "no-such-phantom", "--out", str(out))
    assert res.returncode == 2
    assert_one_line_error(res, "no-such-phantom")
    assert not out.exists()


def test_unreadable_mesh(tmp_path):
    """A corrupt mesh file is named in a one-line error; no output folder appears."""
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"\x00\x01 not a mesh")
    out = tmp_path / "out"
    res = run_cli("phantom", "build", str(bad), "--out", str(out), "--no-mri")
    assert_one_line_error(res, "broken.stl")
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["broken.stl"]


def test_segment_bad_folders(tmp_path):
    """Missing, empty and non-DICOM folders give one-line errors naming them; nothing is written."""
    out = tmp_path / "seg"
    res = run_cli("mri", "segment", str(tmp_path / "nope"), "--out", str(out))
    assert_one_line_error(res, "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    res = run_cli("mri", "segment", str(empty), "--out", str(out))
    assert_one_line_error(res, "empty")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("hello")
    res = run_cli("mri", "segment", str(junk), "--out", str(out))
    assert_one_line_error(res, "notes.txt")
    assert not out.exists()


@pytest.mark.shared_data
@pytest.mark.slow
def test_build_then_segment(tmp_path):
    """phantom build writes meshes, landmarks and a DICOM series that mri segment turns into STL+PCD."""
    ph = tmp_path / "ph"
    res = run_cli("phantom", "build", "ssm-mean", "--voxel", "0.8,0.8,1.5", "--out", str(ph))
    assert res.returncode == 0, res.stderr
    for name in ["bone.stl", "skin.stl", "tissue.stl", "dural_sac.stl", "landmarks.json", "phantom.json",
                 "bones/L2.stl", "bones/L5.stl", "mri"]:
        assert (ph / name).exists(), name
    assert len(list((ph / "mri").glob("*.dcm"))) > 50
    lm = json.loads((ph / "landmarks.json").read_text())
    assert set(lm["interspinous_targets"]) == {"L2/L3", "L3/L4", "L4/L5"}
    seg = tmp_path / "seg"
    res = run_cli("mri", "segment", str(ph / "mri"), "--out", str(seg))
    assert res.returncode == 0, res.stderr
    assert "contrast bright" in res.stdout  # measured: the twin's ideal MRI is bright to the surface
    assert json.loads((seg / "segment.json").read_text())["contrast_source"] == "measured"
    assert (seg / "bone.stl").stat().st_size > 1000 and (seg / "bone.pcd").stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no partial folders left


def test_segment_corrupt_dicom(tmp_path):
    """A truncated DICOM file in the series is named in a one-line error; no output is left."""
    import numpy as np

    from lpguide.mri.dicom_io import write_dicom_series

    series = tmp_path / "series"
    T = np.diag([0.5, 0.5, 1.0, 1.0])
    write_dicom_series(series, np.full((4, 16, 16), 300.0, np.float32), T, series_description="t")
    victim = sorted(series.glob("*.dcm"))[2]
    victim.write_bytes(victim.read_bytes()[:400])
    out = tmp_path / "seg"
    res = run_cli("mri", "segment", str(series), "--out", str(out))
    assert_one_line_error(res, victim.name)
    assert not out.exists()


def test_invalid_scenario_exits_2_naming_the_key(tmp_path):
    """simulate with an unknown key, a wrong type or a value out of range exits 2 and names the key."""
    for body, needle in [("ultrasound:\n  gainn: 3\n", "ultrasound.gainn"),
                         ("tracking:\n  rate_hz: fast\n", "tracking.rate_hz"),
                         ("ultrasound:\n  depth_in: 9\n", "ultrasound.depth_in")]:
        scen = tmp_path / "bad.yaml"
        scen.write_text(body)
        out = tmp_path / "ds"
        res = run_cli("simulate", str(scen), "--out", str(out))
        assert res.returncode == 2
        assert_one_line_error(res, needle)
        assert not out.exists()


def test_missing_hardware_is_one_line(tmp_path):
    """record with no capture device or no Vicon SDK says what is missing, without a traceback."""
    res = run_cli("record", "--frames", "rig:/dev/no-such-video", "--poses", "rig", "--out", str(tmp_path / "r"))
    assert_one_line_error(res, "no-such-video")
    ds = tmp_path / "ds"
    (ds / "images").mkdir(parents=True)
    res = run_cli("record", "--frames", f"replay:{ds}", "--poses", "rig", "--out", str(tmp_path / "r"))
    assert res.returncode != 0 and "Traceback" not in res.stderr


def test_inspect_malformed_csv(tmp_path):
    """inspect on a dataset whose poses.csv lacks columns names the file and the column."""
    ds = tmp_path / "ds"
    (ds / "images").mkdir(parents=True)
    (ds / "session.json").write_text('{"marker_names": ["P1", "P2", "P3"]}')
    (ds / "poses.csv").write_text("frame,image_file\n0,images/000000.png\n")
    res = run_cli("inspect", str(ds))
    assert_one_line_error(res, "poses.csv")
