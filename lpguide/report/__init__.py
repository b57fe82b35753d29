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

Modules: :mod:`.run` (the run's files, loaded once), :mod:`.pictures`, one per section
(:mod:`.montage`, :mod:`.iou`, :mod:`.edges`, :mod:`.clouds`, :mod:`.table`) and :mod:`.page`.
Imports lpguide's pipeline, evaluation and MRI modules; never sim.
"""

from __future__ import annotations

import json
from pathlib import Path

from lpguide.errors import InputError
from lpguide.io_utils import atomic_write, output_kind
from lpguide.report.page import build_html

__all__ = ["build_html", "report_run_dir", "write_report"]


def write_report(dataset_dir: str | Path, results_dir: str | Path, mri_dir: str | Path,
                 metrics: dict | None, out_html: str | Path, *, per_frame: dict | None = None,
                 bone_mesh=None) -> Path:
    """Write the self-contained html report of one run; returns its path.

    Parameters
    ----------
    dataset_dir : the recorded dataset (``images/``, ``poses.csv``, ``session.json``; a
        ``truth/`` sidecar when simulated).
    results_dir : the pipeline's output folder (:func:`lpguide.pipeline.process`).
    mri_dir : the folder with ``mri/`` (DICOM) and ``landmarks.json``, or the DICOM folder.
    metrics : the run's scores (:func:`lpguide.evaluation.score`), or None / {} when unscored.
    out_html : where to write; written to a temporary file beside it, then renamed.
    per_frame : the per-frame scores of :func:`lpguide.evaluation.score_run` (reused, not
        computed again).
    bone_mesh : :attr:`lpguide.evaluation.Scores.bone_mesh` (the MRI bone, read once for both;
        its ray-casting scene is scoring's too, :meth:`lpguide.geometry.raycast.MeshScene.shared`).
    """
    out = Path(out_html)
    doc, _ = build_html(dataset_dir, results_dir, mri_dir, metrics, relative_to=out.parent,
                        per_frame=per_frame, bone_mesh=bone_mesh)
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
