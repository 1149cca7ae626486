"""Register, unregister, register again: no errors and no leftovers."""

import bpy
import pytest

import addon
from addon.blender import panels
from addon.engine.settings import PLANNED

OPERATORS = ("LPV_OT_bake", "LPV_OT_clear")
PANELS = ("LPV_PT_render", "LPV_PT_view3d", "LPV_PT_object")


def registered(name: str) -> bool:
    return hasattr(bpy.types, name)


@pytest.fixture
def clean():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield
    if hasattr(bpy.types.Scene, "lpv"):
        addon.unregister()


def test_register_unregister_register(clean):
    for _ in range(2):
        addon.register()
        assert all(registered(n) for n in OPERATORS + PANELS)
        assert hasattr(bpy.ops.lpv, "bake") and hasattr(bpy.ops.lpv, "clear")
        scene = bpy.context.scene
        assert scene.lpv.output_dir == "//lpv/"
        assert (scene.lpv.resolution, scene.lpv.iterations) == (PLANNED["resolution"], PLANNED["iterations"])
        assert all(registered(c.bl_idname) for c in panels.SUB_PANEL_CLASSES)
        assert bpy.types.Object.bl_rna.properties.get("lpv_exclude") is not None
        addon.unregister()
        assert not any(registered(n) for n in OPERATORS + PANELS + tuple(c.bl_idname for c in panels.SUB_PANEL_CLASSES))
        assert not hasattr(bpy.types.Scene, "lpv") and not hasattr(bpy.types.Object, "lpv_exclude")
    addon.register()  # left registered for the fixture's unregister


def test_every_property_speaks_to_the_artist(clean):
    addon.register()
    for prop in bpy.types.Scene.bl_rna.properties["lpv"].fixed_type.properties:
        if prop.identifier in ("rna_type", "name"):
            continue
        assert prop.name and prop.description, prop.identifier


def test_settings_reach_the_engine(clean):
    addon.register()
    lpv = bpy.context.scene.lpv
    lpv.resolution, lpv.iterations, lpv.rsm_size, lpv.occlusion, lpv.backend = 20, 7, 256, "OFF", "cpu"
    lpv.rsm_size_auto = False
    settings = lpv.to_engine_settings(((0, 0, 0), (1, 2, 3)))
    assert (settings.resolution, settings.iterations, settings.rsm_size, settings.occlusion, settings.backend) == (20, 7, 256, False, "cpu")
    assert settings.bounds == ((0.0, 0.0, 0.0), (1.0, 2.0, 3.0))


def test_memory_budget_reaches_the_engine(clean):
    addon.register()
    lpv = bpy.context.scene.lpv
    assert lpv.to_engine_settings().memory_budget_bytes is None  # 0 = the machine's free memory
    lpv.memory_budget_gb = 1.5
    assert lpv.to_engine_settings().memory_budget_bytes == 1_500_000_000
