"""Shared fixtures: phantoms are built once per test session (they take about a second each)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lpguide.paths import shared_data_dir

os.environ.setdefault("LPGUIDE_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "tests"))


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
def kyoto():
    from sim.phantom.library import build_phantom

    return build_phantom("kyoto-lp2a")


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``lpguide ARGS`` in a subprocess, as a user would."""
    return subprocess.run([sys.executable, "-m", "lpguide_cli.main", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)
