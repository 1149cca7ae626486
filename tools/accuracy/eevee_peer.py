"""EEVEE's volume light probe (irradiance volume) as a peer of the LPV bake.

`eevee_probe_indirect` opens a sample scene, covers its "LPV Bounds" box with one EEVEE Volume
light probe, bakes it, and renders EEVEE's Diffuse Light pass with the lamps' direct diffuse light
switched off, so what is left at each pixel is the indirect diffuse light the probe gives. It
returns that as irradiance in W/m^2 (the units of `reference.Reference.indirect_irradiance`),
with the bake and render times.

What EEVEE's pass holds (checked on bpy 5.0.1): the Render Layers output is called
"Diffuse Direct" (the UI says "Diffuse Light"); in EEVEE it is direct plus indirect diffuse light,
with the albedo divided out, scaled like Cycles' passes: a surface receiving irradiance E reads
E / pi (a sun of strength 3 on a floor at cos 0.732 reads 0.699 = 3 * 0.732 / pi). With every
lamp's diffuse factor set to 0 after the bake and ray tracing off, only the baked probe (and the
world sphere probe, black here) is left in it, so E_ind = pi * pass.

Limits a reader must keep in mind (tools.accuracy.bounces compares it with Cycles' multi-bounce
reference only: it has no one-bounce setting):

- The bake propagates light between surfels over its samples, so the probe holds several diffuse
  bounces, not one; EEVEE has no one-bounce setting (its "capture indirect" switch gates the
  lamps' light altogether). Measured on cornell_open at 48x36 with an 8^3 probe: mean indirect
  irradiance 1.35-1.41 x Cycles with diffuse_bounces = 1, 0.86-0.90 x Cycles with 8 bounces.
- The probe stores L1 spherical harmonics at N samples per axis. Its box is the LPV box grown so
  that the outermost samples lie on the LPV box faces (see `_add_volume_probe`: EEVEE leaves
  surfaces on or near its own box faces to the world), so its sample spacing is box / (N - 1),
  not the box / N of an LPV with N cells. Surfaces are lit by interpolating the samples with
  EEVEE's visibility and validity heuristics (light leaks and darkening near walls).
- EEVEE stores render passes as half floats: about 3 significant digits per pixel.
- Pixels line up with Cycles' (same camera, no offset or flip: checked on the albedo passes), but
  on silhouettes that pass through pixel centres EEVEE's pixel is all hit or all miss where
  Cycles' samples are split; compare on pixels whose albedo agrees.
- The times include shader compilation, which dominates on a software GL (Mesa llvmpipe).
- The function replaces the open Blender file (wm.open_mainfile) and leaves the modified scene
  open; callers that need their own file must reopen it.
"""

from __future__ import annotations

import math
import time

import numpy as np

# The Render Layers output EEVEE fills with its "Diffuse Light" pass.
DIFFUSE_LIGHT_SOCKET = "Diffuse Direct"
COLOR_SOCKET = "Diffuse Color"

RENDER_SAMPLES = 16


