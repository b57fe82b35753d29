"""The page: header (facts, versions, scenario), the sections in order, the style sheet."""

from __future__ import annotations

import datetime as _dt
import html
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lpguide.dataset import open_dataset
from lpguide.errors import InputError
from lpguide.integrity.reference import probe_only
from lpguide.report.clouds import section_clouds
from lpguide.report.edges import section_edges
from lpguide.report.iou import section_iou
from lpguide.report.montage import section_montage
from lpguide.report.run import (
    RunData,
    Skip,
)
from lpguide.report.safety import section_safety
from lpguide.report.table import section_table

# -----------------------------------------------------------------------------------------------
# header


def _versions(run: RunData) -> list[tuple[str, str]]:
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


def _header(run: RunData) -> str:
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

SECTIONS: list[tuple[str, Callable[[RunData], str]]] = [
    ("Safety: frames shown while wrong", section_safety),
    ("Dynamic frames: MRI slice and ultrasound (thesis Fig. 4.1)", section_montage),
    ("IoU per dynamic frame, before and after the local optimisation (thesis Fig. 4.2)", section_iou),
    ("Bone edge detection (thesis Figs. 3.5 and 3.2)", section_edges),
    ("Registered point clouds (thesis Fig. 3.8)", section_clouds),
    ("Errors against the truth and the targets", section_table),
]


def build_html(dataset_dir: str | Path, results_dir: str | Path, mri_dir: str | Path,
               metrics: dict | None, *, relative_to: str | Path | None = None,
               per_frame: dict | None = None, bone_mesh=None) -> tuple[str, dict[str, float]]:
    """The report's html text, and the seconds each section took (paths shown relative to
    ``relative_to`` when given; ``per_frame``: scoring's per-frame arrays, reused; ``bone_mesh``:
    the results' ``mri_bone.stl``, when already read)."""
    run = RunData(Path(dataset_dir), Path(results_dir), Path(mri_dir), dict(metrics or {}),
                  base=None if relative_to is None else Path(relative_to), per_frame=per_frame,
                  given_bone_mesh=bone_mesh)
    try:
        run.ds = probe_only(open_dataset(run.dataset))  # the cuff's markers, in world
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
        except Skip as err:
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
