"""Every frame and pose source keeps the written contract of lpguide.hardware.protocols."""

from __future__ import annotations

import numpy as np
import pytest

from lpguide.dataset import DatasetFrameSource, DatasetPoseSource, DatasetWriter
from lpguide.hardware.contract import ContractViolation, check_frame_source, check_pose_source
from lpguide.hardware.types import ScreenFrame
from lpguide.hardware.uvc import UVCFrameSource
from lpguide.hardware.vicon import ViconPoseSource
from tests.fakes import (
    FakeViconSDK,
    ListFrameSource,
    draw_frame,
    fake_capture_factory,
    make_sample,
    marker_positions,
    scripted_frames,
)


def _small_dataset(path):
    """Six frames: the first without a pose, one with marker P2 occluded, one repeated sample."""
    with DatasetWriter(path, ("P1", "P2", "P3"), {"settings": {}}) as w:
        w.append(ScreenFrame(draw_frame(0, 32, 24), 0.0, 0), None)
        for i in range(1, 6):
            k = min(i, 4)  # rows 4 and 5 share tracker sample 4
            occ = [False, i == 2, False]
            w.append(
                ScreenFrame(draw_frame(i, 32, 24), 0.1 * i, i),
                make_sample(100 + k, 0.1 * k - 0.01, marker_positions(k), occ),
            )
    return path


def _sim_sources(tmp):
    """The twin's pair for a small scenario (built once per test process)."""
    from lpguide.paths import shared_data_dir
    from sim.scenario import validate
    from sim.session import sim_sources

    if not (shared_data_dir() / "lumbar-ssm-mean").is_dir():
        pytest.skip(f"shared data not found: {shared_data_dir() / 'lumbar-ssm-mean'}")
    if "sim" not in _SIM:
        _SIM["sim"] = validate({"phantom": {"name": "ssm-mean"},
                                "protocol": {"registration_sweep": False, "dynamic_frames": 8},
                                "tracking": {"occlusion_rate": 0.1}})
    return sim_sources(_SIM["sim"])


def _plus(kind):
    from lpguide.hardware.plus_replay import PlusFrameSource, PlusPoseSource
    from lpguide.paths import shared_data_dir

    path = shared_data_dir() / "plus-spine-us" / "SpinePhantomFreehand.igs.mha"
    if not path.is_file():
        pytest.skip(f"shared data not found: {path}")
    return PlusFrameSource(path) if kind == "frames" else PlusPoseSource(path)


_SIM: dict = {}

def _twin_process(tmp):
    from sim.twin_process import TwinFrameProcess

    frames = _sim_sources(tmp)[0]
    return TwinFrameProcess(_SIM["sim"], frames)


FRAME_SOURCES = {
    "sim": lambda tmp: _sim_sources(tmp)[0],
    "plus-replay": lambda tmp: _plus("frames"),
    "uvc-fake": lambda tmp: UVCFrameSource(
        0, 64, 48, 30, capture_factory=fake_capture_factory(rate_hz=300), read_timeout_s=1.0
    ),
    "dataset": lambda tmp: DatasetFrameSource(_small_dataset(tmp / "ds")),
}
POSE_SOURCES = {
    "sim": lambda tmp: _sim_sources(tmp)[1],
    "plus-replay": lambda tmp: _plus("poses"),
    "vicon-fake": lambda tmp: ViconPoseSource(
        sdk_module=FakeViconSDK(scripted_frames(8, occluded=[(1, "P2"), (3, "P1")], repeats=[2])),
        poll_timeout_s=0.2,
    ),
    "vicon-fake-live": lambda tmp: ViconPoseSource(sdk_module=FakeViconSDK(forever=True)),
    "dataset": lambda tmp: DatasetPoseSource(_small_dataset(tmp / "ds")),
}


@pytest.mark.parametrize("kind", sorted(FRAME_SOURCES))
def test_frame_source_contract(kind, tmp_path):
    """Each frame source keeps the FrameSource contract."""
    frames = check_frame_source(FRAME_SOURCES[kind](tmp_path), n=8)
    assert len(frames) >= 6


@pytest.mark.parametrize("kind", sorted(POSE_SOURCES))
def test_pose_source_contract(kind, tmp_path):
    """Each pose source keeps the PoseSource contract (occluded rows NaN, numbers increasing)."""
    samples = check_pose_source(POSE_SOURCES[kind](tmp_path), n=8)
    assert len(samples) >= 6


def test_contract_catches_a_broken_source():
    """The checker itself fails a source whose timestamps do not increase."""
    with pytest.raises(ContractViolation, match="does not increase"):
        check_frame_source(ListFrameSource([0.0, 0.1, 0.1]), n=3)


def test_contract_catches_nan_outside_occlusion():
    """The checker fails a pose source reporting NaN for a visible marker."""

    class Bad:
        def read(self):
            s = make_sample(1, 0.0, np.zeros((3, 3)))
            s.positions_mm[0, 0] = np.nan
            return s

        def describe(self):
            return {"kind": "bad", "marker_names": ["P1", "P2", "P3"]}

        def close(self):
            pass

    with pytest.raises(ContractViolation, match="visible rows must be finite"):
        check_pose_source(Bad(), n=1)


def test_twin_process_keeps_the_contract_with_the_in_process_twins_frames(tmp_path):
    """The twin rendered in a child process (what ``lpguide live`` streams) keeps the FrameSource
    contract and gives the in-process twin's frames, bit for bit, to the end; closed early, its
    child stops."""
    ref = []
    src = _sim_sources(tmp_path)[0]
    while (f := src.read()) is not None:
        ref.append(f)
    got = check_frame_source(_twin_process(tmp_path), n=len(ref) + 2)
    assert len(got) == len(ref) >= 8
    for a, b in zip(ref, got):
        assert (b.index, b.timestamp_s) == (a.index, a.timestamp_s)
        assert np.array_equal(a.image, b.image), a.index
    early = _twin_process(tmp_path)
    assert early.read() is not None
    early.close()
    assert not early._proc.is_alive()


def test_twin_process_lost_is_said_and_leaves_nothing_behind(tmp_path):
    """A twin process that dies mid-stream makes read() raise, naming it (the live feed says
    "video source failed: ..."); close() then still removes its shared memory."""
    import os
    import signal

    src = _twin_process(tmp_path)
    assert src.read() is not None
    name = src._shm.name
    os.kill(src._proc.pid, signal.SIGKILL)
    src._proc.join(5)
    with pytest.raises(RuntimeError, match="the twin's process ended"):
        for _ in range(10):  # the frames it had rendered ahead come first
            src.read()
    assert src.read() is None  # ended: never a frame again
    src.close()
    src.close()
    assert not os.path.exists(f"/dev/shm/{name.lstrip('/')}")
