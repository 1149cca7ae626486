#!/usr/bin/env bash
# Set up (scripts/setup.sh), then bake the sample scenes headless and write before/after renders.
# Extra arguments go to scripts/main_job.py (--scene, --backend, --output).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python scripts/main_job.py "$@"
