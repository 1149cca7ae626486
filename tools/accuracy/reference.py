"""Ground truth: Cycles renders of a scene's camera with the passes the comparison needs.

Ground truth: with diffuse-only settings and a black world, Cycles' Diffuse Indirect pass is the
indirect irradiance divided by pi with the albedo divided out, so the reference indirect
irradiance is E_ind = pi * DiffInd. `diffuse_bounces` says how many bounces it holds: 1 (camera ->
surface -> surface -> sun: what a one-bounce bake holds, the default) or more (Cycles' diffuse GI
with that many bounces: what a bake of several bounces, and EEVEE's volume probe, compare with;
MULTI_BOUNCE is the count the tools use, stated in every report). Position and Normal give the
shading points the light volume is sampled at; Diffuse Direct and Diffuse Color give the shaded
image a user sees, albedo * (E_direct + E_ind) / pi.

Each reference is two renders of the same sample count with different seeds. Their mean is the
reference and half their difference estimates its Monte Carlo noise per pixel (for two independent
estimates a and b of the same mean, (a - b) / 2 has the variance of (a + b) / 2), so a comparison
can say when an error is below what the reference itself can resolve.

Every sample goes through the pixel centre (a Gaussian pixel filter of width 0.01 px; Cycles'
box filter ignores its width and always spans the whole pixel, checked on 5.0.1): the passes are
then the values at one point per pixel, exactly where Position and Normal say, instead of averages
over a pixel footprint that straddles edges.

References are cached on disk, keyed by a hash of the .blend file's bytes, the render settings and
Blender's version: re-running the sweep never re-renders a reference it already has.
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import tempfile
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Optional

import numpy as np

# Raise this when what a reference holds or how it is rendered changes: old cache files then miss.
REFERENCE_FORMAT = 2  # 2: Gaussian 0.01 px filter (Cycles' box filter is always 1 px wide)

# The diffuse bounces of the multi-bounce reference. Why 16: bounce k carries about rho^(k-1) of the
# first bounce's light, so K bounces leave out rho^K of the series' sum 1 / (1 - rho): at the
# sample scenes' white walls (rho = 0.73) 16 bounces leave out 0.65%, below the reference's own
# noise, where 8 would leave out 8% and Cycles' default of 4 diffuse bounces 28%.
MULTI_BOUNCE = 16

# Render Layers outputs -> the name each array has here.
PASSES = {
    "Diffuse Indirect": "diffuse_indirect",
    "Diffuse Direct": "diffuse_direct",
    "Diffuse Color": "diffuse_color",
    "Position": "position",
    "Normal": "normal",
}


@dataclass
class Reference:
    """What one camera sees, as arrays (height, width, ...) with rows from the top of the image."""

    position: np.ndarray  # world metres
    normal: np.ndarray  # unit shading normal, on the camera's side of the surface
    surface: np.ndarray  # bool: the pixel sees a surface (the black world elsewhere)
    diffuse_indirect: np.ndarray  # Cycles DiffInd, mean of both seeds
    diffuse_direct: np.ndarray
    diffuse_color: np.ndarray
    indirect_noise: np.ndarray  # standard error of diffuse_indirect per pixel, |a - b| / 2
    samples: int  # per render; the reference averages 2 x samples
    render_seconds: float  # both renders
    key: str

    @property
    def indirect_irradiance(self) -> np.ndarray:
        """E_ind in W/m^2 (pi x DiffInd)."""
        return math.pi * self.diffuse_indirect

    @property
    def direct_irradiance(self) -> np.ndarray:
        return math.pi * self.diffuse_direct

    @property
    def indirect_noise_irradiance(self) -> np.ndarray:
        return math.pi * self.indirect_noise

    def compare(self, estimate):
        """metrics.compare of an estimate over this reference's surface pixels: `estimate` is the
        indirect irradiance there (N, 3), or anything with irradiance(points, normals) (a
        LightVolume), read at the pixels' positions and normals."""
        from . import metrics

        m = self.surface
        if not isinstance(estimate, np.ndarray):
            estimate = estimate.irradiance(self.position[m], self.normal[m])
        return metrics.compare(estimate, self.indirect_irradiance[m], self.direct_irradiance[m], self.diffuse_color[m],
                               self.indirect_noise_irradiance[m])

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial.npz")
        np.savez_compressed(partial, **{f.name: np.asarray(getattr(self, f.name)) for f in fields(self)})
        os.replace(partial, path)  # a killed run never leaves a truncated cache entry

    @classmethod
    def load(cls, path: Path) -> "Reference":
        with np.load(path) as data:
            values = {f.name: data[f.name] for f in fields(cls)}
        values["samples"] = int(values["samples"])
        values["render_seconds"] = float(values["render_seconds"])
        values["key"] = str(values["key"])
        return cls(**values)


