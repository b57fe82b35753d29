"""Posture change between the MRI and the puncture: the flexed spine the probe sees.

The MRI is taken supine with the spine neutral; the puncture is done flexed (lateral decubitus
or sitting), which adds flexion at every intervertebral joint: 7-14 deg of angulation and 2-3 mm
of translation per level over the flexion-extension range (Hayes et al. 1989), segmental ranges
of 6.8-10.7 deg (L5-S1 to L2-L3), and 7-21 % interspinous widening with hip flexion (Fisher et al.
2001). The twin models it as ``flexion_deg_per_level`` degrees of flexion added at each joint,
about the joint's centre of rotation, with the middle lumbar vertebra (the reference, whose pose
``placement`` and ``motion`` give) fixed:

- a joint's centre of rotation lies in the intervertebral disc, between the two vertebral
  bodies: here the midpoint of the two vertebrae's body centres (the centroid of each vertebra's
  anterior half, its body), about where the literature puts the instantaneous axis of
  flexion (the posterior half of the disc, near the lower vertebra's endplate);
- the axis is the patient's left-right (``mri`` +x); flexion opens the posterior elements, so
  the interspinous gaps widen: vertebrae caudal of the reference turn by ``-angle`` about each
  joint on the way, cranial ones by ``+angle``.

:func:`flexion_transforms` gives each vertebra's motion ``mri_T_flexed`` (neutral MRI
coordinates -> the procedure's anatomy, in the reference vertebra's MRI frame);
:func:`flexed_phantom` the phantom as the probe meets it (its bones and landmarks moved; the
soft tissue and skin are kept, which is what the probe rests on). The truth sidecar keeps the
transforms, the flexed bone and landmarks, and the scoring measures against them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from lpguide.geometry.transforms import apply, from_axis_angle, make_transform
from lpguide.landmarks import Landmarks, level_sort_key
from lpguide.registration.per_vertebra import blend_transforms
from sim.phantom.model import Phantom

__all__ = ["flexed_phantom", "flexion_transforms", "joint_centres", "reference_level"]

AXIS = np.array([1.0, 0.0, 0.0])  # left-right: flexion turns about it


def _body_centre(mesh: trimesh.Trimesh) -> np.ndarray:
    """The centroid of the vertebra's anterior half (its body), ``mri`` mm."""
    v = np.asarray(mesh.vertices, float)
    return v[v[:, 1] <= np.median(v[:, 1])].mean(axis=0)


def reference_level(levels: list[str]) -> str:
    """The vertebra held fixed: the middle of the lumbar levels (L3 for L1-L5)."""
    lumbar = [lv for lv in sorted(levels, key=level_sort_key) if lv.startswith("L")] or \
        sorted(levels, key=level_sort_key)
    return lumbar[len(lumbar) // 2]


def joint_centres(phantom: Phantom) -> dict[tuple[str, str], np.ndarray]:
    """(cranial, caudal) -> the joint's centre of rotation, ``mri`` mm (module docstring)."""
    lv = phantom.levels
    return {(a, b): 0.5 * (_body_centre(phantom.bones[a]) + _body_centre(phantom.bones[b]))
            for a, b in zip(lv[:-1], lv[1:])}


def flexion_transforms(phantom: Phantom, deg_per_level: float) -> dict[str, np.ndarray]:
    """Each vertebra's ``mri_T_flexed`` (4, 4): its neutral MRI pose -> its pose when flexed by
    ``deg_per_level`` at every joint, the reference vertebra fixed."""
    lv = phantom.levels
    ref = lv.index(reference_level(lv))
    centres = joint_centres(phantom)
    out = {lv[ref]: np.eye(4)}
    for step in (1, -1):  # caudal, then cranial of the reference
        T = np.eye(4)
        k = ref
        while 0 <= k + step < len(lv):
            a, b = (lv[k], lv[k + 1]) if step == 1 else (lv[k - 1], lv[k])
            c = centres[a, b]
            angle = -deg_per_level if step == 1 else deg_per_level
            # the joint turns in the parent's (already moved) frame: the joint stays where the
            # two vertebrae meet
            T = T @ make_transform(t=c) @ from_axis_angle(AXIS, angle) @ make_transform(t=-c)
            k += step
            out[lv[k]] = T.copy()
    return out


def _target_transform(T: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    """An interspinous target ("L3/L4") moves half-way between its two vertebrae."""
    a, _, b = name.partition("/")
    return blend_transforms(T[a], T[b], 0.5) if a in T and b in T else None


def flexed_landmarks(lm: Landmarks, T: dict[str, np.ndarray]) -> Landmarks:
    """The landmarks of the flexed spine (each vertebra's with it; targets half-way)."""
    def moved(d: dict, fn) -> dict:
        out = {}
        for k, p in d.items():
            M = fn(k)
            out[k] = apply(M, np.asarray(p, float)[None])[0] if M is not None else np.asarray(p, float)
        return out

    return dataclasses.replace(
        lm, spinous_tips=moved(lm.spinous_tips, T.get), alignment_centres=moved(lm.alignment_centres, T.get),
        interspinous_targets=moved(lm.interspinous_targets, lambda k: _target_transform(T, k)))


def flexed_phantom(phantom: Phantom, deg_per_level: float) -> tuple[Phantom, dict[str, np.ndarray]]:
    """The phantom as the probe meets it, and each vertebra's ``mri_T_flexed``."""
    T = flexion_transforms(phantom, deg_per_level)
    bones = {k: m.copy().apply_transform(T[k]) for k, m in phantom.bones.items()}
    return dataclasses.replace(phantom, bones=bones, landmarks=flexed_landmarks(phantom.landmarks, T)), T
