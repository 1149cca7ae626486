"""Everything that imports bpy: extraction from the depsgraph (extract), write-back into Blender
data (writeback), the bake pipeline shared by the button and scripts (pipeline), properties,
operators and panels. The engine (addon.engine) never imports from here."""

from __future__ import annotations


def _modules():
    from . import operators, panels, properties

    return properties, operators, panels


def register() -> None:
    import bpy

    properties, operators, panels = _modules()
    properties.register()
    for cls in operators.CLASSES + panels.CLASSES:
        bpy.utils.register_class(cls)
    from . import preview

    preview.register()
    from . import render_bake

    render_bake.register()


def unregister() -> None:
    import bpy

    from . import pipeline, render_bake

    render_bake.unregister()
    from . import preview

    preview.unregister()
    properties, operators, panels = _modules()
    for cls in reversed(operators.CLASSES + panels.CLASSES):
        bpy.utils.unregister_class(cls)
    properties.unregister()
    pipeline.shutdown_worker()
