"""Named appearances of the twin's B-mode: scanner and tissue settings fitted to real ultrasound.

An appearance is a set of :class:`~sim.ultrasound.UltrasoundParams` fields that the scenario's
``ultrasound`` section does not set itself (:data:`FITTED`): the display's white level, the
tissue's attenuation and how much of it the depth gain makes up, the transmit aperture (which
sets the lateral speckle size), the bone's specular echo, own backscatter and attenuation (how
deep its echo reaches), the soft tissue's structure (its echogenicity's spread in dB, its size
and elongation along the skin), a band under the skin brighter or darker than the tissue below
it, and how strongly the fascia lines reflect. A file that predates a setting leaves it at the default. ``ideal`` is the twin as it was built (the dataclass defaults); every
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

__all__ = ["APPEARANCE_DIR", "BOUNDS", "FITTED", "AppearanceFit", "appearance_anatomy",
           "appearance_loss", "appearance_names", "appearance_overrides", "fit_appearance"]

APPEARANCE_DIR = Path(__file__).parent / "appearances"

#: The fields an appearance sets, and the range the fit searches in.
BOUNDS: dict[str, tuple[float, float]] = {
    "white_level_db": (10.0, 80.0),
    # soft tissue: fat about 0.5, muscle about 1 (across its fibres up to 1.3; Szabo 2004);
    # tissue-mimicking phantom materials 0.3-1.5
    "attenuation_db_cm_mhz": (0.3, 1.5),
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
    # ... this much brighter (or darker) than below: fat is hypoechoic; a phantom's top layer
    # can be far brighter than its deep material
    "subcutaneous_echogenicity_db": (-10.0, 30.0),
    # the fascia lines at layer_depths_mm (a gel phantom has none)
    "layer_reflection": (0.0, 0.003),
    # the bone surface's roughness under the mesh (its relief along the beam, RMS, mm; its
    # correlation length stays at the default), the bone echo's amplitude spread along the surface
    # (dB) and the share of it scattered diffusely: a cortex is rough on the scale of the
    # wavelength (Mattausch & Goksel 2016), a phantom's cast resin less so
    "bone_roughness_mm": (0.0, 1.5),
    "bone_echo_variation_db": (0.0, 8.0),
    "bone_diffuse_fraction": (0.0, 0.5),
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


def appearance_anatomy(name: str) -> dict:
    """The phantom overrides (:func:`sim.phantom.library.build_phantom`'s ``overrides``) of the
    twin frames appearance ``name`` was fitted on, e.g. ``{"tissue": {"skin_depth_mm": 10}}`` for
    a fit to a recording whose bone lies shallower than kyoto-lp2a's; the benches measure each
    appearance on that anatomy. ``{}`` for ``ideal`` and for a file that does not say (the
    default phantom). A scenario's own ``phantom`` section is not changed by an appearance."""
    if name == "ideal":
        return {}
    appearance_overrides(name)  # the name's checks
    return dict(json.loads((APPEARANCE_DIR / f"{name}.json").read_text()).get("anatomy") or {})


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
                   real: dict[str, dict], *, max_evaluations: int = 150,
                   keys: tuple[str, ...] = FITTED, starts: int = 0, seed: int = 0) -> AppearanceFit:
    """Fit ``keys`` (default every one of :data:`FITTED`; the rest stay at ``base``'s) so that
    the twin's statistics (``statistics_of(params)``: e.g.
    :func:`~sim.ultrasound.realism.recording_statistics` of frames simulated with them) lie in
    the real recordings' ranges (``real``: name -> statistics). Deterministic: the simulator's
    seeds are fixed, so each set of parameters gives one loss. ``starts`` > 0 first evaluates that
    many points drawn uniformly in the box (seeded by ``seed``), and the search starts from the
    best of them and ``base`` (Nelder-Mead alone stays near where it starts)."""
    from scipy.optimize import minimize

    unknown = [k for k in keys if k not in BOUNDS]
    if unknown or not keys:
        raise ValueError(f"fit_appearance: keys {unknown or '(none)'}: not appearance settings ({', '.join(FITTED)})")
    lo = np.array([BOUNDS[k][0] for k in keys])
    hi = np.array([BOUNDS[k][1] for k in keys])
    x0 = np.array([getattr(base, k) for k in keys], float)
    cache: dict[tuple, tuple[float, dict]] = {}

    def evaluate(u: np.ndarray) -> tuple[float, dict]:
        x = lo + (hi - lo) * np.clip(u, 0.0, 1.0)  # searched in the unit box
        key = tuple(np.round(x, 4))
        if key not in cache:
            stats = statistics_of(dataclasses.replace(base, **dict(zip(keys, (float(v) for v in x)))))
            cache[key] = (appearance_loss(stats, real), stats)
        return cache[key]

    u0 = (np.clip(x0, lo, hi) - lo) / (hi - lo)
    before, stats0 = evaluate(u0)
    rng = np.random.default_rng(seed)
    for u in rng.uniform(0.0, 1.0, (max(int(starts), 0), len(keys))):
        if evaluate(u)[0] < evaluate(u0)[0]:
            u0 = u
    res = minimize(lambda u: evaluate(u)[0], u0, method="Nelder-Mead",
                   options={"maxfev": max(max_evaluations - len(cache), 1), "xatol": 1e-3, "fatol": 1e-4,
                            "initial_simplex": np.vstack([u0] + [np.clip(u0 + 0.25 * e, 0, 1) if u0 @ e < 0.75
                                                                  else u0 - 0.25 * e for e in np.eye(len(keys))])})
    x = np.round(lo + (hi - lo) * np.clip(res.x, 0.0, 1.0), 3)  # as the file will hold them
    after, stats1 = evaluate((x - lo) / (hi - lo))
    params = {k: float(getattr(base, k)) for k in FITTED} | {k: float(v) for k, v in zip(keys, x)}
    return AppearanceFit(params, before, after, stats0, stats1, len(cache))
