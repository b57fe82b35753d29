"""Hand annotations of real frames (lpguide/imaging/annotation.py), the project's own annotation of
the PLUS spine-phantom sequence, the picture tool that made it (experiments/annotate.py) and the
benchmark that scores detectors against it (experiments/bench/edges_real.py)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lpguide.errors import InputError
from lpguide.imaging.annotation import FORMAT, load_annotation
from lpguide.paths import REPO_ROOT

ANNOTATION = REPO_ROOT / "annotations" / "SpinePhantomFreehand.bone.json"
PASS2 = REPO_ROOT / "annotations" / "SpinePhantomFreehand.bone.pass2.json"
L14 = REPO_ROOT / "annotations" / "BoneUltrasound_L14.bone.json"


def _doc(frames, size=(100, 80)):
    return {"format": FORMAT, "source": {"file": "x/y.mha", "sha256": "AB" * 32, "image_size_px": list(size)},
            "frames": frames}


def _write(tmp_path, doc, name="a.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def test_polylines_become_one_row_per_column_and_the_shallower_wins(tmp_path):
    p = _write(tmp_path, _doc([
        {"frame": 0, "segments": [
            {"kind": "echo", "confidence": "clear", "points": [[10, 20], [20, 30]]},
            {"kind": "shadow-apex", "confidence": "uncertain", "points": [[18, 10], [25, 10]]}]},
        {"frame": 3, "segments": []}]))
    a = load_annotation(p)
    assert a.frame_indices == [0, 3] and a.image_size_px == (100, 80) and a.source_sha256 == "ab" * 32
    r = a.rows(0)
    assert r.shape == (100,) and np.isnan(r[:10]).all() and np.isnan(r[26:]).all()
    assert r[10] == 20 and r[15] == pytest.approx(25.0) and r[17] == pytest.approx(27.0)
    assert r[18] == 10 and r[25] == 10  # the shadow apex lies above the echo there
    only_echo = a.rows(0, kinds=("echo",))
    assert only_echo[20] == 30 and np.isnan(only_echo[21])
    assert np.isnan(a.rows(0, confidences=("clear",))[22])
    assert np.isnan(a.rows(3)).all()  # annotated: no bone


@pytest.mark.parametrize("doc, problem", [
    ("{not json", "not JSON"),
    ({"format": "something else"}, "its format is not"),
    (_doc([{"frame": 0, "segments": [{"kind": "edge", "confidence": "clear", "points": [[1, 1], [2, 2]]}]}]),
     "frame 0 segment 0 has kind 'edge'"),
    (_doc([{"frame": 0, "segments": [{"kind": "echo", "confidence": "sure", "points": [[1, 1], [2, 2]]}]}]),
     "has confidence 'sure'"),
    (_doc([{"frame": 0, "segments": [{"kind": "echo", "confidence": "clear", "points": [[5, 1], [2, 2]]}]}]),
     "columns must increase"),
    (_doc([{"frame": 0, "segments": [{"kind": "echo", "confidence": "clear", "points": [[1, 1], [2, 90]]}]}]),
     "outside the 100 x 80 image"),
    (_doc([{"frame": 0, "segments": [{"kind": "echo", "confidence": "clear", "points": [[1, 1]]}]}]),
     "at least two"),
    (_doc([{"frame": 1}, {"frame": 1}]), "frame 1 is listed twice"),
    (_doc([{"frame": -1}]), "non-negative integer"),
    ({"format": FORMAT, "source": {"file": "x"}, "frames": []}, "source.file and source.sha256"),
])
def test_a_malformed_annotation_is_one_line_naming_the_file(tmp_path, doc, problem):
    p = _write(tmp_path, doc)
    with pytest.raises(InputError, match=problem) as e:
        load_annotation(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(InputError, match="no such annotation file"):
        load_annotation(tmp_path / "missing.json")


def test_the_committed_annotations_are_valid_and_consistent():
    a, b = load_annotation(ANNOTATION), load_annotation(PASS2)
    assert a.frame_indices == list(range(21)) and a.image_size_px == (820, 616)
    assert a.source_file == b.source_file == "plus-spine-us/SpinePhantomFreehand.igs.mha"
    assert a.source_sha256 == b.source_sha256
    assert set(b.frame_indices) <= set(a.frame_indices)
    for i in a.frame_indices:  # every frame of this sweep shows bone
        assert np.isfinite(a.rows(i)).sum() > 20, i
    t = load_annotation(L14)
    assert t.frame_indices == list(range(0, 21, 3)) and t.source_file == "plus-spine-us/BoneUltrasound_L14.igs.mha"
    assert all(np.isfinite(t.rows(i)).sum() > 300 for i in t.frame_indices)  # one long arc each


@pytest.mark.shared_data
def test_the_annotation_belongs_to_the_shared_recording_and_another_file_is_refused(tmp_path, monkeypatch):
    from experiments.bench import edges_real

    a = load_annotation(ANNOTATION)
    imgs, spacing = edges_real.annotated_frames(a)
    assert imgs.shape == (21, 616, 820) and spacing == pytest.approx((0.0854, 0.0790), abs=5e-4)
    _, sp14 = edges_real.annotated_frames(load_annotation(L14))  # its own calibration
    assert sp14 == pytest.approx((0.0854, 0.0854), abs=5e-4)
    # each clear echo line lies on bright pixels: the 1 mm below it is brighter than the tissue
    # 1-2.4 mm above it, and far brighter than the shadow 6-8 mm below it
    echo, above, deep = [], [], []
    for i in a.frame_indices:
        r = a.rows(i, kinds=("echo",), confidences=("clear",))
        u = np.flatnonzero(np.isfinite(r))
        v = np.round(r[u]).astype(int)
        if not len(u):
            continue
        echo.append(np.mean([imgs[i, vv : vv + 13, uu].mean() for uu, vv in zip(u, v)]))
        above.append(np.mean([imgs[i, vv - 30 : vv - 12, uu].mean() for uu, vv in zip(u, v)]))
        deep.append(np.mean([imgs[i, vv + 80 : vv + 100, uu].mean() for uu, vv in zip(u, v)]))
    echo, above, deep = map(np.array, (echo, above, deep))
    assert len(echo) >= 19 and (echo > above).all() and (echo > 5 * deep).all()
    assert echo.mean() > 2 * above.mean()
    doc = json.loads(ANNOTATION.read_text())
    doc["source"]["sha256"] = "0" * 64
    with pytest.raises(InputError, match="SHA-256 differs"):
        edges_real.annotated_frames(load_annotation(_write(tmp_path, doc)))
    doc["source"]["file"] = "plus-spine-us/nothing.mha"
    with pytest.raises(InputError, match="not found"):
        edges_real.annotated_frames(load_annotation(_write(tmp_path, doc, "b.json")))
    doc = json.loads(ANNOTATION.read_text())
    doc["source"]["calibration"] = "plus-spine-us/none.xml"
    with pytest.raises(InputError, match="is not a device-set XML"):
        edges_real.annotated_frames(load_annotation(_write(tmp_path, doc, "c.json")))


def test_the_benchmark_scores_a_perfect_and_a_shifted_detector_as_such():
    from experiments.bench.edges_real import scores, signed_offset_mm

    a = load_annotation(ANNOTATION)
    ref = np.stack([a.rows(i) for i in a.frame_indices])
    clear = np.stack([a.rows(i, confidences=("clear",)) for i in a.frame_indices])
    spacing = (0.0854, 0.0790)
    same = scores(ref, ref, spacing, clear)
    assert same["edge_error_mm_mean"] == 0 and same["edge_recall"] == 1 and same["edge_precision"] == 1
    assert same["edge_recall_clear_echoes"] == 1 and same["signed_axial_offset_mm_median"] == 0
    deeper = scores(ref + 10.0, ref, spacing, clear)  # 0.79 mm deeper everywhere
    assert deeper["signed_axial_offset_mm_median"] == pytest.approx(0.79)
    assert 0.3 < deeper["edge_error_mm_mean"] <= 0.79 + 1e-9 and deeper["edge_recall"] == 1
    far = scores(ref + 40.0, ref, spacing, clear)  # 3.2 mm: nothing matches
    assert far["edge_recall"] < 0.2 and far["edge_precision"] < 0.2
    assert np.isnan(signed_offset_mm(np.full(5, np.nan), np.ones(5), 0.1))


def _annotate(*args):
    return subprocess.run([sys.executable, "-m", "experiments.annotate", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO_ROOT)


@pytest.mark.shared_data
def test_the_annotation_pictures_are_drawn_and_never_overwrite(tmp_path):
    from lpguide.paths import shared_data_dir

    seq = shared_data_dir() / "plus-spine-us" / "SpinePhantomFreehand.igs.mha"
    out = tmp_path / "f4.png"
    r = _annotate("grid", seq, 4, out)
    assert r.returncode == 0 and out.stat().st_size > 10000, r.stderr
    again = _annotate("grid", seq, 4, out)
    assert again.returncode != 0 and "exists and was not written by lpguide" in again.stderr
    assert "Traceback" not in again.stderr and len(again.stderr.strip().splitlines()) == 1
    r = _annotate("grid", seq, 99, tmp_path / "x.png")
    assert r.returncode == 1 and "has no frame 99 (21 frames)" in r.stderr
    r = _annotate("check", PASS2, tmp_path / "c")
    assert r.returncode == 0 and (tmp_path / "c-0.png").is_file() and not (tmp_path / "c-1.png").exists()
    r = _annotate("grid", tmp_path / "none.mha", 0, tmp_path / "y.png")
    assert r.returncode == 1 and "Traceback" not in r.stderr and not (tmp_path / "y.png").exists()


@pytest.mark.shared_data
def test_the_default_detector_on_the_real_annotated_frames():
    """The default ``dp`` on both annotated real recordings, with and without the two terms the
    real frames asked for (the onset over the tissue in front of an echo, no bone in the first
    6 mm). Measured: phantom 1.82 mm mean error, precision 0.55, recall 0.69 (5.84 / 0.18 / 0.63
    without them); tissue 0.95 mm, 0.96, 0.77 (8.59 / 0.60 / 0.82). The terms were chosen
    looking at these frames (each half of them apart, even / odd: 2.20 / 1.45 mm on the phantom),
    so this guards the improvement, it does not prove it; the 0.5 mm / 0.9 targets are not met."""
    from experiments.bench.edges_real import ANNOTATIONS, NO_ONSET, annotated_frames, scores
    from lpguide.imaging.edges import edges_dp

    got = {}
    for name, path in ANNOTATIONS.items():
        ann = load_annotation(path)
        imgs, sp = annotated_frames(ann)
        ref = np.stack([ann.rows(i) for i in ann.frame_indices])
        for variant, kw in (("new", {}), ("old", NO_ONSET)):
            est = np.stack([edges_dp(np.ascontiguousarray(imgs[i]), sp, **kw).rows
                            for i in ann.frame_indices])
            got[name, variant] = scores(est, ref, sp)
    spine, spine_old = got["SpinePhantomFreehand", "new"], got["SpinePhantomFreehand", "old"]
    tissue, tissue_old = got["BoneUltrasound_L14", "new"], got["BoneUltrasound_L14", "old"]
    assert spine["edge_error_mm_mean"] <= 2.5 and spine["edge_precision"] >= 0.45, spine
    assert spine["edge_recall"] >= 0.6, spine
    assert tissue["edge_error_mm_mean"] <= 1.5 and tissue["edge_precision"] >= 0.9, tissue
    assert tissue["edge_recall"] >= 0.7, tissue
    for new, old in ((spine, spine_old), (tissue, tissue_old)):
        assert new["edge_error_mm_mean"] < 0.5 * old["edge_error_mm_mean"], (new, old)
        assert new["edge_precision"] > old["edge_precision"], (new, old)
