"""The ultrasound point cloud: bone edge pixels of tracked frames placed in the ``world`` frame.

For each frame: crop the B-mode region from the captured screen (the session's screen layout), find
the bone edge pixels, and map them through the calibration chain
``world_T_image = world_T_centroid(markers) @ centroid_T_probetip @ probetip_T_image`` with the
pixel spacing kept beside it. Frames with an occluded marker give no points (their pose is unknown).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpguide.calibration import ProbeCalibration, pixels_to_world, world_T_image
from lpguide.dataset import Dataset
from lpguide.errors import InputError
from lpguide.hardware.screen_layout import LOGIQ_E9, ScreenLayout, crop_bmode

#: A bone edge detector: (gray image (H, W) uint8, pixel spacing (su, sv) mm) -> (N, 2) (u, v) px.
EdgeDetector = Callable[[np.ndarray, tuple[float, float]], np.ndarray]


@dataclass
class FrameEdges:
    """Edges of one frame: pixels, their world points, and the pose used."""

    index: int
    uv_px: np.ndarray  # (N, 2)
    points_world: np.ndarray  # (N, 3) mm
    world_T_image: np.ndarray  # (4, 4), NaN when the pose is unknown


def session_layout(ds: Dataset) -> ScreenLayout | None:
    """The screen layout the session's frames were captured with (None: frames are B-mode already)."""
    settings = ds.session.get("settings") or {}
    if settings.get("screen_layout") == "LOGIQ_E9":
        return LOGIQ_E9[int(settings["depth_in"])]
    return None


def session_calibration(ds: Dataset) -> ProbeCalibration:
    """The probe calibration stored with the session."""
    cal = ds.session.get("calibration")
    if not cal:
        raise InputError(ds.path / "session.json", "no calibration: the frames cannot be placed in 3D")
    return ProbeCalibration.from_dict(cal)


def bmode_image(ds: Dataset, i: int, layout: ScreenLayout | None) -> np.ndarray:
    """The gray B-mode image of row ``i`` (cropped from the screen when there is a layout)."""
    img = ds.load_image(i)
    if layout is not None:
        return crop_bmode(img, layout)
    return img[..., 1] if img.ndim == 3 else img


def frame_edges(ds: Dataset, rows: Sequence[int], detector: EdgeDetector) -> list[FrameEdges]:
    """Detect edges in the given dataset rows and place them in the world frame."""
    layout = session_layout(ds)
    calib = session_calibration(ds)
    spacing = calib.pixel_spacing_mm
    out = []
    for i in rows:
        img = bmode_image(ds, i, layout)
        if (img.shape[1], img.shape[0]) != tuple(calib.image_size_px):
            raise InputError(ds.path / "session.json",
                             f"calibration image_size_px {tuple(calib.image_size_px)} does not match frame {i} ({img.shape[1]}, {img.shape[0]})")
        uv = np.asarray(detector(img, spacing), float).reshape(-1, 2)
        if ds.occluded[i].any() or not np.isfinite(ds.positions_mm[i]).all():
            T = np.full((4, 4), np.nan)
            pts = np.zeros((0, 3))
        else:
            T = world_T_image(ds.positions_mm[i], calib)
            pts = pixels_to_world(uv, T, spacing) if len(uv) else np.zeros((0, 3))
        out.append(FrameEdges(int(i), uv, pts, T))
    return out


def accumulate(edges: Sequence[FrameEdges]) -> np.ndarray:
    """All frames' world points in one (N, 3) array (mm)."""
    parts = [e.points_world for e in edges if len(e.points_world)]
    return np.vstack(parts) if parts else np.zeros((0, 3))


def save_pcd(points: np.ndarray, path: str | Path) -> Path:
    """Write a point cloud (mm, world frame) as PCD with Open3D."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    path = Path(path)
    if not o3d.io.write_point_cloud(str(path), pcd):
        raise InputError(path, "cannot write the point cloud")
    return path
