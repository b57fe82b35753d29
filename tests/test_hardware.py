"""The rig adapters (capture card, Vicon) against fakes: errors, read-back, newest frame only."""

from __future__ import annotations

import sys
import time

import cv2
import numpy as np
import pytest

from lpguide.errors import LpguideError, MissingDependencyError
from lpguide.hardware.uvc import UVCFrameSource
from lpguide.hardware.vicon import ViconPoseSource
from tests.fakes import FakeViconSDK, fake_capture_factory, frame_counter, scripted_frames

# ---- Vicon


def test_missing_sdk_says_what_to_install(monkeypatch):
    """Without vicon_dssdk, construction raises a one-line MissingDependencyError."""
    monkeypatch.setitem(sys.modules, "vicon_dssdk", None)  # makes the import fail
    with pytest.raises(MissingDependencyError) as info:
        ViconPoseSource()
    msg = str(info.value)
    assert "\n" not in msg
    assert "vicon_dssdk" in msg and "simulator" in msg


def test_unreachable_host_is_named():
    """A server that cannot be reached gives a one-line error naming the host."""
    sdk = FakeViconSDK(reachable_hosts=["localhost:801"])
    with pytest.raises(LpguideError, match=r"10\.0\.0\.9:801: cannot connect") as info:
        ViconPoseSource("10.0.0.9:801", sdk_module=sdk)
    assert "\n" not in str(info.value)


def test_vicon_occlusion_repeats_and_latency():
    """Occluded -> NaN row + flag; repeated frame numbers skipped; time = receive - latency."""
    sdk = FakeViconSDK(scripted_frames(4, occluded=[(1, "P2")], repeats=[0, 2], latency_s=0.02))
    src = ViconPoseSource(sdk_module=sdk, poll_timeout_s=0.2)
    got = []
    for _ in range(4):
        t0 = time.monotonic()
        s = src.read()
        t1 = time.monotonic()
        assert t0 - 0.02 <= s.timestamp_s <= t1 - 0.02
        got.append(s)
    assert [s.frame_number for s in got] == [100, 101, 102, 103]
    assert got[1].occluded.tolist() == [False, True, False]
    assert np.isnan(got[1].positions_mm[1]).all() and np.isfinite(got[1].positions_mm[[0, 2]]).all()
    assert src.describe()["repeated_frames_skipped"] == 2
    with pytest.raises(LpguideError, match=r"localhost:801: no new frame within 0\.2 s"):
        src.read()  # script exhausted
    src.close()
    assert not sdk.clients[0].IsConnected()


def test_vicon_unknown_subject_is_named():
    """A subject the server does not know gives an error naming subject and marker."""
    src = ViconPoseSource(subject="Cuff", sdk_module=FakeViconSDK(scripted_frames(2)))
    with pytest.raises(LpguideError, match="subject 'Cuff' marker 'P1'"):
        src.read()


def test_vicon_patient_reference_reports_its_markers_after_the_cuffs():
    """A reference subject: its three markers come after the cuff's, read from its own subject,
    and describe() names them (the recorder writes them into session.json)."""
    names = ("P1", "P2", "P3", "R1", "R2", "R3")
    sdk = FakeViconSDK(scripted_frames(2, markers=names, occluded=[(0, "R2")]), other_subjects=["Patient"])
    src = ViconPoseSource(sdk_module=sdk, poll_timeout_s=0.2, reference_subject="Patient",
                          reference_markers=("R1", "R2", "R3"))
    s = src.read()
    assert s.marker_names == names and s.occluded.tolist() == [False, False, False, False, True, False]
    d = src.describe()
    assert d["reference_markers"] == ["R1", "R2", "R3"] and d["reference_subject"] == "Patient"
    # the reference's subject unknown to the server: named
    bad = ViconPoseSource(sdk_module=FakeViconSDK(scripted_frames(2, markers=names)), poll_timeout_s=0.2,
                          reference_subject="Patient", reference_markers=("R1", "R2", "R3"))
    with pytest.raises(LpguideError, match="subject 'Patient' marker 'R1'"):
        bad.read()
    for kw in ({"reference_subject": "Patient"}, {"reference_markers": ("R1", "R2", "R3")},
               {"reference_subject": "Patient", "reference_markers": ("R1", "R2")},
               {"reference_subject": "Patient", "reference_markers": ("P1", "R2", "R3")}):
        with pytest.raises(LpguideError, match="Vicon source: "):
            ViconPoseSource(sdk_module=sdk, **kw)


