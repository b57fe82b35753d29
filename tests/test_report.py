"""The run report: one self-contained html file with every section, robust to missing inputs."""

import json
import re

import numpy as np
import pytest

SECTION_IDS = ["s1", "s2", "s3", "s4", "s5"]


@pytest.fixture(scope="module")
def run_dir(small_run):
    """One small run (ssm-mean, 8 dynamic frames, coarse MRI) as ``lpguide run`` writes it."""
    return small_run[1]


@pytest.fixture(scope="module")
def report(run_dir):
    """RUN_DIR/report.html built by the module entry (``python -m lpguide.report RUN_DIR``)."""
    from lpguide.report.__main__ import main

    (run_dir / "report.html").unlink(missing_ok=True)
    assert main([str(run_dir)]) == 0
    return (run_dir / "report.html").read_text()


def _assert_self_contained(doc: str) -> None:
    srcs = re.findall(r"""\bsrc\s*=\s*["']?([^"' >]+)""", doc)
    assert srcs and all(s.startswith("data:image/") for s in srcs), [s[:40] for s in srcs]
    assert "<link" not in doc and "<script" not in doc
    assert not re.search(r"""url\(\s*['"]?(?!data:)""", doc)


@pytest.mark.shared_data
@pytest.mark.slow
def test_report_is_self_contained_with_every_section(report, run_dir):
    """The report embeds its pictures, has all five sections drawn, and is written atomically."""
    _assert_self_contained(report)
    for sid in SECTION_IDS:
        assert f"<section id='{sid}'>" in report, sid
    assert "could not be drawn" not in report and "left out" not in report
    assert len(re.findall(r'src="data:image/(?:png|jpeg);base64,', report)) >= 5
    for text in ["Fig. 4.1", "Fig. 4.2", "Fig. 3.5", "Fig. 3.2", "Fig. 3.8", "tre_mm_median",
                 "72.15 %", "85.35 %", "software versions", "scenario (dataset/truth/scenario.yaml)"]:
        assert text in report, text
    assert re.search(r"tre_mm_median</code></td><td class='num'>[^<]+</td><td>mm</td>", report)
    assert "✔ pass" in report or "✘ fail" in report
    assert not list(run_dir.glob(".report.html.partial*"))


@pytest.mark.shared_data
@pytest.mark.slow
def test_per_frame_iou_matches_the_scored_means(run_dir):
    """evaluation.iou_per_frame gives the per-frame values whose means score() reports."""
    from lpguide.evaluation import iou_per_frame

    d = iou_per_frame(run_dir / "dataset", run_dir / "results")
    m = json.loads((run_dir / "metrics.json").read_text())
    assert len(d["dynamic_rows"]) == m["n_frames_dynamic"]
    for key in ["iou_before", "iou_after", "iou_truth_before", "iou_truth_after"]:
        assert np.nanmean(d[key]) == pytest.approx(m[f"{key}_mean"], abs=1e-4), key


@pytest.mark.shared_data
@pytest.mark.slow
def test_report_without_truth_overlays_or_metrics(run_dir, tmp_path):
    """A real recording (no truth sidecar, no overlays, unscored) still gives a report, with notes."""
    from lpguide.report import write_report

    ds = tmp_path / "dataset"
    ds.mkdir()
    for p in (run_dir / "dataset").iterdir():
        if p.name != "truth":
            (ds / p.name).symlink_to(p)
    res = tmp_path / "results"
    res.mkdir()
    for p in (run_dir / "results").iterdir():
        if p.name != "overlay":
            (res / p.name).symlink_to(p)
    out = write_report(ds, res, ds / "phantom", {}, tmp_path / "report.html")
    doc = out.read_text()
    _assert_self_contained(doc)
    for sid in SECTION_IDS:
        assert f"<section id='{sid}'>" in doc, sid
    assert "could not be drawn" not in doc
    assert "no truth sidecar" in doc  # the edge comparison goes without the true edge
    assert "no pipeline overlay" in doc  # the montage draws the region mask itself
    assert "Section left out: no metrics" in doc
    assert "No scenario file" in doc
    assert "true bone vs MRI" not in doc  # the IoU section without the truth variant


def test_error_table_marks_targets():
    """The error table gives units from key names, the thesis' figures and pass/fail per target."""
    from pathlib import Path

    from lpguide.report.run import RunData
    from lpguide.report.table import section_table

    run = RunData(Path("nowhere"), Path("nowhere"), Path("nowhere"),
               {"iou_before_mean": 0.8, "tre_mm_median": 1.2, "tre_mm_p95": 3.5, "frame_ms_p95": None,
                "rotation_error_deg": 0.1, "registration_s": 2.0, "tre_mm_per_target": {"L3/L4": 0.4},
                "n_frames_dynamic": 8})
    doc = section_table(run)
    rows = {m[0]: m for m in re.findall(r"<code>([^<]+)</code></td><td class='num'>([^<]*)</td><td>([^<]*)</td>"
                                        r"<td class='num'>([^<]*)</td><td>([^<]*)</td><td class='[a-z]*'>([^<]*)</td>", doc)}
    assert rows["tre_mm_median"][2:] == ("mm", "", "≤ 1.5", "✔ pass")
    assert rows["tre_mm_p95"][5] == "✘ fail"
    assert rows["frame_ms_p95"][5] == "no value"
    assert rows["iou_before_mean"][3] == "72.15 %"
    assert rows["rotation_error_deg"][2] == "deg" and rows["registration_s"][2] == "s"
    assert rows["tre_mm_per_target[L3/L4]"][2] == "mm" and rows["n_frames_dynamic"][2] == "count"
