"""Cascaded light volumes (cascade_layout.cascade_grids, bake._bake_cascades, LightVolume.cascades):
nested levels, each twice the cell size, snapped to their own cells, blended at lookup."""

from __future__ import annotations

import numpy as np
import pytest
from test_planner import ground_and_box

from addon.engine import LightVolume, Settings, bake, cascade_layout, lookup, planner
from addon.engine.cache import StageCache
from addon.engine.settings import PLANNED


def cascaded(**overrides) -> Settings:
    """The planner's settings with automatic cascades, on the 'lpv' transport (any number of
    levels; the 'rays' transport's cap is tested below)."""
    return Settings(**{**PLANNED, "transport": "lpv", "probe_budget": None, "cascades": "auto", "backend": "cpu", "bounces": 1,
                       "bounds_rule": "all", "cell_size": 0.1, **overrides})


def test_the_rays_transport_caps_automatic_cascades_and_refuses_more_set_by_hand():
    """EEVEE cannot compile the node group of more than cascade_layout.MAX_RAYS_CASCADES 'rays' levels:
    'auto' stops there and says why; a count above it is an error naming the limit."""
    scene = ground_and_box(60.0)
    plan = planner.plan(scene, cascaded(transport="rays", rays=32))
    assert len(plan.levels) == cascade_layout.MAX_RAYS_CASCADES
    decision = next(d for d in plan.decisions if d.name == "cascades")
    assert decision.value == cascade_layout.MAX_RAYS_CASCADES and "EEVEE" in decision.reason
    assert all(b.cell_size == pytest.approx(2 * a.cell_size) for a, b in zip(plan.levels, plan.levels[1:]))
    with pytest.raises(ValueError, match="at most 2 cascade levels"):
        planner.plan(scene, cascaded(transport="rays", rays=32, cascades=3))


def test_a_scene_far_larger_than_the_cell_gets_nested_snapped_levels():
    scene = ground_and_box(60.0)
    plan = planner.plan(scene, cascaded())
    levels = plan.levels
    assert len(levels) == 1 + int(np.ceil(np.log2(600 / 16)))  # 60 m at 0.1 m is 600 cells; 16 per level
    decision = next(d for d in plan.decisions if d.name == "cascades")
    assert decision.automatic and decision.value == len(levels) and "nested levels" in decision.reason
    lo, hi = scene.bounds()
    for k, grid in enumerate(levels):
        assert grid.cell_size == pytest.approx(0.1 * 2**k)
        # Snapped: the corner is a whole number of the level's own cells from the world origin.
        corner = np.asarray(grid.origin) / grid.cell_size
        np.testing.assert_allclose(corner, np.round(corner), atol=1e-6)
        if k + 1 < len(levels):
            outer = levels[k + 1]
            assert np.all(np.asarray(outer.origin) <= np.asarray(grid.origin) + 1e-9)
            assert np.all(np.asarray(outer.upper) >= np.asarray(grid.upper) - 1e-9)
            assert max(grid.dims) <= 16
    assert np.all(np.asarray(levels[-1].origin) <= lo) and np.all(np.asarray(levels[-1].upper) >= hi)
    # Built not to: bounds that fit one level at the cell size, or no cell size at all.
    small = planner.plan(ground_and_box(1.2), cascaded())
    assert small.levels == [] and "one grid" in next(d.reason for d in small.decisions if d.name == "cascades")
    assert planner.plan(scene, cascaded(cell_size=None)).levels == []
    assert planner.plan(scene, cascaded(cascades=1)).levels == []


def test_the_finest_level_follows_the_cascade_centre():
    scene = ground_and_box(60.0)
    at_camera = planner.plan(scene, cascaded(cascade_centre=(10.0, -5.0, 1.7)))
    fine = at_camera.levels[0]
    assert np.all(np.asarray(fine.origin) <= [10.0, -5.0, 1.7]) and np.all(np.asarray(fine.upper) >= [10.0, -5.0, 1.0])
    assert planner.plan(scene, cascaded()).levels[0].origin != fine.origin


