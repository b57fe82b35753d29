"""Fit the twin's appearance to the real PLUS recordings, and write it as a named appearance.

    .venv/bin/python -m experiments.fit_appearance [--name plus-fit] [--evaluations 150] [--quick]
        [--recordings NAME,...] [--start APPEARANCE] [--set KEY=V,...] [--fit KEY,...] [--skin-depth MM]
        [--orientations horizontal,vertical] [--starts N] [--dome]

The twin's frames (kyoto-lp2a, :func:`experiments.bench.realism.twin_poses` over L2 and L3: 12
frames, seed 0, the scenario defaults otherwise; ``--skin-depth`` puts the spinous tips at the
depth of the recording's own, ``--orientations`` keeps the probe orientations it holds; or, with
``--dome``, 12 frames across one rounded bone, :mod:`sim.phantom.dome`) are measured on the common grid like the real recordings (:mod:`sim.ultrasound.realism`; the
surface statistics at the truth's bone surface and at the annotation's), and :func:`sim.ultrasound.appearance.fit_appearance`
moves the appearance settings (:data:`~sim.ultrasound.appearance.FITTED`) until the statistics
lie in the real range. The result goes to ``sim/ultrasound/appearances/NAME.json`` with its
provenance (written whole or not at all); a scenario uses it by ``ultrasound.appearance: NAME``,
and ``lpguide bench --only realism`` shows it beside the ideal twin over all four levels.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from datetime import datetime, timezone

from lpguide.io_utils import atomic_write
from lpguide.paths import REPO_ROOT


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.fit_appearance", description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", default="plus-fit", help="the appearance's name (default plus-fit)")
    ap.add_argument("--evaluations", type=int, default=150, help="most loss evaluations (default 150)")
    ap.add_argument("--quick", action="store_true", help="a 1 mm phantom mesh (a faster, rougher fit)")
    ap.add_argument("--recordings", default=None, metavar="NAME,...",
                    help="fit to these real recordings only (default: every one of "
                         "experiments.bench.realism.REAL_RECORDINGS)")
    ap.add_argument("--start", default="ideal", help="the appearance the search starts from (default ideal)")
    ap.add_argument("--fit", default=None, metavar="KEY,...",
                    help="the settings to fit (default every one of sim.ultrasound.appearance.FITTED; "
                         "the others stay at --start's)")
    ap.add_argument("--skin-depth", type=float, default=None, metavar="MM",
                    help="the twin's skin-to-spinous-tip depth, mm (default the phantom's, 20); "
                         "recorded in the file as the appearance's anatomy")
    ap.add_argument("--dome", action="store_true",
                    help="fit on 12 frames of one rounded bone under tissue instead of the spine "
                         "(sim.phantom.dome: the anatomy of BoneUltrasound_L14, transverse); --skin-depth "
                         "then only names the spine's anatomy the benches measure the appearance on")
    ap.add_argument("--orientations", default="horizontal,vertical", metavar="O,...",
                    help="probe orientations of the twin frames: horizontal (transverse), vertical (sagittal)")
    ap.add_argument("--set", default=None, metavar="KEY=V,...",
                    help="start values that replace --start's (e.g. a point found by hand)")
    ap.add_argument("--starts", type=int, default=0, metavar="N",
                    help="first evaluate N seeded random points in the bounds and search from the best "
                         "(default 0: from --start only); they count in --evaluations")
    a = ap.parse_args(argv)
    problem = _check(a)
    if problem:
        print(f"fit_appearance: {problem}", file=sys.stderr)
        return 2

    from experiments.bench.realism import (
        REAL_RECORDINGS,
        Recording,
        real_statistics,
        twin_phantom,
        twin_poses,
    )
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator
    from sim.ultrasound.appearance import (
        APPEARANCE_DIR,
        BOUNDS,
        appearance_overrides,
        fit_appearance,
    )
    from sim.ultrasound.realism import GRID_MM, TOP_MM

    t0 = time.time()
    keys = _items(a.fit) or tuple(BOUNDS)
    orientations = _items(a.orientations)
    start_values = {k.strip(): float(v) for k, _, v in (i.partition("=") for i in _items(a.set))}
    _, real = real_statistics()
    if a.recordings:
        real = {r: real[r] for r in _items(a.recordings)}
    anatomy = {"tissue": {"skin_depth_mm": a.skin_depth}} if a.skin_depth is not None else {}
    if a.dome:
        from experiments.bench.edges import dome_poses
        from sim.phantom.dome import dome_phantom

        phantom = dome_phantom()
        poses, _ = dome_poses(phantom, 12, 0)
    else:
        phantom = twin_phantom(a.quick, anatomy)
        poses = twin_poses(phantom, levels=("L2", "L3"), orientations=orientations)

    def statistics_of(params: UltrasoundParams) -> dict:
        sim = UltrasoundSimulator(phantom, params)
        # each frame its own electronic-noise realisation, as in a recorded sequence: the speckle
        # statistics of frames that share one differ by up to a fifth between realisations
        frames = [sim.simulate(T, frame_index=i) for i, T in enumerate(poses)]
        return Recording("twin", [f.bmode for f in frames], params.pixel_spacing_mm, params.dynamic_range_db,
                         [f.bone_surface_px for f in frames]).statistics()

    base = UltrasoundParams(seed=0, **(appearance_overrides(a.start) | start_values))
    fit = fit_appearance(statistics_of, base, real, max_evaluations=a.evaluations, keys=keys,
                         starts=a.starts)
    commit = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip() or None
    doc = {
        "name": a.name,
        "params": fit.params,
        "bounds": BOUNDS,
        "fitted_to": {n: f"plus-spine-us/{f}" for n, (f, _) in REAL_RECORDINGS.items() if n in real},
        "started_from": a.start, "start_values": start_values, "fitted": list(keys), "anatomy": anatomy,
        "grid_mm": GRID_MM, "top_mm": TOP_MM,
        "twin_frames": ("bone-dome (sim.phantom.dome: one rounded bone, radius 18 mm, its top 22 mm "
                        "under the skin), transverse, 12 seeded offsets, seed 0") if a.dome else
                       (f"kyoto-lp2a{' (1 mm mesh)' if a.quick else ''}"
                        f"{f', skin {a.skin_depth:g} mm' if a.skin_depth is not None else ''}, L2 and L3, "
                        f"{' and '.join({'horizontal': 'transverse', 'vertical': 'sagittal'}[o] for o in orientations)}, "
                        "3 offsets each, seed 0"),
        "loss_before": fit.loss_before, "loss_after": fit.loss_after, "evaluations": fit.evaluations,
        "statistics_real": real, "statistics_before": fit.stats_before, "statistics_after": fit.stats_after,
        "command": "python -m experiments.fit_appearance " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": commit, "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    APPEARANCE_DIR.mkdir(exist_ok=True)
    path = APPEARANCE_DIR / f"{a.name}.json"
    atomic_write(path, json.dumps(doc, indent=2) + "\n")
    print(f"{a.name}: loss {fit.loss_before:.3f} -> {fit.loss_after:.3f} in {fit.evaluations} evaluations "
          f"({time.time() - t0:.0f} s)")
    for k, v in fit.params.items():
        print(f"  {k} = {v}")
    print(f"written {path}")
    return 0


def _items(text: str | None) -> tuple[str, ...]:
    return tuple(x.strip() for x in (text or "").split(",") if x.strip())


def _check(a) -> str | None:
    """What is wrong with the arguments (one line), or None; checked before any work."""
    from experiments.bench.realism import REAL_RECORDINGS
    from sim.ultrasound.appearance import BOUNDS, appearance_names

    if not a.name.replace("-", "").replace("_", "").isalnum() or a.name == "ideal":
        return f"--name {a.name!r}: use letters, digits, - and _ (not 'ideal')"
    if a.evaluations < 1 or a.starts < 0:
        return f"--evaluations {a.evaluations} / --starts {a.starts}: use at least 1 evaluation and 0 starts"
    if a.recordings is not None:
        wanted = _items(a.recordings)
        unknown = [r for r in wanted if r not in REAL_RECORDINGS]
        if unknown or not wanted:
            return (f"--recordings: unknown {', '.join(unknown) or '(none given)'} "
                    f"(known: {', '.join(REAL_RECORDINGS)})")
    if a.fit is not None and (not _items(a.fit) or any(k not in BOUNDS for k in _items(a.fit))):
        return f"--fit {a.fit!r}: not appearance settings (known: {', '.join(BOUNDS)})"
    if not _items(a.orientations) or any(o not in ("horizontal", "vertical") for o in _items(a.orientations)):
        return f"--orientations {a.orientations!r}: use horizontal and/or vertical"
    if a.skin_depth is not None and not 3.0 <= a.skin_depth <= 120.0:
        return f"--skin-depth {a.skin_depth}: out of range 3-120 mm"
    if a.start not in appearance_names():
        return f"--start {a.start!r}: unknown (known: {', '.join(appearance_names())})"
    for item in _items(a.set):
        k, _, v = item.partition("=")
        try:
            float(v)
        except ValueError:
            k = None
        if k is None or k.strip() not in BOUNDS:
            return f"--set {item!r}: use KEY=NUMBER with KEY one of {', '.join(BOUNDS)}"
    return None


if __name__ == "__main__":
    sys.exit(main())
