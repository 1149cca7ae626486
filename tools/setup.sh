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
  echo "setup: creating the virtual environment .venv ($("$PYTHON" --version))"
  "$PYTHON" -m venv .venv
fi
# pip's own lines show what it fetches (a first run downloads about 450 MB: the bpy 5.0.1 wheel is 374 MB); the
# packages already in place are counted, not listed.
echo "setup: installing the pinned packages of requirements.txt into .venv"
.venv/bin/python -m pip install --disable-pip-version-check --progress-bar off -r requirements.txt \
  | { grep -v '^Requirement already satisfied' || true; }
# The repository on the environment's path (a .pth file, as an editable install makes): a Dask
# worker started from this environment (`.venv/bin/dask worker ...`) imports the add-on wherever
# it was started.
SITE="$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
echo "$PWD" > "$SITE/lpv_sun_bounce_repo.pth"
echo "setup: .venv is ready ($(.venv/bin/python -m pip list --disable-pip-version-check 2>/dev/null | tail -n +3 | wc -l) packages)"