def machine() -> str:
    """What a tool's run records as the machine its seconds were measured on: "x86_64, 2 cores"."""
    return f"{platform.machine()}, {os.cpu_count()} cores"


def add_reference_arguments(parser, scenes) -> None:
    """The tools' common options: which sample scenes, and the references' size and samples and
    cache folder (the sweep's defaults: 240x180, 2 x 1024 samples, out/accuracy_cache)."""
    root = Path(__file__).resolve().parents[2]
    parser.add_argument("--scenes", default=",".join(scenes))
    parser.add_argument("--width", type=int, default=240)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument("--samples", type=int, default=1024)
    parser.add_argument("--cache", type=Path, default=root / "out" / "accuracy_cache")


def reference_key(blend_path: Path, width: int, height: int, samples: int, diffuse_bounces: int = 1) -> str:
    """Hash of everything the reference depends on (one-bounce keys are those of before bounces
    were a parameter, so their cache entries stay valid)."""
    import bpy

    digest = hashlib.sha256(Path(blend_path).read_bytes())
    bounces = "" if diffuse_bounces == 1 else f"|{diffuse_bounces} diffuse bounces"
    digest.update(f"{REFERENCE_FORMAT}|{width}x{height}|{samples}|{bpy.app.version_string}{bounces}".encode())
    return digest.hexdigest()[:24]


def cached_reference(blend_path: Path, width: int, height: int, samples: int, cache_dir: Path, log=print,
                     diffuse_bounces: int = 1) -> Reference:
    """The reference of `blend_path`'s camera, from the cache where it is there, else rendered
    (the file is opened first unless it is the open one) and stored."""
    import bpy

    key = reference_key(blend_path, width, height, samples, diffuse_bounces)
    bounces = "" if diffuse_bounces == 1 else f"_{diffuse_bounces}b"
    path = Path(cache_dir) / f"{Path(blend_path).stem}_{width}x{height}_{samples}spp{bounces}_{key}.npz"
    if path.exists():
        log(f"reference {path.name}: from the cache")
        return Reference.load(path)
    log(f"reference {path.name}: rendering 2 x {samples} spp at {width}x{height} with Cycles, {diffuse_bounces} diffuse bounce(s)")
    if Path(bpy.data.filepath or "").resolve() != Path(blend_path).resolve():
        bpy.ops.wm.open_mainfile(filepath=str(blend_path))
    reference = render_reference(bpy.context.scene, width, height, samples, key, diffuse_bounces)
    reference.save(path)
    return reference


def render_reference(scene, width: int, height: int, samples: int, key: str = "", diffuse_bounces: int = 1) -> Reference:
    first, seconds_first = render_passes(scene, width, height, samples, seed=1, diffuse_bounces=diffuse_bounces)
    second, seconds_second = render_passes(scene, width, height, samples, seed=2, diffuse_bounces=diffuse_bounces)
    normal = first["normal"]
    # The Normal pass averages the samples: the black world gives zero, a surface unit length, and
    # the few pixels whose samples (within 0.005 px of the centre) straddle a silhouette something
    # between; those mix two surfaces in every pass and are left out of the comparison.
    surface = np.abs(np.linalg.norm(normal, axis=-1) - 1.0) < 1e-3
    return Reference(
        position=first["position"],
        normal=normal,
        surface=surface,
        diffuse_indirect=0.5 * (first["diffuse_indirect"] + second["diffuse_indirect"]),
        diffuse_direct=0.5 * (first["diffuse_direct"] + second["diffuse_direct"]),
        diffuse_color=first["diffuse_color"],
        indirect_noise=0.5 * np.abs(first["diffuse_indirect"] - second["diffuse_indirect"]),
        samples=samples,
        render_seconds=seconds_first + seconds_second,
        key=key,
    )


