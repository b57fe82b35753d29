"""A self-contained ``report.html`` of one run, modelled on the thesis' figures.

Sections (each picture is embedded as base64 PNG/JPEG; the file needs nothing beside it):

1. Dynamic frames (thesis Fig. 4.1): for a few evenly chosen dynamic frames, the MRI resampled
   along the image plane at the pipeline's estimate after the local optimisation, beside the
   ultrasound frame with the overlay the pipeline drew.
2. IoU per dynamic frame before and after the local optimisation (thesis Fig. 4.2).
3. Bone edge detection: the thesis method's stages (Fig. 3.5) and every detector on one frame
   (Fig. 3.2), with the true surface when the dataset has a truth sidecar.
4. The registered clouds (Fig. 3.8): the ultrasound cloud over the MRI bone, mri frame.
5. The error table: every scalar of ``metrics.json`` beside the thesis and the project targets.

A missing optional input (no truth sidecar on a real recording, no overlays, no MRI series)
leaves its section out with a one-line note. The truth sidecar is read here only to draw the true
edge and never feeds the pipeline. Build with :func:`write_report`, or from a run folder written
by ``lpguide run``: ``python -m lpguide.report RUN_DIR``.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lpguide.calibration import world_T_image
from lpguide.dataset import Dataset, open_dataset
from lpguide.errors import InputError
from lpguide.geometry.transforms import apply, invert
from lpguide.imaging.edges import draw_rows
from lpguide.io_utils import atomic_write, output_kind
from lpguide.session import bmode_image, session_calibration, session_layout

#: At most this many dynamic frames in the montage.
MONTAGE_FRAMES = 8
#: At most this many points of each cloud in the 3-D views.
MAX_CLOUD_POINTS = 4000
MAX_BONE_POINTS = 12000

#: The thesis' results (mean IoU of the US and MRI bone masks over the dynamic frames).
THESIS = {"iou_before_mean": 0.7215, "iou_after_mean": 0.8535}

#: The project's targets: key -> (comparison, bound).
TARGETS: dict[str, tuple[str, float]] = {
    "tre_mm_median": ("<=", 1.5),
    "tre_mm_p95": ("<=", 3.0),
    "edge_error_mm_mean": ("<=", 0.5),
    "edge_recall": (">=", 0.9),
    "overlay_dice_mean": (">=", 0.9),
    "frame_ms_p95": ("<=", 20.0),
}

# BGR colours of the drawings
_RED, _YELLOW, _GREEN, _CYAN = (40, 40, 230), (0, 220, 255), (60, 200, 60), (230, 200, 0)


class _Skip(Exception):
    """A section cannot be drawn because an optional input is missing; the message says which."""


@dataclass
class _Run:
    """What the sections share, loaded once (and lazily where it is costly)."""

    dataset: Path
    results: Path
    mri_dir: Path
    metrics: dict
    ds: Dataset | None = None
    est: dict | None = None
    reg: dict | None = None
    base: Path | None = None  # paths are shown relative to this folder (the report's)
    _cache: dict = field(default_factory=dict)

    def shown(self, p: Path) -> str:
        """``p`` as the report names it: relative to the report's folder when it has one."""
        return os.path.relpath(p, self.base) if self.base is not None else str(p)

    def cached(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def calib(self):
        return self.cached("calib", lambda: session_calibration(self.need_ds()))

    def need_ds(self) -> Dataset:
        if self.ds is None:
            raise _Skip(f"no readable dataset at {self.dataset}")
        return self.ds

    def need_est(self) -> dict:
        if self.est is None:
            raise _Skip(f"no {self.results / 'estimates.npz'} (the pipeline's per-frame estimates)")
        return self.est

    def need_reg(self) -> dict:
        if self.reg is None:
            raise _Skip(f"no {self.results / 'registration.json'}")
        return self.reg

    def image(self, i: int) -> np.ndarray:
        layout = self.cached("layout", lambda: session_layout(self.need_ds()))
        return bmode_image(self.need_ds(), i, layout)

    def bone_mesh(self):
        def load():

            path = self.results / "mri_bone.stl"
            if not path.is_file():
                raise _Skip(f"no {path} (the MRI bone surface)")
            return _load_stl(path)

        return self.cached("bone_mesh", load)

    def bone_scene(self):
        from lpguide.geometry.raycast import MeshScene

        return self.cached("bone_scene", lambda: MeshScene(self.bone_mesh()))

    def truth(self) -> tuple[dict, dict] | None:
        """The truth sidecar's frames and metadata, or None (a real recording has none)."""

        def load():
            folder = self.dataset / "truth"
            if not (folder / "frames.npz").is_file() or not (folder / "truth.json").is_file():
                return None
            with np.load(folder / "frames.npz") as z:
                frames = {k: z[k] for k in z.files if k in ("bone_surface_px", "world_T_mri")}
            return frames, json.loads((folder / "truth.json").read_text())

        return self.cached("truth", load)

    def truth_rows(self, i: int) -> np.ndarray | None:
        """The true bone surface row per image column of dataset row ``i`` (None without truth)."""
        from lpguide.evaluation import truth_rows_on_image_grid

        t = self.truth()
        if t is None:
            return None
        frames, meta = t
        return truth_rows_on_image_grid(frames["bone_surface_px"][i], tuple(meta["bmode_pixel_spacing_mm"]),
                                        self.calib.pixel_spacing_mm, self.calib.image_size_px[0])

    def volume(self):
        def load():
            from lpguide.mri.dicom_io import read_dicom_series

            series = self.mri_dir / "mri" if (self.mri_dir / "mri").is_dir() else self.mri_dir
            if not series.is_dir():
                raise _Skip(f"no MRI series at {series}")
            vol = read_dicom_series(series)
            sample = vol.array[::2, ::4, ::4]
            lo, hi = np.percentile(sample, [1.0, 99.5])
            return vol, float(lo), float(max(hi, lo + 1e-6))

        return self.cached("volume", load)

    def montage_frames(self) -> list[int]:
        """Positions j (into the dynamic frames) of the frames shown, evenly spread, unoccluded."""

        def pick():
            est, ds = self.need_est(), self.need_ds()
            dyn = est["dynamic_rows"]
            ok = [j for j, i in enumerate(dyn) if not ds.occluded[i].any()
                  and np.isfinite(est["world_T_mri_after"][j]).all()]
            if not ok:
                raise _Skip("no dynamic frame with a tracked pose")
            k = min(MONTAGE_FRAMES, len(ok))
            return [ok[int(round(x))] for x in np.linspace(0, len(ok) - 1, k)]

        return self.cached("montage_frames", pick)

    def iou(self) -> dict[str, np.ndarray]:
        from lpguide.evaluation import iou_per_frame

        def compute():
            self.need_est()
            self.need_reg()
            return iou_per_frame(self.dataset, self.results, bone=self.bone_scene())

        return self.cached("iou", compute)


def _load_stl(path: Path):
    """An STL mesh as trimesh, unprocessed (the same triangles, vertices not merged).

    A binary STL is read straight into numpy (many times faster than parsing it with vertex
    merging, which ray casting and point sampling do not need); other files go through trimesh.
    """
    import trimesh

    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(84)
    n = int(np.frombuffer(head[80:84], "<u4")[0]) if len(head) == 84 else -1
    if n >= 0 and size == 84 + 50 * n:
        dt = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        tri = np.fromfile(path, dtype=dt, count=n, offset=84)["v"].reshape(-1, 3).astype(float)
        return trimesh.Trimesh(tri, np.arange(len(tri)).reshape(-1, 3), process=False)
    return trimesh.load(path, force="mesh", process=False)


# -----------------------------------------------------------------------------------------------
# pictures


def _b64(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def _img_tag(bgr: np.ndarray, alt: str, *, jpeg: bool = True, width: str | None = None) -> str:
    ext, mime, params = ((".jpg", "image/jpeg", [cv2.IMWRITE_JPEG_QUALITY, 88]) if jpeg
                         else (".png", "image/png", []))
    ok, buf = cv2.imencode(ext, bgr, params)
    if not ok:
        raise RuntimeError("cannot encode a picture")
    style = f' style="width:{width}"' if width else ""
    return f'<img alt="{html.escape(alt)}" src="{_b64(buf.tobytes(), mime)}"{style}>'


def _figure(**kw):
    """A matplotlib figure that needs no GUI backend (nor pyplot's global state)."""
    from matplotlib.figure import Figure

    return Figure(**kw)


def _fig_tag(fig, alt: str) -> str:
    bio = io.BytesIO()
    fig.savefig(bio, format="png", dpi=90, bbox_inches="tight")
    return f'<img alt="{html.escape(alt)}" src="{_b64(bio.getvalue(), "image/png")}">'


def _gray_bgr(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    return cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def _labelled(pic: np.ndarray, text: str, band: int = 26) -> np.ndarray:
    """The picture with a white title band on top."""
    out = np.full((pic.shape[0] + band, pic.shape[1], 3), 255, np.uint8)
    out[band:] = pic
    scale = 0.5 if pic.shape[1] >= 260 else 0.4
    cv2.putText(out, text, (4, band - 8), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def _grid(tiles: list[np.ndarray], ncols: int, gap: int = 8) -> np.ndarray:
    """Tiles (same size) in a grid on white."""
    h, w = tiles[0].shape[:2]
    nrows = -(-len(tiles) // ncols)
    out = np.full((nrows * h + (nrows - 1) * gap, ncols * w + (ncols - 1) * gap, 3), 255, np.uint8)
    for n, t in enumerate(tiles):
        r, c = divmod(n, ncols)
        out[r * (h + gap):r * (h + gap) + t.shape[0], c * (w + gap):c * (w + gap) + t.shape[1]] = t
    return out


def mri_slice(vol, mri_T_image: np.ndarray, spacing_mm: tuple[float, float],
              image_shape: tuple[int, int]) -> np.ndarray:
    """The MRI resampled on the image grid (trilinear, 0 outside the volume), (H, W) float.

    ``mri_T_image`` maps image-plane mm ``(u * su, v * sv, 0)`` into the mri frame; ``vol`` is a
    :class:`~lpguide.mri.volume.Volume`.
    """
    from scipy.ndimage import map_coordinates

    h, w = image_shape
    su, sv = spacing_mm
    M = np.linalg.inv(vol.mri_T_voxel) @ np.asarray(mri_T_image, float)  # voxel_T_image
    u = np.arange(w, dtype=float)[None, :] * su
    v = np.arange(h, dtype=float)[:, None] * sv
    # the plane is affine in (u, v): voxel index c = M[c, 0] u + M[c, 1] v + M[c, 3]
    i, j, k = (M[c, 0] * u + M[c, 1] * v + M[c, 3] for c in range(3))
    return map_coordinates(vol.array, [k, j, i], order=1, mode="constant", cval=0.0)


def _crop_rows(rows_list: list[np.ndarray | None], h: int, margin: int = 60) -> tuple[int, int]:
    """A depth band (v0, v1) px holding every finite row of the curves, with a margin."""
    finite = [r[np.isfinite(r)] for r in rows_list if r is not None and np.isfinite(r).any()]
    if not finite:
        return 0, h
    allr = np.concatenate(finite)
    return max(0, int(allr.min()) - margin), min(h, int(allr.max()) + margin)


# -----------------------------------------------------------------------------------------------
# sections: each returns html, or raises _Skip with a one-line note


def _section_montage(run: _Run) -> str:
    est, ds = run.need_est(), run.need_ds()
    calib = run.calib
    spacing = calib.pixel_spacing_mm
    w, h = calib.image_size_px
    frames = run.montage_frames()
    notes = []
    try:
        vol, lo, hi = run.volume()
    except (_Skip, InputError) as err:
        vol = None
        notes.append(f"MRI slices left out: {err}")
    try:
        bone = run.bone_scene()
    except _Skip as err:
        bone = None
        notes.append(f"MRI bone edge left out: {err}")
    overlay_dir = run.results / "overlay"
    n_overlay = 0
    from lpguide.registration import virtual_probe_rows

    iou = None
    try:
        iou = run.iou()
    except Exception:  # noqa: BLE001 - the titles simply go without the IoU
        pass
    tiles = []
    scale = 0.5
    for j in frames:
        i = int(est["dynamic_rows"][j])
        wTi = world_T_image(ds.positions_mm[i], calib)
        mri_T_image = invert(est["world_T_mri_after"][j]) @ wTi
        mri_rows = virtual_probe_rows(bone, mri_T_image, spacing, (h, w)) if bone is not None else None
        img = run.image(i)
        png = overlay_dir / f"{i:06d}.png"
        us = cv2.imread(str(png)) if png.is_file() else None
        if us is None or us.shape[:2] != (h, w):
            us = _gray_bgr(img)
            if "drawn_mask" in est:
                drawn = np.unpackbits(est["drawn_mask"][j], axis=-1, count=w).astype(bool)
                us[drawn] = (0.6 * us[drawn] + 0.4 * np.array(_GREEN)).astype(np.uint8)
        else:
            n_overlay += 1
        draw_rows(us, est["edge_rows"][j], _RED, 2)
        draw_rows(us, mri_rows, _YELLOW, 1)
        if vol is not None:
            sl = mri_slice(vol, mri_T_image, spacing, (h, w))
            mri = _gray_bgr(np.clip((sl - lo) / (hi - lo) * 255, 0, 255))
            draw_rows(mri, mri_rows, _YELLOW, 2)
            pair = np.hstack([mri, np.full((h, 4, 3), 255, np.uint8), us])
        else:
            pair = us
        pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        title = f"frame {i}"
        if iou is not None and np.isfinite(iou["iou_after"][j]):
            title += f"  IoU {iou['iou_before'][j]:.2f} -> {iou['iou_after'][j]:.2f}"
        if "status" in est:
            title += f"  [{est['status'][j]}]"
        tiles.append(_labelled(pair, title))
    if n_overlay < len(frames):
        notes.append(f"{len(frames) - n_overlay} of {len(frames)} frames had no pipeline overlay in "
                     f"{overlay_dir}; drawn from the estimates' region mask instead")
    left = "left the MRI slice along the image plane, right " if vol is not None else ""
    desc = (f"{len(frames)} of the {len(est['dynamic_rows'])} dynamic frames, evenly spread: {left}the "
            "ultrasound frame with the guidance overlay the pipeline drew (green: safe insertion "
            "region). The MRI is cut along the tracked image plane with the registration after the "
            "local optimisation of that frame. Red: bone edge detected in the ultrasound; yellow: "
            "the MRI bone surface as the virtual probe sees it. Where red and yellow agree the "
            "MRI sits where the ultrasound sees the bone. Title: the frame's IoU before -> after "
            "the local optimisation, and the guidance status.")
    ncols = 4 if vol is not None else 8
    body = _img_tag(_grid(tiles, min(ncols, len(tiles))), "dynamic frames montage", width="100%")
    return _fig_block(desc, body, notes)


def _section_iou(run: _Run) -> str:
    d = run.iou()
    pairs = [("ultrasound vs MRI (thesis)", "iou_before", "iou_after")]
    if "iou_truth_before" in d:
        pairs.append(("true bone vs MRI", "iou_truth_before", "iou_truth_after"))
    fig = _figure(figsize=(4.2 * (len(pairs) + 1) + 1.5, 3.6))
    axes = fig.subplots(1, len(pairs) + 1, gridspec_kw={"width_ratios": [1] * len(pairs) + [1.6]})
    for ax, (title, kb, ka) in zip(axes, pairs):
        data = [d[kb][np.isfinite(d[kb])], d[ka][np.isfinite(d[ka])]]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks([1, 2], ["before", "after"])
        if kb == "iou_before":
            ax.plot([1, 2], [THESIS["iou_before_mean"], THESIS["iou_after_mean"]], "D",
                    color="tab:purple", label="thesis mean")
            ax.legend(loc="lower right", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("IoU per dynamic frame")
        ax.set_ylim(min(0.5, *(float(np.min(x)) for x in data if len(x))) - 0.02, 1.01)
        ax.grid(axis="y", alpha=0.3)
    ax = axes[-1]
    x = d["dynamic_rows"]
    ax.plot(x, d["iou_before"], ".-", label="before", color="tab:blue")
    ax.plot(x, d["iou_after"], ".-", label="after", color="tab:orange")
    ax.set_xlabel("dataset frame")
    ax.set_ylabel("IoU (ultrasound vs MRI)")
    ax.set_title("over the dynamic sweep", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    n = int(np.isfinite(d["iou_before"]).sum())
    means = ", ".join(f"{k} mean {np.nanmean(v):.3f}" for k, v in d.items() if k != "dynamic_rows")
    desc = ("How well the MRI bone matches the ultrasound in each dynamic frame, before (global "
            "registration alone) and after the local optimisation carried from frame to frame: "
            "the intersection over union of the bone-and-shadow masks (in each image column, the "
            "pixels at and below the bone). 1 means the MRI slice and the ultrasound agree exactly. "
            "Purple diamonds: the thesis' means (72.15 % before, 85.35 % after)."
            + (" Right of it, the same with the true bone instead of the ultrasound edges (how "
               "right the MRI slice really is)." if len(pairs) > 1 else "")
            + f" {n} frames scored ({means}).")
    return _fig_block(desc, _fig_tag(fig, "IoU box plots"))


def _section_edges(run: _Run) -> str:
    from lpguide.imaging.edges import METHODS, detect_edges, thesis_debug_picture
    from lpguide.imaging.scoring import edge_scores

    est = run.need_est()
    frames = run.montage_frames()
    j = frames[len(frames) // 2]
    i = int(est["dynamic_rows"][j])
    img = run.image(i)
    spacing = run.calib.pixel_spacing_mm
    h = img.shape[0]
    truth = run.truth_rows(i)
    notes = [] if truth is not None else ["no truth sidecar (dataset/truth/frames.npz): the true edge is not drawn"]
    parts = []
    results, rows_table = {}, []
    for name in METHODS:
        if name == "thesis_loop":  # the thesis' per-pixel loop: same result as "thesis", slow
            continue
        t0 = time.perf_counter()
        try:
            res = detect_edges(img, spacing, method=name)
        except Exception as err:  # noqa: BLE001 - one broken detector must not hide the others
            notes.append(f"method {name!r} failed: {err.__class__.__name__}: {err}")
            continue
        results[name] = (res, (time.perf_counter() - t0) * 1e3)
    v0, v1 = _crop_rows([truth] + [r.rows for r, _ in results.values()], h)
    if "thesis" in results:
        res = results["thesis"][0]
        tiles = []
        for stage, label in (("input", "input"), ("bright", "bright points"),
                             ("transition", "transition"), ("kept", "kept"), ("fit", "Gaussian fit"),
                             ("all", "all stages")):
            pic = thesis_debug_picture(img, res, stage=stage, radius=1)
            tiles.append(_labelled(pic[v0:v1], label))
        parts.append("<h3>Thesis method, stage by stage (thesis Fig. 3.5)</h3>"
                     "<p>The thesis' detector on dataset frame " + str(i) + ", per image column: "
                     "the bright point (blue: the column's brightest pixel, if bright enough), the "
                     "transition point (green: where the mean intensity above exceeds the mean "
                     "below the most: bright echo over dark shadow), the point kept (red: the "
                     "bright point when it is near the transition, else the transition) and the "
                     "Gaussian-weighted fit across the columns with outliers rejected (red line; "
                     "yellow in the last panel, drawn over all stages). Depth band "
                     f"{v0}-{v1} px of {h}.</p>"
                     + _img_tag(_grid(tiles, len(tiles), gap=6), "thesis edge stages", width="100%"))
    else:
        notes.append("the thesis method is not available: its stages are not drawn")
    tiles = []
    for name, (res, ms) in results.items():
        pic = _gray_bgr(img)
        draw_rows(pic, res.rows, _RED, 3)
        draw_rows(pic, truth, _GREEN, 1)
        tiles.append(_labelled(pic[v0:v1], name))
        row = {"method": name, "ms": ms, "n": int(np.isfinite(res.rows).sum())}
        if truth is not None:
            s = edge_scores(res.rows, truth, spacing)
            row |= {k: s.get(k) for k in ("edge_error_mm_mean", "edge_recall", "edge_precision")}
        rows_table.append(row)
    if tiles:
        cols = ["method", "n", "ms"] + (["edge_error_mm_mean", "edge_recall", "edge_precision"]
                                         if truth is not None else [])
        head = "".join(f"<th>{html.escape(c)}</th>" for c in ["method", "points", "time (ms)"]
                       + (["error (mm, mean)", "recall", "precision"] if truth is not None else []))
        body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c), 3 if c != 'ms' else 1)}</td>" for c in cols)
                       + "</tr>" for r in rows_table)
        parts.append("<h3>Every detector on the same frame (thesis Fig. 3.2)</h3>"
                     "<p>Red: the bone surface each detector finds (the pipeline uses "
                     f"<code>{html.escape(str((run.reg or {}).get('config', {}).get('edge_method', '?')))}</code>). "
                     + ("Green: the true surface from the truth sidecar (thin line). Scores on this "
                        "one frame, against the truth: in-plane distance of the detected points to "
                        "the true surface, fraction of the true surface found within 1 mm (recall) "
                        "and of the detections that are right (precision). " if truth is not None
                        else "Points found and time taken per detector. ")
                     + "</p>"
                     + _img_tag(_grid(tiles, len(tiles), gap=6), "edge detector comparison", width="100%")
                     + f"<table class='small'><tr>{head}</tr>{body}</table>")
    if not parts:
        raise _Skip("no edge detector ran")
    return "".join(parts) + "".join(f"<p class='note'>{html.escape(n)}</p>" for n in notes)


def _read_pcd(path: Path) -> np.ndarray:
    import open3d as o3d

    if not path.is_file():
        raise _Skip(f"no {path} (the ultrasound point cloud)")
    return np.asarray(o3d.io.read_point_cloud(str(path)).points, float)


def _section_clouds(run: _Run) -> str:
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    reg = run.need_reg()
    cloud_world = _read_pcd(run.results / "us_cloud.pcd")
    if not len(cloud_world):
        raise _Skip("the ultrasound point cloud is empty")
    mesh = run.bone_mesh()
    rng = np.random.default_rng(0)
    mri_T_world = invert(np.asarray(reg["world_T_mri"], float))
    us = apply(mri_T_world, cloud_world[rng.choice(len(cloud_world), min(MAX_CLOUD_POINTS, len(cloud_world)),
                                                   replace=False)])
    # bone points near the cloud (the sweep covers a part of the spine), from the mesh vertices
    v = np.asarray(mesh.vertices)
    v = v[rng.choice(len(v), min(len(v), 40 * MAX_BONE_POINTS), replace=False)]
    lo, hi = us.min(0) - 15.0, us.max(0) + 15.0
    near = v[np.all((v >= lo) & (v <= hi), axis=1)]
    bone = near[rng.choice(len(near), min(MAX_BONE_POINTS, len(near)), replace=False)] if len(near) else v[:0]
    fig = _figure(figsize=(12, 6.0))
    allp = np.vstack([us, bone]) if len(bone) else us
    ctr, half = (allp.max(0) + allp.min(0)) / 2, (allp.max(0) - allp.min(0)).max() / 2
    for n, (title, azim) in enumerate((("posterior view (from +y, mri LPS)", 90.0),
                                       ("lateral view (from the patient's left, +x)", 0.0))):
        ax = fig.add_subplot(1, 2, n + 1, projection="3d")
        if len(bone):
            ax.scatter(*bone.T, s=0.6, c="0.6", alpha=0.35, depthshade=False, label="MRI bone")
        ax.scatter(*us.T, s=1.2, c="tab:red", alpha=0.8, depthshade=False, label="ultrasound cloud")
        ax.view_init(elev=0.0, azim=azim)
        ax.set_proj_type("ortho")
        for k, setl in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            setl(ctr[k] - half, ctr[k] + half)
        ax.set_box_aspect((1, 1, 1), zoom=1.25)
        # the axis along the line of sight collapses to a point: no ticks nor label on it
        hidden = ax.yaxis if azim == 90.0 else ax.xaxis
        for a, name in ((ax.xaxis, "x (mm, patient left)"), (ax.yaxis, "y (mm, posterior)"),
                        (ax.zaxis, "z (mm, superior)")):
            if a is hidden:
                a.set_ticks([])
                a.set_label_text("")
            else:
                a.set_label_text(name)
        ax.set_title(title, fontsize=10)
        if n == 0:
            ax.legend(loc="upper left", fontsize=8, markerscale=6)
    fig.tight_layout()
    desc = (f"The ultrasound point cloud of the registration sweep ({len(cloud_world)} bone points, "
            f"{len(us)} shown, red) moved into the MRI's frame with the estimated registration "
            f"(inverse of world_T_mri), over the MRI's segmented bone surface (grey, "
            f"{len(bone)} of its points near the cloud). A good registration lays the red points "
            "on the posterior bone surface: the laminae and spinous processes.")
    return _fig_block(desc, _fig_tag(fig, "registered clouds"))


def _unit(key: str) -> str:
    tokens = key.split("[")[0].split("_")
    for tok, unit in (("mm", "mm"), ("deg", "deg"), ("ms", "ms"), ("s", "s"), ("mm2", "mm²")):
        if tok in tokens:
            return unit
    if key.startswith("n_") or key.endswith(("_hits", "_count")):
        return "count"
    return "fraction"


def _fmt(x: Any, nd: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return "nan" if not np.isfinite(x) else f"{x:.{nd}g}" if abs(x) >= 1e4 else f"{x:.{nd}f}".rstrip("0").rstrip(".")
    return html.escape(str(x))


def _flatten(metrics: dict) -> list[tuple[str, Any]]:
    out = []
    for k, v in metrics.items():
        if k.startswith("_"):
            continue
        if isinstance(v, dict):
            out += [(f"{k}[{kk}]", vv) for kk, vv in v.items() if not isinstance(vv, (dict, list))]
        elif isinstance(v, (int, float, np.number)) or v is None:
            out.append((k, v))
    return out


def _section_table(run: _Run) -> str:
    items = _flatten(run.metrics or {})
    if not items:
        raise _Skip("no metrics (the run was not scored against a truth sidecar)")
    rows = []
    n_pass = n_fail = 0
    for k, v in items:
        unit = _unit(k)
        val = _fmt(v)
        if unit == "fraction" and isinstance(v, float) and ("iou" in k or "dice" in k):
            val += f" ({100 * v:.2f} %)"
        thesis = f"{100 * THESIS[k]:.2f} %" if k in THESIS else ""
        target, mark, cls = "", "", ""
        if k in TARGETS:
            op, bound = TARGETS[k]
            target = f"{'≤' if op == '<=' else '≥'} {bound:g}"
            if isinstance(v, (int, float)) and v is not None and np.isfinite(v):
                ok = v <= bound if op == "<=" else v >= bound
                mark, cls = ("✔ pass", "pass") if ok else ("✘ fail", "fail")
                n_pass, n_fail = n_pass + ok, n_fail + (not ok)
            else:
                mark, cls = "no value", "fail"
                n_fail += 1
        rows.append(f"<tr><td><code>{html.escape(k)}</code></td><td class='num'>{val}</td>"
                    f"<td>{unit}</td><td class='num'>{thesis}</td><td>{target}</td>"
                    f"<td class='{cls}'>{mark}</td></tr>")
    desc = ("Every number of this run's metrics.json, measured against the truth sidecar (never the "
            "pipeline's own estimate), with its unit (from the key's name), the thesis' result "
            f"where it reported one and the project's target: {n_pass} targets met, {n_fail} missed. "
            "TRE is the error at the interspinous needle targets; 'after_local' values follow the "
            "per-frame local optimisation.")
    return (f"<p>{desc}</p><table><tr><th>metric</th><th>value</th><th>unit</th><th>thesis</th>"
            f"<th>target</th><th></th></tr>{''.join(rows)}</table>")


def _fig_block(desc: str, body: str, notes: list[str] | None = None) -> str:
    return (f"<p>{html.escape(desc)}</p>{body}"
            + "".join(f"<p class='note'>{html.escape(n)}</p>" for n in notes or []))


# -----------------------------------------------------------------------------------------------
# header


def _versions(run: _Run) -> list[tuple[str, str]]:
    from importlib import metadata

    import lpguide

    out = [("lpguide", getattr(lpguide, "__version__", "?")), ("python", platform.python_version())]
    for dist in ("numpy", "scipy", "opencv-python-headless", "open3d", "trimesh", "pydicom",
                 "scikit-image", "matplotlib"):
        try:
            out.append((dist, metadata.version(dist)))
        except metadata.PackageNotFoundError:
            pass
    out.append(("platform", platform.platform()))
    return out


def _header(run: _Run) -> str:
    parts = []
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    facts = [("report built", now), ("dataset", run.shown(run.dataset)),
             ("results", run.shown(run.results)), ("MRI", run.shown(run.mri_dir))]
    if run.ds is not None:
        s = run.ds.session
        facts.append(("recorded", str(s.get("created_utc", "?"))))
        facts.append(("frames", f"{len(run.ds)}"))
        settings = s.get("settings") or {}
        if settings:
            facts.append(("ultrasound", ", ".join(f"{k} {v}" for k, v in settings.items())))
    if run.reg is not None:
        cfg = run.reg.get("config") or {}
        facts.append(("pipeline", ", ".join(f"{k} {v}" for k, v in cfg.items())
                      + f"; registration {run.reg.get('registration_method', '?')}"))
    parts.append("<table class='facts'>" + "".join(
        f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in facts) + "</table>")
    scen = run.dataset / "truth" / "scenario.yaml"
    if scen.is_file():
        parts.append("<details><summary>scenario (dataset/truth/scenario.yaml)</summary><pre>"
                     + html.escape(scen.read_text()) + "</pre></details>")
    else:
        parts.append("<p class='note'>No scenario file (dataset/truth/scenario.yaml): not a simulated run.</p>")
    vers = _versions(run)
    rec = (run.ds.session.get("software") if run.ds is not None else None) or {}
    parts.append("<details><summary>software versions</summary><table class='small'>"
                 "<tr><th>package</th><th>report</th><th>recording</th></tr>"
                 + "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(str(v))}</td>"
                           f"<td>{html.escape(str(rec.get(k, rec.get(k.split('-')[0], ''))))}</td></tr>"
                           for k, v in vers)
                 + "</table></details>")
    return "".join(parts)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em auto;
max-width:1400px;padding:0 1em;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
h3{font-size:1.05em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ddd;padding:2px 8px;text-align:left}
th{background:#f4f4f4}td.num{text-align:right;font-variant-numeric:tabular-nums}
td.pass{color:#1a7f37;font-weight:600}td.fail{color:#c62828;font-weight:600}
table.small{font-size:.9em}table.facts th{width:9em}
p.note{color:#8a5a00;font-style:italic}img{max-width:100%;height:auto}
pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.85em}
"""

SECTIONS: list[tuple[str, Callable[[_Run], str]]] = [
    ("Dynamic frames: MRI slice and ultrasound (thesis Fig. 4.1)", _section_montage),
    ("IoU per dynamic frame, before and after the local optimisation (thesis Fig. 4.2)", _section_iou),
    ("Bone edge detection (thesis Figs. 3.5 and 3.2)", _section_edges),
    ("Registered point clouds (thesis Fig. 3.8)", _section_clouds),
    ("Errors against the truth and the targets", _section_table),
]


def build_html(dataset_dir: str | Path, results_dir: str | Path, mri_dir: str | Path,
               metrics: dict | None, *, relative_to: str | Path | None = None) -> tuple[str, dict[str, float]]:
    """The report's html text, and the seconds each section took (paths shown relative to
    ``relative_to`` when given)."""
    run = _Run(Path(dataset_dir), Path(results_dir), Path(mri_dir), dict(metrics or {}),
               base=None if relative_to is None else Path(relative_to))
    try:
        run.ds = open_dataset(run.dataset)
    except InputError:
        run.ds = None
    if (run.results / "estimates.npz").is_file():
        with np.load(run.results / "estimates.npz") as z:
            run.est = {k: z[k] for k in z.files}
    if (run.results / "registration.json").is_file():
        run.reg = json.loads((run.results / "registration.json").read_text())
    timings = {}
    body = []
    for n, (title, fn) in enumerate(SECTIONS, 1):
        t0 = time.perf_counter()
        try:
            content = fn(run)
        except _Skip as err:
            content = f"<p class='note'>Section left out: {html.escape(str(err))}</p>"
        except Exception as err:  # noqa: BLE001 - one figure that fails must not lose the others
            content = (f"<p class='note'>Section could not be drawn: "
                       f"{html.escape(err.__class__.__name__)}: {html.escape(str(err))}</p>")
        timings[title] = time.perf_counter() - t0
        body.append(f"<section id='s{n}'><h2>{n}. {html.escape(title)}</h2>{content}</section>")
    head = _header(run)
    name = run.dataset.parent.name or str(run.dataset)
    doc = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
           f"<title>lpguide run report: {html.escape(name)}</title><style>{_CSS}</style></head><body>"
           f"<h1>lpguide run report: {html.escape(name)}</h1>{head}{''.join(body)}"
           f"<p class='note'>Built in {sum(timings.values()):.1f} s.</p></body></html>\n")
    return doc, timings


def write_report(dataset_dir: str | Path, results_dir: str | Path, mri_dir: str | Path,
                 metrics: dict | None, out_html: str | Path) -> Path:
    """Write the self-contained html report of one run; returns its path.

    Parameters
    ----------
    dataset_dir : the recorded dataset (``images/``, ``poses.csv``, ``session.json``; a
        ``truth/`` sidecar when simulated).
    results_dir : the pipeline's output folder (:func:`lpguide.pipeline.process`).
    mri_dir : the folder with ``mri/`` (DICOM) and ``landmarks.json``, or the DICOM folder.
    metrics : the run's scores (:func:`lpguide.evaluation.score`), or None / {} when unscored.
    out_html : where to write; written to a temporary file beside it, then renamed.
    """
    out = Path(out_html)
    doc, _ = build_html(dataset_dir, results_dir, mri_dir, metrics, relative_to=out.parent)
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(out, doc)


def report_run_dir(run_dir: str | Path) -> Path:
    """``RUN_DIR/report.html`` from ``RUN_DIR/{dataset,results,metrics.json}`` (``lpguide run``)."""
    run_dir = Path(run_dir)
    dataset = run_dir / "dataset"
    if dataset.is_dir() and output_kind(run_dir) != "run":
        raise InputError(run_dir, "not a folder written by `lpguide run` (no run marker): its "
                                  "report.html is not replaced")
    if not dataset.is_dir():
        raise InputError(run_dir, "no dataset/ folder (expected a folder written by `lpguide run`)")
    mri_dir = dataset / "phantom"
    try:
        rel = (json.loads((dataset / "session.json").read_text()).get("mri") or "")
        if rel and (dataset / rel).is_dir():
            mri_dir = (dataset / rel).parent if (dataset / rel).name == "mri" else dataset / rel
    except (OSError, ValueError):
        pass
    mpath = run_dir / "metrics.json"
    metrics = json.loads(mpath.read_text()) if mpath.is_file() else {}
    return write_report(dataset, run_dir / "results", mri_dir, metrics, run_dir / "report.html")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print("usage: python -m lpguide.report RUN_DIR   (writes RUN_DIR/report.html)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        out = report_run_dir(argv[0])
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    print(f"{out} ({out.stat().st_size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
