"""What the benchmarks share: the table's rows, the machine's description and the shared inputs."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from lpguide.paths import REPO_ROOT

ROOT = REPO_ROOT
DEFAULT_OUT = Path("benchmarks") / "results" / "bench.json"
PHANTOM = "kyoto-lp2a"
PHANTOM_OVERRIDES = {"mesh": {"voxel_mm": 1.0}}
SWEEP_LEVELS = ["L1", "L2", "L3", "L4", "L5", "L1/L2", "L2/L3", "L3/L4", "L4/L5"]

#: How many frames / repeats each benchmark uses: (quick, full).
SIZES = {
    "sim_frames": (20, 200),
    "sim_frames_per_line": (8, 40),
    "guidance_frames": (16, 60),
    "guidance_loop_frames": (3, 10),
    "guidance_recast_frames": (1, 3),
    "sweep_offsets": (1, 3),
    "registration_repeats": (1, 3),
    "nn_repeats": (1, 3),
    "robustness_trials": (20, 100),
    "edges_frames": (12, 40),
    "edges_loop_frames": (1, 3),
    "plus_every": (4, 1),
}


# --------------------------------------------------------------------------------------------------
# Results


@dataclass
class Row:
    """One line of the table: a measured value beside its baseline (same run, same input).

    ``speedup`` is how many times better the value is than the baseline: ``baseline / value``
    for times, ``value / baseline`` for rates (``higher_is_better``).
    """

    benchmark: str
    name: str
    value: float
    unit: str
    baseline: str | None = None
    baseline_value: float | None = None
    higher_is_better: bool = False
    n: int = 0
    ratio: bool = True  # False: the baseline is a reference to compare with, not to beat

    @property
    def speedup(self) -> float | None:
        if not self.ratio or self.baseline_value is None or not self.value or not self.baseline_value:
            return None
        r = self.value / self.baseline_value
        return r if self.higher_is_better else 1.0 / r

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["speedup"] = self.speedup
        return d


_TRAMPOLINE = """
import json, os, subprocess, sys
p = subprocess.Popen(sys.argv[2:])
_, status, ru = os.wait4(p.pid, 0)
with open(sys.argv[1], "w") as f:
    json.dump({"returncode": os.waitstatus_to_exitcode(status), "maxrss_kib": ru.ru_maxrss}, f)
