"""Transport 'rays' on the GPU: the gather (probes.py's maths) in shaders/gather_probes.comp over
the BVH of bvh.py, and a LightVolume level's own lookup (lookup.volume_irradiance_cpu) in
shaders/lookup_probes.comp.

Both backends trace the same rays: the probe centres, their direction sets and the SH basis
weighted by 4 pi / R are computed here in float64 exactly as probes.gather_cpu computes them and
uploaded as float32; the shader adds float32 rounding in the ray-triangle tests, the shading and
the sum over the R rays. The triangle test is Embree's (bvh.glsl), so the two backends decide a
ray alike except where rounding differs: on an edge between two triangles (either may be hit; the
same light unless their albedos differ) or a ray grazing a surface.

The probes are dispatched in slices (progress after each, should_cancel polled between them),
sized so that a slice takes about SLICE_SECONDS: a first slice of FIRST_SLICE_RAYS rays measures
the speed. That keeps both a real GPU (which wants many probes per dispatch) and Mesa's llvmpipe
(which runs the shader on the CPU) responsive, and no dispatch runs long enough for a desktop
driver's watchdog.

Buffers (std430):
  0, 1  the BVH's nodes and triangles (bvh.py)
  2     albedo (T, 3) float32, original triangle order
  3     suns (2 vec4 each: towards the sun, irradiance), then the direction sets (3 vec4 per
        direction: direction xyz and basis 0, basis 1-4, basis 5-8)
  4     probes: ivec4 (centre xyz as float bits, direction set)
  5     result: 32 words per probe (27 SH floats, shadow rays, rays traced again)
  6, 7  a further bounce's previous volume (probe_lookup.glsl): radiance SH9; planes and mask
  8     with record_rays (tests): 2 ivec4 per ray, what it hit
  9     a further bounce's lattice (surface_light.py): the previous bounce's light per triangle
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from typing import Callable, Optional

import numpy as np

from . import bvh as bvh_module
from . import lookup, sh, surface_light, visibility
from .grid import Grid
from .probes import DEFAULT_RAYS, DIRECTION_SETS, GatherResult, direction_sets, on_surface_distance, set_of, sun_terms
from .scene import SceneData
from .surface_light import SurfaceLight

GATHER_GROUP = 64  # local_size_x of gather_probes.comp (one probe per invocation)
LOOKUP_GROUP = 64  # local_size_x of lookup_probes.comp and trace_rays.comp
MAX_GROUPS = 65535  # work groups per dispatch dimension
SLICE_SECONDS = 0.25
FIRST_SLICE_RAYS = 1 << 15
MAX_PLANES = 16  # planes per dual cell the lookup shader is compiled for at most


class GpuLimitExceeded(RuntimeError):
    """A buffer would exceed the context's GL_MAX_SHADER_STORAGE_BLOCK_SIZE (the caller may fall
    back to the CPU)."""


_bvh_lock = threading.Lock()
_bvh_cache: dict = {}  # id(triangles) -> (weak reference to the array, Bvh): the last scene's


def scene_bvh(triangles: np.ndarray) -> bvh_module.Bvh:
    """The BVH of a triangle array, built once for as long as that array lives (a bake gathers
    several bounces over one scene). Like SceneData.bounds, it assumes the array is not changed
    in place."""
    key = id(triangles)
    with _bvh_lock:
        entry = _bvh_cache.get(key)
        if entry is not None and entry[0]() is triangles:
            return entry[1]
    built = bvh_module.build(triangles)
    with _bvh_lock:
        _bvh_cache.clear()
        try:
            ref = weakref.ref(triangles, lambda _r, k=key: _bvh_cache.pop(k, None))
        except TypeError:  # not weakly referenceable: do not cache
            return built
        _bvh_cache[key] = (ref, built)
    return built


def _set(prog, name: str, value) -> None:
    """Set a uniform the program uses (the compiler drops unused ones)."""
    try:
        member = prog[name]
    except KeyError:
        return
    member.value = value


def _max_block(gpu) -> int:
    value = gpu.ctx.info.get("GL_MAX_SHADER_STORAGE_BLOCK_SIZE", 1 << 27)
    return int(value[0] if isinstance(value, (tuple, list)) else value)


def _buffer(gpu, data: np.ndarray, what: str):
    """A storage buffer holding `data` (at least 16 bytes), within the context's block size."""
    raw = np.ascontiguousarray(data).tobytes()
    if len(raw) > _max_block(gpu):
        raise GpuLimitExceeded(f"{what}: {len(raw)} bytes exceed this GPU's largest storage buffer ({_max_block(gpu)} bytes)")
    if len(raw) < 16:
        raw = raw + bytes(16 - len(raw))
    return gpu.ctx.buffer(raw)


