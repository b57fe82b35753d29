"""Declaring and checking the pipeline's settings: one ``setting()`` per field, one checker.

Each settings dataclass of the pipeline (the trust gate, the 6-DoF tracker, the tracking checks,
the registration options, ...) declares its fields with :func:`setting`, which records the field's
documentation and its allowed range or choices. :func:`check_settings` validates an instance
against them (every settings class calls it in ``__post_init__``), and
:func:`lpguide.config.pipeline_schema` turns the same declarations into the scenario schema's
``pipeline.*`` keys, so the defaults, the documentation and the validation have one source.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from lpguide.errors import UsageError

__all__ = ["check_settings", "setting"]


def setting(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
            choices: tuple | None = None, nullable: bool = False) -> Any:
    """A dataclass field with its documentation and allowed values (``lo``/``hi`` inclusive)."""
    return dataclasses.field(default=default, metadata={"doc": doc, "lo": lo, "hi": hi,
                                                        "choices": choices,
                                                        "nullable": nullable or default is None})


def check_settings(obj: Any, where: str) -> None:
    """Raise :class:`UsageError` naming ``where.field`` when a field breaks its declaration."""
    for f in dataclasses.fields(obj):
        meta = f.metadata
        if "doc" not in meta:
            continue
        v = getattr(obj, f.name)
        key = f"{where}.{f.name}"
        if v is None:
            if not meta["nullable"]:
                raise UsageError(f"{key}: must be set")
            continue
        if meta["choices"] is not None:
            if v not in meta["choices"]:
                raise UsageError(f"{key} = {v!r}: not allowed (choose one of "
                                 f"{', '.join(map(str, meta['choices']))})")
            continue
        kind = type(f.default) if f.default is not None else float
        if kind is bool:
            if not isinstance(v, bool):
                raise UsageError(f"{key} = {v!r}: expected true or false")
            continue
        if kind in (int, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise UsageError(f"{key} = {v!r}: expected a number")
            if kind is int and not float(v).is_integer():
                raise UsageError(f"{key} = {v!r}: expected a whole number")
            if not math.isfinite(v):
                raise UsageError(f"{key} = {v!r}: expected a finite number")
            lo, hi = meta["lo"], meta["hi"]
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
                raise UsageError(f"{key} = {v!r}: out of range (allowed {rng})")