# ---- capture card


def test_missing_device_fake():
    """A device that does not exist gives 'capture device N: cannot open (...)'."""
    with pytest.raises(LpguideError, match=r"^capture device 7: cannot open \(") as info:
        UVCFrameSource(7, capture_factory=fake_capture_factory(devices=[0]))
    assert "\n" not in str(info.value)


def test_missing_device_real_opencv():
    """With the real OpenCV backend, a device path that does not exist fails the same way."""
    with pytest.raises(
        LpguideError, match=r"capture device /dev/video-lpguide-missing: cannot open"
    ):
        UVCFrameSource("/dev/video-lpguide-missing")


def test_size_and_rate_read_back_are_reported():
    """describe() reports requested vs accepted size and rate; frames have the accepted size."""
    log = []
    factory = fake_capture_factory(sizes=[(320, 180), (640, 360)], max_fps=60, rate_hz=200, log=log)
    src = UVCFrameSource(1, 1920, 1080, 120, capture_factory=factory)
    d = src.describe()
    assert d["requested_size_px"] == [1920, 1080] and d["actual_size_px"] == [320, 180]
    assert d["requested_rate_hz"] == 120 and d["actual_rate_hz"] == 60
    assert d["actual_fourcc"] == "MJPG" and d["buffer_size"] == 1
    assert src.read().image.shape == (180, 320, 3)
    assert src.describe()["frame_size_px"] == [320, 180]
    props = [p for p, _ in log[0].sets]
    assert cv2.CAP_PROP_BUFFERSIZE in props and cv2.CAP_PROP_FOURCC in props
    src.close()
    src.close()
    assert log[0].released  # the reader thread released it before close() returned


def test_newest_frame_only_with_slow_consumer():
    """A slow consumer gets the newest frame: stale frames are skipped, timestamps increase."""
    log = []
    src = UVCFrameSource(0, capture_factory=fake_capture_factory(rate_hz=250, log=log))
    counters, times, lag, indices = [], [], [], []
    for _ in range(6):
        time.sleep(0.04)  # ~10 camera frames arrive meanwhile
        f = src.read()
        counters.append(frame_counter(f.image))
        times.append(f.timestamp_s)
        indices.append(f.index)
        lag.append(log[0].latest_produced() - counters[-1])
    src.close()
    steps = np.diff(counters)
    assert np.all(steps >= 5), counters  # skipped the stale ones
    assert np.all(np.diff(times) > 0)
    assert max(lag) <= 3, lag  # what was delivered was (nearly) the newest
    assert indices == [0, 1, 2, 3, 4, 5]  # index counts delivered frames, not camera frames


def test_read_waits_for_a_new_frame():
    """read() never returns the same frame twice, even when called faster than frames arrive."""
    src = UVCFrameSource(0, capture_factory=fake_capture_factory(rate_hz=40))
    counters = [frame_counter(src.read().image) for _ in range(4)]
    src.close()
    assert len(set(counters)) == 4 and counters == sorted(counters)


def test_device_lost_mid_stream():
    """A device that stops delivering gives an error naming the device."""
    src = UVCFrameSource(3, capture_factory=fake_capture_factory(rate_hz=200, fail_after=3))
    with pytest.raises(LpguideError, match="capture device 3: (stopped delivering|no new frame)"):
        for _ in range(10):
            src.read()
    src.close()


def test_read_timeout_names_the_device():
    """No frame within the timeout -> one-line error naming the device."""
    src = UVCFrameSource(4, capture_factory=fake_capture_factory(rate_hz=2), read_timeout_s=0.1)
    with pytest.raises(LpguideError, match=r"capture device 4: no new frame within 0\.1 s"):
        src.read()
    src.close()
