"""``lpguide plan``: every planning source it reads, the Slicer round trip, and its errors."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest
import trimesh

from lpguide.errors import InputError, UsageError
from lpguide.geometry.mesh_io import write_stl
from lpguide.geometry.raycast import MeshScene
from lpguide.landmarks import Landmarks
from lpguide.planning import (
    is_plan,
    load_plan,
    make_plan,
    read_markups,
    read_planning_source,
    write_markups,
    write_plan,
)
from lpguide.planning.markups import apply_markups
from lpguide.planning.sources import axes_matrix
from tests.conftest import run_cli

RAS = np.diag([-1.0, -1.0, 1.0])


def _dist(a: dict, b: dict) -> dict:
    return {k: float(np.linalg.norm(np.asarray(a[k]) - np.asarray(b[k]))) for k in b if k in a}


@pytest.fixture(scope="module")
def ssm_folder(ssm_mean, tmp_path_factory):
    """ssm-mean's vertebrae as Slicer would export them: one STL per level, SPACE=LPS."""
    d = tmp_path_factory.mktemp("ssm-stl")
    for k, m in ssm_mean.bones.items():
        write_stl(m, d / f"{k}.stl")
    return d


@pytest.fixture(scope="module")
def ssm_plan(ssm_folder):
    return make_plan(read_planning_source(ssm_folder))


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_mesh_folder_gives_the_twins_landmarks(ssm_mean, ssm_plan):
    """Per-level STL files in LPS: the levels from the names, the tips and centres exactly the
    twin's (the same anatomy), a target in each interspinous gap."""
    lm, truth = ssm_plan.landmarks, ssm_mean.landmarks
    assert list(ssm_plan.source.bones) == ["L2", "L3", "L4", "L5"]
    assert max(_dist(lm.spinous_tips, truth.spinous_tips).values()) < 1e-3
    assert max(_dist(lm.alignment_centres, truth.alignment_centres).values()) < 1e-3
    assert set(lm.interspinous_targets) == {"L2/L3", "L3/L4", "L4/L5"}
    scene = MeshScene(ssm_mean.bones)
    sac = MeshScene(ssm_mean.dural_sac)
    for k, p in lm.interspinous_targets.items():
        a, b = k.split("/")
        z = p[2]
        assert ssm_mean.bones[b].centroid[2] < z < ssm_mean.bones[a].centroid[2], k
        assert not scene.inside(p[None])[0] and sac.inside(p[None])[0], k
        assert ssm_plan.targets[k].half_angle_deg > 5.0
        assert ssm_plan.targets[k].entry is None  # meshes alone: no skin, no entry point
    assert any("levels from the file names" in n for n in ssm_plan.notes)
    assert any("LPS (no SPACE" in n or "SPACE=LPS" in n for n in ssm_plan.notes)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_one_mesh_in_metres_and_ras_reads_the_same(ssm_mean, ssm_plan, tmp_path):
    """One merged OBJ in metres, in RAS, with Slicer's SPACE=RAS comment: the units found from the
    size, the frame from the header, the levels from --first-level; the same landmarks."""
    merged = trimesh.util.concatenate([ssm_mean.bones[k] for k in ssm_mean.levels])
    v = (np.asarray(merged.vertices) @ RAS.T) / 1000.0
    path = tmp_path / "spine.obj"
    text = trimesh.exchange.obj.export_obj(trimesh.Trimesh(v, merged.faces, process=False))
    path.write_text("# SPACE=RAS\n" + text)
    inp = read_planning_source(path, first_level="L2")
    assert inp.units == "m" and inp.space == "RAS"
    plan = make_plan(inp)
    assert max(_dist(plan.landmarks.spinous_tips, ssm_plan.landmarks.spinous_tips).values()) < 0.05
    assert max(_dist(plan.landmarks.interspinous_targets, ssm_plan.landmarks.interspinous_targets).values()) < 0.5
    # read as LPS (the header ignored), the spinous processes point anterior: refused, with the remedy
    with pytest.raises(InputError, match="--space"):
        read_planning_source(path, first_level="L2", space="LPS")
    # without --first-level, ssm-mean (L2-L5, no sacrum) has no level to start from
    with pytest.raises(InputError, match="no sacrum"):
        read_planning_source(path)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_any_axes_code(ssm_mean, ssm_plan, tmp_path):
    """A file whose axes are none of LPS/RAS (the Visible Human files: +x anterior, +y left,
    +z superior) reads with --space ALS."""
    R = axes_matrix("ALS")  # file -> LPS
    for k, m in ssm_mean.bones.items():
        write_stl(trimesh.Trimesh(np.asarray(m.vertices) @ R, m.faces, process=False), tmp_path / f"{k}.stl",
                  space="other")
    with pytest.raises(InputError, match="mirror-symmetric about a plane y = const"):
        read_planning_source(tmp_path)
    plan = make_plan(read_planning_source(tmp_path, space="ALS"))
    assert max(_dist(plan.landmarks.spinous_tips, ssm_plan.landmarks.spinous_tips).values()) < 1e-3
    with pytest.raises(UsageError, match="coordinate-system code"):
        read_planning_source(tmp_path, space="LPX")


