"""Offscreen pictures of 3D scenes (pyrender through EGL, no screen needed).

Optional: pyrender is the ``render`` extra. :func:`render_meshes` raises
:class:`~lpguide.errors.MissingDependencyError` naming what to install when it is absent.
"""

from __future__ import annotations

import os

import numpy as np
import trimesh

from lpguide.errors import MissingDependencyError

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_T_camera for an OpenGL camera (looks along its -z) at ``eye`` facing ``target``."""
    z = eye - target
    z = z / np.linalg.norm(z)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def render_meshes(
    meshes: list[tuple[trimesh.Trimesh, tuple[float, float, float, float]]],
    view_dir: tuple[float, float, float] = (0.0, 1.0, 0.0),
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    size: tuple[int, int] = (640, 800),
    points: list[tuple[np.ndarray, tuple[float, float, float, float], float]] | None = None,
) -> np.ndarray:
    """Render meshes (with RGBA colours) orthographically, seen from ``view_dir`` (mm frame).

    ``view_dir`` points from the scene toward the camera, e.g. (0, 1, 0) looks at an LPS scene
    from posterior. ``points`` adds spheres: (N, 3) centres, RGBA, radius in mm.
    Returns an (H, W, 3) uint8 image.
    """
    try:
        import pyrender
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(f"3D pictures need pyrender ({err}); install it: pip install 'lpguide[render]'") from None
    scene = pyrender.Scene(bg_color=(1.0, 1.0, 1.0, 1.0), ambient_light=(0.35, 0.35, 0.35))
    allv = []
    for m, rgba in meshes:
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=rgba, metallicFactor=0.0, roughnessFactor=0.8,
                                                 alphaMode="BLEND" if rgba[3] < 1 else "OPAQUE")
        scene.add(pyrender.Mesh.from_trimesh(m, material=mat, smooth=False))
        allv.append(m.vertices)
    for centres, rgba, radius in points or []:
        sph = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        tf = np.tile(np.eye(4), (len(centres), 1, 1))
        tf[:, :3, 3] = centres
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=rgba, metallicFactor=0.0)
        scene.add(pyrender.Mesh.from_trimesh(sph, material=mat, poses=tf))
    v = np.vstack(allv)
    lo, hi = v.min(0), v.max(0)
    centre, radius = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    d = np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    pose = _look_at(centre + d * radius * 3, centre, np.asarray(up, float))
    w, h = size
    # fit the projected extent of the scene
    R = pose[:3, :3]
    proj = (v - centre) @ R
    half_w, half_h = np.abs(proj[:, 0]).max() * 1.05, np.abs(proj[:, 1]).max() * 1.05
    mag_y = max(half_h, half_w * h / w)
    cam = pyrender.OrthographicCamera(xmag=mag_y * w / h, ymag=mag_y, znear=1.0, zfar=radius * 8)
    scene.add(cam, pose=pose)
    scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose)
    r = pyrender.OffscreenRenderer(w, h)
    try:
        color, _ = r.render(scene, flags=pyrender.RenderFlags.RGBA)
    finally:
        r.delete()
    return np.ascontiguousarray(color[..., :3])
