"""Shared fixtures: phantoms are built once per test session (they take about a second each)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from lpguide.paths import shared_data_dir

os.environ.setdefault("LPGUIDE_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "tests"))


def pytest_configure(config):
    """Each test process (and what it starts) may map at most ``$LPGUIDE_TEST_MEMORY_GB`` of
    address space (default 16; 0: no limit). A runaway allocation then fails the test it happens
    in with a ``MemoryError`` and its traceback; without the limit the kernel's OOM killer takes
    the whole worker, and with it the test it ran, with no word of where (seen once: a worker
    grew to 22.7 GB during a shipped-scenario test that runs in 0.6 GB alone). Only the soft limit
    is set, so a program that reserves more than it uses (Chromium) can be started without it."""
    gb = float(os.environ.get("LPGUIDE_TEST_MEMORY_GB", "16"))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = int(gb * 2**30)
    if gb > 0 and (soft == resource.RLIM_INFINITY or soft > limit) and (hard == resource.RLIM_INFINITY or hard >= limit):
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def pytest_collection_modifyitems(config, items):
    if not shared_data_dir().is_dir():
        skip = pytest.mark.skip(reason=f"shared data not found at {shared_data_dir()}")
        for item in items:
            if "shared_data" in item.keywords:
                item.add_marker(skip)


@pytest.fixture(scope="session")
def visible_human():
    from sim.phantom.library import build_phantom

    return build_phantom("visible-human")


@pytest.fixture(scope="session")
def ssm_mean():
    from sim.phantom.library import build_phantom

    return build_phantom("ssm-mean")


@pytest.fixture(scope="session")
def kyoto_coarse():
    """kyoto-lp2a with a 1 mm mesh (a few seconds), built once for every module that needs it."""
    from sim.phantom.library import build_phantom

    return build_phantom("kyoto-lp2a", overrides={"mesh": {"voxel_mm": 1.0}})


# 8 dynamic frames 15 mm apart along the spine: the drawn estimate changes from frame to frame
# and the predicted 95 % bound is about 2.1 mm (its true error's p95 1.7 mm), so the tests that
# need frames shown allow a 3 mm bound; the safety sweeps keep the 2 mm default
SMALL_RUN = {"phantom": {"name": "ssm-mean"},
             "protocol": {"dynamic_frames": 8, "landmark_captures": ["L2", "L3", "L4"]},
             "mri": {"voxel_mm": [0.6, 0.6, 1.0]},
             "pipeline": {"gate": {"max_predicted_error_mm": 3.0}}}


@pytest.fixture(scope="session")
def small_run(tmp_path_factory):
    """One small run (ssm-mean, 8 dynamic frames, 0.6 mm MRI) as ``lpguide run`` writes it,
    shared by the pipeline and report tests: ``(metrics, run folder)``."""
    import yaml

    from experiments.run import run_scenario

    out = tmp_path_factory.mktemp("small-run")
    scen = out / "s.yaml"
    scen.write_text(yaml.safe_dump(SMALL_RUN))
    metrics = run_scenario(scen, out / "r")
    return metrics, out / "r"


@pytest.fixture(scope="session")
def kyoto():
    from sim.phantom.library import build_phantom

    return build_phantom("kyoto-lp2a")


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``lpguide ARGS`` in a subprocess, as a user would."""
    return subprocess.run([sys.executable, "-m", "lpguide_cli.main", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)
