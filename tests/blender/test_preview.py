"""Auto-update: the depsgraph handler, the debounced timer and progressive refinement
(addon/blender/preview.py), on the Cornell sample scene at tiny settings.

The bpy module has no event loop, so a registered timer never fires by itself: the tests change
the scene, deliver the depsgraph update with view_layer.update() (which runs the registered
handler, as Blender's main loop does) and then call the timer callback preview._tick themselves,
sleeping for the interval it returns, as Blender's timer loop would."""

from __future__ import annotations

import json
import os
import time
from types import SimpleNamespace

import bpy
import pytest
from mathutils import Euler

import addon
from addon.blender import pipeline, preview, writeback
from blender_testing import sample_blend
from lpv_testing import ROOT

SAMPLE = ROOT / "sample_scenes" / "cornell_open.blend"
STEPS = [  # the sample has Auto Bounces: the steps before the last bake one (preview.refinement_steps)
    {"resolution": 4, "iterations": 2, "rsm_size": 32, "bounces": 1},
    {"resolution": 8, "iterations": 4, "rsm_size": 64, "bounces": 1},
    {"resolution": 8, "iterations": 8, "rsm_size": 64, "bounces": "auto"},
]


@pytest.fixture
def sample(tmp_path, monkeypatch):
    monkeypatch.setattr(preview, "DEBOUNCE", 0.05)
    monkeypatch.setattr(preview, "REFINE_DELAY", 0.01)
    bpy.ops.wm.open_mainfile(filepath=str(sample_blend(SAMPLE)))
    addon.register()
    scene = bpy.context.scene
    lpv = scene.lpv
    lpv.output_dir = str(tmp_path / "lpv") + "/"
    lpv.resolution, lpv.iterations, lpv.rsm_size = 8, 8, 64
    lpv.rsm_size_auto, lpv.converge = False, False  # the steps' numbers are what runs
    lpv.transport = "lpv"  # STEPS are the LPV's schedule (the rays transport's doubles its probe budget and rays)
    lpv.bounces_auto = True
    lpv.preview_resolution, lpv.preview_iterations, lpv.preview_rsm_size = 4, 2, 32
    lpv.bounds_mode = "OBJECT"
    lpv.bounds_object = bpy.data.objects["LPV Bounds"]
    yield scene
    addon.unregister()
    assert preview._on_depsgraph_update not in bpy.app.handlers.depsgraph_update_post
    assert not bpy.app.timers.is_registered(preview._tick)
    bpy.ops.wm.read_factory_settings(use_empty=True)


def update() -> None:
    """Deliver pending changes to the depsgraph: this runs the registered depsgraph_update_post
    handler, exactly as Blender's main loop does after an edit."""
    bpy.context.view_layer.update()


def drain(limit: float = 30.0) -> None:
    """Run the timer callback until it says it is done, honouring the intervals it asks for."""
    started = time.monotonic()
    while time.monotonic() - started < limit:
        interval = preview._tick()
        if interval is None:
            return
        time.sleep(interval)
    raise AssertionError("auto-update did not settle")


def rotate_sun(degrees: float = 4.0) -> None:
    sun = bpy.data.objects["Sun"]  # its rotation mode is QUATERNION: Euler edits would do nothing
    rotation = sun.rotation_quaternion.copy()
    rotation.rotate(Euler((0.0, 0.0, degrees * 3.14159265 / 180.0)))
    sun.rotation_quaternion = rotation


def enable_and_settle(scene) -> preview.PreviewState:
    scene.lpv.auto_update = True
    scene.update_tag()
    update()
    state = preview.state_of(scene)
    assert state is not None and state.pending  # the file holds no bake yet: the first update bakes
    drain()
    assert state.state == "done" and state.history == STEPS
    return state


@pytest.fixture
def engine_calls(monkeypatch):
    """Every bake auto-update hands to the engine, as its overrides (Settings fields)."""
    calls = []
    run_engine = pipeline.run_engine

    def counting(job, progress=None, should_cancel=None):
        settings = job.settings
        calls.append({"resolution": settings.resolution, "iterations": settings.iterations, "rsm_size": settings.rsm_size,
                      "bounces": settings.bounces})
        return run_engine(job, progress, should_cancel)

    monkeypatch.setattr(pipeline, "run_engine", counting)
    return calls


