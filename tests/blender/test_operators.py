"""The artist's path end to end on a sample .blend: Bake LPV and Clear LPV through bpy.ops, the
scripting API, renders in EEVEE and Cycles that gain light only bounce light can bring, and
errors that reach the user as one line and change nothing."""

from __future__ import annotations

import json

import bpy
import numpy as np
import pytest

import addon
from addon import api
from addon.blender import writeback
from blender_testing import EEVEE, render_to_array, sample_blend
from lpv_testing import ROOT

SAMPLE = ROOT / "sample_scenes" / "cornell_open.blend"


@pytest.fixture
def sample(tmp_path):
    bpy.ops.wm.open_mainfile(filepath=str(sample_blend(SAMPLE)))
    addon.register()
    scene = bpy.context.scene
    scene.lpv.output_dir = str(tmp_path / "lpv") + "/"
    scene.lpv.resolution = 16
    scene.lpv.iterations = 12
    scene.lpv.rsm_size = 256
    scene.lpv.rsm_size_auto = False  # these numbers are what runs, not the planner's
    scene.lpv.converge = False
    scene.lpv.probe_budget = 0  # the rays transport (the default) on Resolution's cells, not a probe budget's
    scene.lpv.bounds_mode = "OBJECT"
    scene.lpv.bounds_object = bpy.data.objects["LPV Bounds"]
    yield scene
    addon.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)


def small_render_settings(scene) -> None:
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.view_settings.view_transform = "Standard"


def test_bake_then_clear_through_the_operators(sample):
    scene = sample
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    report = json.loads(scene.lpv.last_report)
    assert report["backend"] in ("gpu", "cpu") and report["cells"] == 16 * 16 * 12
    assert report["objects"] > 0 and report["triangles"] > 0
    assert writeback.NODE_GROUP_NAME in bpy.data.node_groups
    assert writeback.VOLUME_OBJECT_NAME in bpy.data.objects
    assert all(name in bpy.data.images for name in writeback.IMAGE_NAMES.values())
    assert bpy.data.images[writeback.IMAGE_NAMES["probes"]].source == "SEQUENCE"
    assert bpy.ops.lpv.clear() == {"FINISHED"}
    assert writeback.NODE_GROUP_NAME not in bpy.data.node_groups
    assert writeback.VOLUME_OBJECT_NAME not in bpy.data.objects
    assert scene.lpv.last_report == ""


def test_scripting_api_runs_the_same_bake_with_overrides(sample):
    scene = sample
    volume = api.bake(scene, resolution=8, rays=16, backend="cpu")
    # The default transport, Auto, is the rays one where Embree runs, and the plan says so first.
    assert volume.stats["backend"] == "cpu" and volume.stats["rays_per_probe"] == 16 and volume.stats["transport"] == "rays"
    assert scene.lpv.transport == "auto" and volume.stats["plan"][0]["decision"] == "transport"
    assert volume.stats["plan"][0]["automatic"] and "Embree" in volume.stats["plan"][0]["reason"]
    assert scene.lpv.resolution == 16 and scene.lpv.rays_auto  # overrides apply to that bake only
    assert json.loads(scene.lpv.last_report)["rays_per_probe"] == 16
    volume = api.bake(scene, resolution=8, iterations=4, transport="lpv", backend="cpu")
    assert volume.stats["iterations"] == 4 and scene.lpv.transport == "auto"
    assert writeback.NODE_GROUP_NAME in bpy.data.node_groups
    with pytest.raises(ValueError, match="unknown bake settings"):
        api.bake(scene, resolutoin=8)


def test_errors_are_one_line_and_change_nothing(sample):
    for light in [o for o in bpy.data.objects if o.type == "LIGHT"]:
        bpy.data.objects.remove(light)
    materials_before = {m.name: len(m.node_tree.nodes) for m in bpy.data.materials if m.node_tree}
    with pytest.raises(RuntimeError, match="no sun lamp"):
        bpy.ops.lpv.bake()
    assert writeback.NODE_GROUP_NAME not in bpy.data.node_groups
    assert {m.name: len(m.node_tree.nodes) for m in bpy.data.materials if m.node_tree} == materials_before


@pytest.mark.parametrize("engine", ["CYCLES", EEVEE])
def test_renders_gain_bounce_light_and_clear_gives_them_back(sample, tmp_path, engine):
    scene = sample
    small_render_settings(scene)
    if engine == "CYCLES":
        # Cycles would add its own bounce light: with no bounces the LPV is the only indirect light.
        scene.cycles.max_bounces = 0
        scene.cycles.samples = 4
        scene.cycles.use_denoising = False
    else:
        scene.eevee.taa_render_samples = 4
    before, _ = render_to_array(scene, engine, str(tmp_path / "before.exr"), configure=False)
    assert bpy.ops.lpv.bake() == {"FINISHED"}
    after, _ = render_to_array(scene, engine, str(tmp_path / "after.exr"), configure=False)
    bpy.ops.lpv.clear()
    cleared, _ = render_to_array(scene, engine, str(tmp_path / "cleared.exr"), configure=False)

    shadow = before.sum(axis=-1) < 1e-4  # what the sun does not reach (walls in shadow, corners)
    assert shadow.mean() > 0.05
    gained = after.sum(axis=-1)[shadow].mean()
    print(f"\n{engine}: {shadow.sum()} shadowed pixels, mean RGB sum {gained:.4f} after the bake")
    assert gained > 1e-3
    assert np.all(after.sum(axis=-1) >= before.sum(axis=-1) - 1e-3)  # bounce light only adds
    np.testing.assert_allclose(cleared, before, atol=1e-6)


def test_a_bake_over_the_memory_budget_is_refused_with_the_estimate(sample):
    scene = sample
    scene.lpv.memory_budget_gb = 0.001  # 1 MB
    with pytest.raises(RuntimeError, match=r"the bake needs ~.*the memory budget is"):
        bpy.ops.lpv.bake()
    assert writeback.NODE_GROUP_NAME not in bpy.data.node_groups


def test_quality_presets_set_the_measured_settings(sample):
    from addon.engine.settings import PRESETS

    scene = sample
    for name, values in PRESETS.items():
        scene.lpv.rsm_size_auto, scene.lpv.converge = True, True
        assert bpy.ops.lpv.apply_preset(preset=name) == {"FINISHED"}
        assert not scene.lpv.rsm_size_auto and not scene.lpv.converge
        fields = {k: v for k, v in values.items() if k != "bounces"}  # 'auto' is the Auto Bounces toggle
        assert {k: getattr(scene.lpv, k) for k in fields} == fields
        assert scene.lpv.bounces_auto == (values["bounces"] == "auto")
    engine = scene.lpv.to_engine_settings(None)
    assert {k: getattr(engine, k) for k in PRESETS["final"]} == PRESETS["final"]
    assert engine.converge_fraction == 0.0  # a preset is a fixed bake: every iteration runs
