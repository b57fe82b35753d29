"""Peak memory of ``lpguide process`` against the number of dynamic frames (it must not grow).

Simulates the default scenario with N dynamic frames for each N (100 and 1000; ``--quick``: 20
and 60 with a 0.6 mm MRI; the datasets are kept in ``/tmp/lpguide-process-memory`` and reused),
then runs ``lpguide process`` on each in its own process and reads that process's peak resident
memory (``wait4`` rusage). The per-frame outputs (overlays, drawn masks) are streamed to disk as
they are made, so the peak is set by the MRI segmentation and the meshes, not by the session's
length. Reported, never asserted.

    lpguide bench --only memory [--quick]
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from experiments.bench.core import Context, Row, run_measured

WORK = Path("/tmp/lpguide-process-memory")
FRAMES = {True: (20, 60), False: (100, 1000)}  # quick, full
VOXEL = {True: [0.6, 0.6, 1.0], False: [0.293, 0.293, 1.0]}


def simulate(n: int, work: Path, voxel: list[float]) -> Path:
    ds = work / f"ds-{n}-{'-'.join(map(str, voxel))}"
    if (ds / "poses.csv").is_file():
        return ds
    scen = work / f"scenario-{n}-{'-'.join(map(str, voxel))}.yaml"
    scen.write_text(yaml.safe_dump({"protocol": {"dynamic_frames": n}, "mri": {"voxel_mm": voxel}}))
    subprocess.run([sys.executable, "-m", "lpguide_cli.main", "simulate", str(scen), "--out", str(ds)],
                   check=True, stdout=subprocess.DEVNULL)
    return ds


def process_peak(ds: Path, out: Path) -> dict:
    """Wall time and peak RSS of ``lpguide process`` as its own process."""
    r = run_measured([sys.executable, "-m", "lpguide_cli.main", "process", str(ds), "--mri",
                      str(ds / "phantom"), "--out", str(out)])
    if r["returncode"] != 0:
        from lpguide.errors import LpguideError

        raise LpguideError(f"benchmark memory: process failed on {ds}: "
                           f"{r['stderr'].strip().splitlines()[-1:]}")
    return {"peak_rss_mib": r["peak_rss_mib"], "wall_s": round(r["wall_s"], 1)}


def bench_memory(ctx: Context) -> tuple[list[Row], dict]:
    """Peak memory of ``process`` at a few and at many dynamic frames."""
    counts, voxel = FRAMES[ctx.quick], VOXEL[ctx.quick]
    WORK.mkdir(parents=True, exist_ok=True)
    runs = []
    for n in counts:
        ds = simulate(n, WORK, voxel)
        runs.append({"dynamic_frames": n, **process_peak(ds, WORK / f"res-{n}")})
    base = runs[0]
    rows = [Row("memory", f"process peak, {r['dynamic_frames']} dynamic frames", r["peak_rss_mib"], "MiB",
                f"{base['dynamic_frames']} dynamic frames", base["peak_rss_mib"]) for r in runs[1:]]
    rows.insert(0, Row("memory", f"process peak, {base['dynamic_frames']} dynamic frames",
                       base["peak_rss_mib"], "MiB"))
    return rows, {"voxel_mm": voxel, "runs": runs, "work": str(WORK)}
