"""EEVEE against Cycles on every sample scene: each sample_scenes/<name>.blend baked with the
add-on's own settings (its defaults, as an artist gets them), then rendered by EEVEE and by Cycles
with Max Bounces 0 (the README's setting) at the same resolution; prints the mean pixel of each
render and their ratio, and of a Cycles render of the scene without the bake (how much of the
picture the bounce light is).

    .venv/bin/python -m tools.render_agreement [--scene NAME ...] [--percentage 25] [--samples 64]

The renders are noisy (Cycles' direct light at the samples given): the ratio's noise is about
1 / sqrt(pixels * samples) of the mean, far below the 3% this measures against."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
import OpenEXR

from addon.blender import frames, properties, versions

ROOT = Path(__file__).resolve().parents[1]


# A mean pixel below this is a dark view (the camera inside the sealed room): EEVEE's and Cycles'
# own darkness differ there (EEVEE's shadows let through about 1e-4), and a ratio means nothing.
DARK = 1e-3


def render_mean(scene, engine: str, path: str, samples: int) -> float:
    scene.render.engine = engine
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    if engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False
        scene.cycles.max_bounces = 0
    else:
        scene.eevee.taa_render_samples = samples
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    with OpenEXR.File(path) as exr:
        channels = exr.channels()
        rgb = channels["RGBA"].pixels[..., :3] if "RGBA" in channels else np.stack([channels[c].pixels for c in "RGB"], axis=-1)
    return float(np.mean(rgb))


def measure(name: str, percentage: int, samples: int, directory: str) -> dict:
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "sample_scenes" / f"{name}.blend"))
    scene = bpy.context.scene
    if not hasattr(scene, "lpv"):
        properties.register()
    scene.lpv.output_dir = os.path.join(directory, name) + os.sep
    scene.render.resolution_percentage = percentage
    direct = render_mean(scene, "CYCLES", os.path.join(directory, f"{name}_direct.exr"), samples)
    started = time.perf_counter()
    report = frames.bake_frames(scene, [scene.frame_current])
    bake_seconds = time.perf_counter() - started
    eevee = render_mean(scene, versions.EEVEE, os.path.join(directory, f"{name}_eevee.exr"), samples)
    cycles = render_mean(scene, "CYCLES", os.path.join(directory, f"{name}_cycles.exr"), samples)
    return {"scene": name, "transport": report.get("transport"), "bake_s": bake_seconds, "direct": direct, "eevee": eevee,
            "cycles": cycles, "ratio": cycles / eevee if eevee > 0 else float("nan")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", action="append", help="a sample scene (default: every sample_scenes/*.blend)")
    parser.add_argument("--percentage", type=int, default=25, help="render resolution percentage")
    parser.add_argument("--samples", type=int, default=64, help="render samples of both engines")
    args = parser.parse_args(argv)
    names = args.scene or sorted(p.stem for p in (ROOT / "sample_scenes").glob("*.blend"))
    worst = 0.0
    with tempfile.TemporaryDirectory() as directory:
        for name in names:
            row = measure(name, args.percentage, args.samples, directory)
            line = (f"{name:14s} transport {row['transport']}, bake {row['bake_s']:.1f} s: mean direct only {row['direct']:.5f}, "
                    f"EEVEE {row['eevee']:.5f}, Cycles {row['cycles']:.5f}")
            if max(row["eevee"], row["cycles"]) < DARK:  # a view inside a sealed room: no ratio to take
                print(line + " (both dark: no ratio)", flush=True)
                continue
            worst = max(worst, abs(row["ratio"] - 1.0))
            print(line + f", Cycles / EEVEE {row['ratio']:.4f}", flush=True)
    print(f"largest |Cycles / EEVEE - 1|: {100 * worst:.2f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