def _label_map(bones: dict, path, spacing=1.0, values=None):
    """The bones voxelised into a NIfTI label map (RAS affine, TotalSegmentator's numbers)."""
    values = values or {"T12": 32, "L1": 31, "L2": 30, "L3": 29, "L4": 28, "L5": 27, "S1": 26}
    lo = np.min([m.bounds[0] for m in bones.values()], axis=0) - 5
    hi = np.max([m.bounds[1] for m in bones.values()], axis=0) + 5
    n = np.ceil((hi - lo) / spacing).astype(int) + 1
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    lps = lo + ijk * spacing
    data = np.zeros(len(ijk), np.int16)
    for k, m in bones.items():
        data[MeshScene(m).inside(lps)] = values[k]
    affine = np.eye(4)
    affine[:3, :3] = RAS * spacing  # voxel -> RAS: the LPS grid with x and y negated
    affine[:3, 3] = RAS @ lo
    nib.save(nib.Nifti1Image(data.reshape(n), affine), str(path))
    return path


@pytest.fixture(scope="module")
def ssm_labels(ssm_mean, tmp_path_factory):
    """ssm-mean voxelised at 1 mm into a NIfTI label map, and that map read: ``(path, input)``."""
    path = _label_map(ssm_mean.bones, tmp_path_factory.mktemp("labels") / "labels.nii.gz")
    return path, read_planning_source(path)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_label_map_nifti(ssm_mean, ssm_labels, tmp_path):
    """A NIfTI label map (RAS, numbered as TotalSegmentator numbers): one vertebra per label, the
    landmarks within a voxel or two of the meshes' own; no skin, no entry points."""
    path, inp = ssm_labels
    assert list(inp.bones) == ["L2", "L3", "L4", "L5"] and inp.skin is None
    plan = make_plan(inp)
    truth = ssm_mean.landmarks
    assert max(_dist(plan.landmarks.spinous_tips, truth.spinous_tips).values()) < 2.0
    assert max(_dist(plan.landmarks.alignment_centres, truth.alignment_centres).values()) < 1.0
    assert max(_dist(plan.landmarks.interspinous_targets, truth.interspinous_targets).values()) < 4.0
    # other numbering, named with --labels; a map with none of the named values is refused
    img = nib.load(str(path))
    data = np.asarray(img.dataobj)
    relabelled = np.select([data == 29, data == 28], [1, 2], 0).astype(np.int16)  # L3, L4 only, as 1 and 2
    other = tmp_path / "other.nii.gz"
    nib.save(nib.Nifti1Image(relabelled, img.affine), str(other))
    named = read_planning_source(other, labels={1: "L3", 2: "L4"})
    assert list(named.bones) == ["L3", "L4"]
    assert np.allclose(named.bones["L3"].centroid, inp.bones["L3"].centroid, atol=1e-6)
    with pytest.raises(InputError, match="no vertebra label"):
        read_planning_source(other)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_slicer_round_trip_moves_the_target(ssm_plan, tmp_path):
    """Export the plan, edit one target in its Slicer point list (saved as Slicer may: RAS), import
    it with --landmarks: that target moves to the edited point and gets its own cone; the others
    stay."""
    out = write_plan(ssm_plan, tmp_path / "plan")
    assert is_plan(out)
    for name in ("bone.stl", "dural_sac.stl", "landmarks.json", "targets.mrk.json", "spinous_tips.mrk.json",
                 "alignment_centres.mrk.json", "bones/L3.stl"):
        assert (out / name).is_file(), name
    assert b"SPACE=LPS" in (out / "bone.stl").read_bytes()[:80]
    doc = json.loads((out / "targets.mrk.json").read_text())
    node = doc["markups"][0]
    assert node["type"] == "Fiducial" and node["coordinateSystem"] == "LPS"
    labels = [cp["label"] for cp in node["controlPoints"]]
    assert labels == list(ssm_plan.landmarks.interspinous_targets)
    # the clinician moves L3/L4 4 mm caudal and 1 mm posterior; Slicer saves the list in RAS
    old = np.asarray(ssm_plan.landmarks.interspinous_targets["L3/L4"], float)
    new = old + [0.0, 1.0, -4.0]
    node["coordinateSystem"] = "RAS"
    for cp in node["controlPoints"]:
        cp["position"] = list(np.asarray(cp["position"]) * [-1, -1, 1])
        if cp["label"] == "L3/L4":
            cp["position"] = list(new * [-1, -1, 1])
    edited = tmp_path / "edited.mrk.json"
    edited.write_text(json.dumps(doc))
    assert np.allclose(dict(read_markups(edited))["L3/L4"], new)
    again = make_plan(ssm_plan.source, [edited])
    assert np.allclose(again.landmarks.interspinous_targets["L3/L4"], new, atol=1e-3)
    assert np.allclose(again.targets["L3/L4"].target, new, atol=1e-3)
    for k in ("L2/L3", "L4/L5"):
        assert np.allclose(again.landmarks.interspinous_targets[k], ssm_plan.landmarks.interspinous_targets[k],
                           atol=1e-3)
    assert any("interspinous target L3/L4: moved 4.1 mm" in n for n in again.notes)
    assert again.targets["L3/L4"].half_angle_deg != pytest.approx(ssm_plan.targets["L3/L4"].half_angle_deg, abs=1e-6)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_markups_errors(ssm_plan, tmp_path):
    lm = ssm_plan.landmarks
    bad = tmp_path / "bad.mrk.json"
    write_markups(bad, "x", {"L3/L9": [0, 0, 0]})
    with pytest.raises(InputError, match="unknown landmark label 'L3/L9'"):
        apply_markups(lm, [bad])
    write_markups(bad, "x", {"L2/L4": [0, 0, 0]})
    with pytest.raises(InputError, match="not adjacent"):
        apply_markups(lm, [bad])
    write_markups(bad, "x", {"L3 entry": [0, 0, 0]})
    with pytest.raises(InputError, match="unknown landmark label"):
        apply_markups(lm, [bad])
    a, b = tmp_path / "a.mrk.json", tmp_path / "b.mrk.json"
    write_markups(a, "a", {"L3": [0, 0, 0]})
    write_markups(b, "b", {"L3": [1, 0, 0]})
    with pytest.raises(InputError, match="given twice"):
        apply_markups(lm, [a, b])
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not a readable markups file"):
        read_markups(bad)
    bad.write_text(json.dumps({"markups": [{"type": "Fiducial", "controlPoints": [{"label": "L3"}]}]}))
    with pytest.raises(InputError, match="no position"):
        read_markups(bad)
    # a tip and an alignment centre by label; a cleared point is skipped
    ok = tmp_path / "ok.mrk.json"
    write_markups(ok, "ok", {"L4": [1, 2, 3], "L4 centre": [4, 5, 6]})
    doc = json.loads(ok.read_text())
    doc["markups"][0]["controlPoints"].append({"label": "L5", "position": [0, 0, 0], "positionStatus": "undefined"})
    ok.write_text(json.dumps(doc))
    new, changes = apply_markups(lm, [ok])
    assert np.allclose(new.spinous_tips["L4"], [1, 2, 3]) and np.allclose(new.alignment_centres["L4"], [4, 5, 6])
    assert np.allclose(new.spinous_tips["L5"], lm.spinous_tips["L5"]) and len(changes) == 2
    assert np.allclose(lm.spinous_tips["L4"], ssm_plan.landmarks.spinous_tips["L4"])  # the input is not changed


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_source_errors(ssm_mean, ssm_folder, tmp_path):
    with pytest.raises(InputError, match="no such file or folder"):
        read_planning_source(tmp_path / "missing.stl")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="not a planning source"):
        read_planning_source(tmp_path / "notes.txt")
    tiny = tmp_path / "tiny.stl"
    write_stl(trimesh.creation.box((5, 5, 5)), tiny)
    with pytest.raises(InputError, match="neither mm"):
        read_planning_source(tiny)
    with pytest.raises(InputError, match="no vertebra"):
        read_planning_source(tiny, units="mm")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for k, m in ssm_mean.bones.items():
        write_stl(m, mixed / f"{k}.stl", space="RAS" if k == "L3" else "LPS")
    with pytest.raises(InputError, match="mixed coordinate systems"):
        read_planning_source(mixed)
    with pytest.raises(InputError, match="4 vertebra parts found but 2"):
        merged = tmp_path / "merged.stl"
        write_stl(trimesh.util.concatenate(list(ssm_mean.bones.values())), merged)
        read_planning_source(merged, levels=["L1", "L2"])


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_cli_plan_and_its_errors(ssm_folder, tmp_path):
    """``lpguide plan`` writes the folder and prints the targets; a bad source is one line, exit
    non-zero, no folder left behind."""
    r = run_cli("plan", str(ssm_folder), "--out", str(tmp_path / "p"))
    assert r.returncode == 0, r.stderr
    assert "L3/L4" in r.stdout and "midline path" in r.stdout and "widest cone" in r.stdout
    assert is_plan(tmp_path / "p")
    bad = tmp_path / "bad.mrk.json"
    write_markups(bad, "x", {"L9": [0, 0, 0]})
    r = run_cli("plan", str(ssm_folder), "--out", str(tmp_path / "q"), "--landmarks", str(bad))
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "unknown landmark label 'L9'" in r.stderr
    assert not (tmp_path / "q").exists()


