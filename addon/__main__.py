"""`python -m addon ...`: the command line (addon/cli.py has it all, and its documentation)."""

from __future__ import annotations

import os
import sys

from .cli import main

if __name__ == "__main__":
    code = main()
    bpy = sys.modules.get("bpy")
    if bpy is not None and bpy.app.version < (5, 0, 0):
        # The bpy module of Blender 4.2 crashes, and 4.5's hangs, in its exit handlers once an
        # add-on class has been registered: the result is printed, so leave without them.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