def eevee_probe_indirect(
    blend_path: str,
    width: int,
    height: int,
    resolution: tuple[int, int, int] = (8, 8, 8),
    bounds_object: str = "LPV Bounds",
) -> dict:
    """Bake an EEVEE volume probe over `bounds_object`'s box and render its indirect irradiance.

    Returns {"irradiance": float32 (height, width, 3), W/m^2, rows from the top of the image,
    "bake_seconds", "render_seconds", "resolution", "notes", "diffuse_color" (EEVEE's albedo
    pass, for alignment checks)}. Pixel (i, j) is the same pixel as in a Cycles reference of the
    same camera and size. Raises RuntimeError (one line) where the probe cannot be baked in this
    process."""
    import bpy

    resolution = tuple(int(n) for n in resolution)
    if len(resolution) != 3 or min(resolution) < 1:
        raise ValueError(f"probe resolution must be three positive counts, got {resolution}")

    bpy.ops.wm.open_mainfile(filepath=str(blend_path))
    scene = bpy.context.scene  # open_mainfile invalidated every earlier reference
    view_layer = bpy.context.view_layer
    bounds = scene.objects.get(bounds_object)
    if bounds is None:
        raise ValueError(f"{blend_path} has no object named {bounds_object!r}")

    _configure_eevee(scene, width, height)
    probe = _add_volume_probe(scene, view_layer, bounds, resolution)
    bake_seconds = _bake(probe, view_layer)

    # The bake has stored the lamps' bounced light in the probe; taking the lamps' diffuse
    # contribution away now leaves only that in the Diffuse Light pass. (A render of the same
    # scene without a bake reads exactly 0 with this setting, so nothing else adds to the pass.)
    for light in bpy.data.lights:
        light.diffuse_factor = 0.0

    passes, render_seconds = _render_passes(scene, view_layer)
    irradiance = (math.pi * passes[DIFFUSE_LIGHT_SOCKET]).astype(np.float32)

    notes = [
        "EEVEE Diffuse Light pass (Render Layers 'Diffuse Direct'): direct + indirect diffuse light"
        " with albedo divided out, E/pi; lamps' diffuse_factor set to 0 after the bake and ray"
        " tracing off, so it holds only the baked volume probe; irradiance = pi * pass.",
        "The probe bake propagates several diffuse bounces (no one-bounce option), so it is not"
        " limited to the single bounce of the Cycles reference.",
        f"Probe: {resolution[0]}x{resolution[1]}x{resolution[2]} L1 samples, the outermost on the"
        f" faces of {bounds_object!r} (probe box grown by (N+1)/(N-1): EEVEE gives surfaces on its"
        f" own box faces the world's light only), bake_samples {probe.data.bake_samples},"
        f" surfel_density {probe.data.surfel_density}, clamps off.",
        f"EEVEE render: {RENDER_SAMPLES} TAA samples, filter 0.01 px, ray tracing off;"
        " passes are half floats (about 3 digits).",
        "Times include shader compilation (large on a software GL).",
    ]
    if not np.any(irradiance > 0.0):
        notes.append("WARNING: the irradiance is zero everywhere; the bake may have stored nothing.")
    return {
        "irradiance": irradiance,
        "bake_seconds": bake_seconds,
        "render_seconds": render_seconds,
        "resolution": resolution,
        "notes": " ".join(notes),
        # Albedo as EEVEE sees it: compare with Cycles' Diffuse Color to check pixel alignment.
        "diffuse_color": passes[COLOR_SOCKET],
    }


def _configure_eevee(scene, width: int, height: int) -> None:
    from tools.accuracy.reference import _black_world

    render = scene.render
    from addon.blender import versions  # the engine id differs before Blender 5.0

    render.engine = versions.EEVEE
    render.resolution_x, render.resolution_y = width, height
    render.resolution_percentage = 100
    render.use_border = False
    # A tiny filter puts every TAA sample at the pixel centre, as the Cycles reference does.
    render.filter_size = 0.01
    eevee = scene.eevee
    eevee.taa_render_samples = RENDER_SAMPLES
    # Without ray tracing (and so without fast GI) EEVEE's indirect diffuse comes from probes only.
    eevee.use_raytracing = False
    eevee.clamp_surface_indirect = 0.0  # 0 = no clamp; the default 10 would bias bright bounces
    eevee.clamp_surface_direct = 0.0
    _black_world(scene)  # the reference's world: nothing but the lamps lights the scene


def _add_volume_probe(scene, view_layer, bounds, resolution):
    """A Volume light probe whose outermost samples lie on the faces of `bounds`' box.

    A volume probe's object matrix maps its local cube [-1, 1]^3 to the world, and EEVEE puts the
    N samples of an axis at local (i + 1) / (N + 1) * 2 - 1, one spacing inside each face. A
    shading point uses the probe only where it is more than 0.5 + (random up to 0.75) spacings
    from the faces (measured from the padding voxels, which sit on the faces); nearer, it falls
    through to the world, black here. A probe box equal to the LPV box would therefore leave the
    walls of a room, which lie on that box, unlit (measured: most wall pixels read 0). So the
    probe box is the LPV box grown by (N + 1) / (N - 1) per axis: its outer samples then sit on
    the LPV box faces and every surface inside that box is at least one spacing from the probe's
    faces, as EEVEE's manual placement advice has it. An axis with one sample keeps the LPV box.

    An empty's display cube is [-size, size]^3 in its local space, so the LPV box is its world
    matrix scaled by its display size."""
    import bpy
    from mathutils import Matrix

    data = bpy.data.lightprobes.new("EEVEE Peer Probe", "VOLUME")
    data.resolution_x, data.resolution_y, data.resolution_z = resolution
    data.clamp_direct = 0.0  # 0 = no clamp: the comparison wants the unclamped bounce
    data.clamp_indirect = 0.0
    probe = bpy.data.objects.new("EEVEE Peer Probe", data)
    scene.collection.objects.link(probe)
    half_size = bounds.empty_display_size if bounds.type == "EMPTY" else 1.0
    growth = [(n + 1) / (n - 1) if n > 1 else 1.0 for n in resolution]
    probe.matrix_world = bounds.matrix_world @ Matrix.Scale(half_size, 4) @ Matrix.Diagonal((*growth, 1.0))
    view_layer.update()
    return probe


