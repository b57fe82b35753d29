"""Safety: the frames shown while wrong (``lpguide.evaluation.safety``), frame by frame."""

from __future__ import annotations

import numpy as np

from lpguide.report.pictures import fig_block, fig_tag, figure
from lpguide.report.run import RunData, Skip


def section_safety(run: RunData) -> str:
    d = run.safety()
    m = run.metrics or {}
    margin = float(m.get("safety_margin_mm") or 2.0)
    x = np.asarray(d["dynamic_rows"])
    shown, unsafe = np.asarray(d["safety_shown"], bool), np.asarray(d["safety_unsafe"], bool)
    err = np.asarray(d["safety_target_error_mm"], float)
    fig = figure(figsize=(10, 3.4))
    ax = fig.subplots()
    ok = shown & ~unsafe
    ax.plot(x[ok], err[ok], "o", color="tab:green", ms=4, label="shown, within the margin")
    ax.plot(x[unsafe], np.minimum(err[unsafe], 50), "X", color="tab:red", ms=7, label="shown while wrong")
    if "predicted_error_mm" in d:
        ax.plot(x, d["predicted_error_mm"], "-", color="tab:blue", lw=1, label="predicted 95 % bound")
    top = max(3 * margin, float(np.nanmax(np.minimum(err, 50), initial=0)) * 1.1)
    ax.vlines(x[~shown], 0, top, color="0.85", lw=3, label="withheld", zorder=0)
    ax.axhline(margin, color="tab:red", ls="--", lw=1, label=f"margin {margin:g} mm")
    ax.set_ylim(0, top)
    ax.set_xlabel("dataset frame (dynamic sweep)")
    ax.set_ylabel("nearest-target error, mm")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=3, loc="upper right")
    fig.tight_layout()
    n_dyn = len(x)
    desc = (f"Each dynamic frame: withheld (grey) or shown; for a shown frame, how far its nearest "
            f"interspinous target lies from where it is drawn, carried into the true anatomy through "
            f"the frame's tracked and true poses. A shown frame is wrong when that error exceeds "
            f"{margin:g} mm or a drawn safe path crosses true bone (red). "
            f"{int(shown.sum())} of {n_dyn} frames shown, {int(unsafe.sum())} of them wrong; "
            f"availability {m.get('guidance_availability')} (after a warm-up of "
            f"{m.get('guidance_warm_up_frames')} frames); sampled drawn paths through bone: "
            f"{m.get('drawn_bone_path_fraction')}.")
    return fig_block(desc, fig_tag(fig, "safety per frame"))


__all__ = ["section_safety", "Skip"]
