"""Stage 'refine' of the rays transport: a sparse level of probes twice as fine, only in the dual
cells where the light changes within a cell.

Why. A shading point reads the probes at the corners of its dual cell, a cell away from it. Where
two surfaces meet within that cell (a ceiling by an opening's lintel, a wall behind a sofa, a
column on a plinth) the light at the point differs from theirs: on the held-out living room the
ceiling 4 cm from the opening's wall has 0.10 W/m^2 in Cycles, its probes 0.155, and the error
of the Final bake is concentrated in such places (docs/accuracy.md, "What limits Final").

Which cells (refinement_flags). REFINE_SHARE of the dual cells holding surfaces: first those
where REFINE_MIN_PIECES or more surface pieces meet (visibility.py's pieces: concave corners,
contacts, openings' edges, details), then those whose corner probes' light differs most. The
coarse level's own data decides, so the choice needs no rays of its own.

The level (nested_grid). Cells of half the coarse size, shifted so that every coarse probe is a
fine probe: fine probe 2i is coarse probe i, fine probe 2i + 1 the midpoint between coarse probes
i and i + 1, and coarse dual cell i is fine dual cells 2i and 2i + 1 along each axis. The level
holds the 8 fine dual cells of each flagged coarse dual cell (its region) with their own surface
pieces (visibility.analyse over the region), and the probes at their corners, of three kinds:
- a coarse probe: the coarse level's light, as it is;
- a probe inside the flagged cells (every coarse dual cell around it is flagged): traced, as the
  coarse probes are (probes.gather_probes_cpu);
- a probe on a face between a flagged cell and one that is not: the coarse level's light
  interpolated there (visible_interpolation: between the coarse probes of that face that it
  sees), so that the probes a point reads on either side of that face interpolate the same light
  across it and the level adds no seam; one that sees none of them is traced.

A point in a flagged coarse dual cell reads the level with the coarse level's lookup maths
(lookup.probe_irradiance_cpu over the region); elsewhere the coarse level.

With `ring` the level also holds the coarse dual cells around the flagged ones (dilated), and
traces every fine probe that a flagged cell holds: a line of flagged cells one cell thick (the
cells along a corner) has no probe inside it, so without the ring it reads the coarse light; the
ring's cells, read through the level too, interpolate between those probes and the coarse light
on the ring's outer faces.

The bake does not call this stage yet: it refines a one-bounce level, on the CPU, and the
write-back has no format for the level. The accuracy tool measures it (tools.accuracy.limits)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from . import lookup, visibility
from .grid import Grid
from .probe_layout import PROBE_CLEARANCE
from .probes import gather_probes_cpu
from .scene import SceneData

# The share of the dual cells holding surfaces that the level refines: 2x finer cells over a
# fifth of them trace about half the coarse probes again (0.40x on the living room, 0.55x on the
# atrium, tools.accuracy.limits), where refining all of them would trace about 7x.
REFINE_SHARE = 0.2
# A dual cell where this many surface pieces meet is refined first.
REFINE_MIN_PIECES = 2


def pieces_per_dual_cell(level) -> np.ndarray:
    """int (dz, dy, dx): the surface pieces a 'visible' level keeps in each dual cell (its used
    plane slots, visibility.analyse)."""
    return np.count_nonzero(np.any(level.planes[:, :3] != 0.0, axis=1), axis=0)


def refinement_flags(level, share: float = REFINE_SHARE) -> np.ndarray:
    """bool (dz, dy, dx): `share` of the dual cells holding surfaces (rounded down), ranked by
    whether REFINE_MIN_PIECES or more pieces meet there, then by the spread (largest minus
    smallest) of the mean band-0 radiance of their traced corner probes."""
    pieces = pieces_per_dual_cell(level)
    band0 = level.radiance_sh[:, 0].mean(axis=0)  # (nz, ny, nx)
    dz, dy, dx = pieces.shape
    corners = np.stack([np.where(level.probe_mask[z:z + dz, y:y + dy, x:x + dx], band0[z:z + dz, y:y + dy, x:x + dx], np.nan)
                        for x, y, z in visibility.CORNER_BITS])
    traced = np.any(np.isfinite(corners), axis=0)
    filled = np.where(traced, corners, 0.0)
    spread = np.where(traced, np.nanmax(filled, axis=0) - np.nanmin(filled, axis=0), 0.0)
    occupied = np.flatnonzero(pieces.reshape(-1) > 0)
    order = np.lexsort((-spread.reshape(-1)[occupied], ~(pieces.reshape(-1)[occupied] >= REFINE_MIN_PIECES)))
    flags = np.zeros(pieces.size, dtype=bool)
    flags[occupied[order[: int(share * len(occupied))]]] = True
    return flags.reshape(pieces.shape)


def nested_grid(grid: Grid) -> Grid:
    """The grid of half the cell size whose even cell centres are `grid`'s (module docstring)."""
    h = grid.cell_size
    return Grid(tuple(float(o) + 0.25 * h for o in grid.origin), 0.5 * h, tuple(max(1, 2 * int(n) - 1) for n in grid.dims))