def test_moving_the_centre_moves_a_level_by_whole_cells_only():
    lo, hi = np.array([-30.0, -30.0, 0.0]), np.array([30.0, 30.0, 1.0])
    base = cascade_layout.cascade_grids(lo, hi, np.array([0.0, 0.0, 0.5]), 16, 0.1, 4)
    for shift in (0.03, 0.07, 0.13, 0.5):
        moved = cascade_layout.cascade_grids(lo, hi, np.array([shift, 0.0, 0.5]), 16, 0.1, 4)
        for a, b in zip(base, moved):
            steps = (np.asarray(b.origin) - np.asarray(a.origin)) / a.cell_size
            np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)  # the cells stay where they are
        # A shift below a level's cell leaves that level as it was, or moves it by one cell.
        assert all(abs(b.origin[0] - a.origin[0]) <= a.cell_size + 1e-9 for a, b in zip(base, moved) if shift < a.cell_size)


def test_lookup_reads_the_finest_level_inside_and_the_coarser_outside():
    scene = ground_and_box(60.0)
    vol = bake(scene, cascaded(cascades=3))
    assert len(vol.levels) == 3 and vol.stats["cells"] == sum(v.grid.cell_count for v in vol.levels)
    fine, middle, coarse = vol.levels
    inside = np.array([[0.0, -0.55, 0.5], [0.3, 0.6, 0.7]])  # well inside the finest level
    far = np.array([[25.0, 3.0, 0.05]])  # only the coarsest level holds it
    normals_in, normals_far = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]]), np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(vol.irradiance(inside, normals_in), lookup.irradiance_cpu(fine.intensity_sh, fine.grid, inside, normals_in), rtol=1e-6)
    np.testing.assert_allclose(vol.irradiance(far, normals_far), lookup.irradiance_cpu(coarse.intensity_sh, coarse.grid, far, normals_far), rtol=1e-6)
    # Across the finest level's face the result moves from one level to the next without a jump.
    h = fine.grid.cell_size
    x = np.linspace(fine.grid.origin[0] - h, fine.grid.origin[0] + 3 * h, 201)
    line = np.stack([x, np.zeros_like(x), np.full_like(x, 0.05)], axis=1)
    e = vol.irradiance(line, np.tile([0.0, 0.0, 1.0], (len(x), 1)))[:, 0]
    assert np.all(np.isfinite(e)) and np.all(e >= 0.0)
    w = lookup.cascade_weight(fine.grid, middle.grid, line)
    assert w[0] == 0.0 and w[-1] == 1.0 and np.all(np.diff(w) >= 0.0)
    step = np.abs(np.diff(e)).max()
    assert step < 0.05 * e.max()  # blended (a hard switch here jumps by 28% of the peak)
    # Faces cut by the bounds do not count: on the ground (the bounds' floor) the finest level is read.
    assert lookup.cascade_weight(fine.grid, middle.grid, np.array([[0.0, 0.0, 0.01]]))[0] == 1.0


def test_cascaded_volumes_round_trip_and_reuse_the_cache(tmp_path):
    scene = ground_and_box(20.0)
    settings = cascaded(cascades=2)
    vol = bake(scene, settings, cache=StageCache(tmp_path))
    vol.save(tmp_path / "bake.npz")
    back = LightVolume.load(tmp_path / "bake.npz")
    assert len(back.levels) == 2 and back.stats["levels"] == vol.stats["levels"]
    for a, b in zip(vol.levels, back.levels):
        assert a.grid == b.grid
        np.testing.assert_array_equal(a.intensity_sh, b.intensity_sh)
    again = bake(scene, settings, cache=StageCache(tmp_path))
    assert again.stats["reused"] == ["volume"] and len(again.levels) == 2
    for a, b in zip(vol.levels, again.levels):
        np.testing.assert_array_equal(a.intensity_sh, b.intensity_sh)


def test_backends_agree_on_a_cascaded_bake(gpu):
    scene = ground_and_box(20.0)
    cpu = bake(scene, cascaded(cascades=2))
    gpu_vol = bake(scene, cascaded(cascades=2, backend="gpu"))
    points = np.array([[0.0, -0.6, 0.5], [0.0, -0.85, 0.05], [5.0, 2.0, 0.05]])
    normals = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(gpu_vol.irradiance(points, normals), cpu.irradiance(points, normals), rtol=2e-3, atol=1e-6)
