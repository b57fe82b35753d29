"""Outputs never destroy data: the one helper for folders and files (lpguide.io_utils).

Each property is checked on the helper itself, including a process killed at every step of the
swap; tests/test_faults.py checks that every command goes through it.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from lpguide.io_utils import (
    MARKER_NAME,
    OutputError,
    atomic_output_dir,
    atomic_write,
    check_output_dir,
    check_output_file,
    dumps_json,
    new_output_dir,
    output_kind,
    resumable_output_dir,
)


def tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` (hidden ones too) -> sha1 of its bytes."""
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def write_output(out: Path, kind: str, content: str) -> None:
    with atomic_output_dir(out, kind) as tmp:
        (tmp / "a.txt").write_text(content)
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.txt").write_text(content * 2)


def test_new_output_is_complete_and_marked(tmp_path):
    """A new output appears whole, with the marker naming its kind, and nothing beside it."""
    out = tmp_path / "deep" / "er" / "out"
    write_output(out, "results", "one")
    assert (out / "a.txt").read_text() == "one" and (out / "sub" / "b.txt").read_text() == "oneone"
    assert output_kind(out) == "results"
    meta = json.loads((out / MARKER_NAME).read_text())
    assert meta["state"] == "complete" and meta["tool"] == "lpguide"
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]
    mask = os.umask(0o022)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~mask  # an ordinary folder, not mkdtemp's 0700


