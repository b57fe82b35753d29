"""Edge detectors on real frames against a hand annotation, beside the same detectors on twin frames.

Real frames: the two PLUS recordings in the shared data, each scored against the project's
annotation of it (:data:`ANNOTATIONS`, :mod:`lpguide.imaging.annotation`; procedure in
``annotations/README.md``), which must belong to that very file (SHA-256 checked) and names its
calibration (the pixel spacing): ``SpinePhantomFreehand`` (a spine phantom, all 21 frames,
0.085 x 0.079 mm/px) and ``BoneUltrasound_L14`` (real tissue over a rounded bone, every third
frame, 0.085 mm/px). Twin frames:
the seeded poses of the ``edges`` benchmark (:func:`experiments.bench.edges.make_frames`) at each
named appearance (:mod:`sim.ultrasound.appearance`; each on the anatomy it was fitted on), and
the twin made like a real recording (:data:`MATCHED`: its fitted appearance at its own gain and
probe orientation), scored against the twin's truth. Both by
:func:`lpguide.imaging.scoring.edge_scores` (in-plane distance to the other curve, tolerance 1 mm).

Per method: error (mean and 95th percentile), recall and precision against every annotated
polyline; the recall against the clear echoes only; and the median signed axial offset (detected
minus annotated row, mm; positive = deeper) over the columns where both exist, which shows how
much of the error is where on a thick echo a method puts the surface (the annotation marks the
echo's proximal boundary). ``dp, no onset`` is ``dp`` without the onset term and the skin band
that these frames asked for (:func:`lpguide.imaging.edges.dp.bone_score`), as it was before them;
``dp+contrast`` is ``dp`` with its depth-relative contrast term on (``contrast_lo``), ``dp+apex``
with its shadow-apex term (``apex_lo``). The annotation's repeatability:
a second pass over five frames (``SpinePhantomFreehand.bone.pass2.json``) scored against the
first, as if it were a detector. With ``--pictures`` it writes ``docs/edges_real.json`` and
``docs/edges_real_annotated.jpg`` (real frames: annotation green, detector yellow; twin frames:
truth green).

    lpguide bench --only edges-real [--quick] [--pictures]
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from experiments.bench.core import Context, Row
from experiments.bench.edges import _no_nan as _clean
from lpguide.errors import InputError
from lpguide.imaging.annotation import BoneAnnotation, load_annotation
from lpguide.imaging.edges import METHODS
from lpguide.imaging.scoring import edge_scores
from lpguide.io_utils import atomic_write
from lpguide.paths import REPO_ROOT

ROOT = REPO_ROOT
#: recording -> its annotation (each names its recording and calibration)
ANNOTATIONS = {
    "SpinePhantomFreehand": ROOT / "annotations" / "SpinePhantomFreehand.bone.json",
    "BoneUltrasound_L14": ROOT / "annotations" / "BoneUltrasound_L14.bone.json",
}
ANNOTATION = ANNOTATIONS["SpinePhantomFreehand"]
REPEAT = ROOT / "annotations" / "SpinePhantomFreehand.bone.pass2.json"
#: ``dp`` as it was before the real frames' two terms (4f01ef0): no onset, no skin band, 1.2 mm runs
NO_ONSET = {"onset_lo": 0.0, "skin_mm": 0.0, "min_run_mm": 1.2}
#: name -> (method of lpguide.imaging.edges.METHODS, keyword arguments)
VARIANTS: dict[str, tuple[str, dict]] = {
    "thesis": ("thesis", {}),
    "dp, no onset": ("dp", NO_ONSET),
    "dp": ("dp", {}),
    "dp+contrast": ("dp-contrast", {}),
    "dp+apex": ("dp", {"apex_lo": 0.5}),
    "canny": ("canny", {}),
    "threshold": ("threshold", {}),
}
APPEARANCES = ("ideal", "plus-fit", "spine-phantom-fit", "tissue-fit")
#: twin frames made like a real recording: column name -> (the recording, its fitted appearance,
#: the gains and probe orientations of the recording and the fit, the anatomy: ``appearance``
#: for the one the appearance was fitted on, ``dome`` for one rounded bone,
#: :func:`~experiments.bench.edges.make_dome_frames`)
MATCHED = {
    "matched to SpinePhantomFreehand": ("SpinePhantomFreehand", "spine-phantom-fit", (60,), ("horizontal",),
                                        "appearance"),
    # real tissue over one rounded bone: the spine's frames would compare anatomies, not appearances
    "matched to BoneUltrasound_L14": ("BoneUltrasound_L14", "tissue-fit", (60,), ("horizontal",), "dome"),
}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def annotated_frames(ann: BoneAnnotation) -> tuple[np.ndarray, tuple[float, float]]:
    """The frames of the recording ``ann`` was drawn on, (N, H, W) uint8, and their spacing (mm);
    an :class:`InputError` when the file is missing or is not the one annotated."""
    from lpguide.paths import shared_data_dir
    from lpguide.plus.device_set import image_to_probe
    from lpguide.plus.sequence import read_plus_sequence

    seq = shared_data_dir() / ann.source_file
    if not seq.is_file():
        raise InputError(seq, f"not found (the recording {ann.path.name} annotates)")
    if sha256(seq) != ann.source_sha256:
        raise InputError(seq, f"is not the file {ann.path.name} was drawn on (SHA-256 differs)")
    imgs = np.asarray(read_plus_sequence(seq).images)
    imgs = imgs[..., 0] if imgs.ndim == 4 else imgs
    if (imgs.shape[2], imgs.shape[1]) != ann.image_size_px:
        raise InputError(seq, f"frames are {imgs.shape[2]} x {imgs.shape[1]} px, the annotation's "
                              f"{ann.image_size_px[0]} x {ann.image_size_px[1]}")
    if max(ann.frame_indices) >= len(imgs):
        raise InputError(seq, f"has {len(imgs)} frames; the annotation has frame {max(ann.frame_indices)}")
    xml = ann.meta["source"].get("calibration")
    if not isinstance(xml, str) or not (shared_data_dir() / xml).is_file():
        raise InputError(ann.path, f"source.calibration {xml!r} is not a device-set XML in the shared data")
    _, spacing = image_to_probe(shared_data_dir() / xml)
    return imgs, (float(spacing[0]), float(spacing[1]))


def signed_offset_mm(est: np.ndarray, ref: np.ndarray, sv: float) -> float:
    """Median of (detected - reference) row over the columns where both exist, mm (+ = deeper)."""
    both = np.isfinite(est) & np.isfinite(ref)
    return float(np.median((est[both] - ref[both]) * sv)) if both.any() else float("nan")


def scores(est: np.ndarray, ref: np.ndarray, spacing: tuple[float, float],
           ref_clear: np.ndarray | None = None) -> dict:
    """``edge_scores`` of ``est`` against ``ref`` (N, W), its 95th percentile, the recall on
    ``ref_clear`` and the signed axial offset."""
    s = edge_scores(est, ref, spacing)
    out = {k: s[k] for k in ("edge_error_mm_mean", "edge_error_mm_median", "edge_error_mm_p95",
                             "edge_recall", "edge_precision", "n_true", "n_detected")}
    if ref_clear is not None:
        out["edge_recall_clear_echoes"] = edge_scores(est, ref_clear, spacing)["edge_recall"]
    out["signed_axial_offset_mm_median"] = signed_offset_mm(est, ref, spacing[1])
    return out


def detect(frames, spacing, variant: str) -> np.ndarray:
    method, kw = VARIANTS[variant]
    return np.stack([METHODS[method](np.ascontiguousarray(f), spacing, **kw).rows for f in frames])


def real_scores(ann: BoneAnnotation, imgs: np.ndarray, spacing) -> tuple[dict, dict]:
    """Every variant on the annotated frames; returns the scores and the detected rows."""
    idx = ann.frame_indices
    ref = np.stack([ann.rows(i) for i in idx])
    clear = np.stack([ann.rows(i, kinds=("echo",), confidences=("clear",)) for i in idx])
    found = {v: detect(imgs[idx], spacing, v) for v in VARIANTS}
    return {v: scores(e, ref, spacing, clear) for v, e in found.items()}, found


def repeatability(ann: BoneAnnotation, again: BoneAnnotation, spacing) -> dict:
    """The second pass scored against the first on the frames both have (echo polylines)."""
    idx = [i for i in again.frame_indices if i in ann.frames]
    first = np.stack([ann.rows(i, kinds=("echo",)) for i in idx])
    second = np.stack([again.rows(i, kinds=("echo",)) for i in idx])
    return {"frames": idx, **scores(second, first, spacing)}


def twin_scores(n: int, seed: int, appearance: str, anatomy: str = "appearance", **how) -> tuple[dict, list]:
    """Every variant on ``n`` seeded twin frames of ``appearance`` against the truth (``how``:
    :func:`~experiments.bench.edges.make_frames`' gains and orientations; ``anatomy`` ``dome``:
    :func:`~experiments.bench.edges.make_dome_frames`' rounded bone, transverse, instead)."""
    from experiments.bench.edges import make_dome_frames, make_frames

    if anatomy == "dome":
        frames, _ = make_dome_frames(n, seed, appearance, gains=how.get("gains", (60,)))
    else:
        frames, _ = make_frames(n, seed, False, appearance, **how)
    true = np.stack([f.bone_surface_px for f in frames])
    spacing = frames[0].pixel_spacing_mm
    out = {v: scores(detect([f.bmode for f in frames], spacing, v), true, spacing) for v in VARIANTS}
    return out, frames


def bench_edges_real(ctx: Context) -> tuple[list[Row], dict]:
    """Every edge detector on the annotated real frames beside the twin's frames."""
    real, found, anns, frames = {}, {}, {}, {}
    for name, path in ANNOTATIONS.items():
        anns[name] = load_annotation(path)
        frames[name] = annotated_frames(anns[name])
        real[name], found[name] = real_scores(anns[name], *frames[name])
    spine = anns["SpinePhantomFreehand"]
    rep = repeatability(spine, load_annotation(REPEAT), frames["SpinePhantomFreehand"][1]) \
        if REPEAT.is_file() else None
    n = ctx.size("edges_frames")
    twin, twin_frames = {}, {}
    for a in APPEARANCES:
        twin[a], twin_frames[a] = twin_scores(n, ctx.seed + 1, a)
    for col, (_, a, gains, orientations, anatomy) in MATCHED.items():
        twin[col], twin_frames[col] = twin_scores(n, ctx.seed + 1, a, anatomy, gains=gains,
                                                  orientations=orientations)
    rows = []
    for name, r_all in real.items():
        for v in VARIANTS:
            r, t = r_all[v], twin["ideal"][v]
            rows += [Row("edges-real", f"{name} {v}: error, mean", r["edge_error_mm_mean"], "mm",
                         "twin (ideal)", t["edge_error_mm_mean"], n=len(anns[name].frames), ratio=False),
                     Row("edges-real", f"{name} {v}: recall", r["edge_recall"], "",
                         "twin (ideal)", t["edge_recall"], higher_is_better=True, ratio=False),
                     Row("edges-real", f"{name} {v}: precision", r["edge_precision"], "",
                         "twin (ideal)", t["edge_precision"], higher_is_better=True, ratio=False)]
    for col, (rec, *_rest) in MATCHED.items():
        t, r = twin[col]["dp"], real[rec]["dp"]
        rows += [Row("edges-real", f"twin {col} dp: error, mean", t["edge_error_mm_mean"], "mm",
                     f"real {rec}", r["edge_error_mm_mean"], n=n, ratio=False),
                 Row("edges-real", f"twin {col} dp: recall", t["edge_recall"], "",
                     f"real {rec}", r["edge_recall"], higher_is_better=True, ratio=False)]
    if rep:
        rows.append(Row("edges-real", "annotation second pass vs first, mean distance",
                        rep["edge_error_mm_mean"], "mm", n=len(rep["frames"]), ratio=False))
    dp_twin = twin["ideal"]["dp"]["edge_error_mm_mean"]
    out = {
        "annotations": {k: str(p.relative_to(ROOT)) for k, p in ANNOTATIONS.items()},
        "frames_real": {k: len(a.frames) for k, a in anns.items()}, "frames_twin": n,
        "seed_twin": ctx.seed + 1,
        "spacing_real_mm": {k: list(f[1]) for k, f in frames.items()}, "tolerance_mm": 1.0,
        "variants": VARIANTS, "real": real, "twin": twin, "annotation_repeatability": rep,
        "dp_twin_over_real_error": {k: dp_twin / r["dp"]["edge_error_mm_mean"]
                                    for k, r in real.items() if r["dp"]["edge_error_mm_mean"]},
        # the sim-to-real target: a twin made like the recording, against that recording
        "dp_matched_twin_over_real_error": {
            col: twin[col]["dp"]["edge_error_mm_mean"] / real[rec]["dp"]["edge_error_mm_mean"]
            for col, (rec, *_rest) in MATCHED.items() if real[rec]["dp"]["edge_error_mm_mean"]},
        "matched": {col: {"recording": rec, "appearance": a, "gains": list(g), "orientations": list(o),
                          "anatomy": anat} for col, (rec, a, g, o, anat) in MATCHED.items()},
        "targets": {"real_error_mm_mean_max": 0.5, "real_recall_min": 0.9,
                    "twin_error_within_of_real": 0.3},
        "markdown": markdown_table(real, twin),
    }
    if ctx.pictures:
        atomic_write(ROOT / "docs" / "edges_real.json", json.dumps(_clean(out), indent=2) + "\n")
        _picture(anns, frames, found, twin_frames, ROOT / "docs" / "edges_real_annotated.jpg")
    return rows, _clean(out)


def markdown_table(real: dict, twin: dict) -> str:
    """Per recording and variant: error mean / p95, recall and precision on its real frames, the
    same variant on each twin appearance (:data:`APPEARANCES`), and on the twin matched to that
    recording (:data:`MATCHED`; "-" when it has none)."""
    def f(x, d=2):
        return "-" if x is None or not np.isfinite(x) else f"{x:.{d}f}"

    def cell(t: dict | None) -> str:
        if t is None:
            return "-"
        return f"{f(t['edge_error_mm_mean'])} / {f(t['edge_recall'])} / {f(t['edge_precision'])}"

    plain = [a for a in twin if a not in MATCHED]
    matched_of = {rec: col for col, (rec, *_rest) in MATCHED.items() if col in twin}
    head = ("| recording | method | real: error mean / p95 (mm) | real: recall (clear echoes) | "
            "real: precision | real: axial offset (mm) | " + " | ".join(
                f"twin {a}: error / recall / precision" for a in plain)
            + " | twin matched to the recording: error / recall / precision |")
    lines = [head, "|" + " --- |" * (7 + len(plain))]
    for name, per in real.items():
        for v, r in per.items():
            cells = [name, v, f"{f(r['edge_error_mm_mean'])} / {f(r['edge_error_mm_p95'])}",
                     f"{f(r['edge_recall'])} ({f(r['edge_recall_clear_echoes'])})",
                     f(r["edge_precision"]), f(r["signed_axial_offset_mm_median"])]
            cells += [cell(twin[a][v]) for a in plain]
            cells.append(cell(twin[matched_of[name]][v]) if name in matched_of else "-")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _draw_rows(img: np.ndarray, rows: np.ndarray, color, fx: float, fy: float) -> None:
    for u in np.flatnonzero(np.isfinite(rows)):
        cv2.circle(img, (int(u * fx), int(rows[u] * fy)), 1, color, -1)


def _tile(gray: np.ndarray, spacing, width: int, curves, label: str) -> np.ndarray:
    """``gray`` at square pixels, ``width`` columns wide, with ``curves`` [(rows, color)] on it."""
    su, sv = spacing
    fx = width / gray.shape[1]
    fy = fx * sv / su
    pic = cv2.cvtColor(cv2.resize(np.ascontiguousarray(gray), (width, int(gray.shape[0] * fy)),
                                  interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)
    for rows, color in curves:
        _draw_rows(pic, rows, color, fx, fy)
    cv2.putText(pic, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1, cv2.LINE_AA)
    return pic


def _picture(anns, frames, found, twin_frames, path: Path) -> None:
    """Per recording, four annotated frames (cropped to the B-mode region) with the annotation
    and dp, and dp without its onset term above them (``dp, no onset``); then the twin's first
    frames of each appearance with truth and dp."""
    green, yellow, magenta = (0, 255, 0), (0, 255, 255), (255, 0, 255)
    rows_out = []
    for name, ann in anns.items():
        imgs, spacing = frames[name]
        nz = (imgs > 0).any(axis=0)
        r1 = int(np.flatnonzero(nz.any(axis=1))[-1])
        c0, c1 = (int(x) for x in np.flatnonzero(nz.any(axis=0))[[0, -1]])
        idx = ann.frame_indices
        show = [idx[k] for k in np.linspace(0, len(idx) - 1, 4).round().astype(int)]
        variants = (("dp, no onset", magenta), ("dp", yellow))
        for v, color in variants:
            tiles = []
            for i in show:
                k = idx.index(i)
                sl = slice(c0, c1 + 1)
                tiles.append(_tile(imgs[i][: r1 + 1, sl], spacing, 300,
                                   [(ann.rows(i)[sl], green), (found[name][v][k][sl], color)],
                                   f"{name[:12]} {i}: {v}"))
            rows_out.append(np.hstack(tiles))
    twin_tiles = []
    for a, tf in twin_frames.items():  # the first frame of each twin
        for f in tf[:1]:
            d = METHODS["dp"](f.bmode, f.pixel_spacing_mm).rows
            twin_tiles.append(_tile(f.bmode, f.pixel_spacing_mm, 300,
                                    [(f.bone_surface_px, green), (d, yellow)], f"twin {a}: dp"))
    rows_out.append(np.hstack(twin_tiles[:4]))
    if len(twin_tiles) > 4:
        rows_out.append(np.hstack(twin_tiles[4:]))
    w = max(r.shape[1] for r in rows_out)
    rows_out = [np.pad(r, ((0, 4), (0, w - r.shape[1]), (0, 0))) for r in rows_out]
    ok, buf = cv2.imencode(".jpg", np.vstack(rows_out), [cv2.IMWRITE_JPEG_QUALITY, 88])
    if ok:
        atomic_write(path, buf.tobytes())
