"""Named appearances of the twin's B-mode: scanner and tissue settings fitted to real ultrasound.

An appearance is a set of :class:`~sim.ultrasound.UltrasoundParams` fields that the scenario's
``ultrasound`` section does not set itself (:data:`FITTED`): the display's white level, the
tissue's attenuation and how much of it the depth gain makes up, the transmit aperture (which
sets the lateral speckle size), the bone's specular echo, own backscatter and attenuation (how
deep its echo reaches), the soft tissue's structure (its echogenicity's spread in dB, its size
and elongation along the skin) and a band under the skin brighter or darker than the tissue
below it. A file that predates a setting leaves it at the default. ``ideal`` is the twin as it was built (the dataclass defaults); every
other one is a JSON file in ``sim/ultrasound/appearances/`` written by the fitting procedure
(``python -m experiments.fit_appearance``, :func:`fit_appearance`), which holds the fitted
values beside its provenance: the real recordings, the statistics before and after, the loss and
the commit. A scenario picks one by ``ultrasound.appearance``.

The fit (:func:`fit_appearance`) minimises :func:`appearance_loss` over :data:`FITTED` within
:data:`BOUNDS` by Nelder-Mead from the current values: for each statistic of
:data:`sim.ultrasound.realism.STATISTICS`, how far the twin lies outside the range the real
recordings span (widened by 15 %, :func:`~sim.ultrasound.realism.target_range`), in units of
that range's width, plus a tenth of its squared distance from the range's middle (so that,
inside, the fit prefers the middle to an edge).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.ultrasound.params import UltrasoundParams

__all__ = ["APPEARANCE_DIR", "BOUNDS", "FITTED", "AppearanceFit", "appearance_loss",
           "appearance_names", "appearance_overrides", "fit_appearance"]

APPEARANCE_DIR = Path(__file__).parent / "appearances"

#: The fields an appearance sets, and the range the fit searches in.
BOUNDS: dict[str, tuple[float, float]] = {
    "white_level_db": (10.0, 80.0),
    "attenuation_db_cm_mhz": (0.3, 1.0),  # soft tissue: fat about 0.5, muscle about 1 (Szabo 2004)
    "aperture_mm": (4.0, 30.0),
    "specular_echo_db": (30.0, 70.0),
    "tgc_compensation": (0.0, 1.2),  # the share of the attenuation the console's depth gain makes up
    "bone_echogenicity": (0.5, 10.0),  # the cortex's own backscatter
    # the bone's attenuation sets how deep its own echo reaches: cortical bone about 20
    # dB/cm/MHz (a sub-millimetre echo); a phantom's resin bone is far less
    "bone_attenuation_db_cm_mhz": (2.0, 20.0),
    "tissue_texture_db": (0.0, 12.0),  # soft-tissue structure: the local echogenicity's spread
    "tissue_texture_mm": (0.3, 4.0),  # its correlation length along the skin
    "tissue_texture_anisotropy": (1.0, 6.0),  # along the skin / in depth
    "subcutaneous_mm": (0.0, 20.0),  # a band under the dermis ...
    "subcutaneous_echogenicity_db": (-10.0, 15.0),  # ... this much brighter (or darker) than below
}
FITTED = tuple(BOUNDS)


def appearance_names() -> tuple[str, ...]:
    """``ideal`` and the name of every appearance file, sorted."""
    return ("ideal",) + tuple(sorted(p.stem for p in APPEARANCE_DIR.glob("*.json")))


def appearance_overrides(name: str) -> dict[str, float]:
    """The :class:`UltrasoundParams` fields of appearance ``name`` (``ideal``: none)."""
    if name == "ideal":
        return {}
    path = APPEARANCE_DIR / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"unknown ultrasound appearance {name!r} (known: {', '.join(appearance_names())})")
    values = json.loads(path.read_text())["params"]
    unknown = set(values) - set(FITTED)
    if unknown:
        raise ValueError(f"{path}: params {sorted(unknown)} are not appearance settings ({', '.join(FITTED)})")
    return {k: float(v) for k, v in values.items()}


def appearance_loss(twin: dict, real: dict[str, dict], centre_weight: float = 0.1) -> float:
    """How far the twin's statistics are from the real recordings' (module docstring); 0 is not
    reachable unless every statistic sits at its range's middle."""
    from sim.ultrasound.realism import STATISTICS, target_range

    total = 0.0
    for key in STATISTICS:
        values = [r[key] for r in real.values() if np.isfinite(r[key])]
        if not values:
            continue
        lo, hi = target_range(values)
        width = max(hi - lo, 1e-6)
        v = twin[key]
        if not np.isfinite(v):
            total += 1.0  # the twin shows nothing where the real frames show something
            continue
        outside = max(lo - v, 0.0, v - hi) / width
        total += outside + centre_weight * ((v - 0.5 * (lo + hi)) / width) ** 2
    return float(total)


@dataclass
class AppearanceFit:
    """The outcome of :func:`fit_appearance`."""

    params: dict[str, float]
    loss_before: float
    loss_after: float
    stats_before: dict
    stats_after: dict
    evaluations: int


def fit_appearance(statistics_of: Callable[[UltrasoundParams], dict], base: UltrasoundParams,
                   real: dict[str, dict], *, max_evaluations: int = 150) -> AppearanceFit:
    """Fit :data:`FITTED` so that the twin's statistics (``statistics_of(params)``: e.g.
    :func:`~sim.ultrasound.realism.recording_statistics` of frames simulated with them) lie in
    the real recordings' ranges (``real``: name -> statistics). Deterministic: the simulator's
    seeds are fixed, so each set of parameters gives one loss."""
    from scipy.optimize import minimize

    lo = np.array([BOUNDS[k][0] for k in FITTED])
    hi = np.array([BOUNDS[k][1] for k in FITTED])
    x0 = np.array([getattr(base, k) for k in FITTED], float)
    cache: dict[tuple, tuple[float, dict]] = {}

    def evaluate(u: np.ndarray) -> tuple[float, dict]:
        x = lo + (hi - lo) * np.clip(u, 0.0, 1.0)  # searched in the unit box
        key = tuple(np.round(x, 4))
        if key not in cache:
            stats = statistics_of(dataclasses.replace(base, **dict(zip(FITTED, (float(v) for v in x)))))
            cache[key] = (appearance_loss(stats, real), stats)
        return cache[key]

    u0 = (np.clip(x0, lo, hi) - lo) / (hi - lo)
    before, stats0 = evaluate(u0)
    res = minimize(lambda u: evaluate(u)[0], u0, method="Nelder-Mead",
                   options={"maxfev": max_evaluations, "xatol": 1e-3, "fatol": 1e-4,
                            "initial_simplex": np.vstack([u0] + [np.clip(u0 + 0.25 * e, 0, 1) if u0 @ e < 0.75
                                                                  else u0 - 0.25 * e for e in np.eye(len(FITTED))])})
    x = np.round(lo + (hi - lo) * np.clip(res.x, 0.0, 1.0), 3)  # as the file will hold them
    after, stats1 = evaluate((x - lo) / (hi - lo))
    return AppearanceFit({k: float(v) for k, v in zip(FITTED, x)}, before, after, stats0, stats1, len(cache))