def test_previous_output_of_the_same_kind_is_replaced(tmp_path):
    """A previous output of the same kind is replaced by the new one, nothing of it left."""
    out = tmp_path / "out"
    write_output(out, "results", "one")
    (out / "stale.txt").write_text("from the first run")
    write_output(out, "results", "two")
    assert (out / "a.txt").read_text() == "two" and not (out / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize("setup, needle", [
    ("foreign", "was not written by lpguide"),
    ("other-kind", "holds an lpguide dataset output"),
    ("file", "is not a folder"),
    ("symlink-to-foreign", "was not written by lpguide"),
])
def test_refused_targets_are_left_byte_for_byte(tmp_path, setup, needle):
    """A foreign folder, another kind of output, a file or a link to a foreign folder: refused, untouched."""
    out = tmp_path / "out"
    if setup == "foreign":
        out.mkdir()
        (out / "notes.txt").write_text("my notes")
    elif setup == "other-kind":
        write_output(out, "dataset", "data")
    elif setup == "file":
        out.write_text("a file")
    else:
        (tmp_path / "mine").mkdir()
        (tmp_path / "mine" / "notes.txt").write_text("my notes")
        out.symlink_to(tmp_path / "mine")
    before = tree(tmp_path)
    with pytest.raises(OutputError, match=needle):
        write_output(out, "results", "new")
    assert tree(tmp_path) == before
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


def test_inputs_and_current_folder_are_refused(tmp_path, monkeypatch):
    """The output may not be an input, lie in one, contain one, or be the current folder."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "x.csv").write_text("1,2\n")
    before = tree(tmp_path)
    for out, needle in ((data, "is the input"), (data / "res", "inside the input"),
                        (tmp_path, "contains the input")):
        with pytest.raises(OutputError, match=needle):
            check_output_dir(out, "results", inputs=[data])
    monkeypatch.chdir(data)
    for out in (".", "..", str(data)):
        with pytest.raises(OutputError, match="current folder"):
            check_output_dir(out, "results")
    assert tree(tmp_path) == before


def test_unwritable_places_fail_before_any_work(tmp_path):
    """/proc, a path under a file: refused at the check, with the reason, nothing created."""
    (tmp_path / "f").write_text("x")
    for out in ("/proc/lpguide-out", tmp_path / "f" / "sub", "/proc/1/nope/deeper"):
        with pytest.raises(OutputError):
            check_output_dir(out, "results")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_error_inside_leaves_everything_as_it_was(tmp_path):
    """An exception (or Ctrl-C) during the work: the previous output intact, no partial, no new parents."""
    out = tmp_path / "out"
    write_output(out, "results", "one")
    before = tree(tmp_path)
    for exc in (RuntimeError("boom"), KeyboardInterrupt()):
        with pytest.raises(type(exc)), atomic_output_dir(out, "results") as tmp:
            (tmp / "a.txt").write_text("half")
            raise exc
        assert tree(tmp_path) == before
    with pytest.raises(RuntimeError), atomic_output_dir(tmp_path / "new" / "deep" / "o", "results"):
        raise RuntimeError("boom")
    assert not (tmp_path / "new").exists()


KILL_SCRIPT = textwrap.dedent("""
    import os, sys
    from pathlib import Path
    import lpguide.io_utils as io
    out, step = Path(sys.argv[1]), sys.argv[2]
    real_exchange, real_replace = io._exchange, os.replace
    calls = []
    if step == "after-exchange":
        def exchange(a, b):
            ok = real_exchange(a, b)
            os._exit(137)
        io._exchange = exchange
    if step == "after-move-old":  # the fallback swap, killed between its two renames
        io._exchange = lambda a, b: False
        def replace(a, b):
            real_replace(a, b)
            if ".old-" in str(b):
                os._exit(137)
        os.replace = replace
    if step == "before-swap":
        real_swap = io._swap_in
        def swap(tmp, dest):
            os._exit(137)
        io._swap_in = swap
    with io.atomic_output_dir(out, "results") as tmp:
        (tmp / "a.txt").write_text("new")
        if step == "during":
            os._exit(137)
        (tmp / "b.txt").write_text("new")
""")


@pytest.mark.parametrize("step", ["during", "before-swap", "after-exchange", "after-move-old"])
def test_killed_at_any_step_leaves_old_or_new_and_the_next_run_cleans_up(tmp_path, step):
    """SIGKILL-like exits at each step of a replacement: the destination holds the complete
    previous output or the complete new one (never a mix, never nothing for long), and the next
    run of the same kind removes what the dead run left and restores a moved-aside output."""
    out = tmp_path / "out"
    with atomic_output_dir(out, "results") as tmp:
        (tmp / "a.txt").write_text("old")
        (tmp / "b.txt").write_text("old")
    script = tmp_path / "kill.py"
    script.write_text(KILL_SCRIPT)
    res = subprocess.run([sys.executable, str(script), str(out), step], capture_output=True, text=True)
    assert res.returncode == 137, res.stderr
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")]
    if out.exists():
        contents = {(out / n).read_text() for n in ("a.txt", "b.txt")}
        assert contents in ({"old"}, {"new"}), contents
    else:  # only the fallback swap has a moment without the destination: the old one is aside
        assert step == "after-move-old" and any(".old-" in n for n in leftovers)
    with atomic_output_dir(out, "results") as tmp:  # the next run of the same kind
        (tmp / "a.txt").write_text("third")
    assert (out / "a.txt").read_text() == "third"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kill.py", "out"]


def test_a_partial_folder_of_a_running_process_or_another_kind_is_kept(tmp_path):
    """Only a dead process's partial folder of the same kind is cleaned; a live one's is not."""
    out = tmp_path / "out"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        live = tmp_path / f".out.partial-{sleeper.pid}-abc"
        live.mkdir()
        (live / MARKER_NAME).write_text(json.dumps({"tool": "lpguide", "kind": "results"}))
        dead_other = tmp_path / ".out.partial-999999-xyz"
        dead_other.mkdir()
        (dead_other / MARKER_NAME).write_text(json.dumps({"tool": "lpguide", "kind": "dataset"}))
        foreign = tmp_path / ".out.partial-999998-mine"
        foreign.mkdir()
        (foreign / MARKER_NAME).write_text("{}")
        (foreign / "x").write_text("someone else's")
        write_output(out, "results", "one")
        assert live.is_dir() and dead_other.is_dir() and foreign.is_dir()
    finally:
        sleeper.kill()
        sleeper.wait()
    time.sleep(0.1)
    write_output(out, "results", "two")
    assert not live.exists() and dead_other.is_dir() and foreign.is_dir()


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    """A file is replaced completely; a failing writer leaves the old file and no temporary."""
    p = tmp_path / "r.json"
    atomic_write(p, "old\n")
    mask = os.umask(0o022)
    os.umask(mask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~mask  # an ordinary file, not mkstemp's 0600
    with pytest.raises(ZeroDivisionError):
        atomic_write(p, lambda path: (path.write_text("half"), 1 / 0))
    assert p.read_text() == "old\n" and sorted(x.name for x in tmp_path.iterdir()) == ["r.json"]
    atomic_write(p, b"new\n")
    assert p.read_bytes() == b"new\n"


def test_check_output_file_replaces_only_its_own(tmp_path):
    """A one-file result replaces an existing file only when lpguide wrote it."""
    mine, theirs = tmp_path / "mine.json", tmp_path / "theirs.json"
    mine.write_text('{"by": "lpguide"}')
    theirs.write_text('{"by": "someone"}')
    owned = lambda p: "lpguide" in p.read_text()  # noqa: E731
    check_output_file(mine, owned=owned)
    with pytest.raises(OutputError, match="not written by lpguide"):
        check_output_file(theirs, owned=owned)
    with pytest.raises(OutputError, match="is the input"):
        check_output_file(theirs, inputs=[theirs])
    with pytest.raises(OutputError, match="is a folder"):
        check_output_file(tmp_path)


def test_recordings_and_resumable_folders(tmp_path):
    """A recording gets a new or empty folder only; a resumable one is reused by its own kind."""
    rec = new_output_dir(tmp_path / "rec", "recording")
    assert output_kind(rec) == "recording"
    with pytest.raises(OutputError):
        new_output_dir(tmp_path / "rec", "recording")  # never replaced, never mixed
    sw = resumable_output_dir(tmp_path / "sweep", "sweep")
    (sw / "runs").mkdir()
    assert resumable_output_dir(tmp_path / "sweep", "sweep") == sw and (sw / "runs").is_dir()
    with pytest.raises(OutputError):
        resumable_output_dir(tmp_path / "rec", "sweep")


def test_json_is_strict():
    """NaN and infinity are written as null: the file is valid JSON for every reader."""
    import numpy as np

    text = dumps_json({"a": float("nan"), "b": [np.float64("inf"), 1.5], "c": np.arange(2)})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c)) == {"a": None, "b": [None, 1.5],
                                                                        "c": [0, 1]}


# --------------------------------------------------------------------------------------------------
# `lpguide run` as one unit, interrupted for real

TINY_RUN = {"phantom": {"name": "ssm-mean"}, "mri": {"voxel_mm": [1.5, 1.5, 2.0]},
            "ultrasound": {"lines": 48, "samples": 300},
            "protocol": {"dynamic_frames": 3, "frame_rate_hz": 0.15,
                         "landmark_captures": ["L2", "L3", "L4"]}}
RUN_ENTRIES = {MARKER_NAME, "dataset", "metrics.json", "report.html", "results", "scenario.yaml"}


def _complete_run(out: Path) -> bool:
    meta = json.loads((out / MARKER_NAME).read_text())
    return (meta["kind"] == "run" and meta["state"] == "complete"
            and {p.name for p in out.iterdir()} == RUN_ENTRIES
            and isinstance(json.loads((out / "metrics.json").read_text()), dict))


@pytest.mark.shared_data
@pytest.mark.slow
def test_run_interrupted_at_any_moment_leaves_the_previous_run_or_the_new_one(tmp_path):
    """`lpguide run` killed (SIGKILL) or interrupted (Ctrl-C) while it works: the folder holds
    the previous complete run, byte for byte, never a new dataset beside old results or an old
    report; Ctrl-C leaves no partial folder; the next run cleans up after the killed ones."""
    import signal

    import yaml

    from experiments.run import run_scenario
    from sim.scenario import validate

    scen = tmp_path / "s.yaml"
    scen.write_text(yaml.safe_dump(TINY_RUN))
    out = tmp_path / "out"
    run_scenario(validate(TINY_RUN), out)
    assert _complete_run(out)
    previous = tree(out)
    for sig, after_s in ((signal.SIGKILL, 0.5), (signal.SIGKILL, 3.0), (signal.SIGINT, 2.0)):
        # Ctrl-C's default handler, even when this test runs as a background job (which ignores it)
        proc = subprocess.Popen([sys.executable, "-m", "lpguide_cli.main", "run", str(scen),
                                 "--out", str(out)], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.monotonic() + 120
        mine = f".out.partial-{proc.pid}-"
        while not any(p.name.startswith(mine) for p in tmp_path.iterdir()):  # its work started
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        time.sleep(after_s)
        proc.send_signal(sig)
        code = proc.wait(60)
        err = proc.stderr.read()
        assert code != 0, err
        assert tree(out) == previous, sig  # the old run, whole: the new one never finished
        if sig == signal.SIGINT:
            assert code == 130 and "interrupted" in err and "Traceback" not in err
            assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    run_scenario(validate(TINY_RUN), out)  # the next run: complete, and the dead runs' leftovers gone
    assert _complete_run(out) and tree(out) != previous
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "s.yaml"]