def _empty_buffer(gpu, nbytes: int, what: str):
    if nbytes > _max_block(gpu):
        raise GpuLimitExceeded(f"{what}: {nbytes} bytes exceed this GPU's largest storage buffer ({_max_block(gpu)} bytes)")
    return gpu.ctx.buffer(reserve=max(int(nbytes), 16))


LATTICE_BINDING = 9  # gather_probes.comp's Lattice buffer


def _lattice_buffer(gpu, light: SurfaceLight):
    """A SurfaceLight as gather_probes.comp's Lattice buffer: (first vertex, m) per triangle as
    int32, then the front and the back irradiance (V, 3) float32 as their bits."""
    limit = gpu.ctx.info.get("GL_MAX_SHADER_STORAGE_BUFFER_BINDINGS", 0)
    if limit and limit <= LATTICE_BINDING:
        raise GpuLimitExceeded(f"the lattice needs storage buffer binding {LATTICE_BINDING}; this GPU has {limit} bindings")
    if light.vertices >= 2**31 // 3 or len(light.first) >= 2**30:
        raise GpuLimitExceeded("the lattice is too large for 32-bit indices")
    triangles = np.stack([light.first, light.subdivisions], axis=1).astype(np.int32).reshape(-1)
    words = np.concatenate([triangles.view(np.uint32), np.ascontiguousarray(light.front, np.float32).reshape(-1).view(np.uint32),
                            np.ascontiguousarray(light.back, np.float32).reshape(-1).view(np.uint32)])
    return _buffer(gpu, words, "the previous bounce's lattice")


def lookup_basis() -> tuple:
    """The constants of sh.irradiance_basis: basis = these * [1, y, z, x, xy, yz, 3z^2-1, xz, x^2-y^2]."""
    y = [sh.Y00, sh.Y1, sh.Y1, sh.Y1, sh.Y2_XY, sh.Y2_XY, sh.Y2_ZZ, sh.Y2_XY, sh.Y2_XX_YY]
    return tuple(float(a * b) for a, b in zip(y, sh.IRRADIANCE_SH9))


