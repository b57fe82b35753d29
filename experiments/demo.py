"""The demo (``lpguide demo``): the default scenario end to end, measured against the truth.

Simulate the default scenario (kyoto-lp2a phantom, its MRI as DICOM, the registration sweep and 44
dynamic frames through the real recorder), run the pipeline on the dataset (MRI segmentation,
bone edges, ultrasound cloud, registration, per-frame local optimisation) and score it against the
truth sidecar; the segmented MRI bone surface is also scored against the phantom's true bone.
"""

from __future__ import annotations

import resource
import time
from pathlib import Path

from lpguide.paths import SCENARIOS_DIR


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


ROWS = [
    ("tre_mm_median", "TRE at interspinous targets after registration, median", "mm"),
    ("tre_mm_p95", "TRE after registration, 95th percentile", "mm"),
    ("tre_mm_median_after_local", "TRE over dynamic frames after local optimisation, median", "mm"),
    ("tre_image_mm_median_before_local", "target error in the image (what the overlay shows), before local", "mm"),
    ("tre_image_mm_median_after_local", "target error in the image, after local", "mm"),
    ("rotation_error_deg", "registration rotation error", "deg"),
    ("iou_before_mean", "IoU US vs MRI-slice bone masks, before local (thesis 72.15%)", ""),
    ("iou_after_mean", "IoU after local optimisation (thesis 85.35%)", ""),
    ("iou_truth_after_mean", "IoU MRI-slice vs true bone mask, after local", ""),
    ("overlay_dice_mean", "safe region drawn vs drawn with the true transform, Dice", ""),
    ("needle_target_error_mm", "recommended path's end vs the true target", "mm"),
    ("needle_bone_hits", "recommended paths hitting true bone", ""),
    ("n_frames_withheld", "dynamic frames with guidance withheld", ""),
    ("unsafe_frames_shown", "frames shown while wrong (target > 2 mm off or a drawn path through bone)", ""),
    ("guidance_availability", "frames shown / dynamic frames after the warm-up", ""),
    ("shown_target_error_mm_p95", "nearest-target error over shown frames, 95th percentile", "mm"),
    ("predicted_error_calibration", "shown frames within the predicted 95% bound", ""),
    ("edge_error_mm_mean", "bone edge error vs true surface, mean", "mm"),
    ("edge_recall", "bone edge recall", ""),
    ("edge_precision", "bone edge precision", ""),
    ("mri_surface_assd_mm", "segmented MRI bone vs true bone, mean surface distance", "mm"),
    ("mri_surface_p95_mm", "segmented MRI bone vs true bone, 95th percentile", "mm"),
    ("frame_ms_p50", "time per dynamic frame, median", "ms"),
    ("frame_ms_p95", "time per dynamic frame, 95th percentile", "ms"),
    ("total_s", "demo wall time", "s"),
    ("peak_rss_mb", "peak memory", "MiB"),
]


def run_demo(out: Path, scenario: Path | None = None) -> dict:
    """Run the demo into ``out`` (one unit, :func:`experiments.run.run_scenario`); returns the
    metrics (the segmented MRI bone's surface error among them), with the wall time and the peak
    memory."""
    from experiments.run import run_scenario

    t0 = time.perf_counter()
    scenario = scenario or SCENARIOS_DIR / "default.yaml"

    def cost(run: Path) -> dict:
        """Wall time and memory so far."""
        return {"total_s": round(time.perf_counter() - t0, 1), "peak_rss_mb": round(peak_rss_mb(), 1)}

    # one unit: out/ holds this demo's dataset, results, metrics and report, or the previous ones
    return run_scenario(scenario, out, extra_metrics=cost)


def format_summary(metrics: dict, scenario_name: str, out: Path) -> str:
    """The demo's summary table (the rows of :data:`ROWS`)."""
    w = max(len(r[1]) for r in ROWS)
    lines = [f"\nlpguide demo: {scenario_name} -> {out}"]
    for key, label, unit in ROWS:
        v = metrics.get(key)
        text = "n/a" if v is None else (f"{100 * v:.1f} %" if unit == "" and isinstance(v, float) and v <= 1 else f"{v} {unit}")
        lines.append(f"  {label:<{w}}  {text}")
    return "\n".join(lines)
