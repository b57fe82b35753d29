"""Recorded datasets: ``images/NNNNNN.png`` + ``poses.csv`` + ``session.json``.

The layout (``shared/conventions.md``), the same for the rig, the twin and replays::

    DATASET/
        images/000000.png, 000001.png, ...   one PNG per frame, 6-digit frame index
        poses.csv                            one row per image (columns below)
        session.json                         settings, calibration, versions, markers, pairing

``poses.csv`` columns, in this order::

    frame, image_file, image_time_s, pose_time_s, tracker_frame,
    m1_x_mm, m1_y_mm, m1_z_mm, m1_occluded, ..., mM_x_mm, mM_y_mm, mM_z_mm, mM_occluded

- ``frame``: the frame's index (the PNG's number); ``image_file``: path relative to the dataset;
- ``image_time_s``: the frame's capture time, s (monotonic clock of the recording host);
- ``pose_time_s``: the time of the pose paired with the frame, s (empty when no pose yet);
- ``tracker_frame``: the tracker's frame number of that pose (for interpolated poses the earlier
  of the two bracketing samples; empty when no pose);
- marker ``i`` (1-based, named by ``session.json["marker_names"][i-1]``): position in the
  ``world`` (tracker) frame, mm, empty when occluded; ``occluded`` 0 or 1.

``session.json`` keys: ``format`` ("lpguide-dataset"), ``format_version`` (1) and
``marker_names`` (set by :class:`DatasetWriter`); :func:`lpguide.recorder.record` adds
``created_utc``, ``clock``, ``units``, ``frames_of_reference``, ``pairing`` (``rule``,
``description``), ``sources`` (``frames``, ``poses``: their ``describe()``), ``software``
(versions), ``settings``, ``calibration`` (``ProbeCalibration.to_dict()`` or None) and, when the
recording ends cleanly, ``summary``. Only ``marker_names`` is required to read a dataset.

:class:`DatasetWriter` commits each frame and its row together (PNG to a temporary name, fsync,
rename, then the CSV row appended, flushed and fsynced), so a recording killed at any instant
loses at most the frame in flight: every row has its image, and at most one image (the one in
flight) has no row; :func:`open_dataset` ignores it with a warning.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from collections import deque
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lpguide.errors import InputError, LpguideError
from lpguide.hardware.types import ScreenFrame, TrackerSample
from lpguide.io_utils import OutputError, atomic_write, dumps_json, fsync_dir, new_output_dir

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Dataset",
    "DatasetFrameSource",
    "DatasetPoseSource",
    "DatasetWriter",
    "csv_columns",
    "open_dataset",
]

FORMAT_NAME = "lpguide-dataset"
FORMAT_VERSION = 1

IMAGES_DIR = "images"
POSES_CSV = "poses.csv"
SESSION_JSON = "session.json"
FIXED_COLUMNS = ("frame", "image_file", "image_time_s", "pose_time_s", "tracker_frame")
_IMAGE_RE = re.compile(r"^\d{6}\.png$")


def csv_columns(n_markers: int) -> list[str]:
    """The exact ``poses.csv`` header for ``n_markers`` markers."""
    cols = list(FIXED_COLUMNS)
    for i in range(1, n_markers + 1):
        cols += [f"m{i}_x_mm", f"m{i}_y_mm", f"m{i}_z_mm", f"m{i}_occluded"]
    return cols


def _fmt(x: float) -> str:
    """Shortest round-trip text of a float; empty for NaN."""
    x = float(x)
    return "" if math.isnan(x) else repr(x)


def _write_json_atomic(path: Path, obj: Any) -> None:
    atomic_write(path, dumps_json(obj))


# --------------------------------------------------------------------------------------------------
# Writing


class DatasetWriter:
    """Append frames and their poses to a new dataset folder, crash-consistently.

    Parameters
    ----------
    path : str or Path
        Dataset folder; created (with its parents), or an empty folder. A folder that holds
        anything is refused: a recording never mixes with, or replaces, other files.
    marker_names : sequence of str
        Tracker marker names, in column order (``m1`` = first).
    session : dict
        Written to ``session.json`` (JSON-ready values or numpy arrays); ``format``,
        ``format_version`` and ``marker_names`` are set by the writer.
    png_compression : int
        PNG compression level 0-9 (1: fast, ~real-time for 1080p at 30 Hz).
    fsync : bool
        fsync every PNG, the folder and the CSV row (crash safety against power loss as well as
        a killed process); False is faster but only safe against a killed process.
    encode_workers : int
        0 (default): :meth:`append` encodes and commits the frame before returning, so a killed
        recording loses at most the frame in flight. N > 0: PNGs are encoded by N background
        threads (PNG encoding of a 1080p screen takes ~30 ms per core) while frames are
        still committed one by one, in order, by the calling thread; a killed recording then
        loses the frames still being encoded (at most ``2 * N + 1``), and the files on disk stay
        consistent all the same (at most one image without a row). The image arrays are not
        copied: do not modify a frame's image after appending it.

    Raises
    ------
    InputError
        The folder is not empty (e.g. holds a dataset), or cannot be created.
    """

    def __init__(
        self,
        path: str | Path,
        marker_names: Sequence[str],
        session: Mapping[str, Any],
        *,
        png_compression: int = 1,
        fsync: bool = True,
        encode_workers: int = 0,
    ):
        self.path = Path(path)
        self.marker_names = tuple(str(m) for m in marker_names)
        self._png_params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.10
            # no row filter: a 1080p screen encodes in ~28 ms instead of ~68 and decodes in ~11
            # instead of ~24, at the same size (ultrasound speckle gains nothing from PNG's
            # filters); still an ordinary lossless PNG
            self._png_params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
        self._do_fsync = bool(fsync)
        if (self.path / POSES_CSV).exists():
            raise InputError(self.path, "already holds a recorded dataset; choose a new folder")
        try:
            new_output_dir(self.path, "recording")
            (self.path / IMAGES_DIR).mkdir()
        except OutputError as err:
            raise InputError(self.path, err.problem) from None
        except OSError as err:
            raise InputError(self.path, f"cannot create dataset folder ({err.strerror})") from None
        self.session = dict(session)
        self.session.update(
            format=FORMAT_NAME, format_version=FORMAT_VERSION, marker_names=list(self.marker_names)
        )
        _write_json_atomic(self.path / SESSION_JSON, self.session)
        self._csv = open(self.path / POSES_CSV, "w", newline="")
        self._csv.write(",".join(csv_columns(len(self.marker_names))) + "\n")
        self._sync_csv()
        fsync_dir(self.path)
        self._last_frame: int | None = None
        self._n_written = 0
        self._closed = False
        self._workers = max(0, int(encode_workers))
        self._pool = (
            ThreadPoolExecutor(self._workers, thread_name_prefix="png-encode")
            if self._workers
            else None
        )
        self._pending: deque[tuple[Future, str, str]] = deque()

    @property
    def n_written(self) -> int:
        """Number of frames committed so far (appended frames still encoding not included)."""
        return self._n_written

    def _sync_csv(self) -> None:
        self._csv.flush()
        if self._do_fsync:
            os.fsync(self._csv.fileno())

    def append(
        self, frame: ScreenFrame, sample: TrackerSample | None, pose_time_s: float | None = None
    ) -> None:
        """Commit one frame and its pose: the PNG first (atomically), then its CSV row.

        Parameters
        ----------
        frame : ScreenFrame
            ``frame.index`` names the PNG and must increase from one call to the next.
        sample : TrackerSample or None
            The pose paired with the frame (``None``: no pose, all markers occluded, empty
            ``pose_time_s`` and ``tracker_frame``). Its
            ``marker_names`` must equal the writer's. ``transforms`` are not stored.
        pose_time_s : float, optional
            Time of the pose, s; default ``sample.timestamp_s``.
        """
        if self._closed:
            raise LpguideError(f"dataset {self.path}: append after close")
        idx = int(frame.index)
        if self._last_frame is not None and idx <= self._last_frame:
            raise LpguideError(
                f"dataset {self.path}: frame index {idx} does not increase "
                f"(last {self._last_frame})"
            )
        m = len(self.marker_names)
        if sample is None:
            positions = np.full((m, 3), np.nan)
            occluded = np.ones(m, dtype=bool)
            tracker_frame = ""
            pose_time = math.nan  # no pose: both pose columns stay empty
        else:
            if tuple(sample.marker_names) != self.marker_names:
                raise LpguideError(
                    f"dataset {self.path}: sample markers {tuple(sample.marker_names)} differ "
                    f"from the dataset's {self.marker_names}"
                )
            positions = np.asarray(sample.positions_mm, dtype=float).reshape(m, 3)
            occluded = np.asarray(sample.occluded, dtype=bool).reshape(m)
            tracker_frame = str(int(sample.frame_number))
            pose_time = float(sample.timestamp_s if pose_time_s is None else pose_time_s)

        name = f"{idx:06d}.png"
        cells = [
            str(idx),
            f"{IMAGES_DIR}/{name}",
            _fmt(frame.timestamp_s),
            _fmt(pose_time),
            tracker_frame,
        ]
        for p, occ in zip(positions, occluded):
            if occ or not np.all(np.isfinite(p)):
                cells += ["", "", "", "1"]
            else:
                cells += [_fmt(p[0]), _fmt(p[1]), _fmt(p[2]), "0"]
        row = ",".join(cells) + "\n"
        self._last_frame = idx
        if self._pool is None:
            self._commit(name, self._encode(frame.image, idx), row)
            return
        self._pending.append((self._pool.submit(self._encode, frame.image, idx), name, row))
        while self._pending and (
            self._pending[0][0].done() or len(self._pending) > 2 * self._workers
        ):
            fut, name, row = self._pending.popleft()
            self._commit(name, fut.result(), row)

    def _encode(self, image: np.ndarray, idx: int) -> np.ndarray:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), self._png_params)
        if not ok:
            raise LpguideError(f"dataset {self.path}: cannot encode frame {idx} as PNG")
        return buf

    def _commit(self, name: str, png: np.ndarray, row: str) -> None:
        """PNG to a temporary name, fsync, rename (:func:`~lpguide.io_utils.atomic_write`); then
        the row, flushed and fsynced."""
        atomic_write(self.path / IMAGES_DIR / name, png.tobytes(), fsync=self._do_fsync)
        self._csv.write(row)  # one write syscall on flush: a row is whole or absent
        self._sync_csv()
        self._n_written += 1

    def write_session(self) -> None:
        """Rewrite ``session.json`` from :attr:`session` (atomically), e.g. a live recording's
        protocol as it grows."""
        _write_json_atomic(self.path / SESSION_JSON, self.session)

    def flush(self) -> None:
        """Wait for frames still being encoded and commit them (no-op without workers)."""
        while self._pending:
            fut, name, row = self._pending.popleft()
            self._commit(name, fut.result(), row)

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Commit pending frames and close the CSV; ``summary`` (if given) is added to
        ``session.json`` as ``"summary"``."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
            self._csv.close()
        if summary is not None:
            self.session["summary"] = dict(summary)
            _write_json_atomic(self.path / SESSION_JSON, self.session)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True, eq=False)
class Dataset:
    """A validated recorded dataset, rows as arrays.

    Attributes
    ----------
    path : Path
    session : dict
        ``session.json`` as read.
    marker_names : tuple of str
    frame : (N,) int64
        Frame indices (the PNG numbers), strictly increasing.
    image_files : tuple of str
        Image paths relative to ``path``.
    image_time_s : (N,) float64
        Capture times, s, strictly increasing.
    pose_time_s : (N,) float64
        Times of the paired poses, s; NaN where the frame has no pose.
    tracker_frame : (N,) int64
        Tracker frame numbers; -1 where the frame has no pose.
    positions_mm : (N, M, 3) float64
        Marker positions in ``world``, mm; NaN where occluded.
    occluded : (N, M) bool
    warnings : tuple of str
        Problems that were tolerated (the image in flight of a killed recording, ...).
    """

    path: Path
    session: dict
    marker_names: tuple[str, ...]
    frame: np.ndarray
    image_files: tuple[str, ...]
    image_time_s: np.ndarray
    pose_time_s: np.ndarray
    tracker_frame: np.ndarray
    positions_mm: np.ndarray
    occluded: np.ndarray
    warnings: tuple[str, ...] = field(default=())

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def has_pose(self) -> np.ndarray:
        """(N,) bool: the frame was paired with a tracker sample."""
        return self.tracker_frame >= 0

    def image_path(self, i: int) -> Path:
        """Absolute path of row ``i``'s image."""
        return self.path / self.image_files[i]

    def load_image(self, i: int) -> np.ndarray:
        """Row ``i``'s image, (H, W, 3) uint8 BGR.

        Raises
        ------
        InputError
            The PNG cannot be decoded.
        """
        p = self.image_path(i)
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(p, "cannot read image (missing or not a valid PNG)")
        return img