def configure_cycles(scene, width: int, height: int, samples: int, seed: int, diffuse_bounces: int = 1) -> None:
    """Diffuse-only path tracing on the CPU with `diffuse_bounces` bounces (module docstring), as
    the ground truth (docs/accuracy.md) needs."""
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = samples
    cycles.seed = seed
    cycles.use_animated_seed = False
    cycles.use_adaptive_sampling = False  # a fixed sample count: the noise estimate assumes it
    cycles.use_denoising = False
    cycles.max_bounces = diffuse_bounces
    cycles.diffuse_bounces = diffuse_bounces  # 1: camera -> surface -> surface -> sun, what a one-bounce LPV holds
    cycles.glossy_bounces = 0
    cycles.transmission_bounces = 0
    cycles.volume_bounces = 0
    cycles.transparent_max_bounces = 0
    cycles.caustics_reflective = False
    cycles.caustics_refractive = False
    cycles.sample_clamp_direct = 0.0  # clamping would bias the reference
    cycles.sample_clamp_indirect = 0.0
    cycles.pixel_filter_type = "GAUSSIAN"  # not BOX: see the module docstring
    cycles.filter_width = 0.01  # every sample within 0.005 px of the pixel centre
    scene.render.engine = "CYCLES"
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.use_border = False
    _black_world(scene)


def render_passes(scene, width: int, height: int, samples: int, seed: int, diffuse_bounces: int = 1) -> tuple[dict, float]:
    """One Cycles render; returns {array name: float32 (height, width, 3)} and its seconds."""
    configure_cycles(scene, width, height, samples, seed, diffuse_bounces)
    layer = scene.view_layers[0]
    for option in ("diffuse_indirect", "diffuse_direct", "diffuse_color", "position", "normal"):
        setattr(layer, f"use_pass_{option}", True)
    by_socket, seconds = render_pass_files(scene, layer, PASSES)
    return {PASSES[socket]: pixels for socket, pixels in by_socket.items()}, seconds


VECTOR_SOCKETS = ("Position", "Normal")


def render_pass_files(scene, layer, sockets) -> tuple[dict, float]:
    """Render `scene` (its engine as configured) and return {socket name: float32 (height, width,
    3)} for the Render Layers outputs named in `sockets`, and the render's seconds.

    Blender 5.0 writes only the Combined pass through render.image_settings, even as a multilayer
    EXR, so the passes go to disk through a compositor File Output node (one EXR per pass); the
    scene's own compositor setting is put back afterwards."""
    import bpy
    import OpenEXR

    saved_tree, saved_compositing = scene.compositing_node_group, scene.render.use_compositing
    tree = bpy.data.node_groups.new("LPV Reference Passes", "CompositorNodeTree")
    with tempfile.TemporaryDirectory(prefix="lpv_reference_") as folder:
        try:
            layers = tree.nodes.new("CompositorNodeRLayers")
            layers.scene, layers.layer = scene, layer.name
            output = tree.nodes.new("CompositorNodeOutputFile")
            output.format.media_type = "IMAGE"
            output.format.file_format = "OPEN_EXR"
            output.format.color_depth = "32"
            output.format.color_mode = "RGB"
            output.directory = folder + os.sep
            output.file_name = "pass_"
            for socket_name in sockets:
                output.file_output_items.new("VECTOR" if socket_name in VECTOR_SOCKETS else "RGBA", socket_name)
                tree.links.new(layers.outputs[socket_name], output.inputs[socket_name])
            scene.compositing_node_group = tree
            scene.render.use_compositing = True
            started = time.perf_counter()
            bpy.ops.render.render(write_still=False)
            seconds = time.perf_counter() - started
            arrays = {}
            for socket_name in sockets:
                with OpenEXR.File(os.path.join(folder, f"pass_{socket_name}.exr"), separate_channels=True) as exr:
                    channels = exr.channels()
                    keys = ("X", "Y", "Z") if "X" in channels else ("R", "G", "B")
                    arrays[socket_name] = np.stack([np.asarray(channels[k].pixels, dtype=np.float32) for k in keys], axis=-1)
        finally:
            scene.compositing_node_group, scene.render.use_compositing = saved_tree, saved_compositing
            bpy.data.node_groups.remove(tree)
    # OpenEXR's first row is the top of the image, as everywhere in this package.
    return arrays, seconds


def _black_world(scene) -> None:
    """A trap: a new world's background is 0.05 grey and lights the scene."""
    import bpy

    if scene.world is None:
        scene.world = bpy.data.worlds.new("LPV Reference World")
    world = scene.world
    world.color = (0.0, 0.0, 0.0)
    tree: Optional[object] = getattr(world, "node_tree", None)
    if tree is not None:
        for node in tree.nodes:
            if node.type == "BACKGROUND":
                node.inputs["Strength"].default_value = 0.0