@pytest.fixture(scope="module")
def small_mri_input(small_run):
    """The small run's MRI (ssm-mean, 0.6 mm, its vertebrae touching) read as a planning source."""
    return read_planning_source(small_run[1] / "dataset" / "phantom" / "mri", first_level="L2")


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_plan_from_the_mri_feeds_the_pipeline(small_run, small_mri_input, tmp_path):
    """The twin's MRI (DICOM) planned by ``lpguide plan``: its landmarks near the truth, and
    ``process --mri PLAN`` registers with them as it does with the twin's own landmarks."""
    from lpguide.config import PipelineConfig
    from lpguide.evaluation import score_run
    from lpguide.pipeline import process

    metrics, run = small_run
    ds = run / "dataset"
    assert any("told apart where they touched" in n for n in small_mri_input.notes)
    plan = make_plan(small_mri_input)
    truth = Landmarks.load(ds / "truth" / "phantom" / "landmarks.json")
    assert plan.source.skin is not None and all(t.entry is not None for t in plan.targets.values())
    assert max(_dist(plan.landmarks.alignment_centres, truth.alignment_centres).values()) < 1.5
    assert max(_dist(plan.landmarks.interspinous_targets, truth.interspinous_targets).values()) < 4.0
    folder = write_plan(plan, tmp_path / "plan")
    bone, skin, lm, doc = load_plan(folder)
    assert doc["skin"] and len(bone.faces) and len(skin.faces)
    cfg = PipelineConfig.from_dict({"gate": {"max_predicted_error_mm": 3.0}})
    summary = process(ds, folder, tmp_path / "res", cfg)
    assert summary["mri_segmentation"]["plan"] == str(folder)
    m = score_run(ds, tmp_path / "res", ds / "phantom").metrics
    assert m["tre_mm_median"] < 1.0 and m["unsafe_frames_shown"] == 0
    # a plan without skin (a label map alone) is refused by the pipeline, with the remedy
    (folder / "skin.stl").unlink()
    with pytest.raises(InputError, match="no skin.stl"):
        load_plan(folder)


