"""Bone edge detection (thesis Figs. 3.5 and 3.2): the thesis method's stages and every detector on one frame."""

from __future__ import annotations

import html
import time

import numpy as np

from lpguide.imaging.edges import draw_rows
from lpguide.imaging.scoring import edge_scores
from lpguide.report.pictures import (
    crop_rows,
    gray_bgr,
    grid,
    img_tag,
    labelled,
)
from lpguide.report.run import (
    GREEN,
    RED,
    RunData,
    Skip,
)
from lpguide.report.table import fmt


def section_edges(run: RunData) -> str:
    from lpguide.imaging.edges import METHODS, detect_edges, thesis_debug_picture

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
    v0, v1 = crop_rows([truth] + [r.rows for r, _ in results.values()], h)
    if "thesis" in results:
        res = results["thesis"][0]
        tiles = []
        for stage, label in (("input", "input"), ("bright", "bright points"),
                             ("transition", "transition"), ("kept", "kept"), ("fit", "Gaussian fit"),
                             ("all", "all stages")):
            pic = thesis_debug_picture(img, res, stage=stage, radius=1)
            tiles.append(labelled(pic[v0:v1], label))
        parts.append("<h3>Thesis method, stage by stage (thesis Fig. 3.5)</h3>"
                     "<p>The thesis' detector on dataset frame " + str(i) + ", per image column: "
                     "the bright point (blue: the column's brightest pixel, if bright enough), the "
                     "transition point (green: where the mean intensity above exceeds the mean "
                     "below the most: bright echo over dark shadow), the point kept (red: the "
                     "bright point when it is near the transition, else the transition) and the "
                     "Gaussian-weighted fit across the columns with outliers rejected (red line; "
                     "yellow in the last panel, drawn over all stages). Depth band "
                     f"{v0}-{v1} px of {h}.</p>"
                     + img_tag(grid(tiles, len(tiles), gap=6), "thesis edge stages", width="100%"))
    else:
        notes.append("the thesis method is not available: its stages are not drawn")
    tiles = []
    for name, (res, ms) in results.items():
        pic = gray_bgr(img)
        draw_rows(pic, res.rows, RED, 3)
        draw_rows(pic, truth, GREEN, 1)
        tiles.append(labelled(pic[v0:v1], name))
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
        body = "".join("<tr>" + "".join(f"<td>{fmt(r.get(c), 3 if c != 'ms' else 1)}</td>" for c in cols)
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
                     + img_tag(grid(tiles, len(tiles), gap=6), "edge detector comparison", width="100%")
                     + f"<table class='small'><tr>{head}</tr>{body}</table>")
    if not parts:
        raise Skip("no edge detector ran")
    return "".join(parts) + "".join(f"<p class='note'>{html.escape(n)}</p>" for n in notes)
