"""The pipeline's contract: stats, flux bookkeeping, backend choice and fallback, progress and
cancellation, input validation."""

import os
import subprocess
import sys

import numpy as np
import pytest

from addon.engine import BakeCancelled, SceneData, SceneError, Settings, Sun, bake
from addon.engine.grid import grid_for, make_grid
from lpv_testing import ROOT, floor_scene, random_scene


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_stats_and_flux_bookkeeping(backend, request):
    if backend == "gpu":
        request.getfixturevalue("gpu")
    scene, bounds = random_scene(3)
    vol = bake(scene, Settings(resolution=12, bounds=bounds, iterations=10, rsm_size=256, backend=backend))
    stats = vol.stats
    assert stats["backend"] == backend and stats["backend_reason"] and stats["device"]
    assert set(stats["seconds"]) == {"plan", "rsm", "inject", "occlusion", "propagate", "total"}
    assert stats["cells"] == vol.grid.cell_count
    flux = {k: np.array(v) for k, v in stats["flux"].items()}
    assert np.all(flux["injected"] > 0) and np.all(flux["occluded"] > 0) and np.all(flux["left_grid"] > 0)
    # Conservation over the whole bake: injected = still travelling + occluded + left the grid.
    np.testing.assert_allclose(flux["in_last_step"] + flux["occluded"] + flux["left_grid"], flux["injected"], rtol=1e-3)
    np.testing.assert_allclose(flux["reflected_in_rsm"], flux["injected"] + flux["outside_grid_at_injection"], rtol=1e-9)


def test_auto_falls_back_to_numpy_and_says_why():
    code = (
        "from addon.engine import bake, Settings\n"
        "import sys; sys.path.insert(0, 'tests')\n"
        "from lpv_testing import floor_scene\n"
        "v = bake(floor_scene(2.0), Settings(resolution=4, iterations=1, rsm_size=16))\n"
        "print(v.stats['backend']); print(v.stats['backend_reason'])\n"
    )
    env = dict(os.environ, LPV_DISABLE_GPU="1")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    backend, reason = out.stdout.strip().splitlines()
    assert backend == "cpu" and "LPV_DISABLE_GPU" in reason
    code_gpu = ("from addon.engine import bake, Settings\nimport sys; sys.path.insert(0, 'tests')\n"
                "from lpv_testing import floor_scene\nbake(floor_scene(2.0), Settings(backend='gpu'))")
    failed = subprocess.run([sys.executable, "-c", code_gpu], cwd=ROOT, env=env, capture_output=True, text=True)
    assert failed.returncode != 0 and "GPU backend was requested" in failed.stderr


def test_progress_is_monotonic_and_cancel_stops_between_steps():
    seen = []
    bake(floor_scene(2.0), Settings(resolution=8, iterations=5, rsm_size=32, backend="cpu"), progress=lambda s, f: seen.append((s, f)))
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == pytest.approx(1.0)
    assert {s for s, _ in seen} == {"plan", "rsm", "inject", "occlusion", "propagate"}
    calls = []

    def cancel_after_two_steps():
        calls.append(1)
        return len(calls) > 7  # 5 stage starts, then two propagation steps

    with pytest.raises(BakeCancelled):
        bake(floor_scene(2.0), Settings(resolution=8, iterations=50, rsm_size=32, backend="cpu"), should_cancel=cancel_after_two_steps)
    assert len(calls) == 8


def test_bad_input_is_refused_with_a_readable_message():
    tris = floor_scene(2.0).triangles.copy()
    tris[1, 2, 0] = np.nan
    with pytest.raises(SceneError, match="triangle 1"):
        SceneData(tris, np.ones((2, 3)), Sun((0, 0, -1), (1, 1, 1)))
    with pytest.raises(SceneError):
        SceneData(tris[:, :2], np.ones((2, 3)), Sun((0, 0, -1), (1, 1, 1)))
    with pytest.raises(SceneError):
        Sun((0, 0, 0), (1, 1, 1))
    with pytest.raises(SceneError):
        SceneData(np.zeros((0, 3, 3)), np.zeros((0, 3)), Sun((0, 0, -1), (1, 1, 1))).bounds()
    for bad in (dict(backend="cuda"), dict(resolution=0), dict(iterations=-1), dict(reemission="x"), dict(bounds=((0, 0, 0), (-1, 1, 1)))):
        with pytest.raises(ValueError):
            Settings(**bad)


def test_grids():
    g = make_grid((-4, -4, 0), (4, 4, 8), 32)
    assert g.dims == (32, 32, 32) and g.cell_size == 0.25 and g.origin == (-4.0, -4.0, 0.0)
    flat = make_grid((0, 0, 0), (4, 2, 0), 8)
    assert flat.dims == (8, 4, 1) and flat.cell_size == 0.5
    assert make_grid((0, 0, 0), (1, 64, 3), (1, 64, 3)).dims == (1, 64, 3)
    # Auto bounds keep half a cell of margin, so surfaces on the scene's box inject inside it.
    auto = grid_for((np.zeros(3), np.array([4.0, 4.0, 2.0])), None, 9)
    assert auto.cell_size == 0.5 and auto.dims == (9, 9, 5)
    assert auto.origin[0] == pytest.approx(-0.25)