def test_touching_vertebrae_are_told_apart():
    """Two 'bodies' 30 mm across joined by a 2 mm bridge (a facet joint at a coarse resolution)
    are one connected piece; their cores are two, and the watershed gives each voxel to one."""
    from lpguide.planning.sources import touching_vertebrae

    sp = (1.0, 0.5, 0.5)  # k, j, i mm
    mask = np.zeros((90, 80, 80), bool)
    mask[5:35, 10:70, 10:70] = True  # 30 x 30 x 30 mm
    mask[45:75, 10:70, 10:70] = True
    mask[35:45, 38:42, 38:42] = True  # the bridge: 10 mm long, 2 x 2 mm
    labels, n, depth = touching_vertebrae(mask, sp)
    assert n == 2 and np.isfinite(depth)
    assert set(np.unique(labels[mask])) == {1, 2} and not labels[~mask].any()
    assert len(set(np.unique(labels[5:35][mask[5:35]]))) == 1
    assert labels[20, 40, 40] != labels[60, 40, 40]
    # apart already: the connected parts, no watershed
    mask[35:45] = False
    labels, n, depth = touching_vertebrae(mask, sp)
    assert n == 2 and not np.isfinite(depth)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_an_mri_without_landmarks_is_planned_and_an_unsure_plan_refused(small_run, small_mri_input, tmp_path,
                                                                        monkeypatch):
    """``process --mri`` on a DICOM series without landmarks.json plans it (lpguide.planning), and
    refuses a plan that has a warning: it needs a clinician's review first."""
    import shutil

    import lpguide.planning as planning
    from lpguide.pipeline import _without_landmarks, load_mri

    _, run = small_run
    mri = tmp_path / "patient"
    shutil.copytree(run / "dataset" / "phantom" / "mri", mri / "mri")
    assert _without_landmarks(mri) and not _without_landmarks(run / "dataset" / "phantom")
    real = planning.make_plan

    def unsure(inp, markups=()):
        plan = real(inp, markups)
        plan.warnings.append("L1 has no spinous process on the midline")
        return plan

    monkeypatch.setattr(planning, "read_planning_source", lambda p, **kw: small_mri_input)  # read once
    monkeypatch.setattr(planning, "make_plan", unsure)
    with pytest.raises(InputError, match="needs a review.*lpguide plan"):
        load_mri(mri)
    monkeypatch.setattr(planning, "make_plan", real)
    bone, skin, lm, info = load_mri(mri)
    assert info["plan"].startswith("made from the MRI") and set(lm.interspinous_targets) == {"L2/L3", "L3/L4", "L4/L5"}


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_process_takes_any_planning_source_with_a_skin(ssm_labels):
    """``process --mri`` takes a planning source directly; a label map alone has no skin for the
    skin checks and captures: refused in one line, with the remedy."""
    from lpguide.pipeline import _without_landmarks, load_mri

    path, _ = ssm_labels
    assert _without_landmarks(path) and not _without_landmarks(path.parent / "missing.nii.gz")
    with pytest.raises(InputError, match="no skin surface.*--labels-map"):
        load_mri(path)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_nrrd_label_map_and_slicer_segmentation(ssm_labels, tmp_path):
    """The same label map as NRRD (RAS, gzip) and as a Slicer .seg.nrrd whose segments are named
    (one not a vertebra, two layers): the same vertebrae as the NIfTI gives."""
    from lpguide.mri.nrrd import read_nrrd, read_segmentation, write_nrrd

    nii, from_nii = ssm_labels
    img = nib.load(str(nii))
    ijk = np.asarray(img.dataobj).astype(np.int16)
    T = np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine  # voxel (i, j, k) -> LPS
    kji = np.ascontiguousarray(ijk.transpose(2, 1, 0))
    nrrd = write_nrrd(tmp_path / "labels.nrrd", kji, T, space="RAS")
    arr, T2, _ = read_nrrd(nrrd)
    assert np.array_equal(arr, kji) and np.allclose(T2, T)
    from lpguide.planning.sources import _read_label_file

    d1, T1, _, _ = _read_label_file(nii, None)
    d2, T2, _, _ = _read_label_file(nrrd, None)  # the same voxels, in the same place
    assert np.array_equal(d1, d2) and np.allclose(T1, T2)
    # a Slicer segmentation: L2 and L3 in layer 0, L4 and L5 in layer 1, a skin segment beside them
    values = {30: ("L2 vertebra", 1, 0), 29: ("L3", 2, 0), 28: ("vertebrae_L4", 1, 1), 27: ("L5", 2, 1)}
    layers = np.zeros((2, *kji.shape), np.uint8)
    for v, (_, lab, layer) in values.items():
        layers[layer][kji == v] = lab
    layers[0][:2] = 9  # the skin segment: two slices, in layer 0
    pairs = {}
    for n, (name, lab, layer) in enumerate(list(values.values()) + [("skin", 9, 0)]):
        pairs.update({f"Segment{n}_Name": name, f"Segment{n}_LabelValue": lab, f"Segment{n}_Layer": layer})
    seg = tmp_path / "spine.seg.nrrd"
    _write_layers(seg, layers, T, pairs)
    lab, _, names = read_segmentation(seg)
    assert sorted(names.values()) == sorted([v[0] for v in values.values()] + ["skin"])
    inp = read_planning_source(seg)
    assert list(inp.bones) == ["L2", "L3", "L4", "L5"] and any("not vertebrae: skin" in n for n in inp.notes)
    for k in from_nii.bones:
        assert np.allclose(inp.bones[k].centroid, from_nii.bones[k].centroid, atol=1e-6)
    # bad files: one line naming the problem
    bad = tmp_path / "bad.nrrd"
    bad.write_bytes(nrrd.read_bytes()[:-100])
    with pytest.raises(InputError, match="corrupt|truncated"):
        read_nrrd(bad)
    bad.write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\nencoding: raw\ndata file: x.raw\n\n")
    with pytest.raises(InputError, match="detached data"):
        read_nrrd(bad)
    bad.write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\nencoding: raw\nspace: scanner-xyz\n"
                    b"space directions: (1,0,0) (0,1,0) (0,0,1)\n\n" + bytes(16))
    with pytest.raises(InputError, match="not a patient frame"):
        read_nrrd(bad)
    named = tmp_path / "named.seg.nrrd"
    _write_layers(named, layers[:1], T, {"Segment0_Name": "skin", "Segment0_LabelValue": 9})
    with pytest.raises(InputError, match="no segment named by a level"):
        read_planning_source(named)


