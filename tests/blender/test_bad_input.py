"""Bad input and failures through the operator: every one reaches the user as ONE readable line
(Blender turns an operator's ERROR report into RuntimeError in background mode), the log keeps the
detail, and the user's file is exactly as it was (every datablock the write-back may touch, the
files on disk, the scene's bake bookkeeping). Re-bakes replace and Clear is the exact inverse."""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import subprocess
import sys
import textwrap

import bpy
import numpy as np
import pytest

import addon
from addon.blender import extract, frames, marks, panels, pipeline, writeback
from addon.engine import BakeCancelled
from addon.formats import frame_files
from blender_testing import EXIT_BEFORE_BLENDER_EXIT, new_material, snapshot, top_level_node_groups
from lpv_testing import ROOT

SMALL = {"resolution": 8, "iterations": 3, "rsm_size": 64}


# --- the scene -----------------------------------------------------------------------------------


def _mesh(name, vertices, faces, material=None):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in vertices], [], [tuple(f) for f in faces])
    mesh.update()
    if material is not None:
        mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _material(name, colour):
    material = new_material(name)
    material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (*colour, 1.0)
    return material


def _sun(name="Sun", energy=3.0, rotation=(30.0, 10.0, 0.0)):
    light = bpy.data.lights.new(name, type="SUN")
    light.energy = energy
    obj = bpy.data.objects.new(name, light)
    obj.rotation_euler = [math.radians(a) for a in rotation]
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _box(name, size, location, material):
    h = size / 2.0
    corners = [(location[0] + x, location[1] + y, location[2] + z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return _mesh(name, corners, faces, material)


def build_room():
    """A floor, a box on it (two materials) and one sun."""
    _mesh("Floor", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], [(0, 1, 2, 3)], _material("Floor", (0.8, 0.8, 0.8)))
    _box("Box", 1.0, (0.0, 0.0, 0.5), _material("Red", (0.8, 0.1, 0.1)))
    _sun()


@pytest.fixture
def scene(tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    current = bpy.context.scene
    current.lpv.output_dir = str(tmp_path / "lpv") + os.sep
    for key, value in SMALL.items():
        setattr(current.lpv, key, value)
    current.lpv.rsm_size_auto = False  # SMALL's shadow map size, the same whatever the suns
    current.lpv.backend = "cpu"
    current.lpv.transport = "lpv"  # SMALL's settings and the flux the tests compare are the LPV's
    yield current
    addon.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.fixture
def room(scene):
    build_room()
    return scene


def out_dir(scene) -> str:
    return writeback.output_directory(scene)


def state(scene) -> dict:
    return snapshot(out_dir(scene), scene)


def bake_fails(caplog, *detail) -> str:
    """bpy.ops.lpv.bake() must raise RuntimeError with one readable line; the log has `detail`."""
    caplog.clear()
    with caplog.at_level(logging.ERROR, logger="addon"):
        with pytest.raises(RuntimeError) as info:
            bpy.ops.lpv.bake()
    message = str(info.value).strip()
    # Blender prefixes "Error: "; what follows is the operator's report.
    lines = [line for line in message.splitlines() if line.strip()]
    assert len(lines) == 1, message
    assert "LPV bake failed: " in lines[0] and "Traceback" not in lines[0], message
    assert len(lines[0]) < 400, message
    logged = "\n".join(caplog.text.splitlines())
    assert "LPV bake failed" in logged
    for text in detail:
        assert text in logged, logged
    return lines[0]


def no_temporary_files(directory) -> None:
    if os.path.isdir(directory):
        left = [n for n in os.listdir(directory) if n.endswith((".tmp", ".old"))]
        assert not left, left


def assert_bake_works(scene) -> None:
    """The bake in the file is complete: its images' files, its volume's grids and its node group
    are all there and used by the materials."""
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    for image in [i for i in bpy.data.images if writeback.is_ours(i)]:
        assert os.path.isfile(bpy.path.abspath(image.filepath).replace("####", "0001")) or image.source == "SEQUENCE"
    assert writeback.IMAGE_NAMES["probes"] in bpy.data.images
    for frame in group["lpv_frames"]:
        levels = frame_files.frame_levels(out_dir(scene), int(frame))
        assert levels is not None
        for level in levels:
            assert all(os.path.isfile(path) for path in level.paths.values())
    data = bpy.data.objects[writeback.VOLUME_OBJECT_NAME].data
    assert os.path.isfile(bpy.path.abspath(data.filepath))
    evaluated = bpy.data.objects[writeback.VOLUME_OBJECT_NAME].evaluated_get(bpy.context.evaluated_depsgraph_get())
    assert len(evaluated.data.grids) == 13
    for material in ("Floor", "Red"):
        tree = bpy.data.materials[material].node_tree
        assert tree.nodes[marks.NODE_PREFIX + "Indirect"].node_tree == group


# --- 1. the output folder ------------------------------------------------------------------------


def test_output_folder_that_cannot_be_created(room, caplog, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    room.lpv.output_dir = str(blocker / "lpv") + os.sep
    before = state(room)
    line = bake_fails(caplog, str(blocker))
    assert str(blocker / "lpv") in line and "folder" in line
    assert state(room) == before
    assert blocker.read_text() == "not a folder"


def _writes_are_refused(directory) -> bool:
    probe = os.path.join(directory, "probe")
    try:
        with open(probe, "w"):
            pass
    except PermissionError:
        return True
    os.unlink(probe)
    return False


def test_read_only_output_folder(room, caplog, monkeypatch):
    assert bpy.ops.lpv.bake() == {"FINISHED"}  # frame 1
    directory = out_dir(room)
    room.frame_set(2)
    before = state(room)
    os.chmod(directory, 0o555)
    try:
        if not _writes_are_refused(directory):  # root: chmod does not stop writes; refuse them here
            def refuse(path, *args, **kwargs):
                raise PermissionError(errno.EACCES, "Permission denied", path)

            monkeypatch.setattr(writeback, "write_exr", refuse)
            monkeypatch.setattr(writeback, "write_vdb", refuse)
            monkeypatch.setattr(os, "replace", refuse)
        line = bake_fails(caplog, "Permission denied")
    finally:
        os.chmod(directory, 0o755)
        monkeypatch.undo()
    assert directory.rstrip(os.sep) in line and "Permission denied" in line
    no_temporary_files(directory)
    assert state(room) == before
    assert_bake_works(room)


@pytest.mark.parametrize("target", ["write_exr", "write_vdb"])
@pytest.mark.parametrize("frame", [1, 2])  # a re-bake of frame 1 in place, a new frame 2
def test_full_disk(room, caplog, monkeypatch, target, frame):
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    directory = out_dir(room)
    room.frame_set(frame)
    room.lpv.iterations = 4  # frame 1 must really be baked again, not kept as up to date
    before = state(room)
    original = getattr(writeback, target)

    def half_written(path, *args, **kwargs):
        original(path, *args, **kwargs)
        with open(path, "r+b") as handle:  # what a disk that fills up mid-write leaves
            handle.truncate(max(1, os.path.getsize(path) // 2))
        raise OSError(errno.ENOSPC, "No space left on device", path)

    monkeypatch.setattr(writeback, target, half_written)
    line = bake_fails(caplog, "No space left on device")
    monkeypatch.undo()
    assert directory.rstrip(os.sep) in line and "No space left on device" in line
    no_temporary_files(directory)
    assert state(room) == before  # frame 1's files byte for byte, every datablock
    assert_bake_works(room)


# --- 2. non-finite geometry ----------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_vertex_positions_name_the_object(room, caplog, bad):
    mesh = bpy.data.objects["Box"].data
    positions = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", positions)
    positions[4] = bad
    mesh.vertices.foreach_set("co", positions)
    mesh.update()
    before = state(room)
    line = bake_fails(caplog)
    assert "'Box'" in line and "non-finite" in line
    assert state(room) == before


# --- 3. the scene's contents ---------------------------------------------------------------------


def test_empty_scene(scene, caplog):
    before = state(scene)
    assert "no visible mesh" in bake_fails(caplog)
    assert state(scene) == before


def test_no_sun(room, caplog):
    bpy.data.objects.remove(bpy.data.objects["Sun"])
    before = state(room)
    assert "no sun lamp" in bake_fails(caplog)
    assert state(room) == before


def test_several_suns_all_contribute(room):
    _sun("Sun 2", energy=5.0, rotation=(-40.0, 20.0, 60.0))
    _sun("Sun 3", energy=1.5, rotation=(10.0, -35.0, 0.0))
    room.lpv.bounds_mode = "MANUAL"  # one grid for every bake below
    room.lpv.bounds_min, room.lpv.bounds_max = (-2.5, -2.5, -0.5), (2.5, 2.5, 2.0)
    suns = ["Sun", "Sun 2", "Sun 3"]
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(room.lpv.last_report)
    assert sorted(report["suns"]) == suns  # the names, not only a count
    together = np.array(report["flux"]["injected"])
    alone = []
    for name in suns:
        for other in suns:
            bpy.data.objects[other].hide_render = other != name
        assert bpy.ops.lpv.bake() == {"FINISHED"}
        single = json.loads(room.lpv.last_report)
        assert single["suns"] == [name]
        alone.append(single["flux"]["injected"])
    assert np.all(np.array(alone) > 0.0)
    np.testing.assert_allclose(together, np.sum(alone, axis=0), rtol=1e-4)


# --- 4. no OpenGL 4.3 context --------------------------------------------------------------------

NO_GPU_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    sys.path[:0] = [{root!r}, {root!r} + "/tests", {tests!r}]
    import bpy
    import addon
    from addon.blender import panels
    import test_bad_input as t

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon.register()
    scene = bpy.context.scene
    scene.lpv.output_dir = {out!r}
    for key, value in t.SMALL.items():
        setattr(scene.lpv, key, value)
    t.build_room()
    scene.lpv.backend = "auto"
    assert bpy.ops.lpv.bake() == {{"FINISHED"}}
    report = json.loads(scene.lpv.last_report)
    print("AUTO", json.dumps({{"backend": report["backend"], "reason": report["backend_reason"],
                               "panel": panels.last_report_lines(scene.lpv.last_report)}}))
    before = t.snapshot(scene.lpv.output_dir, scene)
    scene.lpv.backend = "gpu"
    try:
        bpy.ops.lpv.bake()
        print("GPU no error")
    except RuntimeError as exc:
        print("GPU", json.dumps(str(exc).strip()))
    print("UNCHANGED", t.snapshot(scene.lpv.output_dir, scene) == before)
    """
) + EXIT_BEFORE_BLENDER_EXIT


def test_no_opengl_context(tmp_path):
    script = tmp_path / "no_gpu.py"
    script.write_text(NO_GPU_SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests" / "blender"), out=str(tmp_path / "lpv") + os.sep))
    env = {**os.environ, "LPV_DISABLE_GPU": "1"}
    result = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    pairs = [line.split(" ", 1) for line in result.stdout.splitlines()]
    out = {pair[0]: pair[1] for pair in pairs if pair[0] in ("AUTO", "GPU", "UNCHANGED")}
    auto = json.loads(out["AUTO"])
    assert auto["backend"] == "cpu"
    assert "fell back to numpy" in auto["reason"] and "LPV_DISABLE_GPU" in auto["reason"]
    assert any("fell back to numpy" in text for text, _ in auto["panel"])  # the panel's last-bake box
    gpu = json.loads(out["GPU"])
    assert len(gpu.splitlines()) == 1 and "GPU backend was requested but is unavailable" in gpu
    assert out["UNCHANGED"] == "True"


# --- 5. a GL error mid-bake ----------------------------------------------------------------------


def test_gl_error_mid_bake_falls_back_to_numpy(room, caplog, monkeypatch):
    moderngl = pytest.importorskip("moderngl")
    from addon.engine import propagate
    from addon.engine.gl import get_gpu

    if get_gpu()[0] is None:
        pytest.skip("no OpenGL 4.3 context here")

    def lost(self, *args, **kwargs):
        raise moderngl.Error("GL_OUT_OF_MEMORY in glDispatchCompute")

    monkeypatch.setattr(propagate.PropagationGpu, "run", lost)
    room.lpv.backend = "auto"
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(room.lpv.last_report)
    assert report["backend"] == "cpu"
    assert "GPU failed mid-bake" in report["backend_reason"] and "GL_OUT_OF_MEMORY" in report["backend_reason"]
    assert any("GPU failed mid-bake" in text for text, _ in panels.last_report_lines(room.lpv.last_report))
    assert_bake_works(room)

    # Asked for the GPU, the user gets a clear error and the bake in the file stays.
    room.lpv.backend = "gpu"
    before = state(room)
    assert "GL_OUT_OF_MEMORY" in bake_fails(caplog, "GL_OUT_OF_MEMORY")
    assert state(room) == before


# --- 6. a failed or cancelled bake at any stage ---------------------------------------------------


class InjectedFailure(Exception):
    pass


def _fail_on_call(monkeypatch, module, name: str, call: int = 1):
    original = getattr(module, name)
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            raise InjectedFailure(f"injected failure in {name}")
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, failing)


STAGES = {
    "extraction": (extract, "extract", 1),
    "engine": (pipeline, "bake", 1),
    "material insertion": (writeback, "insert_into_material", 2),
    "vdb write": (writeback, "write_vdb", 1),
    "volume load": (writeback, "load_volume_data", 1),
}


@pytest.mark.parametrize("stage", list(STAGES))
def test_failed_bake_changes_nothing(room, caplog, monkeypatch, stage):
    module, name, call = STAGES[stage]
    for first_bake in (True, False):
        before = state(room)
        with monkeypatch.context() as patch:
            _fail_on_call(patch, module, name, call)
            assert f"injected failure in {name}" in bake_fails(caplog, f"injected failure in {name}")
        assert state(room) == before, f"first bake: {first_bake}"
        no_temporary_files(out_dir(room))
        if first_bake:
            assert bpy.ops.lpv.bake() == {"FINISHED"}
            room.lpv.iterations = 4  # the re-bake must really bake, not keep the frame
        else:
            assert_bake_works(room)
    assert bpy.ops.lpv.bake() == {"FINISHED"}  # and it still bakes
    assert json.loads(room.lpv.last_report)["totals"]["baked"] == 1


@pytest.mark.parametrize("after_polls", [1, 2, 3, 5, 8])
def test_cancelled_bake_changes_nothing(room, after_polls):
    """Cancel after the n-th poll: between frames, stages or propagation steps."""
    for first_bake in (True, False):
        before = state(room)
        polls = []

        def should_cancel():
            polls.append(1)
            return len(polls) >= after_polls

        with pytest.raises(BakeCancelled):
            frames.bake_frames(room, frames.frame_list(room), should_cancel=should_cancel)
        assert state(room) == before, f"first bake: {first_bake}"
        if first_bake:
            assert bpy.ops.lpv.bake() == {"FINISHED"}
            room.lpv.iterations = 4  # the re-bake must really bake, not keep the frame
        else:
            assert_bake_works(room)


def test_up_to_date_rebake_says_so_and_keeps_the_report(room):
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    first = json.loads(room.lpv.last_report)
    assert bpy.ops.lpv.bake() == {"FINISHED"}  # nothing changed: the frame is kept
    kept = json.loads(room.lpv.last_report)
    assert kept["totals"]["kept"] == 1 and kept["totals"]["baked"] == 0
    # The last-bake box still describes the bake that is in the file.
    for key in ("backend", "grid", "cells", "flux", "suns"):
        assert kept[key] == first[key], key


def test_cancel_through_the_operator_is_a_warning(room, monkeypatch):
    def cancelled(*args, **kwargs):
        raise BakeCancelled("the bake was cancelled")

    monkeypatch.setattr(pipeline, "bake", cancelled)
    before = state(room)
    assert bpy.ops.lpv.bake() == {"CANCELLED"}
    assert state(room) == before


# --- 7. re-bakes replace, Clear is the inverse ---------------------------------------------------


def _insertions(material) -> int:
    return sum(1 for n in material.node_tree.nodes if n.bl_idname == "ShaderNodeGroup" and n.get(writeback.MARKER))


def test_three_bakes_leave_one_of_everything(room):
    for iterations in (2, 3, 4):
        room.lpv.iterations = iterations  # a real re-bake each time
        assert bpy.ops.lpv.bake() == {"FINISHED"}
    assert top_level_node_groups() == [writeback.NODE_GROUP_NAME]
    assert [i.name for i in bpy.data.images] == [writeback.IMAGE_NAMES["probes"]]  # the 'lpv' transport's levels have no planes
    assert [o.name for o in bpy.data.objects if o.type == "VOLUME"] == [writeback.VOLUME_OBJECT_NAME]
    assert [v.name for v in bpy.data.volumes] == [writeback.VOLUME_OBJECT_NAME]
    assert {m.name: _insertions(m) for m in bpy.data.materials} == {"Floor": 1, "Red": 1}
    assert sorted(n for n in os.listdir(out_dir(room)) if n.endswith(".vdb")) == ["lpv_volume_g3_0001.vdb"]
    no_temporary_files(out_dir(room))


def test_clear_is_the_inverse_of_an_animated_bake(room):
    sun = bpy.data.objects["Sun"]
    for frame in (1, 2, 3):
        sun.rotation_euler = (math.radians(20.0 + 10.0 * frame), math.radians(5.0 * frame), 0.0)
        sun.keyframe_insert("rotation_euler", frame=frame)
    room.frame_set(1)
    room.lpv.frame_mode = "CUSTOM"
    room.lpv.frame_start, room.lpv.frame_end = 1, 3
    before = snapshot(None, room)
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(room.lpv.last_report)
    assert report["totals"]["baked"] == 3
    assert list(bpy.data.node_groups[writeback.NODE_GROUP_NAME]["lpv_frames"]) == [1, 2, 3]
    assert snapshot(None, room) != before
    files = sorted(os.listdir(out_dir(room)))
    assert bpy.ops.lpv.clear() == {"FINISHED"}
    assert snapshot(None, room) == before
    assert sorted(os.listdir(out_dir(room))) == files  # Clear keeps the files
    # And a bake after Clear starts from scratch.
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    assert json.loads(room.lpv.last_report)["totals"]["baked"] == 3
