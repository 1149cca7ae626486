"""Stage 'gather' of the rays transport: the first bounce, with true visibility, at every probe.

A probe sits at the centre of every cell a shading point can read (visibility.probe_mask). From
each probe `rays` rays leave in a stratified set of directions and meet the scene's real
triangles (rays.py on the CPU, the BVH shader on the GPU). The surface a ray meets sends back the
sunlight it reflects: a Lambertian surface of albedo rho under suns of irradiance E_s has the
radiance

    L = rho / pi * sum_s E_s max(0, n . l_s) V_s                                   [W / (m^2 sr)]

n the hit triangle's normal turned towards the probe (surfaces are two-sided, as in Cycles: the
sun lights the side it faces, which is the side the probe sees only if the sun is on the probe's
side of the plane), l_s the direction towards sun s, V_s whether a shadow ray from the hit point
towards the sun is free. A ray that meets nothing sees the black world. The probe's incident
radiance is projected to real SH band 0-2 by the Monte Carlo estimate

    L_lm = (4 pi / R) sum_r L(w_r) Y_lm(w_r)

over its R directions w_r (exact for the stratified set's quadrature in the limit; every
direction has the same weight since the set covers the sphere uniformly). This is what the lookup
interpolates (lookup.py): incident radiance at the cell centre, W / (m^2 sr), SH order sh.SH9_ORDER.

Directions. The R directions are a spherical Fibonacci set (equal areas, low discrepancy),
rotated by one of DIRECTION_SETS fixed random rotations chosen per probe from its cell index, so
that neighbouring probes do not share one pattern (shared patterns alias into stripes); the seeds
are fixed, so a bake is deterministic and both backends trace the same rays.

Probes lying on a surface (within on_surface_distance: float32 rounding of the scene's
coordinates, or ON_SURFACE of a cell) would see through it in half their directions; a ray that
meets a surface closer than that is traced again from just past it, in the same direction: the
probe then sees the side it lies on... and the one behind. The planner keeps axis-aligned surfaces
away from probe centres (planner.aligned_grid) so this is rare; the lookup's back-face weight
(lookup.py) drops such a probe for receivers on that surface. A probe merely near a surface is not
on it: with ON_SURFACE at 1e-3 cells a probe 0.1 mm inside a turned single-plane wall (5e-4 cells)
saw the sunlit ground through it, and the ceiling beside read 3.6% of the outer wall's light in a
sealed room (`python -m tools.accuracy.leaks --rotated`, seed 23); at 1e-4 it reads 0, and no
sample scene's error moved by 0.05 points.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from . import sh, surface_light
from .grid import Grid
from .lookup import volume_irradiance_cpu
from .occlusion import sample_count_bound
from .rays import CpuRayTracer
from .scene import SceneData
from .settings import AUTO, AUTO_RAYS
from .surface_light import SurfaceLight

DEFAULT_RAYS = 256
DIRECTION_SETS = 16
CHUNK_RAYS = 1 << 16  # primary rays per chunk: a chunk's arrays stay in the tens of MB
DIRECTION_SEED = 20261217
ON_SURFACE = 1e-4  # cells


def on_surface_distance(cell_size: float, scale: float) -> float:
    """How close to a probe a ray's first hit counts as the probe lying on that surface (module
    docstring): ON_SURFACE cells, and at least 2^-20 of the scene's largest coordinate `scale` (8
    float32 ulps there: a probe that close to a surface may lie on it as float32 positions go)."""
    return float(np.float32(max(ON_SURFACE * cell_size, scale * 2.0**-20)))


def fibonacci_directions(count: int) -> np.ndarray:
    """`count` unit vectors (count, 3) of the spherical Fibonacci set: the sphere cut into equal
    areas along a golden-angle spiral (z uniform in (-1, 1) at the cells' centres)."""
    i = np.arange(count, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def rotations(count: int, seed: int = DIRECTION_SEED) -> np.ndarray:
    """`count` rotation matrices (count, 3, 3), uniformly random (unit quaternions from normal
    deviates), from a fixed seed; the first is the identity."""
    q = np.random.default_rng(seed).normal(size=(count, 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def direction_sets(rays: int, sets: int = DIRECTION_SETS) -> np.ndarray:
    """float32 (sets, rays, 3): the Fibonacci set under each fixed rotation."""
    base = fibonacci_directions(rays)
    return np.einsum("sij,rj->sri", rotations(sets), base).astype(np.float32)


def set_of(cells: np.ndarray, sets: int = DIRECTION_SETS) -> np.ndarray:
    """The direction set of each probe (flat cell indices): a multiplicative hash, so that
    neighbours differ and both backends agree."""
    return ((np.asarray(cells, dtype=np.uint64) * np.uint64(2654435761)) >> np.uint64(7)).astype(np.int64) % sets


@dataclass
class GatherResult:
    radiance_sh: np.ndarray  # float32 (3, 9, nz, ny, nx): incident radiance SH at the probes, W/(m^2 sr)
    probe_mask: np.ndarray  # bool (nz, ny, nx): the probes traced
    probes: int
    rays: int  # primary rays
    shadow_rays: int
    retraced: int  # primary rays traced again past a surface they started on


def sun_terms(scene: SceneData) -> tuple[np.ndarray, np.ndarray]:
    """(directions towards each sun with any strength (S, 3) float32, their RGB irradiance (S, 3))."""
    suns = [s for s in scene.suns if max(s.irradiance) > 0.0]
    towards = np.array([[-c for c in s.direction] for s in suns], dtype=np.float32).reshape(-1, 3)
    irradiance = np.array([s.irradiance for s in suns], dtype=np.float64).reshape(-1, 3)
    return towards, irradiance


def gather_cpu(scene: SceneData, grid: Grid, probe_mask: np.ndarray, rays: int = DEFAULT_RAYS,
               progress: Optional[Callable[[float], None]] = None,
               should_cancel: Optional[Callable[[], bool]] = None, previous=None) -> Optional[GatherResult]:
    """The probes' SH with Embree (module docstring). progress(fraction) after each chunk;
    should_cancel() is polled between chunks: a cancelled gather returns None (the caller raises).
    previous: for a further bounce, the previous bounce's LightVolume level; the surfaces then
    send back rho E / pi with E that volume's irradiance at the hit (its lookup, on the side the
    ray arrives from) instead of the sunlight, read from a lattice on the triangles (surface_light.py says why)."""
    nx, ny, nz = grid.dims
    cells = np.flatnonzero(probe_mask.reshape(-1))
    gathered = gather_probes_cpu(scene, grid, cells, rays, progress, should_cancel, previous)
    if gathered is None:
        return None
    out, shadow, retraced = gathered
    radiance_sh = np.zeros((3, 9, nz * ny * nx), dtype=np.float32)
    radiance_sh[:, :, cells] = out.transpose(1, 2, 0)
    return GatherResult(radiance_sh.reshape(3, 9, nz, ny, nx), probe_mask.copy(), len(cells), len(cells) * rays, shadow, retraced)


def gather_probes_cpu(scene: SceneData, grid: Grid, cells: np.ndarray, rays: int = DEFAULT_RAYS,
                      progress: Optional[Callable[[float], None]] = None, should_cancel: Optional[Callable[[], bool]] = None,
                      previous=None) -> Optional[tuple[np.ndarray, int, int]]:
    """gather_cpu for the probes at the centres of `cells` (flat cell indices of `grid`) only:
    (their SH (P, 3, 9) float64, shadow rays, rays traced again), or None when cancelled. A sparse
    level (refine.py) gathers its probes so, without the grid's whole array."""
    nx, ny, nz = grid.dims
    cells = np.asarray(cells, dtype=np.int64)
    h = grid.cell_size
    lo, hi = scene.bounds()
    scale = float(np.max(np.abs(np.concatenate([lo, hi])))) + 1e-30
    sets = direction_sets(rays)
    basis = sh.eval_band2(sets.reshape(-1, 3).astype(np.float64)).reshape(DIRECTION_SETS, rays, 9) * (4.0 * math.pi / rays)
    towards, sun_irradiance = sun_terms(scene)
    albedo = scene.albedo
    out = np.zeros((len(cells), 3, 9), dtype=np.float64)
    probe_set = set_of(cells)
    order = np.argsort(probe_set, kind="stable")  # probes of one set together: one product per set
    per_chunk = max(1, CHUNK_RAYS // rays)
    centres = np.asarray(grid.origin) + (np.stack([cells % nx, (cells // nx) % ny, cells // (nx * ny)], axis=1) + 0.5) * h
    if previous is not None and not isinstance(previous, SurfaceLight):
        previous = surface_light.surface_light(previous, scene.triangles, grid, functools.partial(volume_irradiance_cpu, previous))

    with CpuRayTracer.shared(scene.triangles) as tracer:

        def chunk(start: int, stop: int):
            if should_cancel is not None and should_cancel():
                return None
            index = order[start:stop]
            s = probe_set[index]
            directions = sets[s].reshape(-1, 3)
            origins = np.repeat(centres[index].astype(np.float32), rays, axis=0)
            radiance, shadow, retraced = hit_radiance(tracer, origins, directions, towards, sun_irradiance, albedo, scale,
                                                      on_surface_distance(h, scale), previous)
            radiance = radiance.reshape(len(index), rays, 3)
            # (P, 3, R) x (P, R, 9): each probe's samples against its set's weighted basis.
            out[index] = np.matmul(radiance.transpose(0, 2, 1), basis[s])
            if progress is not None:
                progress(stop / max(len(cells), 1))
            return shadow, retraced

        done = tracer.map_chunks(chunk, len(cells), per_chunk)
    if any(r is None for r in done):
        return None
    return out, sum(d[0] for d in done), sum(d[1] for d in done)


def hit_radiance(tracer: CpuRayTracer, origins: np.ndarray, directions: np.ndarray, towards: np.ndarray,
                 sun_irradiance: np.ndarray, albedo: np.ndarray, scale: float, on_surface: float, previous=None):
    """Radiance (N, 3) float32 each ray brings back (module docstring; with `previous`, the
    previous bounce's light instead of the sun's), the shadow rays traced and the rays traced
    again past a surface they started on."""
    hits = tracer.intersect(origins, directions)
    close = np.flatnonzero(hits.distance < on_surface)
    if len(close):
        # Started on a surface: trace on from just past it.
        again = tracer.intersect(origins[close] + directions[close] * np.float32(2.0 * on_surface), directions[close])
        hits.primitive[close] = again.primitive
        hits.distance[close] = again.distance + np.float32(2.0 * on_surface)
        hits.normal[close] = again.normal
        hits.u[close], hits.v[close] = again.u, again.v
    # Whole arrays with misses masked out, rather than gathering the hits first: elementwise work
    # on all rays costs less than the gathers and scatters (measured ~35% of a chunk's numpy time).
    miss = hits.primitive < 0
    distance = np.where(miss, np.float32(0.0), hits.distance)
    normal = hits.normal  # zero for a miss
    arrives_on_front = np.einsum("ij,ij->i", normal, directions) <= 0.0  # the ray meets the winding normal's side
    normal *= np.where(arrives_on_front, np.float32(1.0), np.float32(-1.0))[:, None]  # towards the probe
    # rays.offset_origin's offset: every hit lies inside the scene's bounds, so the larger of its
    # coordinates and the scene's is the scene's: one constant for all.
    start = origins + directions * distance[:, None] + normal * np.float32(scale * 2.0**-16)
    reflectance = albedo[np.maximum(hits.primitive, 0)] * np.float32(1.0 / math.pi)
    reflectance[miss] = 0.0
    if previous is not None:
        hit = np.flatnonzero(~miss)
        radiance = np.zeros((len(origins), 3), dtype=np.float32)
        if isinstance(previous, SurfaceLight):  # the previous bounce's light on a lattice (surface_light.py)
            lookup = functools.partial(volume_irradiance_cpu, previous.level)
            e = surface_light.hit_irradiance(previous, hits.primitive[hit], hits.u[hit], hits.v[hit], arrives_on_front[hit],
                                             start[hit], normal[hit], lookup)
        else:
            e = volume_irradiance_cpu(previous, start[hit], normal[hit])
        radiance[hit] = reflectance[hit] * e
        return radiance, 0, len(close)
    irradiance = np.zeros((len(origins), 3), dtype=np.float32)
    shadow = 0
    reflects = np.any(reflectance > 0.0, axis=1)  # a black surface (or a miss) sends nothing back
    for l, e in zip(towards, sun_irradiance):
        cosine = normal @ l
        facing = np.flatnonzero((cosine > 0.0) & reflects)
        if len(facing) == 0:
            continue
        blocked = tracer.occluded(start[facing], np.broadcast_to(l, (len(facing), 3)))
        shadow += len(facing)
        cosine[facing[blocked]] = 0.0
        irradiance += np.maximum(cosine, np.float32(0.0))[:, None] * e.astype(np.float32)
    return reflectance * irradiance, shadow, len(close)


def point_irradiance_cpu(scene: SceneData, points, normals, rays: int = 1024) -> np.ndarray:
    """The exact one-bounce indirect irradiance (N, 3) at surface points, without a grid: `rays`
    cosine-distributed rays from each point (the Fibonacci set mapped onto the hemisphere of its
    normal, turned by a per-point rotation about it) meet the triangles, and E = pi mean(L) over
    them (the cosine-weighted estimate of the integral of L cos). The same hit radiance as the
    probes: what the probes' lookup converges to as cells shrink, for tests and the accuracy tool."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    lo, hi = scene.bounds()
    scale = float(np.max(np.abs(np.concatenate([lo, hi])))) + 1e-30
    towards, sun_irradiance = sun_terms(scene)
    # Hemisphere directions with density cos / pi: Malley's method on the Fibonacci disc.
    i = np.arange(rays) + 0.5
    radius = np.sqrt(i / rays)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    local = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - radius * radius))], axis=1)
    # An orthonormal frame per point (Duff et al. 2017), turned about the normal by a fixed angle per point.
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    turn = np.random.default_rng(DIRECTION_SEED).uniform(0.0, 2.0 * math.pi, len(p))
    t, bt = np.cos(turn)[:, None] * t + np.sin(turn)[:, None] * bt, -np.sin(turn)[:, None] * t + np.cos(turn)[:, None] * bt
    out = np.zeros((len(p), 3))
    per_chunk = max(1, CHUNK_RAYS // rays)
    with CpuRayTracer.shared(scene.triangles) as tracer:
        for start in range(0, len(p), per_chunk):
            sl = slice(start, start + per_chunk)
            d = (local[None, :, 0:1] * t[sl, None] + local[None, :, 1:2] * bt[sl, None] + local[None, :, 2:3] * n[sl, None]).reshape(-1, 3)
            o = np.repeat(p[sl] + n[sl] * (scale * 2.0**-16), rays, axis=0)
            radiance, _, _ = hit_radiance(tracer, o.astype(np.float32), d.astype(np.float32), towards, sun_irradiance, scene.albedo,
                                          scale, 0.0)
            out[sl] = math.pi * radiance.reshape(-1, rays, 3).mean(axis=1)
    return out.astype(np.float32)


def memory_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict[str, int]:
    """Bytes gather_cpu allocates (memory.py sums the stages), transport 'rays' only. C cells (an
    upper bound on the probes), T triangles, R rays per probe."""
    if getattr(settings, "transport", "lpv") != "rays":
        return {}
    from .rays import worker_count

    C = grid.cell_count
    T = int(len(scene.triangles))
    R = int(settings.rays) if settings.rays != AUTO else AUTO_RAYS
    per_chunk = max(1, CHUNK_RAYS // R) * R
    bounces = getattr(settings, "bounces", 1)
    more = bounces == "auto" or bounces > 1
    return {
        # The Embree scene: its copy of the triangles and its BVH (~2 nodes per triangle). On the
        # GPU: bvh.py's flattened tree and triangles, ~87 B per triangle on the host (measured at
        # 1e6 triangles) and as much again in the GPU's buffers.
        "ray_scene": 36 * T + 128 * T if backend != "gpu" else 2 * 88 * T,
        # The probes' SH in float64 (P, 3, 9), their centres and order (float64 3, int64 2), and
        # the volume's float32 (3, 9, C); a further bounce keeps the previous bounce's too.
        "probe_sh": (216 + 40 + 108) * C + (108 * C if more else 0),
        # Per ray of a chunk, on each worker thread: origin and direction (float32 3 each), the
        # hit (primitive, distance, normal), the facing normal, hit point and shadow-ray start
        # (float32 3 each), irradiance and radiance (float64 3 each) and their masks: ~200 B.
        "gather_chunk_temporaries": 200 * per_chunk * worker_count(),
        # Every direction set's directions (float32) and weighted SH basis (float64 9).
        "direction_sets": DIRECTION_SETS * R * (12 + 72),
        # A further bounce's lattice (surface_light.py): at most m^2 + 3 vertices per triangle
        # ((m + 1)(m + 2) / 2), front and back irradiance float32 (24 B) plus the barycentrics and
        # triangle index made for them (24 B), and one chunk of lookups: 1.7 kB per point
        # (tracemalloc's peak of lookup.volume_irradiance_cpu on plane_room), float64 points and
        # normals.
        "bounce_lattice": (48 * (sample_count_bound(scene.triangles, grid, surface_light.SPACING) + 3 * T)
                           + 1800 * surface_light.LOOKUP_CHUNK) if more else 0,
    }
