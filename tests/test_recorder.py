"""Recording: pairing rules with known answers, the dataset round trip, validation, SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from lpguide.dataset import (
    DatasetFrameSource,
    DatasetPoseSource,
    DatasetWriter,
    csv_columns,
    open_dataset,
)
from lpguide.errors import InputError, UsageError
from lpguide.geometry.transforms import from_axis_angle, rotation_error_deg
from lpguide.recorder import format_inspection, inspect_dataset, interpolate_sample, record
from tests.fakes import ListFrameSource, ListPoseSource, draw_frame, make_sample

ROOT = Path(__file__).resolve().parents[1]

POSE_TIMES = [0.05, 0.12, 0.20, 0.31, 0.40]
FRAME_TIMES = [0.0, 0.1, 0.2, 0.3, 0.5]


def _pos(t):
    """Marker positions linear in time (so interpolation is exact), mm."""
    return np.array([[100 * t, 1.0, 2.0], [3.0, 200 * t, 4.0], [5.0, 6.0, -50 * t]])


def _poses():
    occ = [[False] * 3, [False] * 3, [False, True, False], [False] * 3, [False] * 3]
    return ListPoseSource(
        [make_sample(10 + i, t, _pos(t), occ[i]) for i, t in enumerate(POSE_TIMES)]
    )


def test_latest_pairing_known_answers(tmp_path):
    """'latest' pairs each frame with the newest sample at or before it; early frames get none."""
    s = record(ListFrameSource(FRAME_TIMES), _poses(), tmp_path / "ds", pairing="latest")
    assert s["n_frames"] == 5 and s["n_frames_without_pose"] == 1
    ds = open_dataset(tmp_path / "ds")
    assert ds.tracker_frame.tolist() == [-1, 10, 12, 12, 14]
    np.testing.assert_allclose(ds.pose_time_s[1:], [0.05, 0.20, 0.20, 0.40])
    assert np.isnan(ds.pose_time_s[0]) and ds.occluded[0].all()
    np.testing.assert_allclose(ds.positions_mm[1], _pos(0.05))
    np.testing.assert_allclose(ds.positions_mm[4], _pos(0.40))
    assert ds.occluded[2].tolist() == [False, True, False] and np.isnan(ds.positions_mm[2, 1]).all()


def test_interpolate_pairing_known_answers(tmp_path):
    """'interpolate' lerps markers to the frame time; occluded if either bracket is."""
    s = record(ListFrameSource(FRAME_TIMES), _poses(), tmp_path / "ds", pairing="interpolate")
    assert s["n_frames_without_pose"] == 1 and s["n_frames_not_bracketed"] == 1
    ds = open_dataset(tmp_path / "ds")
    assert ds.tracker_frame.tolist() == [-1, 10, 12, 12, 14]
    np.testing.assert_allclose(ds.pose_time_s[1:4], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(ds.positions_mm[1], _pos(0.1), atol=1e-9)  # between 0.05 and 0.12
    # frame at 0.2 lands exactly on sample 12 (P2 occluded); at 0.3 between 12 and 13: P2 occluded
    assert ds.occluded[2].tolist() == ds.occluded[3].tolist() == [False, True, False]
    np.testing.assert_allclose(ds.positions_mm[3, [0, 2]], _pos(0.3)[[0, 2]], atol=1e-9)
    np.testing.assert_allclose(ds.positions_mm[4], _pos(0.40))  # after the last: latest


def test_interpolate_transforms_slerp():
    """Transforms are slerped (rotation) and lerped (translation); an invalid one gives NaN."""
    a = make_sample(
        1,
        0.0,
        np.zeros((3, 3)),
        transforms={
            "Probe": from_axis_angle([0, 0, 1], 0.0, [0, 0, 0]),
            "Ref": np.full((4, 4), np.nan),
        },
    )
    b = make_sample(
        2,
        1.0,
        np.ones((3, 3)),
        transforms={"Probe": from_axis_angle([0, 0, 1], 90.0, [10, 20, 30]), "Ref": np.eye(4)},
    )
    s = interpolate_sample(a, b, 0.25)
    expected = from_axis_angle([0, 0, 1], 22.5, [2.5, 5, 7.5])
    assert rotation_error_deg(s.transforms["Probe"], expected) < 1e-6
    np.testing.assert_allclose(s.transforms["Probe"][:3, 3], [2.5, 5, 7.5])
    assert np.isnan(s.transforms["Ref"]).all()
    np.testing.assert_allclose(s.positions_mm, 0.25)
    assert s.frame_number == 1 and s.timestamp_s == 0.25


def test_round_trip_and_replay(tmp_path):
    """What was recorded comes back: images bit-exact, times and poses, session.json, replay."""
    frames = ListFrameSource(FRAME_TIMES, size=(40, 30))
    summary = record(frames, _poses(), tmp_path / "ds", session={"settings": {"depth_in": 5}})
    ds = open_dataset(tmp_path / "ds")
    assert len(ds) == 5 and ds.warnings == ()
    np.testing.assert_array_equal(ds.image_time_s, FRAME_TIMES)
    assert ds.image_files[3] == "images/000003.png"
    for i in range(5):
        np.testing.assert_array_equal(ds.load_image(i), draw_frame(i, 40, 30))
    session = json.loads((tmp_path / "ds" / "session.json").read_text())
    for key in [
        "format",
        "format_version",
        "created_utc",
        "marker_names",
        "pairing",
        "sources",
        "software",
        "settings",
        "calibration",
        "summary",
    ]:
        assert key in session, key
    assert session["settings"] == {"depth_in": 5}
    assert session["summary"]["n_frames"] == summary["n_frames"] == 5
    header = (tmp_path / "ds" / "poses.csv").read_text().splitlines()[0]
    assert header.split(",") == csv_columns(3)

    replay = DatasetFrameSource(tmp_path / "ds")
    f = replay.read()
    assert f.index == 0 and f.timestamp_s == 0.0
    # re-recording a replay gives the same poses
    record(replay, DatasetPoseSource(tmp_path / "ds"), tmp_path / "again")
    again = open_dataset(tmp_path / "again")
    np.testing.assert_array_equal(again.positions_mm[:4], ds.positions_mm[1:])

    info = inspect_dataset(tmp_path / "ds")
    assert info["n_frames"] == 5 and info["n_frames_without_pose"] == 1
    assert info["frame_rate_hz"] == pytest.approx(10.0)
    assert info["occlusion_fraction"]["P2"] == pytest.approx(0.5)  # 2 of the 4 posed frames
    assert info["offset_ms"]["max"] == pytest.approx(100.0)  # frame 0.3 paired with pose 0.2
    assert info["frame_gaps"] == [{"after": 3, "interval_s": pytest.approx(0.2)}]
    text = format_inspection(info)
    assert "frame rate" in text and "10.00 Hz" in text and "occluded P2" in text


def test_writer_refuses_existing_dataset(tmp_path):
    """A second recording into the same folder is refused, not mixed in."""
    record(ListFrameSource([0.0]), _poses(), tmp_path / "ds")
    with pytest.raises(InputError, match="already holds a recorded dataset"):
        DatasetWriter(tmp_path / "ds", ["P1"], {})


def _recorded(tmp_path) -> Path:
    record(ListFrameSource(FRAME_TIMES), _poses(), tmp_path / "ds")
    return tmp_path / "ds"


def _edit_csv(ds: Path, fn) -> None:
    p = ds / "poses.csv"
    p.write_text("\n".join(fn(p.read_text().splitlines())) + "\n")


def test_missing_column_is_named(tmp_path):
    """A CSV without one of its columns -> one-line InputError naming that column."""
    ds = _recorded(tmp_path)

    def drop(lines):
        rows = [line.split(",") for line in lines]
        j = rows[0].index("m2_y_mm")
        return [",".join(r[:j] + r[j + 1 :]) for r in rows]

    _edit_csv(ds, drop)
    with pytest.raises(InputError, match="missing column 'm2_y_mm'") as info:
        open_dataset(ds)
    assert "\n" not in str(info.value) and "poses.csv" in str(info.value)


def test_malformed_number_names_line_and_column(tmp_path):
    """A malformed number -> InputError with its line and column."""
    ds = _recorded(tmp_path)
    _edit_csv(ds, lambda lines: lines[:3] + [lines[3].replace(",0.2,", ",0.2x,", 1)] + lines[4:])
    with pytest.raises(InputError, match=r"line 4 column image_time_s: '0\.2x' is not a number"):
        open_dataset(ds)


def test_row_without_image_and_image_without_row(tmp_path):
    """A row whose image is missing is an error; an image without a row only a warning."""
    ds = _recorded(tmp_path)
    (ds / "images" / "000099.png").write_bytes((ds / "images" / "000000.png").read_bytes())
    assert any("000099.png" in w for w in open_dataset(ds).warnings)
    (ds / "images" / "000002.png").unlink()
    with pytest.raises(
        InputError, match=r"line 4 column image_file: image images/000002.png is missing"
    ):
        open_dataset(ds)


def test_missing_folder_and_files(tmp_path):
    """Missing folder, session.json or poses.csv -> InputError naming it."""
    with pytest.raises(InputError, match="no such dataset folder"):
        open_dataset(tmp_path / "nope")
    ds = _recorded(tmp_path)
    (ds / "poses.csv").unlink()
    with pytest.raises(InputError, match=r"poses\.csv: missing"):
        open_dataset(ds)
    (ds / "session.json").unlink()
    with pytest.raises(InputError, match=r"session\.json: missing"):
        open_dataset(ds)


_FOREVER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {root!r})
    from lpguide.hardware.uvc import UVCFrameSource
    from lpguide.hardware.vicon import ViconPoseSource
    from lpguide.recorder import record
    from tests.fakes import FakeViconSDK, fake_capture_factory
    frames = UVCFrameSource(0, 160, 120, 30,
                            capture_factory=fake_capture_factory(sizes=[(160, 120)], rate_hz=300))
    poses = ViconPoseSource(sdk_module=FakeViconSDK(forever=True, rate_hz=250))
    record(frames, poses, {out!r}, encode_workers={workers})
    """
)