def _write_layers(path, layers: np.ndarray, T: np.ndarray, pairs: dict) -> None:
    """A Slicer-style 4-D segmentation NRRD: the layers the first (list) axis, LPS."""
    import gzip

    c, nk, nj, ni = layers.shape
    vec = lambda v: "(" + ",".join(repr(float(x)) for x in v) + ")"  # noqa: E731
    head = ["NRRD0004", "type: unsigned char", "dimension: 4", "space: left-posterior-superior",
            f"sizes: {c} {ni} {nj} {nk}", "space directions: none " + " ".join(vec(T[:3, i]) for i in range(3)),
            "kinds: list domain domain domain", "encoding: gzip", f"space origin: {vec(T[:3, 3])}"]
    head += [f"{k}:={v}" for k, v in pairs.items()]
    data = np.ascontiguousarray(np.moveaxis(layers, 0, -1)).tobytes()  # i fastest... c fastest in the file
    path.write_bytes(("\n".join(head) + "\n\n").encode() + gzip.compress(data))


@pytest.mark.shared_data
def test_real_ct_and_real_meshes(tmp_path):
    """The real data: the TotalSegmentator CT (bones from its label map, skin from the CT) and the
    real Visible Human meshes (metres, +x anterior: --space ALS). Every target passes its checks
    against the anatomy it was planned on (outside bone, inside the sac, between its tips)."""
    from lpguide.paths import shared_data_dir

    ct = shared_data_dir() / "totalsegmentator-ct"
    plan = make_plan(read_planning_source(ct / "example_ct.nii.gz", labels_path=ct / "example_ct_totalseg_labels.nii.gz"))
    assert list(plan.source.bones) == ["T12", "L1", "L2", "L3", "L4", "L5", "S1"] and plan.source.skin is not None
    assert set(plan.targets) == {"L2/L3", "L3/L4", "L4/L5"} and not plan.warnings
    assert any("no target at L1/L2: no spinal canal found in L1" in n for n in plan.notes)
    for k, t in plan.targets.items():
        assert t.checks["outside_bone"] and t.checks["inside_sac"] and 0 < t.checks["between_tips"] < 1, k
        assert t.entry is not None and 40 < t.depth_mm < 120, k
    vh = make_plan(read_planning_source(shared_data_dir() / "lumbar-visible-human", space="ALS"))
    assert vh.source.units == "m" and set(vh.targets) == {"L1/L2", "L2/L3", "L3/L4", "L4/L5", "L5/S1"}
    assert not vh.warnings
    for k, t in vh.targets.items():  # S1 has no spinous tip: L5/S1 is checked against bone and sac only
        assert t.checks["outside_bone"] and t.checks["inside_sac"] and 0 < t.checks.get("between_tips", 0.5) < 1, k
        assert t.midline_clearance_deg > 3.0, k
    out = write_plan(vh, tmp_path / "vh")
    assert json.loads((out / "plan.json").read_text())["source_units"] == "m"