"""


def run_measured(cmd: list[str], env: dict[str, str] | None = None) -> dict:
    """Run ``cmd`` and measure its own peak resident memory and wall time.

    Linux keeps a process's peak RSS across ``execve``, and a child forked from a large process
    (this runner, after other benchmarks) starts with the parent's, so ``cmd`` is started by a
    small Python trampoline, from which it forks. Returns ``returncode``, ``stdout``,
    ``stderr`` (text), ``peak_rss_mib`` and ``wall_s``. ``env``: variables set for ``cmd``
    (on top of this process's environment).
    """
    import tempfile

    with tempfile.NamedTemporaryFile("r", suffix=".json") as rep:
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", _TRAMPOLINE, rep.name, *cmd],
                             capture_output=True, text=True, env={**os.environ, **(env or {})})
        wall = time.perf_counter() - t0
        info = json.loads(open(rep.name).read() or "{}")
    return {"returncode": info.get("returncode", res.returncode), "stdout": res.stdout,
            "stderr": res.stderr, "peak_rss_mib": round(info.get("maxrss_kib", 0) / 1024, 1),
            "wall_s": round(wall, 2)}


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


def _pct(x: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


def format_table(rows: list[Row]) -> str:
    """The rows as a fixed-width text table."""

    def num(v: float | None) -> str:
        if v is None or not np.isfinite(v):
            return "-"
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"

    head = ("benchmark", "value", "unit", "baseline", "baseline value", "speed-up")
    body = [(f"{r.benchmark}: {r.name}", num(r.value), r.unit, r.baseline or "-",
             num(r.baseline_value), "-" if r.speedup is None else f"{r.speedup:.1f}x")
            for r in rows]
    w = [max(len(str(x[i])) for x in [head, *body]) for i in range(len(head))]
    align = ["<", ">", "<", "<", ">", ">"]
    lines = ["  ".join(f"{c:{a}{n}}" for c, a, n in zip(line, align, w)) for line in [head, *body]]
    lines.insert(1, "  ".join("-" * n for n in w))
    return "\n".join(lines)


def machine_info() -> dict[str, Any]:
    """Platform, CPU, Python and library versions, date and git commit of this run."""
    import cv2
    import open3d
    import scipy

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "open3d": open3d.__version__,
        "opencv": cv2.__version__,
        "date_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if hasattr(os, "sched_getaffinity"):
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    if hasattr(os, "getloadavg"):
        info["load_average_1min"] = round(os.getloadavg()[0], 2)
    try:
        git = ["git", "-C", str(ROOT)]
        info["git_commit"] = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True,
                                            text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        info["git_commit"] = None
    return info


# --------------------------------------------------------------------------------------------------
# Shared inputs: one phantom, simulator and world placement for every benchmark


def _rigid(angles_deg: tuple[float, float, float], t_mm: tuple[float, float, float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()
    T[:3, 3] = t_mm
    return T


def _shifted(T: np.ndarray, dx_mm: float = 0.0, dz_mm: float = 0.0) -> np.ndarray:
    """A probe pose moved along its own array (x) and elevation (z) axes."""
    out = T.copy()
    out[:3, 3] += T[:3, 0] * dx_mm + T[:3, 2] * dz_mm
    return out


class Context:
    """Inputs built once per run and shared between benchmarks (built lazily)."""

    def __init__(self, quick: bool, seed: int = 0, pictures: bool = False):
        self.quick = quick
        self.seed = seed
        self.pictures = pictures  # benchmarks that draw the docs' pictures write them
        self.build_s: dict[str, float] = {}
        #: the tracker's placement of the phantom (what registration should find)
        self.world_T_mri = _rigid((3.0, -2.0, 25.0), (310.0, -120.0, 950.0))

    def size(self, key: str) -> int:
        return SIZES[key][0 if self.quick else 1]

    @cached_property
    def phantom(self):
        from sim.phantom.library import build_phantom

        t0 = time.perf_counter()
        ph = build_phantom(PHANTOM, overrides=PHANTOM_OVERRIDES)
        self.build_s["phantom"] = round(time.perf_counter() - t0, 2)
        return ph

    @cached_property
    def simulator(self):
        from sim.ultrasound import UltrasoundParams, UltrasoundSimulator

        ph = self.phantom
        t0 = time.perf_counter()
        sim = UltrasoundSimulator(ph, UltrasoundParams(seed=self.seed))
        self.build_s["simulator"] = round(time.perf_counter() - t0, 2)
        return sim

    @cached_property
    def bone_mesh(self):
        return self.phantom.bone_mesh()

    @cached_property
    def sweep(self) -> dict[str, Any]:
        """A registration sweep: bone points (``world``, dp edges), landmark captures and the
        horizontal frames' image poses (``world_T_image``)."""
        from lpguide.geometry.transforms import apply
        from lpguide.imaging.edges import detect_edges
        from sim.ultrasound import probe_pose_over

        ph, sim = self.phantom, self.simulator
        rng = np.random.default_rng(self.seed + 1)
        t0 = time.perf_counter()
        pts, landmarks, poses, n = [], {}, [], 0
        offsets = [0.0, -8.0, 8.0][: self.size("sweep_offsets")]
        for off in offsets:
            for level in SWEEP_LEVELS:
                for orient in ("horizontal", "vertical"):
                    T = probe_pose_over(ph, level, orient, lateral_offset_mm=off)
                    T = _shifted(T, float(rng.uniform(-2, 2)), float(rng.uniform(-1, 1)))
                    f = sim.simulate(T, frame_index=n)
                    n += 1
                    uv = detect_edges(f.bmode, f.pixel_spacing_mm, method="dp").points_uv
                    if not len(uv):
                        continue
                    su, sv = f.pixel_spacing_mm
                    img_mm = np.column_stack([uv[:, 0] * su, uv[:, 1] * sv, np.zeros(len(uv))])
                    p = apply(self.world_T_mri @ f.mri_T_image, img_mm)
                    pts.append(p)
                    if orient == "horizontal":
                        poses.append(self.world_T_mri @ f.mri_T_image)
                    if off == 0.0 and orient == "horizontal" and "/" not in level:
                        landmarks[level] = p.mean(axis=0)  # as the pipeline: the frame's centroid
        self.build_s["sweep"] = round(time.perf_counter() - t0, 2)
        return {"cloud_world": np.vstack(pts), "landmarks_world": landmarks, "frames": n,
                "poses_world": np.array(poses)}