@dataclass
class RefinedLevel:
    """A sparse level over the flagged dual cells of a coarse level (module docstring)."""

    grid: Grid  # nested_grid of the coarse level's
    refined: np.ndarray  # bool (dz, dy, dx) over the coarse level's dual cells: the flagged ones
    reads: np.ndarray  # bool (dz, dy, dx): the coarse dual cells whose points read the level (with the ring, those around the flagged too)
    region: np.ndarray  # int64 (M,): sorted flat indices of the level's dual cells (8 per flagged coarse cell)
    probe_ids: np.ndarray  # int64 (Q,): sorted flat indices of its probes
    radiance_sh: np.ndarray  # float32 (3, 9, Q)
    probe_mask: np.ndarray  # bool (Q,): the probes that hold light (traced, or read from traced coarse probes)
    planes: np.ndarray  # float32 (K, 4, M)
    plane_visibility: Optional[np.ndarray]  # float32 (K, 8, M)
    anchors: Optional[np.ndarray]  # float32 (K, 4, M)
    traced: int  # probes traced for the level
    interpolated: int  # probes on faces with unflagged cells, read from the coarse level
    rays: int

    def read_by(self, coarse_grid: Grid, points) -> np.ndarray:
        """bool (N,): which points (N, 3) lie in a coarse dual cell that reads the level."""
        cell = visibility.dual_cell(coarse_grid, np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return self.reads[cell[:, 2], cell[:, 1], cell[:, 0]]

    def irradiance_cpu(self, points, normals) -> np.ndarray:
        """The level's lookup at points (N, 3) that lie in the cells it is read in (read_by)."""
        return lookup.probe_irradiance_cpu(self.radiance_sh, self.probe_mask, self.planes, self.grid, points, normals,
                                           self.plane_visibility, self.anchors, region=self.region, probe_ids=self.probe_ids)


def on_midplanes(coarse) -> np.ndarray:
    """bool (dz, dy, dx): the coarse dual cells with an axis-aligned surface piece within
    PROBE_CLEARANCE fine cells of the cell's middle along its axis. Those middles are the fine
    probes' planes (nested_grid), and a probe on a surface sees both its sides while a point on
    that surface weighs it out: a ceiling half a cell above the coarse probes would read none of
    the probes above it and go dark. The planner keeps such surfaces off the coarse probes
    (probe_layout.align_to_surfaces) but not off the middles between them, so these cells are
    not refined."""
    planes = coarse.planes  # (K, 4, dz, dy, dx): the plane's offset from the dual cell's centre is |d|
    aligned = np.max(np.abs(planes[:, :3]), axis=1) > 1.0 - 1e-6
    close = np.abs(planes[:, 3]) < PROBE_CLEARANCE * 0.5 * coarse.grid.cell_size
    return np.any(aligned & close, axis=0)


def region_of(flags: np.ndarray, fine: Grid) -> np.ndarray:
    """The sorted flat dual-cell indices of `fine` inside the flagged coarse dual cells."""
    cz, cy, cx = np.nonzero(flags)
    fd = visibility.dual_dims(fine)
    cells = (np.stack([cx, cy, cz], axis=1)[:, None, :] * 2 + visibility.CORNER_BITS[None]).reshape(-1, 3)
    cells = cells[np.all(cells < fd, axis=1)]
    return np.unique(cells[:, 0] + fd[0] * (cells[:, 1] + fd[1] * cells[:, 2]))


def triangles_near(triangles: np.ndarray, grid: Grid, flags: np.ndarray) -> np.ndarray:
    """Indices of the triangles whose bounding box, grown by a quarter cell, meets a flagged dual
    cell of `grid` (a summed-area table of the flags: one lookup per triangle). Only these can
    put samples into the level's region."""
    h = grid.cell_size
    dz, dy, dx = flags.shape
    table = np.zeros((dz + 1, dy + 1, dx + 1), dtype=np.int64)
    table[1:, 1:, 1:] = flags.astype(np.int64).cumsum(0).cumsum(1).cumsum(2)
    origin = np.asarray(grid.origin) + 0.5 * h  # dual cell i spans [origin + i h, origin + (i + 1) h]
    dims = np.array([dx, dy, dz])
    found = []
    for start in range(0, len(triangles), 1 << 18):
        t = triangles[start:start + (1 << 18)].astype(np.float64)
        lo = np.clip(np.floor((t.min(axis=1) - origin) / h - 0.25).astype(np.int64), 0, dims - 1)
        hi = np.clip(np.floor((t.max(axis=1) - origin) / h + 0.25).astype(np.int64), 0, dims - 1) + 1
        count = (table[hi[:, 2], hi[:, 1], hi[:, 0]] - table[lo[:, 2], hi[:, 1], hi[:, 0]] - table[hi[:, 2], lo[:, 1], hi[:, 0]]
                 - table[hi[:, 2], hi[:, 1], lo[:, 0]] + table[lo[:, 2], lo[:, 1], hi[:, 0]] + table[lo[:, 2], hi[:, 1], lo[:, 0]]
                 + table[hi[:, 2], lo[:, 1], lo[:, 0]] - table[lo[:, 2], lo[:, 1], lo[:, 0]])
        found.append(start + np.flatnonzero(count > 0))
    return np.concatenate(found) if found else np.zeros(0, dtype=np.int64)


def probe_kinds(flags: np.ndarray, probes: np.ndarray, ring: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """For fine probes (P, 3) (cell indices of the nested grid): (bool: a coarse probe, bool: one
    to trace). With `ring`, a probe is traced when one of the coarse dual cells whose closed box
    holds it is flagged; without, when all of them are. Along an axis an even index 2i lies on the
    face between coarse dual cells i - 1 and i (those that exist), an odd one 2i + 1 inside cell i."""
    dims = np.array(flags.shape[::-1])  # (dx, dy, dz)
    even = probes % 2 == 0
    coarse = np.all(even, axis=1)
    every, some = np.ones(len(probes), dtype=bool), np.zeros(len(probes), dtype=bool)
    for step in visibility.CORNER_BITS:  # which neighbour along each axis, where the index is even
        cell = probes // 2 - (even & (step == 1))
        exists = np.all((cell >= 0) & (cell < dims), axis=1)
        flagged = flags[tuple(np.clip(cell, 0, dims - 1)[:, ::-1].T)] & exists
        every &= ~exists | flagged
        some |= flagged
    return coarse, (some if ring else every) & ~coarse


def dilated(flags: np.ndarray) -> np.ndarray:
    """The flagged dual cells and every one that shares a face, an edge or a corner with one."""
    out = flags.copy()
    dz, dy, dx = flags.shape
    for oz in (-1, 0, 1):
        for oy in (-1, 0, 1):
            for ox in (-1, 0, 1):
                src = flags[max(0, -oz):dz - max(0, oz), max(0, -oy):dy - max(0, oy), max(0, -ox):dx - max(0, ox)]
                out[max(0, oz):dz - max(0, -oz), max(0, oy):dy - max(0, -oy), max(0, ox):dx - max(0, -ox)] |= src
    return out


def refine(scene: SceneData, coarse, rays: int, share: float = REFINE_SHARE, flags: Optional[np.ndarray] = None, ring: bool = False,
           progress: Optional[Callable[[float], None]] = None, should_cancel: Optional[Callable[[], bool]] = None) -> Optional[RefinedLevel]:
    """The refined level of a one-bounce 'rays' level `coarse` (a LightVolume with its surfaces),
    its probes traced with `rays` rays each, over refinement_flags(coarse, share) or the given
    `flags` (bool, the coarse level's dual cells); None when cancelled."""
    if coarse.lookup != "visible" or coarse.planes is None:
        raise ValueError("refine: the coarse level must be a 'rays' level with its surface pieces")
    if coarse.report.bounces > 1:
        raise ValueError(f"refine: the coarse level holds {coarse.report.bounces} bounces; the level is gathered for the first only")
    flags = refinement_flags(coarse, share) if flags is None else np.asarray(flags, dtype=bool)
    midplanes = on_midplanes(coarse)
    flags = flags & ~midplanes
    reads = (dilated(flags) & ~midplanes) if ring else flags
    fine = nested_grid(coarse.grid)
    region = region_of(reads, fine)
    surfaces = visibility.analyse(scene.triangles, fine, region, triangles_near(scene.triangles, coarse.grid, reads))
    z, y, x = np.nonzero(surfaces.probe_mask)
    probes = np.stack([x, y, z], axis=1)
    nx, ny = fine.dims[0], fine.dims[1]
    ids = x + nx * (y + ny * z)  # increasing: np.nonzero's order is C order, z slowest
    is_coarse, inside = probe_kinds(flags, probes, ring)
    radiance = np.zeros((3, 9, len(ids)), dtype=np.float32)
    mask = np.zeros(len(ids), dtype=bool)
    # A coarse probe keeps the coarse level's light.
    own = np.flatnonzero(is_coarse)
    coarse_cell = probes[own] // 2
    radiance[:, :, own] = coarse.radiance_sh[:, :, coarse_cell[:, 2], coarse_cell[:, 1], coarse_cell[:, 0]]
    mask[own] = coarse.probe_mask[coarse_cell[:, 2], coarse_cell[:, 1], coarse_cell[:, 0]]
    # A probe on a face with an unflagged cell: the coarse light interpolated there from the coarse
    # probes it sees; one that sees none of them is traced.
    face = np.flatnonzero(~inside & ~is_coarse)
    light, weight = visible_interpolation(scene, coarse, fine, probes[face])
    held = weight > 1e-6
    radiance[:, :, face[held]] = light[held].transpose(1, 2, 0)
    mask[face[held]] = True
    traced = np.sort(np.concatenate([np.flatnonzero(inside), face[~held]]))
    if len(traced):
        gathered = gather_probes_cpu(scene, fine, ids[traced], rays, progress, should_cancel)
        if gathered is None:
            return None
        radiance[:, :, traced] = gathered[0].transpose(1, 2, 0)
        mask[traced] = True
    return RefinedLevel(fine, flags, reads, region, ids.astype(np.int64), radiance, mask, surfaces.planes, surfaces.plane_visibility,
                        surfaces.anchors, len(traced), int(np.count_nonzero(held)), rays)


def visible_interpolation(scene: SceneData, coarse, fine: Grid, probes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The coarse level's light at fine probes (P, 3) that lie on its faces or edges: (SH (P, 3, 9)
    float32, weight (P,)), trilinear between the coarse probes at the corners of their face (or
    edge) that are traced and that each fine probe sees (a free segment between the two centres,
    Embree), normalised by that weight: a wall between two coarse probes keeps the far one's
    light out, as the coarse lookup's planes keep it out of a point beside that wall."""
    from .rays import CpuRayTracer

    count = len(probes)
    light = np.zeros((count, 3, 9))
    weight = np.zeros(count)
    if count == 0:
        return light.astype(np.float32), weight
    h = coarse.grid.cell_size
    position = np.asarray(fine.origin) + (probes + 0.5) * fine.cell_size
    low = probes // 2  # the coarse probe below along each axis (itself where the index is even)
    half = (probes % 2).astype(np.float64) * 0.5  # 0.5 between two coarse probes, 0 on one
    dims = np.asarray(coarse.grid.dims)
    rows, corners, weights = [], [], []
    for step in visibility.CORNER_BITS:
        w = np.prod(np.where(step == 1, half, 1.0 - half), axis=1)
        use = np.flatnonzero(w > 0.0)
        corner = np.minimum(low[use] + step, dims - 1)
        rows.append(use)
        corners.append(corner)
        weights.append(w[use] * coarse.probe_mask[corner[:, 2], corner[:, 1], corner[:, 0]])
    rows, corners, weights = np.concatenate(rows), np.concatenate(corners), np.concatenate(weights)
    centre = np.asarray(coarse.grid.origin) + (corners + 0.5) * h
    segment = centre - position[rows]
    length = np.linalg.norm(segment, axis=1)
    with CpuRayTracer.shared(scene.triangles) as tracer:
        blocked = tracer.occluded(position[rows].astype(np.float32), (segment / length[:, None]).astype(np.float32),
                                  length.astype(np.float32))
    weights = weights * ~blocked
    np.add.at(light, rows, weights[:, None, None] * coarse.radiance_sh[:, :, corners[:, 2], corners[:, 1], corners[:, 0]].transpose(2, 0, 1))
    np.add.at(weight, rows, weights)
    light = np.divide(light, weight[:, None, None], out=np.zeros_like(light), where=weight[:, None, None] > 0.0)
    return light.astype(np.float32), weight


def refined_irradiance_cpu(coarse, level: RefinedLevel, points, normals) -> np.ndarray:
    """Irradiance (N, 3) float32 of a coarse level with its refined level: points in a coarse
    dual cell that reads it (RefinedLevel.read_by) read the refined level, the others the coarse one; both faded beyond the
    coarse level's box as its own lookup is (lookup.bounds_fade)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    out = lookup.volume_irradiance_cpu(coarse, p, n).astype(np.float64)
    reads = level.read_by(coarse.grid, p)
    if np.any(reads):
        out[reads] = level.irradiance_cpu(p[reads], n[reads]) * lookup.bounds_fade(coarse.grid, p[reads])[:, None]
    return out.astype(np.float32)
