"""Run the Blender tests inside a real Blender binary (not only the bpy module):

    blender --background --factory-startup --python-exit-code 1 --python tests/run_in_blender.py [-- pytest args]

Blender's bundled Python has no pytest: this script puts the project's .venv site-packages at the
END of sys.path (Blender's own numpy and modules keep precedence; the venv is the same Python
minor version, 3.11) and the repository root at the front, then runs pytest on tests/blender.
The exit status is pytest's, so --python-exit-code 1 turns a failure into Blender's exit code."""

import glob
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
for site in glob.glob(os.path.join(ROOT, ".venv", "lib", "python3*", "site-packages")):
    if site not in sys.path:
        sys.path.append(site)

try:
    import pytest
except ImportError:
    sys.stderr.write("run_in_blender: pytest not found; run `bash tools/setup.sh` first (it creates .venv)\n")
    sys.exit(1)

args = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
status = pytest.main(["-q", os.path.join(ROOT, "tests", "blender")] + args)
if status != 0:
    raise SystemExit(int(status))  # with --python-exit-code 1, Blender exits non-zero
