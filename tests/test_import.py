"""The engine is bpy-free and loads moderngl only when the GPU is first used."""

import subprocess
import sys

from lpv_testing import ROOT


def test_engine_imports_without_bpy_or_moderngl():
    code = "import sys, addon.engine; print('bpy' in sys.modules, 'moderngl' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_no_engine_module_mentions_bpy():
    for path in (ROOT / "addon" / "engine").rglob("*.py"):
        text = path.read_text()
        assert "import bpy" not in text and "from bpy" not in text, path