def snapshot() -> dict:
    """What a failed bake must leave alone: every datablock and the materials' nodes and links."""
    return {
        "objects": sorted(o.name for o in bpy.data.objects),
        "node_groups": sorted(g.name for g in bpy.data.node_groups),
        "images": sorted((i.name, i.filepath) for i in bpy.data.images),
        "volumes": sorted((v.name, v.filepath) for v in bpy.data.volumes),
        "materials": {
            m.name: (sorted(n.name for n in m.node_tree.nodes),
                     sorted((l.from_node.name, l.from_socket.identifier, l.to_node.name, l.to_socket.identifier) for l in m.node_tree.links))
            for m in bpy.data.materials if m.node_tree
        },
    }


def test_refinement_steps_double_up_to_the_final_settings():
    lpv = SimpleNamespace(resolution=32, iterations=32, rsm_size=512, preview_resolution=16, preview_iterations=8, preview_rsm_size=256)
    assert preview.refinement_steps(lpv) == [
        {"resolution": 16, "iterations": 8, "rsm_size": 256},
        {"resolution": 32, "iterations": 16, "rsm_size": 512},
        {"resolution": 32, "iterations": 32, "rsm_size": 512},
    ]
    # Preview values above the final ones are capped: no step costs more than the final bake.
    lpv = SimpleNamespace(resolution=8, iterations=4, rsm_size=64, preview_resolution=16, preview_iterations=8, preview_rsm_size=256)
    assert preview.refinement_steps(lpv) == [{"resolution": 8, "iterations": 4, "rsm_size": 64}]
    # Zero preview iterations still reach the final count.
    lpv = SimpleNamespace(resolution=64, iterations=5, rsm_size=16, preview_resolution=16, preview_iterations=0, preview_rsm_size=16)
    assert [s["iterations"] for s in preview.refinement_steps(lpv)] == [0, 1, 2, 4, 5]
    assert preview.refinement_steps(lpv)[-1] == {"resolution": 64, "iterations": 5, "rsm_size": 16}


def test_steps_before_the_last_bake_one_bounce():
    # Auto Bounces (or a fixed count above 1) is the final bake's: the steps before it bake one
    # bounce, so the first light reaches the viewport at one bounce's cost.
    base = dict(resolution=32, iterations=16, rsm_size=512, preview_resolution=16, preview_iterations=8, preview_rsm_size=256)
    for final_bounces, final in (({"bounces_auto": True, "bounces": 1}, "auto"), ({"bounces_auto": False, "bounces": 3}, 3)):
        steps = preview.refinement_steps(SimpleNamespace(**base, **final_bounces))
        assert [s.get("bounces") for s in steps] == [1, final]
    steps = preview.refinement_steps(SimpleNamespace(**base, bounces_auto=False, bounces=1))
    assert all("bounces" not in s for s in steps)
    # A one-step schedule is the final bake: its bounces are the scene's.
    single = preview.refinement_steps(SimpleNamespace(**{**base, "preview_resolution": 32, "preview_iterations": 16,
                                                         "preview_rsm_size": 512}, bounces_auto=True, bounces=1))
    assert single == [{"resolution": 32, "iterations": 16, "rsm_size": 512}]


def test_sun_rotation_rebakes_and_unrelated_changes_do_not(sample, engine_calls):
    scene = sample
    state = enable_and_settle(scene)
    report = json.loads(scene.lpv.last_report)
    assert report["auto_update_step"] == "3/3" and report["iterations"] == 8

    engine_calls.clear()
    bpy.data.objects["White"].name = "Whiter"  # renaming
    update()
    bpy.data.objects["Red"].select_set(True)  # selecting
    update()
    bpy.context.view_layer.objects.active = bpy.data.objects["Green"]  # the active object
    update()
    scene.render.resolution_x //= 2  # the render resolution (it updates the camera)
    update()
    assert not state.pending
    drain()
    assert engine_calls == []

    rotate_sun()
    update()
    assert state.pending and state.state == "waiting"
    drain()
    assert engine_calls == STEPS and state.history == STEPS * 2


def test_only_the_last_refinement_step_writes_the_vdb(sample, monkeypatch):
    written = []
    write_back = writeback.write_back

    def recording(*args, **kwargs):
        report = write_back(*args, **kwargs)
        written.append((report["volume_written"], report["node_group_reused"]))
        return report

    monkeypatch.setattr(writeback, "write_back", recording)
    enable_and_settle(sample)
    assert [volume for volume, _ in written] == [False] * (len(STEPS) - 1) + [True]
    data = bpy.data.objects[writeback.VOLUME_OBJECT_NAME].data
    assert os.path.isfile(bpy.path.abspath(data.filepath))  # the last step's VDB is in place


