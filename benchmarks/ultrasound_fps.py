"""Frames per second of the B-mode simulator alone, one process, 256 lines x 1000 samples.

A probe sweeps over the phantom (horizontal, over L1..L5 with a lateral jitter) so that every
frame casts new rays. Prints frames/s and the split between the ray cast and the physics
stages, and writes ``benchmarks/results/ultrasound_fps.json`` (or ``--out``). Timings are
reported, never asserted.

    .venv/bin/python benchmarks/ultrasound_fps.py [--frames 200] [--phantom kyoto-lp2a] [--coarse]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from lpguide.io_utils import atomic_write


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--phantom", default="kyoto-lp2a")
    ap.add_argument("--coarse", action="store_true", help="1 mm phantom mesh (fast build)")
    ap.add_argument("--lines", type=int, default=256)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "ultrasound_fps.json"))
    args = ap.parse_args()

    from sim.phantom.library import build_phantom
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator, probe_pose_over

    overrides = {"mesh": {"voxel_mm": 1.0}} if args.coarse else None
    t0 = time.perf_counter()
    phantom = build_phantom(args.phantom, overrides=overrides)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim = UltrasoundSimulator(phantom, UltrasoundParams(lines=args.lines, samples=args.samples))
    t_init = time.perf_counter() - t0
    levels = [k for k in phantom.levels if k in phantom.landmarks.spinous_tips]
    poses = []
    rng = np.random.default_rng(0)
    for i in range(args.frames):
        T = probe_pose_over(phantom, levels[i % len(levels)], "horizontal" if i % 2 == 0 else "vertical")
        T[:3, 3] += T[:3, 0] * rng.uniform(-3, 3)
        poses.append(T)
    for T in poses[:5]:  # warm-up
        sim.simulate(T)
    stages: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    for i, T in enumerate(poses):
        f = sim.simulate(T, frame_index=i)
        for k, v in f.timings_s.items():
            stages.setdefault(k, []).append(v)
    wall = time.perf_counter() - t0
    fps = args.frames / wall
    ms = {k: 1000 * float(np.mean(v)) for k, v in stages.items()}
    print(f"phantom {args.phantom}{' (coarse)' if args.coarse else ''}: build {t_build:.1f} s, "
          f"simulator init {t_init:.2f} s")
    print(f"{args.lines} lines x {args.samples} samples: {fps:.1f} frames/s "
          f"({1000 * wall / args.frames:.1f} ms/frame over {args.frames} frames)")
    print(f"  ray cast {ms['raycast']:.1f} ms | physics {ms['physics']:.1f} ms | truth {ms['truth']:.1f} ms")
    for k in sorted(ms):
        if k.startswith("physics_"):
            print(f"    {k[8:]:<10} {ms[k]:6.2f} ms")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    out = {"frames_per_s": fps, "ms_per_frame": 1000 * wall / args.frames, "stages_ms": ms,
           "lines": args.lines, "samples": args.samples, "frames": args.frames,
           "phantom": args.phantom, "coarse": args.coarse, "cpu_count": os.cpu_count(),
           "load_average_1min": load, "python": platform.python_version(),
           "machine": platform.processor() or platform.machine()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write(Path(args.out), json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
