"""What a rough bone surface does to the twin made like the real spine phantom: the statistics at
the bone against ``SpinePhantomFreehand``'s, and the ``dp`` detector's scores against the truth.

    .venv/bin/python -m experiments.bone_relief [--seeds 1,2,3] [--frames 40] [--out FILE.json]

The twin is ``edges-real``'s column "matched to SpinePhantomFreehand": the ``spine-phantom-fit``
appearance on the anatomy it was fitted on (:func:`sim.ultrasound.appearance.appearance_anatomy`),
transverse frames, gain 60. For each setting of the relief (:data:`VARIANTS`, the
``bone_roughness_mm`` / ``bone_echo_variation_db`` / ``bone_diffuse_fraction`` settings of
:class:`sim.ultrasound.UltrasoundParams`): the realism statistics at the bone
(:mod:`sim.ultrasound.realism`) on the appearance fit's own frames (L2 and L3, three offsets,
seed 0), and ``dp``'s error, recall and precision on ``--frames`` frames of each seed
(:func:`experiments.bench.edges.make_frames`, as ``edges-real``'s matched column makes them),
scored as ``lpguide bench --only edges-real`` scores them. Prints a markdown table; ``--out`` also writes every number as JSON. Needs the shared
data (the real recording).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

#: the rough surface off: the mesh's own smooth surface, as the ideal twin
SMOOTH = {"bone_roughness_mm": 0.0, "bone_echo_variation_db": 0.0, "bone_diffuse_fraction": 0.0}
#: setting name -> UltrasoundParams overrides on top of the appearance (which sets the rough
#: surface as its fit found it; every other row sets all three settings itself)
VARIANTS: dict[str, dict[str, float]] = {
    "the appearance as fitted": {},
    "no relief (a smooth surface)": SMOOTH,
    "relief 0.2 mm": {**SMOOTH, "bone_roughness_mm": 0.2},
    "relief 0.2 mm, variation 6 dB": {**SMOOTH, "bone_roughness_mm": 0.2, "bone_echo_variation_db": 6.0},
    "relief 0.4 mm, variation 6 dB, diffuse 0.2": {"bone_roughness_mm": 0.4, "bone_echo_variation_db": 6.0,
                                                   "bone_diffuse_fraction": 0.2},
    "variation 6 dB, diffuse 0.2": {**SMOOTH, "bone_echo_variation_db": 6.0, "bone_diffuse_fraction": 0.2},
}
APPEARANCE = "spine-phantom-fit"
RECORDING = "SpinePhantomFreehand"
STATS = ("bone_echo_fwhm_mm", "surface_gray_p50", "surface_to_tissue_db")


def measure(seeds: list[int], n_frames: int) -> dict:
    """Every variant's statistics and detector scores, and the real recording's statistics."""
    from experiments.bench import realism as R
    from experiments.bench.edges import make_frames
    from experiments.bench.edges_real import detect, scores
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator
    from sim.ultrasound.appearance import appearance_anatomy, appearance_overrides

    ph = R.twin_phantom(False, appearance_anatomy(APPEARANCE))
    app = appearance_overrides(APPEARANCE)
    real = R.real_recording(RECORDING).statistics()
    out: dict = {"real": {k: real[k] for k in STATS}, "variants": {}}
    for name, ov in VARIANTS.items():
        sim = UltrasoundSimulator(ph, UltrasoundParams(seed=0, **{**app, **ov}))
        fr = [sim.simulate(T) for T in R.twin_poses(ph, levels=("L2", "L3"), orientations=("horizontal",))]
        st = R.Recording("twin", [f.bmode for f in fr], sim.params.pixel_spacing_mm,
                         sim.params.dynamic_range_db, [f.bone_surface_px for f in fr]).statistics()
        per_seed = []
        for seed in seeds:
            frames, _ = make_frames(n_frames, seed, False, APPEARANCE, gains=(60,), orientations=("horizontal",),
                                    overrides=ov)
            true = np.stack([f.bone_surface_px for f in frames])
            sp = frames[0].pixel_spacing_mm
            sc = scores(detect([f.bmode for f in frames], sp, "dp"), true, sp)
            per_seed.append({k: sc[k] for k in ("edge_error_mm_mean", "edge_recall", "edge_precision")})
        out["variants"][name] = {"overrides": ov, "statistics": {k: st[k] for k in STATS}, "dp": per_seed}
        print(f"  {name}: done", file=sys.stderr, flush=True)
    return out


def markdown(res: dict, seeds: list[int]) -> str:
    head = ("| twin | bone echo FWHM (mm) | gray at the surface | surface over tissue (dB) | "
            f"`dp` error (mm), seeds {' / '.join(map(str, seeds))} | `dp` recall / precision (mean) |")
    lines = [head, "|---|---|---|---|---|---|"]
    r = res["real"]
    lines.append(f"| real {RECORDING} | {r['bone_echo_fwhm_mm']:.2f} | {r['surface_gray_p50']:.0f} | "
                 f"{r['surface_to_tissue_db']:.1f} | - | - |")
    for name, v in res["variants"].items():
        s, d = v["statistics"], v["dp"]
        err = " / ".join(f"{x['edge_error_mm_mean']:.2f}" for x in d)
        rec = np.mean([x["edge_recall"] for x in d])
        prec = np.mean([x["edge_precision"] for x in d])
        lines.append(f"| {name} | {s['bone_echo_fwhm_mm']:.2f} | {s['surface_gray_p50']:.0f} | "
                     f"{s['surface_to_tissue_db']:.1f} | {err} | {rec:.2f} / {prec:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bone_relief", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1,2,3", help="twin seeds of the detector frames (default 1,2,3)")
    ap.add_argument("--frames", type=int, default=40, help="detector frames per seed (default 40)")
    ap.add_argument("--out", default=None, help="also write the numbers to this JSON file")
    a = ap.parse_args(argv)
    try:
        seeds = [int(x) for x in a.seeds.split(",") if x.strip()]
    except ValueError:
        seeds = []
    if not seeds or any(s < 0 for s in seeds):
        print(f"error: --seeds {a.seeds!r}: give non-negative whole numbers, e.g. 1,2,3", file=sys.stderr)
        return 2
    if not 1 <= a.frames <= 1000:
        print(f"error: --frames {a.frames}: give 1 to 1000", file=sys.stderr)
        return 2
    from lpguide.errors import LpguideError

    try:
        res = measure(seeds, a.frames)
    except LpguideError as err:  # e.g. the shared data not found
        print(f"error: {err}", file=sys.stderr)
        return getattr(err, "exit_code", 1)
    if a.out:
        from lpguide.io_utils import atomic_write

        atomic_write(a.out, json.dumps(res, indent=1))
    print(markdown(res, seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
