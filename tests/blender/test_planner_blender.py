"""The planner in Blender: scene.lpv's planner settings reach the engine as documented, the panel
shows the plan, frame sequences bake only the frames whose light changed (and reuse the engine's
stage cache across frames and sessions), a frame with nothing to bake does not stop a sequence,
and Limit to Camera keeps the volume to what the camera sees."""

from __future__ import annotations

import json
import math
import os
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from mathutils import Vector

import addon
from addon.blender import frames, nodegroup, panels, preview, writeback
from addon.engine.scene import SceneError
from addon.engine.settings import AUTO, PLANNED, PRESETS
from addon.formats import exr
from blender_testing import snapshot

RESOLUTION = 8


def small_scene(build, tmp_path, sun_rotation=(30.0, 0.0, 0.0)):
    """A 4 m floor, a 1 m block on it and a sun; the planner's settings at 8 cells, numpy (the
    rays transport on those cells, not a probe budget's 40,000, with 32 rays per probe)."""
    scene = bpy.context.scene
    scene.lpv.output_dir = str(tmp_path / "lpv") + "/"
    scene.lpv.resolution = RESOLUTION
    scene.lpv.probe_budget, scene.lpv.rays_auto, scene.lpv.rays = 0, False, 32
    scene.lpv.backend = "cpu"
    floor = build.mesh_object("Floor", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], [(0, 1, 2, 3)])
    build.assign(floor, build.principled_material("White", (0.8, 0.8, 0.8)))
    block = build.box_object("Block", size=1.0, location=(0.0, 0.0, 0.5))
    build.assign(block, build.principled_material("Red", (0.8, 0.2, 0.1)))
    build.sun(energy=3.0, rotation=sun_rotation)
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    return scene


def add_camera(scene, location=(0.0, -8.0, 3.0), rotation=(70.0, 0.0, 0.0)):
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = location
    camera.rotation_euler = [math.radians(a) for a in rotation]
    scene.camera = camera
    return camera


def frame_atlases(scene, frame):
    directory = writeback.output_directory(scene)
    names = writeback.frame_file_names(frame, 0)
    # The probes image, then the planes image where the frame has one ('visible' levels).
    return [exr.read_exr(os.path.join(directory, names[k])) for k in ("probes", "planes") if os.path.isfile(os.path.join(directory, names[k]))]


def actions(report):
    return [e["action"] for e in report["frames"]]


