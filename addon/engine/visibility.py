"""Which probes a shading point may read (transport 'rays'), from the surfaces themselves.

A shading point x reads the 8 probes at the corners of its dual cell: the cube between 8 cell
centres that holds x (dual_cell). The light a probe holds is what it sees from its centre, so x
may use a probe only if the segment from x to it is free; that segment lies inside the dual cell,
so only the surfaces inside the dual cell can block it. What the lookup needs of them is baked per
dual cell, from samples on the triangles (occlusion.sample_points, at most half a cell apart):

- probe_mask (nz, ny, nx): the probes that some shading point can read, the corners of every dual
  cell that holds a surface. Only these are traced (probes.py); the lookup weighs the others 0, so
  a point outside the baked region never mixes in an unbaked, black probe.
- pieces: up to PIECES_PER_DUAL_CELL pieces of surface per dual cell. Samples are first
  grouped by plane (normal to about 10 degrees, offset to a quarter of a cell, so coplanar
  triangles are one plane and the two faces of a wall thinner than a quarter cell are one too),
  and PIECES_PER_DUAL_CELL planes of the dual cell kept (slots.py: each direction's largest
  first); then each plane's samples are split by the side of the other kept planes they lie on,
  so that a floor inside a room and the ground outside it, coplanar but on either side of a
  wall, are two pieces, and slots.select keeps PIECES_PER_DUAL_CELL of them. Per piece:
    planes (K, 4, dz, dy, dx): (nx, ny, nz, d) of its plane, s(y) = n . (y - centre) + d with
      `centre` the dual cell's centre and |n| = 1 (an unused slot is 0);
    anchors (K, 4, dz, dy, dx): the mean of its samples, from the dual cell's centre (metres),
      and the piece's half thickness: the largest distance of its samples from its plane (a
      plane group holds every surface within a quarter cell of its plane: both faces of a slab
      wall thinner than that, a floor laid over the ground), with the sides of its plane that
      the piece closes packed into the same number (closed_sides, pack_anchor_w);
    plane_visibility (K, 8, dz, dy, dx): from samples spread over the piece, the fraction of free
      segments to each of the 8 corner probes (Embree rays, each leaving the surface on the side
      the probe is on), corners in the lookup's order (x fastest).

The lookup (lookup.probe_irradiance_cpu) takes a point on a piece (on its plane, facing along its
normal, and on the same side of the other planes as the piece's anchor) to see the probes that
the piece sees; a point on no piece drops a probe that one of the planes separates from it. The
back-face test (the probe in front of the point's own surface) applies to both."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from . import occlusion, slots
from .grid import Grid
from .slots import LAYER_ALIGNMENT, rank_in_group, run_starts

PIECES_PER_DUAL_CELL = 4
ANCHOR_WIDTH = 4  # a piece's anchor (x, y, z) and its half thickness
PLANES_PER_DUAL_CELL = PIECES_PER_DUAL_CELL  # one plane per piece (several pieces may share one)
# Normals are grouped on a grid of 1/NORMAL_STEP per component (steps of about 10 degrees), with the
# largest component made positive: the two sides of a plane are one group.
NORMAL_STEP = 6.0
# Offsets (along the normal, from the dual cell's centre) are grouped by this fraction of a cell.
OFFSET_STEP = 0.25
# Surface samples half a cell apart at most: four or more per dual cell a surface crosses.
SAMPLE_EDGE = 0.5
SAMPLE_CHUNK = 1 << 18  # samples analysed at once (memory_bytes)
# A sample counts as on the far side of another plane of its dual cell only beyond this distance
# from it (cells): samples on a plane (where two pieces meet) stay with the piece they belong to.
SIDE_MARGIN = 0.05
# Samples per piece (on average, at random over it) whose rays to the 8 corner probes give
# plane_visibility: a piece holds about 8 per square cell (sub-triangles of SAMPLE_EDGE cells).
VISIBILITY_SAMPLES = 8
# The lookup's tolerance and sharp ramp (lookup.py's comment block says why these values), in
# cells: the bake clears anchors of the planes crossing their piece's by TOLERANCE
# (_clear_of_crossing_planes), so they are defined here, with the pieces.
TOLERANCE = 0.05
ANCHOR_RAMP = 0.01  # x's distance to a plane (in TOLERANCEs) from which its side decides which piece x is on
# A piece closes a side of its plane where it sees less than this share of the corner probes on
# it (closed_sides). Measured on the leak hunts (`python -m tools.accuracy.leaks --shape S
# --rotated` and gable rooms; rooms that leak of 100, l_plan turned / gable / gable turned /
# partition turned): closed only where it sees none of them 6 / 10 / 11 / 2, below half 4 / 6 / 5 /
# 0, below three quarters 3 / 5 / 5 / 0 but the atrium at Final 29.5% against 28.4% (docs/accuracy.md).
CLOSED_SIDE_SEEN = 0.5
# The flags' step in an anchor's fourth component (pack_anchor_w), in cells: more than twice any
# half thickness (a plane group's layers lie within MERGE_DISTANCE + OFFSET_STEP of its plane).
CLOSED_SIDE_STEP = 4.0


@dataclass
class SurfaceData:
    probe_mask: np.ndarray  # bool (nz, ny, nx)
    planes: np.ndarray  # float32 (K, 4, dz, dy, dx)
    dropped_planes: int  # pieces beyond PIECES_PER_DUAL_CELL in some dual cell (the smallest)
    samples: int
    plane_visibility: Optional[np.ndarray] = None  # float32 (K, 8, dz, dy, dx); None: not traced (no Embree)
    anchors: Optional[np.ndarray] = None  # float32 (K, 4, dz, dy, dx): anchor (3) and half thickness
    # Analysed over a region (first_pass's `region`): its sorted flat dual-cell indices (M,), and
    # planes, anchors and plane_visibility hold one column per region cell: (K, 4, M) and so on.
    region: Optional[np.ndarray] = None


def dual_dims(grid: Grid) -> np.ndarray:
    """Dual cells per axis: one fewer than cells (at least one)."""
    return np.maximum(np.asarray(grid.dims) - 1, 1)


def dual_cell(grid: Grid, points: np.ndarray) -> np.ndarray:
    """The dual cell (i, j, k) that the lookup reads for each point (N, 3): floor of the position
    in cell-centre units, clamped, as lookup.interpolation does (points outside the grid read its
    edge)."""
    u = (np.asarray(points, dtype=np.float64) - np.asarray(grid.origin)) / grid.cell_size - 0.5
    dims = np.asarray(grid.dims)
    u = np.clip(u, 0.0, dims - 1)
    return np.minimum(np.floor(u).astype(np.int64), np.maximum(dims - 2, 0))


def dual_centre(grid: Grid, cells: np.ndarray) -> np.ndarray:
    """Centre of dual cells (N, 3) in metres (the middle of its 8 probes; for a grid one cell
    thick along an axis, that cell's centre)."""
    dims = np.asarray(grid.dims)
    offset = np.where(dims > 1, 1.0, 0.5)
    return np.asarray(grid.origin) + (np.asarray(cells) + offset) * grid.cell_size


def _unflat(grid: Grid, flat: np.ndarray) -> np.ndarray:
    """The dual cells (N, 3) of flat dual-cell indices (x fastest, as _placements numbers them)."""
    ddims = dual_dims(grid)
    return np.stack([flat % ddims[0], (flat // ddims[0]) % ddims[1], flat // (ddims[0] * ddims[1])], axis=1)


# The 8 corners of a dual cell as (x, y, z) offsets of 0 or 1, x fastest (the lookup's order).
CORNER_BITS = np.array([[(corner >> a) & 1 for a in range(3)] for corner in range(8)], dtype=np.int64)


def _placements(grid: Grid, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sample index, dual cell (N, 3), flat dual cell (N,)) for every distinct dual cell of each
    sample and of the points half a sample spacing from it along each axis: a surface counts in
    every dual cell it crosses, also where it crosses only a sliver between its samples (a wall's
    top 0.1 cell below the ceiling's dual cell boundary), so a point on that sliver finds its own
    piece there. A sample's placements come in increasing flat index.

    The 8 shifted points' dual cells take, along each axis, the cell of the point shifted down or
    up: half a sample spacing is a quarter cell, so the two differ by at most one. Two lookups
    (dual_cell at -shift and +shift) give the lower cell and a step of 0 or 1 per axis; a corner
    whose shift is up along an axis with no step is a copy of one below it."""
    shift = 0.5 * SAMPLE_EDGE * grid.cell_size
    lower = dual_cell(grid, points - shift)
    step = dual_cell(grid, points + shift) - lower  # (S, 3), 0 or 1
    ddims = dual_dims(grid)
    stride = np.array([1, ddims[0], ddims[0] * ddims[1]], dtype=np.int64)
    up = CORNER_BITS  # (8, 3), x fastest: increasing flat index within each sample
    flats = (lower @ stride)[:, None] + (step * stride) @ up.T  # (S, 8); small matrices, int64
    has_step = step.astype(bool)
    distinct = ((up[None, :, 0] == 0) | has_step[:, None, 0]) & ((up[None, :, 1] == 0) | has_step[:, None, 1]) \
        & ((up[None, :, 2] == 0) | has_step[:, None, 2])
    sample, corner = np.nonzero(distinct)
    return sample, lower[sample] + step[sample] * up[corner], flats[sample, corner]


def sparse_columns(ids: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the column of each flat index in the sorted `ids`, whether it is there): how a sparse
    level's arrays, one column per id, are indexed (a region's dual cells, a level's probes)."""
    column = np.minimum(np.searchsorted(ids, flat), max(len(ids) - 1, 0))
    return column, (ids[column] == flat) if len(ids) else np.zeros(len(flat), dtype=bool)


def _placements_in(grid: Grid, points: np.ndarray, region: Optional[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """_placements, with `region` (sorted flat dual-cell indices, or None for every dual cell):
    only the placements in the region, each with its cell's index in the region instead of its
    flat index (the column of the analysis' arrays)."""
    sample, cell, flat = _placements(grid, points)
    if region is None:
        return sample, cell, flat
    column, inside = sparse_columns(region, flat)
    return sample[inside], cell[inside], column[inside]


def _oriented(prepared, tri: np.ndarray) -> np.ndarray:
    """The samples' triangle normals with their largest component made positive (one orientation per plane)."""
    normal = prepared.normal[tri]
    largest = np.take_along_axis(normal, np.argmax(np.abs(normal), axis=1)[:, None], axis=1)
    return normal * np.where(largest < 0.0, -1.0, 1.0)


def analyse(triangles: np.ndarray, grid: Grid, region: Optional[np.ndarray] = None, sampled: Optional[np.ndarray] = None) -> SurfaceData:
    """The probe mask and the dual cells' pieces of `triangles` (T, 3, 3) on `grid` (module
    docstring). Three passes over the samples: planes, pieces, the pieces' visibility (the last
    only where Embree is available). first_pass says what `region` and `sampled` restrict."""
    return first_pass(triangles, grid, region, sampled).finish()


@dataclass
class FirstPass:
    """Pass 1's result: what the probe gather needs (the probe mask) before passes 2 and 3, which
    finish() runs (the bake runs them beside the gather: bake._bake_rays)."""

    triangles: np.ndarray
    grid: Grid
    prepared: object  # occlusion.prepare_triangles
    occupied: Optional[np.ndarray]  # bool (D,); None: no triangle
    plane_keys: tuple
    plane_of_cell: Optional[np.ndarray]
    count: int
    probe_mask: np.ndarray  # bool (nz, ny, nx), from occupied
    region: Optional[np.ndarray] = None  # sorted flat dual-cell indices (first_pass); None: every dual cell

    def finish(self) -> SurfaceData:
        """Passes 2 and 3: the pieces, their anchors and their traced visibility."""
        grid, region = self.grid, self.region
        ddims = dual_dims(grid)
        D = int(np.prod(ddims)) if region is None else len(region)
        K = PIECES_PER_DUAL_CELL

        def columns(per_cell: np.ndarray) -> np.ndarray:  # (D, K, c) -> (K, c, dz, dy, dx), or (K, c, M) over a region
            shape = (D,) if region is not None else (ddims[2], ddims[1], ddims[0])
            return np.ascontiguousarray(np.moveaxis(per_cell.reshape(shape + per_cell.shape[1:]), (-2, -1), (0, 1)))

        if self.occupied is None:
            return SurfaceData(self.probe_mask, columns(np.zeros((D, K, 4), np.float32)), 0, 0, columns(np.ones((D, K, 8), np.float32)),
                               columns(np.zeros((D, K, ANCHOR_WIDTH), np.float32)), region)
        pieces = _pieces(self.prepared, grid, self.plane_keys, self.plane_of_cell, region)
        traced = _piece_visibility(self.triangles, grid, pieces, region) if tracer_available() else None
        kept, rank = slots.select(pieces, traced, slots.inside_slabs(pieces, self.plane_of_cell, grid.cell_size), K)
        cell = pieces.cell[kept]
        planes = np.zeros((D, K, 4), dtype=np.float32)
        anchors = np.zeros((D, K, ANCHOR_WIDTH), dtype=np.float32)
        planes[cell, rank] = self.plane_of_cell[cell, pieces.plane[kept]]
        anchors[cell, rank, :3] = pieces.anchor[kept]
        anchors[cell, rank, 3] = pieces.half_thickness[kept]
        _clear_of_crossing_planes(planes, anchors, TOLERANCE * grid.cell_size)
        visibility = None
        if traced is not None:
            visibility = np.ones((D, K, 8), dtype=np.float32)
            visibility[cell, rank] = traced[kept]
            anchors[..., 3] = pack_anchor_w(anchors[..., 3], closed_sides(grid, planes, visibility), grid.cell_size)
            visibility = columns(visibility)
        return SurfaceData(self.probe_mask, columns(planes), len(pieces.key) - len(kept), self.count, visibility, columns(anchors), region)


def closed_sides(grid: Grid, planes: np.ndarray, visibility: np.ndarray) -> np.ndarray:
    """Which sides of each piece's plane it closes, int (D, K): bit 0 its positive side, bit 1 its
    negative side, from planes (D, K, 4) and traced visibility (D, K, 8): a side is closed where
    the piece sees less than CLOSED_SIDE_SEEN of the dual cell's corner probes on it (the mean of
    its visibility of them; a side with no corner probe is not). The inner face of a slab ceiling
    closes its upper side (its other face is over it), a single-plane ceiling under the open sky
    does not; the part of a ceiling that runs on over a wall's top sees nothing above it either.
    The lookup's fallback keeps the test of a plane whose piece closes the side a probe is on,
    whatever side of x's surface its anchor lies (lookup._fallback_sides)."""
    dims = np.asarray(grid.dims)
    corner = np.where(dims > 1, CORNER_BITS - 0.5, 0.0) * grid.cell_size  # (8, 3): the corner probes from the dual cell's centre
    side = np.einsum("dkj,cj->dkc", planes[..., :3].astype(np.float64), corner) + planes[..., 3:4]  # (D, K, 8)
    flags = np.zeros(planes.shape[:2], dtype=np.int64)
    for bit, on_side in enumerate((side > 0.0, side < 0.0)):
        count = on_side.sum(axis=2)
        seen = np.divide((visibility * on_side).sum(axis=2), count, out=np.ones(count.shape), where=count > 0)
        flags |= (seen < CLOSED_SIDE_SEEN).astype(np.int64) << bit
    return flags


def pack_anchor_w(half_thickness: np.ndarray, flags: np.ndarray, h: float) -> np.ndarray:
    """An anchor's fourth component: the piece's half thickness plus CLOSED_SIDE_STEP cells times
    its closed_sides flags (unpack_anchor_w reads them back). The lookups read a piece's anchor
    as four numbers (a texel of the planes image, 4 words of the GPU buffer), so the flags share
    the half thickness's number, which is less than a cell."""
    return (np.minimum(half_thickness, 0.5 * CLOSED_SIDE_STEP * h) + CLOSED_SIDE_STEP * h * flags).astype(np.float32)


def unpack_anchor_w(w: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(half thickness, positive side closed, negative side closed) of anchors' fourth components
    (pack_anchor_w; an anchor saved before the flags holds its half thickness alone: none closed)."""
    # A quarter step up: the half thickness is at most half a step, and a float32 w of flags
    # times the step with no thickness may round to just under it.
    flags = np.floor(np.asarray(w, dtype=np.float64) / (CLOSED_SIDE_STEP * h) + 0.25)
    negative = np.floor(0.5 * flags)
    return np.maximum(w - flags * CLOSED_SIDE_STEP * h, 0.0), flags - 2.0 * negative, negative


def _clear_of_crossing_planes(planes: np.ndarray, anchors: np.ndarray, tolerance: float) -> None:
    """Move each piece's anchor (anchors (D, K, 4), in place) within its plane (planes (D, K, 4)) to
    a tolerance from every other plane of its dual cell that crosses its own (|n_j . n_k| < LAYER_ALIGNMENT),
    on the side it lies on, where it lies between ANCHOR_RAMP tolerances and one tolerance from it.
    Why: the lookup reads a piece's side of plane k from its anchor with a ramp over a tolerance
    (g_jk, lookup.py), right for a plane parallel to the piece's (an anchor is a mean of samples
    and lies a little off its own plane); but a piece may be a strip of ground beside a wall, with
    its anchor near the wall's plane, and then a floor point inside counted 36% as on that strip
    and read the sunlit probe it sees (0.32 W/m^2 in a turned sealed room, exact 0: `python -m
    tools.accuracy.leaks --rotated`, seed 91). Moved, its side of the wall is clear. An anchor that
    cannot be cleared of all its crossing planes without changing a side (a strip narrower than two
    tolerances between two walls) keeps its place."""
    normal = planes[..., :3].astype(np.float64)  # (D, K, 3)
    used = np.any(normal != 0.0, axis=2)
    start = anchors[..., :3].astype(np.float64)

    def sides(points):  # s_k(point_j): (D, j, k)
        return np.einsum("dkc,djc->djk", normal, points) + planes[:, None, :, 3]

    alignment = np.abs(np.einsum("djc,dkc->djk", normal, normal))
    K = planes.shape[1]
    initial = sides(start)
    side = np.sign(initial)
    crossing = used[:, :, None] & used[:, None, :] & (alignment < LAYER_ALIGNMENT) & ~np.eye(K, dtype=bool)[None]
    crossing &= np.abs(initial) >= ANCHOR_RAMP * tolerance
    if not crossing.any():
        return
    moved = start.copy()
    for _ in range(3):  # one plane at a time, a few rounds: a corner's two walls both push
        for k in range(K):
            clearance = side[:, :, k] * sides(moved)[:, :, k]  # (D, j)
            short = crossing[:, :, k] & (clearance < tolerance)
            if not short.any():
                continue
            n_k = normal[:, None, k, :]  # (D, 1, 3)
            along = n_k - np.einsum("dc,djc->dj", normal[:, k], normal)[..., None] * normal  # n_k in plane j
            length = np.linalg.norm(along, axis=2, keepdims=True)
            step = (tolerance - clearance)[..., None] / np.maximum(length, 1e-12) ** 2
            moved = np.where(short[..., None], moved + side[:, :, k, None] * step * along, moved)
    clear = np.all(~crossing | (side * sides(moved) >= tolerance * (1.0 - 1e-6)), axis=2)
    anchors[..., :3] = np.where(clear[..., None], moved, start).astype(np.float32)


def first_pass(triangles: np.ndarray, grid: Grid, region: Optional[np.ndarray] = None,
               sampled: Optional[np.ndarray] = None) -> FirstPass:
    """Pass 1 (_planes): the occupied dual cells, hence the probe mask, and each cell's planes.
    `region`: sorted flat dual-cell indices to analyse (the others hold nothing; the arrays then
    have one column per region cell, SurfaceData.region); `sampled`: the indices of the triangles
    that may cross the region (only they are sampled; all of them are traced against)."""
    subset = triangles if sampled is None else triangles[sampled]
    prepared = occlusion.prepare_triangles(subset, grid, SAMPLE_EDGE)
    region = None if region is None else np.asarray(region, dtype=np.int64)
    if len(prepared.area) == 0 or (region is not None and len(region) == 0):
        return FirstPass(triangles, grid, prepared, None, (), None, 0, np.zeros(grid.shape_zyx, dtype=bool), region)
    occupied, plane_keys, plane_of_cell, count = _planes(prepared, grid, region)
    cells = np.flatnonzero(occupied) if region is None else region[occupied]
    mask = probe_mask(grid, _unflat(grid, cells))
    return FirstPass(triangles, grid, prepared, occupied, plane_keys, plane_of_cell, count, mask, region)


def _planes(prepared, grid: Grid, region: Optional[np.ndarray] = None):
    """Pass 1: the occupied dual cells (bool D), the plane groups' sorted keys, each dual cell's
    largest PIECES_PER_DUAL_CELL planes (float64 (D, K, 4), unused 0; the key of each kept group
    maps to its (cell, index) through plane_index), and the sample count."""
    D = int(np.prod(dual_dims(grid))) if region is None else len(region)
    K = PIECES_PER_DUAL_CELL
    occupied = np.zeros(D, dtype=bool)
    keys, areas, normals, offsets = [], [], [], []
    count = 0
    for tri, points in occlusion.sample_points(prepared, SAMPLE_CHUNK):
        count += len(points)
        sample, cell, flat = _placements_in(grid, points, region)
        occupied[flat] = True
        points, tri = points[sample], tri[sample]
        normal = _oriented(prepared, tri)
        offset = -np.einsum("ij,ij->i", normal, points - dual_centre(grid, cell))
        area = (prepared.area / prepared.subdivisions**2)[tri]
        unique, inverse = np.unique(_group_key(grid, flat, normal, offset), return_inverse=True)
        inverse = inverse.reshape(-1)
        keys.append(unique)
        areas.append(np.bincount(inverse, weights=area))
        normals.append(np.stack([np.bincount(inverse, weights=area * normal[:, a]) for a in range(3)], axis=1))
        offsets.append(np.bincount(inverse, weights=area * offset))
    # Chunks hold whole triangles, so one group can be split across chunks: merge them.
    unique, inverse = np.unique(np.concatenate(keys), return_inverse=True)
    inverse = inverse.reshape(-1)
    area = np.bincount(inverse, weights=np.concatenate(areas))
    normal = np.stack([np.bincount(inverse, weights=np.concatenate(normals)[:, a]) for a in range(3)], axis=1)
    offset = np.bincount(inverse, weights=np.concatenate(offsets)) / np.maximum(area, 1e-300)
    length = np.linalg.norm(normal, axis=1)
    normal = np.divide(normal, length[:, None], out=np.zeros_like(normal), where=length[:, None] > 0.0)
    # The area-weighted mean normal of a group (length / area) is shorter than 1 where its normals
    # spread; the mean offset then belongs to the renormalised plane: d / |mean normal|.
    offset = np.divide(offset * area, length, out=np.zeros_like(offset), where=length > 0.0)
    cell = unique // _KEY_CELL
    # Each direction's largest plane first, then the rest by area (slots.leading_planes says why).
    direction = unique // _KEY_OFFSET  # the cell and the normal's steps
    order = np.lexsort((-area, ~slots.leading_planes(direction, area), cell))
    rank = rank_in_group(cell[order])
    keep = (rank < K) & (length[order] > 0.0)
    kept = order[keep]
    group_rank = np.full(len(unique), -1, dtype=np.int64)
    group_rank[kept] = rank[keep]
    span = 4.0 * _KEY_OFFSET * OFFSET_STEP * grid.cell_size  # wider than any offset in a cell
    target = slots.parallel_target(direction, span, offset, length, group_rank, grid.cell_size)
    plane_of_cell = np.zeros((D, K, 4))
    plane_of_cell[cell[kept], rank[keep], :3] = normal[kept]
    plane_of_cell[cell[kept], rank[keep], 3] = offset[kept]
    # Each group's key with the index of its plane in its cell's planes (its own, or the kept one
    # it was merged into); -1 for the rest.
    plane_index = np.where(target >= 0, group_rank[np.maximum(target, 0)], -1)
    return occupied, (unique, plane_index), plane_of_cell, count


@dataclass
class _Pieces:
    """Pass 2's pieces, every one of them (slots.select keeps up to PIECES_PER_DUAL_CELL per cell)."""

    key: np.ndarray  # (P,) sorted: (cell * K + plane) * 2^K + side bits
    cell: np.ndarray  # (P,) flat dual cell of each piece (its column over a region)
    plane: np.ndarray  # (P,) the index of its plane among the cell's planes
    side: np.ndarray  # (P,) its side bits
    area: np.ndarray  # (P,)
    anchor: np.ndarray  # (P, 3) mean of its samples from the dual cell's centre
    half_thickness: np.ndarray  # (P,) the largest distance of its samples from its plane
    # The samples chosen for its traced visibility (_piece_visibility), per chosen sample: its
    # piece's key, its point (metres) and its triangle's oriented normal.
    chosen_key: np.ndarray  # (M,)
    chosen_point: np.ndarray  # (M, 3)
    chosen_normal: np.ndarray  # (M, 3)


def _sample_pieces(prepared, grid: Grid, tri, points, plane_keys, plane_of_cell, region=None):
    """Per placement of the samples (_placements): its sample, its flat dual cell, the index of
    its plane in the cell (-1: not a kept plane), its side bits against the cell's other planes
    (bit k: clearly on the positive side of plane k), whether it is clearly on one side of every
    other plane it crosses (farther than SIDE_MARGIN from each), its signed distance from its own plane, its position
    from the cell's centre and its triangle's oriented normal."""
    unique, plane_index = plane_keys
    h = grid.cell_size
    sample, cell, flat = _placements_in(grid, points, region)
    points, tri = points[sample], tri[sample]
    normal = _oriented(prepared, tri)
    centred = points - dual_centre(grid, cell)
    key = _group_key(grid, flat, normal, -np.einsum("ij,ij->i", normal, centred))
    where = np.minimum(np.searchsorted(unique, key), len(unique) - 1)
    plane = np.where(unique[where] == key, plane_index[where], -1)
    planes = plane_of_cell[flat]  # (S, K, 4)
    side_of = np.einsum("skj,sj->sk", planes[:, :, :3], centred) + planes[:, :, 3]
    used = np.any(planes[:, :, :3] != 0.0, axis=2)
    positive = used & (side_of > SIDE_MARGIN * h)
    own_slot = (np.arange(len(plane)), np.maximum(plane, 0))
    own = np.zeros_like(used)
    own[own_slot] = True
    positive &= ~own  # a piece's own plane sets no bit
    # Clear of the planes it crosses: a parallel plane (a floor 2 cm over the ground) is a layer of
    # its own, not a boundary the sample could lie on either side of.
    own_normal = planes[own_slot][:, :3]
    parallel = np.abs(np.einsum("skj,sj->sk", planes[:, :, :3], own_normal)) >= LAYER_ALIGNMENT
    clear = np.all(~used | own | parallel | (np.abs(side_of) > SIDE_MARGIN * h), axis=1)
    bits = (positive * (1 << np.arange(PIECES_PER_DUAL_CELL))[None]).sum(axis=1)
    off_plane = side_of[own_slot]
    return sample, flat, plane, bits, clear, off_plane, centred, normal


def _sample_hash(index: np.ndarray) -> np.ndarray:
    """A fixed uniform 64-bit hash of sample indices (splitmix64's finaliser): which samples a
    piece keeps for its visibility, a uniform choice that does not favour the first triangles met
    (they would all lie at one end of the piece)."""
    x = index.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _pieces(prepared, grid: Grid, plane_keys, plane_of_cell, region=None) -> _Pieces:
    """Pass 2: the kept planes' samples split into pieces by side bits, every piece (slots.select
    keeps PIECES_PER_DUAL_CELL per cell), with its area, anchor and half thickness, and the
    samples its traced visibility is measured from (VISIBILITY_SAMPLES of least _sample_hash, and
    more for a piece of layers)."""
    K = PIECES_PER_DUAL_CELL
    keys, areas, sums, thicknesses = [], [], [], []
    picked = {"key": [], "point": [], "normal": []}
    seen = 0  # placements met so far: each one's global index, for its hash
    for tri, points in occlusion.sample_points(prepared, SAMPLE_CHUNK):
        sample, flat, plane, bits, clear, off_plane, centred, normal = _sample_pieces(prepared, grid, tri, points, plane_keys, plane_of_cell,
                                                                                      region)
        placement_hash = _sample_hash(np.arange(seen, seen + len(sample), dtype=np.uint64))
        seen += len(sample)
        ok = plane >= 0
        key = (flat[ok] * K + plane[ok]) * (1 << K) + bits[ok]
        area = (prepared.area / prepared.subdivisions**2)[tri[sample]][ok]
        unique, inverse = np.unique(key, return_inverse=True)
        inverse = inverse.reshape(-1)
        keys.append(unique)
        areas.append(np.bincount(inverse, weights=area))
        sums.append(np.stack([np.bincount(inverse, weights=area * centred[ok, a]) for a in range(3)], axis=1))
        # VISIBILITY_SAMPLES samples of each piece in the chunk (all it has if fewer), those of
        # least hash (a piece split over two chunks gets that many from each part). Chosen each
        # with the chance VISIBILITY_SAMPLES / its piece's samples, as before, a piece got none
        # about once in e^8 = 3000 (a wall read through as if open: 0.64 W/m^2 in a sealed room of
        # single planes, exact 0; /tmp leak hunt of 2026-12-24, seed 147). Only the
        # samples clearly on one side of every other plane, where a piece has any: a sample
        # within SIDE_MARGIN of another plane is counted on its negative side, and the sunlit
        # ground just outside a single-plane wall then measured the inner floor's visibility
        # (the probes outside seen 1/8 of the time: 0.17 W/m^2 on a sealed room's floor 2 mm from
        # its wall, exact 0; /tmp leak hunt of 2026-12-24, seed 5).
        clear_ok = clear[ok]
        candidate = clear_ok | (np.bincount(inverse, weights=clear_ok)[inverse] == 0)
        hash_ok = placement_hash[ok]
        # One int64 sort key: the piece, candidates first, then the hash's top bits (a lexsort of
        # the three took a second per million placements).
        hash_bits = 62 - max(int(len(unique)).bit_length(), 1)
        order = np.argsort((inverse.astype(np.int64) << (hash_bits + 1)) | ((~candidate).astype(np.int64) << hash_bits)
                           | (hash_ok >> np.uint64(64 - hash_bits)).astype(np.int64))
        grouped = inverse[order]
        chosen = order[(rank_in_group(grouped) < VISIBILITY_SAMPLES) & candidate[order]]
        # Every piece of `unique` has a sample, so the runs of `grouped` are the pieces in order.
        thickest = np.maximum.reduceat(np.abs(off_plane[ok])[order], np.flatnonzero(run_starts(grouped))) if len(order) else np.zeros(0)
        thicknesses.append(thickest)
        # A piece of layers (_piece_visibility) measures each side from the samples of the layer
        # facing it: the VISIBILITY_SAMPLES / 2 samples farthest out on each side come too, or a
        # floor slab merged with the slab's underside and the ground under it (three layers) drew
        # no sample of its top and read every probe above it hidden (0.12 W/m^2 in a sealed room's
        # corner, the fallback blending in the probes outside; /tmp leak hunt of 2026-12-24, seed 84).
        layers = np.flatnonzero((thickest > 1e-4 * grid.cell_size)[inverse] & candidate)  # off the plane by more than float32 noise
        if len(layers):
            side = off_plane[ok][layers]
            extremes = [chosen]
            for towards in (side, -side):
                by_side = np.lexsort((hash_ok[layers], -towards, inverse[layers]))
                extremes.append(layers[by_side[rank_in_group(inverse[layers][by_side]) < VISIBILITY_SAMPLES // 2]])
            chosen = np.unique(np.concatenate(extremes))
        placement = np.flatnonzero(ok)[chosen]
        picked["key"].append(key[chosen])
        picked["point"].append(points[sample[placement]])
        picked["normal"].append(normal[placement])
    unique, inverse = np.unique(np.concatenate(keys), return_inverse=True)
    inverse = inverse.reshape(-1)
    area = np.bincount(inverse, weights=np.concatenate(areas))
    anchor = np.stack([np.bincount(inverse, weights=np.concatenate(sums)[:, a]) for a in range(3)], axis=1) / area[:, None]
    half_thickness = np.zeros(len(unique))
    np.maximum.at(half_thickness, inverse, np.concatenate(thicknesses))
    cell = unique // (K << K)
    chosen_key = np.concatenate(picked["key"])
    return _Pieces(unique, cell, (unique >> K) % K, unique % (1 << K), area, anchor, half_thickness, chosen_key,
                   np.concatenate(picked["point"]), np.concatenate(picked["normal"]))


# Group keys packed into one int64: the dual cell, the normal's three steps (|n| NORMAL_STEP at most:
# 13 values each) and the offset's steps (within +-64: the offset is at most a dual cell's half
# diagonal, 3.5 OFFSET_STEPs from its centre, for samples inside it; clamped for the few outside).
_KEY_NORMAL = 13
_KEY_OFFSET = 129
_KEY_CELL = _KEY_NORMAL**3 * _KEY_OFFSET


def _group_key(grid: Grid, flat: np.ndarray, normal: np.ndarray, offset: np.ndarray) -> np.ndarray:
    steps = np.round(normal * NORMAL_STEP).astype(np.int64) + int(NORMAL_STEP)
    d = np.clip(np.round(offset / (OFFSET_STEP * grid.cell_size)).astype(np.int64), -64, 64) + 64
    return ((flat * _KEY_NORMAL + steps[:, 0]) * _KEY_NORMAL + steps[:, 1]) * _KEY_NORMAL * _KEY_OFFSET + steps[:, 2] * _KEY_OFFSET + d


def tracer_available() -> bool:
    from .rays import available

    return available()[0]


def _piece_visibility(triangles: np.ndarray, grid: Grid, pieces: _Pieces, region: Optional[np.ndarray] = None) -> np.ndarray:
    """Pass 3, plane_visibility (module docstring) of every piece, (P, 8): from the samples each
    piece chose in pass 2 (every piece draws some), a shadow ray to each of its dual cell's 8
    corner probes (clamped to the grid as the lookup clamps them), leaving the surface on the side
    the probe lies on; the fraction of free rays.

    Layers: a plane group holds every surface within a quarter cell of its plane, so a floor laid
    2 cm over the ground, or a thin wall's two faces, are one piece of two layers. A point on the
    piece that faces a probe lies on the layer facing it, so a sample with a parallel surface of
    its piece over it on the probe's side (a short ray along its normal, _covered) does not count
    for that probe (and a piece whose every sample has one sees none there). Counted, the
    ground's samples under a room's floor by its single-plane wall saw the sunlit probes outside
    through the gap under the wall (a third of them: 0.04 W/m^2 on the sealed floor, exact 0;
    /tmp leak hunt of 2026-12-24, seed 7)."""
    from .rays import CpuRayTracer

    K = PIECES_PER_DUAL_CELL
    dims = np.asarray(grid.dims)
    h = grid.cell_size
    slots = len(pieces.key)
    if len(pieces.chosen_key) == 0:
        return np.ones((slots, 8), dtype=np.float32)
    sample_slot = np.searchsorted(pieces.key, pieces.chosen_key)  # each sample's piece
    column = pieces.chosen_key // (K << K)
    cell = _unflat(grid, column if region is None else region[column])
    scale = float(np.max(np.abs(np.concatenate([grid.origin, grid.upper])))) + h
    offset_length = np.float32(scale * 2.0**-16)
    p = pieces.chosen_point.astype(np.float32)
    normal = pieces.chosen_normal.astype(np.float32)
    corners = (np.asarray(grid.origin) + (np.minimum(cell[:, None, :] + CORNER_BITS[None], dims - 1) + 0.5) * h).astype(np.float32)
    side = np.where(np.einsum("sci,si->sc", corners - p[:, None, :], normal) >= 0.0, offset_length, -offset_length)
    origin = p[:, None, :] + side[..., None] * normal[:, None, :]
    ray = corners - origin
    distance = np.sqrt(np.einsum("sci,sci->sc", ray, ray))
    direction = ray / np.maximum(distance[..., None], np.float32(1e-30))
    with CpuRayTracer.shared(triangles) as tracer:
        origins, directions, lengths = origin.reshape(-1, 3), direction.reshape(-1, 3), distance.reshape(-1) * np.float32(1.0 - 1e-4)
        blocked = np.concatenate(tracer.map_chunks(lambda a, b: tracer.occluded(origins[a:b], directions[a:b], lengths[a:b]),
                                                   len(origins), SAMPLE_CHUNK))
        # Over the piece's thickness (both faces of a thin slab) and a grouping step beyond it.
        reach = OFFSET_STEP * h + 2.0 * pieces.half_thickness[sample_slot]
        covered = np.where(side > 0.0, _covered(tracer, p, normal, offset_length, reach)[:, None],
                           _covered(tracer, p, -normal, offset_length, reach)[:, None]).reshape(-1)
    index = (sample_slot[:, None] * 8 + np.arange(8)[None]).reshape(-1)
    total = np.bincount(index, minlength=slots * 8)
    free_facing = np.bincount(index, weights=~blocked & ~covered, minlength=slots * 8)
    facing = np.bincount(index, weights=~covered, minlength=slots * 8)
    # A piece all of whose samples have a layer over them on a side (the ground under a room's
    # floor) is hidden from that side: 0. Read from all its samples instead, the ground 2 cm under
    # a floor saw the sunlit outside through the gap under the wall, and a point on the floor,
    # within the tolerance of the ground's plane too, read it (0.07 W/m^2 in a sealed room, exact
    # 0; /tmp leak hunt of 2026-12-24, seed 279).
    visible = np.divide(free_facing, facing, out=np.zeros_like(free_facing), where=facing > 0)
    return np.where(total > 0, visible, 1.0).reshape(slots, 8).astype(np.float32)


def _covered(tracer, points: np.ndarray, directions: np.ndarray, offset, length: np.ndarray) -> np.ndarray:
    """bool (S,): whether a surface about parallel to each sample's (|cos| >= LAYER_ALIGNMENT)
    lies within `length` (S,) of it along `directions` (its normal, turned to one side)."""
    origins = (points + offset * directions).astype(np.float32)
    directions = directions.astype(np.float32)

    def chunk(a: int, b: int) -> np.ndarray:
        hits = tracer.intersect(origins[a:b], directions[a:b])
        return (hits.distance < length[a:b]) & (np.abs(np.einsum("ij,ij->i", hits.normal, directions[a:b])) >= LAYER_ALIGNMENT)

    parts = tracer.map_chunks(chunk, len(points), SAMPLE_CHUNK)
    return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)


def probe_mask(grid: Grid, cells: np.ndarray) -> np.ndarray:
    """The probes at the corners of the occupied dual cells (N, 3) -> bool (nz, ny, nx): what the
    lookup reads there (corners clamped to the grid, as lookup.interpolation does)."""
    mask = np.zeros(grid.shape_zyx, dtype=bool)
    corners = np.minimum(np.asarray(cells, dtype=np.int64)[:, None, :] + CORNER_BITS[None], np.asarray(grid.dims) - 1).reshape(-1, 3)
    mask[corners[:, 2], corners[:, 1], corners[:, 0]] = True
    return mask


def memory_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict[str, int]:
    """Bytes analyse() allocates (memory.py sums the stages), transports 'rays' and 'ordinates'
    (whose lookup reads the same pieces). T triangles, C cells, D dual cells, S surface samples
    (occlusion.sample_count_bound at SAMPLE_EDGE)."""
    if getattr(settings, "transport", "lpv") not in ("rays", "ordinates"):
        return {}
    T = int(len(scene.triangles))
    C = grid.cell_count
    D = int(np.prod(dual_dims(grid)))
    S = occlusion.sample_count_bound(scene.triangles, grid, SAMPLE_EDGE)
    K = PIECES_PER_DUAL_CELL
    return {
        # occlusion.prepare_triangles: float64 vertices, edges, normals and areas.
        "surface_triangle_setup": 300 * T,
        # Per sample of a chunk: the point and its 8 shifted copies' cells (float64/int64 3 each,
        # one at a time), normal, offset, area, flat index, the packed key and np.unique's sort,
        # the (S, K, 4) planes of its cell and its sides (float64): ~500 B; the visibility pass's
        # 8 rays per chosen sample (float32 origins, directions, corners: ~300 B per sample).
        "surface_sample_temporaries": 800 * min(S, SAMPLE_CHUNK),
        # The plane groups and pieces of every chunk until merged: at most one per sample, a key
        # and 5 float64 sums; bounded by the samples and by a few groups per dual cell.
        "plane_groups": 96 * min(S, 16 * D),
        # The cells' planes (float64 K x 4) while building, and the outputs: occupied dual cells
        # and the probe mask (bool), the planes, anchors and visibility (float32 K x (4 + 4 + 8))
        # and the visibility sums (float64 2 x K x 8).
        "surface_data": D + C + 32 * K * D + 64 * K * D + 128 * K * D,
    }
