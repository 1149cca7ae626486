"""Stage 5: irradiance at shading points.

The accumulated intensity SH A is interpolated trilinearly between cell centres at the shading
point moved half a cell along its normal (so a surface reads the light in front of it, not the
cell its own light was injected into), turned into radiance SH by the cube's projected-area
normalisation L = <1/P> A / h^2 (sh.MEAN_INVERSE_PROJECTED_AREA), and integrated against the
receiver's clamped cosine:
    E(n) = <1/P> / h^2 * (0.886227 A00 - 1.023327 (A1 . n))      [W/m^2]
Negative values (SH ringing behind a lobe) are clamped to 0. The interpolation clamps to the edge
cells, as a texture lookup would; a level's own lookup (volume_irradiance_cpu) then fades to 0
over the first cell outside its box (bounds_fade): the volume holds no light beyond its bounds.
"""

from __future__ import annotations

import numpy as np

from . import sh
from .grid import Grid
from .visibility import ANCHOR_RAMP, TOLERANCE, unpack_anchor_w  # defined with the pieces, whose anchors the bake clears by them


def _check_points(points, normals) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if p.shape != n.shape:
        raise ValueError(f"points and normals must have the same shape, got {p.shape} and {n.shape}")
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0.0)
    return p, n


def irradiance_scale(grid: Grid) -> float:
    return sh.MEAN_INVERSE_PROJECTED_AREA / grid.cell_size**2


