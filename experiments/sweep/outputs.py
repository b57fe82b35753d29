"""A sweep's outputs: the table (CSV, Parquet), the plots and the self-contained report."""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

from experiments.sweep.spec import MAIN_METRICS, SEED_AXIS, Sweep, is_timing_key
from lpguide.io_utils import (
    atomic_output_dir,
    atomic_write,
)

# --------------------------------------------------------------------------------------------------
# the table, the plots and the report


def flatten_metrics(metrics: dict, prefix: str = "") -> dict[str, Any]:
    """Scalar metrics with nested dicts flattened as ``key.subkey``; lists are left out."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, name + "."))
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[name] = v
    return out


def _table_value(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def results_table(sweep: Sweep, results: list[dict]):
    """One row per run: run_id, status, error, the axis values (dotted keys), every scalar metric."""
    import pandas as pd

    by_id = {r["run_id"]: r for r in results}
    rows = []
    for run in sweep.runs:
        r = by_id[run.run_id]
        row = {"run_id": run.run_id, "status": r["status"], "error": r.get("error")}
        row.update({k: _table_value(run.values[k]) for k in sweep.axis_keys})
        row.update(flatten_metrics(r.get("metrics") or {}))
        rows.append(row)
    columns = ["run_id", "status", "error", *sweep.axis_keys]
    df = pd.DataFrame(rows)
    for c in columns:
        if c not in df:
            df[c] = None
    df = df[columns + [c for c in df.columns if c not in columns]]
    df["error"] = df["error"].astype(object)
    return df


def write_table(df, out: Path) -> None:
    """``out/results.csv`` and ``out/results.parquet``, each written completely or not at all."""
    atomic_write(out / "results.csv", lambda p: df.to_csv(p, index=False))
    atomic_write(out / "results.parquet", lambda p: df.to_parquet(p, index=False))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def plot_metrics(sweep: Sweep, df, plots_dir: Path) -> list[Path]:
    """The plots (:func:`draw_plots`) as one folder, replaced whole: ``plots_dir`` holds the new
    set or the previous one, never a mix, and nothing else in it is ever deleted."""
    with atomic_output_dir(plots_dir, "sweep-plots") as tmp:
        drawn = draw_plots(sweep, df, tmp)
    return [plots_dir / p.name for p in drawn]


def draw_plots(sweep: Sweep, df, plots_dir: Path) -> list[Path]:
    """One PNG per main metric: a panel per axis, mean over the other axes and seeds with the spread.

    Grid sweeps: the line is the mean over all runs at each axis value, the light band their min-max,
    the dark band +-1 std over seeds (averaged over the other axes). Random sweeps: one point per
    draw (mean over seeds) with the seeds' min-max as error bars.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import pandas as pd

    axes = [k for k in sweep.axis_keys if k != SEED_AXIS]
    if not axes or df.empty:
        return []
    usable = df[df["status"].isin(["ok", "skipped"])]
    paths = []
    for metric in MAIN_METRICS:
        if metric not in usable or pd.to_numeric(usable[metric], errors="coerce").notna().sum() == 0:
            continue
        fig, panels = plt.subplots(1, len(axes), figsize=(3.6 * len(axes) + 0.6, 3.2), sharey=True,
                                   squeeze=False)
        for ax, key in zip(panels[0], axes):
            d = usable[[key, metric] + ([SEED_AXIS] if SEED_AXIS in usable else [])].copy()
            d[metric] = pd.to_numeric(d[metric], errors="coerce")
            d = d.dropna(subset=[metric])
            numeric_x = all(_is_number(v) for v in d[key])
            order = sorted(d[key].unique(), key=lambda v: (v if numeric_x else str(v)))
            xs = np.array(order, dtype=float) if numeric_x else np.arange(len(order), dtype=float)
            if sweep.mode == "random":
                others = [k for k in axes if k in usable]
                per_draw = usable.assign(**{metric: pd.to_numeric(usable[metric], errors="coerce")})
                g = per_draw.groupby(others, dropna=False)[metric].agg(["mean", "min", "max"]).reset_index()
                gx = g[key].map({v: x for v, x in zip(order, xs)}).astype(float)
                ax.errorbar(gx, g["mean"], yerr=[(g["mean"] - g["min"]).clip(lower=0), (g["max"] - g["mean"]).clip(lower=0)], fmt="o",
                            ms=4, capsize=2, color="C0", label="mean over seeds (min-max)")
            else:
                g = d.groupby(key)[metric].agg(["mean", "min", "max"]).reindex(order)
                ax.fill_between(xs, g["min"], g["max"], color="C0", alpha=0.15, label="min-max (all runs)")
                if SEED_AXIS in d and d[SEED_AXIS].nunique() > 1:
                    others = [k for k in axes if k in usable]  # seed std per configuration, then its mean
                    cfg = usable.assign(**{metric: pd.to_numeric(usable[metric], errors="coerce")})
                    std = cfg.groupby(others, dropna=False)[metric].std().reset_index()
                    sd = std.groupby(key)[metric].mean().reindex(order)
                    ax.fill_between(xs, g["mean"] - sd, g["mean"] + sd, color="C0", alpha=0.35,
                                    label="mean +- seed std")
                ax.plot(xs, g["mean"], "o-", color="C0", ms=4, label="mean")
            if not numeric_x:
                ax.set_xticks(xs, [str(v) for v in order], rotation=30)
            ax.set_xlabel(key)
            ax.grid(alpha=0.3)
        panels[0][0].set_ylabel(metric)
        panels[0][-1].legend(fontsize=7, loc="best")
        fig.suptitle(metric + (" (timing)" if is_timing_key(metric) else ""), fontsize=10)
        fig.tight_layout()
        path = plots_dir / f"{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def write_report(sweep: Sweep, df, plots: list[Path], out: Path) -> Path:
    """``out/report.html``: the sweep description and file, the table and the plots (embedded)."""
    import base64

    counts = df["status"].value_counts().to_dict() if not df.empty else {}
    summary = ", ".join(f"{v} {k}" for k, v in counts.items())
    table = df.to_html(index=False, na_rep="", float_format=lambda x: f"{x:.4g}", border=0,
                       classes="runs", escape=True)
    figs = "\n".join(
        f'<figure><img alt="{html.escape(p.stem)}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"></figure>' for p in plots)
    timing = ", ".join(c for c in df.columns if is_timing_key(c))
    name = sweep.path.name if sweep.path else "sweep"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>lpguide sweep: {html.escape(name)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
pre {{ background: #f4f4f4; padding: 0.6em; }}
.scroll {{ overflow-x: auto; max-height: 40em; }}
table.runs {{ border-collapse: collapse; font-size: 0.78em; }}
table.runs td, table.runs th {{ padding: 2px 6px; border-bottom: 1px solid #ddd; white-space: nowrap; }}
figure img {{ max-width: 100%; }}
</style></head><body>
<h1>lpguide sweep: {html.escape(name)}</h1>
<p>{html.escape(sweep.description or "")}</p>
<p>{len(sweep.runs)} runs ({html.escape(sweep.mode)}; axes {html.escape(", ".join(sweep.axis_keys) or "none")}):
{html.escape(summary)}. Timing columns (machine dependent): {html.escape(timing or "none")}.</p>
<h2>Sweep file</h2>
<pre>{html.escape(sweep.text)}</pre>
<h2>Plots</h2>
{figs or "<p>no plots (no axis besides the seed, or no finished run)</p>"}
<h2>Runs</h2>
<div class="scroll">{table}</div>
</body></html>
"""
    path = out / "report.html"
    atomic_write(path, page)
    return path


def build_outputs(sweep: Sweep, results: list[dict], out: Path):
    """Write the table (CSV, Parquet), the plots and report.html; returns the table."""
    df = results_table(sweep, results)
    write_table(df, out)
    plots = plot_metrics(sweep, df, out / "plots")
    write_report(sweep, df, plots, out)
    return df
