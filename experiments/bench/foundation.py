"""``foundation``: seconds and peak memory of building a phantom, synthesising its MRI, segmenting
it and scoring the surface, at the thesis' MRI resolution (``--quick``: 0.6 x 0.6 x 1.0 mm).

Each stage runs in its own process so its peak resident memory is its own. The MRI is made twice:
``ideal`` (bone bright to its surface, the twin's default) and ``t1`` (``mri.appearance: t1``:
bright marrow in a dark cortical shell); each is segmented with its measured contrast, and the T1
one also with the bright-bone iso-surface (the baseline: what a threshold finds, the marrow).
``--pictures`` draws ``docs/mri_appearance.jpg``: an axial and a sagittal slice of each, with the
true bone (green) and the segmentations' outlines (red: measured contrast; yellow: bright
iso-surface).

    lpguide bench --only foundation [--quick] [--pictures]
"""

from __future__ import annotations

import json
import sys
import tempfile
import textwrap
from pathlib import Path

from experiments.bench.core import ROOT, Context, Row, run_measured

PHANTOM = "kyoto-lp2a"
VOXEL = {True: "0.6,0.6,1.0", False: "0.293,0.293,1.0"}  # quick, full
STAGES = {"phantom": "phantom build", "mri": "MRI synthesis + DICOM write",
          "segment": "segmentation (read, threshold, islands, marching cubes, STL, PCD)",
          "score": "surface distances against the true bone"}
#: (stage, MRI appearance, the segmentation's contrast) of each step; "-" = not used
STEPS = [("phantom", "-", "-"), ("mri", "ideal", "-"), ("segment", "ideal", "auto"),
         ("score", "ideal", "auto"), ("mri", "t1", "-"), ("segment", "t1", "auto"),
         ("score", "t1", "auto"), ("segment", "t1", "bright"), ("score", "t1", "bright")]

