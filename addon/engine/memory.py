"""How much memory a bake needs, checked before anything is allocated.

`estimate_bake_bytes` sums the arrays the stages allocate, from the same shapes the code uses
(P = rsm_size^2 texels per sun, C = cells, K = geometry-volume corners (nx+1)(ny+1)(nz+1),
T = triangles, S = geometry-volume surface samples). Stages run one after another, so the bake's
peak is the largest stage peak: what the stage allocates plus what earlier stages hand on to it.
The figures are upper estimates of the numpy temporaries (each line names the arrays it counts);
tests/test_memory_budget.py checks the total against tracemalloc's measured peak.

The budget (Settings.memory_budget_bytes) defaults to the machine's available memory: Linux's
/proc/meminfo `MemAvailable` (free memory plus caches the kernel can drop), else
os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE') (free physical pages), else no check.
The GPU backend's buffers are counted against the same budget (on Mesa llvmpipe, and on integrated
GPUs, they are host memory; on a discrete GPU the figure is a conservative bound)."""

from __future__ import annotations

import math
import os
from typing import Optional

import numpy as np

from .grid import Grid

_RSM_CHUNK = 1 << 22  # rsm._PIXELS_PER_CHUNK: texels the numpy rasteriser tests at once
_SAMPLE_CHUNK = 1 << 22  # occlusion.geometry_volume_cpu: surface samples processed at once
_SUBDIVISION_EDGE = 0.25  # occlusion.SUBDIVISION_EDGE
_BOUNCE_SPACING = 0.5  # bounce.surface_samples' default spacing, in cells
_BOUNCE_CHUNK = 1 << 18  # bounce.CHUNK_SAMPLES


class BakeTooLarge(MemoryError, ValueError):
    """The bake would need more memory than the budget allows; raised before anything is allocated.
    A MemoryError (it is one, foreseen) and a ValueError (the settings are what to change)."""


def available_memory_bytes() -> Optional[int]:
    """Memory the bake may use by default: MemAvailable from /proc/meminfo where it exists, else
    free physical pages from os.sysconf, else None (unknown: no check)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # the value is in kB
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def _sample_count(triangles: np.ndarray, grid: Grid, spacing_cells: float = _SUBDIVISION_EDGE) -> int:
    """Surface samples of the geometry volume (occlusion.prepare_triangles: m = ceil(longest edge /
    (h / 4)) per triangle, m^2 samples; bounce.surface_samples: spacing h / 2), without the culling
    to the volume (an upper bound).
    Triangles far larger than the volume are clipped to it there, so an edge counts at most the
    volume's diagonal. Computed in float32 chunks: a few MB at most."""
    h = grid.cell_size
    diagonal = math.sqrt(sum(((n + 1) * h) ** 2 for n in grid.dims))
    total = 0
    for start in range(0, len(triangles), 1 << 18):
        t = triangles[start : start + (1 << 18)]
        longest = np.zeros(len(t), dtype=np.float32)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            np.maximum(longest, np.linalg.norm(t[:, b] - t[:, a], axis=1), out=longest)
        m = np.maximum(1.0, np.ceil(np.minimum(longest.astype(np.float64), diagonal) / (spacing_cells * h)))
        total += int((m * m).sum())
    return total


