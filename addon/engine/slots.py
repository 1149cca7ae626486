"""Which of a dual cell's surfaces fill its slots (visibility.PIECES_PER_DUAL_CELL of them): the
choices of visibility.py's passes 1 and 3, kept apart from how the samples are grouped, split and
traced.

A dual cell where more surfaces meet than it has slots keeps some and loses the others, and most
of the leaks the leak hunts found (`python -m tools.accuracy.leaks`) were cells that kept the
wrong ones. The rules, in the order the passes apply them:

- Pass 1, planes (leading_planes, parallel_target). Each normal direction's largest plane group
  first, then the rest by area; a group left out joins a kept parallel one within MERGE_DISTANCE
  as a layer of its piece (the kept plane stays where it is, the layer adds to the piece's half
  thickness), or is gone from the cell.
- Pass 3, pieces (inside_slabs, select). First one piece of each plane that splits another
  plane's pieces, then one piece of every other plane, then the rest by area; each plane's piece
  is the largest of those that are not inside a slab and see a corner probe, and pieces inside a
  slab come last.

Measured on the leak hunts (`--shape partition|door --seeds 0:100`, axis-aligned and turned, and
`--planned --seeds 0:30`; rooms that leak at 8423a4d, before these rules / with them): a sealed
room beside a lit one 17 / 0, turned 17 / 5, at the add-on's defaults 5 / 0; the same with a
closed door in the inner wall 19 / 0, 18 / 5, 7 / 1; boxes 0 / 0 of 300, turned 0 / 1 of 100
(docs/accuracy.md has the table). The presets' errors on the sample scenes moved by at most 0.2
points (atrium Final 27.3% -> 27.5%).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

# |cos| between two planes' normals from which they are parallel: a sample's surface and one over
# it count as layers of one plane (visibility._covered), a plane crossing a piece's does not
# (visibility._clear_of_crossing_planes), two planes bound a slab (inside_slabs). The plane
# groups' normals agree to about 10 degrees.
LAYER_ALIGNMENT = 0.9
# A plane group that a dual cell cannot keep joins a kept parallel one closer than this (cells).
MERGE_DISTANCE = 0.5


def run_starts(group: np.ndarray) -> np.ndarray:
    """bool: where each run of equal values of a grouped array begins."""
    return np.r_[True, group[1:] != group[:-1]] if len(group) else np.zeros(0, dtype=bool)


def rank_in_group(group: np.ndarray) -> np.ndarray:
    """Each element's place (0, 1, ...) within its run of equal values of a grouped array."""
    index = np.arange(len(group))
    return index - np.maximum.accumulate(np.where(run_starts(group), index, 0))


def leading_planes(direction: np.ndarray, area: np.ndarray) -> np.ndarray:
    """bool (G,): the largest plane group of each `direction` (G,: its dual cell and its normal's
    steps, one integer). A dual cell keeps these first: a plane it drops joins a kept parallel one
    as a layer (parallel_target), while a direction with no kept plane is gone from the cell.
    Kept by area alone, the corner where an inner slab wall meets the floor and an outer wall over
    the ground kept the floor's faces, the ground and the outer wall's two faces, and dropped the
    inner wall (its faces are the smallest there): a point on the sealed room's side read the lit
    room's probe through it (41% of a wall facing the sunlit ground, exact 0; leaks --shape
    partition, seed 41)."""
    order = np.lexsort((-area, direction))
    lead = np.zeros(len(direction), dtype=bool)
    lead[order[run_starts(direction[order])]] = True
    return lead


def parallel_target(direction: np.ndarray, span: float, offset, length, group_rank, h: float) -> np.ndarray:
    """The group each plane group's samples go to (G,): itself where kept (group_rank >= 0); for
    a group its cell cannot keep, the nearest kept group of the same `direction` (leading_planes)
    within MERGE_DISTANCE cells (h: the cell size), as a layer of its piece (the half thickness,
    visibility._piece_visibility's layers); else -1. `span`: wider than any offset in a cell.

    Why: the corner of three slab walls holds six planes, the inner and outer faces, and the outer
    ones are larger in the corner's dual cell: with four kept, the inner faces of two walls were
    dropped, and a point in the room's corner on no piece read the sunlit probes outside (0.27
    W/m^2 in a sealed room of 5 cm slabs, exact 0; leak hunt of 2026-12-24, seeds 41 and 69).
    Merging every parallel group of a crowded cell instead (kept ones too) made floor slabs, the
    ground under them and buried faces of overlapping wall boxes one piece and let the outside in
    elsewhere (seed 61), and cost the atrium 0.7% of relative RMSE. The kept group's plane stays
    where it is (visibility._planes): moved to the area-weighted mean of the groups merged into
    it, a wall's plane went 1.1 cm into the room towards the door leaf's edge merged with it, and
    a point on the wall's foot 2 mm from it lay on the outer side of that plane and read the
    sunlit probe outside (107% of a wall facing the sunlit ground; leaks --shape door, seed 17)."""
    target = np.where(group_rank >= 0, np.arange(len(direction)), -1)
    dropped = np.flatnonzero((group_rank < 0) & (length > 0.0))
    kept = np.flatnonzero(group_rank >= 0)
    if len(dropped) == 0 or len(kept) == 0:
        return target
    sort_key = direction[kept] * span + offset[kept]
    order = np.argsort(sort_key)
    kept, sort_key = kept[order], sort_key[order]
    at = np.searchsorted(sort_key, direction[dropped] * span + offset[dropped])
    best = np.full(len(dropped), -1, dtype=np.int64)
    best_gap = np.full(len(dropped), np.inf)
    for neighbour in (np.maximum(at - 1, 0), np.minimum(at, len(kept) - 1)):
        candidate = kept[neighbour]
        gap = np.abs(offset[candidate] - offset[dropped])
        better = (direction[candidate] == direction[dropped]) & (gap <= MERGE_DISTANCE * h) & (gap < best_gap)
        best = np.where(better, candidate, best)
        best_gap = np.where(better, gap, best_gap)
    target[dropped] = best
    return target


