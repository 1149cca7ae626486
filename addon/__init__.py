"""LPV Sun Bounce: sun bounce light baked into Light Propagation Volumes, for Blender.

`addon.engine` is the bpy-free engine; `addon.blender` is everything that touches Blender. Nothing
here imports bpy at module level, so the engine can be imported (and tested) without Blender;
register() and unregister() load the Blender side when Blender enables the extension.
"""


def register() -> None:
    from .blender import register as register_blender

    register_blender()


def unregister() -> None:
    from .blender import unregister as unregister_blender

    unregister_blender()


def ensure_registered() -> None:
    """Register the add-on unless it is (the scripting API and the command line run it in a bare
    bpy module, where nothing enabled it; an installed extension has registered scene.lpv)."""
    import bpy

    if not hasattr(bpy.types.Scene, "lpv"):
        register()
