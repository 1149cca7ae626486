"""The main job: bake every sample scene headless and render it before and after the bake.

    .venv/bin/python -m tools.main_job [--scene NAME] [--renderer eevee|cycles|raycast]
                                       [--backend auto|gpu|cpu] [--output out/]

(from the repository root; `bash tools/main_job.sh` sets up first and runs it there)

With the default renderer (eevee; cycles likewise) each sample_scenes/<scene>.blend is opened in
Blender (the bpy module), the add-on is registered, "Bake LPV" runs exactly as the button would
(bounds = the scene's "LPV Bounds" empty), and Blender renders the camera before the bake and
after it. Cycles renders with no light bounces of its own, so the LPV is its only indirect light.
The raycast renderer skips Blender: it bakes sample_scenes/procedural.py with the engine and
renders with the numpy ray caster (tools/raycast.py), adding an indirect-only image.

For each scene it writes, into the output folder:
    <scene>_before.png    direct sun only
    <scene>_after.png     direct sun + the light volume's indirect light, same exposure as before
    <scene>_indirect.png  (raycast only) the indirect irradiance in false colour, W/m^2
    <scene>.npz           the baked LightVolume (LightVolume.load reads it back)
    <scene>_lpv/          (eevee, cycles) the baked EXR and VDB files the renders read
and prints one line per scene: renderer, backend, seconds per bake stage, flux injected.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from addon.engine import Settings, bake
from addon.engine.settings import BACKENDS, PRESETS
from sample_scenes.procedural import SCENES, SampleScene, load
from tools import raycast

REPO_ROOT = Path(__file__).resolve().parents[1]  # for sample_scenes/ and out/

# The "Final" quality preset: the lowest error against Cycles measured on these scenes (docs/accuracy.md).
FINAL = PRESETS["final"]


def bake_settings(bounds, backend: str) -> Settings:
    return Settings(**FINAL, bounds=bounds, backend=backend)


def stage_summary(stats: dict) -> str:
    stage_seconds = " ".join(f"{stage}={seconds:.2f}s" for stage, seconds in stats["seconds"].items() if stage != "total")
    if stats.get("transport") == "rays":
        what = f"probes={stats['probes']} rays={stats['rays']} shadow_rays={stats['shadow_rays']}"
    else:
        what = "flux_injected_rgb=(" + " ".join(f"{watts:.3f}" for watts in stats["flux"]["injected"]) + ") W"
    if "volume" in stats.get("reused", []):  # the stage cache had this very bake: nothing was computed
        return f"backend={stats['backend']} bake=reused from the stage cache ({stats['seconds']['total']:.2f}s) {what}"
    return f"backend={stats['backend']} {stage_seconds} bake={stats['seconds']['total']:.2f}s {what}"


def run_scene_raycast(sample: SampleScene, backend: str, output: Path) -> str:
    """Bake procedural.py's geometry with the engine and render it with the numpy ray caster."""
    volume = bake(sample.scene, bake_settings(sample.bounds, backend))
    volume.save(output / f"{sample.name}.npz")

    render_start = time.perf_counter()
    hits = raycast.trace_camera(sample.scene, sample.camera)
    direct = raycast.direct_irradiance(sample.scene, hits)
    indirect = np.zeros_like(direct)
    indirect[hits.hit] = volume.irradiance(hits.position[hits.hit], hits.normal[hits.hit])
    before = raycast.shade(hits.albedo, direct)
    after = raycast.shade(hits.albedo, direct, indirect)
    # One exposure for both images, so that the difference between them is the bounce light.
    exposure = raycast.exposure_for(after, hits.hit)
    raycast.write_png(output / f"{sample.name}_before.png", raycast.tone_map(before, exposure))
    raycast.write_png(output / f"{sample.name}_after.png", raycast.tone_map(after, exposure))
    raycast.write_false_colour_png(
        output / f"{sample.name}_indirect.png",
        raycast.luminance(indirect),
        hits.hit,
        label="indirect irradiance (W/m², luminance)",
        title=f"{sample.name}: light volume only",
    )
    render_seconds = time.perf_counter() - render_start
    mean_direct = raycast.luminance(direct[hits.hit]).mean() if hits.hit.any() else 0.0
    mean_indirect = raycast.luminance(indirect[hits.hit]).mean() if hits.hit.any() else 0.0
    ratio = mean_indirect / mean_direct if mean_direct > 0.0 else float("nan")
    return f"{sample.name}: renderer=raycast {stage_summary(volume.stats)} indirect/direct={ratio:.3f} render={render_seconds:.2f}s"


