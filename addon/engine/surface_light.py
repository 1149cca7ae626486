"""Stage 'bounces' of the rays transport on the CPU: the previous bounce's light on the surfaces.

A further bounce's probe rays send back, from each hit, rho E / pi with E the irradiance that the
previous bounce's volume gives there, on the side the ray arrives from (probes.hit_radiance).
Looking E up for every ray costs one visibility-weighted volume lookup per ray: at Final (40,000
probes x 256 rays) that is 10 million lookups, measured at 36 s for window_room's second bounce
against 3 s for its first (python -m tools.accuracy.bounces, 2 cores). E is smooth on the scale of
a cell (the volume holds nothing finer), so it is looked up on a lattice instead:

- every triangle is split into m x m congruent sub-triangles no more than SPACING cells across
  (m = ceil(longest edge / (SPACING h)), the rule of bounce.surface_samples), and E is looked up
  at the lattice's vertices, (m + 1)(m + 2) / 2 per triangle, on both sides;
- a hit reads E interpolated linearly over the sub-triangle its barycentrics (u, v) fall in. The
  volume's own lookup is linear between probes one cell apart, so a lattice of one cell follows
  it to second order; half-cell texels read at their centres (tried first) needed 1.4 million
  lookups on window_room, 15 s, where this needs about a tenth.

A triangle that would need more than MAX_SUBDIVISIONS^2 sub-triangles (a ground plane far larger
than the volume) gets no lattice: its hits are looked up one by one as before, so the cost stays
bounded and nothing is read coarser than a cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .grid import Grid

SPACING = 1.0  # lattice step in cells (docstring)
# Vertices on a triangle's edges are read this many cells inside it (at most half way to its
# centroid; surface_light says why). The lookup tells a point's side of a plane from 2 TOLERANCE
# = 0.1 cell, but a point that close to a wall at a room's corner still read the light outside.
# Measured on sealed_room's second bounce (Preview, mean inside, exact 0), every vertex moved: 1.2e-3
# W/m^2 at 0.1 cell, 3.3e-7 at 0.25, 1e-8 at 0.5 (the one-bounce bake's own round-off); against
# Cycles' GI at Final plane_room's error 10.0% / 10.1% / 10.2% and its bias +1.4% / -3.0% / -2.9%:
# at 0.1 cell it was lit through its walls. Moving the edge vertices only (those inside lie on no
# other surface's plane) keeps sealed_room at 3.3e-7 and the lattice within 0.3% of the per-ray
# lookup's total on the test room (tests/test_surface_light.py), where moving all cost 1.2%.
INSET = 0.25
MAX_SUBDIVISIONS = 256  # sub-triangles per triangle edge; beyond: that triangle's hits use the per-ray lookup
LOOKUP_CHUNK = 1 << 17  # vertices per lookup call: the lookup holds ~1.7 kB per point (probes.memory_bytes)


@dataclass
class SurfaceLight:
    """The previous bounce's irradiance on the triangles, at lattice vertices, per side.

    first: int64 (T,), each triangle's first vertex (-1: no lattice, per-ray lookup);
    subdivisions: int64 (T,), its m; front / back: float32 (V, 3) W/m^2 on the side of the winding
    normal / the other side; level: the LightVolume level it was read from (for the triangles
    without a lattice)."""

    first: np.ndarray
    subdivisions: np.ndarray
    front: np.ndarray
    back: np.ndarray
    level: object

    @property
    def vertices(self) -> int:
        return len(self.front)


def subdivisions(triangles: np.ndarray, grid: Grid, spacing_cells: float = SPACING) -> np.ndarray:
    """m per triangle: ceil(longest edge / (spacing_cells h)), at least 1."""
    t = np.asarray(triangles, dtype=np.float64)
    edges = np.stack([t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 0] - t[:, 2]], axis=1)
    longest = np.linalg.norm(edges, axis=2).max(axis=1)
    return np.maximum(1, np.ceil(longest / (spacing_cells * grid.cell_size))).astype(np.int64)


def vertex_index(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Index of lattice vertex (a, b) (a + b <= m, at barycentrics (a / m, b / m)) within its
    triangle: row a holds the m + 1 - a vertices b = 0 .. m - a, rows in order."""
    return a * (m + 1) - a * (a - 1) // 2 + b