def _write_vtk(path, v: np.ndarray, f: np.ndarray, *, version: str = "4.2", binary: bool = False,
               title: str = "vtk output") -> None:
    """A legacy VTK polydata file as VTK writes it: 4.2 (cell counts) or 5.1 (offsets and
    connectivity), ASCII or big-endian binary."""
    head = f"# vtk DataFile Version {version}\n{title}\n{'BINARY' if binary else 'ASCII'}\nDATASET POLYDATA\n"
    out = [head.encode(), f"POINTS {len(v)} float\n".encode()]
    if binary:
        out.append(np.asarray(v, ">f4").tobytes() + b"\n")
    else:
        out.append(("\n".join(" ".join(f"{x:.6f}" for x in p) for p in v) + "\n").encode())
    out.append(b"METADATA\nINFORMATION 0\n\n")
    if version.startswith("5"):
        off = np.arange(0, 3 * len(f) + 1, 3)
        out.append(f"POLYGONS {len(off)} {3 * len(f)}\n".encode())
        out.append(b"OFFSETS vtktypeint64\n")
        out.append(np.asarray(off, ">i8").tobytes() + b"\n" if binary else (" ".join(map(str, off)) + "\n").encode())
        out.append(b"CONNECTIVITY vtktypeint64\n")
        conn = f.ravel()
        out.append(np.asarray(conn, ">i8").tobytes() + b"\n" if binary else (" ".join(map(str, conn)) + "\n").encode())
    else:
        cells = np.concatenate([np.full((len(f), 1), 3), f], 1)
        out.append(f"POLYGONS {len(f)} {cells.size}\n".encode())
        out.append(np.asarray(cells, ">i4").tobytes() + b"\n" if binary else
                   ("\n".join(" ".join(map(str, c)) for c in cells) + "\n").encode())
    path.write_bytes(b"".join(out))


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_vtk_models_as_slicer_saves_them(ssm_mean, ssm_plan, tmp_path):
    """Legacy VTK (Slicer's model format): 4.2 ASCII and 5.1 binary, the frame from the title's
    SPACE=RAS; the same vertebrae as the STL files."""
    from lpguide.geometry.vtk_legacy import read_vtk_polydata

    m = ssm_mean.bones["L3"]
    for version, binary in (("4.2", False), ("5.1", True), ("5.1", False), ("4.2", True)):
        p = tmp_path / f"v{version}{binary}.vtk"
        _write_vtk(p, np.asarray(m.vertices), np.asarray(m.faces), version=version, binary=binary)
        v, f, _ = read_vtk_polydata(p)
        assert np.allclose(v, m.vertices, atol=1e-4) and np.array_equal(f, m.faces), (version, binary)
    folder = tmp_path / "models"
    folder.mkdir()
    for k, b in ssm_mean.bones.items():  # RAS, as an old Slicer saved models
        _write_vtk(folder / f"{k}.vtk", np.asarray(b.vertices) @ RAS.T, np.asarray(b.faces), version="5.1",
                   binary=True, title="vtk output SPACE=RAS")
    inp = read_planning_source(folder)
    assert inp.space == "RAS" and list(inp.bones) == ["L2", "L3", "L4", "L5"]
    for k in inp.bones:
        assert np.allclose(inp.bones[k].centroid, ssm_plan.source.bones[k].centroid, atol=1e-3)
    bad = tmp_path / "bad.vtk"
    bad.write_text("# vtk DataFile Version 4.2\nx\nASCII\nDATASET STRUCTURED_POINTS\n")
    with pytest.raises(InputError, match="not a surface"):
        read_vtk_polydata(bad)
    bad.write_text("# vtk DataFile Version 4.2\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0 0 1 0 0\n")
    with pytest.raises(InputError, match="truncated"):
        read_vtk_polydata(bad)


