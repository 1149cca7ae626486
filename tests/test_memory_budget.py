"""The memory budget: bake() estimates what it needs (memory.estimate_bake_bytes) and refuses a bake
over budget before allocating anything; the estimate is checked against tracemalloc's peak."""

from __future__ import annotations

import re
import tracemalloc

import numpy as np
import pytest

from addon.engine import BakeTooLarge, Settings, bake, bounce, estimate_bake_bytes, inject, memory, occlusion, propagate, rsm
from addon.engine.grid import grid_for
from addon.engine.memory import available_memory_bytes
from lpv_testing import floor_scene, random_scene

BUFFERS = {
    "rsm_textures", "injected_volume", "state_volumes", "accumulated_volume", "geometry_volume",
    "face_transmittance", "propagation_temporaries", "peak",
}


def test_available_memory_is_known_here():
    available = available_memory_bytes()
    assert isinstance(available, int) and available > 0


def test_settings_field():
    assert Settings().memory_budget_bytes is None
    assert Settings(memory_budget_bytes=2e9).memory_budget_bytes == 2_000_000_000
    for bad in (0, -5, 1.5):
        with pytest.raises(ValueError):
            Settings(memory_budget_bytes=bad)


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
@pytest.mark.parametrize("budget", [None, 2_000_000_000])
def test_a_1024_cubed_bake_is_refused_before_allocating(backend, budget, request):
    if backend == "gpu":
        request.getfixturevalue("gpu")
    scene = floor_scene(8.0)
    settings = Settings(resolution=1024, bounds=((-4, -4, -4), (4, 4, 4)), backend=backend, memory_budget_bytes=budget)
    estimate = estimate_bake_bytes(grid_for(scene.bounds(), settings.bounds, 1024), settings, scene, backend)
    assert estimate["peak"] > 48 * 1024**3  # one float32 SH volume of 1024^3 cells alone is 51.5 GB
    tracemalloc.start()
    try:
        with pytest.raises(BakeTooLarge) as info:
            bake(scene, settings)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    message = str(info.value)
    print(f"\n{backend}, budget {budget}: {message} (traced peak {peak / 1e6:.2f} MB)")
    assert isinstance(info.value, MemoryError) and isinstance(info.value, ValueError)
    assert "\n" not in message and "1024^3" in message and "lower the resolution" in message
    value, unit = re.search(r"needs ~([\d.]+) (GB|TB)", message).groups()
    needed = float(value) * {"GB": 1e9, "TB": 1e12}[unit]
    assert needed == pytest.approx(estimate["peak"], rel=0.06)
    assert ("2.0 GB" in message) if budget else ("available memory" in message)
    assert peak < 20e6  # nothing of the bake's size was allocated


def test_estimate_lists_every_buffer():
    scene, bounds = random_scene(3)
    settings = Settings(resolution=32, bounds=bounds, rsm_size=512, backend="cpu")
    estimate = estimate_bake_bytes(grid_for(scene.bounds(), bounds, 32), settings, scene)
    assert BUFFERS <= set(estimate) and all(isinstance(v, int) and v >= 0 for v in estimate.values())
    without = estimate_bake_bytes(grid_for(scene.bounds(), bounds, 32), Settings(resolution=32, bounds=bounds, occlusion=False), scene)
    assert "geometry_volume" not in without and without["peak"] <= estimate["peak"]


@pytest.mark.parametrize("which,rsm_size,bounces,transport", [("random", 512, 1, "lpv"), ("random", 64, 1, "lpv"), ("floor", 512, 1, "lpv"),
                                                               ("floor", 64, 1, "lpv"), ("random", 64, 3, "lpv"),
                                                               ("random", 256, 1, "ordinates"), ("random", 256, 2, "ordinates")])
