"""``python -m lpguide.report RUN_DIR``: (re)write a run folder's report.html."""

from __future__ import annotations

import sys
import time

from lpguide.errors import InputError
from lpguide.report import report_run_dir


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print("usage: python -m lpguide.report RUN_DIR   (writes RUN_DIR/report.html)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        out = report_run_dir(argv[0])
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return err.exit_code
    print(f"{out} ({out.stat().st_size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
