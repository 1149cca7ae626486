#!/usr/bin/env bash
# Set up (tools/setup.sh), lint (ruff, ruff.toml), run the whole test suite on Blender 5.0, then the
# Blender-layer subset on 4.2 LTS and 4.5 LTS (tools/test_blender_versions.sh). Extra arguments go
# to the first pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
echo "lint: ruff check ."
.venv/bin/ruff check .
status=0
.venv/bin/python -m pytest -q tests "$@" || status=$?
# The Blender-layer subset on Blender 4.2 LTS and 4.5 LTS (tools/test_blender_versions.sh);
# LPV_BLENDER_VERSIONS="" skips it, LPV_BLENDER_VERSIONS=4.5.18 runs one.
if [ -n "${LPV_BLENDER_VERSIONS-4.2.23 4.5.18}" ]; then
  LPV_BLENDER_VERSIONS="${LPV_BLENDER_VERSIONS-4.2.23 4.5.18}" bash tools/test_blender_versions.sh || status=1
fi
exit $status