def test_estimate_within_a_factor_of_two_of_the_measured_peak(which, rsm_size, bounces, transport):
    """The estimate the budget is checked against, within 2x of tracemalloc's peak. Transport
    'ordinates' (memory._ordinates_estimate): its four states of 12 D bytes per cell dominate."""
    scene, bounds = random_scene(3) if which == "random" else (floor_scene(8.0), ((-4, -4, -0.01), (4, 4, 8)))
    settings = Settings(resolution=32, bounds=bounds, iterations=8, rsm_size=rsm_size, backend="cpu", bounces=bounces, transport=transport)
    grid = grid_for(scene.bounds(), bounds, 32)
    estimate = estimate_bake_bytes(grid, settings, scene, "cpu")["peak"]
    tracemalloc.start()
    try:
        vol = bake(scene, settings)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert vol.stats["memory_estimate_bytes"] == estimate
    print(f"\n{which} scene, {transport}, grid {grid.dims}, rsm {rsm_size}, {bounces} bounce(s): estimate {estimate / 1e6:.1f} MB, "
          f"measured peak {peak / 1e6:.1f} MB (ratio {estimate / peak:.2f})")
    assert 0.5 < estimate / peak < 2.0


def test_budget_just_below_the_estimate_refuses_and_just_above_bakes():
    scene = floor_scene(2.0)
    kw = dict(resolution=8, bounds=((-1, -1, -0.1), (1, 1, 1)), iterations=2, rsm_size=64, backend="cpu")
    need = estimate_bake_bytes(grid_for(scene.bounds(), kw["bounds"], 8), Settings(**kw), scene)["peak"]
    with pytest.raises(BakeTooLarge, match="the memory budget is"):
        bake(scene, Settings(memory_budget_bytes=need - 1, **kw))
    vol = bake(scene, Settings(memory_budget_bytes=need, **kw))
    assert np.all(np.isfinite(vol.intensity_sh))


# Every stage that allocates, listed here rather than read from memory.STAGES: dropping a stage from
# memory.py's sum must fail the tests below.
STAGE_MODULES = (rsm, inject, occlusion, propagate, bounce)


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
@pytest.mark.parametrize("occlusion_on,bounces,reemission", [(True, 3, "directional"), (False, 1, "beam"), (True, "auto", "cosine")])
def test_the_estimate_is_the_stages_terms(backend, occlusion_on, bounces, reemission):
    """memory.py models no buffer itself: the estimate's terms are exactly those the stages'
    memory_bytes state (a name two stages state is their sum), plus "peak"; it keeps no numbers."""
    assert not [name for name, value in vars(memory).items() if isinstance(value, (int, float)) and not name.startswith("__")]
    scene, bounds = random_scene(3)
    settings = Settings(resolution=(12, 9, 7), bounds=bounds, rsm_size=128, occlusion=occlusion_on, bounces=bounces, reemission=reemission)
    grid = grid_for(scene.bounds(), bounds, settings.resolution)
    expected: dict = {}
    for stage in STAGE_MODULES:
        for name, value in stage.memory_bytes(grid, settings, scene, backend).items():
            assert isinstance(value, int) and value >= 0, (stage.__name__, name)
            expected[name] = expected.get(name, 0) + value
    estimate = estimate_bake_bytes(grid, settings, scene, backend)
    assert estimate.pop("peak") >= max(expected.values())
    assert estimate == expected


@pytest.mark.parametrize("stage,constant,value,term,backend", [
    (rsm, "_PIXELS_PER_CHUNK", 1000, "rsm_raster_temporaries", "cpu"),
    (occlusion, "SAMPLE_CHUNK", 10, "geometry_sample_temporaries", "cpu"),
    (occlusion, "SUBDIVISION_EDGE", 0.125, "geometry_sample_temporaries", "cpu"),
    (bounce, "CHUNK_SAMPLES", 10, "bounce_temporaries", "cpu"),
    (bounce, "SAMPLE_SPACING", 0.25, "bounce_samples", "cpu"),
    (propagate.PropagationGpu, "REPORT_STRIDE", 24, "accumulated_volume", "gpu"),
])
def test_the_estimate_follows_the_stages_constants(stage, constant, value, term, backend, monkeypatch):
    """A stage's chunk size or sample spacing changed in the stage alone moves the estimate."""
    scene, bounds = random_scene(3)
    settings = Settings(resolution=16, bounds=bounds, rsm_size=1024, bounces=3)
    grid = grid_for(scene.bounds(), bounds, 16)
    before = estimate_bake_bytes(grid, settings, scene, backend)[term]
    monkeypatch.setattr(stage, constant, value)
    assert estimate_bake_bytes(grid, settings, scene, backend)[term] != before