class _LevelBuffers:
    """A LightVolume level as probe_lookup.glsl reads it: defines, uniforms and buffers 6, 7."""

    def __init__(self, gpu, level) -> None:
        grid: Grid = level.grid
        self.grid = grid
        if level.lookup == "visible":
            radiance = level.radiance_sh
            mask = level.probe_mask if level.probe_mask is not None else np.ones(grid.shape_zyx, dtype=bool)
            planes = level.planes
            k = 0 if planes is None else int(planes.shape[0])
            if k > MAX_PLANES:
                raise GpuLimitExceeded(f"{k} planes per dual cell; the lookup shader takes at most {MAX_PLANES}")
            plane_words = (np.zeros(0, np.float32) if planes is None else np.ascontiguousarray(planes, np.float32).reshape(-1)).view(np.uint32)
            visibility = getattr(level, "plane_visibility", None) if k > 0 else None
            visibility_words = (np.zeros(0, np.float32) if visibility is None
                                else np.ascontiguousarray(visibility, np.float32).reshape(-1)).view(np.uint32)
            anchors = getattr(level, "anchors", None) if visibility is not None else None
            anchor_words = (np.zeros(0, np.float32) if anchors is None
                            else np.ascontiguousarray(anchors, np.float32).reshape(-1)).view(np.uint32)
            bits = np.packbits(np.asarray(mask, dtype=bool).reshape(-1), bitorder="little")
            bits = np.concatenate([bits, np.zeros((-len(bits)) % 4, np.uint8)]).view(np.uint32)
            self.defines = (("LOOKUP_VISIBLE", f"LOOKUP_PLANES {k}") + (("LOOKUP_PLANE_VISIBILITY",) if visibility is not None else ())
                            + (("LOOKUP_ANCHORS",) if anchors is not None else ()))
            self.visibility_offset = len(plane_words)
            self.anchor_offset = len(plane_words) + len(visibility_words)
            self.mask_offset = self.anchor_offset + len(anchor_words)
            self.surfaces = _buffer(gpu, np.concatenate([plane_words, visibility_words, anchor_words, bits]), "the probe mask and planes")
        else:
            radiance = level.radiance_sh if level.intensity_sh is None else lookup.intensity_to_radiance(level.intensity_sh, grid)
            self.defines = ()
            self.mask_offset = self.visibility_offset = self.anchor_offset = 0
            self.surfaces = None
        try:
            self.radiance = _buffer(gpu, np.asarray(radiance, np.float32).reshape(-1), "the light volume's radiance")
        except BaseException:
            if self.surfaces is not None:
                self.surfaces.release()
            raise

    def bind(self, prog) -> None:
        _set(prog, "lookup_dims", tuple(int(v) for v in self.grid.dims))
        _set(prog, "lookup_origin", tuple(float(v) for v in self.grid.origin))
        _set(prog, "lookup_cell", float(self.grid.cell_size))
        _set(prog, "lookup_basis", lookup_basis())
        _set(prog, "lookup_mask_offset", int(self.mask_offset))
        _set(prog, "lookup_visibility_offset", int(self.visibility_offset))
        _set(prog, "lookup_tolerance", float(lookup.TOLERANCE))
        _set(prog, "lookup_fallback", float(lookup.FALLBACK))
        _set(prog, "lookup_outside_fade", float(lookup.OUTSIDE_FADE_CELLS))
        _set(prog, "lookup_alignment", float(lookup.ON_PIECE_ALIGNMENT))
        _set(prog, "lookup_piece_facing", tuple(float(v) for v in lookup.ON_PIECE_FACING))
        _set(prog, "lookup_anchor_offset", int(self.anchor_offset))
        _set(prog, "lookup_anchor_ramp", float(lookup.ANCHOR_RAMP))
        _set(prog, "lookup_parallel_left_out", float(lookup.PARALLEL_LEFT_OUT))
        _set(prog, "lookup_closed_step", float(visibility.CLOSED_SIDE_STEP))
        self.radiance.bind_to_storage_buffer(6)
        if self.surfaces is not None:
            self.surfaces.bind_to_storage_buffer(7)

    def release(self) -> None:
        self.radiance.release()
        if self.surfaces is not None:
            self.surfaces.release()


