"""LPV Sun Bounce: Light Propagation Volumes for Blender.

`addon.engine` holds the bpy-free engine. Nothing here imports bpy at module level, so the engine
can be imported (and tested) without Blender.
"""
