"""Scripting API: the same bake as the "Bake LPV" button.

    import bpy
    from addon import api            # in an installed extension: bl_ext.<repo>.lpv_sun_bounce.api
    vol = api.bake(bpy.context.scene, resolution=64, iterations=48, backend="cpu")
    vol.irradiance(points, normals)  # W/m^2

Overrides are named as the engine's Settings fields (resolution, bounds, iterations, rsm_size,
occlusion, backend, reemission) and apply to this bake only: scene.lpv is left as it is. The
volume is written back (images, node group, material inserts, Volume object) like the button's.
The add-on is registered first where nothing has registered it (the bpy module in a script).
"""

from __future__ import annotations


def bake(scene=None, **overrides):
    import bpy

    from . import ensure_registered

    ensure_registered()  # a bare bpy module (a script, a farm) has not enabled the add-on
    from .blender import extract, pipeline

    scene = scene or bpy.context.scene
    return pipeline.bake_scene(scene, extract.evaluated_depsgraph(scene), overrides=overrides or None)
