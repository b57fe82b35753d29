"""The registered point clouds (thesis Fig. 3.8): the ultrasound cloud over the MRI bone, mri frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lpguide.geometry.transforms import apply, invert
from lpguide.report.pictures import (
    fig_block,
    fig_tag,
    figure,
)
from lpguide.report.run import (
    MAX_BONE_POINTS,
    MAX_CLOUD_POINTS,
    RunData,
    Skip,
)


def _read_pcd(path: Path) -> np.ndarray:
    import open3d as o3d

    if not path.is_file():
        raise Skip(f"no {path} (the ultrasound point cloud)")
    return np.asarray(o3d.io.read_point_cloud(str(path)).points, float)


def section_clouds(run: RunData) -> str:
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    reg = run.need_reg()
    cloud_world = _read_pcd(run.results / "us_cloud.pcd")
    if not len(cloud_world):
        raise Skip("the ultrasound point cloud is empty")
    mesh = run.bone_mesh()
    rng = np.random.default_rng(0)
    # the cloud is in the frame the registration was found in: the patient reference's, if any
    ref = reg.get("patient_reference")
    mri_T_world = invert(np.asarray(ref["reference_T_mri"] if ref else reg["world_T_mri"], float))
    us = apply(mri_T_world, cloud_world[rng.choice(len(cloud_world), min(MAX_CLOUD_POINTS, len(cloud_world)),
                                                   replace=False)])
    # bone points near the cloud (the sweep covers a part of the spine), from the mesh vertices
    v = np.asarray(mesh.vertices)
    v = v[rng.choice(len(v), min(len(v), 40 * MAX_BONE_POINTS), replace=False)]
    lo, hi = us.min(0) - 15.0, us.max(0) + 15.0
    near = v[np.all((v >= lo) & (v <= hi), axis=1)]
    bone = near[rng.choice(len(near), min(MAX_BONE_POINTS, len(near)), replace=False)] if len(near) else v[:0]
    fig = figure(figsize=(12, 6.0))
    allp = np.vstack([us, bone]) if len(bone) else us
    ctr, half = (allp.max(0) + allp.min(0)) / 2, (allp.max(0) - allp.min(0)).max() / 2
    for n, (title, azim) in enumerate((("posterior view (from +y, mri LPS)", 90.0),
                                       ("lateral view (from the patient's left, +x)", 0.0))):
        ax = fig.add_subplot(1, 2, n + 1, projection="3d")
        if len(bone):
            ax.scatter(*bone.T, s=0.6, c="0.6", alpha=0.35, depthshade=False, label="MRI bone")
        ax.scatter(*us.T, s=1.2, c="tab:red", alpha=0.8, depthshade=False, label="ultrasound cloud")
        ax.view_init(elev=0.0, azim=azim)
        ax.set_proj_type("ortho")
        for k, setl in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            setl(ctr[k] - half, ctr[k] + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.25)
        # the axis along the line of sight collapses to a point: no ticks nor label on it
        hidden = ax.yaxis if azim == 90.0 else ax.xaxis
        for a, name in ((ax.xaxis, "x (mm, patient left)"), (ax.yaxis, "y (mm, posterior)"),
                        (ax.zaxis, "z (mm, superior)")):
            if a is hidden:
                a.set_ticks([])
                a.set_label_text("")
            else:
                a.set_label_text(name)
        ax.set_title(title, fontsize=10)
        if n == 0:
            ax.legend(loc="upper left", fontsize=8, markerscale=6)
    fig.tight_layout()
    desc = (f"The ultrasound point cloud of the registration sweep ({len(cloud_world)} bone points, "
            f"{len(us)} shown, red) moved into the MRI's frame with the estimated registration "
            f"(inverse of world_T_mri), over the MRI's segmented bone surface (grey, "
            f"{len(bone)} of its points near the cloud). A good registration lays the red points "
            "on the posterior bone surface: the laminae and spinous processes.")
    return fig_block(desc, fig_tag(fig, "registered clouds"))
