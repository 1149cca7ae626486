"""The LPV engine: bpy-free, importable with numpy alone (moderngl is loaded on first GPU use).

    from addon.engine import SceneData, Sun, Settings, bake, LightVolume
    scene = SceneData(triangles, albedo, sun=Sun(direction=(0, 0, -1), irradiance=(3, 3, 3)))
    vol = bake(scene, Settings(resolution=32, iterations=32))
    E = vol.irradiance(points, normals)   # W/m^2, (N, 3)
"""

from .bake import BakeCancelled, bake
from .memory import BakeTooLarge, estimate_bake_bytes
from .scene import SceneData, SceneError, Sun
from .settings import Settings
from .volume import LightVolume

__all__ = ["SceneData", "Sun", "Settings", "bake", "LightVolume", "BakeCancelled", "SceneError", "BakeTooLarge", "estimate_bake_bytes"]
