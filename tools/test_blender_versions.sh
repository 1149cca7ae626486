#!/usr/bin/env bash
# The Blender-layer tests that CI also runs on the LTS releases the manifest accepts (Blender 4.2
# and 4.5, as the bpy modules of PyPI), each in its own virtual environment (.venv-bpy-VERSION, the
# pins of requirements.txt with that bpy). A subset: CI's whole run must stay under 30 minutes.
# Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-python3}"
VERSIONS="${LPV_BLENDER_VERSIONS:-4.2.23 4.5.18}"
# register, extraction, write-back (node group against the engine, in Cycles and EEVEE), frames,
# the CLI, bad input and the operators (4.2 skips those: they open the samples, which 4.2 cannot
# read); the failure-injection cases of test_writeback (13 full bakes) run on 5.0 only. Measured
# here (2 cores): 4.2 about 4 min, 4.5 about 3.5 min, plus 1-2 min each for a fresh environment.
SUBSET=(tests/blender/test_register.py tests/blender/test_extract.py tests/blender/test_frames.py
        tests/blender/test_cli.py tests/blender/test_bad_input.py tests/blender/test_writeback.py
        tests/blender/test_operators.py)
DESELECT=(-k "not failure_leaves_everything_as_it_was")

status=0
for version in $VERSIONS; do
  venv=".venv-bpy-$version"
  if [ ! -x "$venv/bin/python" ]; then
    echo "blender $version: creating $venv"
    "$PYTHON" -m venv "$venv"
  fi
  sed "s/^bpy==.*/bpy==$version/" requirements.txt > "$venv/requirements.txt"
  echo "blender $version: installing the pinned packages with bpy==$version into $venv"
  "$venv/bin/python" -m pip install --disable-pip-version-check --progress-bar off -r "$venv/requirements.txt" \
    | { grep -v '^Requirement already satisfied' || true; }
  SITE="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  echo "$PWD" > "$SITE/lpv_sun_bounce_repo.pth"
  echo "blender $version: $("$venv/bin/python" -c 'import bpy; print("bpy", bpy.app.version_string)')"
  if ! "$venv/bin/python" -m pytest -q -p no:cacheprovider --basetemp="/tmp/lpv-tests-bpy-$version" \
      "${SUBSET[@]}" "${DESELECT[@]}" "$@"; then
    status=1
  fi
done
exit $status