@dataclass(frozen=True, eq=False)
class MemoryDataset(Dataset):
    """A :class:`Dataset` whose images are held in memory (a live session's registration sweep,
    :mod:`lpguide.live`): ``images`` holds one array per row, (H, W) gray B-mode or (H, W, 3)
    BGR; ``path`` names where it would be recorded, for messages. Everything that reads a
    :class:`Dataset` reads it the same way."""

    images: tuple = ()

    def image_path(self, i: int) -> Path:
        return self.path / f"(frame {int(self.frame[i])}, in memory)"

    def load_image(self, i: int) -> np.ndarray:
        return self.images[i]


def _read_session(path: Path) -> dict:
    p = path / SESSION_JSON
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(p, "missing (not a recorded dataset?)") from None
    except OSError as err:
        raise InputError(p, f"cannot read ({err.strerror})") from None
    try:
        session = json.loads(text)
    except ValueError as err:
        raise InputError(p, f"not valid JSON ({str(err).splitlines()[0]})") from None
    if not isinstance(session, dict):
        raise InputError(p, "expected a JSON object")
    return session


def _parse_float(text: str, where: str, csv_path: Path, *, allow_empty: bool) -> float:
    s = text.strip()
    if s == "":
        if allow_empty:
            return math.nan
        raise InputError(csv_path, f"{where}: empty, expected a number")
    if s.lower() in ("nan", "+nan", "-nan"):
        raise InputError(csv_path, f"{where}: {text!r} is not a number (leave the cell empty "
                                   "for a missing value)")
    try:
        v = float(s)
    except ValueError:
        raise InputError(csv_path, f"{where}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(csv_path, f"{where}: {text!r} is not a finite number")
    return v


def _parse_int(text: str, where: str, csv_path: Path, *, allow_empty: bool) -> int | None:
    s = text.strip()
    if s == "":
        if allow_empty:
            return None
        raise InputError(csv_path, f"{where}: empty, expected a whole number")
    try:
        return int(s)
    except ValueError:
        raise InputError(csv_path, f"{where}: {text!r} is not a whole number") from None


def open_dataset(path: str | Path) -> Dataset:
    """Open and validate a recorded dataset.

    Parameters
    ----------
    path : str or Path
        The dataset folder.

    Returns
    -------
    Dataset

    Raises
    ------
    InputError
        One line naming the file and the problem: missing folder, ``session.json``, ``images/``
        or ``poses.csv``; a missing column; a malformed number (``line N column X``); a row
        whose image is missing; frame numbers or times that do not increase.

    Notes
    -----
    Tolerated, with a note in :attr:`Dataset.warnings`: images without a row and temporary
    files (the frame in flight of a killed recording), a last line without its newline, extra
    columns.
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "no such dataset folder")
    session = _read_session(path)
    names = session.get("marker_names")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputError(path / SESSION_JSON, "'marker_names' missing or not a list of names")
    marker_names = tuple(names)
    images_dir = path / IMAGES_DIR
    if not images_dir.is_dir():
        raise InputError(images_dir, "missing images folder")
    csv_path = path / POSES_CSV
    warnings: list[str] = []
    rows, col, n_fields = _read_csv_rows(csv_path, len(marker_names), warnings)
    cols = _parse_rows(rows, col, n_fields, len(marker_names), csv_path)
    _check_order(cols, csv_path)
    _check_images(path, images_dir, cols["image_files"], csv_path, warnings)
    arrays = {k: v for k, v in cols.items() if k != "image_files"}
    for a in arrays.values():
        a.setflags(write=False)
    return Dataset(
        path=path,
        session=session,
        marker_names=marker_names,
        frame=arrays["frame"],
        image_files=tuple(cols["image_files"]),
        image_time_s=arrays["image_time_s"],
        pose_time_s=arrays["pose_time_s"],
        tracker_frame=arrays["tracker_frame"],
        positions_mm=arrays["positions_mm"],
        occluded=arrays["occluded"],
        warnings=tuple(warnings),
    )


def _read_csv_rows(csv_path: Path, m: int,
                   warnings: list[str]) -> tuple[list[list[str]], dict[str, int], int]:
    """``poses.csv``'s data rows, the index of every expected column and the header's field count
    (a last row without its newline, cut short by a crash, is dropped with a warning; extra
    columns too)."""
    try:
        with open(csv_path, newline="") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise InputError(csv_path, "missing (not a recorded dataset?)") from None
    except OSError as err:
        raise InputError(csv_path, f"cannot read ({err.strerror})") from None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    elif lines:  # a last row without its newline: cut short by a crash
        warnings.append(f"{POSES_CSV} line {len(lines)}: incomplete last row ignored")
        lines.pop()
    if not lines:
        raise InputError(csv_path, "empty file (no header line)")
    rows = list(csv.reader(lines))
    header = [h.strip() for h in rows[0]]
    expected = csv_columns(m)
    for name in expected:
        if name not in header:
            raise InputError(
                csv_path, f"header line 1: missing column {name!r} (expected: {','.join(expected)})"
            )
    extra = [h for h in header if h not in expected]
    if extra:
        warnings.append(f"{POSES_CSV}: extra columns ignored: {', '.join(extra)}")
    return rows[1:], {name: header.index(name) for name in expected}, len(header)


def _parse_rows(rows: list[list[str]], col: dict[str, int], n_fields: int, m: int,
                csv_path: Path) -> dict:
    """The rows as arrays (one-line errors naming the line and the column)."""
    n = len(rows)
    out = {
        "frame": np.empty(n, dtype=np.int64), "image_files": [], "image_time_s": np.empty(n),
        "pose_time_s": np.empty(n), "tracker_frame": np.empty(n, dtype=np.int64),
        "positions_mm": np.full((n, m, 3), np.nan), "occluded": np.ones((n, m), dtype=bool),
    }
    for r, row in enumerate(rows):
        line = r + 2
        if len(row) < n_fields:
            raise InputError(csv_path, f"line {line}: {len(row)} fields, expected {n_fields}")

        def cell(name: str, row=row) -> str:
            return row[col[name]]

        def where(name: str, line=line) -> str:
            return f"line {line} column {name}"

        out["frame"][r] = _parse_int(cell("frame"), where("frame"), csv_path, allow_empty=False)
        image_file = cell("image_file").strip()
        if not image_file:
            raise InputError(csv_path, f"{where('image_file')}: empty")
        out["image_files"].append(image_file)
        out["image_time_s"][r] = _parse_float(
            cell("image_time_s"), where("image_time_s"), csv_path, allow_empty=False
        )
        pose_time = out["pose_time_s"][r] = _parse_float(
            cell("pose_time_s"), where("pose_time_s"), csv_path, allow_empty=True
        )
        tf = _parse_int(cell("tracker_frame"), where("tracker_frame"), csv_path, allow_empty=True)
        out["tracker_frame"][r] = -1 if tf is None else tf
        if (tf is None) != math.isnan(pose_time):
            raise InputError(
                csv_path,
                f"line {line}: pose_time_s and tracker_frame must be both empty or both set",
            )
        for i in range(1, m + 1):
            occ_name = f"m{i}_occluded"
            occ = cell(occ_name).strip()
            if occ not in ("0", "1"):
                raise InputError(csv_path, f"{where(occ_name)}: {occ!r} is not 0 or 1")
            xyz = [
                _parse_float(
                    cell(f"m{i}_{a}_mm"), where(f"m{i}_{a}_mm"), csv_path, allow_empty=occ == "1"
                )
                for a in "xyz"
            ]
            if occ == "0":
                if tf is None:
                    raise InputError(
                        csv_path, f"{where(occ_name)}: marker visible but the row has no pose"
                    )
                out["positions_mm"][r, i - 1] = xyz
                out["occluded"][r, i - 1] = False
    return out


def _check_order(cols: dict, csv_path: Path) -> None:
    """Frame numbers and image times strictly increase; pose times never go back."""
    frame, image_time = cols["frame"], cols["image_time_s"]
    for r in range(1, len(frame)):
        if frame[r] <= frame[r - 1]:
            raise InputError(csv_path, f"line {r + 2} column frame: {frame[r]} does not increase")
        if image_time[r] <= image_time[r - 1]:
            raise InputError(
                csv_path, f"line {r + 2} column image_time_s: {image_time[r]!r} does not increase"
            )
    posed = np.flatnonzero(cols["tracker_frame"] >= 0)
    bad = np.flatnonzero(np.diff(cols["pose_time_s"][posed]) < 0)
    if bad.size:
        r = int(posed[bad[0] + 1])
        raise InputError(csv_path, f"line {r + 2} column pose_time_s: goes back in time")


def _check_images(path: Path, images_dir: Path, image_files: list[str], csv_path: Path,
                  warnings: list[str]) -> None:
    """Every row's image exists; images without a row and temporaries are noted (a killed recording)."""
    listed = set()
    for r, f in enumerate(image_files):
        p = path / f
        if not p.is_file():
            raise InputError(csv_path, f"line {r + 2} column image_file: image {f} is missing")
        listed.add(p.resolve())
    on_disk = [p for p in images_dir.iterdir() if _IMAGE_RE.match(p.name)]
    orphans = sorted(p.name for p in on_disk if p.resolve() not in listed)
    if orphans:
        warnings.append(
            f"{len(orphans)} image(s) without a row ignored (frame in flight of an interrupted "
            f"recording?): {', '.join(orphans[:5])}"
        )
    temps = sorted(p.name for p in images_dir.iterdir()
                   if p.name.startswith(".") and ".partial-" in p.name)
    if temps:
        warnings.append(
            f"{len(temps)} unfinished temporary image(s) ignored: {', '.join(temps[:5])}"
        )


# --------------------------------------------------------------------------------------------------
# Replay sources


def _median_rate_hz(t: np.ndarray) -> float | None:
    d = np.diff(np.asarray(t, dtype=float))
    d = d[np.isfinite(d) & (d > 0)]
    return float(1.0 / np.median(d)) if d.size else None


class DatasetFrameSource:
    """Replay a recorded dataset's images as a FrameSource (in row order, recorded times).

    ``index`` counts delivered frames from 0; ``timestamp_s`` is ``image_time_s``.

    Parameters
    ----------
    path : str, Path or Dataset
    """

    def __init__(self, path: str | Path | Dataset):
        self.dataset = path if isinstance(path, Dataset) else open_dataset(path)
        self._i = 0
        self._closed = False
        self._shape: tuple[int, ...] | None = None

    def read(self) -> ScreenFrame | None:
        """The next frame, or ``None`` at the end (or after close)."""
        ds = self.dataset
        if self._closed or self._i >= len(ds):
            return None
        img = ds.load_image(self._i)
        if self._shape is None:
            self._shape = img.shape
        elif img.shape != self._shape:
            raise InputError(
                ds.image_path(self._i),
                f"image size {img.shape[1]}x{img.shape[0]} "
                f"differs from the first image's {self._shape[1]}x{self._shape[0]}",
            )
        f = ScreenFrame(image=img, timestamp_s=float(ds.image_time_s[self._i]), index=self._i)
        self._i += 1
        return f

    def describe(self) -> dict:
        """JSON-ready: ``kind`` ("dataset"), ``path``, ``n_frames``, ``size_px`` (or None before
        the first read), ``rate_hz`` (median frame rate of the recording, Hz)."""
        ds = self.dataset
        return {
            "kind": "dataset",
            "path": str(ds.path),
            "n_frames": len(ds),
            "size_px": None if self._shape is None else [self._shape[1], self._shape[0]],
            "rate_hz": _median_rate_hz(ds.image_time_s),
        }

    def close(self) -> None:
        """Stop the replay; safe to call twice."""
        self._closed = True


class DatasetPoseSource:
    """Replay a recorded dataset's poses as a PoseSource: one sample per row.

    Each row gives one :class:`TrackerSample` with ``timestamp_s = pose_time_s`` (for a row
    without a pose, recorded before the tracker's first sample: ``image_time_s`` and all markers
    occluded) and ``frame_number`` = the row's ``frame`` (a recording paired by "latest" repeats
    a tracker sample on several rows when frames come faster than tracker samples, so the
    tracker's own numbers would not strictly increase; they stay in
    :attr:`Dataset.tracker_frame`).

    Parameters
    ----------
    path : str, Path or Dataset
    """

    def __init__(self, path: str | Path | Dataset):
        self.dataset = path if isinstance(path, Dataset) else open_dataset(path)
        self._i = 0
        self._closed = False
        self._last_t = -np.inf

    def read(self) -> TrackerSample | None:
        """The next sample, or ``None`` at the end (or after close)."""
        ds = self.dataset
        if self._closed or self._i >= len(ds):
            return None
        i = self._i
        t = float(ds.pose_time_s[i]) if ds.tracker_frame[i] >= 0 else float(ds.image_time_s[i])
        t = max(t, self._last_t)
        self._last_t = t
        s = TrackerSample(
            frame_number=int(ds.frame[i]),
            timestamp_s=t,
            marker_names=ds.marker_names,
            positions_mm=np.array(ds.positions_mm[i]),
            occluded=np.array(ds.occluded[i]),
        )
        self._i += 1
        return s

    def describe(self) -> dict:
        """JSON-ready: ``kind`` ("dataset"), ``path``, ``n_samples``, ``marker_names``,
        ``rate_hz`` (median rate of distinct pose times, Hz)."""
        ds = self.dataset
        posed = ds.pose_time_s[ds.has_pose]
        return {
            "kind": "dataset",
            "path": str(ds.path),
            "n_samples": len(ds),
            "marker_names": list(ds.marker_names),
            "rate_hz": _median_rate_hz(np.unique(posed)),
        }

    def close(self) -> None:
        """Stop the replay; safe to call twice."""
        self._closed = True