@pytest.fixture
def registered(tmp_path):
    """The whole add-on registered (operators and panels) on an empty scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    yield bpy.context.scene
    addon.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


# --- properties -> Settings ----------------------------------------------------------------------


def test_new_scenes_get_the_planners_settings(blender):
    lpv = bpy.context.scene.lpv
    assert (lpv.bounds_mode, lpv.occlusion, lpv.rsm_size_auto, lpv.converge) == ("LIT", "AUTO", True, True)
    assert (lpv.transport, lpv.rays_auto, lpv.bounces_auto) == (PLANNED["transport"], PLANNED["rays"] == AUTO, PLANNED["bounces"] == AUTO)
    assert not lpv.use_cell_size and not lpv.limit_to_camera
    settings = lpv.to_engine_settings()
    for name, value in PLANNED.items():
        assert getattr(settings, name) == pytest.approx(value), name
    assert settings.bounds is None and settings.cell_size is None and settings.focus_planes is None
    assert settings.bounce_threshold == pytest.approx(0.02)


def test_each_planner_property_maps_to_its_engine_setting(blender):
    lpv = bpy.context.scene.lpv
    lpv.bounds_mode = "SCENE"
    assert lpv.to_engine_settings().bounds_rule == "all"
    lpv.bounds_mode = "LIT"
    assert lpv.to_engine_settings().bounds_rule == "lit"
    for item, engine in (("ON", True), ("OFF", False), ("AUTO", AUTO)):
        lpv.occlusion = item
        assert lpv.to_engine_settings().occlusion == engine
    lpv.rsm_size_auto, lpv.rsm_size = False, 256
    assert lpv.to_engine_settings().rsm_size == 256
    lpv.rsm_size_auto = True
    assert lpv.to_engine_settings().rsm_size == AUTO
    lpv.bounces_auto, lpv.bounces = False, 3
    assert lpv.to_engine_settings().bounces == 3
    lpv.cascades_auto, lpv.cascades = False, 4
    assert lpv.to_engine_settings().cascades == 4
    assert lpv.to_engine_settings().cascade_centre is None or bpy.context.scene.camera is not None
    lpv.cascades_auto = True
    assert lpv.to_engine_settings().cascades == AUTO
    lpv.use_cell_size = False
    assert lpv.to_engine_settings().cascade_centre is None  # no cell size: one grid, the camera does not matter
    lpv.bounces_auto, lpv.bounce_threshold = True, 0.05
    settings = lpv.to_engine_settings()
    assert settings.bounces == AUTO and settings.bounce_threshold == pytest.approx(0.05)
    lpv.converge_fraction = 0.05
    assert lpv.to_engine_settings().converge_fraction == pytest.approx(0.05)
    lpv.converge = False  # every iteration runs: iterations is the count, not a cap
    lpv.iterations = 12
    settings = lpv.to_engine_settings()
    assert settings.converge_fraction == 0.0 and settings.iterations == 12
    lpv.use_cell_size, lpv.cell_size = True, 0.5
    assert lpv.to_engine_settings().cell_size == pytest.approx(0.5)
    lpv.use_cell_size = False
    assert lpv.to_engine_settings().cell_size is None


def test_limit_to_camera_maps_to_the_frustum_and_needs_a_camera(blender):
    scene = bpy.context.scene
    lpv = scene.lpv
    lpv.limit_to_camera = True
    with pytest.raises(SceneError, match="no active camera"):
        lpv.to_engine_settings()
    lpv.bounds_mode = "MANUAL"  # explicit bounds: the camera is not read
    assert lpv.to_engine_settings(((0, 0, 0), (1, 1, 1))).focus_planes is None
    lpv.bounds_mode = "LIT"
    add_camera(scene, location=(0.0, 0.0, 0.0), rotation=(90.0, 0.0, 0.0))  # looks along +y
    planes = np.array(lpv.to_engine_settings().focus_planes)
    assert planes.shape == (6, 4)

    def inside(point):
        return bool(np.all(planes[:, :3] @ np.asarray(point) + planes[:, 3] >= 0.0))

    clip_start, clip_end = scene.camera.data.clip_start, scene.camera.data.clip_end
    assert inside((0.0, 10.0, 0.0)) and inside((1.0, 5.0, -0.5))
    assert not inside((0.0, -10.0, 0.0))  # behind
    assert not inside((30.0, 10.0, 0.0)) and not inside((0.0, 10.0, 30.0))  # beside, above the view
    assert not inside((0.0, 0.5 * clip_start, 0.0)) and not inside((0.0, clip_end + 1.0, 0.0))
    # The frame's corners lie on the side planes: just inside a corner ray is inside, just outside is not.
    camera = scene.camera
    rotation = camera.matrix_world.to_3x3()
    corners = [rotation @ corner for corner in camera.data.view_frame(scene=scene)]
    centre = sum(corners, Vector()) / 4.0
    for corner in corners:
        assert inside(np.asarray(corner.lerp(centre, 0.02) * 5.0))
        assert not inside(np.asarray(corner.lerp(centre, -0.02) * 5.0))

    camera.data.type = "ORTHO"
    camera.data.ortho_scale = 4.0
    planes = np.array(lpv.to_engine_settings().focus_planes)
    sides = planes[:4, :3]
    assert np.allclose(sides[0], -sides[2], atol=1e-6) and np.allclose(sides[1], -sides[3], atol=1e-6)  # parallel pairs
    assert np.allclose(sides[:, 1], 0.0, atol=1e-6)  # parallel to the view direction (+y)
    assert inside((1.9, 50.0, 1.0)) and not inside((2.5, 50.0, 0.0)) and not inside((0.0, 50.0, 1.5))


def test_presets_fix_the_bake_and_auto_restores_the_planner(registered):
    lpv = registered.lpv
    for name, values in PRESETS.items():
        assert bpy.ops.lpv.apply_preset(preset=name) == {"FINISHED"}
        settings = lpv.to_engine_settings()
        assert (settings.resolution, settings.iterations, settings.rsm_size) == (values["resolution"], values["iterations"], values["rsm_size"])
        assert settings.converge_fraction == 0.0 and settings.cell_size is None  # the preset's numbers run
    lpv.bounds_mode, lpv.occlusion, lpv.bounces_auto, lpv.bounce_threshold = "SCENE", "OFF", False, 0.3
    assert bpy.ops.lpv.apply_preset(preset="auto") == {"FINISHED"}
    settings = lpv.to_engine_settings()
    for name, value in PLANNED.items():
        assert getattr(settings, name) == pytest.approx(value), name
    assert settings.bounce_threshold == pytest.approx(0.02)
    lpv.bounds_mode = "MANUAL"  # explicit bounds are the artist's: Auto leaves them
    bpy.ops.lpv.apply_preset(preset="auto")
    assert lpv.bounds_mode == "MANUAL"


def test_auto_update_steps_follow_the_planner_settings():
    base = dict(resolution=32, iterations=32, rsm_size=512, preview_resolution=16, preview_iterations=8, preview_rsm_size=256)
    steps = preview.refinement_steps(SimpleNamespace(**base, rsm_size_auto=True, use_cell_size=False, cell_size=0.25))
    assert steps == [{"resolution": 16, "iterations": 8, "rsm_size": AUTO}, {"resolution": 32, "iterations": 16, "rsm_size": AUTO},
                     {"resolution": 32, "iterations": 32, "rsm_size": AUTO}]
    steps = preview.refinement_steps(SimpleNamespace(**base, rsm_size_auto=False, use_cell_size=True, cell_size=0.25))
    assert steps == [{"resolution": 16, "iterations": 8, "rsm_size": 256, "cell_size": None},
                     {"resolution": 32, "iterations": 32, "rsm_size": 512, "cell_size": 0.25}]


def test_auto_update_sees_the_camera_only_when_the_bake_does(build, tmp_path):
    scene = small_scene(build, tmp_path)
    camera = add_camera(scene)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    before = preview.scene_signature(scene, depsgraph)
    camera.location.x += 1.0
    depsgraph = bpy.context.evaluated_depsgraph_get()
    assert preview.scene_signature(scene, depsgraph) == before
    scene.lpv.limit_to_camera = True
    limited = preview.scene_signature(scene, bpy.context.evaluated_depsgraph_get())
    camera.location.x += 1.0
    assert preview.scene_signature(scene, bpy.context.evaluated_depsgraph_get()) != limited


# --- the plan in the report and the panel --------------------------------------------------------


class FakeLayout:
    """Stands in for bpy.types.UILayout: records labels, checks every property and icon drawn."""

    ICONS = {i.identifier for i in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items}

    def __init__(self, log):
        self.log = log

    def _child(self, *args, **kwargs):
        return FakeLayout(self.log)

    row = column = box = split = _child

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, module), name), idname
        self.log.append(("operator", idname))
        return SimpleNamespace()

    def label(self, text="", icon="NONE", **kwargs):
        assert icon in self.ICONS, icon
        self.log.append(("label", text))

    def separator(self, **kwargs):
        pass


def draw_every_panel(scene):
    log = []
    context = SimpleNamespace(scene=scene, active_object=None, object=None)
    for cls in panels.CLASSES:
        if cls is panels.LPV_PT_object:
            continue
        cls.draw(SimpleNamespace(layout=FakeLayout(log)), context)
    return log


def test_the_report_holds_the_plan_and_the_panel_shows_it(registered, build, tmp_path):
    scene = small_scene(build, tmp_path)
    scene.lpv.transport = "lpv"  # the LPV's decisions first; the rays transport's below
    scene.lpv.bounces_auto = True  # its threshold is drawn then
    log = draw_every_panel(scene)  # no bake yet
    assert ("label", "No bake yet") in log
    drawn = {name for kind, name in log if kind == "prop"}
    for name in ("bounds_mode", "limit_to_camera", "use_cell_size", "resolution", "rsm_size_auto", "rsm_size", "occlusion",
                 "bounces_auto", "bounce_threshold", "converge", "converge_fraction", "iterations"):
        assert name in drawn, name
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(scene.lpv.last_report)
    names = [d["decision"] for d in report["plan"]]
    for name in ("bounds", "resolution", "rsm_size", "occlusion", "iterations", "bounces"):
        assert name in names, names
    by_name = {d["decision"]: d for d in report["plan"]}
    assert by_name["rsm_size"]["automatic"] and by_name["rsm_size"]["value"] == report["rsm_size"]
    assert by_name["bounds"]["automatic"] and "bounce light" in by_name["bounds"]["reason"]  # the planner's own reason
    assert by_name["occlusion"]["automatic"] and by_name["occlusion"]["value"] == report["occlusion"]

    rows = panels.plan_rows(scene.lpv.last_report)
    assert len(rows) == len(report["plan"])
    assert all(len(line) <= panels.REASON_WIDTH for *_, reason in rows for line in reason)
    assert all(1 <= len(reason) <= panels.REASON_LINES for *_, reason in rows)
    log = draw_every_panel(scene)
    labels = [text for kind, text in log if kind == "label"]
    assert "Bounds" in labels and "Shadow map" in labels and "Occlusion" in labels
    assert f"{report['rsm_size']}  (auto)" in labels
    scene.lpv.use_cell_size, scene.lpv.bounds_mode, scene.lpv.rsm_size_auto = True, "OBJECT", False
    assert {"cell_size", "bounds_object"} <= {name for kind, name in draw_every_panel(scene) if kind == "prop"}

    # A setting fixed by hand is marked "set".
    scene.lpv.bounds_mode, scene.lpv.occlusion, scene.lpv.rsm_size = "LIT", "OFF", 64
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    rows = {name: (value, automatic) for name, value, automatic, _ in panels.plan_rows(scene.lpv.last_report)}
    assert rows["Occlusion"] == ("skipped", False) and rows["Shadow map"] == ("64", False)

    # The rays transport: its own settings in the Simulation panel (not the LPV's), its rays per
    # probe in the plan, its probes and rays in the report lines.
    scene.lpv.transport, scene.lpv.use_cell_size, scene.lpv.probe_budget = "rays", False, 2000
    scene.lpv.rays_auto = True  # small_scene fixes 32; the planner picks them here
    drawn = {name for kind, name in draw_every_panel(scene) if kind == "prop"}
    assert {"transport", "rays_auto", "rays", "probe_budget", "bounces_auto"} <= drawn
    assert not {"rsm_size_auto", "rsm_size", "occlusion", "converge", "iterations"} & drawn
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(scene.lpv.last_report)
    assert report["transport"] == "rays" and report["probes"] > 0 and report["rays_per_probe"] > 0
    rows = {name: (value, automatic) for name, value, automatic, _ in panels.plan_rows(scene.lpv.last_report)}
    assert rows["Rays per probe"] == (str(report["rays_per_probe"]), True)
    lines = [text for text, _ in panels.last_report_lines(scene.lpv.last_report)]
    assert f"Probes traced: {report['probes']:,}, {report['rays_per_probe']:,} rays each" in lines
    assert not any(line.startswith("Flux injected") for line in lines)


def test_long_reasons_are_wrapped_and_cut():
    report = json.dumps({"plan": [{"decision": "bounds", "value": [[0, 0, 0], [1.5, 2, 3]], "reason": "word " * 100, "automatic": True}]})
    [(name, value, automatic, reason)] = panels.plan_rows(report)
    assert (name, value, automatic) == ("Bounds", "(0, 0, 0) to (1.5, 2, 3) m", True)
    assert len(reason) == panels.REASON_LINES and reason[-1].endswith("\u2026")


# --- frame sequences -----------------------------------------------------------------------------


@pytest.mark.parametrize("limit_to_camera", [False, True])
def test_only_the_camera_moves_bakes_once(build, tmp_path, limit_to_camera):
    scene = small_scene(build, tmp_path)
    camera = add_camera(scene)
    scene.lpv.limit_to_camera = limit_to_camera
    for frame, x in ((1, -1.0), (2, 0.0), (3, 1.5)):
        camera.location.x = x
        camera.keyframe_insert("location", frame=frame)
    report = frames.bake_frames(scene, [1, 2, 3])
    assert [(e["action"], e.get("from_frame")) for e in report["frames"]] == [("baked", None), ("reused", 1), ("reused", 1)]
    assert nodegroup.group_frames(bpy.data.node_groups[writeback.NODE_GROUP_NAME]) == [1, 2, 3]


def rotating_sun(scene):
    sun = bpy.data.objects["Sun"]
    for frame, angle in ((1, 20.0), (2, 35.0), (3, 50.0)):
        sun.rotation_euler = (math.radians(angle), 0.0, math.radians(15.0 * frame))
        sun.keyframe_insert("rotation_euler", frame=frame)
    scene.frame_set(1)


def test_a_rotating_sun_bakes_every_frame(build, tmp_path):
    scene = small_scene(build, tmp_path)
    rotating_sun(scene)
    report = frames.bake_frames(scene, [1, 2, 3])
    assert actions(report) == ["baked"] * 3 and report["summary"] == "3 frames: 3 baked, 0 reused"
    atlases = [frame_atlases(scene, f)[0] for f in (1, 2, 3)]
    assert not np.allclose(atlases[0], atlases[1]) and not np.allclose(atlases[1], atlases[2])


def test_a_moving_sun_reuses_the_geometry_volume(build, tmp_path):
    scene = small_scene(build, tmp_path)
    scene.lpv.transport = "lpv"  # the geometry volume is the LPV's
    scene.lpv.occlusion = "ON"
    rotating_sun(scene)
    report = frames.bake_frames(scene, [1, 2, 3])
    reused = [e["reused_stages"] for e in report["frames"]]
    assert reused[0] == []  # an empty cache
    assert all("occlusion" in r and "volume" not in r and "light" not in r for r in reused[1:]), reused
    assert "occlusion" in report["reused"]  # the last frame's own stats, shown in the panel
    assert any("From the stage cache: " in text and "occlusion" in text for text, _ in panels.last_report_lines(scene.lpv.last_report))


def keyed_block(start_moving_at=None):
    """Keys the block at x = 0 up to `start_moving_at` - 1 and moving from there (None: static)."""
    block = bpy.data.objects["Block"]
    block.location.x = 0.0
    block.keyframe_insert("location", frame=1)
    if start_moving_at is not None:
        block.keyframe_insert("location", frame=start_moving_at - 1)
        block.location.x = 0.25  # stays inside what the floor's bounce light already spans
        block.keyframe_insert("location", frame=5)


def test_an_object_that_starts_moving_rebakes_from_that_frame_on(build, tmp_path):
    scene = small_scene(build, tmp_path)
    scene.frame_end = 5
    keyed_block()
    scene.frame_set(1)
    first = frames.bake_frames(scene, [1, 2, 3, 4, 5])
    assert actions(first) == ["baked", "reused", "reused", "reused", "reused"]
    files_before = {f: frame_atlases(scene, f) for f in (1, 2)}

    bpy.data.objects["Block"].animation_data_clear()
    keyed_block(start_moving_at=3)
    scene.frame_set(1)
    second = frames.bake_frames(scene, [1, 2, 3, 4, 5])
    assert actions(second) == ["kept", "kept", "baked", "baked", "baked"], second["frames"]
    for frame, atlases in files_before.items():
        for a, b in zip(atlases, frame_atlases(scene, frame)):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(frame_atlases(scene, 1)[0], frame_atlases(scene, 5)[0])
    assert nodegroup.group_frames(bpy.data.node_groups[writeback.NODE_GROUP_NAME]) == [1, 2, 3, 4, 5]


def test_a_later_session_gets_the_volumes_from_the_disk_cache(build, tmp_path):
    scene = small_scene(build, tmp_path)
    rotating_sun(scene)
    first = frames.bake_frames(scene, [1, 2, 3])
    assert actions(first) == ["baked"] * 3
    baked = {f: frame_atlases(scene, f) for f in (1, 2, 3)}
    path = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    assert sorted(frames.stored_keys(scene)) == [1, 2, 3]
    frames.forget(scene)  # the file no longer knows what it baked: only the disk cache does
    again = frames.bake_frames(scene, [1, 2, 3])
    assert actions(again) == ["baked"] * 3
    assert [e["reused_stages"] for e in again["frames"]] == [["volume"]] * 3
    assert again["summary"] == "3 frames: 3 baked (3 from the stage cache), 0 reused"
    report = json.loads(scene.lpv.last_report)
    assert report["reused"] == ["volume"]
    assert set(report["seconds"]) == {"plan", "total"}  # no engine stage ran
    for frame, atlases in baked.items():
        for a, b in zip(atlases, frame_atlases(scene, frame)):
            np.testing.assert_array_equal(a, b)


def test_frames_with_nothing_to_bake_are_black_and_the_sequence_goes_on(build, tmp_path):
    scene = small_scene(build, tmp_path)
    scene.frame_end = 4
    # Frame 3: a black lid over everything takes all the sunlight (the planner finds nothing lit
    # that reflects light); frame 4: the sun's strength is keyed to 0 (the extraction finds no light).
    lid = build.mesh_object("Lid", [(-6, -6, 4), (6, -6, 4), (6, 6, 4), (-6, 6, 4)], [(0, 1, 2, 3)])
    build.assign(lid, build.principled_material("Black", (0.0, 0.0, 0.0)))
    for frame, hidden in ((1, True), (2, True), (3, False), (4, True)):
        lid.hide_render = hidden
        lid.keyframe_insert("hide_render", frame=frame)
    light = bpy.data.lights["Sun"]
    for frame, energy in ((3, 3.0), (4, 0.0)):  # frames 1 and 2 hold the first key's 3.0
        light.energy = energy
        light.keyframe_insert("energy", frame=frame)
    scene.frame_set(1)
    report = frames.bake_frames(scene, [1, 2, 3, 4])
    assert actions(report) == ["baked", "reused", "empty", "empty"], report["frames"]
    assert "sun lights no surface that reflects light" in report["frames"][2]["reason"]
    assert "strength 0" in report["frames"][3]["reason"]
    assert report["summary"] == "4 frames: 1 baked, 1 reused, 2 with nothing to bake"
    warnings = [w for w in report["warnings"] if w.startswith("nothing to bake")]
    assert len(warnings) == 2 and "frame 3 " in warnings[0] and "frame 4 " in warnings[1]
    assert nodegroup.group_frames(bpy.data.node_groups[writeback.NODE_GROUP_NAME]) == [1, 2, 3, 4]
    for frame in (3, 4):
        assert all(np.all(atlas[..., :3] == 0.0) for atlas in frame_atlases(scene, frame))
    assert np.any(frame_atlases(scene, 1)[0][..., :3] > 0.0)
    # Baked again, the black frames are up to date like the others.
    assert actions(frames.bake_frames(scene, [1, 2, 3, 4])) == ["kept"] * 4


def test_one_frame_with_nothing_to_bake_is_an_error_that_changes_nothing(registered, build, tmp_path):
    scene = small_scene(build, tmp_path)
    lid = build.mesh_object("Lid", [(-6, -6, 4), (6, -6, 4), (6, 6, 4), (-6, 6, 4)], [(0, 1, 2, 3)])
    build.assign(lid, build.principled_material("Black", (0.0, 0.0, 0.0)))
    before = snapshot(writeback.output_directory(scene), scene)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.lpv.bake()
    lines = [line for line in str(info.value).splitlines() if line.strip()]
    assert len(lines) == 1 and "LPV bake failed: " in lines[0] and "sun lights no surface that reflects light" in lines[0], lines
    assert snapshot(writeback.output_directory(scene), scene) == before


# --- Limit to Camera ------------------------------------------------------------------------------


def lot(build, name, y):
    """A 6 m ground patch at (0, y) with a 2 m box on it."""
    ground = build.mesh_object(f"{name} Ground", [(-3, y - 3, 0), (3, y - 3, 0), (3, y + 3, 0), (-3, y + 3, 0)], [(0, 1, 2, 3)])
    build.assign(ground, build.principled_material(f"{name} Grey", (0.6, 0.6, 0.6)))
    box = build.box_object(f"{name} Box", size=2.0, location=(0.0, y, 1.0))
    build.assign(box, build.principled_material(f"{name} Red", (0.8, 0.2, 0.1)))


def test_limit_to_camera_leaves_out_what_is_behind_the_camera(registered, build, tmp_path):
    scene = bpy.context.scene
    scene.lpv.output_dir = str(tmp_path / "lpv") + "/"
    scene.lpv.backend = "cpu"
    scene.lpv.resolution = RESOLUTION
    scene.lpv.probe_budget, scene.lpv.rays_auto, scene.lpv.rays = 3000, False, 32  # a small rays bake: the bounds are the test
    lot(build, "Front", 12.0)
    lot(build, "Behind", -30.0)
    build.sun(energy=3.0, rotation=(30.0, 10.0, 0.0))

    scene.lpv.limit_to_camera = True
    with pytest.raises(RuntimeError, match="no active camera"):
        bpy.ops.lpv.bake()

    add_camera(scene, location=(0.0, 0.0, 1.5), rotation=(90.0, 0.0, 0.0))  # looks along +y at the front lot
    scene.lpv.limit_to_camera = False
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    grid = json.loads(scene.lpv.last_report)["grid"]
    assert grid["origin"][1] < -30.0  # both lots
    scene.lpv.limit_to_camera = True
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(scene.lpv.last_report)
    origin, cell, dims = report["grid"]["origin"], report["grid"]["cell_size"], report["grid"]["dims"]
    assert origin[1] > 0.0  # the lot behind the camera is left out
    assert origin[1] <= 9.0 and origin[1] + cell * dims[1] >= 15.0  # the front lot is all in
    bounds = next(d for d in report["plan"] if d["decision"] == "bounds")
    assert bounds["automatic"] and bounds["value"][0][1] >= 0.0


def test_a_cascaded_sequence_bakes_every_frame_on_one_set_of_levels(build, tmp_path):
    """Use Cell Size over a floor far wider than Resolution cells of it: nested levels centred on
    the camera; a rotating sun bakes each frame, and every frame keeps the same levels, so all of
    them stay in the sequence."""
    scene = small_scene(build, tmp_path)
    scene.lpv.transport = "lpv"  # the levels' sizes below are the LPV's (the rays transport sizes them by its probe budget)
    add_camera(scene, location=(0.5, -1.5, 1.0))
    scene.lpv.use_cell_size, scene.lpv.cell_size, scene.lpv.cascades_auto = True, 0.125, True
    scene.lpv.bounds_mode = "SCENE"
    rotating_sun(scene)
    report = frames.bake_frames(scene, [1, 2, 3])
    assert actions(report) == ["baked"] * 3
    # 4 m of floor at 0.125 m is 32 cells; 8 per level: 1 + log2(32 / 8) = 3 levels (plus the margin).
    assert report["write_back"]["levels"] >= 3 and report["write_back"]["frames_in_sequence"] == [1, 2, 3]
    cascade = next(d for d in report["plan"] if d["decision"] == "cascades")
    assert cascade["value"] == report["write_back"]["levels"] and "around (0.5, -1.5" in cascade["reason"]
    assert frames.bake_frames(scene, [1, 2, 3])["totals"]["kept"] == 3  # nothing changed: every level up to date
