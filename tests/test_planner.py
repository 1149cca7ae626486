"""The bake planner (addon/engine/planner.py): for each decision, a scene built to trigger it and
one built not to; every decision is in stats['plan'] and a setting overrides it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from addon.engine import SceneData, Settings, Sun, bake, planner
from addon.engine import rsm as rsm_stage
from addon.engine.cache import StageCache
from addon.engine.memory import estimate_bake_bytes
from addon.engine.settings import PLANNED
from lpv_testing import box, quad

SUN = Sun((0.3, 0.2, -1.0), (3.0, 3.0, 3.0))


def scene_of(parts, albedo=0.5, sun=SUN) -> SceneData:
    tris = np.concatenate(parts).astype(np.float32)
    return SceneData(tris, np.full((len(tris), 3), albedo, np.float32), sun)


def ground(side: float, z: float = 0.0) -> np.ndarray:
    return quad((-side / 2, -side / 2, z), (side, 0, 0), (0, side, 0))


def ground_and_box(side: float, albedo=0.5, sun=SUN) -> SceneData:
    return scene_of([ground(side), box((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))], albedo, sun)


def floor_and_back_wall() -> SceneData:
    """An L: a 4 m floor and a wall along its back edge. Each plane has the other on one side."""
    return scene_of([ground(4.0), quad((-2, 2, 0), (4, 0, 0), (0, 0, 2))])


def closed_box(albedo: float) -> SceneData:
    """A 2 m room lit through a hole in its ceiling (the ceiling is 4 quads round the hole)."""
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0])
    walls = box(lo, hi)
    walls = walls[~(np.isclose(walls[:, :, 2], 2.0).all(axis=1))]  # drop the ceiling
    ceiling = [quad((-1, -1, 2), (2, 0, 0), (0, 0.7, 0)), quad((-1, 0.3, 2), (2, 0, 0), (0, 0.7, 0)),
               quad((-1, -0.3, 2), (0.7, 0, 0), (0, 0.6, 0)), quad((0.3, -0.3, 2), (0.7, 0, 0), (0, 0.6, 0))]
    return scene_of([walls] + ceiling, albedo, Sun((0.05, 0.1, -1.0), (3.0, 3.0, 3.0)))


def sphere(radius: float, n: int = 24) -> np.ndarray:
    """A closed UV sphere of triangles (the sky dome)."""
    theta = np.linspace(0, math.pi, n + 1)
    phi = np.linspace(0, 2 * math.pi, 2 * n + 1)
    p = radius * np.stack([np.sin(theta)[:, None] * np.cos(phi), np.sin(theta)[:, None] * np.sin(phi),
                           np.cos(theta)[:, None] * np.ones_like(phi)], axis=-1)
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, 1:], p[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], 2).reshape(-1, 3, 3), np.stack([a, c, d], 2).reshape(-1, 3, 3)])
    area = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    return tris[area > 1e-9]


def decision(stats_or_plan, name):
    rows = stats_or_plan["plan"] if isinstance(stats_or_plan, dict) else stats_or_plan.to_json()
    found = [d for d in rows if d["decision"] == name]
    assert found, f"no {name} decision in {rows}"
    return found[-1]


def planned(**overrides) -> Settings:
    """The planner's settings on the 'lpv' transport (its bounds, occlusion, iterations and bounces
    decisions; the 'rays' transport's cell size from the probe budget is tested with rays_planned)."""
    return Settings(**{**PLANNED, "transport": "lpv", "probe_budget": None, "backend": "cpu", **overrides})


def rays_planned(**overrides) -> Settings:
    """The planner's settings with the transport it picks where Embree runs."""
    return Settings(**{**PLANNED, "transport": "rays", "backend": "cpu", **overrides})


# --- bounds --------------------------------------------------------------------------------------


