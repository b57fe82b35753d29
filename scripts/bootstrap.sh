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

stamp=.venv/.lpguide-installed
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv"
  "$PY" -m venv .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "bootstrap: installing lpguide and its dependencies into .venv (first run takes a few minutes)"
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
  .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev,render]' 2>&1 | grep -v '^WARNING: Location' || true
  .venv/bin/python -c "import lpguide, sim, open3d, pydicom, trimesh" 
  touch "$stamp"
fi
