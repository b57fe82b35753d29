"""``foundation``: seconds and peak memory of building a phantom, synthesising its MRI, segmenting
it and scoring the surface, at the thesis' MRI resolution (``--quick``: 0.6 x 0.6 x 1.0 mm).

Each stage runs in its own process so its peak resident memory is its own.

    lpguide bench --only foundation [--quick]
"""

from __future__ import annotations

import json
import sys
import tempfile
import textwrap

from experiments.bench.core import Context, Row, run_measured

PHANTOM = "kyoto-lp2a"
VOXEL = {True: "0.6,0.6,1.0", False: "0.293,0.293,1.0"}  # quick, full
STAGES = {"phantom": "phantom build", "mri": "MRI synthesis + DICOM write",
          "segment": "segmentation (read, threshold, islands, marching cubes, STL, PCD)",
          "score": "surface distances against the true bone"}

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


def bench_foundation(ctx: Context) -> tuple[list[Row], dict]:
    """Each stage in its own process: seconds and peak resident memory."""
    from lpguide.errors import LpguideError

    voxel = VOXEL[ctx.quick]
    results = {"phantom": PHANTOM, "voxel_mm": voxel}
    with tempfile.TemporaryDirectory() as work:
        for stage in STAGES:
            # started from a small trampoline: its peak memory is its own (run_measured)
            res = run_measured([sys.executable, "-c", STAGE, stage, PHANTOM, work, voxel])
            if res["returncode"] != 0:
                raise LpguideError(f"benchmark foundation: stage {stage} failed: "
                                   f"{res['stderr'].strip().splitlines()[-1:] or res['returncode']}")
            results[stage] = json.loads(res["stdout"].strip().splitlines()[-1])
    rows = []
    for stage, label in STAGES.items():
        r = results[stage]
        rows += [Row("foundation", f"{label}: time", r["seconds"], "s"),
                 Row("foundation", f"{label}: peak memory", r["peak_rss_mib"], "MiB")]
    rows.append(Row("foundation", "segmented surface vs true bone, mean distance",
                    results["score"]["assd_mm"], "mm"))
    return rows, results
