"""A content-addressed cache of deterministic results that runs repeat.

A phantom's meshes, an MRI's segmented surfaces, the safe regions of a bone surface and the
surface the registration sees are the same every time their inputs are; a sweep rebuilds
them for every run. :func:`cached` builds such a result once into a folder named by a hash of
everything it depends on, and later calls (in any process) read it from there.

Location and layout
    ``cache_dir()`` (``$LPGUIDE_CACHE``, else ``<repo>/.cache``), one folder per kind:
    ``<cache>/<kind>/<key>/`` holds the result's files and ``entry.json`` (the kind, the key,
    the inputs it was built from, its size, when it was built); the kinds are :data:`KINDS`,
    the twin's MRI series (``mri-series``) among them.
The key
    A SHA-256 of the kind, the caller's parameters (JSON: content digests of input meshes and
    files, settings), the source of the Python modules that compute the result (the modules
    named and every ``lpguide``/``sim`` module they import, found by reading their imports), and
    the versions of the libraries that compute it. Changing any of them makes a new entry;
    nothing has to be bumped by hand.
Concurrent workers
    An entry is built in a temporary folder beside its final place and renamed into it, so a
    reader sees a whole entry or none. Two workers that build the same entry at once both
    succeed; the first rename wins and the other's copy is removed. A killed build's temporary
    folder is removed once it is an hour old and its process is gone.
Size limit
    ``$LPGUIDE_CACHE_MAX_GB`` (default 10 GB; 0 disables the cache: every result is computed
    and nothing is written; ``$LPGUIDE_CACHE_KINDS`` keeps only the kinds it names). After a
    new entry is written, the least recently used entries of this module (folders holding its
    ``entry.json``; nothing else is ever removed) go until the cache is under the limit.
    ``lpguide cache`` shows what is there; ``lpguide cache clear`` removes this module's entries.
"""

from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import json
import os
import shutil
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import TypeVar

import numpy as np

from lpguide.errors import LpguideError
from lpguide.io_utils import to_jsonable
from lpguide.paths import REPO_ROOT, cache_dir

__all__ = ["KINDS", "cached_kinds", "CacheEntry", "array_digest", "cache_limit_bytes", "cached", "clear_cache", "entries",
           "file_digest", "load_arrays", "load_meshes", "mesh_digest", "save_arrays", "save_meshes",
           "source_digest"]

ENTRY_JSON = "entry.json"
DEFAULT_LIMIT_GB = 10.0
#: Libraries whose results the cached computations depend on (their versions are in every key).
LIBRARIES = ("numpy", "scipy", "trimesh", "open3d", "scikit-image", "pydicom", "manifold3d")
_OWN_PACKAGES = ("lpguide", "sim")
#: the folder holding the ``lpguide`` and ``sim`` packages
_PACKAGES_ROOT = Path(__file__).resolve().parent.parent
T = TypeVar("T")


#: Every kind of entry, and what it holds (one table: the ``cached`` calls, ``$LPGUIDE_CACHE_KINDS``
#: and ``lpguide cache`` all read it).
KINDS: dict[str, str] = {
    "phantom": "a phantom's meshes, landmarks and parameters, exactly as built (sim.phantom.library)",
    "mri-series": "the twin's synthetic MRI, a DICOM series and its mri.json (sim.mri.mri_series_cached)",
    "mri-segmentation": "an MRI's bone and skin surfaces, threshold and contrast (segment_series)",
    "visible-cloud": "the part of a bone surface a probe on the back sees (posterior_visible_cloud)",
    "safe-regions": "every target's safe region of a bone and skin (safe_regions_cached)",
    "surface-distances": "a segmentation's surface distances to the true bone (scoring)",
}


def cached_kinds() -> frozenset[str]:
    """The kinds ``$LPGUIDE_CACHE_KINDS`` names (comma-separated; default, or empty: every kind
    of :data:`KINDS`); the others are computed every time and never written. E.g.
    ``LPGUIDE_CACHE_KINDS=mri-series``: the twin's MRI kept, everything else computed."""
    raw = os.environ.get("LPGUIDE_CACHE_KINDS", "")
    kinds = {k.strip() for k in raw.split(",") if k.strip()}
    unknown = sorted(kinds - set(KINDS))
    if unknown:
        raise LpguideError(f"LPGUIDE_CACHE_KINDS: unknown kind '{unknown[0]}' (the kinds: {', '.join(KINDS)})")
    return frozenset(kinds or KINDS)


def cache_limit_bytes() -> int:
    """``$LPGUIDE_CACHE_MAX_GB`` in bytes (default 10 GB; 0: the cache is off)."""
    raw = os.environ.get("LPGUIDE_CACHE_MAX_GB", "")
    try:
        gb = float(raw) if raw.strip() else DEFAULT_LIMIT_GB
    except ValueError:
        raise LpguideError(f"LPGUIDE_CACHE_MAX_GB: '{raw}' is not a number of gigabytes") from None
    return int(max(gb, 0.0) * 1e9)