@pytest.mark.shared_data  # ssm-mean, the real SSM shape, is in ../shared/data
def test_a_t1_mri_its_vertebrae_touching(ssm_mean):
    """A T1-weighted MRI (marrow bright in a dark cortex, the real MRI's contrast) of ssm-mean at
    0.6 mm, where the cortices of neighbouring vertebrae touch: told apart on the bone's voxels,
    cortex included; the landmarks near the true ones. A part taller than a vertebra is refused."""
    import os

    from lpguide.planning.sources import _check_patient_frame
    from sim.mri import mri_series_cached

    series = mri_series_cached(ssm_mean, os.environ["LPGUIDE_CACHE"], spacing=(0.6, 0.6, 1.0), appearance="t1",
                               progress=False)
    inp = read_planning_source(series, first_level="L2")
    assert "cortex contrast" in inp.notes[0] and "told apart" in inp.notes[0]
    plan = make_plan(inp)
    truth = ssm_mean.landmarks
    assert max(_dist(plan.landmarks.spinous_tips, truth.spinous_tips).values()) < 1.5
    assert max(_dist(plan.landmarks.alignment_centres, truth.alignment_centres).values()) < 1.0
    assert set(plan.landmarks.interspinous_targets) == {"L2/L3", "L3/L4", "L4/L5"} and not plan.warnings
    two = trimesh.util.concatenate([ssm_mean.bones["L3"], ssm_mean.bones["L4"]])
    with pytest.raises(InputError, match="part L3 is .* more than one vertebra"):
        _check_patient_frame({"L2": ssm_mean.bones["L2"], "L3": two}, "x")


