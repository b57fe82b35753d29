"""``lpguide demo``: what exists, end to end, measured against the truth.

Until the ultrasound pipeline lands, the demo runs the MRI ground-truth path: build the default
phantom, write its synthetic MRI as DICOM, segment bone back out of the DICOM like the pipeline
does, and score the segmented surface against the phantom's true bone mesh.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

import trimesh

from lpguide.io_utils import atomic_output_dir


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_demo(out: Path, phantom_name: str = "kyoto-lp2a") -> int:
    """Run the demo into ``out``; prints a summary table and writes ``metrics.json``."""
    from lpguide.geometry.surface_distance import surface_distances
    from lpguide.mri.segment import segment_dicom_to_files
    from lpguide_cli.main import build_phantom_dir

    t0 = time.perf_counter()
    with atomic_output_dir(out) as tmp:
        build = build_phantom_dir(phantom_name, tmp / "phantom")
        t1 = time.perf_counter()
        print("segmenting bone from the DICOM series ...", file=sys.stderr, flush=True)
        seg = segment_dicom_to_files(tmp / "phantom" / "mri", tmp / "segmentation", progress=True)
        t_seg = time.perf_counter() - t1
        truth = trimesh.load(tmp / "phantom" / "bone.stl", force="mesh")
        est = trimesh.load(tmp / "segmentation" / "bone.stl", force="mesh")
        dist = surface_distances(est, truth)
        cones = build.get("target_cone_half_angle_deg") or {}
        metrics = {
            "phantom": build["phantom"],
            "surface_assd_mm": round(dist["assd_mm"], 4),
            "surface_p95_mm": round(dist["p95_mm"], 4),
            "surface_hausdorff_mm": round(dist["hausdorff_mm"], 4),
            "bone_threshold": seg["threshold"],
            "n_interspinous_targets": len(cones),
            "target_cone_half_angle_deg": cones,
            "phantom_build_s": build["build_s"],
            "mri_write_s": build.get("mri_s"),
            "segment_s": round(t_seg, 2),
            "total_s": round(time.perf_counter() - t0, 2),
            "peak_rss_mb": round(peak_rss_mb(), 1),
        }
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    rows = [
        ("phantom", metrics["phantom"], ""),
        ("segmented vs true bone: mean surface distance", f"{metrics['surface_assd_mm']:.3f}", "mm"),
        ("segmented vs true bone: 95th percentile", f"{metrics['surface_p95_mm']:.3f}", "mm"),
        ("segmented vs true bone: Hausdorff", f"{metrics['surface_hausdorff_mm']:.3f}", "mm"),
        ("interspinous targets with a bone-free cone", f"{sum(v > 0 for v in cones.values())}/{len(cones)}", ""),
        ("phantom build / MRI write / segmentation", f"{metrics['phantom_build_s']} / {metrics['mri_write_s']} / {metrics['segment_s']}", "s"),
        ("peak memory", f"{metrics['peak_rss_mb']:.0f}", "MiB"),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"\nlpguide demo ({out})")
    for name, val, unit in rows:
        print(f"  {name:<{w}}  {val:>14} {unit}")
    print(f"  metrics: {out / 'metrics.json'}")
    return 0
