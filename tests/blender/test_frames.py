"""Frame sequences (addon/blender/frames.py): an animated sun gives one bake per frame, unchanged
frames are reused by content key, moving geometry keeps one grid for the whole sequence, a
cancelled run keeps whole frames only, and bake on render bakes the rendered frame first."""

from __future__ import annotations

import json
import math
import os

import bpy
import numpy as np
import pytest

from addon.blender import frames, nodegroup, render_bake, writeback
from addon.engine import BakeCancelled
from addon.engine.grid import grid_for, make_grid
from addon.formats import exr
from blender_testing import render_to_array

SMALL = dict(resolution=10, iterations=6, rsm_size=64)


def small_scene(build, tmp_path, animated_sun=True):
    scene = bpy.context.scene
    scene.lpv.output_dir = str(tmp_path / "lpv") + "/"
    scene.lpv.resolution, scene.lpv.iterations, scene.lpv.rsm_size = SMALL.values()
    scene.lpv.rsm_size_auto = False  # SMALL's shadow map size, not the planner's
    scene.lpv.probe_budget = 0  # SMALL's resolution decides the cells (the rays transport's too)
    scene.lpv.backend = "cpu"
    scene.frame_start, scene.frame_end = 1, 3
    floor = build.mesh_object("Floor", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], [(0, 1, 2, 3)])
    build.assign(floor, build.principled_material("White", (0.8, 0.8, 0.8)))
    wall = build.box_object("Block", size=1.0, location=(0.5, 0.0, 0.5))
    build.assign(wall, build.principled_material("Red", (0.8, 0.2, 0.1)))
    sun = build.sun(energy=3.0, rotation=(30.0, 0.0, 0.0))
    if animated_sun:
        for frame, angle in ((1, 20.0), (2, 40.0), (3, 60.0)):
            sun.rotation_euler = (math.radians(angle), 0.0, math.radians(10.0 * frame))
            sun.keyframe_insert("rotation_euler", frame=frame)
    scene.frame_set(1)
    return scene


def frame_atlases(scene, frame):
    directory = writeback.output_directory(scene)
    names = writeback.frame_file_names(frame, 0)
    # The probes image, then the planes image where the frame has one ('visible' levels).
    return [exr.read_exr(os.path.join(directory, names[k])) for k in ("probes", "planes") if os.path.isfile(os.path.join(directory, names[k]))]


def group():
    return bpy.data.node_groups[writeback.NODE_GROUP_NAME]


def test_frame_list_follows_the_frame_mode(blender):
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end, scene.frame_current = 3, 6, 4
    assert frames.frame_list(scene) == [4]
    scene.lpv.frame_mode = "SCENE"
    assert frames.frame_list(scene) == [3, 4, 5, 6]
    scene.lpv.frame_mode = "CUSTOM"
    scene.lpv.frame_start, scene.lpv.frame_end = 10, 12
    assert frames.frame_list(scene) == [10, 11, 12]
    scene.lpv.frame_end = 9
    with pytest.raises(ValueError, match="ends before it starts"):
        frames.frame_list(scene)


