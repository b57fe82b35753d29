"""``sim``: simulator frames per second, batched ray cast against one Embree call per scan line."""

from __future__ import annotations

import copy
import time
from typing import Any

import numpy as np

from experiments.bench.core import Context, Row, _shifted
from lpguide.paths import REPO_ROOT

# --------------------------------------------------------------------------------------------------
# sim: simulator frames per second, batched ray cast vs one call per scan line


class _Hits:
    """Stands in for an Open3D tensor: only ``.numpy()``."""

    def __init__(self, a: np.ndarray):
        self._a = a

    def numpy(self) -> np.ndarray:
        return self._a


class PerLineScene:
    """The simulator's Embree scene, cast one scan line (its elevation rays) per call.

    The naive loop the batched ``list_intersections`` call replaces: same rays, same hits.
    """

    def __init__(self, scene, lines: int):
        self._scene = scene
        self._lines = lines

    def list_intersections(self, rays):
        import open3d as o3d

        r = rays.numpy()
        L = self._lines
        out: dict[str, list[np.ndarray]] = {k: [] for k in
                                            ("t_hit", "ray_ids", "geometry_ids", "primitive_ids")}
        for line in range(L):
            ids = np.arange(line, len(r), L)  # ray index = elevation * L + line
            ans = self._scene.list_intersections(o3d.core.Tensor(np.ascontiguousarray(r[ids])))
            for k in out:
                a = ans[k].numpy()
                out[k].append(ids[a.astype(np.int64)] if k == "ray_ids" else a)
        return {k: _Hits(np.concatenate(v)) for k, v in out.items()}


def per_line_simulator(sim):
    """A copy of ``sim`` whose ray cast is one Embree call per scan line (same frames)."""
    from sim.ultrasound import UltrasoundSimulator

    sd = copy.copy(sim._sd)
    sd.scene = PerLineScene(sim._sd.scene, sim.params.lines)
    return UltrasoundSimulator(sim.phantom, sim.params, _scene=sd, _field=sim._field)


def _sim_poses(ctx: Context, n: int) -> list[np.ndarray]:
    """Over L1..L5, both orientations, with a lateral jitter: every frame casts new rays."""
    from sim.ultrasound import probe_pose_over

    ph = ctx.phantom
    levels = [k for k in ph.levels if k in ph.landmarks.spinous_tips]
    rng = np.random.default_rng(ctx.seed)
    return [_shifted(probe_pose_over(ph, levels[i % len(levels)],
                                     "horizontal" if i % 2 == 0 else "vertical"),
                     float(rng.uniform(-3, 3))) for i in range(n)]


def _realistic_ultrasound() -> dict[str, Any]:
    """The ``ultrasound`` section of ``scenarios/realistic.yaml`` (read from the file, so the
    benches and the scenario cannot drift)."""
    import yaml

    doc = yaml.safe_load((REPO_ROOT / "scenarios" / "realistic.yaml").read_text())
    return dict(doc.get("ultrasound") or {})


def realistic_appearance() -> str:
    """The B-mode appearance of ``scenarios/realistic.yaml``."""
    return str(_realistic_ultrasound().get("appearance", "ideal"))


def realistic_overrides() -> dict[str, Any]:
    """Simulator settings of the realistic twin: ``scenarios/realistic.yaml``'s appearance and
    sound speeds."""
    from sim.ultrasound.appearance import appearance_overrides

    us = _realistic_ultrasound()
    speeds = {k: v for k, v in us.items() if "sound_speed" in k or k.startswith("fat_")}
    return {**appearance_overrides(str(us.get("appearance", "ideal"))), **speeds}


def _frames_per_s(sim, poses: list[np.ndarray]) -> tuple[float, dict[str, float]]:
    """Frames/s (from the median frame time) and the median ms of each timed stage."""
    sim.simulate(poses[0])  # warm-up (compiled kernels, caches)
    wall, stages = [], {}
    for i, T in enumerate(poses):
        t0 = time.perf_counter()
        f = sim.simulate(T, frame_index=i)
        wall.append(time.perf_counter() - t0)
        for k, v in f.timings_s.items():
            stages.setdefault(k, []).append(1e3 * v)
    return 1.0 / float(np.median(wall)), {k: float(np.median(v)) for k, v in stages.items()}


