"""Pictures to annotate bone surfaces on real frames by hand, and to check an annotation.

The procedure is in ``annotations/README.md``. Two pictures:

``grid``: one frame of a PLUS sequence, cropped and scaled up, with a 20-pixel grid labelled in
the stored frame's pixel coordinates (rows on the left, columns at the top and bottom), from which
the annotator reads the polyline vertices ``(column, row)``;

``check``: every annotated frame of an annotation file with its polylines drawn over it (green:
clear, orange: uncertain; solid: echo, dotted: shadow apex), six frames per picture.

    python -m experiments.annotate grid SEQUENCE.mha FRAME OUT.png [--rows 100 500] [--cols 180 640] [--scale 2.2]
    python -m experiments.annotate check ANNOTATION.json OUT_PREFIX [--rows 90 330] [--cols 290 640]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from lpguide.errors import InputError, LpguideError
from lpguide.imaging.annotation import BoneAnnotation, load_annotation
from lpguide.io_utils import atomic_write, check_output_file
from lpguide.paths import shared_data_dir


def read_frames(sequence: Path) -> np.ndarray:
    """(N, H, W) uint8 frames of a PLUS sequence file."""
    from lpguide.plus.sequence import read_plus_sequence

    imgs = np.asarray(read_plus_sequence(sequence).images)
    return imgs[..., 0] if imgs.ndim == 4 else imgs


def grid_picture(frame: np.ndarray, rows: tuple[int, int], cols: tuple[int, int], scale: float,
                 segments=(), label: str = "") -> np.ndarray:
    """The crop ``rows`` x ``cols`` of ``frame`` scaled by ``scale``, a labelled 20-px grid and
    the given annotation ``segments`` drawn over it."""
    r0, r1 = rows
    c0, c1 = cols
    a = cv2.resize(np.ascontiguousarray(frame[r0:r1, c0:c1]), None, fx=scale, fy=scale,
                   interpolation=cv2.INTER_CUBIC)
    a = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
    lines = a.copy()
    for r in range(r0 - r0 % 20 + 20, r1, 20):
        y = int((r - r0) * scale)
        cv2.line(lines, (0, y), (a.shape[1], y), (0, 160, 255) if r % 100 == 0 else (0, 90, 140), 1)
        cv2.putText(a, str(r), (2, y - 2), 0, 0.5, (0, 255, 255), 1)
    for c in range(c0 - c0 % 20 + 20, c1, 20):
        x = int((c - c0) * scale)
        cv2.line(lines, (x, 0), (x, a.shape[0]), (255, 120, 0) if c % 100 == 0 else (140, 70, 0), 1)
        if c % 40 == 0:
            cv2.putText(a, str(c), (x - 14, 16), 0, 0.5, (255, 255, 0), 1)
            cv2.putText(a, str(c), (x - 14, a.shape[0] - 24), 0, 0.5, (255, 255, 0), 1)
    a = cv2.addWeighted(lines, 0.35, a, 0.65, 0)
    for seg in segments:
        color = (0, 255, 0) if seg.confidence == "clear" else (0, 140, 255)
        p = np.array([((u - c0) * scale, (v - r0) * scale) for u, v in seg.points], np.int32)
        if seg.kind == "echo":
            cv2.polylines(a, [p], False, color, 1)
        else:
            for q in p:
                cv2.circle(a, (int(q[0]), int(q[1])), 2, color, -1)
    if label:
        cv2.putText(a, label, (a.shape[1] - 110, a.shape[0] - 8), 0, 0.5, (0, 255, 0), 1)
    return a


def check_pictures(ann: BoneAnnotation, frames: np.ndarray, rows: tuple[int, int],
                   cols: tuple[int, int], scale: float = 1.4) -> list[np.ndarray]:
    """Every annotated frame with its polylines, six per picture (3 rows x 2)."""
    tiles = [grid_picture(frames[i], rows, cols, scale, ann.frames[i], f"frame {i}")
             for i in ann.frame_indices]
    out = []
    for g in range(0, len(tiles), 6):
        t = tiles[g:g + 6] + [np.zeros_like(tiles[0])] * (6 - len(tiles[g:g + 6]))
        out.append(np.vstack([np.hstack(t[k:k + 2]) for k in (0, 2, 4)]))
    return out


def _write_png(path: Path, img: np.ndarray) -> None:
    """Write a new PNG (an existing file is never replaced: choose a new name)."""
    check_output_file(path)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError(path, "could not encode the picture")
    atomic_write(path, buf.tobytes())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.annotate", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("grid", help="one frame with a labelled pixel grid")
    g.add_argument("sequence", type=Path)
    g.add_argument("frame", type=int)
    g.add_argument("out", type=Path)
    g.add_argument("--rows", type=int, nargs=2, default=(100, 500))
    g.add_argument("--cols", type=int, nargs=2, default=(180, 640))
    g.add_argument("--scale", type=float, default=2.2)
    c = sub.add_parser("check", help="every annotated frame with its polylines")
    c.add_argument("annotation", type=Path)
    c.add_argument("out_prefix", type=Path, help="writes OUT_PREFIX-0.png, -1.png, ...")
    c.add_argument("--rows", type=int, nargs=2, default=(90, 330))
    c.add_argument("--cols", type=int, nargs=2, default=(290, 640))
    args = p.parse_args(argv)
    try:
        if args.cmd == "grid":
            frames = read_frames(args.sequence)
            if not 0 <= args.frame < len(frames):
                raise InputError(args.sequence, f"has no frame {args.frame} ({len(frames)} frames)")
            _write_png(args.out, grid_picture(frames[args.frame], tuple(args.rows), tuple(args.cols),
                                              args.scale, label=f"frame {args.frame}"))
        else:
            ann = load_annotation(args.annotation)
            frames = read_frames(shared_data_dir() / ann.source_file)
            for k, pic in enumerate(check_pictures(ann, frames, tuple(args.rows), tuple(args.cols))):
                _write_png(Path(f"{args.out_prefix}-{k}.png"), pic)
    except LpguideError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