def test_animated_sun_gives_one_bake_per_frame(build, tmp_path):
    scene = small_scene(build, tmp_path)
    scene.frame_set(2)
    seen = []
    report = frames.bake_frames(scene, [1, 2, 3], progress=lambda label, f: seen.append((label, f, frames.baking())))
    assert report["summary"] == "3 frames: 3 baked, 0 reused"
    assert [e["action"] for e in report["frames"]] == ["baked"] * 3
    assert scene.frame_current == 2  # restored
    assert nodegroup.group_frames(group()) == [1, 2, 3]
    atlases = [frame_atlases(scene, f) for f in (1, 2, 3)]
    for a, b in ((0, 1), (1, 2), (0, 2)):
        assert not np.allclose(atlases[a][0], atlases[b][0])
    assert len({e["key"] for e in report["frames"]}) == 3
    # The sequence's grid is planned first (automatic bounds: every frame's region), then baked.
    assert {label for label, _, _ in seen} == {"frame 1", "frame 2", "frame 3"} | {
        f"planning the grid: frame {f} ({f}/3)" for f in (1, 2, 3)}
    assert [label for label, _, _ in seen].index("frame 1") == 3
    assert all(active for _, _, active in seen) and not frames.baking()
    fractions = [f for _, f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    assert json.loads(scene.lpv.last_report)["summary"] == report["summary"]
    # A second bake of the same frames finds them all up to date and writes nothing.
    again = frames.bake_frames(scene, [1, 2, 3])
    assert again["summary"] == "3 frames: 0 baked, 0 reused, 3 already up to date"


def test_static_scene_bakes_once_and_reuses(build, tmp_path):
    scene = small_scene(build, tmp_path, animated_sun=False)
    report = frames.bake_frames(scene, [1, 2, 3])
    assert report["summary"] == "3 frames: 1 baked, 2 reused"
    assert [(e["action"], e.get("from_frame")) for e in report["frames"]] == [("baked", None), ("reused", 1), ("reused", 1)]
    assert nodegroup.group_frames(group()) == [1, 2, 3]
    first = frame_atlases(scene, 1)
    for frame in (2, 3):
        for a, b in zip(first, frame_atlases(scene, frame)):
            np.testing.assert_array_equal(a, b)
    # A new frame with the same content, in a later call, is read back from frame 1's files.
    later = frames.bake_frames(scene, [4])
    assert later["frames"][0]["action"] == "reused" and later["frames"][0]["from_frame"] in (1, 2, 3)
    for a, b in zip(first, frame_atlases(scene, 4)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12)


def test_moving_object_keeps_one_grid(build, tmp_path):
    scene = small_scene(build, tmp_path, animated_sun=False)
    scene.lpv.bounds_mode = "SCENE"  # the box of every triangle, frame by frame
    block = bpy.data.objects["Block"]
    for frame, x in ((1, 0.5), (2, 2.5), (3, 2.5)):  # moves out past the floor at frame 2, then stays
        block.location.x = x
        block.keyframe_insert("location", frame=frame)
    scene.frame_set(1)
    report = frames.bake_frames(scene, [1, 2, 3])
    assert [(e["action"], e.get("from_frame")) for e in report["frames"]] == [("baked", None), ("baked", None), ("reused", 2)]
    assert report["summary"] == "3 frames: 2 baked, 1 reused"
    assert nodegroup.group_frames(group()) == [1, 2, 3]  # writeback restarts the list on a new grid
    # The grid is the engine's auto grid of the union of the frames' boxes: x from -2 to 3.
    union = (np.array([-2.0, -2.0, 0.0]), np.array([3.0, 2.0, 1.0]))
    expected = grid_for(union, None, SMALL["resolution"])
    grid = make_grid(*report["sequence_bounds"], SMALL["resolution"])
    assert grid.dims == expected.dims
    np.testing.assert_allclose(grid.origin, expected.origin, atol=1e-5)
    assert grid.cell_size == pytest.approx(expected.cell_size, rel=1e-6)
    assert list(group()["lpv_dims"]) == list(expected.dims)


def test_cancel_between_frames_keeps_whole_frames(build, tmp_path):
    scene = small_scene(build, tmp_path)
    done = []
    run = frames.BakeRun(scene, [1, 2, 3], should_cancel=lambda: len(done) >= 1, on_frame=done.append)
    with pytest.raises(BakeCancelled):
        while not run.step(wait=False):  # the modal operator's way: never blocks
            pass
    assert [e["frame"] for e in done] == [1]
    assert not frames.baking()
    assert nodegroup.group_frames(group()) == [1]
    assert scene.frame_current == 1
    assert json.loads(scene.lpv.last_report)["summary"].startswith("3 frames: 1 baked")


def test_up_to_date_and_ensure_frame(build, tmp_path):
    scene = small_scene(build, tmp_path)
    assert not render_bake.is_up_to_date(scene, 2)
    assert render_bake.ensure_frame(scene, 2) is True
    assert scene.frame_current == 1
    assert render_bake.is_up_to_date(scene, 2)
    assert render_bake.ensure_frame(scene, 2) is False
    bpy.data.lights["Sun"].energy = 4.0  # a change the key sees
    assert not render_bake.is_up_to_date(scene, 2)
    assert render_bake.ensure_frame(scene, 2) is True


def test_bake_on_render_renders_the_frames_light(build, tmp_path):
    scene = small_scene(build, tmp_path)
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -5.0, 3.0)
    camera.rotation_euler = (math.radians(60.0), 0.0, 0.0)
    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 24, 16, 100
    render_bake.register()
    try:
        scene.frame_set(2)
        plain, _ = render_to_array(scene, "CYCLES", str(tmp_path / "plain.exr"))  # bake on render off
        assert writeback.NODE_GROUP_NAME not in bpy.data.node_groups
        scene.lpv.bake_on_render = True
        on_render, _ = render_to_array(scene, "CYCLES", str(tmp_path / "on_render.exr"))
        assert on_render.sum() > plain.sum() + 1e-3  # the bounce light is in this render
        assert nodegroup.group_frames(group()) == [2]
        baked_on_render = frame_atlases(scene, 2)
        scene.lpv.bake_on_render = False

        # The same frame baked by hand, into other files: the same volume and the same picture.
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = small_scene(build, tmp_path / "manual")
        scene.collection.objects.link(bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera")))
        scene.camera = bpy.data.objects["Camera"]
        scene.camera.location, scene.camera.rotation_euler = (0.0, -5.0, 3.0), (math.radians(60.0), 0.0, 0.0)
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 24, 16, 100
        scene.frame_set(2)
        frames.bake_frames(scene, [2])
        for a, b in zip(baked_on_render, frame_atlases(scene, 2)):
            np.testing.assert_array_equal(a, b)
        manual, _ = render_to_array(scene, "CYCLES", str(tmp_path / "manual.exr"))
        np.testing.assert_allclose(on_render, manual, atol=1e-6)
        assert manual.max() > 0.0
        frames.bake_frames(scene, [1])  # frame 1's light is different light
        scene.frame_set(2)
        assert nodegroup.group_frames(group()) == [1, 2]

        # An animation render bakes every frame before it renders it.
        scene.lpv.bake_on_render = True
        scene.render.filepath = str(tmp_path / "anim_")
        scene.render.image_settings.file_format = "PNG"
        bpy.ops.render.render(animation=True)
        assert nodegroup.group_frames(group()) == [1, 2, 3]
        assert sorted(frames.stored_keys(scene)) == [1, 2, 3]
    finally:
        render_bake.unregister()
    assert render_bake._render_pre not in bpy.app.handlers.render_pre


def test_rebake_reads_the_materials_through_the_inserted_nodes(build, tmp_path):
    from addon.blender import extract

    scene = small_scene(build, tmp_path, animated_sun=False)
    before = extract.extract(bpy.context.evaluated_depsgraph_get())
    frames.bake_frames(scene, [1])
    after = extract.extract(bpy.context.evaluated_depsgraph_get())
    np.testing.assert_array_equal(before.scene.albedo, after.scene.albedo)
    assert after.warnings == before.warnings == []
