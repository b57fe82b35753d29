"""Progress bars for steps that take seconds: live on a terminal, quiet in logs and CI."""

from __future__ import annotations

import sys
from collections.abc import Iterable

from tqdm import tqdm


def progress(iterable: Iterable, *, desc: str, total: int | None = None, unit: str = "it") -> Iterable:
    """Wrap ``iterable`` in a tqdm bar on stderr when it is a terminal; otherwise pass it through."""
    if not sys.stderr.isatty():
        return iterable
    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=False, mininterval=0.2)
