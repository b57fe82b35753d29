"""Every scenario in scenarios/ and every sweep in sweeps/ runs end to end (at reduced size).

A shipped file that crashes `lpguide run` is a bug a user meets first. Each scenario file, and
every distinct value of every sweep axis, is run through simulate + process + score with the
work made small (few scan lines and samples, few frames, a coarse MRI and phantom mesh) but
nothing else changed: the phantom, its options, the protocol's shape, the tracking, the motion
and the pipeline settings are the file's own.
"""

from __future__ import annotations

import copy
import functools
import json

import pytest

from experiments.run import run_scenario
from experiments.sweep import load_sweep
from lpguide.paths import REPO_ROOT
from sim.scenario import load_scenario, validate

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]

SCENARIOS = sorted((REPO_ROOT / "scenarios").glob("*.yaml"))
SWEEPS = sorted((REPO_ROOT / "sweeps").glob("*.yaml"))


def reduced(s: dict) -> dict:
    """The same experiment, made small: the sizes of the work, never its kind."""
    r = copy.deepcopy(s)
    r["mri"]["voxel_mm"] = [1.5, 1.5, 2.0]
    r["ultrasound"]["lines"] = min(r["ultrasound"]["lines"], 48)
    r["ultrasound"]["samples"] = min(r["ultrasound"]["samples"], 300)
    r["protocol"]["dynamic_frames"] = min(r["protocol"]["dynamic_frames"], 3)
    r["protocol"]["frame_rate_hz"] = min(r["protocol"]["frame_rate_hz"], 0.15)
    return validate(r)


def _key(s: dict) -> str:
    return json.dumps(s, sort_keys=True)


def _cases() -> list:
    """(label, reduced scenario) for every scenario file and every distinct sweep axis value."""
    seen, cases = set(), []

    def add(label, s):
        r = reduced(s)
        if _key(r) not in seen:
            seen.add(_key(r))
            cases.append(pytest.param(r, id=label))

    for path in SCENARIOS:
        add(path.stem, load_scenario(path))
    for path in SWEEPS:
        sweep = load_sweep(path)

        def values(run, sweep=sweep):  # the seed only changes random draws; the loader checks every seed
            if sweep.mode == "cases":  # a case's keys; its injected faults are test_faults' own
                keys = sweep.cases[run.values["case"]]
                return {(k, json.dumps(v)) for k, v in keys.items() if k != "faults.tracking"}
            return {(k, json.dumps(v)) for k, v in run.values.items() if k != "seed"}

        # every value of every axis at least once, in few runs (greedy set cover)
        wanted = set().union(*(values(run) for run in sweep.runs))
        if sweep.mode == "cases":  # the base case too
            add(f"{path.stem}:base", sweep.base)
        while wanted:
            run = max(sweep.runs, key=lambda r: len(values(r) & wanted))
            wanted -= values(run)
            add(f"{path.stem}:{run.run_id}", run.scenario)
    return cases


@pytest.fixture(autouse=True, scope="module")
def coarse_phantoms():
    """Phantoms built once per (name, options), with a 1 mm mesh for the procedural one."""
    import sim.session
    from sim.phantom import library

    real = library.build_phantom

    @functools.cache
    def cached(name, seed=None, overrides_json="null", levels=None):
        overrides = json.loads(overrides_json) or {}
        if name == "kyoto-lp2a":
            overrides = {**overrides, "mesh": {"voxel_mm": 1.0}}
        return real(name, seed=seed, overrides=overrides, levels=list(levels) if levels else None)

    def build(name, seed=None, overrides=None, levels=None):
        return cached(name, seed, json.dumps(overrides, sort_keys=True),
                      tuple(levels) if levels else None)

    mp = pytest.MonkeyPatch()
    mp.setattr(sim.session, "build_phantom", build)
    yield
    mp.undo()


def test_every_file_is_covered():
    """The shipped files are all here (a new scenario or sweep is picked up by this module)."""
    assert len(SCENARIOS) >= 8 and len(SWEEPS) >= 3
    labels = [c.id for c in _cases()]
    for path in SCENARIOS:
        assert path.stem in labels or any(path.stem in lb for lb in labels), path


@pytest.mark.parametrize("scenario", _cases())
def test_shipped_scenario_runs(tmp_path, scenario):
    """simulate + process + score completes and writes the run's files and metrics."""
    out = tmp_path / "run"
    metrics = run_scenario(scenario, out, report=False)
    assert json.loads((out / "metrics.json").read_text()) == metrics
    assert metrics["n_frames_dynamic"] == scenario["protocol"]["dynamic_frames"]
    assert metrics["tre_mm_median"] is not None
    for name in ("scenario.yaml", "dataset/poses.csv", "results/registration.json",
                 "results/estimates.npz"):
        assert (out / name).is_file(), name