def test_vtk_files_written_by_vtk_itself():
    """Files VTK 9.7 wrote (``tests/data/vtk/make_files.py``): legacy 4.2 and 5.1, ASCII and binary;
    XML in every data mode (ASCII, inline base64, appended raw and base64, uncompressed and zlib,
    UInt32 and UInt64 headers, big-endian), and as 3D Slicer saves a .vtp (its frame in a field-data
    array SPACE). Each reads as the sphere VTK made; quads are fanned into triangles."""
    from lpguide.geometry.vtk_legacy import read_vtk_polydata
    from lpguide.geometry.vtk_xml import read_vtp
    from lpguide.paths import REPO_ROOT
    from lpguide.planning.sources import _header_space

    folder = REPO_ROOT / "tests" / "data" / "vtk"
    truth = json.loads((folder / "sphere.json").read_text())
    P, T = np.array(truth["points"]), np.array(truth["triangles"])
    files = sorted(folder.glob("*.vt?"))
    assert len(files) == 15
    for f in files:
        v, t, space = read_vtp(f) if f.suffix == ".vtp" else read_vtk_polydata(f)
        if f.stem.startswith("plane"):
            assert len(v) == 9 and len(t) == 8, f.name  # 4 quads
            continue
        assert np.allclose(v, P) and np.array_equal(t, T), f.name
    assert _header_space(folder / "slicer_ras_appended_zlib.vtp") == "RAS"
    assert _header_space(folder / "slicer_ras_ascii.vtp") == "RAS"
    assert _header_space(folder / "sphere_binary_51.vtk") == "RAS" and _header_space(folder / "sphere_ascii.vtp") is None
