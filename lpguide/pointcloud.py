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

from lpguide.calibration import pixels_to_world, world_T_image
from lpguide.dataset import Dataset
from lpguide.errors import InputError
from lpguide.session import bmode_image, session_calibration, session_layout

#: A bone edge detector: (gray image (H, W) uint8, pixel spacing (su, sv) mm) -> (N, 2) (u, v) px.
EdgeDetector = Callable[[np.ndarray, tuple[float, float]], np.ndarray]


@dataclass
class FrameEdges:
    """Edges of one frame: pixels, their world points, and the pose used."""

    index: int
    uv_px: np.ndarray  # (N, 2)
    points_world: np.ndarray  # (N, 3) mm
    world_T_image: np.ndarray  # (4, 4), NaN when the pose is unknown


def frame_edges(ds: Dataset, rows: Sequence[int], detector: EdgeDetector,
                faults: Sequence[str] | None = None) -> list[FrameEdges]:
    """Detect edges in the given dataset rows and place them in the world frame.

    ``faults`` (one entry per dataset row, '' = usable; :mod:`lpguide.integrity.tracking`) marks
    rows whose pose must not be used: they keep their pixels but get no world points. Without
    it, rows with an occluded marker get none.
    """
    layout = session_layout(ds)
    calib = session_calibration(ds)
    spacing = calib.pixel_spacing_mm
    out = []
    for i in rows:
        img = bmode_image(ds, i, layout, calib.image_size_px)
        uv = np.asarray(detector(img, spacing), float).reshape(-1, 2)
        bad = (ds.occluded[i].any() or not np.isfinite(ds.positions_mm[i]).all()
               or (faults is not None and bool(faults[i])))
        if bad:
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