def test_light_changes_that_mark_the_scene_dirty(sample):
    scene = sample
    state = enable_and_settle(scene)
    changes = [
        lambda: setattr(bpy.data.lights["Sun"], "energy", 5.0),
        lambda: setattr(bpy.data.lights["Sun"], "color", (1.0, 0.5, 0.5)),
        lambda: setattr(bpy.data.objects["Red"], "location", (0.1, 0.0, 0.0)),
        lambda: bpy.data.objects["Green"].data.vertices[0].co.__setitem__(2, 0.3),
        lambda: bpy.data.materials["White"].node_tree.nodes["Principled BSDF"].inputs["Base Color"].__setattr__(
            "default_value", (0.2, 0.3, 0.4, 1.0)),
    ]
    for change in changes:
        change()
        if change is changes[3]:
            bpy.data.objects["Green"].data.update()
        update()
        assert state.pending, changes.index(change)
        state.pending = False  # as if baked; the next change is compared with this one

    # scene.lpv settings: edited from Python they send no depsgraph update, the UI's edits go
    # through the message bus (and a Scene update), and both land in the same signature check.
    scene.lpv.preview_iterations = 3
    preview._on_settings_changed()
    assert state.pending
    state.pending = False
    bpy.data.objects["Red"].lpv_exclude = True  # the same for the object's exclusion toggle
    preview._on_settings_changed()
    assert state.pending


def test_a_burst_of_updates_schedules_one_bake(sample, engine_calls, monkeypatch):
    scene = sample
    state = enable_and_settle(scene)
    monkeypatch.setattr(preview, "DEBOUNCE", 0.25)
    registrations = []
    register = bpy.app.timers.register
    monkeypatch.setattr(bpy.app.timers, "register", lambda f, **kw: (registrations.append(kw), register(f, **kw)))
    bpy.app.timers.unregister(preview._tick)  # as after the last tick returned None
    engine_calls.clear()

    for _ in range(20):
        rotate_sun(1.0)
        update()
        assert state.pending
        assert preview._tick() == pytest.approx(preview.DEBOUNCE, abs=0.05)  # re-armed, no bake yet
    assert registrations == [{"first_interval": preview.DEBOUNCE}]  # one timer for the whole burst
    assert engine_calls == []
    drain()
    assert engine_calls == STEPS  # one preview, then the refinement, once


def test_refinement_stops_when_a_change_arrives_and_restarts_from_the_preview(sample, engine_calls):
    scene = sample
    state = enable_and_settle(scene)
    engine_calls.clear()
    state.history.clear()

    rotate_sun()
    update()
    started = time.monotonic()
    while len(state.history) < 1 and time.monotonic() - started < 30:
        time.sleep(preview._tick() or 0.0)
    assert state.history == STEPS[:1] and state.state == "refining"
    while state.future is None:  # the first refinement step goes to the engine
        time.sleep(preview._tick() or 0.0)
    assert engine_calls == STEPS[:2]

    cancel = state.cancel
    rotate_sun()
    update()
    assert state.pending and cancel.is_set()  # the engine stops at its next stage or step
    drain()
    # The interrupted step was never written back; the next bake started from the preview again.
    assert state.history == [STEPS[0]] + STEPS
    assert engine_calls == STEPS[:2] + STEPS
    assert state.state == "done"


def test_the_write_back_does_not_trigger_another_bake(sample, engine_calls, monkeypatch):
    scene = sample
    seen = []
    note_change = preview.note_change

    def spying(scene, depsgraph, first_sight_bakes=None):
        ids = {type(u.id).__name__ for u in depsgraph.updates}
        changed = note_change(scene, depsgraph, first_sight_bakes)
        seen.append((ids, changed))
        return changed

    monkeypatch.setattr(preview, "note_change", spying)
    state = enable_and_settle(scene)
    update()  # deliver whatever the last write-back changed
    # The write-back's updates touched the user's materials and objects, not only LPV datablocks,
    # so the signature (not the fast exit for our own datablocks) decided they change nothing.
    after_write_backs = [ids for ids, changed in seen[1:]]
    assert any("Material" in ids and "Object" in ids for ids in after_write_backs)
    assert not any(changed for _, changed in seen[1:])
    assert not state.pending
    engine_calls.clear()
    drain()
    assert engine_calls == [] and state.history == STEPS


