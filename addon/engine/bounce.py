"""Further bounces: re-inject the propagated light where it meets surfaces.

Bounce b + 1 is made from the light volume of bounce b alone. Every surface patch (area A, albedo
rho, unit normal n) receives the irradiance E(p, n) on its front and E(p, -n) on its back (surfaces
are two-sided, as in Cycles; lookup.irradiance_cpu) and re-emits rho E A on that side as a
Lambertian VPL, I(w) = rho E A / pi * max(0, n_side.w), injected like the first bounce's RSM texels
(inject.splat_vpls: the cell half a cell in front of the patch, the same SH lobe). The flux of
that injection, as a fraction of the flux already baked (estimated_extra_fraction), tells a planner
whether the bounce is worth propagating before any propagation is spent on it.

Numpy only: the GPU backend reads its volume back and calls this too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .grid import Grid
from .inject import splat_vpls
from .lookup import irradiance_cpu
from .occlusion import clip_to_box, sample_count_bound, sub_triangle_barycentrics
from .scene import SceneData
from .surface_light import subdivisions

# Samples per chunk of reinjection(): a chunk's 2 * 2^18 VPLs (both sides) make the lookup's (N, 12)
# float64 interpolation arrays about 50 MB each, whatever the sample count; beside them the splat
# holds one grid-sized float32 volume (100 MB at 128^3) per chunk.
CHUNK_SAMPLES = 1 << 18
SAMPLE_SPACING = 0.5  # surface_samples' default patch size, in cells (why: its docstring)


@dataclass
class SurfaceSamples:
    """Surface patches: centroid points (N, 3) float64, unit normals (N, 3), areas (N,) m^2 and
    albedo (N, 3) of the triangle each patch belongs to."""

    points: np.ndarray
    normals: np.ndarray
    area: np.ndarray
    albedo: np.ndarray

    def __len__(self) -> int:
        return len(self.area)


@dataclass
class Reinjection:
    intensity_sh: np.ndarray  # (3, 4, nz, ny, nx) float32: the next bounce's injected state
    flux: np.ndarray  # (3,) W re-emitted: rho E A over both sides of every sample
    flux_outside: np.ndarray  # (3,) W of VPLs whose cell lies outside the grid (part of flux)


def surface_samples(scene: SceneData, grid: Grid, spacing_cells: float = SAMPLE_SPACING) -> SurfaceSamples:
    """Patches covering the scene's triangles inside the grid, no more than spacing_cells cells
    across.

    Why half a cell: the lookup interpolates trilinearly between cell centres, so E along a
    surface is piecewise linear, each piece one cell long (kinks on the cell-centre planes). A
    patch's centroid gives the exact mean of a linear function over it, so the error comes only
    from patches that cross a kink; patches at most half a cell wide put at least two on every
    piece (the Nyquist rate of a one-cell feature). The splat bins each patch's whole flux into
    one cell, misplacing at most half a cell of surface, no more than the half-cell injection
    offset already moves light. Halving again costs 4x the samples for detail the volume does not
    hold.

    Each triangle is split into m x m congruent sub-triangles (as occlusion.prepare_triangles does)
    with m = ceil(longest edge / (spacing_cells h)), so every sub-triangle edge is at most
    spacing_cells h; a patch is one sub-triangle, at its centroid, with area A / m^2, so a
    triangle's patches sum to its area exactly. Patches whose centroid lies outside the grid are
    dropped: the kept area equals the area inside the grid to within the patches cut by the grid's
    faces. Triangles much larger than the grid (reach over twice its span, the rule of
    occlusion.prepare_triangles) are clipped to the grid first, so that a huge ground plane does
    not spend its samples outside."""
    if spacing_cells <= 0.0:
        raise ValueError("spacing_cells must be positive")
    lo, hi = np.asarray(grid.origin), np.asarray(grid.upper)
    tris = scene.triangles.astype(np.float64)
    source = np.flatnonzero(np.all(tris.max(axis=1) >= lo, axis=1) & np.all(tris.min(axis=1) <= hi, axis=1))
    tris = tris[source]
    reach = np.max(tris.max(axis=1) - tris.min(axis=1), axis=1)
    oversized = reach > 2.0 * float(np.max(hi - lo))
    if oversized.any():
        big = zip(tris[oversized], source[oversized])
        pieces = [(piece, t) for tri, t in big for piece in clip_to_box(tri, lo, hi)]
        tris = np.concatenate([tris[~oversized], np.array([p for p, _ in pieces]).reshape(-1, 3, 3)])
        source = np.concatenate([source[~oversized], np.array([t for _, t in pieces], dtype=np.int64)])
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    keep = double_area > 0.0
    tris, cross, double_area, source = tris[keep], cross[keep], double_area[keep], source[keep]
    m = subdivisions(tris, grid, spacing_cells)
    counts = m * m
    tri = np.repeat(np.arange(len(tris)), counts)
    q = np.arange(len(tri)) - np.repeat(np.cumsum(counts) - counts, counts)  # sub-triangle within its triangle
    u, v = sub_triangle_barycentrics(q, m[tri])
    verts = tris[tri]
    points = verts[:, 0] + u[:, None] * (verts[:, 1] - verts[:, 0]) + v[:, None] * (verts[:, 2] - verts[:, 0])
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    tri = tri[inside]
    return SurfaceSamples(
        points=points[inside],
        normals=cross[tri] / double_area[tri, None],
        area=0.5 * double_area[tri] / counts[tri],
        albedo=scene.albedo[source[tri]].astype(np.float64),
    )


def reemitted_vpls(irradiance, samples: SurfaceSamples, chunk: int = CHUNK_SAMPLES):
    """Chunks of the next bounce's VPLs, `chunk` samples (2 chunk VPLs, both sides) at a time:
    (positions, normals, emitted rho E A (W)) of the lit ones and the chunk's emitted flux (3,),
    with E = irradiance(points, normals) the previous bounce's, on each side."""
    for start in range(0, len(samples), chunk):
        part = slice(start, start + chunk)
        p, n = samples.points[part], samples.normals[part]
        positions = np.concatenate([p, p])
        normals = np.concatenate([n, -n])  # front, then back
        reflectance = np.tile(samples.albedo[part] * samples.area[part, None], (2, 1))  # rho A, (2k, 3)
        emitted = reflectance * irradiance(positions, normals)  # rho E A, W
        lit = np.any(emitted > 0.0, axis=1)  # dark VPLs add nothing: skip their binning
        yield positions[lit], normals[lit], emitted[lit], emitted.sum(axis=0)


