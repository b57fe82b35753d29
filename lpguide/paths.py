"""Where the project's own files and the shared real data live."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PHANTOMS_DIR = REPO_ROOT / "phantoms"
SCENARIOS_DIR = REPO_ROOT / "scenarios"


def shared_data_dir() -> Path:
    """The real public data folder: ``$LPGUIDE_SHARED_DATA`` or ``../shared/data`` beside the repo."""
    env = os.environ.get("LPGUIDE_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def cache_dir() -> Path:
    """Cache for generated data (phantom MRIs): ``$LPGUIDE_CACHE`` or ``<repo>/.cache``."""
    env = os.environ.get("LPGUIDE_CACHE")
    return Path(env) if env else REPO_ROOT / ".cache"