def inside_slabs(pieces, plane_of_cell: np.ndarray, h: float) -> np.ndarray:
    """bool (P,): the pieces (visibility._Pieces) whose anchor lies between two parallel planes of
    their dual cell (planes_of_cell (D, K, 4); not their own) closer than MERGE_DISTANCE cells:
    inside a slab, where a wall modelled as a box runs on into another. No shading point lies on
    such a buried face, but the traced visibility of one can see a probe that lies inside the
    same slab, and as its plane's piece it took the slot of the part in the room (a point there,
    on no piece, read the sunlit probe outside: 77% of a wall facing the sunlit ground, exact 0;
    leaks --shape partition --rotated, seed 19); a plane all of whose pieces are buried (the edge
    of a skylight's frame inside the ceiling slab) took a slot and split the ceiling into pieces
    the cell could not keep (38%, seed 4)."""
    planes = plane_of_cell[pieces.cell]  # (P, K, 4)
    normal = planes[:, :, :3]
    used = np.any(normal != 0.0, axis=2)
    side = np.einsum("pkc,pc->pk", normal, pieces.anchor) + planes[:, :, 3]
    own = np.zeros_like(used)
    own[np.arange(len(pieces.plane)), pieces.plane] = True
    usable = used & ~own & (np.abs(side) > 1e-6 * h)
    inside = np.zeros(len(pieces.key), dtype=bool)
    K = planes.shape[1]
    for j in range(K):
        for k in range(j + 1, K):
            alignment = np.einsum("pc,pc->p", normal[:, j], normal[:, k])
            parallel = np.abs(alignment) >= LAYER_ALIGNMENT
            gap = np.abs(planes[:, j, 3] - np.sign(alignment) * planes[:, k, 3])  # s_k = sgn(n_j . n_k) (s_j + d_k) - d_j
            between = side[:, j] * side[:, k] * np.sign(alignment) < 0.0
            inside |= usable[:, j] & usable[:, k] & parallel & (gap < MERGE_DISTANCE * h) & between
    return inside


def select(pieces, traced: Optional[np.ndarray], inside_slab: Optional[np.ndarray], K: int) -> tuple[np.ndarray, np.ndarray]:
    """(the indices of the pieces kept, each one's slot): up to K per cell, from every piece of
    pass 2 (visibility._Pieces), their traced visibility (P, 8; None: not traced) and
    inside_slabs (None: none).

    The lookup tells a plane's pieces apart by the planes that split them (their side bits), and
    a plane none of whose pieces is kept is gone from its data. So one piece of each plane that
    splits another plane's pieces is kept first, then one of every other plane, then the largest
    pieces. A plane's piece is its largest not inside a slab that sees a corner probe.
    - Kept by area alone, a floor and the ground around a room's corner, split by both walls into
      four pieces, took all four slots: the walls' planes were gone, a point on the floor 1 cm
      from them counted as on all four pieces and read the outer ones' visibility of the sunlit
      probes outside (0.23 W/m^2 where the exact light is 0, the outer wall's 0.45:
      tests/test_rays_transport.py).
    - One of every plane: a ceiling split by the inner wall and the outer wall of a 5 cm slab room
      into six small pieces lost them all to the walls' larger ones, and a point on it read the
      sunlit probes over the roof through the fallback (51%; leaks --shape partition, seed 26).
    - Why one that sees: slab walls modelled as overlapping boxes hold faces buried in each other,
      and the buried part of a wall's inner face, the larger in a room's corner, took its plane's
      slot from the part in the room (a point there, on no piece, read the probes outside through
      the fallback: 0.11 W/m^2 in a sealed room, exact 0; leak hunt of 2026-12-24, seed 19);
      inside_slabs says why not one inside a slab."""
    key, cell, area = pieces.key, pieces.cell, pieces.area
    if len(key) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    plane_group = key >> K  # cell * K + plane; `key` is sorted, so a plane's pieces are adjacent
    bits = key % (1 << K)
    starts = np.flatnonzero(run_starts(plane_group))
    varying = np.bitwise_or.reduceat(bits, starts) ^ np.bitwise_and.reduceat(bits, starts)
    splitting = np.zeros(int(cell.max()) + 1, dtype=np.int64)
    np.bitwise_or.at(splitting, plane_group[starts] // K, varying)  # per cell: bit k set where plane k splits some plane's pieces
    sees = np.ones(len(key), dtype=bool) if traced is None else traced.max(axis=1) > 0.0
    buried = np.zeros(len(key), dtype=bool) if inside_slab is None else inside_slab
    by_plane = np.lexsort((-area, ~sees, buried, plane_group))
    first = by_plane[run_starts(plane_group[by_plane])]
    needed = np.zeros(len(key), dtype=bool)
    needed[first] = ((splitting[cell[first]] >> (plane_group[first] % K)) & 1).astype(bool) & ~buried[first]
    leading = np.zeros(len(key), dtype=bool)
    leading[first] = ~buried[first]
    order = np.lexsort((-area, buried, ~leading, ~needed, cell))
    rank = rank_in_group(cell[order])
    keep = rank < K
    return order[keep], rank[keep]