def bench_sim(ctx: Context) -> tuple[list[Row], dict[str, Any]]:
    """Simulator frames/s and ray-cast ms, batched vs one call per scan line."""
    from lpguide.hardware.screen_layout import LOGIQ_E9
    from sim.ultrasound.screen import compose_screen

    sim = ctx.simulator
    slow = per_line_simulator(sim)
    poses = _sim_poses(ctx, ctx.size("sim_frames"))
    for T in poses[:3]:  # warm-up
        sim.simulate(T)
        slow.simulate(T)

    # interleaved, each frame timed on its own, so that a change in the machine's load
    # falls on both alike; frames/s from the median frame time
    n_slow = ctx.size("sim_frames_per_line")
    every = max(1, len(poses) // n_slow)
    wall: dict[str, list[float]] = {"batched": [], "per_line": []}
    stages: dict[str, dict[str, list[float]]] = {"batched": {}, "per_line": {}}
    identical = True
    p = sim.params
    screen_ms, frame_wall = [], []  # the console's 1920 x 1080 screen drawn around each batched frame
    for i, T in enumerate(poses):
        todo = [("batched", sim)] + ([("per_line", slow)] if i % every == 0 else [])
        out = []
        for key, s in todo:
            t0 = time.perf_counter()
            f = s.simulate(T, frame_index=i)
            wall[key].append(time.perf_counter() - t0)
            out.append(f.bmode)
            for k, v in f.timings_s.items():
                stages[key].setdefault(k, []).append(1e3 * v)
            if key == "batched":  # the whole twin frame, as `lpguide live` and `simulate` read it
                t1 = time.perf_counter()
                compose_screen(f.bmode, LOGIQ_E9[p.depth_in], depth_in=p.depth_in, gain=p.gain,
                               frequency_mhz=p.frequency_mhz, dynamic_range_db=p.dynamic_range_db,
                               focus_mm=p.focus_mm)
                screen_ms.append(1e3 * (time.perf_counter() - t1))
                frame_wall.append(wall[key][-1] + screen_ms[-1] / 1e3)
        identical &= all(np.array_equal(out[0], o) for o in out[1:])
    fps = 1.0 / float(np.median(wall["batched"]))
    fps_slow = 1.0 / float(np.median(wall["per_line"]))
    ms = {k: float(np.median(v)) for k, v in stages["batched"].items()}
    ms_slow = {k: float(np.median(v)) for k, v in stages["per_line"].items()}
    n_slow = len(wall["per_line"])
    rows = [
        Row("sim", f"frames/s ({p.lines}x{p.samples}, {p.elevation_rays} rays/line, median)", fps,
            "frames/s", "ray cast per line", fps_slow, higher_is_better=True, n=len(poses)),
        Row("sim", "ray cast p50", ms["raycast"], "ms/frame", "ray cast per line",
            ms_slow["raycast"], n=len(poses)),
    ]
    # the physics, stage by stage (UltrasoundSimulator.simulate's methods), median ms per frame
    rows += [Row("sim", f"stage {k[len('physics_'):]} p50", v, "ms/frame", n=len(poses))
             for k, v in ms.items() if k.startswith("physics_")]
    rows.append(Row("sim", "truth (bone surface and masks) p50", ms["truth"], "ms/frame", n=len(poses)))
    rows.append(Row("sim", "frames/s of the whole twin frame (physics + 1920x1080 console screen, median)",
                    1.0 / float(np.median(frame_wall)), "frames/s", "target", 100.0, higher_is_better=True,
                    n=len(poses)))
    rows.append(Row("sim", "stage console screen (1920x1080) p50", float(np.median(screen_ms)), "ms/frame", n=len(poses)))
    # the same frames with the tissue's structure on (sim/ultrasound/params.py tissue_texture_*)
    tex = sim.replace(tissue_texture_db=6.0, tissue_texture_mm=1.0, tissue_texture_anisotropy=3.0)
    fps_tex, tex_ms = _frames_per_s(tex, poses)
    rows.append(Row("sim", "frames/s with tissue texture (6 dB, 1 mm, x3)", fps_tex, "frames/s",
                    "without", fps, higher_is_better=True, n=len(poses)))
    rows.append(Row("sim", "stage texture p50", tex_ms["physics_texture"], "ms/frame", n=len(poses)))
    # the realistic twin: the appearance fitted to the real phantom (texture, subcutaneous band,
    # the bone's attenuation) and scenarios/realistic.yaml's sound speeds (travel-time depths)
    real = sim.replace(**realistic_overrides())
    fps_real, real_ms = _frames_per_s(real, poses)
    rows.append(Row("sim", f"frames/s realistic twin ({realistic_appearance()} + realistic.yaml sound speeds)",
                    fps_real, "frames/s", "target", 60.0, higher_is_better=True, n=len(poses)))
    rows += [Row("sim", f"stage {k[len('physics_'):]} p50, realistic twin", v, "ms/frame", n=len(poses))
             for k, v in real_ms.items() if k.startswith("physics_")]
    detail = {
        "frames": len(poses), "frames_per_line_baseline": n_slow,
        "lines": p.lines, "samples": p.samples, "elevation_rays": p.elevation_rays,
        "frames_per_s": fps, "frames_per_s_mean": len(poses) / sum(wall["batched"]),
        "stages_ms_median": ms,
        "baseline": {"what": "one Embree list_intersections call per scan line instead of one "
                             "batched call, on every few frames, interleaved",
                     "frames_per_s": fps_slow,
                     "frames_per_s_mean": n_slow / sum(wall["per_line"]),
                     "stages_ms_median": ms_slow},
        "identical_frames": identical,
        "whole_frame_per_s": 1.0 / float(np.median(frame_wall)), "screen_ms_median": float(np.median(screen_ms)),
        "frames_per_s_with_texture": fps_tex,
        "realistic": {"appearance": realistic_appearance(), "overrides": realistic_overrides(),
                      "frames_per_s": fps_real, "stages_ms_median": real_ms},
    }
    return rows, detail
