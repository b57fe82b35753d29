"""Fit the twin's appearance to the real PLUS recordings, and write it as a named appearance.

    .venv/bin/python -m experiments.fit_appearance [--name plus-fit] [--evaluations 150] [--quick]

The twin's frames (kyoto-lp2a, :func:`experiments.bench.realism.twin_poses` over L2 and L3: 12
frames, seed 0, the scenario defaults otherwise) are measured on the common grid like the real
recordings (:mod:`sim.ultrasound.realism`), and :func:`sim.ultrasound.appearance.fit_appearance`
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
    a = ap.parse_args(argv)
    if not a.name.replace("-", "").replace("_", "").isalnum() or a.name == "ideal":
        print(f"fit_appearance: --name {a.name!r}: use letters, digits, - and _ (not 'ideal')", file=sys.stderr)
        return 2

    from experiments.bench.realism import REAL_RECORDINGS, real_statistics, twin_phantom, twin_poses
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator
    from sim.ultrasound.appearance import APPEARANCE_DIR, BOUNDS, fit_appearance
    from sim.ultrasound.realism import GRID_MM, TOP_MM, recording_statistics, to_grid

    t0 = time.time()
    _, real = real_statistics()
    if a.recordings:
        wanted = [r.strip() for r in a.recordings.split(",") if r.strip()]
        unknown = [r for r in wanted if r not in real]
        if unknown or not wanted:
            print(f"fit_appearance: --recordings: unknown {', '.join(unknown) or '(none given)'} "
                  f"(known: {', '.join(real)})", file=sys.stderr)
            return 2
        real = {r: real[r] for r in wanted}
    phantom = twin_phantom(a.quick)
    poses = twin_poses(phantom, levels=("L2", "L3"))

    def statistics_of(params: UltrasoundParams) -> dict:
        sim = UltrasoundSimulator(phantom, params)
        frames = [to_grid(sim.simulate(T).bmode, params.pixel_spacing_mm) for T in poses]
        return recording_statistics(frames, params.dynamic_range_db)

    from sim.ultrasound.appearance import appearance_names, appearance_overrides

    if a.start not in appearance_names():
        print(f"fit_appearance: --start {a.start!r}: unknown (known: {', '.join(appearance_names())})",
              file=sys.stderr)
        return 2
    base = UltrasoundParams(seed=0, **appearance_overrides(a.start))
    fit = fit_appearance(statistics_of, base, real, max_evaluations=a.evaluations)
    commit = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip() or None
    doc = {
        "name": a.name,
        "params": fit.params,
        "bounds": BOUNDS,
        "fitted_to": {n: f"plus-spine-us/{f}" for n, (f, _) in REAL_RECORDINGS.items() if n in real},
        "started_from": a.start,
        "grid_mm": GRID_MM, "top_mm": TOP_MM,
        "twin_frames": f"kyoto-lp2a{' (1 mm mesh)' if a.quick else ''}, L2 and L3, transverse and sagittal, "
                       "3 offsets each, seed 0",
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


if __name__ == "__main__":
    sys.exit(main())
