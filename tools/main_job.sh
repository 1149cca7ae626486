#!/usr/bin/env bash
# Set up (tools/setup.sh), then bake the sample scenes headless and write before/after renders.
# Extra arguments go to tools/main_job.py (--scene, --backend, --output).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
exec .venv/bin/python -m tools.main_job "$@"
