"""Peak memory of ``lpguide process`` against the number of dynamic frames (it must not grow).

Simulates the default scenario with N dynamic frames for each N (default 100 and 1000; the
datasets are kept in ``--work`` and reused), then runs ``lpguide process`` on each in its own
process and reads that process's peak resident memory (``wait4`` rusage). The per-frame
outputs (overlays, drawn masks) are streamed to disk as they are made, so the peak is set by the
MRI segmentation and the meshes, not by the session's length. Prints a table and writes
``benchmarks/results/process_memory.json`` (or ``--out``). Reported, never asserted.

    .venv/bin/python benchmarks/process_memory.py [--frames 100,1000] [--work /tmp/lpguide-mem]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import yaml

from lpguide.io_utils import atomic_write

ROOT = Path(__file__).resolve().parents[1]


def simulate(n: int, work: Path, voxel: list[float]) -> Path:
    ds = work / f"ds-{n}"
    if (ds / "poses.csv").is_file():
        return ds
    scen = work / f"scenario-{n}.yaml"
    scen.write_text(yaml.safe_dump({"protocol": {"dynamic_frames": n}, "mri": {"voxel_mm": voxel}}))
    subprocess.run([sys.executable, "-m", "lpguide_cli.main", "simulate", str(scen), "--out", str(ds)],
                   check=True, stdout=subprocess.DEVNULL)
    return ds


def process_peak(ds: Path, out: Path) -> dict:
    """Wall time and peak RSS of ``lpguide process`` as its own process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "lpguide_cli.main", "process", str(ds), "--mri",
                             str(ds / "phantom"), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"process failed on {ds}: {proc.stderr.read().decode()[-500:]}")
    return {"peak_rss_mib": round(usage.ru_maxrss / 1024, 1), "wall_s": round(wall, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="100,1000", help="dynamic frame counts, comma separated")
    ap.add_argument("--voxel", default="0.293,0.293,1.0", help="MRI voxel size, mm")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lpguide-process-memory"))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "process_memory.json")
    args = ap.parse_args()
    counts = [int(x) for x in args.frames.split(",")]
    voxel = [float(x) for x in args.voxel.split(",")]
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in counts:
        print(f"simulating {n} dynamic frames ...", file=sys.stderr, flush=True)
        ds = simulate(n, args.work, voxel)
        print(f"processing {n} dynamic frames ...", file=sys.stderr, flush=True)
        res = process_peak(ds, args.work / f"res-{n}")
        rows.append({"dynamic_frames": n, **res})
    base = rows[0]["peak_rss_mib"]
    print(f"{'dynamic frames':>15} {'peak RSS MiB':>13} {'vs first':>9} {'wall s':>7}")
    for r in rows:
        r["ratio_to_first"] = round(r["peak_rss_mib"] / base, 3)
        print(f"{r['dynamic_frames']:>15} {r['peak_rss_mib']:>13.1f} {r['ratio_to_first']:>8.3f}x "
              f"{r['wall_s']:>7.1f}")
    doc = {"benchmark": "process peak memory vs dynamic frames", "voxel_mm": voxel, "rows": rows,
           "python": platform.python_version(), "machine": platform.platform(),
           "cpus": os.cpu_count(), "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, json.dumps(doc, indent=2) + "\n")
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
