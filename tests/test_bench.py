"""The benchmark runs and prints its numbers (it asserts nothing about speed)."""

import subprocess
import sys

from lpv_testing import ROOT


def test_bench_smoke():
    cmd = [sys.executable, "-m", "addon.engine.bench", "--quick", "--grids", "16", "--repeats", "1"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "== backend cpu" in done.stdout and "Mcell*it/s" in done.stdout and "peak RSS" in done.stdout
