"""Hardware interfaces: frame and pose sources (rig, replay, twin) behind one written contract."""

from lpguide.hardware.protocols import FrameSource, PoseSource
from lpguide.hardware.types import ScreenFrame, TrackerSample

__all__ = ["FrameSource", "PoseSource", "ScreenFrame", "TrackerSample"]