def test_a_distant_ground_plane_is_cut_to_the_part_near_what_it_lights():
    plan = planner.plan(ground_and_box(400.0), planned())
    lo, hi = (np.asarray(v) for v in decision(plan, "bounds")["value"])
    # The box (1 m) reaches REACH_FACTOR x its size: the ground within 2 m of it, not 400 m.
    assert np.all(lo[:2] >= -0.5 - 2.0 - 1e-6) and np.all(hi[:2] <= 0.5 + 2.0 + 1e-6)
    assert np.all(lo <= [-0.5, -0.5, 0.0]) and np.all(hi >= [0.5, 0.5, 1.0])
    assert "cut to" in decision(plan, "bounds")["reason"] and decision(plan, "bounds")["automatic"]
    assert plan.grid.cell_size < 0.5  # 16 cells over ~5 m, not over 400 m
    # Rule 'all' (the override) keeps the whole ground.
    whole = planner.plan(ground_and_box(400.0), planned(bounds_rule="all"))
    assert whole.grid.cell_size > 20.0 and not decision(whole, "bounds")["automatic"]


def test_a_compact_scene_keeps_its_whole_box():
    scene = ground_and_box(3.0)
    plan = planner.plan(scene, planned())
    lo, hi = (np.asarray(v) for v in decision(plan, "bounds")["value"])
    np.testing.assert_allclose(lo, scene.bounds()[0], atol=1e-6)
    np.testing.assert_allclose(hi, scene.bounds()[1], atol=1e-6)
    assert "the whole scene" in decision(plan, "bounds")["reason"]


def test_a_sky_dome_that_blocks_the_sun_is_refused_with_the_reason():
    scene = scene_of([ground(20.0), box((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0)), sphere(40.0)])
    with pytest.raises(planner.NothingToBake, match="sky dome"):
        bake(scene, planned())


def test_focus_planes_drop_receivers_outside_the_view():
    near = box((-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))
    far = box((19.5, -0.5, 0.0), (20.5, 0.5, 1.0))
    scene = scene_of([ground(60.0), near, far])
    everything = planner.plan(scene, planned())
    assert np.asarray(decision(everything, "bounds")["value"])[1][0] > 20.0
    looking_at_near = ((-1.0, 0.0, 0.0, 5.0),)  # x <= 5
    focused = planner.plan(scene, planned(focus_planes=looking_at_near))
    hi = np.asarray(decision(focused, "bounds")["value"])[1]
    assert hi[0] < 5.0


# --- sun -----------------------------------------------------------------------------------------


def test_no_sun_strength_or_nothing_that_faces_anything_is_refused():
    with pytest.raises(planner.NothingToBake, match="strength is 0"):
        bake(ground_and_box(4.0, sun=Sun((0, 0, -1), (0, 0, 0))), planned())
    below = ground_and_box(4.0, sun=Sun((0.1, 0.2, 1.0), (3, 3, 3)))  # lights the ground's underside
    with pytest.raises(planner.NothingToBake, match="none faces another surface"):
        bake(below, planned())
    with pytest.raises(planner.NothingToBake, match="lone plane"):
        bake(scene_of([ground(4.0)]), planned())
    # Built not to: the same ground and box under a sun above bakes.
    assert bake(ground_and_box(4.0), planned()).stats["flux"]["injected"][0] > 0.0


# --- resolution and shadow map -------------------------------------------------------------------


