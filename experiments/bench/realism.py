"""The twin's B-mode frames beside real ones, statistic by statistic, on a common mm grid.

Real frames: the two PLUS recordings in ``<shared data>/plus-spine-us`` (read with
:func:`lpguide.plus.read_plus_sequence`; each one's pixel spacing from the ``ImageToProbe``
calibration of its device-set XML, :func:`lpguide.plus.device_set.image_to_probe`):
``SpinePhantomFreehand`` (a spine phantom, 0.085 x 0.079 mm/px) and ``BoneUltrasound_L14`` (real
tissue over a bone surface, Ultrasonix L9-4, 0.085 mm/px). Their B-mode region is the bounding
box of the non-black pixels, less a 2-pixel rim; their dynamic range is not in the files and is
assumed to be 60 dB (it scales the dB statistics only). Simulated frames: the kyoto-lp2a phantom,
horizontal (transverse) and vertical (sagittal) probe over L1..L4, three offsets each, at the
twin's default settings (seed 0; the thesis' 5 in depth and gain 60).

Every frame is resampled to 0.15 mm square pixels over its top 45 mm
(:func:`sim.ultrasound.realism.to_grid`) and measured by
:func:`sim.ultrasound.realism.frame_statistics`; a recording's value is the median over its
frames. Rows: each statistic of the twin, with the range the two real recordings span, widened
by 15 % at each end (:func:`~sim.ultrasound.realism.target_range`), as its reference; the table
says whether the twin lies inside it. With ``--pictures`` it also writes ``docs/us_realism.json``,
the picture ``docs/us_real_vs_sim.jpg`` (both real recordings and the twin on the same grid, their
histograms below) and the documentation pictures ``docs/us_frames_grid.jpg`` (transverse frame
over L3: depth 4/5/6 in (rows) x gain 30/60/90 (columns)) and ``docs/us_vertical_horizontal.jpg``
(vertical = sagittal over L3/L4 and horizontal = transverse over L3, 5 in, gain 60).

    lpguide bench --only realism [--quick] [--pictures]
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from experiments.bench.core import Context, Row
from lpguide.io_utils import atomic_write
from lpguide.paths import REPO_ROOT

#: The real recordings: name -> (sequence file, device-set XML with its calibration).
REAL_RECORDINGS = {
    "SpinePhantomFreehand": ("SpinePhantomFreehand.igs.mha",
                             "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"),
    "BoneUltrasound_L14": ("BoneUltrasound_L14.igs.mha", "BoneUltrasound_L14_config.xml"),
}
REAL_DR_DB = 60.0  # assumed: the files do not say
ROOT = REPO_ROOT


@dataclass
class Recording:
    """Frames of one recording, cropped to the B-mode region, with their spacing."""

    name: str
    frames: list[np.ndarray]
    spacing_mm: tuple[float, float]  # (lateral, axial) mm per pixel
    dynamic_range_db: float
    #: per frame the known bone surface (a row per column, pixels, NaN where none: the
    #: annotation's on a real frame, the truth's on the twin's), or None where not known
    surfaces: list | None = None

    def grid(self) -> list[np.ndarray]:
        from sim.ultrasound.realism import to_grid

        return [to_grid(f, self.spacing_mm) for f in self.frames]

    def grid_surfaces(self) -> list:
        """:attr:`surfaces` on the grid (:func:`sim.ultrasound.realism.surface_to_grid`)."""
        from sim.ultrasound.realism import GRID_MM, surface_to_grid

        if self.surfaces is None:
            return [None] * len(self.frames)
        return [None if s is None else
                surface_to_grid(s, self.spacing_mm, int(round(f.shape[1] * self.spacing_mm[0] / GRID_MM)))
                for f, s in zip(self.frames, self.surfaces)]

    def statistics(self) -> dict:
        """:func:`sim.ultrasound.realism.recording_statistics` of the frames and surfaces."""
        from sim.ultrasound.realism import recording_statistics

        return recording_statistics(self.grid(), self.dynamic_range_db, surfaces=self.grid_surfaces())


def real_recording(name: str, directory: Path | None = None) -> Recording:
    """One of :data:`REAL_RECORDINGS`, its B-mode region cropped (the non-black box, less a
    2-pixel rim) and its pixel spacing from its calibration."""
    from lpguide.paths import shared_data_dir
    from lpguide.plus import read_plus_sequence
    from lpguide.plus.device_set import image_to_probe

    directory = directory or shared_data_dir() / "plus-spine-us"
    seq_file, xml_file = REAL_RECORDINGS[name]
    seq = read_plus_sequence(directory / seq_file)
    _, spacing = image_to_probe(directory / xml_file)
    a = seq.images.reshape(seq.images.shape[0], seq.images.shape[1], seq.images.shape[2], -1)[..., 0]
    nz = (a > 0).any(axis=0)
    rr, cc = np.flatnonzero(nz.any(axis=1)), np.flatnonzero(nz.any(axis=0))
    r0, c0 = int(rr[0]) + 2, int(cc[0]) + 2
    frames = [np.ascontiguousarray(f[r0 : rr[-1] - 1, c0 : cc[-1] - 1]) for f in a]
    return Recording(name, frames, (float(spacing[0]), float(spacing[1])), REAL_DR_DB,
                     annotated_surfaces(name, len(frames), (r0, c0), frames[0].shape[1]))


def annotated_surfaces(name: str, n_frames: int, offset: tuple[int, int], width: int) -> list | None:
    """Per frame of recording ``name`` the project's annotation of its bone surface
    (:data:`experiments.bench.edges_real.ANNOTATIONS`), in the cropped frame's pixels (``offset``:
    the crop's top-left row and column); None for a frame the annotation skips, and None
    altogether when the recording has no annotation."""
    from experiments.bench.edges_real import ANNOTATIONS
    from lpguide.imaging.annotation import load_annotation

    if name not in ANNOTATIONS or not ANNOTATIONS[name].is_file():
        return None
    ann = load_annotation(ANNOTATIONS[name])
    out: list = [None] * n_frames
    for i in ann.frame_indices:
        if i < n_frames:
            out[i] = ann.rows(i)[offset[1] : offset[1] + width] - offset[0]
    return out


def twin_poses(phantom, levels=("L1", "L2", "L3", "L4"),
               orientations=("horizontal", "vertical")) -> list[np.ndarray]:
    """Probe poses over each level: transverse (``horizontal``) and sagittal (``vertical``),
    three offsets each (transverse: along the spine, other slices of the vertebra; sagittal: to
    the side)."""
    from sim.ultrasound import probe_pose_over

    poses = []
    for k in levels:
        for o in orientations:
            for dx in (-4.0, 0.0, 4.0):
                T = probe_pose_over(phantom, k, o, lateral_offset_mm=dx if o == "vertical" else 0.0)
                if o == "horizontal":
                    T[:3, 3] += T[:3, 2] * dx
                poses.append(T)
    return poses


def twin_phantom(quick: bool = False, anatomy: dict | None = None):
    """The kyoto-lp2a phantom the twin's frames are made over (``quick``: a 1 mm mesh;
    ``anatomy``: more phantom overrides, e.g. an appearance's
    :func:`~sim.ultrasound.appearance.appearance_anatomy`), built once per process for each
    (treat it as read-only)."""
    return _twin_phantom(bool(quick), json.dumps(anatomy or {}, sort_keys=True))


@functools.lru_cache(maxsize=4)
def _twin_phantom(quick: bool, anatomy_json: str):
    from sim.phantom.library import build_phantom

    overrides = {k: dict(v) for k, v in json.loads(anatomy_json).items()}
    if quick:
        overrides.setdefault("mesh", {})["voxel_mm"] = 1.0
    return build_phantom("kyoto-lp2a", overrides=overrides or None)


def twin_recording(phantom, appearance: str = "ideal") -> tuple[Recording, object]:
    """The twin's frames over ``phantom`` (:func:`twin_poses`) at its default settings with
    ``appearance`` (:mod:`sim.ultrasound.appearance`), and the simulator that made them."""
    from sim.ultrasound import UltrasoundParams, UltrasoundSimulator
    from sim.ultrasound.appearance import appearance_overrides

    params = UltrasoundParams(seed=0, **appearance_overrides(appearance))
    sim = UltrasoundSimulator(phantom, params)
    sims = [sim.simulate(T, frame_index=i) for i, T in enumerate(twin_poses(phantom))]
    return Recording(f"twin ({appearance})", [f.bmode for f in sims], params.pixel_spacing_mm,
                     params.dynamic_range_db, [f.bone_surface_px for f in sims]), sim


def dome_recording(appearance: str, n: int = 12) -> Recording:
    """``n`` twin frames of one rounded bone under tissue with ``appearance``
    (:func:`experiments.bench.edges.make_dome_frames`, seed 0, gain 60): the anatomy of the real
    ``BoneUltrasound_L14`` recording, which the spine's frames do not share (its bone covers 41 %
    of the columns, a spine's 7-15 %)."""
    from experiments.bench.edges import make_dome_frames
    from sim.ultrasound import UltrasoundParams
    from sim.ultrasound.appearance import appearance_overrides

    frames, _ = make_dome_frames(n, 0, appearance)
    dynamic_range = UltrasoundParams(**appearance_overrides(appearance)).dynamic_range_db
    return Recording(f"twin ({appearance}, dome)", [f.bmode for f in frames], frames[0].pixel_spacing_mm,
                     dynamic_range, [f.bone_surface_px for f in frames])


