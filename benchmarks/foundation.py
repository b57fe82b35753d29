"""Seconds and peak memory of building and segmenting a phantom at full MRI resolution.

Each stage runs in its own process so its peak resident memory is its own. Prints a table and
writes ``benchmarks/results/foundation.json`` (or ``--out``). Timings are reported, never asserted.

    .venv/bin/python benchmarks/foundation.py [--phantom kyoto-lp2a] [--voxel 0.293,0.293,1.0]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

from lpguide.io_utils import atomic_write

STAGE = textwrap.dedent("""
    import json, resource, sys, time
    from pathlib import Path
    stage, name, work, voxel = sys.argv[1], sys.argv[2], Path(sys.argv[3]), tuple(map(float, sys.argv[4].split(",")))
    t0 = time.perf_counter()
    info = {}
    if stage == "phantom":
        from sim.phantom.library import build_phantom
        p = build_phantom(name)
        p.save(work / "phantom")
        info["faces"] = int(len(p.bone_mesh().faces))
    elif stage == "mri":
        from sim.phantom.library import build_phantom
        from sim.mri import synthesize_mri
        p = build_phantom(name)
        t0 = time.perf_counter()  # the phantom build is timed by its own stage
        series = synthesize_mri(p, work / "mri", spacing=voxel, seed=0, progress=False)
        info["slices"] = len(list(series.glob("*.dcm")))
    elif stage == "segment":
        from lpguide.mri.segment import segment_dicom_to_files
        r = segment_dicom_to_files(work / "mri" / "dicom", work / "seg", progress=False)
        info["threshold"] = r["threshold"]
    elif stage == "score":
        import trimesh
        from lpguide.geometry.surface_distance import surface_distances
        d = surface_distances(trimesh.load(work / "seg" / "bone.stl", force="mesh"),
                              trimesh.load(work / "phantom" / "bone.stl", force="mesh"))
        info.update({k: round(v, 4) for k, v in d.items()})
    info["seconds"] = round(time.perf_counter() - t0, 2)
    info["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(info))
""")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantom", default="kyoto-lp2a")
    ap.add_argument("--voxel", default="0.293,0.293,1.0")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "foundation.json")
    args = ap.parse_args()
    results = {"phantom": args.phantom, "voxel_mm": args.voxel, "python": platform.python_version(),
               "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores"}
    with tempfile.TemporaryDirectory() as work:
        for stage in ["phantom", "mri", "segment", "score"]:
            res = subprocess.run([sys.executable, "-c", STAGE, stage, args.phantom, work, args.voxel],
                                 capture_output=True, text=True)
            if res.returncode != 0:
                print(f"benchmark: stage {stage} failed:\n{res.stderr[-2000:]}", file=sys.stderr)
                return 1
            results[stage] = json.loads(res.stdout.strip().splitlines()[-1])
    print(f"{'stage':10s} {'seconds':>9s} {'peak MiB':>9s}  notes")
    for stage in ["phantom", "mri", "segment", "score"]:
        r = dict(results[stage])
        s, m = r.pop("seconds"), r.pop("peak_rss_mib")
        print(f"{stage:10s} {s:9.2f} {m:9.1f}  {', '.join(f'{k}={v}' for k, v in r.items())}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, json.dumps(results, indent=2) + "\n")
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