STAGE = textwrap.dedent("""
    import json, resource, sys, time
    from pathlib import Path
    stage, name, work, voxel = sys.argv[1], sys.argv[2], Path(sys.argv[3]), tuple(map(float, sys.argv[4].split(",")))
    appearance, contrast = sys.argv[5], sys.argv[6]
    mri, seg = work / f"mri-{appearance}", work / f"seg-{appearance}-{contrast}"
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
        series = synthesize_mri(p, mri, spacing=voxel, seed=0, progress=False, appearance=appearance)
        info["slices"] = len(list(series.glob("*.dcm")))
    elif stage == "segment":
        from lpguide.mri.segment import segment_dicom_to_files
        r = segment_dicom_to_files(mri / "dicom", seg, progress=False, contrast=contrast)
        info.update({"threshold": r["threshold"], "contrast": r["contrast"]})
    elif stage == "score":
        import trimesh
        from lpguide.geometry.surface_distance import surface_distances
        d = surface_distances(trimesh.load(seg / "bone.stl", force="mesh"),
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
    results: dict = {"phantom": PHANTOM, "voxel_mm": voxel}
    with tempfile.TemporaryDirectory() as work:
        for stage, appearance, contrast in STEPS:
            # started from a small trampoline: its peak memory is its own (run_measured)
            # with lpguide.cache off: each stage computes (``run`` times the cache)
            res = run_measured([sys.executable, "-c", STAGE, stage, PHANTOM, work, voxel, appearance,
                                contrast], env={"LPGUIDE_CACHE_MAX_GB": "0"})
            if res["returncode"] != 0:
                raise LpguideError(f"benchmark foundation: stage {stage} ({appearance}, {contrast}) "
                                   f"failed: {res['stderr'].strip().splitlines()[-1:] or res['returncode']}")
            results[_key(stage, appearance, contrast)] = json.loads(res["stdout"].strip().splitlines()[-1])
        if ctx.pictures:
            _picture(Path(work), ROOT / "docs" / "mri_appearance.jpg")
    rows = []
    for stage, appearance, contrast in STEPS[:4]:  # the twin's default MRI
        r = results[_key(stage, appearance, contrast)]
        label = STAGES[stage]
        rows += [Row("foundation", f"{label}: time", r["seconds"], "s"),
                 Row("foundation", f"{label}: peak memory", r["peak_rss_mib"], "MiB")]
    ideal = results[_key("score", "ideal", "auto")]
    rows.append(Row("foundation", "segmented surface vs true bone, mean distance", ideal["assd_mm"], "mm"))
    t1, naive = results[_key("score", "t1", "auto")], results[_key("score", "t1", "bright")]
    seg_t1 = results[_key("segment", "t1", "auto")]
    rows += [Row("foundation", f"T1 MRI: segmented ({seg_t1['contrast']}) vs true bone, mean distance",
                 t1["assd_mm"], "mm", "bright iso-surface", naive["assd_mm"], ratio=False),
             Row("foundation", f"T1 MRI: segmented ({seg_t1['contrast']}) vs true bone, p95",
                 t1["p95_mm"], "mm", "bright iso-surface", naive["p95_mm"], ratio=False),
             Row("foundation", "T1 MRI: synthesis time", results[_key("mri", "t1", "-")]["seconds"], "s",
                 "ideal", results[_key("mri", "ideal", "-")]["seconds"]),
             Row("foundation", "T1 MRI: segmentation time", seg_t1["seconds"], "s",
                 "ideal", results[_key("segment", "ideal", "auto")]["seconds"])]
    return rows, results


def _key(stage: str, appearance: str, contrast: str) -> str:
    return "-".join(x for x in (stage, appearance, contrast) if x != "-")


def _picture(work: Path, out: Path) -> None:
    """An axial slice (through L3's spinous process) and a sagittal one (the midline) of each
    MRI, with the true bone's outline and the segmentations' (see the module doc)."""
    import cv2
    import numpy as np
    import trimesh

    from lpguide.io_utils import atomic_write
    from lpguide.mri.dicom_io import read_dicom_series

    truth = trimesh.load(work / "phantom" / "bone.stl", force="mesh")
    lm = json.loads((work / "phantom" / "landmarks.json").read_text())
    tip = np.asarray(lm["spinous_tips"]["L3"], float)
    outlines = {"ideal": [("seg-ideal-auto", (0, 0, 255))],
                "t1": [("seg-t1-bright", (0, 230, 255)), ("seg-t1-auto", (0, 0, 255))]}
    tiles = []
    for appearance, segs in outlines.items():
        vol = read_dicom_series(work / f"mri-{appearance}" / "dicom", progress=False)
        a = np.asarray(vol.array, np.float32)
        hi = float(np.percentile(a, 99.5))
        meshes = [(truth, (0, 200, 0))] + [(trimesh.load(work / s / "bone.stl", force="mesh"), c) for s, c in segs]
        row = []
        for axis in ("axial", "sagittal"):
            row.append(_slice_picture(vol, a, hi, tip, axis, meshes))
        tile = np.hstack(row)
        labels = {"ideal": ["ideal MRI (the default): green true bone, red segmented (bright)"],
                  "t1": ["T1 MRI (mri.appearance: t1): green true bone,",
                         "red segmented (cortex: its outer boundary), yellow the bright iso-surface (marrow)"]}
        for i, text in enumerate(labels[appearance]):
            cv2.putText(tile, text, (8, 22 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                        cv2.LINE_AA)
        tiles.append(tile)
    w = max(t.shape[1] for t in tiles)
    img = np.vstack([np.pad(t, ((0, 0), (0, w - t.shape[1]), (0, 0))) for t in tiles])
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    atomic_write(out, buf.tobytes())


def _slice_picture(vol, a, hi, tip, axis, meshes, half_mm=(45.0, 35.0), px_mm=0.15):
    """One slice of the volume through ``tip`` (axial: constant k; sagittal: constant x), resampled
    to ``px_mm`` pixels over +-``half_mm``, with each mesh's outline in the slice plane."""
    import cv2
    import numpy as np
    import trimesh
    from scipy.ndimage import map_coordinates

    if axis == "axial":  # across: mri x (left-right) and y (posterior up)
        u, v = np.array([1.0, 0, 0]), np.array([0, -1.0, 0])
    else:  # along the spine: mri z (cranial to the left) and y
        u, v = np.array([0, 0, -1.0]), np.array([0, -1.0, 0])
    n = np.cross(u, v)
    centre = tip + np.array([0.0, -half_mm[1] * 0.6, 0.0])
    nu, nv = int(2 * half_mm[0] / px_mm), int(2 * half_mm[1] / px_mm)
    su = (np.arange(nu) - nu / 2) * px_mm
    sv = (np.arange(nv) - nv / 2) * px_mm
    P = centre + su[None, :, None] * u + sv[:, None, None] * v  # (nv, nu, 3)
    ijk = vol.mri_to_voxel(P.reshape(-1, 3))
    g = map_coordinates(a, [ijk[:, 2], ijk[:, 1], ijk[:, 0]], order=1, cval=0.0).reshape(nv, nu)
    img = cv2.cvtColor(np.clip(g / hi * 255, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    for mesh, colour in meshes:
        lines = trimesh.intersections.mesh_plane(mesh, n, centre)
        for p0, p1 in lines:
            q = [(int(round(((p - centre) @ u) / px_mm + nu / 2)), int(round(((p - centre) @ v) / px_mm + nv / 2)))
                 for p in (p0, p1)]
            cv2.line(img, q[0], q[1], colour, 1, cv2.LINE_AA)
    return img