def realism_table(twins: dict[str, dict], real: dict[str, dict]) -> list[dict]:
    """One row per statistic: each twin's value (``twins``: appearance -> statistics), each real
    recording's, the target range and whether each twin lies inside it."""
    from sim.ultrasound.realism import STATISTICS, target_range

    rows = []
    for key, (what, unit) in STATISTICS.items():
        values = [real[n][key] for n in real if np.isfinite(real[n][key])]
        lo, hi = target_range(values) if values else (float("nan"), float("nan"))
        rows.append({"statistic": key, "what": what, "unit": unit,
                     "twin": {a: t[key] for a, t in twins.items()},
                     "real": {n: real[n][key] for n in real}, "target": [lo, hi],
                     "inside": {a: bool(values) and bool(lo <= t[key] <= hi) for a, t in twins.items()}})
    return rows


def markdown_table(rows: list[dict]) -> str:
    """The README's table of :func:`realism_table`'s rows."""
    def f(v: float) -> str:
        return "-" if not np.isfinite(v) else f"{v:.2f}"

    twins, real = list(rows[0]["twin"]), list(rows[0]["real"])
    head = ("| statistic | unit | " + " | ".join(f"twin, {a}" for a in twins) + " | "
            + " | ".join(real) + " | target |")
    lines = [head, "|" + " --- |" * (3 + len(twins) + len(real))]
    for r in rows:
        cells = [f(r["twin"][a]) if r["inside"][a] else f"**{f(r['twin'][a])}**" for a in twins]
        lines.append(f"| `{r['statistic']}` | {r['unit'] or '-'} | " + " | ".join(cells) + " | "
                     + " | ".join(f(r["real"][n]) for n in real)
                     + f" | {f(r['target'][0])} .. {f(r['target'][1])} |")
    return "\n".join(lines)