def run_scene_blender(name: str, renderer: str, backend: str, output: Path) -> str:
    """Open the sample .blend, bake it with the add-on's operator, render before and after."""
    import bpy  # only this path needs Blender

    import addon
    from addon.blender import pipeline, versions

    bpy.ops.wm.open_mainfile(filepath=str(REPO_ROOT / "sample_scenes" / f"{name}.blend"))
    addon.register()
    try:
        scene = bpy.context.scene
        lpv = scene.lpv
        # The Final preset, as the panel's button sets it; the engine-only bake above bakes the same.
        bpy.ops.lpv.apply_preset(preset="final")
        lpv.backend = backend
        lpv.bounds_mode, lpv.bounds_object = "OBJECT", bpy.data.objects["LPV Bounds"]
        lpv.output_dir = str(output / f"{name}_lpv") + os.sep
        scene.render.engine = "CYCLES" if renderer == "cycles" else versions.EEVEE
        if renderer == "cycles":
            scene.cycles.max_bounces = 0  # the LPV is the only indirect light
            scene.cycles.samples = 32
        scene.render.image_settings.file_format = "PNG"
        seconds = {}
        for label in ("before", "after"):
            if label == "after":
                volume = pipeline.bake_scene(scene, bpy.context.evaluated_depsgraph_get())
                volume.save(output / f"{name}.npz")
            scene.render.filepath = str(output / f"{name}_{label}.png")
            start = time.perf_counter()
            bpy.ops.render.render(write_still=True)
            seconds[label] = time.perf_counter() - start
    finally:
        addon.unregister()
    return (
        f"{name}: renderer={renderer} {stage_summary(volume.stats)} "
        f"render_before={seconds['before']:.1f}s render_after={seconds['after']:.1f}s"
    )


# Said once, before Blender says it: EEVEE without a display asks EGL for configurations until one
# fits, and Blender prints each refusal on stderr; the render that follows is unaffected.
EGL_NOTE = ("note: Blender may print 'EGL Error (0x3009): EGL_BAD_MATCH' a few times while EEVEE looks for an "
            "OpenGL configuration without a display; it is harmless, the renders follow")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=sorted(SCENES), help="bake only this scene (default: all)")
    parser.add_argument("--renderer", choices=("eevee", "cycles", "raycast"), default="eevee")
    parser.add_argument("--backend", choices=BACKENDS, default="auto")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "out")
    args = parser.parse_args(argv)
    names = [args.scene] if args.scene else list(SCENES)
    start = time.perf_counter()
    current = None
    try:
        args.output.mkdir(parents=True, exist_ok=True)
        if args.renderer == "eevee":
            print(EGL_NOTE, flush=True)
        for current in names:
            if args.renderer == "raycast":
                line = run_scene_raycast(load(current), args.backend, args.output)
            else:
                line = run_scene_blender(current, args.renderer, args.backend, args.output)
            print(line, flush=True)
    except Exception as exc:  # the job's contract: one line, non-zero exit status
        where = f" ({current})" if current else ""
        message = " ".join(str(exc).split())  # keep it to one line
        print(f"main_job failed{where}: {type(exc).__name__}: {message}", file=sys.stderr)
        return 1
    print(f"wrote {len(names)} scene(s) to {args.output} in {time.perf_counter() - start:.1f}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