@pytest.mark.parametrize("extra_delay_s, workers", [(0.0, 0), (0.013, 0), (0.037, 0), (0.021, 2)])
def test_sigkill_leaves_a_consistent_dataset(tmp_path, extra_delay_s, workers):
    """A recording killed with SIGKILL reopens: every row has its image, <= 1 image has no row."""
    out = tmp_path / "killed"
    code = _FOREVER.format(root=str(ROOT), out=str(out), workers=workers)
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE)
    csv_path = out / "poses.csv"
    known = 0
    deadline = time.monotonic() + 20
    try:
        while known < 15:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the recording did not start"
            if csv_path.exists():
                known = max(0, csv_path.read_text().count("\n") - 1)
            time.sleep(0.01)
        time.sleep(extra_delay_s)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL

    ds = open_dataset(out)  # raises if a row lacks its image or a row is malformed
    assert len(ds) >= known
    listed = {Path(f).name for f in ds.image_files}
    pngs = {p.name for p in (out / "images").glob("*.png")}
    assert listed <= pngs and len(pngs - listed) <= 1
    assert len(list((out / "images").glob(".*.partial-*"))) <= 1
    assert np.all(np.diff(ds.image_time_s) > 0)
    assert ds.has_pose.any()


def test_empty_dataset_opens_and_inspects(tmp_path):
    """A recording stopped before its first frame reopens with zero rows; inspection copes."""
    from lpguide.calibration import ProbeCalibration

    DatasetWriter(tmp_path / "ds", ("P1", "P2", "P3"), {"calibration": ProbeCalibration()}).close()
    ds = open_dataset(tmp_path / "ds")
    assert len(ds) == 0 and ds.positions_mm.shape == (0, 3, 3)
    assert ds.session["calibration"]["units"] == "mm"
    info = inspect_dataset(tmp_path / "ds")
    assert info["n_frames"] == 0 and info["frame_rate_hz"] is None
    assert "frames" in format_inspection(info)