def volume_irradiance_gpu(gpu, level, points, normals, double: bool = True) -> np.ndarray:
    """Irradiance (N, 3) float32 of one LightVolume level with its own lookup, as
    lookup.volume_irradiance_cpu ('offset' reads the radiance SH9, the intensity's where the
    level has intensity: the same light). double: the points, normals and the lookup's geometry
    in double precision, as on the CPU (probe_lookup.glsl LOOKUP_DOUBLE: a few dozen double
    operations per point, cheap here; the gather's further bounce, one lookup per ray on float32
    hit points, reads in float32)."""
    p, n = lookup._check_points(points, normals)
    count = len(p)
    if count == 0:
        return np.zeros((0, 3), dtype=np.float32)
    data = np.zeros((count, 8), dtype=np.float64 if double else np.float32)
    data[:, 0:3] = p
    data[:, 4:7] = n
    buffers = _LevelBuffers(gpu, level)
    inputs = _buffer(gpu, data, "the shading points")
    result = _empty_buffer(gpu, 16 * count, "the irradiance")
    try:
        prog = gpu.compute("lookup_probes.comp", buffers.defines + (("LOOKUP_DOUBLE",) if double else ()))
        buffers.bind(prog)
        prog["point_count"].value = count
        inputs.bind_to_storage_buffer(0)
        result.bind_to_storage_buffer(1)
        groups = -(-count // LOOKUP_GROUP)
        for first in range(0, groups, MAX_GROUPS):  # work-group counts are limited to 65535
            _set(prog, "first_group", first)
            prog.run(min(MAX_GROUPS, groups - first))
        return np.frombuffer(result.read(), dtype=np.float32).reshape(count, 4)[:, :3].copy()
    finally:
        buffers.release()
        inputs.release()
        result.release()


class _SceneBuffers:
    def __init__(self, gpu, triangles: np.ndarray) -> None:
        tree = scene_bvh(triangles)
        self.bvh = tree
        self.nodes = _buffer(gpu, tree.nodes, "the BVH's nodes")
        try:
            self.triangles = _buffer(gpu, tree.triangles, "the BVH's triangles")
        except BaseException:
            self.nodes.release()
            raise

    def bind(self) -> None:
        self.nodes.bind_to_storage_buffer(0)
        self.triangles.bind_to_storage_buffer(1)

    def release(self) -> None:
        self.nodes.release()
        self.triangles.release()


def trace_gpu(gpu, triangles: np.ndarray, origins: np.ndarray, directions: np.ndarray, any_hit: bool = False):
    """Rays (N, 3) against triangles (T, 3, 3) through the BVH (tests, diagnostics): (original
    triangle index int32 (-1: none), distance float32 (inf: none)); with any_hit the index is 0
    for a blocked ray and the distance 0."""
    o = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
    count = len(o)
    if count == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.float32)
    data = np.zeros((count, 2, 4), dtype=np.float32)
    data[:, 0, :3] = o
    data[:, 1, :3] = d
    scene = _SceneBuffers(gpu, np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3))
    rays = _buffer(gpu, data, "the rays")
    result = _empty_buffer(gpu, 8 * count, "the hits")
    try:
        prog = gpu.compute("trace_rays.comp", ("ANY_HIT",) if any_hit else ())
        scene.bind()
        rays.bind_to_storage_buffer(2)
        result.bind_to_storage_buffer(3)
        prog["ray_count"].value = count
        groups = -(-count // LOOKUP_GROUP)
        for first in range(0, groups, MAX_GROUPS):
            _set(prog, "first_group", first)
            prog.run(min(MAX_GROUPS, groups - first))
        out = np.frombuffer(result.read(), dtype=np.int32).reshape(count, 2)
        return out[:, 0].copy(), out[:, 1].copy().view(np.float32)
    finally:
        scene.release()
        rays.release()
        result.release()


def gather_gpu(gpu, scene: SceneData, grid: Grid, probe_mask: np.ndarray, rays: int = DEFAULT_RAYS,
               progress: Optional[Callable[[float], None]] = None, should_cancel: Optional[Callable[[], bool]] = None,
               previous=None, *, record_rays: bool = False):
    """probes.gather_cpu on the GPU: the same GatherResult (None when cancelled). With
    record_rays (tests) returns (result, record): per probe (in flat cell order) and ray the
    original triangle hit (-1), its distance, whether it was traced again, the suns it saw (bits)
    and its radiance (P, R, 3)."""
    nx, ny, nz = grid.dims
    rays = int(rays)
    cells = np.flatnonzero(np.asarray(probe_mask).reshape(-1))
    h = grid.cell_size
    lo, hi = scene.bounds()  # raises for a scene without triangles, as the CPU gather does
    scale = float(np.max(np.abs(np.concatenate([lo, hi])))) + 1e-30
    count = len(cells)
    radiance_sh = np.zeros((3, 9, nz * ny * nx), dtype=np.float32)
    if count == 0 or rays <= 0:
        empty = GatherResult(radiance_sh.reshape(3, 9, nz, ny, nx), np.asarray(probe_mask).copy(), count, count * max(rays, 0), 0, 0)
        if record_rays:
            return empty, {"primitive": np.full((count, max(rays, 0)), -1, np.int32)}
        return empty

    # What probes.gather_cpu computes in float64, uploaded as float32.
    sets = direction_sets(rays)
    basis = sh.eval_band2(sets.reshape(-1, 3).astype(np.float64)).reshape(DIRECTION_SETS, rays, 9) * (4.0 * math.pi / rays)
    towards, sun_irradiance = sun_terms(scene)
    if previous is not None:
        towards, sun_irradiance = towards[:0], sun_irradiance[:0]  # no shadow rays: the previous volume's light
    suns = np.zeros((len(towards), 2, 4), dtype=np.float32)
    suns[:, 0, :3] = towards
    suns[:, 1, :3] = sun_irradiance
    directions = np.zeros((DIRECTION_SETS, rays, 3, 4), dtype=np.float32)
    directions[:, :, 0, :3] = sets
    directions[:, :, 0, 3] = basis[:, :, 0]
    directions[:, :, 1:, :] = basis[:, :, 1:].reshape(DIRECTION_SETS, rays, 2, 4)
    centres = (np.asarray(grid.origin) + (np.stack([cells % nx, (cells // nx) % ny, cells // (nx * ny)], axis=1) + 0.5) * h).astype(np.float32)
    probe_data = np.zeros((count, 4), dtype=np.int32)
    probe_data[:, :3] = centres.view(np.int32)
    probe_data[:, 3] = set_of(cells)

    owned = []
    try:
        scene_buffers = _SceneBuffers(gpu, scene.triangles)
        owned.append(scene_buffers)
        albedo = _buffer(gpu, scene.albedo.astype(np.float32).reshape(-1), "the albedo")
        owned.append(albedo)
        ray_sets = _buffer(gpu, np.concatenate([suns.reshape(-1), directions.reshape(-1)]), "the direction sets")
        owned.append(ray_sets)
        probe_buffer = _buffer(gpu, probe_data, "the probes")
        owned.append(probe_buffer)
        result = _empty_buffer(gpu, 128 * count, "the probes' light")
        owned.append(result)
        defines: tuple = ()
        level = lattice = None
        if previous is not None:
            if not isinstance(previous, SurfaceLight):
                # The previous bounce read once per lattice vertex, as probes.gather_cpu does
                # (surface_light.py), here with the GPU's lookup.
                previous = surface_light.surface_light(previous, scene.triangles, grid,
                                                       lambda p, n, level=previous: volume_irradiance_gpu(gpu, level, p, n))
            level = _LevelBuffers(gpu, previous.level)  # for the triangles without a lattice
            owned.append(level)
            lattice = _lattice_buffer(gpu, previous)
            owned.append(lattice)
            defines += ("FURTHER_BOUNCE", "LATTICE_BOUNCE") + level.defines
        record = None
        if record_rays:
            defines += ("RECORD_RAYS",)
            record = _empty_buffer(gpu, 32 * count * rays, "the ray record")
            owned.append(record)
        prog = gpu.compute("gather_probes.comp", defines)
        scene_buffers.bind()
        albedo.bind_to_storage_buffer(2)
        ray_sets.bind_to_storage_buffer(3)
        probe_buffer.bind_to_storage_buffer(4)
        result.bind_to_storage_buffer(5)
        if level is not None:
            level.bind(prog)
            lattice.bind_to_storage_buffer(LATTICE_BINDING)
            _set(prog, "lattice_triangles", len(previous.first))
            _set(prog, "lattice_vertices", previous.vertices)
        if record is not None:
            record.bind_to_storage_buffer(8)
        _set(prog, "rays", rays)
        _set(prog, "sun_count", len(suns))
        _set(prog, "scale", scale)
        _set(prog, "on_surface", on_surface_distance(h, scale))

        done = 0
        slice_probes = max(1, FIRST_SLICE_RAYS // rays)
        largest = MAX_GROUPS * GATHER_GROUP
        while done < count:
            if should_cancel is not None and should_cancel():
                return None
            size = min(slice_probes, count - done, largest)
            _set(prog, "first_probe", done)
            _set(prog, "probe_end", done + size)
            started = time.perf_counter()
            prog.run(-(-size // GATHER_GROUP))
            gpu.ctx.finish()
            elapsed = time.perf_counter() - started
            done += size
            if progress is not None:
                progress(done / count)
            # The next slice: about SLICE_SECONDS at the speed just measured.
            slice_probes = int(min(largest, max(GATHER_GROUP, size * SLICE_SECONDS / max(elapsed, 1e-4))))

        words = np.frombuffer(result.read(), dtype=np.uint32).reshape(count, 32)
        light = words[:, :27].copy().view(np.float32).reshape(count, 3, 9)
        radiance_sh[:, :, cells] = light.transpose(1, 2, 0)
        shadow_rays = int(words[:, 27].astype(np.int64).sum())
        retraced = int(words[:, 28].astype(np.int64).sum())
        out = GatherResult(radiance_sh.reshape(3, 9, nz, ny, nx), np.asarray(probe_mask).copy(), count, count * rays, shadow_rays, retraced)
        if not record_rays:
            return out
        rec = np.frombuffer(record.read(), dtype=np.int32).reshape(count, rays, 2, 4)
        return out, {
            "cells": cells,
            "primitive": rec[:, :, 0, 0].copy(),
            "distance": rec[:, :, 0, 1].copy().view(np.float32),
            "retraced": rec[:, :, 0, 2].astype(bool),
            "visible_suns": rec[:, :, 0, 3].copy(),
            "radiance": rec[:, :, 1, :3].copy().view(np.float32),
        }
    finally:
        for thing in reversed(owned):
            thing.release()
