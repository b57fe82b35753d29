"""Write a phantom with its synthetic MRI into a folder (what ``lpguide phantom build`` produces)."""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

from lpguide.paths import cache_dir
from sim.phantom.model import Phantom


def _link_or_copy_tree(src: Path, dst: Path) -> None:
    """Copy a folder of cached files, hard-linking them where the file system allows."""

    def link(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    shutil.copytree(src, dst, copy_function=link)


def export_phantom(phantom: Phantom, out_dir: Path, *, voxel=(0.293, 0.293, 1.0), mri_seed: int = 0,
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
        series = mri_series_cached(phantom, cache_dir() / "mri", spacing=tuple(voxel), seed=mri_seed,
                                   **(mri_params or {}))
        _link_or_copy_tree(series, out_dir / "mri")
        shutil.copy2(series.parent / "mri.json", out_dir / "mri.json")
        info["mri_s"] = round(time.perf_counter() - t1, 2)
    return info