def real_statistics() -> tuple[dict[str, Recording], dict[str, dict]]:
    """Both real recordings and their statistics on the grid."""
    real = {n: real_recording(n) for n in REAL_RECORDINGS}
    return real, {n: r.statistics() for n, r in real.items()}


def bench_realism(ctx: Context) -> tuple[list[Row], dict]:
    """The twin's default frames (each appearance) beside both real PLUS recordings, statistic
    by statistic."""
    from sim.ultrasound.appearance import appearance_anatomy, appearance_names

    real, real_stats = real_statistics()
    phantom = twin_phantom(ctx.quick)
    twins, sims = {}, {}
    for a in appearance_names():  # each on the anatomy it was fitted on
        anatomy = appearance_anatomy(a)
        twins[a], sims[a] = twin_recording(twin_phantom(ctx.quick, anatomy) if anatomy else phantom, a)
    if "tissue-fit" in twins:  # and on the anatomy of its recording: one rounded bone under tissue
        twins["tissue-fit, dome"] = dome_recording("tissue-fit")
    twin_stats = {a: t.statistics() for a, t in twins.items()}
    table = realism_table(twin_stats, real_stats)
    rows = [Row("realism", f"twin {a} {r['statistic']}", r["twin"][a], r["unit"],
                f"real range +-15 % {r['target'][0]:.2f}..{r['target'][1]:.2f}", None,
                n=len(twins[a].frames), ratio=False)
            for a in twins for r in table if np.isfinite(r["twin"][a])]
    out = {"grid_mm": 0.15, "top_mm": 45.0,
           "real": {n: {"frames": len(r.frames), "spacing_mm": list(r.spacing_mm),
                        "assumed_dynamic_range_db": r.dynamic_range_db} for n, r in real.items()},
           "twin": {a: {"name": t.name, "frames": len(t.frames), "spacing_mm": list(t.spacing_mm),
                        "dynamic_range_db": t.dynamic_range_db} for a, t in twins.items()},
           "table": table, "inside": {a: sum(r["inside"][a] for r in table) for a in twins},
           "statistics": len(table), "markdown": markdown_table(table)}
    if ctx.pictures:
        atomic_write(ROOT / "docs" / "us_realism.json", json.dumps(out, indent=2) + "\n")
        _comparison_picture(list(real.values()) + list(twins.values()), ROOT / "docs" / "us_real_vs_sim.jpg")
        figures(sims["ideal"], phantom, ROOT / "docs")
    return rows, out