def estimate_bake_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict:
    """Bytes per buffer of a bake of `scene` on `grid` with `settings`, and "peak", the most held
    at once (what the budget is checked against). backend: 'cpu' (numpy) or 'gpu'."""
    P = int(settings.rsm_size) ** 2
    suns = len(scene.suns)
    T = int(len(scene.triangles))
    nx, ny, nz = grid.dims
    C = nx * ny * nz
    K = (nx + 1) * (ny + 1) * (nz + 1)
    occlusion = bool(settings.occlusion)
    S = _sample_count(scene.triangles, grid) if occlusion else 0
    out: dict = {}

    # rsm.prepare_triangles, per sun: float64 copies of the triangles (72 B), edges, cross product,
    # u, v, snapped coordinates and their clip (~8 arrays of 24-48 B), normals, depth, flux: ~500 B
    # per triangle at its peak; the RsmTriangles it returns (int64 window 48, float64 depth 24,
    # float32 world 36, normal 12, flux 12) are 132 B per triangle.
    out["rsm_triangle_setup"] = 500 * T
    # RSM outputs, every sun's kept until injection: position, normal, flux (float32 x 3 each) and
    # covered (bool) = 37 B per texel. On the GPU: three RGBA32F textures and a 32-bit depth = 52 B.
    out["rsm_textures"] = suns * P * (52 if backend == "gpu" else 37)
    if backend == "gpu":
        # The vertex buffer: 3 vertices x 12 floats per triangle.
        out["rsm_vertex_buffer"] = 144 * T
    else:
        # rsm.render_rsm_cpu: best depth (float64) and triangle (int64) per texel, 16 B; a chunk of
        # candidate texels (at most _RSM_CHUNK; a triangle's box holds about twice its texels, so
        # about 2 P for a scene of depth complexity 1) holds ~20 int64/float64 arrays at once
        # (owner, local, t, w, px, py, cx, cy, three edge values, their temporaries, the winners'
        # depth, weights, sort order): ~160 B per candidate (measured peak: 150); the world positions of the covered texels
        # (float64 (P, 3) and two temporaries of that size) are 72 B per texel.
        chunk = min(_RSM_CHUNK, 2 * P)
        out["rsm_raster_temporaries"] = 16 * P + 160 * chunk + 72 * P
    # inject.inject_cpu: the lit VPLs' positions and normals (float32 3, twice), flux and weights
    # (float64 3, twice), the offset positions and cell indices (float64/int64 3, three arrays),
    # the lobe (float64 4) and the flat index: ~200 B per VPL; the bincount result (float64 per
    # cell). On the GPU: 64-bit fixed-point counters, 12 coefficients x (C + 1) slots.
    if backend == "gpu":
        out["fixed_point_counters"] = 8 * 12 * (C + 1) + (8 * 6 * K if occlusion else 0)
        out["inject_temporaries"] = 0
    else:
        out["inject_temporaries"] = 200 * suns * P + 8 * C
    # The injected volume and the propagation state: float32 (3, 4, nz, ny, nx) = 48 B per cell.
    out["injected_volume"] = 48 * C
    out["state_volumes"] = 48 * C if backend == "cpu" else 2 * 48 * C  # GPU: ping-pong pair
    # The accumulated volume: float64 on the CPU (96 B per cell), float32 on the GPU, plus the GPU's
    # two per-cell outflow scales (3 floats each: the state read, the state written) and its
    # per-work-group report (12 floats per 64 cells).
    out["accumulated_volume"] = 96 * C if backend == "cpu" else 48 * C + 24 * C + 48 * (C // 64 + 1)
    if occlusion:
        # occlusion.prepare_triangles: float64 vertices, edges, normals and areas: ~300 B per
        # triangle; geometry_volume_cpu: the corner sums (float64 6 per corner), and per sample in a
        # chunk the vertices (float64 3 x 3), barycentrics, point, corner index, weights: ~300 B.
        # face_transmittance_cpu: the corner volume in float64 (48 B per corner), the three face
        # averages (float64 6 per face, ~3 C faces) and the blocking and clip temporaries (float64
        # 5 x 2 per face).
        out["geometry_triangle_setup"] = 300 * T
        out["geometry_volume"] = (24 + 48) * K if backend == "cpu" else 24 * K
        out["geometry_sample_temporaries"] = 300 * min(S, _SAMPLE_CHUNK) if backend == "cpu" else 48 * T
        out["face_transmittance"] = 3 * 5 * 4 * C  # float32, 5 target faces per interior face
        out["face_transmittance_temporaries"] = (48 * K + 144 * C + 80 * C) if backend == "cpu" else 0
    # propagate.step_cpu (float32 temporaries, float64 sums): the new state (float32 48 B per
    # cell), the outflow scale and clamp excess (float64 3 each, 48 B) and the scale's float32 copy
    # (12 B); for one direction at a time its face arrays, float32 (3, 5, C) of 60 B each: the
    # face fluxes, the weights, both times the transmittance, and one temporary (300 B). 'beam' /
    # 'cosine' add the re-emitted lobes with tensordot's copies (~110 B). On the GPU: the readback
    # of the accumulated and final volumes (float32 48 B per cell each, and their copies); the
    # injected volume's readback before the steps (for its flux and peak) is gone by then.
    # (tracemalloc over one 32^3 step with occlusion: 533 B per cell directional, 485 beam.)
    out["propagation_temporaries"] = (48 + 48 + 12 + 300 + 110) * C if backend == "cpu" else 4 * 48 * C
    if backend == "cpu" and getattr(settings, "reemission", "") == "directional":
        # Instead of the fixed lobes: one face's lobe (float32 (3, 4, C), 48 B), bound_directionality's
        # band 0, length, limit and factor (12 B each) and its copy (48 B), and the weighted lobe
        # (48 B): ~190 B per cell.
        out["propagation_temporaries"] += (190 - 110) * C

    bounces = getattr(settings, "bounces", 1)
    if bounces == "auto" or bounces > 1:
        # bounce.surface_samples: ~30 float64 values per sample at its peak (points, normals, area,
        # albedo, the barycentrics and vertex copies it builds them from): 240 B; reinjection, per
        # chunk of bounce.CHUNK_SAMPLES samples (2 VPLs each): the lookup's (N, 12) float64
        # interpolation arrays and the splat's temporaries, ~600 B per VPL, and one float32 volume
        # per chunk; the bounces' float64 sum (96 B per cell) and the next bounce's start (48 B).
        B = _sample_count(scene.triangles, grid, _BOUNCE_SPACING)
        out["bounce_samples"] = 240 * B
        out["bounce_temporaries"] = 600 * 2 * min(B, _BOUNCE_CHUNK) + 48 * C + 96 * C + 48 * C
    # Stage peaks: what a stage holds at once, including what it receives and passes on.
    rsm_stage = out["rsm_triangle_setup"] + out["rsm_textures"] + out.get("rsm_raster_temporaries", 0) + out.get("rsm_vertex_buffer", 0)
    inject_stage = out["rsm_textures"] + out["inject_temporaries"] + out["injected_volume"] + out.get("fixed_point_counters", 0)
    geometry_stage = out["injected_volume"] + (
        out["geometry_triangle_setup"] + out["geometry_volume"] + max(out["geometry_sample_temporaries"], out["face_transmittance"] + out["face_transmittance_temporaries"])
        if occlusion
        else 0
    )
    propagate_stage = (
        out["injected_volume"]
        + out["state_volumes"]
        + out["accumulated_volume"]
        + out.get("face_transmittance", 0)
        + out["propagation_temporaries"]
    )
    # Extra bounces run after the first propagation: its result, the transmittance and the samples
    # stay while each bounce is re-injected and propagated like the first.
    bounce_stage = propagate_stage + out.get("bounce_samples", 0) + out.get("bounce_temporaries", 0)
    out["peak"] = int(max(rsm_stage, inject_stage, geometry_stage, propagate_stage, bounce_stage))
    return {k: int(v) for k, v in out.items()}


def _gb(n: float) -> str:
    if n >= 1e12:
        return f"{n / 1e12:.1f} TB"
    if n >= 1e9:
        return f"{n / 1e9:.1f} GB"
    if n >= 1e6:
        return f"{n / 1e6:.1f} MB"
    return f"{n / 1e3:.1f} kB"


def check_budget(grid: Grid, settings, scene, backend: str = "cpu") -> dict:
    """The estimate, after checking it against the budget; raises BakeTooLarge over budget."""
    estimate = estimate_bake_bytes(grid, settings, scene, backend)
    budget = settings.memory_budget_bytes
    source = "the memory budget"
    if budget is None:
        budget = available_memory_bytes()
        source = "the available memory"
    estimate["budget"] = budget
    if budget is not None and estimate["peak"] > budget:
        nx, ny, nz = grid.dims
        dims = f"{nx}^3" if nx == ny == nz else f"{nx}x{ny}x{nz}"
        raise BakeTooLarge(
            f"the bake needs ~{_gb(estimate['peak'])} (grid {dims}, shadow map {settings.rsm_size}^2 x "
            f"{len(scene.suns)} sun(s), {len(scene.triangles):,} triangles, {backend} backend), "
            f"{source} is {_gb(budget)}: lower the resolution or the shadow map size"
        )
    return estimate
