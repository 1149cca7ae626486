"""Scripting API: the same bake as the "Bake LPV" button.

    import bpy
    from addon import api            # in an installed extension: bl_ext.<repo>.lpv_sun_bounce.api
    vol = api.bake(bpy.context.scene, resolution=64, iterations=48, backend="cpu")
    vol.irradiance(points, normals)  # W/m^2

Overrides are named as the engine's Settings fields (resolution, bounds, iterations, rsm_size,
occlusion, backend, reemission) and apply to this bake only: scene.lpv is left as it is. The
volume is written back (images, node group, material inserts, Volume object) like the button's.
"""

from __future__ import annotations


def bake(scene=None, **overrides):
    import bpy

    from .blender import pipeline

    scene = scene or bpy.context.scene
    if scene == bpy.context.scene:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    else:  # another scene: evaluate its first view layer
        depsgraph = scene.view_layers[0].depsgraph
        depsgraph.update()
    return pipeline.bake_scene(scene, depsgraph, overrides=overrides or None)