def _bake(probe, view_layer) -> float:
    """Bake the probe in this process and return the seconds it took.

    Called from Python the operator runs its exec path, which bakes to the end before returning
    (no modal job), and it works in background mode through EEVEE's own GPU context (EGL)."""
    import bpy

    for obj in view_layer.objects:
        obj.select_set(False)
    probe.select_set(True)
    view_layer.objects.active = probe
    if not bpy.ops.object.lightprobe_cache_bake.poll():
        raise RuntimeError("EEVEE volume probe bake unavailable: lightprobe_cache_bake's poll fails here")
    started = time.perf_counter()
    try:
        result = bpy.ops.object.lightprobe_cache_bake(subset="ACTIVE")
    except RuntimeError as exc:
        message = " ".join(str(exc).split())
        raise RuntimeError(f"EEVEE volume probe bake failed headless: {message}") from None
    seconds = time.perf_counter() - started
    if "FINISHED" not in result:
        raise RuntimeError(f"EEVEE volume probe bake did not finish headless (operator returned {sorted(result)})")
    return seconds


def _render_passes(scene, view_layer) -> tuple[dict, float]:
    """One EEVEE render; returns {socket name: float32 (height, width, 3)} and its seconds
    (through the same File Output node as the Cycles reference)."""
    from tools.accuracy.reference import render_pass_files

    view_layer.use_pass_diffuse_direct = True  # EEVEE's "Diffuse Light"
    view_layer.use_pass_diffuse_color = True  # written for pixel-alignment checks against Cycles
    return render_pass_files(scene, view_layer, (DIFFUSE_LIGHT_SOCKET, COLOR_SOCKET))


def measure_in_subprocess(blend, width: int, height: int, timeout: float = 1800.0):
    """eevee_probe_indirect in a process of its own (main, below): its result dict (irradiance,
    bake_seconds, render_seconds, resolution, notes), or a one-line string saying why it could
    not be measured."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import numpy as np

    root = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory(prefix="lpv_eevee_") as folder:
        out = Path(folder) / "eevee.npz"
        done = subprocess.run([sys.executable, "-m", "tools.accuracy.eevee_peer", str(blend), str(width), str(height), str(out)],
                              cwd=root, capture_output=True, text=True, timeout=timeout)
        if done.returncode != 0 or not out.exists():
            return (done.stderr.strip().splitlines() or [f"exit status {done.returncode}"])[-1]
        with np.load(out) as data:
            return {k: data[k] for k in data.files}


def main(argv=None) -> int:
    """`python -m tools.accuracy.eevee_peer BLEND WIDTH HEIGHT OUT.npz`: the peer in a process of
    its own. The tools run it so (measure_in_subprocess): a segfault seen after EEVEE's probe
    bake in the calling process (bpy 5.0.1, llvmpipe, the engine's own EGL context beside
    EEVEE's) then costs one row, not the run."""
    import sys

    import numpy as np

    blend, width, height, out = (argv if argv is not None else sys.argv[1:])
    result = eevee_probe_indirect(blend, int(width), int(height))
    np.savez(out, irradiance=result["irradiance"], bake_seconds=result["bake_seconds"],
             render_seconds=result["render_seconds"], resolution=np.array(result["resolution"]), notes=result["notes"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