def reinjection(volume_sh: np.ndarray, grid: Grid, samples: SurfaceSamples, chunk: int = CHUNK_SAMPLES) -> Reinjection:
    """The injected state of the next bounce, lit by the light volume `volume_sh` (3, 4, nz, ny,
    nx) of this bounce alone. Samples are processed `chunk` at a time to bound memory; the chunks'
    float32 volumes add in float32 (a rounding of 2^-24 per chunk, far below the lookup's)."""
    out = np.zeros((3, 4) + grid.shape_zyx, dtype=np.float32)
    flux = np.zeros(3)
    flux_outside = np.zeros(3)
    lookup = lambda points, normals: irradiance_cpu(volume_sh, grid, points, normals)  # noqa: E731
    for positions, normals, emitted, emitted_flux in reemitted_vpls(lookup, samples, chunk):
        splat = splat_vpls(positions, normals, emitted, grid)
        out += splat.intensity_sh
        flux += emitted_flux
        flux_outside += splat.flux_outside
    return Reinjection(out, flux, flux_outside)


def estimated_extra_fraction(reinjected_flux, flux_so_far) -> float:
    """The next bounce's injected flux as a fraction of the flux already baked (both summed over
    colours), flux_so_far being the injected flux of the bounces baked so far. Every bounce goes
    through the same propagation, so the ratio of injected fluxes estimates the share the bounce
    would add to the volume; a planner propagates it when this exceeds its threshold (e.g. 0.02).
    Nothing baked yet and nothing to add is 0; nothing baked but something to add is infinite."""
    extra = float(np.sum(reinjected_flux))
    so_far = float(np.sum(flux_so_far))
    if so_far <= 0.0:
        return 0.0 if extra <= 0.0 else math.inf
    return extra / so_far


def bounce_ratio(before_last: np.ndarray, last: np.ndarray, albedo_max) -> np.ndarray:
    """r (3,): the last bounce's light over the one before it, band 0 summed over the cells per
    colour, bounded to [0, the brightest albedo] (and below 1); 0 where nothing came before
    (bounce_tail says why)."""
    before = np.asarray(before_last, dtype=np.float64)[:, 0].reshape(3, -1).sum(axis=1)
    after = np.asarray(last, dtype=np.float64)[:, 0].reshape(3, -1).sum(axis=1)
    ratio = np.divide(after, before, out=np.zeros(3), where=before > 0.0)
    return np.clip(ratio, 0.0, np.minimum(np.asarray(albedo_max, dtype=np.float64), 1.0 - 1e-6))