def draw_hist(hists: list[np.ndarray], labels: list[str], size=(600, 220)) -> np.ndarray:
    w, h = size
    img = np.full((h, w, 3), 24, np.uint8)
    palette = [(80, 200, 255), (120, 255, 120), (255, 160, 60), (255, 90, 255), (90, 90, 255),
               (60, 255, 255), (210, 210, 210), (255, 255, 120)]
    colors = [palette[k % len(palette)] for k in range(len(hists))]  # one per curve, however many
    top = max(float(hh[1:255].max()) for hh in hists) * 1.1
    for hh, col, lab, k in zip(hists, colors, labels, range(len(hists))):
        pts = np.stack([np.arange(256) * (w - 20) / 255 + 10,
                        h - 20 - np.minimum(hh / top, 1.0) * (h - 50)], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, col, 2, cv2.LINE_AA)
        cv2.putText(img, lab, (20 + 260 * k, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
    cv2.putText(img, "gray 0..255 (0 and 255 bins off scale)", (10, h - 4), cv2.FONT_HERSHEY_SIMPLEX,
                0.4, (200, 200, 200), 1, cv2.LINE_AA)
    return img


def _comparison_picture(recordings: list[Recording], path: Path) -> None:
    """Each recording's frame with the most bone (scan lines with a bone echo over a shadow) on
    the common grid (0.15 mm, top 45 mm) side by side, and the histograms of all their frames on
    the grid below."""
    from sim.ultrasound.realism import GRID_MM, detect_bone_rows, histogram

    panels, hists = [], []
    for r in recordings:
        grid = r.grid()
        best = int(np.argmax([np.isfinite(detect_bone_rows(x, GRID_MM)).sum() for x in grid]))
        g = np.clip(grid[best], 0, 255).astype(np.uint8)
        img = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
        cv2.putText(img, r.name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 220, 255), 1, cv2.LINE_AA)
        panels.append(img)
        hists.append(np.mean([histogram(np.clip(x, 0, 255).astype(np.uint8)) for x in grid], axis=0))
    h = max(p.shape[0] for p in panels)
    pad = lambda im: cv2.copyMakeBorder(im, 0, h - im.shape[0], 0, 12, cv2.BORDER_CONSTANT, value=0)  # noqa: E731
    top = np.hstack([pad(p) for p in panels])
    hist = draw_hist(hists, [r.name for r in recordings], (top.shape[1], 220))
    cv2.imwrite(str(path), np.vstack([top, hist]))


def _frame_picture(bmode: np.ndarray, spacing: tuple[float, float], mm_per_px: float,
                   label: str) -> np.ndarray:
    size = (int(round(bmode.shape[1] * spacing[0] / mm_per_px)),
            int(round(bmode.shape[0] * spacing[1] / mm_per_px)))
    img = cv2.cvtColor(cv2.resize(bmode, size, interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
    cv2.putText(img, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (80, 220, 255), 1, cv2.LINE_AA)
    return img


def _grid(cells: list[list[np.ndarray]], gap: int = 8) -> np.ndarray:
    heights = [max(c.shape[0] for c in row) for row in cells]
    w = max(c.shape[1] for row in cells for c in row)
    out = np.full((sum(heights) + gap * len(cells), len(cells[0]) * (w + gap), 3), 40, np.uint8)
    y = 0
    for row, h in zip(cells, heights):
        for j, c in enumerate(row):
            out[y : y + c.shape[0], j * (w + gap) : j * (w + gap) + c.shape[1]] = c
        y += h + gap
    return out


def figures(sim, phantom, docs: Path) -> None:
    """The documentation pictures (see the module docstring)."""
    from sim.ultrasound import probe_pose_over

    T_h = probe_pose_over(phantom, "L3", "horizontal")
    cells = []
    for d in (4, 5, 6):
        row = []
        for g in (30, 60, 90):
            s = sim.replace(depth_in=d, gain=g)
            f = s.simulate(T_h)
            row.append(_frame_picture(f.bmode, f.pixel_spacing_mm, 0.25, f"{d} in, gain {g}"))
        cells.append(row)
    cv2.imwrite(str(docs / "us_frames_grid.jpg"), _grid(cells))
    s = sim.replace(depth_in=5, gain=60)
    T_v = probe_pose_over(phantom, "L3/L4", "vertical")
    fv, fh = s.simulate(T_v), s.simulate(T_h)
    pics = [_frame_picture(fv.bmode, fv.pixel_spacing_mm, 0.15, "vertical (sagittal) over L3/L4, cranial left"),
            _frame_picture(fh.bmode, fh.pixel_spacing_mm, 0.15, "horizontal (transverse) over L3")]
    cv2.imwrite(str(docs / "us_vertical_horizontal.jpg"), _grid([pics]))

