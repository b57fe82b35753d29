"""The content-addressed cache (lpguide.cache) and what is cached through it: exact results, keys
that follow parameters, inputs and code, concurrent workers, the size limit, never touching
foreign files."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lpguide import cache
from lpguide.cache import cached, clear_cache, entries

# the kinds these tests cache (``cached`` refuses a kind its table does not have); at import, so
# that the spawned workers of the concurrency test have them too
cache.KINDS.setdefault("thing", "a test's entries")
cache.KINDS.setdefault("race", "a test's entries, built by concurrent workers")


def FOLDER(folder: Path) -> Path:  # noqa: N802  (the load that returns the entry's folder)
    return folder


def _writer(value):
    def build(folder: Path) -> None:
        (folder / "value.txt").write_text(str(value))
    return build


def test_entry_built_once_and_keyed_by_params(tmp_path):
    calls = []

    def build(folder):
        calls.append(1)
        (folder / "value.txt").write_text("a")

    a = cached("thing", {"x": 1}, build, FOLDER, code=["lpguide.cache"], root=tmp_path)
    b = cached("thing", {"x": 1}, build, FOLDER, code=["lpguide.cache"], root=tmp_path)
    c = cached("thing", {"x": 2}, _writer("c"), FOLDER, code=["lpguide.cache"], root=tmp_path)
    assert a == b and a != c and len(calls) == 1
    assert (a / "value.txt").read_text() == "a" and (c / "value.txt").read_text() == "c"
    doc = json.loads((a / cache.ENTRY_JSON).read_text())
    assert doc["key"] == a.name and doc["params"] == {"x": 1} and doc["size_bytes"] == 1
    assert sorted(e.path for e in entries(tmp_path)) == sorted([a, c])


def test_failed_build_leaves_nothing(tmp_path):
    def build(folder):
        (folder / "half.txt").write_text("x")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        cached("thing", {}, build, FOLDER, code=["lpguide.cache"], root=tmp_path)
    assert list((tmp_path / "thing").iterdir()) == []


def test_damaged_entry_is_built_again(tmp_path):
    def load(folder):
        return int((folder / "value.txt").read_text())

    assert cached("thing", {}, _writer(7), load, code=["lpguide.cache"], root=tmp_path) == 7
    (entry,) = [e.path for e in entries(tmp_path)]
    (entry / "value.txt").write_text("not a number")  # a hand edit, a disk that filled up
    assert cached("thing", {}, _writer(7), load, code=["lpguide.cache"], root=tmp_path) == 7
    assert (entry / "value.txt").read_text() == "7"


def test_unwritable_cache_computes_without_it(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would be")
    assert cached("thing", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=blocker) is None
    assert blocker.read_text().startswith("a file")


def test_off_with_a_zero_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("LPGUIDE_CACHE_MAX_GB", "0")
    assert cached("thing", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=tmp_path) is None
    assert not (tmp_path / "thing").exists()


def test_size_limit_removes_least_recently_used_and_nothing_foreign(tmp_path, monkeypatch):
    monkeypatch.setenv("LPGUIDE_CACHE_MAX_GB", str(2.5e-9 * 1000))  # 2500 bytes

    def big(tag):
        return lambda folder: (folder / "data.bin").write_bytes(tag * 1000)

    foreign = tmp_path / "thing" / "mine"
    foreign.mkdir(parents=True)
    (foreign / "keep.txt").write_text("not the cache's")
    first = cached("thing", {"n": 1}, big(b"a"), FOLDER, code=["lpguide.cache"], root=tmp_path)
    second = cached("thing", {"n": 2}, big(b"b"), FOLDER, code=["lpguide.cache"], root=tmp_path)
    os.utime(first / cache.ENTRY_JSON, (1, 1))  # first used longest ago
    os.utime(second / cache.ENTRY_JSON, (2, 2))
    third = cached("thing", {"n": 3}, big(b"c"), FOLDER, code=["lpguide.cache"], root=tmp_path)
    assert not first.exists() and second.is_dir() and third.is_dir()
    assert (foreign / "keep.txt").read_text() == "not the cache's"
    assert clear_cache(tmp_path)[0] == 2 and (foreign / "keep.txt").is_file()


def _race(args):
    root, value = args
    folder = cached("race", {"same": True}, _writer(value), FOLDER, code=["lpguide.cache"], root=root)
    return str(folder), (folder / "value.txt").read_text()


def test_concurrent_workers_share_one_whole_entry(tmp_path):
    with mp.get_context("spawn").Pool(4) as pool:
        got = pool.map(_race, [(tmp_path, i) for i in range(8)])
    folders = {f for f, _ in got}
    assert len(folders) == 1
    value = (Path(folders.pop()) / "value.txt").read_text()
    assert all(v == value for _, v in got)  # every worker read the one entry that won
    assert [p.name for p in (tmp_path / "race").iterdir() if p.name.startswith(".")] == []


def test_source_digest_follows_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import os\nfrom lpguide import cache\nfrom . import sibling\nfrom sim.ultrasound import speckle\n")
    found = cache._imports(src, "lpguide.sub.m")
    assert {"lpguide", "lpguide.cache", "lpguide.sub.sibling", "sim.ultrasound.speckle"} <= found
    assert "os" not in found
    # the pipeline's digest covers the modules the registration imports
    assert cache.source_digest("lpguide.registration.surface") != cache.source_digest("lpguide.cache")
    # a file edited in place is parsed again (its time and size are in the parse's key)
    src.write_text("from lpguide import errors\n")
    assert cache._imports(src, "lpguide.sub.m") == {"lpguide", "lpguide.errors"}


def test_module_files_found_by_path_without_importing():
    import sys

    import lpguide

    root = Path(lpguide.__file__).parent
    assert cache._module_file("lpguide.cache") == root / "cache.py"
    assert cache._module_file("lpguide.geometry") == root / "geometry" / "__init__.py"
    assert cache._module_file("sim.ultrasound.speckle") == root.parent / "sim" / "ultrasound" / "speckle.py"
    # a name from a ``from`` import, another package, a module that does not exist: none
    assert cache._module_file("lpguide.cache.cached") is None
    assert cache._module_file("numpy") is None
    assert cache._module_file("lpguide.no_such_module") is None
    # finding a module's file does not import it
    name = "lpguide.report.montage"
    was = sys.modules.pop(name, None)
    try:
        assert cache._module_file(name) is not None and name not in sys.modules
    finally:
        if was is not None:
            sys.modules[name] = was


def test_meshes_round_trip_exactly(tmp_path):
    m = trimesh.creation.icosphere(2)
    m.vertices += np.random.default_rng(0).normal(0, 1e-3, m.vertices.shape)
    cache.save_meshes(tmp_path / "m.npz", {"a/b": m, "skin": m.copy()})
    got = cache.load_meshes(tmp_path / "m.npz")
    assert list(got) == ["a/b", "skin"]
    assert np.array_equal(got["a/b"].vertices, m.vertices) and np.array_equal(got["a/b"].faces, m.faces)


def test_phantom_from_the_cache_is_the_phantom_built(tmp_path, monkeypatch):
    from sim.phantom.library import build_phantom

    monkeypatch.setenv("LPGUIDE_CACHE", str(tmp_path))
    kw = {"seed": 3, "overrides": {"mesh": {"voxel_mm": 1.5}, "vertebrae": "procedural"}}
    built = build_phantom("kyoto-lp2a", **kw)
    again = build_phantom("kyoto-lp2a", **kw)  # from the cache
    monkeypatch.setenv("LPGUIDE_CACHE_MAX_GB", "0")
    fresh = build_phantom("kyoto-lp2a", **kw)
    assert [e.kind for e in entries(tmp_path)] == ["phantom"]
    for p in (again, fresh):
        assert p.name == built.name and p.levels == built.levels and p.params == built.params
        for a, b in [*((built.bones[k], p.bones[k]) for k in built.levels),
                     (built.tissue, p.tissue), (built.skin, p.skin), (built.dural_sac, p.dural_sac)]:
            assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
        for group in ("spinous_tips", "alignment_centres", "interspinous_targets"):
            ga, gb = getattr(built.landmarks, group), getattr(p.landmarks, group)
            assert list(ga) == list(gb) and all(np.array_equal(ga[k], gb[k]) for k in ga)
        assert np.array_equal(built.landmarks.midline_points, p.landmarks.midline_points)


def test_phantom_key_follows_the_input_mesh(tmp_path, monkeypatch, kyoto_coarse):
    from sim.phantom.library import build_phantom

    monkeypatch.setenv("LPGUIDE_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "spine.stl"
    kyoto_coarse.bone_mesh().export(path)
    a = build_phantom(str(path))
    kyoto_coarse.bone_mesh().apply_translation((0.0, 0.0, 1.0)).export(path)  # same name, other content
    b = build_phantom(str(path))
    assert len(entries(tmp_path / "cache")) == 2
    np.testing.assert_allclose(b.landmarks.spinous_tips["L3"] - a.landmarks.spinous_tips["L3"], [0, 0, 1], atol=1e-6)


def test_segmentation_from_the_cache_is_the_segmentation(tmp_path, monkeypatch, kyoto_coarse):
    from lpguide.mri.segment import segment_series
    from sim.mri import synthesize_mri

    series = synthesize_mri(kyoto_coarse, tmp_path / "mri", spacing=(1.0, 1.0, 2.0), progress=False)
    monkeypatch.setenv("LPGUIDE_CACHE", str(tmp_path / "cache"))
    first = segment_series(series)
    second = segment_series(series)
    monkeypatch.setenv("LPGUIDE_CACHE_MAX_GB", "0")
    fresh = segment_series(series)
    for got in (second, fresh):
        for i in (0, 1):
            assert np.array_equal(first[i].vertices, got[i].vertices) and np.array_equal(first[i].faces, got[i].faces)
        assert got[2] == first[2] and got[3]["contrast"] == first[3]["contrast"]
    # another series content is another entry
    victim = sorted(series.iterdir())[len(list(series.iterdir())) // 2]
    victim.write_bytes(victim.read_bytes()[:-2] + b"\0\0")
    monkeypatch.setenv("LPGUIDE_CACHE_MAX_GB", "10")
    segment_series(series)
    assert len([e for e in entries(tmp_path / "cache") if e.kind == "mri-segmentation"]) == 2


def test_cli_cache_shows_and_clears(tmp_path):
    from tests.conftest import run_cli

    env_root = tmp_path / "c"
    cached("thing", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=env_root)
    (env_root / "thing" / "user-file.txt").write_text("x")
    old = os.environ.get("LPGUIDE_CACHE")
    os.environ["LPGUIDE_CACHE"] = str(env_root)
    try:
        shown = run_cli("cache")
        cleared = run_cli("cache", "clear")
    finally:
        os.environ["LPGUIDE_CACHE"] = old or ""
        if old is None:
            del os.environ["LPGUIDE_CACHE"]
    assert shown.returncode == 0 and "1 entries" in shown.stdout and "thing" in shown.stdout
    assert cleared.returncode == 0 and "removed 1 entries" in cleared.stdout
    assert (env_root / "thing" / "user-file.txt").is_file() and entries(env_root) == []


def test_leftovers_of_killed_builds_go_when_old_and_dead(tmp_path):
    kind = tmp_path / "thing"
    kind.mkdir()
    dead, alive, young = (kind / f".building-abc-{pid}-x" for pid in (2**22 + 12345, os.getpid(), 2**22 + 12346))
    for d in (dead, alive, young):
        d.mkdir()
        (d / "part.bin").write_bytes(b"x")
    for d in (dead, alive):
        os.utime(d, (1, 1))  # long ago
    cached("thing", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=tmp_path)
    assert not dead.exists() and alive.is_dir() and young.is_dir()


def test_only_the_kinds_named_are_cached(tmp_path, monkeypatch):
    """``$LPGUIDE_CACHE_KINDS``: the kinds it names are cached, the others computed and never
    written; a kind it does not know is a one-line error, and so is a kind ``cached`` does not."""
    from lpguide.errors import LpguideError

    monkeypatch.setenv("LPGUIDE_CACHE_KINDS", " race , mri-series")
    assert cache.cached_kinds() == {"race", "mri-series"}
    assert cached("thing", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=tmp_path) is None
    assert not (tmp_path / "thing").exists()
    assert cached("race", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=tmp_path).is_dir()
    monkeypatch.setenv("LPGUIDE_CACHE_KINDS", "race,mri-serie")
    with pytest.raises(LpguideError, match="LPGUIDE_CACHE_KINDS: unknown kind 'mri-serie'"):
        cache.cached_kinds()
    monkeypatch.delenv("LPGUIDE_CACHE_KINDS")
    assert cache.cached_kinds() >= set(cache.KINDS) >= {"phantom", "mri-series", "safe-regions"}
    with pytest.raises(ValueError, match="not in lpguide.cache.KINDS"):
        cached("no-such-kind", {}, _writer(1), FOLDER, code=["lpguide.cache"], root=tmp_path)