def lattice_barycentrics(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For triangles of m (T,): (triangle of each vertex, u, v), vertices in vertex_index order."""
    counts = (m + 1) * (m + 2) // 2
    tri = np.repeat(np.arange(len(m)), counts)
    k = np.arange(len(tri)) - np.repeat(np.cumsum(counts) - counts, counts)  # vertex within its triangle
    mm = m[tri]
    # The row a of vertex k: the largest a with vertex_index(a, 0) <= k (then fixed up for rounding).
    a = np.floor(((2 * mm + 3) - np.sqrt((2 * mm + 3) ** 2 - 8.0 * k)) / 2.0).astype(np.int64)
    a = np.where(vertex_index(a + 1, 0, mm) <= k, a + 1, a)
    a = np.where(vertex_index(a, 0, mm) > k, a - 1, a)
    b = k - vertex_index(a, 0, mm)
    return tri, a / mm, b / mm


def corners_and_weights(u: np.ndarray, v: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 3 lattice vertices (N, 3) of the sub-triangle that (u, v) falls in and their linear
    weights (N, 3): square (i, j) = (floor(u m), floor(v m)) holds an upward sub-triangle
    (i, j), (i + 1, j), (i, j + 1) below its diagonal and a downward one (i + 1, j + 1), (i + 1, j),
    (i, j + 1) above it, which the last square of a row does not have."""
    m = np.asarray(m, dtype=np.int64)
    a = np.asarray(u, dtype=np.float64) * m
    b = np.asarray(v, dtype=np.float64) * m
    i = np.clip(np.floor(a).astype(np.int64), 0, m - 1)
    j = np.clip(np.floor(b).astype(np.int64), 0, m - 1 - i)
    fa, fb = np.clip(a - i, 0.0, 1.0), np.clip(b - j, 0.0, 1.0)
    down = (fa + fb > 1.0) & (i + j < m - 1)
    first = np.where(down, vertex_index(i + 1, j + 1, m), vertex_index(i, j, m))
    corners = np.stack([first, vertex_index(i + 1, j, m), vertex_index(i, j + 1, m)], axis=1)
    up_weights = np.stack([np.clip(1.0 - fa - fb, 0.0, 1.0), fa, fb], axis=1)
    down_weights = np.stack([fa + fb - 1.0, 1.0 - fb, 1.0 - fa], axis=1)
    weights = np.where(down[:, None], down_weights, up_weights)
    return corners, weights / weights.sum(axis=1, keepdims=True)


def surface_light(level, triangles: np.ndarray, grid: Grid, irradiance) -> SurfaceLight:
    """E of `level` on both sides of every lattice vertex of every triangle. `irradiance(points,
    normals)` is the level's lookup (lookup.volume_irradiance_cpu bound to it)."""
    tris = np.asarray(triangles, dtype=np.float64)
    m = subdivisions(tris, grid)
    latticed = m <= MAX_SUBDIVISIONS
    counts = np.where(latticed, (m + 1) * (m + 2) // 2, 0)
    first = np.where(latticed, np.cumsum(counts) - counts, -1)
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    unit = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0.0)
    chosen = np.flatnonzero(latticed)
    tri, u, v = lattice_barycentrics(m[chosen])
    tri = chosen[tri]
    total = len(tri)
    front = np.zeros((total, 3), dtype=np.float32)
    back = np.zeros((total, 3), dtype=np.float32)
    # Where E is read for a vertex: just off the surface on each side, as probes.hit_radiance reads
    # a hit (rays.offset_origin's 2^-16 of the scene's largest coordinate), and, on the triangle's
    # edges, pulled INSET cells towards its centroid (at most half way). A vertex on an edge lies on
    # the plane of the surface it meets there (a floor's edge on its wall's foot), where the
    # lookup cannot tell which side of that plane it is on: it reads the probes across the wall
    # too, and the lattice spreads that over a cell. Measured on sealed_room's second bounce: mean
    # 3.1e-3 W/m^2 inside with the vertices themselves, 3.3e-7 inset (INSET), the per-ray lookup
    # of the same hits 6.5e-4.
    offset = (float(np.max(np.abs(tris))) if len(tris) else 0.0) * 2.0**-16
    centroid = tris.mean(axis=1)
    for start in range(0, total, LOOKUP_CHUNK):
        part = slice(start, start + LOOKUP_CHUNK)
        t = tri[part]
        points = tris[t, 0] + u[part, None] * (tris[t, 1] - tris[t, 0]) + v[part, None] * (tris[t, 2] - tris[t, 0])
        # Only the vertices on the triangle's edges (a = 0, b = 0 or a + b = m) move: those inside
        # lie on no other surface's plane.
        mm = m[t]
        a, b = np.rint(u[part] * mm), np.rint(v[part] * mm)
        on_edge = ((a == 0) | (b == 0) | (a + b == mm))[:, None]
        inward = centroid[t] - points
        distance = np.linalg.norm(inward, axis=1, keepdims=True)
        step = np.where(on_edge, np.minimum(INSET * grid.cell_size, 0.5 * distance), 0.0)
        points = points + np.divide(inward * step, distance, out=np.zeros_like(inward), where=distance > 0.0)
        front[part] = irradiance(points + offset * unit[t], unit[t])
        back[part] = irradiance(points - offset * unit[t], -unit[t])
    return SurfaceLight(first, m, front, back, level)


def hit_irradiance(light: SurfaceLight, primitive: np.ndarray, u: np.ndarray, v: np.ndarray, arrives_on_front: np.ndarray,
                   points: np.ndarray, normals: np.ndarray, irradiance) -> np.ndarray:
    """E (N, 3) float32 at hits on triangles `primitive` (all hits, no misses) with barycentrics
    (u, v), on the front side where `arrives_on_front`: interpolated on the lattice where the
    triangle has one, else `irradiance(points, normals)` (normals facing the ray's side)."""
    out = np.empty((len(primitive), 3), dtype=np.float32)
    first = light.first[primitive]
    latticed = first >= 0
    k = np.flatnonzero(latticed)
    corners, weights = corners_and_weights(u[k], v[k], light.subdivisions[primitive[k]])
    corners += first[k, None]
    values = np.where(arrives_on_front[k, None, None], light.front[corners], light.back[corners])  # (n, 3 corners, 3)
    out[k] = np.einsum("nc,ncj->nj", weights.astype(np.float32), values)
    rest = np.flatnonzero(~latticed)
    if len(rest):
        out[rest] = irradiance(points[rest], normals[rest])
    return out
