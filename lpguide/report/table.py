"""The error table: every scalar of ``metrics.json`` beside the thesis and the project's targets."""

from __future__ import annotations

import html
from typing import Any

import numpy as np

from lpguide.report.run import (
    TARGETS,
    THESIS,
    RunData,
    Skip,
)


def _unit(key: str) -> str:
    tokens = key.split("[")[0].split("_")
    for tok, unit in (("mm", "mm"), ("deg", "deg"), ("ms", "ms"), ("s", "s"), ("mm2", "mm²")):
        if tok in tokens:
            return unit
    if key.startswith("n_") or key.endswith(("_hits", "_count")):
        return "count"
    return "fraction"


def fmt(x: Any, nd: int = 4) -> str:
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


def section_table(run: RunData) -> str:
    items = _flatten(run.metrics or {})
    if not items:
        raise Skip("no metrics (the run was not scored against a truth sidecar)")
    rows = []
    n_pass = n_fail = 0
    for k, v in items:
        unit = _unit(k)
        val = fmt(v)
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