def test_the_viewport_gets_new_image_datablocks(sample):
    scene = sample
    enable_and_settle(scene)
    before = {image.name: image.session_uid for image in bpy.data.images if writeback.is_ours(image)}
    assert writeback.IMAGE_NAMES["probes"] in before
    bpy.data.lights["Sun"].energy *= 2.0
    update()
    drain()
    for name, uid in before.items():
        image = bpy.data.images[name]
        # A fresh datablock (no cached pixels, no GPU texture) that the materials use.
        assert image.session_uid != uid and not image.has_data and image.users > 0


def test_a_failed_preview_does_not_raise_and_changes_nothing(sample, monkeypatch):
    scene = sample
    state = enable_and_settle(scene)
    before = snapshot()

    for light in [o for o in bpy.data.objects if o.type == "LIGHT"]:
        bpy.data.objects.remove(light)
    update()
    assert state.pending
    drain()
    assert state.state == "error" and "sun" in state.message
    assert json.loads(scene.lpv.last_report) == {"auto_update": "error", "error": state.message}
    after = snapshot()
    assert after == {**before, "objects": [n for n in before["objects"] if n != "Sun"]}


def test_a_failure_inside_the_write_back_leaves_the_file_as_it_was(sample, monkeypatch):
    scene = sample
    state = enable_and_settle(scene)
    before = snapshot()

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(writeback, "build_node_group", broken)
    rotate_sun()
    update()
    drain()  # does not raise
    assert state.state == "error" and "disk full" in state.message
    assert snapshot() == before

    # The handler never raises either, and the next change tries again.
    monkeypatch.setattr(preview, "scene_signature", broken)
    rotate_sun()
    update()
    monkeypatch.undo()
    monkeypatch.setattr(preview, "DEBOUNCE", 0.05)
    monkeypatch.setattr(preview, "REFINE_DELAY", 0.01)
    rotate_sun()
    update()
    drain()
    assert state.state == "done"


def test_opening_a_baked_file_does_not_replace_its_bake_with_a_preview(sample, engine_calls):
    scene = sample
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    engine_calls.clear()
    scene.lpv.auto_update = True
    scene.update_tag()
    update()  # the first update auto-update sees: the reference, not a change
    drain()
    assert engine_calls == [] and preview.state_of(scene).state == "done"
    rotate_sun()
    update()
    drain()
    assert engine_calls == STEPS


def test_turning_auto_update_off_stops_it(sample, engine_calls):
    scene = sample
    state = enable_and_settle(scene)
    rotate_sun()
    update()
    assert state.pending
    scene.lpv.auto_update = False
    engine_calls.clear()
    drain()
    assert engine_calls == [] and preview.state_of(scene) is None


def test_a_change_undone_before_the_debounce_ends_bakes_nothing(sample, engine_calls):
    scene = sample
    state = enable_and_settle(scene)
    engine_calls.clear()
    light = bpy.data.lights["Sun"]
    energy = light.energy
    light.energy = energy * 3.0
    update()
    assert state.pending
    light.energy = energy  # back as it was baked (a frame stepped and restored, an undo)
    update()
    assert not state.pending and state.state == "done"
    drain()
    assert engine_calls == []


class _RecordingLayout:
    """Stands in for a UILayout (panels cannot draw without a window): records prop() calls."""

    def __init__(self, props):
        self.props = props
        self.active = True
        self.use_property_split = self.use_property_decorate = False
        self.scale_y = 1.0

    def _child(self, *args, **kwargs):
        return _RecordingLayout(self.props)

    row = column = box = split = _child

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self.props.append(name)

    def separator(self, **kwargs):
        pass

    def operator(self, idname, **kwargs):
        assert hasattr(getattr(bpy.ops, idname.split(".")[0]), idname.split(".")[1]), idname
        return SimpleNamespace()  # operator properties are set on what UILayout.operator returns

    def label(self, **kwargs):
        assert isinstance(kwargs.get("text", ""), str)


def test_the_panel_draws_the_auto_update_preview_and_frame_settings(sample):
    from addon.blender import panels

    scene = sample
    scene.lpv.auto_update = True
    scene.lpv.frame_mode = "CUSTOM"
    drawn = []
    panels.draw_lpv_settings(_RecordingLayout(drawn), SimpleNamespace(scene=scene))
    assert {"auto_update", "preview_resolution", "preview_iterations", "preview_rsm_size",
            "bake_on_render", "frame_mode", "frame_start", "frame_end"} <= set(drawn)
    scene.lpv.last_report = json.dumps({"auto_update": "error", "error": "The scene has no sun lamp"})
    panels.draw_lpv_settings(_RecordingLayout([]), SimpleNamespace(scene=scene))
