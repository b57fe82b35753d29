"""IoU per dynamic frame, before and after the local optimisation (thesis Fig. 4.2)."""

from __future__ import annotations

import numpy as np

from lpguide.report.pictures import (
    fig_block,
    fig_tag,
    figure,
)
from lpguide.report.run import (
    THESIS,
    RunData,
)


def section_iou(run: RunData) -> str:
    d = run.iou()
    pairs = [("ultrasound vs MRI (thesis)", "iou_before", "iou_after")]
    if "iou_truth_before" in d:
        pairs.append(("true bone vs MRI", "iou_truth_before", "iou_truth_after"))
    fig = figure(figsize=(4.2 * (len(pairs) + 1) + 1.5, 3.6))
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
    means = ", ".join(f"{k} mean {np.nanmean(d[k]):.3f}" for k in d
                      if k.startswith("iou_") and np.isfinite(d[k]).any())
    desc = ("How well the MRI bone matches the ultrasound in each dynamic frame, before (global "
            "registration alone) and after the local optimisation carried from frame to frame: "
            "the intersection over union of the bone-and-shadow masks (in each image column, the "
            "pixels at and below the bone). 1 means the MRI slice and the ultrasound agree exactly. "
            "Purple diamonds: the thesis' means (72.15 % before, 85.35 % after)."
            + (" Right of it, the same with the true bone instead of the ultrasound edges (how "
               "right the MRI slice really is)." if len(pairs) > 1 else "")
            + f" {n} frames scored ({means}).")
    return fig_block(desc, fig_tag(fig, "IoU box plots"))
