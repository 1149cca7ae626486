#!/usr/bin/env bash
# All set-up on a fresh Debian/Ubuntu machine: Mesa's EGL/OpenGL libraries (the GPU backend runs on
# them, on llvmpipe where there is no GPU) and a virtual environment in .venv with the pinned
# Python packages. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

MESA_PACKAGES="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri"
if command -v dpkg >/dev/null 2>&1 && ! dpkg -s $MESA_PACKAGES >/dev/null 2>&1; then
  if [ "$(id -u)" -eq 0 ]; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q
    apt-get install -y -q $MESA_PACKAGES
  else
    echo "setup: missing $MESA_PACKAGES; install them (sudo apt-get install $MESA_PACKAGES)" \
         "or the engine will use its numpy backend only" >&2
  fi
fi

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
