"""Rendering helpers shared by the Blender tests."""

from __future__ import annotations

import time

import bpy
import numpy as np
import OpenEXR


def render_to_array(scene, engine: str, path: str, configure: bool = True) -> tuple[np.ndarray, float]:
    """Render with `engine` into a 32-bit EXR and read it back: RGB float (H, W, 3), rows from the
    top, and the seconds the render took. `configure` sets the exact-comparison sampling below
    (one centred sample, no bounces); without it the scene's own settings render."""
    scene.render.engine = engine
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    if configure and engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.samples = 1
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False
        scene.cycles.max_bounces = 0  # camera rays see the emission; nothing else is wanted
        scene.cycles.pixel_filter_type = "BOX"
        scene.cycles.filter_width = 0.01
    elif configure:
        # EEVEE places even a single sample off the pixel centre; 16 samples with a narrow filter
        # average the (smooth) field over the pixel, which is its value at the centre.
        scene.eevee.taa_render_samples = 16
        scene.eevee.use_raytracing = False
        scene.render.filter_size = 0.01
    scene.render.filepath = path
    started = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    seconds = time.perf_counter() - started
    with OpenEXR.File(path) as exr:
        channels = exr.channels()
        if "RGBA" in channels:
            rgb = channels["RGBA"].pixels[..., :3]
        else:
            rgb = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
    return np.asarray(rgb, dtype=np.float64), seconds