def test_cell_size_sets_the_grid_and_a_small_budget_coarsens_it():
    scene = ground_and_box(4.0)
    plan = planner.plan(scene, planned(cell_size=0.25, cascades=1))
    assert plan.grid.cell_size <= 0.25 + 1e-9 and max(plan.grid.dims) == 4.0 / 0.25 + 1
    assert "from the cell size" in decision(plan, "resolution")["reason"]
    fine = planner.plan(scene, planned(cell_size=0.05, cascades=1))  # one grid: 81 cells across
    need = estimate_bake_bytes(fine.grid, fine.settings, scene, "cpu")["peak"]
    coarse = planner.plan(scene, planned(cell_size=0.05, cascades=1, memory_budget_bytes=need // 4))
    assert coarse.grid.cell_size > 0.05 and "coarsened" in decision(coarse, "resolution")["reason"]
    assert estimate_bake_bytes(coarse.grid, coarse.settings, scene, "cpu")["peak"] <= need // 4


def test_shadow_map_size_follows_the_cell():
    scene = ground_and_box(4.0)
    for resolution in (8, 16, 64):
        plan = planner.plan(scene, planned(resolution=resolution))
        size = plan.settings.rsm_size
        assert decision(plan, "rsm_size")["automatic"] and size == 1 << int(math.log2(size))
        # The smallest power of two with RSM_TEXELS_PER_CELL texels across a cell (at least 64).
        map_side = rsm_stage.make_view(plan.grid, scene, scene.suns[0], 1).texel_size
        need = map_side / plan.grid.cell_size * planner.RSM_TEXELS_PER_CELL
        assert size >= need and (size == planner.RSM_SIZE_LIMITS[0] or size < 2 * need)
    fixed = planner.plan(scene, planned(rsm_size=300))
    assert fixed.settings.rsm_size == 300 and not decision(fixed, "rsm_size")["automatic"]


# --- occlusion -----------------------------------------------------------------------------------


def test_occlusion_is_skipped_only_where_no_surface_lies_inside_the_volume():
    box_on_floor = planner.plan(ground_and_box(4.0), planned())
    assert decision(box_on_floor, "occlusion")["value"] is True
    assert "both sides" in decision(box_on_floor, "occlusion")["reason"]  # the box's walls cut the floor
    l_shape = planner.plan(floor_and_back_wall(), planned())
    # Nothing lies between two surfaces, but the walls' own geometry volume damps the lattice's
    # self-illumination: built, and the reason says so.
    assert decision(l_shape, "occlusion")["value"] is True and "no surface lies between" in decision(l_shape, "occlusion")["reason"]
    # A volume over the air above the floor: the floor's light enters its bottom cells (within
    # half a cell), no surface is inside.
    above = planner.plan(scene_of([ground(4.0, z=-0.05)]), planned(bounds=((-2, -2, 0.0), (2, 2, 2.0))))
    assert decision(above, "occlusion")["value"] is False and "no surface lies inside" in decision(above, "occlusion")["reason"]
    forced = planner.plan(floor_and_back_wall(), planned(occlusion=False))
    assert forced.settings.occlusion is False and not decision(forced, "occlusion")["automatic"]
    skipped = bake(scene_of([ground(4.0, z=-0.05)]), planned(bounds=((-2, -2, 0.0), (2, 2, 2.0)), bounces=1))
    assert "occlusion" not in skipped.stats["seconds"] and skipped.stats["occlusion"] is False
    assert skipped.stats["flux"]["occluded"] == [0.0] * 3 and skipped.stats["flux"]["injected"][0] > 0.0


def test_a_shelf_between_floor_and_ceiling_needs_occlusion():
    shelf = quad((-0.5, -0.5, 1.0), (1, 0, 0), (0, 1, 0))
    scene = scene_of([ground(4.0), ground(4.0, z=2.0), shelf])
    planes = planner.PlaneGroups.of(scene)
    every = np.arange(planes.count)
    points = planes.vertices[planes.order].reshape(-1, 3)
    owner = np.repeat(planes.group_of[planes.order], 3)
    blocker = planner.blocking_plane(planes, every, points, owner)
    assert blocker is not None and abs(planes.offset[blocker] - 1.0) < 1e-6  # the shelf
    two_floors = planner.PlaneGroups.of(scene_of([ground(4.0), ground(4.0, z=2.0)]))
    order = two_floors.order
    assert planner.blocking_plane(two_floors, np.arange(two_floors.count), two_floors.vertices[order].reshape(-1, 3),
                                  np.repeat(two_floors.group_of[order], 3)) is None


# --- iterations ----------------------------------------------------------------------------------


def test_iterations_stop_on_convergence_and_are_reported():
    scene = closed_box(0.5)
    vol = bake(scene, planned(bounces=1, iterations=200))
    cap = decision(vol.stats, "iterations")["value"]
    assert cap == planner.crossing_steps(scene, vol.grid) < 200  # light crosses the room first
    run = vol.stats["iterations"]
    assert run < cap and decision(vol.stats, "iterations_run")["value"] == run
    fixed = bake(scene, planned(bounces=1, iterations=20, converge_fraction=0.0))
    assert fixed.stats["iterations"] == 20 and not decision(fixed.stats, "iterations")["automatic"]


# --- bounces -------------------------------------------------------------------------------------


def test_a_second_bounce_is_added_only_where_it_carries_enough_light():
    bright = bake(closed_box(0.9), planned(resolution=12, bounces="auto"))
    dark = bake(closed_box(0.01), planned(resolution=12, bounces="auto"))
    assert bright.stats["bounces"] >= 2 and "adds" in decision(bright.stats, "bounces")["reason"]
    assert dark.stats["bounces"] == 1 and "threshold" in decision(dark.stats, "bounces")["reason"]
    one = bake(closed_box(0.9), planned(resolution=12, bounces=1))
    # The extra bounces add light (band 0 is the flux density: never lower), and only that.
    assert np.all(bright.intensity_sh[:, 0] >= one.intensity_sh[:, 0] - 1e-6 * one.intensity_sh[:, 0].max())
    extra = sum(bright.stats["bounce_flux"][1][c] for c in range(3)) / sum(bright.stats["bounce_flux"][0])
    assert 0.02 <= extra < 0.9  # what the second bounce re-injects: below the albedo
    forced = bake(closed_box(0.01), planned(resolution=12, bounces=2))
    assert forced.stats["bounces"] == 2 and not decision(forced.stats, "bounces")["automatic"]


# --- the stage cache -----------------------------------------------------------------------------


def test_unchanged_stages_are_reused_from_the_disk_cache(tmp_path):
    scene = ground_and_box(4.0)
    settings = planned(bounces=1)
    first = bake(scene, settings, cache=StageCache(tmp_path))
    assert first.stats["reused"] == []
    again = bake(scene, settings, cache=StageCache(tmp_path))
    assert again.stats["reused"] == ["volume"] and set(again.stats["seconds"]) == {"plan", "total"}
    np.testing.assert_array_equal(again.intensity_sh, first.intensity_sh)
    moved_sun = SceneData(scene.triangles, scene.albedo, Sun((-0.2, 0.4, -1.0), (3, 3, 3)))
    other = bake(moved_sun, settings, cache=StageCache(tmp_path))
    assert other.stats["reused"] == ["occlusion"]  # the sun does not change what blocks light
    reference = bake(moved_sun, settings)
    np.testing.assert_allclose(other.intensity_sh, reference.intensity_sh, rtol=1e-6, atol=1e-9)
    darker = SceneData(scene.triangles, scene.albedo * 0.5, SUN)
    assert bake(darker, settings, cache=StageCache(tmp_path)).stats["reused"] == ["occlusion"]
    # A damaged entry is recomputed, not fatal.
    for path in tmp_path.glob("volume-*.npz"):
        path.write_bytes(b"not an npz")
    assert bake(scene, settings, cache=StageCache(tmp_path)).stats["reused"] == ["light", "occlusion"]


def test_the_cache_stays_under_its_size(tmp_path):
    cache = StageCache(tmp_path, max_bytes=3000)
    for k in range(5):
        cache.store("volume", f"{k:064x}", {"a": np.zeros(100, np.float64)})  # ~1 kB each
    assert sum(p.stat().st_size for p in tmp_path.glob("*.npz")) <= 3000
    assert cache.load("volume", f"{4:064x}") is not None and cache.load("volume", f"{0:064x}") is None


# --- the 'rays' transport's grid -------------------------------------------------------------------


def test_an_interior_on_a_large_ground_gets_cells_of_its_own_size_from_the_probe_budget():
    """plane_room (a 6 x 4 x 3 m room of single-sided planes on a 40 m sunlit ground) with the
    planner's settings: the bounds cut the ground to the part near the room, and the probe budget
    sizes the cells from the surfaces inside them (the 'lpv' planner gave such a room 3 x 2 cells
    of 1.67 m); the resolution decision says so."""
    from sample_scenes import procedural

    scene = procedural.load("plane_room").scene
    plan = planner.plan(scene, rays_planned())
    room_cells = 4.0 / plan.grid.cell_size
    assert room_cells >= 16, plan.grid
    reason = decision(plan, "resolution")["reason"]
    assert "probe budget" in reason and decision(plan, "resolution")["automatic"]
    fewer = planner.plan(scene, rays_planned(probe_budget=10000))
    assert fewer.grid.cell_size == pytest.approx(2.0 * plan.grid.cell_size, rel=0.05)  # A / h^2 = budget: a quarter, twice h


def test_the_rays_grid_keeps_every_axis_aligned_surface_off_the_probe_planes():
    """A probe on a surface would see both its sides: the planner shifts the grid (by at most half a
    cell) so that the floor, walls and box faces lie at least PROBE_CLEARANCE cells from every
    plane of cell centres, and still covers the bounds."""
    from addon.engine import probe_layout

    scene = scene_of([ground(6.0), box((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))], 0.5, SUN)
    for budget in (3000, 10000, 40000):
        plan = planner.plan(scene, rays_planned(probe_budget=budget, bounds_rule="all"))
        grid = plan.grid
        lo, hi = scene.bounds()
        assert np.all(np.asarray(grid.origin) <= lo + 1e-9) and np.all(np.asarray(grid.upper) >= hi - 1e-9)
        for axis, coordinates in enumerate(([-1.0, 1.0], [-1.0, 1.0], [0.0, 2.0])):
            for c in coordinates:
                phase = ((c - grid.origin[axis]) / grid.cell_size - 0.5) % 1.0
                assert min(phase, 1.0 - phase) >= probe_layout.PROBE_CLEARANCE - 1e-6, (budget, axis, c, grid)


# --- transport -----------------------------------------------------------------------------------


def test_transport_auto_is_rays_where_embree_runs_and_the_plan_says_why_first():
    pytest.importorskip("embreex")
    vol = bake(ground_and_box(6.0), Settings(**{**PLANNED, "probe_budget": 500, "rays": 16, "bounces": 1, "backend": "cpu"}))
    assert vol.stats["transport"] == "rays"
    first = vol.stats["plan"][0]
    assert first["decision"] == "transport" and first["value"] == "rays" and first["automatic"] and "Embree" in first["reason"]
    set_by_hand = bake(ground_and_box(6.0), planned(resolution=8, iterations=4, bounces=1))
    assert decision(set_by_hand.stats, "transport") == {"decision": "transport", "value": "lpv", "reason": "set in the settings",
                                                        "automatic": False}


def test_transport_auto_without_a_ray_tracer_is_ordinates_with_both_reasons(monkeypatch):
    from addon.engine import backends

    monkeypatch.setattr(backends, "rays_available", lambda: (False, "no embreex wheel for this platform"))
    monkeypatch.setattr(backends, "get_gpu", lambda: (None, "no OpenGL 4.3 context"))
    transport, why = backends.transport_decision("auto", "auto")
    assert transport == "ordinates" and "no embreex wheel" in why and "no OpenGL 4.3 context" in why
    assert backends.transport_decision("auto", "cpu")[0] == "ordinates"  # the CPU asked for: the GPU is not looked at

    class Gpu:
        def describe(self):
            return "a test GPU"

    monkeypatch.setattr(backends, "get_gpu", lambda: (Gpu(), ""))
    transport, why = backends.transport_decision("auto", "auto")
    assert transport == "rays" and "a test GPU" in why
    assert backends.transport_decision("ordinates", "auto") == ("ordinates", "set in the settings")


def test_planning_needs_the_transport_decided_and_a_sequence_plans_for_the_decided_one():
    pytest.importorskip("embreex")
    from addon.engine import sequence

    scene = ground_and_box(6.0)
    auto = Settings(**{**PLANNED, "backend": "cpu"})
    with pytest.raises(ValueError, match="decided before planning"):
        planner.plan(scene, auto)
    region = sequence.frame_region(scene, auto)
    by_auto = sequence.plan_sequence({1: region}, [1], auto, scene, "cpu")
    by_rays = sequence.plan_sequence({1: region}, [1], rays_planned(), scene, "cpu")
    assert by_auto.levels == by_rays.levels and by_auto.sizing["transport"] == "rays"
