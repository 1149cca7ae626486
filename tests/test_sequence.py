"""One layout for a frame sequence (addon/engine/sequence.py) and bake() taking it instead of
planning the grids again."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from addon.engine import SceneData, Settings, Sun, bake, planner, sequence
from addon.engine.grid import grid_for
from lpv_testing import box, quad

SUN = Sun((0.3, 0.2, -1.0), (3.0, 3.0, 3.0))


def scene_with_box_at(x: float) -> SceneData:
    """A 6 m ground and a 1 m box at x: a moving object."""
    tris = np.concatenate([quad((-3, -3, 0), (6, 0, 0), (0, 6, 0)), box((x - 0.5, -0.5, 0.0), (x + 0.5, 0.5, 1.0))]).astype(np.float32)
    return SceneData(tris, np.full((len(tris), 3), 0.5, np.float32), SUN)


def test_one_grid_holds_every_frame_and_bake_keeps_it():
    settings = Settings(resolution=12, iterations=4, rsm_size=64, bounds_rule="all")
    scenes = {1: scene_with_box_at(-1.0), 2: scene_with_box_at(0.0), 3: scene_with_box_at(1.0)}
    # Raise the middle frame's box so the union differs from every single frame's box.
    scenes[2] = SceneData(scenes[2].triangles + np.float32([0, 0, 0.5]), scenes[2].albedo, SUN)
    regions = {f: sequence.frame_region(s, settings) for f, s in scenes.items()}
    plan = sequence.plan_sequence(regions, scenes, settings, scenes[1], "cpu")
    lower = np.min([r.lower for r in regions.values()], axis=0)
    upper = np.max([r.upper for r in regions.values()], axis=0)
    assert plan.grid == grid_for((lower, upper), None, 12)  # what automatic bounds fit to the union
    for f, s in scenes.items():
        assert sequence.holds(plan.grid, regions[f].lower, regions[f].upper)
        volume = bake(s, settings, layout=plan.layout(f))
        assert volume.grid == plan.grid
        decisions = {d["decision"]: d for d in volume.stats["plan"]}
        assert "widened to the union over frames 1-3" in decisions["bounds"]["reason"]
        assert decisions["resolution"]["value"] == list(plan.grid.dims)
    # The same bake as explicit bounds and cell counts giving that grid (what the add-on did before).
    explicit = dataclasses.replace(settings, bounds=plan.bounds, resolution=plan.grid.dims)
    a = bake(scenes[2], explicit)
    b = bake(scenes[2], settings, layout=plan.layout(2))
    assert a.grid == b.grid
    np.testing.assert_array_equal(a.intensity_sh, b.intensity_sh)


def test_a_baked_sequence_keeps_its_grid_while_it_holds_the_frames():
    settings = Settings(resolution=12, iterations=2, rsm_size=64, bounds_rule="all")
    wide = {f: sequence.frame_region(scene_with_box_at(x), settings) for f, x in ((1, -1.0), (2, 1.0))}
    first = sequence.plan_sequence(wide, [1, 2], settings, scene_with_box_at(0.0), "cpu")
    narrow = {3: sequence.frame_region(scene_with_box_at(0.0), settings)}
    kept = sequence.KeptGrid(first.grid, sequence.sizing(settings), [1, 2])
    again = sequence.plan_sequence(narrow, [3], settings, scene_with_box_at(0.0), "cpu", kept=kept)
    assert again.kept and again.grid == first.grid
    assert "kept from the baked sequence (frames 1-2)" in again.layout(3).decisions[1].reason
    # Sized another way (a finer resolution), or not holding the frames: planned anew.
    finer = dataclasses.replace(settings, resolution=16)
    assert not sequence.plan_sequence(narrow, [3], finer, scene_with_box_at(0.0), "cpu", kept=kept).kept
    small = sequence.KeptGrid(sequence.plan_sequence(narrow, [3], settings, scene_with_box_at(0.0), "cpu").grid,
                              sequence.sizing(settings), [3])
    far = {4: sequence.frame_region(scene_with_box_at(3.5), settings)}
    assert not sequence.plan_sequence(far, [4], settings, scene_with_box_at(3.5), "cpu", kept=small).kept


def test_cascaded_sequence_plans_one_set_of_levels():
    settings = Settings(resolution=8, iterations=2, rsm_size=64, bounds_rule="all", cell_size=0.1, cascades="auto")
    scenes = {1: scene_with_box_at(-1.0), 2: scene_with_box_at(1.0)}
    regions = {f: sequence.frame_region(s, settings) for f, s in scenes.items()}
    plan = sequence.plan_sequence(regions, scenes, settings, scenes[1], "cpu", centre=(0.0, 0.0, 0.5))
    assert plan.cascaded and len(plan.levels) > 2
    coarsest = plan.levels[-1]
    for region in regions.values():
        assert np.all(region.lower >= np.asarray(coarsest.origin)) and np.all(region.upper <= np.asarray(coarsest.upper))
    volume = bake(scenes[2], settings, layout=plan.layout(2))
    assert [v.grid for v in volume.levels] == plan.levels
    decisions = {d["decision"]: d for d in volume.stats["plan"]}
    assert "one set of cascade levels" in decisions["bounds"]["reason"]
    assert decisions["cascades"]["value"] == len(plan.levels)


def test_frames_with_nothing_to_bake_share_the_sequence_grid():
    settings = Settings(resolution=12, iterations=2, rsm_size=64, bounds_rule="all")
    dark = SceneData(scene_with_box_at(0.0).triangles, scene_with_box_at(0.0).albedo, Sun((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)))
    with pytest.raises(planner.NothingToBake):
        sequence.frame_region(dark, settings)
    regions = {1: sequence.frame_region(scene_with_box_at(0.0), settings)}
    plan = sequence.plan_sequence(regions, [1, 2], settings, scene_with_box_at(0.0), "cpu")
    assert plan.layout(2).grid == plan.grid
    assert plan.layout(2).decisions[0].reason.startswith("nothing to bake at this frame")
    # No frame with a region: the caller's box.
    boxed = sequence.plan_sequence({}, [5], settings, scene_with_box_at(0.0), "cpu", box=((-1, -1, 0), (1, 1, 1)))
    assert boxed.grid == grid_for((np.array([-1.0, -1, 0]), np.array([1.0, 1, 1])), None, 12)


def test_frame_ranges():
    assert sequence.frame_ranges([7, 1, 2, 3, 9, 10]) == "1-3, 7, 9-10"
    assert sequence.frame_ranges([4]) == "4"


def test_a_plan_survives_json_exactly():
    """A farm ships the plan as JSON (cli.write_plan): every machine must get the same grids and
    decisions, so the same frame keys and the same light."""
    import json

    settings = Settings(resolution=8, iterations=2, rsm_size=64, bounds_rule="all", cell_size=0.1 / 3.0, cascades="auto")
    scenes = {1: scene_with_box_at(-1.0), 2: scene_with_box_at(1.0)}
    regions = {f: sequence.frame_region(s, settings) for f, s in scenes.items()}
    plan = sequence.plan_sequence(regions, scenes, settings, scenes[1], "cpu", centre=(0.1, 0.2, 0.5))
    shipped = sequence.SequencePlan.from_json(json.loads(json.dumps(plan.to_json())))
    assert shipped.levels == plan.levels and shipped.bounds == tuple(tuple(c) for c in plan.bounds)
    assert [d.to_json() for d in shipped.layout(2).decisions] == [d.to_json() for d in plan.layout(2).decisions]
    np.testing.assert_array_equal(bake(scenes[2], settings, layout=shipped.layout(2)).intensity_sh,
                                  bake(scenes[2], settings, layout=plan.layout(2)).intensity_sh)
    with pytest.raises(ValueError, match="not a sequence plan"):
        sequence.SequencePlan.from_json({"format": 0})
