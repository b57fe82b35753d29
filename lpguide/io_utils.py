"""Writing outputs without ever losing the user's data: one helper for folders, one for files.

The rules every command follows (README, "Outputs"):

- **Never delete, move or hide what lpguide did not write.** An output folder is replaced only
  when it is a previous output *of the same kind* (it holds the marker file
  :data:`MARKER_NAME`, written by lpguide, naming the kind), and only once the new result is
  complete. An existing file, a non-empty folder without that marker (or with another kind),
  the current folder, and a folder equal to, inside or containing one of the command's inputs
  are refused with one line (:class:`OutputError`, exit code 2) *before any work starts*.
- **Complete or absent.** A folder output is built beside its destination as
  ``.NAME.partial-PID-XXXX`` and swapped in with one atomic ``renameat2(RENAME_EXCHANGE)``
  (Linux; elsewhere two renames with recovery on the next run), so after Ctrl-C or SIGKILL at
  any moment the destination holds either the complete previous output or the complete new one.
  A file output is written to a temporary sibling, fsynced and renamed over the destination.
- **Clean up after a killed run.** A ``.partial`` (or ``.old``) folder left by a process that no
  longer runs is removed by the next run of the same kind into the same place (a left-over
  ``.old`` folder whose destination is missing is put back instead).

:func:`atomic_output_dir` (folders) and :func:`atomic_write` (files) are the only ways the
project writes a result; :func:`new_output_dir` is for recordings, which must stream into their
folder as they go (crash-consistent, not atomic), and :func:`check_output_file` for a command
whose result is one file.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime as _dt
import errno
import json
import math
import os
import shutil
import socket
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from lpguide.errors import LpguideError

__all__ = [
    "MARKER_NAME",
    "OutputError",
    "atomic_output_dir",
    "atomic_write",
    "check_output_dir",
    "check_output_file",
    "dumps_json",
    "fsync_dir",
    "new_output_dir",
    "output_kind",
    "resumable_output_dir",
    "to_jsonable",
]

#: The marker file lpguide writes into every output folder: ``{"tool": "lpguide", "kind": ...}``.
MARKER_NAME = ".lpguide-output.json"

_PARTIAL = ".partial-"


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once: os.umask is process-wide
_OLD = ".old-"


class OutputError(LpguideError):
    """An output location that cannot be used (exit code 2, nothing written)."""

    exit_code = 2

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"output {path}: {problem}")


# --------------------------------------------------------------------------------------------------
# JSON


def to_jsonable(x):
    """``json.dumps(default=...)`` hook: numpy arrays and scalars as plain lists and numbers."""
    import numpy as np

    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "to_dict"):
        return x.to_dict()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def _finite(x: Any) -> Any:
    """``x`` with every NaN or infinite float replaced by None (JSON has no NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def dumps_json(obj: Any, *, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (numpy values converted, NaN and inf written as ``null``)."""
    plain = json.loads(json.dumps(obj, default=to_jsonable, allow_nan=True))
    return json.dumps(_finite(plain), indent=indent, allow_nan=False) + "\n"


# --------------------------------------------------------------------------------------------------
# Checks


def _abs(path: str | Path) -> Path:
    """Absolute, normalised path (symlinks of existing parts resolved)."""
    return Path(os.path.abspath(os.fspath(path))).resolve()


def output_kind(folder: str | Path) -> str | None:
    """The kind of lpguide output ``folder`` holds (its marker file), or None."""
    try:
        meta = json.loads((Path(folder) / MARKER_NAME).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or meta.get("tool") != "lpguide":
        return None
    kind = meta.get("kind")
    return kind if isinstance(kind, str) else None


def _check_inputs(out: Path, inputs: Iterable[str | Path | None], shown: str | Path) -> None:
    for inp in inputs:
        if inp is None:
            continue
        a = _abs(inp)
        if a == out:
            raise OutputError(shown, f"is the input {inp}; choose another folder")
        if out in a.parents:
            raise OutputError(shown, f"contains the input {inp}; choose a folder outside it")
        if a in out.parents and a.is_dir():
            raise OutputError(shown, f"lies inside the input {inp}; choose a folder outside it")


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def _probe_writable(out: Path, shown: str | Path) -> None:
    """Fail now, not after the work, when no folder can be created where ``out`` goes."""
    anchor = _nearest_existing(out.parent)
    if not anchor.is_dir():
        raise OutputError(shown, f"{anchor} is a file, not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".lpguide-write-test-", dir=anchor)
    except OSError as err:
        raise OutputError(shown, f"cannot write in {anchor} ({err.strerror or err})") from None
    os.rmdir(probe)


def check_output_dir(out: str | Path, kind: str, *, inputs: Iterable[str | Path | None] = ()) -> Path:
    """Check that ``out`` may receive an output folder of ``kind``; returns its absolute path.

    Allowed: a path that does not exist yet (its parents are created when the result is
    written), an empty folder, or a previous lpguide output of the same ``kind``.

    Raises
    ------
    OutputError
        ``out`` is a file; a non-empty folder that is not an lpguide ``kind`` output; the current
        folder or one of its parents; equal to, inside or containing one of ``inputs``; or in a
        place where no folder can be created.
    """
    shown = out
    out = _abs(out)
    cwd = _abs(Path.cwd())
    if out == cwd or out in cwd.parents:
        raise OutputError(shown, "is the current folder (or contains it); name a new folder")
    _check_inputs(out, inputs, shown)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise OutputError(shown, "exists and is not a folder; lpguide does not replace it")
    if out.is_dir():
        entries = [p.name for p in out.iterdir()]
        if entries:
            found = output_kind(out)
            if found is None:
                raise OutputError(shown, f"exists and is not empty ({len(entries)} entries, e.g. "
                                         f"{sorted(entries)[0]!r}) and was not written by lpguide; "
                                         "choose a new folder (nothing was changed)")
            if found != kind:
                raise OutputError(shown, f"holds an lpguide {found} output, not a {kind} output; "
                                         "choose another folder (nothing was changed)")
    _probe_writable(out, shown)
    return out


def check_output_file(out: str | Path, *, inputs: Iterable[str | Path | None] = (),
                      owned: Callable[[Path], bool] | None = None) -> Path:
    """Check that ``out`` may receive a one-file result; returns its absolute path.

    An existing file is replaced only when ``owned(path)`` says that lpguide wrote it (e.g. its
    header names lpguide); a folder, an input, or a place where nothing can be written is refused.
    """
    shown = out
    out = _abs(out)
    for inp in inputs:
        if inp is not None and _abs(inp) == out:
            raise OutputError(shown, f"is the input {inp}; choose another file")
    if out.is_dir():
        raise OutputError(shown, "is a folder; name a file")
    if out.exists():
        if owned is None or not owned(out):
            raise OutputError(shown, "exists and was not written by lpguide; choose a new file name "
                                     "(nothing was changed)")
        if not os.access(out, os.W_OK):
            raise OutputError(shown, "exists and is not writable")
    _probe_writable(out, shown)
    return out


# --------------------------------------------------------------------------------------------------
# Markers, stale partials


def _marker(kind: str, state: str) -> dict:
    import lpguide

    return {
        "tool": "lpguide",
        "version": lpguide.__version__,
        "kind": kind,
        "state": state,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "written_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _write_marker(folder: Path, kind: str, state: str) -> None:
    atomic_write(folder / MARKER_NAME, dumps_json(_marker(kind, state)))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def _leftover(p: Path, name: str, tag: str) -> int | None:
    """The pid in a ``.NAME<tag>PID-XXXX`` name lpguide made, or None when ``p`` is not one."""
    prefix = f".{name}{tag}"
    if not p.name.startswith(prefix) or not p.is_dir() or p.is_symlink():
        return None
    pid = p.name[len(prefix):].split("-", 1)[0]
    return int(pid) if pid.isdigit() else None


def _stale(p: Path, pid: int, kind: str) -> bool:
    """A leftover of a process on this host that is gone, and (if it has a marker) of this kind."""
    try:
        meta = json.loads((p / MARKER_NAME).read_text())
    except (OSError, ValueError):
        meta = None
    if isinstance(meta, dict):
        if meta.get("tool") != "lpguide" or meta.get("kind") != kind:
            return False
        if meta.get("host") not in (None, socket.gethostname()):
            return False  # another machine's run on a shared file system: not ours to judge
    return pid != os.getpid() and not _pid_alive(pid)


def _clean_leftovers(out: Path, kind: str) -> None:
    """Remove this output's stale partial folders; put back a previous output a kill left aside."""
    parent = out.parent
    if not parent.is_dir():
        return
    for p in sorted(parent.iterdir()):
        pid = _leftover(p, out.name, _OLD)
        if pid is not None and _stale(p, pid, kind):
            if not out.exists():
                os.replace(p, out)  # killed between the two renames of the fallback swap
            else:
                shutil.rmtree(p, ignore_errors=True)
    for p in sorted(parent.iterdir()):
        pid = _leftover(p, out.name, _PARTIAL)
        if pid is not None and _stale(p, pid, kind):
            shutil.rmtree(p, ignore_errors=True)


# --------------------------------------------------------------------------------------------------
# The swap

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically exchange two paths (Linux renameat2); False when the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def fsync_dir(path: Path) -> None:
    """fsync a folder (its entries), ignoring systems that cannot."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _swap_in(tmp: Path, out: Path) -> None:
    """Make ``tmp`` the folder at ``out``; the previous ``out`` (if any) is removed afterwards."""
    if not out.exists():
        os.replace(tmp, out)  # rename(2) fails if something appeared at ``out`` meanwhile
        fsync_dir(out.parent)
        return
    if _exchange(tmp, out):
        fsync_dir(out.parent)
        shutil.rmtree(tmp, ignore_errors=True)  # now the previous output
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}{_OLD}{os.getpid()}-", dir=out.parent))
    os.rmdir(old)
    os.replace(out, old)
    os.replace(tmp, out)
    fsync_dir(out.parent)
    shutil.rmtree(old, ignore_errors=True)


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; returns those created (deepest last)."""
    made: list[Path] = []
    p = folder
    while not p.exists():
        made.append(p)
        p = p.parent
    for d in reversed(made):
        d.mkdir()
    return list(reversed(made))


def _remove_if_empty(folders: list[Path]) -> None:
    for d in reversed(folders):
        with contextlib.suppress(OSError):
            d.rmdir()


@contextlib.contextmanager
def atomic_output_dir(out: str | Path, kind: str, *,
                      inputs: Iterable[str | Path | None] = ()) -> Iterator[Path]:
    """Build an output folder of ``kind`` at ``out``: complete or absent, never destroying data.

    Checks ``out`` now (:func:`check_output_dir`: call it earlier yourself when work precedes
    the first write), removes stale partial folders of killed runs, and yields a new temporary
    sibling folder holding the marker file. When the ``with`` block ends normally the folder is
    marked complete and swapped in for ``out`` (the previous output of the same kind is removed
    only after that); on any exception, Ctrl-C included, the temporary folder is removed and
    ``out`` is left exactly as it was.

    Parameters
    ----------
    out : destination folder.
    kind : what the folder holds (``"results"``, ``"dataset"``, ``"run"``, ...); a folder of
        another kind is never replaced.
    inputs : the command's inputs (files or folders); ``out`` may not equal, lie inside or
        contain any of them.
    """
    inputs = list(inputs)
    out = check_output_dir(out, kind, inputs=inputs)
    _clean_leftovers(out, kind)
    made = _make_parents(out.parent)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}{_PARTIAL}{os.getpid()}-", dir=out.parent))
    except OSError as err:
        _remove_if_empty(made)
        raise OutputError(out, f"cannot create a folder here ({err.strerror or err})") from None
    try:
        os.chmod(tmp, 0o777 & ~_UMASK)  # mkdtemp makes 0700; a result is an ordinary folder
        _write_marker(tmp, kind, "partial")
        yield tmp
        _write_marker(tmp, kind, "complete")
        check_output_dir(out, kind, inputs=inputs)  # nothing foreign appeared there meanwhile
        _swap_in(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_if_empty(made)
        raise


def new_output_dir(out: str | Path, kind: str, *, inputs: Iterable[str | Path | None] = ()) -> Path:
    """Create a new (or empty) folder for an output that streams into it, e.g. a recording.

    Unlike :func:`atomic_output_dir` nothing is swapped: the folder must not exist or be empty
    (an existing output, even of the same kind, is refused: a recording is never replaced), and
    it gets the marker file at once. Returns the absolute path.
    """
    shown = out
    out = check_output_dir(out, kind, inputs=inputs)
    if out.is_dir() and any(out.iterdir()):
        raise OutputError(shown, f"already holds an lpguide {kind}; choose a new folder (nothing "
                                 "was changed)")
    return _create_marked(out, kind, "streaming", shown)


def _create_marked(out: Path, kind: str, state: str, shown: str | Path) -> Path:
    """Create ``out`` (and its parents) with the marker; nothing is left if that fails."""
    made = _make_parents(out.parent)
    try:
        out.mkdir(exist_ok=True)
        _write_marker(out, kind, state)
    except OSError as err:
        _remove_if_empty(made)
        raise OutputError(shown, f"cannot create the folder ({err.strerror or err})") from None
    return out


def resumable_output_dir(out: str | Path, kind: str, *,
                         inputs: Iterable[str | Path | None] = ()) -> Path:
    """A folder that a command fills over several invocations (e.g. a sweep, resumed).

    A new or empty folder is created with the marker; a previous output of the same ``kind`` is
    reused as it is; anything else is refused (:func:`check_output_dir`). Its files are written
    with :func:`atomic_write`, its sub-folders with :func:`atomic_output_dir`. Returns the
    absolute path.
    """
    shown = out
    out = check_output_dir(out, kind, inputs=inputs)
    if output_kind(out) == kind:
        return out
    return _create_marked(out, kind, "resumable", shown)


# --------------------------------------------------------------------------------------------------
# Files




def atomic_write(path: str | Path, data: str | bytes | Callable[[Path], Any], *,
                 fsync: bool = True) -> Path:
    """Write one file completely or not at all: a temporary sibling, fsync, rename over ``path``.

    ``data`` is the text (UTF-8), the bytes, or a function that writes the file at the path it
    is given (e.g. ``lambda p: df.to_parquet(p)``). On any error the temporary file is removed
    and ``path`` is unchanged. Whether ``path`` may be replaced is the caller's check
    (:func:`check_output_file` for a user's file; files inside an output folder are lpguide's).
    """
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}{_PARTIAL}{os.getpid()}-", dir=path.parent)
    tmp = Path(name)
    try:
        if callable(data):
            os.close(fd)
            data(tmp)
            if fsync:
                with open(tmp, "rb+") as f:
                    os.fsync(f.fileno())
        else:
            with os.fdopen(fd, "wb") as f:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
                f.flush()
                if fsync:
                    os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; a result is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if fsync:
        fsync_dir(path.parent)
    return path