def interpolate(volume: np.ndarray, grid: Grid, positions: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of (..., nz, ny, nx) between cell centres (clamped to the edge
    cells) -> (N, ...): (3, 4, ...) intensity gives (N, 3, 4), (3, 9, ...) radiance (N, 3, 9)."""
    h = grid.cell_size
    dims = np.asarray(grid.dims)
    u = (positions - np.asarray(grid.origin)) / h - 0.5
    u = np.clip(u, 0.0, dims - 1)
    i0 = np.minimum(np.floor(u).astype(np.int64), np.maximum(dims - 2, 0))
    f = u - i0
    i1 = np.minimum(i0 + 1, dims - 1)
    channels = volume.shape[:-3]
    flat = volume.reshape(int(np.prod(channels)), -1)
    out = np.zeros((len(positions), flat.shape[0]))
    nx, ny = int(dims[0]), int(dims[1])
    for corner in range(8):
        pick = [(corner >> a) & 1 for a in range(3)]
        idx = [np.where(pick[a], i1[:, a], i0[:, a]) for a in range(3)]
        w = np.prod([np.where(pick[a], f[:, a], 1.0 - f[:, a]) for a in range(3)], axis=0)
        out += w[:, None] * flat[:, idx[0] + nx * (idx[1] + ny * idx[2])].T
    return out.reshape((-1,) + channels)


def cascade_faces(grid: Grid, outer: Grid) -> list[tuple[int, int]]:
    """The faces (axis, side: -1 low, +1 high) of a cascade level that count for its weight: those
    the next coarser level `outer` reaches beyond by more than one of its own cells. A face where
    the level was cut by the bounds has the coarser level only a snapping margin beyond it (no
    surface lies there), and a point near it keeps the finer level."""
    faces = []
    for axis in range(3):
        if grid.origin[axis] - outer.origin[axis] > outer.cell_size * (1.0 + 1e-6):
            faces.append((axis, -1))
        if outer.upper[axis] - grid.upper[axis] > outer.cell_size * (1.0 + 1e-6):
            faces.append((axis, +1))
    return faces


def cascade_weight(grid: Grid, outer: Grid, points: np.ndarray) -> np.ndarray:
    """How much a cascade level counts at points (N, 3), in [0, 1], against the next coarser level
    `outer`: d = the distance to the nearest of the level's counting faces (cascade_faces), in its
    cells; 0 for d <= 1, 1 for d >= 2, linear between (1 with no counting face). Within a cell of
    such a face the level's interpolation clamps to its edge cells and misses what the coarser
    level sees beyond it, so the coarser level is read there; the ramp over the next cell hides the
    seam. The node group computes the same (writeback.py)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.full(len(p), np.inf)
    for axis, side in cascade_faces(grid, outer):
        face = grid.upper[axis] if side > 0 else grid.origin[axis]
        d = np.minimum(d, side * (face - p[:, axis]))
    return np.clip(d / grid.cell_size - 1.0, 0.0, 1.0)


# How far beyond a level's box its light fades to 0, in its cells (bounds_fade).
OUTSIDE_FADE_CELLS = 1.0


def bounds_fade(grid: Grid, points: np.ndarray) -> np.ndarray:
    """How much of a level's light a point (N, 3) keeps, in [0, 1]: 1 inside the level's box, 0
    from OUTSIDE_FADE_CELLS cells beyond it, linear between in the distance d outside (the largest
    over the axes of how far the point lies past a face). Why: the volume holds no light beyond
    its bounds, and clamping to the edge cells would spread the edge's light over everything out
    there. Measured on plane_room (a room in 30 m of sunlit ground, bounds 0.5 m around it): the
    second bounce's rays meet the ground outside the grid, and reading the edge probes there made
    that bounce 6.7% brighter than Cycles' (the 2-bounce minus the 1-bounce render), the third
    11.0%; reading 0 outside took the second to -0.2%. The ramp over a cell keeps the light
    continuous at the bounds, as the cascade blend does between levels (cascade_weight). The node
    group and probe_lookup.glsl compute the same."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    outside = np.maximum(np.asarray(grid.origin) - p, p - np.asarray(grid.upper)).max(axis=1)
    return np.clip(1.0 - np.maximum(outside, 0.0) / (OUTSIDE_FADE_CELLS * grid.cell_size), 0.0, 1.0)


def irradiance_cpu(volume: np.ndarray, grid: Grid, points, normals) -> np.ndarray:
    p, n = _check_points(points, normals)
    a = interpolate(volume, grid, p + 0.5 * grid.cell_size * n)
    band1 = a[:, :, 3] * n[:, None, 0] + a[:, :, 1] * n[:, None, 1] + a[:, :, 2] * n[:, None, 2]
    e = irradiance_scale(grid) * (sh.COSINE_LOBE_BAND0 * a[:, :, 0] - sh.COSINE_LOBE_BAND1 * band1)
    e[~np.any(n != 0.0, axis=1)] = 0.0
    return np.maximum(e, 0.0).astype(np.float32)


def irradiance_gpu(gpu, volume_buffer, grid: Grid, points, normals) -> np.ndarray:
    p, n = _check_points(points, normals)
    count = len(p)
    if count == 0:
        return np.zeros((0, 3), dtype=np.float32)
    ctx = gpu.ctx
    data = np.zeros((count, 8), dtype=np.float32)
    data[:, 0:3] = p
    data[:, 4:7] = n
    inputs = ctx.buffer(data.tobytes())
    result = ctx.buffer(reserve=4 * 4 * count)
    prog = gpu.compute("lookup.comp")
    prog["grid_dims"].value = grid.dims
    prog["grid_origin"].value = tuple(grid.origin)
    prog["cell_size"].value = grid.cell_size
    prog["point_count"].value = count
    prog["irradiance_scale"].value = irradiance_scale(grid)
    prog["lobe"].value = (sh.COSINE_LOBE_BAND0, sh.COSINE_LOBE_BAND1)
    volume_buffer.bind_to_storage_buffer(0)
    inputs.bind_to_storage_buffer(1)
    result.bind_to_storage_buffer(2)
    groups = -(-count // 64)
    # Dispatch in slices: work-group counts per dimension are limited to 65535.
    for first in range(0, groups, 65535):
        prog["first_group"].value = first
        prog.run(min(65535, groups - first))
    out = np.frombuffer(result.read(), dtype=np.float32).reshape(count, 4)[:, :3].copy()
    inputs.release()
    result.release()
    return out


# --- transport 'rays': probes of incident radiance, read only where the surfaces allow ----------
# A shading point x (normal n) reads the 8 probes at the corners of its dual cell with trilinear
# weights w_i times a visibility weight v_i (visibility.py):
#   v_i = m_i * b_i * prod_j p_ij   (without plane_visibility; with it, below)
#   m_i   1 for a traced probe, 0 for one never traced (visibility.probe_mask);
#   b_i   = clamp((c_i - x) . n / TOLERANCE, 0, 1): the probe must lie in front of x's own surface
#         (a probe behind it, or on it, sees the other side);
#   p_ij  = 1 - a_j (1 - clamp(sgn(s_j(x)) s_j(c_i) / TOLERANCE, 0, 1)): for each plane j of the
#         dual cell, with x clearly on one side, the probe must be clearly on the same side; the
#         ramps make the weights continuous. How clearly: a_j = l_j clamp(|s_j(x)| / TOLERANCE - 1,
#         0, 1) + (1 - l_j) clamp(|s_j(x)| / (ANCHOR_RAMP TOLERANCE), 0, 1), l_j = clamp((|n . n_j|
#         - ON_PIECE_ALIGNMENT) / 0.2, 0, 1) (how much x's surface may be plane j's). A plane x may
#         lie on (its own surface, facing along it) drops nothing within the tolerance; a plane x's
#         surface crosses (a floor under a wall, facing across it) tells x's side from ANCHOR_RAMP
#         tolerances on. With the tolerance's ramp for both, a point on a floor within 2 tolerances
#         of a single-plane wall with sunlit ground outside read the probes outside (0.23 W/m^2
#         1 cm from the wall at 32^3, exact 0; the outer wall gets 0.45: tests/test_rays_transport.py).
#         An unused slot (s = 0) drops nothing.
# With plane_visibility (traced segments from each plane's surface piece to the dual cell's corner
# probes, visibility.py), a point on a piece uses the piece's traced fraction V_ji instead of the
# plane tests, which stand for the whole plane and so also drop probes past a free edge or a convex
# corner: with o_j = clamp(2 - 2 max(0, |s_j(x)| - tau_j) / TOLERANCE, 0, 1) clamp((|n . n_j| - 0.95)
# / 0.02, 0, 1) q_j (x on piece j: within half the tolerance of its surface, tau_j the piece's half
# thickness, visibility.py, facing along its normal to within 14-18 degrees, ON_PIECE_FACING, and on the same
# side of every other plane k as the piece's anchor: q_j = prod_k (1 - a'_k g_jk (1 - clamp(sgn(s_k(x))
# s_k(anchor_j) / TOLERANCE, 0, 1))), a'_k = clamp(|s_k(x)| / (ANCHOR_RAMP TOLERANCE), 0, 1), g_jk =
# clamp(2 |s_k(anchor_j)| / TOLERANCE - 1, 0, 1). A point on a ceiling where it meets a wall lies near
# the wall's plane too, a point on a cabinet 2 cm from a wall near the wall's, and a floor inside a
# room is coplanar with the ground outside it, but the wall's piece, or the ground's, sees the
# wall's other side. g_jk leaves out the planes the anchor lies on, the piece's own above all (and
# a coplanar piece's): without it a point a tenth of the tolerance off its own plane (a curved
# surface, which its plane stands for to within the tolerance; a point 1 mm under a ceiling at
# 0.31 m cells) counted as on no piece, and 2 cm from a single-plane wall the plane tests' ramps
# let the sunlit probes outside through: 0.90 W/m^2 where the exact light is 0.07, on the pieces
# 0.24 (tests/test_rays_transport.py). tau_j: the two faces of a slab wall thinner than a quarter
# cell are one piece, whose plane lies between them; without it a point on the inner face of a 5
# cm slab at 0.23 m cells, 2.7 tolerances off the piece's plane, counted as on no piece, and in a
# corner with more planes than a dual cell keeps (the ceiling's dropped) the plane tests read the
# sunlit probes outside (0.13 W/m^2 in a sealed room, exact 0; /tmp leak hunt of 2026-12-24, seed
# 0). g_jk is 0 out to half a tolerance: an anchor is a mean of
# samples and lies off its own plane by a little (1 mm below a floor merged with the ground 1 mm
# under it), and a g_jk of a few hundredths there left x 0.6% on no piece, enough plane tests to
# let the sunlit probes outside a room's corner into a reading whose visible weight was small
# (0.09 W/m^2 on the floor, exact 0); and it is 1 from one tolerance on: with a ramp out to 2, a
# point on a room's ceiling 2 mm from a slab wall counted 81% as on the ceiling's piece over the
# wall, 1.2 tolerances past the wall's inner face, whose merged outer layer sees the sunlit
# outside (0.15 W/m^2 in a sealed room, exact 0; /tmp leak hunt of 2026-12-24, seed 150). Those
# ramps are for planes parallel to the piece's: the bake moves an anchor a tolerance clear of the
# planes that cross its piece's (visibility._clear_of_crossing_planes: a strip of ground beside a
# wall had its anchor 0.6 tolerances from the wall). The ramp a'_k is ANCHOR_RAMP tolerances wide: light does
# change sides there, and at 0.1 a point on a floor 5 mm from a single-plane wall counted 22% as on
# the sunlit ground's piece outside it at 1.3 m cells (0.17 W/m^2, exact 0).
# o = min(1, sum_j o_j),
#   v'_i = b_i (o sum_j o_j V_ji / sum_j o_j + (1 - o) prod_j p_ij).
# Only visible probes count (a hidden probe adds nothing, not even a little: through a wall a
# little is a leak). With V = sum_i w_i m_i v'_i (the visible weight), W = sum_i w_i m_i (the
# traced probes') and alpha = min(1, V / (FALLBACK W)):
#   E(x, n) = (alpha + kappa) sum_i u_i E_i(n) / sum_i u_i,  u_i = w_i m_i (v'_i + kappa b_i f_i),
#   kappa = (1 - alpha) (1 - o).
# Where the visible probes hold at least FALLBACK of the traced weight (alpha = 1) only they count.
# Where they hold less, two cases differ by what says the probes are hidden:
# - x on a surface piece (o = 1): the piece's traced segments. Then x is shut off from the light
#   (a gap narrower than a cell, such as behind a cabinet 2 cm from its wall, where every probe
#   lies through a surface) and E fades to 0 with the visible weight (kappa = 0), which keeps it
#   continuous.
# - x on no piece (o = 0): only the plane tests, which stand for whole planes and so also drop the
#   probes past every convex edge. On a detail narrower than a cell with more faces than a dual
#   cell keeps pieces (a column's shaft, a baluster, a plinth beside a slab) they drop all 8; such
#   a point is in the open, so it reads the probes in front of its own surface (b_i), blended in as
#   the visible weight falls (kappa -> 1). Measured on the atrium at Final (one bounce, 2.3% of its
#   pixels read 0 where Cycles has 0.5-21x the mean indirect light): relative RMSE 39.0% -> 29.6%,
#   bias -7.7% -> -0.4%; no other sample scene changed by 0.05%. But a point on a surface whose
#   piece the dual cell did not keep may also lie in a corner of a room, and there the probes in
#   front of it include those through a wall. So the fallback keeps the test of each plane j that
#   crosses x's surface, for the probes on the side of that surface where j's piece is:
#   f_i = prod_j (1 - a_j (1 - clamp(sgn(s_j(x)) s_j(c_i) / TOLERANCE, 0, 1)) e_ij),
#   e_ij = clamp(1 + rho_j n . (c_i - x) / TOLERANCE, 0, 1), rho_j = clamp(d_j / (ANCHOR_RAMP
#   TOLERANCE), -1, 1) - PARALLEL_LEFT_OUT l_j: the sign of d_j = n . (anchor_j - x) (0 for an
#   anchor on x's plane, which so keeps the test), less a large number for a plane parallel to x's
#   surface; and rho_j is at least 1 where piece j closes the side of its plane that x is not on
#   (z_j = 1: it sees less than half the corner probes on that side, visibility.closed_sides):
#   rho_j = max(that, (PARALLEL_LEFT_OUT + 2) z_j - PARALLEL_LEFT_OUT - 1) (_fallback_sides).
#   A column's other faces lie behind the face x is on, so they pass the probes in front
#   of it (past their edges); a wall standing on the floor x is on rises in front of it and stops
#   the probes beyond it. A piece that closes its far side stops the probes beyond it wherever its
#   anchor lies: a slab ceiling's inner face whose anchor lay in the top of the wall x is on (the
#   ceiling runs on over the wall), or across a room's concave corner, behind x's surface, let a
#   point on that wall 2 mm under the ceiling read the sunlit probe over the roof (34% of a wall
#   facing the sunlit ground; `python -m tools.accuracy.leaks --shape l_plan --rotated`, seed 51).
#   Rooms that leak of 100 (tools.accuracy.leaks), before / with z_j: turned L plans 11 / 4,
#   turned partitions 5 / 0, turned doors 5 / 0, turned boxes 1 / 0, gables 12 / 6, turned gables
#   16 / 5; the axis-aligned shapes stay at 0. Tried: each probe's own V_ji instead of a side's
#   (e_ij -> 1 - (1 - e_ij) V_ji): 3 / 0 / 0 / 0 / 5 / 5, but its 32 more texels per shading
#   point ran Cycles' SVM stack out at one level on Blender 4.2 and at two on 5.0.
#   A plane parallel to x's surface (l_j = 1: a ceiling over a floor) is left out, as before,
#   for the probes more than 1/PARALLEL_LEFT_OUT of a tolerance in front of x (only those count,
#   b_i): whether its piece reaches over x is what x's plane cannot tell (unless it closes its far
#   side: z_j keeps its test too). Measured
#   (`python -m tools.accuracy.leaks`): turned rooms (`--rotated --seeds 0:100`) 24 of 100 leaked,
#   now 1 (seed 23, a probe 0.1 mm inside a wall that saw through it: probes.ON_SURFACE mends it,
#   and then none leaks); axis-aligned ones (0:300) and the add-on's
#   defaults (--planned, 0:40) stay at 0; the one speck in the sealed_room sample scene (0.23 W/m^2
#   on the floor behind a cabinet) went to 0; atrium at Final 26.8% -> 27.3% (with the parallel
#   planes' tests too: 29.6%), plane_room 9.8% -> 9.5%, the other sample scenes unchanged (/tmp
#   script of 2026-12-24). Tried and left: testing where the segment x -> c_i crosses plane j
#   against every other plane of the dual cell (K^2 per probe, as the pieces' side tests do for x):
#   4 of the 100 turned rooms leaked (where a wall's kept piece was the part inside another wall),
#   and its node group outgrew EEVEE's uniform block at 2 levels; n . (y - x) at that crossing y
#   instead of at the probe: the same numbers. The node group computes rho_j once per plane and two
#   nodes per corner and plane group: more ran Cycles' SVM stack out at 2 levels (nodelookup.py).
# TOLERANCE (0.05) is in cells: planes stand for curved surfaces to within it (a radius of 5 cells
# bends away from its tangent plane by 0.01 cell across half a cell), and float32 positions hold
# it. It and ANCHOR_RAMP (0.01 tolerances) are defined in visibility.py, whose bake clears the
# pieces' anchors of crossing planes by a tolerance.
FALLBACK = 1e-2
# |n . n_j| from which x starts to count as on piece j, and from which fully (about 18 and 14
# degrees). Why so close: where two planes meet at a shallow angle (the two slopes of a gable roof
# at its ridge, 10-20 degrees each), a point within a tolerance of both counted fully as on both
# pieces with the plane tests' ramp (0.7 to 0.9, 26-46 degrees), and the other slope's piece, a
# single plane, sees the sunlit probes over the roof from its outer side: 288% of a wall facing the
# sunlit ground under the ridge of a sealed room (`python -m tools.accuracy.leaks --shape gable`,
# seed 8). A plane group's normals agree to about 10 degrees (visibility.NORMAL_STEP), so a point
# on a curved surface still counts as on its piece.
ON_PIECE_FACING = (0.95, 0.97)
ON_PIECE_ALIGNMENT = 0.7  # |n . n_j| from which x's surface may be plane j's for the plane tests, l_j (full at 0.9)
PARALLEL_LEFT_OUT = 100.0  # the fallback leaves out a plane parallel to x's surface for probes 0.01 tolerances in front of x


def _fallback_sides(anchor_ahead, closed_far, along, tolerance) -> np.ndarray:
    """rho_j (K, N) of the fallback's tests (the comment above): max(clamp(d_j / (ANCHOR_RAMP
    TOLERANCE), -1, 1) - PARALLEL_LEFT_OUT l_j, (PARALLEL_LEFT_OUT + 2) z_j - PARALLEL_LEFT_OUT
    - 1), anchor_ahead d_j, closed_far z_j (0 or 1), along l_j: rho_j >= 1 where z_j = 1, and the
    first term (never below -PARALLEL_LEFT_OUT - 1) where z_j = 0."""
    rho = np.clip(anchor_ahead / (ANCHOR_RAMP * tolerance), -1.0, 1.0) - PARALLEL_LEFT_OUT * along
    return np.maximum(rho, (PARALLEL_LEFT_OUT + 2.0) * closed_far - PARALLEL_LEFT_OUT - 1.0)


def _fallback_tests(dropped, rho, ahead_c, tolerance) -> np.ndarray:
    """f_i (N,) of one corner probe c (the comment above): prod_j (1 - a_j (1 - clamp(sgn(s_j(x))
    s_j(c) / TOLERANCE, 0, 1)) clamp(1 + rho_j n . (c - x) / TOLERANCE, 0, 1)); dropped (K, N) is
    a_j (1 - clamp(...)), what plane j's test takes from the probe, rho (K, N) _fallback_sides,
    ahead_c (N,) n . (c - x)."""
    return np.prod(1.0 - dropped * np.clip(1.0 + rho * ahead_c[None] / tolerance, 0.0, 1.0), axis=0)


def probe_irradiance_cpu(radiance_sh: np.ndarray, probe_mask: np.ndarray, planes: np.ndarray, grid: Grid, points, normals,
                         plane_visibility: np.ndarray | None = None, anchors: np.ndarray | None = None,
                         corner_visibility: np.ndarray | None = None, region: np.ndarray | None = None,
                         probe_ids: np.ndarray | None = None) -> np.ndarray:
    """Indirect irradiance (N, 3) float32 from probes: radiance_sh (3, 9, nz, ny, nx) incident
    radiance SH (sh.SH9_ORDER), probe_mask (nz, ny, nx), planes (K, 4, dz, dy, dx), and
    plane_visibility (K, 8, dz, dy, dx) with anchors (K, 4, dz, dy, dx), or None, of
    visibility.analyse; the weights above. `corner_visibility` (N, 8), in [0, 1], replaces each corner's
    visibility v'_i (corner c picks the upper probe along axis k where bit k of c is set) and so
    counts the point as on a piece (kappa = (1 - alpha) (1 - o) with o = 1):
    the accuracy tool passes the segments it traced from each point to its corner probes, to
    measure what the baked visibility loses against exact visibility (tools.accuracy.limits).
    A sparse level (refine.py) stores only some dual cells and probes: `region`, the sorted flat
    indices of its dual cells, whose columns planes, plane_visibility and anchors hold ((K, 4, M)
    and so on), and `probe_ids`, the sorted flat indices of its probes, whose columns radiance_sh
    (3, 9, Q) and probe_mask (Q,) hold. A dual cell outside the region has no planes and a probe
    outside probe_ids counts as never traced."""
    from .visibility import dual_cell, dual_centre, dual_dims, sparse_columns

    p, n = _check_points(points, normals)
    h = grid.cell_size
    tolerance = TOLERANCE * h
    dims = np.asarray(grid.dims)
    u = np.clip((p - np.asarray(grid.origin)) / h - 0.5, 0.0, dims - 1)
    i0 = dual_cell(grid, p)
    f = u - i0
    if region is None:
        def per_dual_cell(data):  # (K, c, dz, dy, dx) -> (K, c, N)
            return data[:, :, i0[:, 2], i0[:, 1], i0[:, 0]].astype(np.float64)
    else:
        ddims = dual_dims(grid)
        column, stored = sparse_columns(region, i0[:, 0] + ddims[0] * (i0[:, 1] + ddims[1] * i0[:, 2]))

        def per_dual_cell(data):  # (K, c, M) -> (K, c, N); 0 outside the region (no planes, no pieces)
            return np.where(stored, data[:, :, column].astype(np.float64), 0.0)
    plane = per_dual_cell(planes)  # (K, 4, N)
    centre = dual_centre(grid, i0)
    side_x = np.einsum("kjn,nj->kn", plane[:, :3], p - centre) + plane[:, 3]
    facing = np.abs(np.einsum("kjn,nj->kn", plane[:, :3], n))
    along = np.clip((facing - ON_PIECE_ALIGNMENT) / 0.2, 0.0, 1.0)  # (K, N): how much x's surface may be plane k's
    sharp = np.clip(np.abs(side_x) / (ANCHOR_RAMP * tolerance), 0.0, 1.0)
    a = along * np.clip(np.abs(side_x) / tolerance - 1.0, 0.0, 1.0) + (1.0 - along) * sharp
    sign_x = np.sign(side_x)
    if plane_visibility is not None:
        used = np.any(plane[:, :3] != 0.0, axis=1)  # (K, N)
        anchor = per_dual_cell(anchors) if anchors is not None else None  # (K, 4, N): from the centre, and the half thickness
        if anchor is not None:
            half_thickness, closed_positive, closed_negative = unpack_anchor_w(anchor[:, 3], h)
        off_piece = np.abs(side_x) if anchor is None else np.maximum(np.abs(side_x) - half_thickness, 0.0)
        facing_piece = np.clip((facing - ON_PIECE_FACING[0]) / (ON_PIECE_FACING[1] - ON_PIECE_FACING[0]), 0.0, 1.0)
        on = used * np.clip(2.0 - 2.0 * off_piece / tolerance, 0.0, 1.0) * facing_piece
        if anchor is not None:
            side_anchor = np.einsum("kjn,mjn->mkn", plane[:, :3], anchor[:, :3]) + plane[None, :, 3]  # (piece m, plane k, N)
            anchor_ahead = np.einsum("kjn,nj->kn", anchor[:, :3], n) - np.einsum("nj,nj->n", p - centre, n)[None]  # n . (anchor_j - x)
            # z_j: piece j closes the side of its plane that x does not lie on
            rho = _fallback_sides(anchor_ahead, np.where(sign_x > 0.0, closed_negative, closed_positive), along, tolerance)
            same_side = np.clip(sign_x[None] * side_anchor / tolerance, 0.0, 1.0)
            apart = np.clip(2.0 * np.abs(side_anchor) / tolerance - 1.0, 0.0, 1.0)  # g_jk
            on = on * np.prod(1.0 - sharp[None] * apart * (1.0 - same_side), axis=1)
        on_total = on.sum(axis=0)
        on_share = np.minimum(on_total, 1.0)
        traced = per_dual_cell(plane_visibility)  # (K, 8, N); unused slots weigh nothing (on = 0)
        piece = np.einsum("kn,kcn->cn", on, traced) / np.maximum(on_total, 1e-30)  # (8, N)
    basis = sh.irradiance_basis(n)  # (N, 9)
    flat_sh = radiance_sh.reshape(3, 9, -1)
    flat_mask = probe_mask.reshape(-1).astype(np.float64)
    nx, ny = int(dims[0]), int(dims[1])
    corners = []
    for corner in range(8):
        pick = np.array([(corner >> k) & 1 for k in range(3)])
        c_index = np.minimum(i0 + pick, dims - 1)
        w = np.prod(np.where(pick, f, 1.0 - f), axis=1)
        c = np.asarray(grid.origin) + (c_index + 0.5) * h
        flat = c_index[:, 0] + nx * (c_index[:, 1] + ny * c_index[:, 2])
        if probe_ids is not None:
            flat, stored_probe = sparse_columns(probe_ids, flat)
            mask_here = flat_mask[flat] * stored_probe
        else:
            mask_here = flat_mask[flat]
        ahead_c = np.einsum("ij,ij->i", c - p, n)  # n . (c - x)
        v = np.clip(ahead_c / tolerance, 0.0, 1.0)  # b_i
        side_c = np.einsum("kjn,nj->kn", plane[:, :3], c - centre) + plane[:, 3]
        dropped = a * (1.0 - np.clip(sign_x * side_c / tolerance, 0.0, 1.0))
        tests = np.prod(1.0 - dropped, axis=0)
        fallback_v = v  # b_i f_i
        if plane_visibility is not None:
            if anchor is not None:
                fallback_v = v * _fallback_tests(dropped, rho, ahead_c, tolerance)
            tests = on_share * piece[corner] + (1.0 - on_share) * tests
        if corner_visibility is not None:
            tests = np.asarray(corner_visibility, dtype=np.float64)[:, corner]
        corners.append((w * mask_here, fallback_v, v * tests, flat))
    visible = sum(wm * seen for wm, _, seen, _ in corners)
    traced = sum(wm for wm, _, _, _ in corners)
    alpha = np.minimum(np.divide(visible, FALLBACK * traced, out=np.zeros_like(visible), where=traced > 0.0), 1.0)
    # How much x counts as on a piece for the fallback: traced visibility (corner_visibility) is
    # exact, so a point it shuts off from every probe reads 0, as one on a piece does.
    on_piece = 1.0 if corner_visibility is not None else on_share if plane_visibility is not None else 0.0
    kappa = (1.0 - alpha) * (1.0 - on_piece)
    total = np.zeros((len(p), 3))
    weight = np.zeros(len(p))
    for wm, back, seen, flat in corners:
        u_i = wm * (seen + kappa * back)
        total += u_i[:, None] * np.einsum("cjn,nj->nc", flat_sh[:, :, flat], basis)
        weight += u_i
    e = np.divide(total * (alpha + kappa)[:, None], weight[:, None], out=np.zeros_like(total), where=weight[:, None] > 0.0)
    e[~np.any(n != 0.0, axis=1)] = 0.0
    return np.maximum(e, 0.0).astype(np.float32)


# --- a volume's own lookup ----------------------------------------------------------------------


def intensity_to_radiance(intensity_sh: np.ndarray, grid: Grid) -> np.ndarray:
    """The 'lpv' transport's accumulated intensity A (3, 4, ...; band 0-1 over the direction light
    travels) as incident radiance SH9 (3, 9, ...; over the direction it arrives from): L = <1/P> A
    / h^2 (irradiance_scale), band 1 negated (light arriving from w travels along -w), band 2 zero.
    offset_irradiance_cpu of the result is irradiance_cpu of A."""
    scale = np.float32(irradiance_scale(grid))
    a = np.asarray(intensity_sh, dtype=np.float32)
    out = np.zeros((3, 9) + a.shape[2:], dtype=np.float32)
    out[:, 0] = a[:, 0] * scale
    out[:, 1:4] = a[:, 1:4] * -scale
    return out


def offset_irradiance_cpu(radiance_sh: np.ndarray, grid: Grid, points, normals) -> np.ndarray:
    """The classic lookup on incident radiance SH9: trilinear between cell centres at the point
    moved half a cell along its normal, E = sum_lm A_l L_lm Y_lm(n), clamped at 0."""
    p, n = _check_points(points, normals)
    coefficients = interpolate(radiance_sh, grid, p + 0.5 * grid.cell_size * n)  # (N, 3, 9)
    e = np.einsum("ncj,nj->nc", coefficients, sh.irradiance_basis(n))
    e[~np.any(n != 0.0, axis=1)] = 0.0
    return np.maximum(e, 0.0).astype(np.float32)


def volume_irradiance_cpu(volume, points, normals, corner_visibility: np.ndarray | None = None) -> np.ndarray:
    """Irradiance (N, 3) float32 from one level of a LightVolume, with its own lookup: 'visible'
    (probe_irradiance_cpu, with its corner_visibility when given) or 'offset' (irradiance_cpu of
    its intensity where it has it, which is what offset_irradiance_cpu of its radiance gives),
    faded to 0 beyond the level's box (bounds_fade)."""
    e = _level_irradiance_cpu(volume, points, normals, corner_visibility)
    return (e * bounds_fade(volume.grid, points)[:, None]).astype(np.float32)


def _level_irradiance_cpu(volume, points, normals, corner_visibility) -> np.ndarray:
    if corner_visibility is not None and volume.lookup != "visible":
        raise ValueError(f"corner_visibility is for the 'visible' lookup, not {volume.lookup!r}")
    if volume.lookup == "visible":
        mask = volume.probe_mask if volume.probe_mask is not None else np.ones(volume.grid.shape_zyx, dtype=bool)
        planes = volume.planes
        if planes is None:
            dual = tuple(int(n) for n in np.maximum(np.asarray(volume.grid.shape_zyx) - 1, 1))
            planes = np.zeros((1, 4) + dual, dtype=np.float32)
        return probe_irradiance_cpu(volume.radiance_sh, mask, planes, volume.grid, points, normals, volume.plane_visibility,
                                    volume.anchors, corner_visibility)
    if volume.intensity_sh is not None:
        return irradiance_cpu(volume.intensity_sh, volume.grid, points, normals)
    return offset_irradiance_cpu(volume.radiance_sh, volume.grid, points, normals)