def test_background_encoding_writes_the_same_dataset(tmp_path):
    """encode_workers > 0 commits the same rows and bit-identical images, in order."""
    for workers in (0, 3):
        frames = ListFrameSource(np.arange(12) * 0.03, size=(48, 36))
        poses = ListPoseSource([make_sample(i, 0.02 * i, _pos(0.02 * i)) for i in range(20)])
        record(frames, poses, tmp_path / f"w{workers}", encode_workers=workers)
    a, b = open_dataset(tmp_path / "w0"), open_dataset(tmp_path / "w3")
    assert len(a) == len(b) == 12
    np.testing.assert_array_equal(a.positions_mm, b.positions_mm)
    np.testing.assert_array_equal(a.image_time_s, b.image_time_s)
    for i in range(12):
        np.testing.assert_array_equal(a.load_image(i), b.load_image(i))


def test_unknown_pairing_is_a_usage_error(tmp_path):
    """An unknown pairing rule is refused before anything is written."""
    with pytest.raises(UsageError, match="pairing must be one of"):
        record(ListFrameSource([0.0]), _poses(), tmp_path / "ds", pairing="nearest")
    assert not (tmp_path / "ds").exists()


def test_markerless_pose_source_records_times_only(tmp_path):
    """A transforms-only pose source (M = 0) records rows with times and tracker frames only."""
    poses = ListPoseSource([make_sample(i, 0.1 * i, np.zeros((0, 3)), names=()) for i in range(4)])
    record(ListFrameSource([0.05, 0.15, 0.25]), poses, tmp_path / "ds")
    ds = open_dataset(tmp_path / "ds")
    assert ds.marker_names == () and ds.positions_mm.shape == (3, 0, 3)
    assert ds.tracker_frame.tolist() == [0, 1, 2]
    assert (tmp_path / "ds" / "poses.csv").read_text().splitlines()[0].split(",") == csv_columns(0)
