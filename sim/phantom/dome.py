"""One rounded bone under a slab of tissue: the anatomy of the real ``BoneUltrasound_L14`` recording.

``BoneUltrasound_L14`` (``../shared/data/plus-spine-us``) shows real fascia and muscle over one
rounded bone whose top lies about 22 mm under the skin and whose arc falls to about 33 mm depth
17 mm to either side (``annotations/BoneUltrasound_L14.bone.json``): a circle of about 18 mm
radius. The twin's lumbar phantoms have nothing like it (their bone is a spine: narrow spinous
processes, interspinous gaps, laminae 30-40 mm down), so a detector's error on twin frames of the
spine is not a prediction of its error on this recording. :func:`dome_phantom` is that anatomy:
a bone cylinder along ``mri`` z (the probe held across it, transverse, sees the arc) in a tissue
block whose top face is the skin. It is for fitting the twin's appearance to this recording
(``python -m experiments.fit_appearance --dome``) and for the benches that compare the twin
with it (``lpguide bench --only edges-real,realism``); it has no spine, so no canal, dural sac or
interspinous target of its own: its one landmark is the bone's top, named ``L3`` so that
:func:`sim.ultrasound.probe_pose_over` can place the probe over it.
"""

from __future__ import annotations

import numpy as np
import trimesh

from lpguide.landmarks import Landmarks
from sim.phantom.model import Phantom

__all__ = ["dome_phantom"]


def dome_phantom(radius_mm: float = 18.0, depth_mm: float = 22.0, length_mm: float = 80.0) -> Phantom:
    """A bone cylinder of ``radius_mm`` along ``mri`` z, its top ``depth_mm`` under the skin (the
    plane y = 0, the tissue below it to y = -150 mm, 120 mm wide and ``length_mm`` long).

    The simulator needs a CSF part: a 2 mm cube deep under the bone, in its shadow, where no
    beam that has passed the bone can show it.
    """
    if not (2.0 <= radius_mm <= 60.0 and 3.0 <= depth_mm <= 80.0):
        raise ValueError(f"dome_phantom: radius {radius_mm} mm (2-60) or depth {depth_mm} mm (3-80) out of range")
    bone = trimesh.creation.cylinder(radius=radius_mm, height=length_mm, sections=256)  # axis z
    bone.apply_translation([0.0, -depth_mm - radius_mm, 0.0])
    tissue = trimesh.creation.box(bounds=[[-60.0, -150.0, -length_mm / 2 - 20], [60.0, 0.0, length_mm / 2 + 20]])
    top = tissue.faces[np.isclose(tissue.triangles_center[:, 1], 0.0)]
    skin = trimesh.Trimesh(tissue.vertices, top, process=True)
    sac_y = -depth_mm - 2 * radius_mm - 20.0
    sac = trimesh.creation.box(bounds=[[-1.0, sac_y - 1.0, -1.0], [1.0, sac_y + 1.0, 1.0]])
    top_point = np.array([0.0, -depth_mm, 0.0])
    landmarks = Landmarks(spinous_tips={"L3": top_point}, alignment_centres={"L3": top_point},
                          midline_points=np.array([[0.0, -depth_mm - radius_mm, z] for z in (-30.0, 30.0)]))
    return Phantom(name="bone-dome", bones={"L3": bone}, tissue=tissue, skin=skin, dural_sac=sac,
                   landmarks=landmarks, params={"radius_mm": radius_mm, "depth_mm": depth_mm,
                                                "length_mm": length_mm})
