"""The ultrasound point cloud: edge pixels of tracked frames land on the bone surface in world."""

import json

import numpy as np
import pytest
import trimesh

from lpguide.dataset import open_dataset
from lpguide.geometry.transforms import invert
from lpguide.pointcloud import accumulate, frame_edges, save_pcd
from lpguide.session import session_calibration
from sim.phantom.library import build_phantom
from sim.scenario import validate
from sim.session import simulate_scenario

pytestmark = pytest.mark.shared_data


def test_truth_edges_make_a_cloud_on_the_bone(tmp_path):
    """With the true edge pixels as detector, the world cloud lies on the true bone surface (mm)."""
    scen = validate({"phantom": {"name": "ssm-mean"}, "tracking": {"marker_noise_mm": 0.0},
                     "protocol": {"dynamic_frames": 0, "landmark_captures": ["L3"]}})
    simulate_scenario(scen, tmp_path / "ds", show_progress=False, with_mri=False)
    ds = open_dataset(tmp_path / "ds")
    truth = np.load(tmp_path / "ds" / "truth" / "frames.npz")
    su_sim, sv_sim = json.loads((tmp_path / "ds" / "truth" / "truth.json").read_text())["bmode_pixel_spacing_mm"]
    calib = session_calibration(ds)
    su, sv = calib.pixel_spacing_mm
    order = iter(range(len(ds)))

    def truth_detector(img, spacing):
        v = truth["bone_surface_px"][next(order)]
        u = np.flatnonzero(np.isfinite(v))
        return np.stack([u * su_sim / su, v[u] * sv_sim / sv], 1)

    edges = frame_edges(ds, range(len(ds)), truth_detector)
    cloud = accumulate(edges)
    assert len(cloud) > 1000
    # distance to the true bone surface, in mri coordinates (static patient: one world_T_mri)
    mri_pts = trimesh.transform_points(cloud, invert(truth["world_T_mri"][0]))
    bone = build_phantom("ssm-mean").bone_mesh()
    d = np.abs(trimesh.proximity.signed_distance(bone, mri_pts[::20]))
    assert np.median(d) < 0.2 and np.percentile(d, 95) < 0.5
    out = save_pcd(cloud, tmp_path / "us.pcd")
    assert out.stat().st_size > 1000
