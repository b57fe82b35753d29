"""Write a phantom with its synthetic MRI into a folder (what ``lpguide phantom build`` produces)."""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

from sim.mri_params import THESIS_VOXEL_MM
from sim.phantom.model import Phantom


def _link_or_copy_tree(src: Path, dst: Path) -> None:
    """Copy a folder of cached files, hard-linking them where the file system allows."""

    def link(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=link)


def export_phantom(phantom: Phantom, out_dir: Path, *, voxel=THESIS_VOXEL_MM, mri_seed: int = 0,
                   with_mri: bool = True, mri_params: dict | None = None) -> dict:
    """Meshes, landmarks.json, phantom.json and (optionally) ``mri/`` + ``mri.json`` into ``out_dir``.

    The MRI comes from the cache (built once per phantom and MRI parameters). Returns timings (s).
    ``out_dir`` should be a fresh folder (callers write through ``atomic_output_dir``).
    """
    from sim.mri import mri_series_cached

    phantom.save(out_dir)
    info: dict = {}
    if with_mri:
        t1 = time.perf_counter()
        print(f"writing synthetic MRI (voxel {voxel[0]} x {voxel[1]} x {voxel[2]} mm) ...", file=sys.stderr, flush=True)
        scratch = Path(out_dir) / ".mri-synthesized"  # only with the cache off; ours, removed below
        series = mri_series_cached(phantom, spacing=tuple(voxel), seed=mri_seed, scratch=scratch,
                                   **(mri_params or {}))
        _link_or_copy_tree(series, out_dir / "mri")
        shutil.copy2(series.parent / "mri.json", out_dir / "mri.json")
        if series.parent == scratch:
            shutil.rmtree(scratch)
        info["mri_s"] = round(time.perf_counter() - t1, 2)
    return info


def build_phantom_folder(name: str, out: str | Path, *, seed=None, skin_depth=None, levels=None,
                         voxel=THESIS_VOXEL_MM, with_mri: bool = True, mri_seed: int = 0) -> dict:
    """``lpguide phantom build``: a phantom with its synthetic MRI into ``out``, as one unit.

    ``out`` is checked first (never a foreign folder, never the mesh file it reads) and, with the
    MRI, the memory the MRI needs against this machine's; the folder appears whole or not at all.
    Returns a summary (timings in s, the targets' bone-free cone half-angles).
    """
    from lpguide.io_utils import atomic_output_dir, check_output_dir, dumps_json
    from sim.phantom.library import build_phantom
    from sim.scenario import check_memory

    inputs = [name] if Path(name).suffix else []
    check_output_dir(out, "phantom", inputs=inputs)
    if with_mri:
        check_memory({"phantom": {"name": name, "skin_depth_mm": skin_depth or 20.0},
                      "mri": {"voxel_mm": list(voxel)}}, "phantom build", key="--voxel")
    overrides = {"tissue": {"skin_depth_mm": skin_depth}} if skin_depth is not None else None
    t0 = time.perf_counter()
    print(f"building phantom {name} ...", file=sys.stderr, flush=True)
    phantom = build_phantom(name, seed=seed, overrides=overrides, levels=levels)
    summary = {"phantom": phantom.name, "levels": phantom.levels,
               "build_s": round(time.perf_counter() - t0, 2),
               "target_cone_half_angle_deg": phantom.params.get("target_cone_half_angle_deg")}
    with atomic_output_dir(out, "phantom", inputs=inputs) as tmp:
        summary.update(export_phantom(phantom, tmp, voxel=voxel, mri_seed=mri_seed, with_mri=with_mri))
        (tmp / "build.json").write_text(dumps_json(summary))
    return summary