# --------------------------------------------------------------------------------------------------
# Digests


def array_digest(*arrays: np.ndarray) -> str:
    """SHA-256 of arrays' dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def mesh_digest(mesh) -> str:
    """SHA-256 of a triangle mesh's vertices (float64) and faces (int64)."""
    return array_digest(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@functools.cache
def _module_file(name: str) -> Path | None:
    """The source file of one of the project's modules (None: not a module of ``lpguide`` or
    ``sim``, e.g. a function a ``from`` import names). Found by path, beside this package, so that
    nothing is imported to find it."""
    parts = name.split(".")
    if parts[0] not in _OWN_PACKAGES:
        return None
    base = _PACKAGES_ROOT.joinpath(*parts)
    for path in (base.parent / f"{parts[-1]}.py", base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _imports(path: Path, name: str) -> set[str]:
    """The ``lpguide``/``sim`` modules a module's source imports (absolute or relative)."""
    st = path.stat()
    return set(_parsed_imports(path, name, st.st_mtime_ns, st.st_size))


@functools.lru_cache(maxsize=4096)
def _parsed_imports(path: Path, name: str, mtime_ns: int, size: int) -> frozenset[str]:
    """:func:`_imports` of one version of a file (its modification time and size in the key: a
    module is parsed once per process however many kinds' keys walk it)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # ``from pkg import module``
    return frozenset(m for m in found if m.split(".")[0] in _OWN_PACKAGES)


@functools.cache
def source_digest(*modules: str) -> str:
    """SHA-256 of the source of ``modules`` and of every project module they import, transitively
    (read from the files, so that the key changes with the code without any version to bump)."""
    seen: dict[str, Path] = {}
    todo = list(modules)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            continue
        seen[name] = path
        todo.extend(_imports(path, name) - set(seen))
        parent = name.rpartition(".")[0]
        if parent:  # a package's __init__ runs before any of its modules
            todo.append(parent)
    h = hashlib.sha256()
    for name in sorted(seen):
        h.update(name.encode())
        h.update(seen[name].read_bytes())
    return h.hexdigest()


@functools.cache
def _library_versions() -> dict[str, str]:
    """The installed versions of :data:`LIBRARIES` (read once per process)."""
    out = {}
    for lib in LIBRARIES:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = "absent"
    return out


def _key(kind: str, params: dict, code: Sequence[str]) -> str:
    blob = json.dumps({"kind": kind, "params": params, "code": source_digest(*sorted(code)),
                       "libraries": _library_versions()}, sort_keys=True, default=to_jsonable)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


# --------------------------------------------------------------------------------------------------
# Entries


@dataclass(frozen=True)
class CacheEntry:
    """One entry: its folder, kind, size and when it was last used (s since the epoch)."""

    path: Path
    kind: str
    size_bytes: int
    used: float


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def entries(root: str | Path | None = None) -> list[CacheEntry]:
    """This module's entries under ``root`` (default :func:`cache_dir`), least recently used first."""
    root = Path(root) if root is not None else cache_dir()
    out = []
    for meta in root.glob(f"*/*/{ENTRY_JSON}"):
        folder = meta.parent
        with contextlib.suppress(OSError, ValueError):
            doc = json.loads(meta.read_text())
            if doc.get("key") != folder.name:
                continue  # not one of ours
            out.append(CacheEntry(folder, folder.parent.name, int(doc.get("size_bytes", 0)),
                                  meta.stat().st_mtime))
    return sorted(out, key=lambda e: e.used)


def _remove(folder: Path) -> None:
    """Rename out of the way first, so that a concurrent reader never sees half an entry."""
    trash = folder.parent / f".removing-{folder.name}-{os.getpid()}"
    try:
        os.rename(folder, trash)
    except OSError:
        return  # gone already (another worker), or in use in a way that refuses the rename
    shutil.rmtree(trash, ignore_errors=True)


#: A leftover of a killed build or removal is removed once this old (s) and its process is gone
#: (the age guards against a process of another machine on a shared file system).
LEFTOVER_AGE_S = 3600.0


def _clean_leftovers(kind_dir: Path) -> None:
    """Folders a killed process left half built (``.building-KEY-PID-*``) or half removed."""
    from lpguide.io_utils import _pid_alive

    now = time.time()
    for p in [*kind_dir.glob(".building-*"), *kind_dir.glob(".removing-*")]:
        with contextlib.suppress(OSError, ValueError, IndexError):
            pid = int(p.name.split("-")[2])
            if now - p.stat().st_mtime > LEFTOVER_AGE_S and not _pid_alive(pid):
                shutil.rmtree(p, ignore_errors=True)


def _prune(root: Path, keep: Path, limit: int) -> None:
    _clean_leftovers(keep.parent)
    found = entries(root)
    total = sum(e.size_bytes for e in found)
    for e in found:
        if total <= limit:
            break
        if e.path != keep:
            _remove(e.path)
            total -= e.size_bytes


def clear_cache(root: str | Path | None = None) -> tuple[int, int]:
    """Remove this module's entries (nothing else); returns (entries, bytes) removed."""
    found = entries(root)
    for e in found:
        _remove(e.path)
    return len(found), sum(e.size_bytes for e in found)


def cached(kind: str, params: dict, build: Callable[[Path], None], load: Callable[[Path], T], *,
           code: Iterable[str], root: str | Path | None = None) -> T | None:
    """``load(folder)`` of the entry ``build`` wrote, built once per ``params`` and code version.

    Parameters
    ----------
    kind : a short name of what is cached (the entry's parent folder), e.g. ``"phantom"``.
    params : everything the result depends on besides the code, JSON-serialisable (content
        digests of input meshes and files, settings).
    build : writes the result's files into the folder it is given (a fresh temporary folder).
    load : reads the result back from an entry's folder.
    code : the modules that compute the result (:func:`source_digest` follows their imports).
    root : the cache folder (default :func:`cache_dir`).

    Returns None when the cache is off (``LPGUIDE_CACHE_MAX_GB=0``, or ``kind`` not among
    ``$LPGUIDE_CACHE_KINDS``, :func:`cached_kinds`) or cannot be written (a
    read-only or full disk): the caller then computes the result itself. An entry that cannot
    be read back (damaged on disk) is removed and built again. A failing ``build`` leaves
    nothing behind and its exception propagates (an ``OSError`` of the disk returns None).
    """
    if kind not in KINDS:
        raise ValueError(f"cache kind {kind!r} is not in lpguide.cache.KINDS")
    limit = cache_limit_bytes()
    if limit <= 0 or kind not in cached_kinds():
        return None
    root = Path(root) if root is not None else cache_dir()
    key = _key(kind, params, list(code))
    entry = root / kind / key
    for _ in range(2):
        if not (entry / ENTRY_JSON).is_file() and not _build_entry(entry, key, kind, params, build):
            return None
        try:
            value = load(entry)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            _remove(entry)  # damaged (a full disk, a hand edit): once more from scratch
            continue
        with contextlib.suppress(OSError):
            os.utime(entry / ENTRY_JSON)  # used now (the size limit removes the least recently used)
        return value
    return None


def _build_entry(entry: Path, key: str, kind: str, params: dict, build: Callable[[Path], None]) -> bool:
    """Build into a temporary folder beside ``entry`` and rename it into place (False: the disk
    refused; nothing is left behind)."""
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".building-{key}-{os.getpid()}-", dir=entry.parent))
    except OSError:
        return False
    try:
        build(tmp)
        doc = {"kind": kind, "key": key, "params": params, "size_bytes": _size(tmp),
               "built": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "pid": os.getpid(),
               "code_root": str(REPO_ROOT)}
        (tmp / ENTRY_JSON).write_text(json.dumps(doc, indent=1, sort_keys=True, default=to_jsonable))
        os.chmod(tmp, 0o755)
        try:
            os.rename(tmp, entry)
        except OSError:  # a concurrent worker renamed its copy first: use that one
            shutil.rmtree(tmp, ignore_errors=True)
            return (entry / ENTRY_JSON).is_file()
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        return False
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _prune(entry.parent.parent, entry, cache_limit_bytes())
    return True


# --------------------------------------------------------------------------------------------------
# What entries hold


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Arrays into an uncompressed ``.npz`` (fast to read back, bit for bit)."""
    np.savez(path, **{k: np.asarray(v) for k, v in arrays.items()})


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def save_meshes(path: str | Path, meshes: dict) -> None:
    """Triangle meshes (label -> mesh) exactly, vertices and faces as they are."""
    arrays = {}
    for i, (label, m) in enumerate(meshes.items()):
        arrays[f"{i}/label"] = np.array(str(label))
        arrays[f"{i}/vertices"] = np.asarray(m.vertices, np.float64)
        arrays[f"{i}/faces"] = np.asarray(m.faces, np.int64)
    save_arrays(path, arrays)


def load_meshes(path: str | Path) -> dict:
    """The meshes :func:`save_meshes` wrote, in order, without trimesh's processing (the
    vertices and faces are exactly those saved)."""
    import trimesh

    z = load_arrays(path)
    n = len([k for k in z if k.endswith("/label")])
    return {str(z[f"{i}/label"]): trimesh.Trimesh(z[f"{i}/vertices"], z[f"{i}/faces"], process=False)
            for i in range(n)}
