#!/usr/bin/env bash
# Create .venv and install lpguide (editable) with its test tools; idempotent and quiet when done.
# Open3D needs the system library libusb-1.0: installed here when we are root, else we stop and say how.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

have_libusb() { ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so\.0'; }
if ! have_libusb; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing system library libusb-1.0-0 (needed by Open3D)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "bootstrap: Open3D needs libusb-1.0; run: sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
  fi
fi

# The browser view's test (tests/test_live.py) runs a real headless Chromium: Debian's chromium and
# chromium-driver, installed here when we are root (about a minute, once); elsewhere that test is skipped.
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "bootstrap: installing chromium and chromium-driver (the browser view's test)"
    { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; } \
      || echo "bootstrap: could not install chromium; the browser test will be skipped" >&2
  fi
fi

stamp=.venv/.lpguide-installed
# A fresh .venv takes about 2 GB, and pip unpacks the wheels beside it: say so at once, not as an OSError later.
need_mb=2500
free_mb=$(df -Pm . | awk 'NR==2 {print $4}')
if [ ! -f "$stamp" ] && [ -n "$free_mb" ] && [ "$free_mb" -lt "$need_mb" ]; then
  echo "bootstrap: $(pwd) has ${free_mb} MB free; installing .venv needs about ${need_mb} MB" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv"
  "$PY" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  # On x86-64 Linux the project asks for Open3D's CPU build (open3d-cpu); a .venv made earlier holds the
  # CUDA build (open3d), which owns the same files: take it out first so the two do not overlap.
  if [ "$(uname -s)-$(uname -m)" = Linux-x86_64 ] && .venv/bin/python -m pip show -q open3d >/dev/null 2>&1; then
    .venv/bin/python -m pip uninstall -q -y open3d open3d-cpu 2>/dev/null || true
  fi
  echo "bootstrap: installing lpguide and its dependencies into .venv (first run takes a few minutes)"
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
  .venv/bin/python -m pip install -q --no-cache-dir --disable-pip-version-check -e '.[dev,render]' 2>&1 | grep -v '^WARNING: Location' || true
  if ! err=$(.venv/bin/python -c "import lpguide, sim, open3d, pydicom, trimesh" 2>&1); then
    echo "bootstrap: the install into .venv is incomplete (${err##*$'\n'}); pip's messages above say why" >&2
    exit 1
  fi
  touch "$stamp"
fi