def bounce_tail(before_last: np.ndarray, last: np.ndarray, albedo_max) -> tuple[np.ndarray, np.ndarray]:
    """The bounces after the last one baked, summed: last * r / (1 - r) per colour, with r the
    measured ratio of the last bounce's light to the one before it (band 0 summed over the cells).
    Returns (the tail, same shape as `last`, float64; r (3,)).

    Why this is the sum: bounce k + 1 is T applied to bounce k, T the one-bounce transport, which is
    linear and acts on each colour alone. Repeated, T leaves its dominant eigenvector v, with
    eigenvalue lambda < 1 (every surface reflects less than it receives): bounce k tends to
    c lambda^k v, the ratio of successive bounces to lambda, and the rest of the series after
    bounce K to bounce K * (lambda + lambda^2 + ...) = bounce K * lambda / (1 - lambda). In a closed
    box of uniform albedo rho, T of uniform light is rho times it: r = rho, and the tail is exact.
    r is bounded by the brightest albedo of the scene, per colour (light cannot come back brighter
    than the brightest surface reflects it), and at 0 (nothing left)."""
    ratio = bounce_ratio(before_last, last, albedo_max)
    factor = ratio / (1.0 - ratio)
    return np.asarray(last, dtype=np.float64) * factor.reshape((3,) + (1,) * (np.ndim(last) - 1)), ratio


# The tail is settled when the last two bounce ratios give tails within this fraction of the light
# at the mean probe (tail_unsettled): a third of the 3% bias the accuracy targets allow.
TAIL_SETTLED_FRACTION = 0.01


def tail_unsettled(before_before: np.ndarray, before_last: np.ndarray, last: np.ndarray, gain: float, albedo_max) -> float:
    """How far the geometric tail (bounce_tail) still moves, as a fraction of the light at the mean
    probe: gain |f(r_K) - f(r_{K-1})|, f(r) = r / (1 - r), r_K the ratio of the last two bounces
    and r_{K-1} of the two before (band 0 summed per colour, bounded as bounce_tail bounds it; the
    largest change over the colours), `gain` what the last bounce added to the light before it at
    the mean probe (bake.light_gain; the tail of a probe is f(r) times its last bounce). Why: the
    tail is exact once successive bounces shrink by one ratio (bounce_tail: the transport's
    dominant eigenvector has taken over); while the ratio still changes, bounces are missing.
    Measured on plane_room (a white room in sunlit ground, python -m tools.accuracy.bounces): the
    ratios of bounces 2-7 were 0.17, 0.18, 0.51, 0.58, 0.62, 0.63 (the ground's fast decay first,
    then the room's), and the tail after 4 bounces left its GI 7.1% too dark, after 6 1.8%."""
    ratio_now = bounce_ratio(before_last, last, albedo_max)
    ratio_before = bounce_ratio(before_before, before_last, albedo_max)
    return float(gain) * float(np.max(np.abs(ratio_now / (1.0 - ratio_now) - ratio_before / (1.0 - ratio_before))))


# --- memory ---------------------------------------------------------------------------------------


def memory_bytes(grid: Grid, settings, scene: SceneData, backend: str = "cpu") -> dict[str, int]:
    """Bytes per buffer the further bounces allocate (memory.py sums the stages): none for one
    bounce. With C cells and B surface samples (occlusion.sample_count_bound at SAMPLE_SPACING).
    Numpy on either backend."""
    bounces = getattr(settings, "bounces", 1)
    if not (bounces == "auto" or bounces > 1):
        return {}
    C = grid.cell_count
    # surface_samples: ~30 float64 values per sample at its peak (points, normals, area, albedo,
    # the barycentrics and vertex copies it builds them from): 240 B; reinjection, per chunk of
    # CHUNK_SAMPLES samples (2 VPLs each): the lookup's (N, 12) float64 interpolation arrays and the
    # splat's temporaries, ~600 B per VPL, and one float32 volume per chunk; the bounces' float64
    # sum (96 B per cell) and the next bounce's start (48 B).
    B = sample_count_bound(scene.triangles, grid, SAMPLE_SPACING)
    return {
        "bounce_samples": 240 * B,
        "bounce_temporaries": 600 * 2 * min(B, CHUNK_SAMPLES) + 48 * C + 96 * C + 48 * C,
    }
