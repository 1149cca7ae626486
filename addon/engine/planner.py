"""Stage 0: the plan. Before any heavy work, decide from the scene what the bake computes.

Every setting left to 'auto' (settings.AUTO, settings.PLANNED) is decided here, or during the bake
where it needs the bake's own numbers (iterations, bounces), and every decision, automatic or set,
is kept as a Decision (name, value, reason) in the bake's stats["plan"], which the add-on shows.

Surfaces are analysed as planes: the triangles are grouped by the plane they lie in (normal and
offset, quantised), since what decides bounce light between surfaces is which side of whose plane
they lie on. Surfaces are two-sided, as in Cycles: a sun lights the side of a plane it faces.

- Bounds, rule 'lit': the volume covers the surfaces that send or receive bounce light. A sender
  is a plane the sun reaches (seen in a coarse planning shadow map of the whole scene, so shadowed
  planes do not count) with albedo > 0; a receiver is a plane with albedo > 0 (a black surface
  shows no indirect light) that reaches inside the focus planes (the camera), if given. Sender g
  lights receiver h when h has a point strictly in front of g's lit side (so coplanar pieces of
  one floor exchange nothing, and the sunlit outside of a sky dome lights nothing) within reach:
  their boxes at most REACH_FACTOR x the smaller box's size apart. Each such pair adds box(h)
  within that reach of g and box(g) within it of h: a ground plane under a house adds only the
  ground near the house.
- Resolution: cells from `cell_size` when set, coarsened until the memory estimate fits the budget;
  otherwise `resolution` as given.
- Shadow map size 'auto': RSM_TEXELS_PER_CELL texels across a cell.
- Occlusion 'auto': built whenever a surface lies inside the volume, skipped otherwise. A surface
  can block bounce light between two others only if they lie on opposite sides of its plane, and
  the plan says whether one does; but a skip where none does (a lone floor, the inside of a convex
  room) was measured to cost accuracy: the geometry volume also damps the lattice's spread of a
  surface's bounce light back onto it (occlusion_needed).
- Iterations with converge_fraction > 0: the cap is the smaller of `iterations` and the number of
  steps light needs to cross the occupied cells (their box's nx + ny + nz: light moves one cell
  along one axis per step); propagation stops earlier once converged (propagate.converged).
- Bounces 'auto': decided in bake.py from the measured flux of the next bounce (bounce.py).
- No sun with any strength, or a sun that lights nothing: NothingToBake, one line for the artist.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from . import memory, rsm
from .cascade_layout import cascade_decision_for, focus_box
from .decision import Decision
from .grid import Grid, grid_for, make_grid
from .occlusion import clip_polygon_to_box
from .probe_layout import MAX_CLIPPED, align_to_surfaces, budget_cell_size
from .scene import SceneData, SceneError
from .settings import AUTO, AUTO_RAYS, Settings

# Bounce light between a sender and a receiver comes from within a few times the smaller one's size
# s (its box's largest side) of it: for a vertical wall of height H standing on a sunlit ground
# half-plane, the ground beyond a distance r contributes the fraction (1 - r / sqrt(r^2 + z^2)) of
# the ground's view factor at height z; averaged over the wall's height that is
# 1 - (r/H) asinh(H/r): 11.9% beyond r = H, 3.8% beyond 2H and 1.0% beyond 4H; a small sender's
# light on a large receiver falls off the same way with the sender's size. Twice the smaller size
# keeps all but ~4% of such light while a ground plane far larger than the house still gets cut.
REACH_FACTOR = 2.0
# Texels of the shadow map across one cell, measured perpendicular to the sun. Each lit texel is
# one VPL binned into a cell; a surface lit at angle theta from its normal gets 8 cos(theta) texels
# along a cell, so 8 keeps at least 4 x 4 per cell face (the sweep: 256^2 to 2048^2 maps at 32^3
# change the error by under 0.3 points, docs/accuracy/accuracy.md) down to theta = 60 degrees, a
# floor under a sun 30 degrees high. Measured on window_room (that sun): 4 gave +1.1 points of
# relative RMSE over a 1024^2 map, 8 gave +0.25 (docs/accuracy/planner.md).
RSM_TEXELS_PER_CELL = 8
RSM_SIZE_LIMITS = (64, 4096)
# The planning shadow map only tells which planes the sun reaches: 256^2 over the whole scene finds
# every lit plane wider than 1/256 of the scene as seen from the sun (a narrower one is then not
# a sender; it still counts as a receiver). On the numpy rasteriser it takes ~50 ms.
PLANNING_RSM_SIZE = 256
# Above this many distinct planes (curved meshes), the pairwise analysis is skipped: the volume
# covers every triangle and occlusion is built (both conservative, stated in the plan).
MAX_PLANES = 4096
MAX_AUTO_BOUNCES = 4
# Transport 'rays': past MAX_AUTO_BOUNCES, bounces 'auto' goes on while the geometric tail has not
# settled (bounce.tail_unsettled), up to this many. plane_room needs 6 (its tail of 4 left it 7.1%
# too dark; python -m tools.accuracy.bounces); each costs a further bounce's gather (~3-5 s at Final).
MOST_AUTO_BOUNCES = 6
# Planes are told apart to 1e-4 in the normal and 1e-5 of the scene's size in offset; "in front of"
# needs more than 1e-5 of the scene's size (float32 vertices hold ~6e-8 relative).
NORMAL_QUANTUM = 1e-4
OFFSET_QUANTUM = 1e-5
SIDE_TOLERANCE = 1e-5
# Coplanar triangles are one group per tile of 1/8 of the scene's diagonal. Coplanar pieces never
# light each other and never lie on either side of each other's plane, so splitting a plane
# changes no decision; it only keeps a group's box tight.
PLANE_TILES = 8


class NothingToBake(SceneError):
    """The scene has no light to bounce; the message says why, in one line for the artist."""


@dataclass
class Plan:
    """settings: every 'auto' resolved except bounces (bake.py decides it from the bounce's flux);
    grid: the light volume; decisions: what was decided and why, in order."""

    settings: Settings
    grid: Grid
    decisions: list[Decision] = field(default_factory=list)
    levels: list[Grid] = field(default_factory=list)  # cascade levels, finest first; [] for one grid

    def decide(self, name: str, value: Any, reason: str, automatic: bool) -> None:
        self.decisions.append(Decision(name, value, reason, automatic))

    def to_json(self) -> list[dict]:
        return [d.to_json() for d in self.decisions]


@dataclass
class VolumeLayout:
    """The grids a bake fills, finest first (one entry for a single grid; several: cascade
    levels), and the decisions that chose them (bounds, resolution, cascades). planner.plan makes
    one for a bake; engine.sequence makes one for every frame of a sequence, and bake() takes it
    instead of deciding the grids again."""

    levels: list[Grid]
    decisions: list[Decision] = field(default_factory=list)

    @property
    def grid(self) -> Grid:
        return self.levels[0]

    @property
    def cascaded(self) -> bool:
        return len(self.levels) > 1


def require_transport(settings: Settings) -> None:
    """The grid depends on the transport: a transport 'auto' is decided before anything is planned
    (backends.with_transport, which bake() and sequence.plan_sequence call)."""
    if settings.transport == AUTO:
        raise ValueError("transport 'auto' must be decided before planning (backends.with_transport)")


def volume_layout(scene: SceneData, settings: Settings, backend: str = "cpu", planes: Optional["PlaneGroups"] = None) -> VolumeLayout:
    """The bounds (bounds_decision), then the cascade levels or the one grid over them, with their
    decisions. `backend` is the one that will run: the cell size's memory check depends on it.
    `planes`: the scene's PlaneGroups when the caller has them (the 'lit' rule needs them)."""
    require_transport(settings)
    if planes is None and settings.bounds is None and settings.bounds_rule == "lit":
        planes = PlaneGroups.of(scene)
    lower, upper, auto_margin, bounds = bounds_decision(scene, settings, planes)
    levels, cascade_decision = cascade_decision_for(lower, upper, auto_margin, settings)
    if len(levels) > 1:
        return VolumeLayout(levels, [bounds, cascade_decision])
    grid, resolution_decision = grid_decision(lower, upper, auto_margin, scene, settings, backend)
    return VolumeLayout([grid], [bounds, resolution_decision, cascade_decision])


def plan(scene: SceneData, settings: Settings, backend: str = "cpu", layout: Optional[VolumeLayout] = None) -> Plan:
    """Decide the bake. `layout`: the grids already decided (a frame sequence's, engine.sequence),
    else volume_layout decides them here. Raises NothingToBake when no sun has any strength,
    BakeTooLarge when an explicit resolution cannot fit the memory budget (memory.check_budget, in
    bake.py)."""
    require_transport(settings)
    require_light(scene)
    planes = PlaneGroups.of(scene) if _needs_planes(settings, layout) else None
    if layout is None:
        layout = volume_layout(scene, settings, backend, planes)
    decisions = list(layout.decisions)
    if layout.cascaded:
        # Each level is then baked as a grid of its own (bake.py), with its own shadow map,
        # occlusion and iterations decisions.
        first = layout.grid
        resolved = dataclasses.replace(settings, bounds=(tuple(first.origin), tuple(first.upper)), resolution=first.dims, cell_size=None)
        return Plan(resolved, first, decisions, list(layout.levels))
    grid = layout.grid
    resolved = dataclasses.replace(settings, bounds=(tuple(grid.origin), tuple(grid.upper)), resolution=grid.dims)
    if settings.transport == "rays":
        # No shadow map, geometry volume or propagation: the probes trace the triangles.
        rays, why = rays_decision(settings)
        decisions.append(Decision("rays", rays, why, settings.rays == AUTO))
        return Plan(dataclasses.replace(resolved, rays=rays), grid, decisions)

    if settings.rsm_size == AUTO:
        size = auto_rsm_size(grid, scene)
        decisions.append(Decision("rsm_size", size, f"{RSM_TEXELS_PER_CELL} texels across a {grid.cell_size:.3g} m cell", True))
    else:
        size = settings.rsm_size
        decisions.append(Decision("rsm_size", size, "set in the settings", False))
    resolved = dataclasses.replace(resolved, rsm_size=size)

    if settings.occlusion == AUTO:
        needed, why = occlusion_needed(planes, grid, scene)
        decisions.append(Decision("occlusion", needed, why, True))
    else:
        needed = bool(settings.occlusion)
        decisions.append(Decision("occlusion", needed, "set in the settings", False))
    resolved = dataclasses.replace(resolved, occlusion=needed)

    iterations = settings.iterations
    if settings.converge_fraction > 0.0:
        crossing = crossing_steps(scene, grid)
        if crossing < iterations:
            iterations = crossing
            reason = (f"at most {crossing} steps: light crosses the occupied cells in {crossing}; stops earlier "
                      f"once the flux still to come is under {settings.converge_fraction:.0%} of the baked flux")
        else:
            reason = (f"at most {iterations} (the settings' cap); stops earlier once the flux still to come is "
                      f"under {settings.converge_fraction:.0%} of the baked flux")
        decisions.append(Decision("iterations", iterations, reason, True))
    else:
        decisions.append(Decision("iterations", iterations, "set in the settings (converge_fraction 0: every step runs)", False))
    resolved = dataclasses.replace(resolved, iterations=iterations)
    return Plan(resolved, grid, decisions)


def rays_decision(settings: Settings) -> tuple[int, str]:
    """Rays per probe (transport 'rays') and why: the settings' count, or for 'auto' the Final
    preset's (settings.AUTO_RAYS)."""
    if settings.rays == AUTO:
        return AUTO_RAYS, f"{AUTO_RAYS} rays per probe (the Final preset's)"
    return int(settings.rays), "set in the settings"


def require_light(scene: SceneData) -> None:
    """Raise NothingToBake when no sun has any strength."""
    if not any(max(s.irradiance) > 0.0 for s in scene.suns):
        raise NothingToBake("the sun's strength is 0: there is no light to bounce (raise the sun lamp's Strength)")


def _needs_planes(settings: Settings, layout: Optional[VolumeLayout] = None) -> bool:
    return settings.occlusion == AUTO or (layout is None and settings.bounds is None and settings.bounds_rule == "lit")


# --- planes --------------------------------------------------------------------------------------


@dataclass
class PlaneGroups:
    """The scene's triangles grouped by plane (and tile, PLANE_TILES). Per group g: normal[g] (unit; its sign is the
    group's, not a lit side), offset[g] (normal . x on the plane), lower/upper[g] its box,
    albedo[g] the largest albedo of its triangles, triangles[g] their indices."""

    normal: np.ndarray
    offset: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    albedo: np.ndarray
    group_of: np.ndarray  # (T,) group of each triangle, -1 for a degenerate one
    order: np.ndarray  # triangle indices sorted by group
    starts: np.ndarray  # order[starts[g]:starts[g + 1]] are group g's triangles
    scale: float  # the scene's diagonal (m)
    vertices: np.ndarray  # (T, 3, 3) float64

    @property
    def count(self) -> int:
        return len(self.normal)

    def triangles(self, g: int) -> np.ndarray:
        return self.order[self.starts[g] : self.starts[g + 1]]

    @staticmethod
    def of(scene: SceneData) -> Optional["PlaneGroups"]:
        """The groups, or None when there are more than MAX_PLANES (seen first on a sample of the
        triangles, so that a curved million-triangle mesh costs milliseconds, not a full sort)."""
        lo, hi = scene.bounds()
        scale = max(float(np.linalg.norm(hi - lo)), 1e-9)
        stride = max(1, len(scene.triangles) // (4 * MAX_PLANES))
        if stride > 1:
            valid, key, _, _ = _plane_keys(scene.triangles[::stride].astype(np.float64), lo, scale)
            if len(np.unique(key[valid], axis=0)) > MAX_PLANES:
                return None
        v = scene.triangles.astype(np.float64)
        valid, key, n, d = _plane_keys(v, lo, scale)
        index = np.flatnonzero(valid)
        _, first, inverse = np.unique(key[index], axis=0, return_index=True, return_inverse=True)
        if len(first) > MAX_PLANES:
            return None
        inverse = inverse.reshape(-1)
        group_of = np.full(len(v), -1, dtype=np.int64)
        group_of[index] = inverse
        order = index[np.argsort(inverse, kind="stable")]
        counts = np.bincount(inverse, minlength=len(first))
        starts = np.concatenate([[0], np.cumsum(counts)])
        tri_lo, tri_hi = v.min(axis=1), v.max(axis=1)
        nonempty = starts[:-1]
        lower = np.minimum.reduceat(tri_lo[order], nonempty, axis=0) if len(order) else np.zeros((0, 3))
        upper = np.maximum.reduceat(tri_hi[order], nonempty, axis=0) if len(order) else np.zeros((0, 3))
        albedo = np.maximum.reduceat(scene.albedo[order].max(axis=1), nonempty) if len(order) else np.zeros(0)
        rep = index[first]  # one triangle per group: its normal and offset stand for the group's
        return PlaneGroups(n[rep], d[rep], lower, upper, albedo.astype(np.float64), group_of, order, starts, scale, v)


def _plane_keys(v: np.ndarray, lo: np.ndarray, scale: float):
    """Per triangle (T, 3, 3): whether it has an area, its plane key (quantised normal, offset and
    tile), unit normal (the largest component positive: one orientation per plane) and offset."""
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    length = np.linalg.norm(cross, axis=1)
    valid = length > 1e-12 * scale * scale
    n = np.divide(cross, length[:, None], out=np.zeros_like(cross), where=valid[:, None])
    largest = np.take_along_axis(n, np.argmax(np.abs(n), axis=1)[:, None], axis=1)
    n *= np.where(largest < 0.0, -1.0, 1.0)
    centroid = v.mean(axis=1)
    d = np.einsum("ij,ij->i", n, centroid)
    # The tile of the centroid is part of the key: coplanar pieces far apart (the same wall plane
    # of two distant houses) are separate groups, or their joint box would span the gap.
    tile = np.floor((centroid - lo) / (scale / PLANE_TILES))
    key = np.concatenate([np.round(n / NORMAL_QUANTUM), np.round(d / (OFFSET_QUANTUM * scale))[:, None], tile], axis=1)
    return valid, key, n, d


def _box_distance(lo_a, hi_a, lo_b, hi_b) -> np.ndarray:
    gap = np.maximum(0.0, np.maximum(lo_b - hi_a, lo_a - hi_b))
    return np.linalg.norm(gap, axis=-1)


def _box_support(lo, hi, normal, offset):
    """min and max of normal . x - offset over each box (broadcasting over the leading axes)."""
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    mid = np.sum(centre * normal, axis=-1) - offset
    spread = np.sum(half * np.abs(normal), axis=-1)
    return mid - spread, mid + spread


def _max_over_group_vertices(planes: PlaneGroups, groups: np.ndarray, normal: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """For pairs k: the largest normal[k] . x - offset[k] over the vertices of group groups[k]'s
    triangles (exact, unlike the box)."""
    counts = planes.starts[groups + 1] - planes.starts[groups]
    if counts.sum() == 0:
        return np.full(len(groups), -np.inf)
    pair = np.repeat(np.arange(len(groups)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    tris = planes.order[planes.starts[groups][pair] + local]
    values = np.einsum("tvi,ti->tv", planes.vertices[tris], normal[pair]).max(axis=1) - offset[pair]
    out = np.full(len(groups), -np.inf)
    np.maximum.at(out, pair, values)
    return out


# --- bounds --------------------------------------------------------------------------------------


def bounds_decision(scene: SceneData, settings: Settings, planes: Optional[PlaneGroups]):
    """What the volume covers: (lower, upper, whether the grid adds its automatic margin cell,
    Decision). `planes` (PlaneGroups.of(scene)) is needed for the 'lit' rule without explicit
    bounds; None there (too many planes) covers every triangle. Raises NothingToBake when the sun
    lights nothing that faces a receiver."""
    if settings.bounds is not None:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in settings.bounds)
        return lo, hi, False, Decision("bounds", [lo, hi], "set in the settings", False)
    lo, hi = scene.bounds()
    if settings.bounds_rule == "all":
        return lo, hi, True, Decision("bounds", [lo, hi], "the box of every triangle (bounds rule 'all')", False)
    if planes is None:
        return lo, hi, True, Decision(
            "bounds", [lo, hi], f"the box of every triangle: the scene has more than the {MAX_PLANES} distinct "
            "planes the planner pairs up", True)
    found = lit_bounds(scene, planes, settings.focus_planes)
    if found is None:
        raise NothingToBake(nothing_lit_message(scene))
    box_lo, box_hi, senders, pairs = found
    if pairs == 0:
        raise NothingToBake(
            f"the sun lights {senders} plane(s), but none faces another surface that could receive its bounce light "
            "(a lone plane, or the sunlit outside of a closed shell such as a sky dome): nothing to bake")
    cut = [f"{a}: {l:.3g}..{h:.3g} m" for a, l, h, sl, sh in zip("xyz", box_lo, box_hi, lo, hi) if l > sl + 1e-9 or h < sh - 1e-9]
    reason = f"the surfaces that exchange bounce light ({pairs} lit plane -> receiver pairs)"
    reason += "; cut to " + ", ".join(cut) + " of the scene's box" if cut else "; the whole scene"
    return box_lo, box_hi, True, Decision("bounds", [box_lo, box_hi], reason, True)


def lit_groups(scene: SceneData, planes: PlaneGroups) -> dict[int, np.ndarray]:
    """For each sun with any strength (by index): the groups its planning shadow map sees."""
    lo, hi = scene.bounds()
    whole = make_grid(lo, hi, 1)
    out = {}
    for k, sun in enumerate(scene.suns):
        if max(sun.irradiance) <= 0.0:
            continue
        view = rsm.make_view(whole, scene, sun, PLANNING_RSM_SIZE)
        seen = rsm.render_rsm_cpu(rsm.prepare_triangles(scene, sun, view), view).triangle
        tris = np.unique(seen[seen >= 0])
        groups = planes.group_of[tris]
        out[k] = np.unique(groups[groups >= 0])
    return out


def lit_bounds(scene: SceneData, planes: PlaneGroups, focus_planes=None):
    """(lower, upper, lit sender planes, pairs) of the 'lit' rule (module docstring), or None when
    no plane with albedo > 0 is lit. pairs == 0: nothing lit faces a receiver (no box: _bounds
    refuses the bake)."""
    G = planes.count
    size = np.max(planes.upper - planes.lower, axis=1)
    reach = REACH_FACTOR * size
    receiver = planes.albedo > 0.0
    # A receiver counts by its part in view: its box clipped to the box of the focus region.
    recv_lo, recv_hi = planes.lower, planes.upper
    if focus_planes is not None:
        f = np.asarray(focus_planes, dtype=np.float64)
        _, top = _box_support(planes.lower[:, None, :], planes.upper[:, None, :], f[None, :, :3], -f[None, :, 3])
        receiver &= np.all(top >= 0.0, axis=1)  # not wholly outside any focus plane
        focus = focus_box(f, *scene.bounds())
        if focus is None:
            receiver[:] = False
        else:
            recv_lo, recv_hi = np.maximum(planes.lower, focus[0]), np.minimum(planes.upper, focus[1])
            receiver &= np.all(recv_lo <= recv_hi, axis=1)
    recv_reach = REACH_FACTOR * np.max(np.maximum(recv_hi - recv_lo, 0.0), axis=1)
    tolerance = SIDE_TOLERANCE * planes.scale
    region_lo = np.full(3, np.inf)
    region_hi = np.full(3, -np.inf)
    senders_seen: set[int] = set()
    pairs = 0
    for k, groups in lit_groups(scene, planes).items():
        sun = np.asarray(scene.suns[k].direction)
        groups = groups[planes.albedo[groups] > 0.0]
        if len(groups) == 0:
            continue
        senders_seen.update(int(g) for g in groups)
        # The lit side: the plane's normal turned against the sun's travel direction.
        facing = planes.normal[groups] @ sun
        side = np.where(facing > 0.0, -1.0, 1.0)
        lit_normal = planes.normal[groups] * side[:, None]
        lit_offset = planes.offset[groups] * side
        for start in range(0, len(groups), 256):
            g = groups[start : start + 256]
            gi = np.arange(start, start + len(g))
            dist = _box_distance(planes.lower[g][:, None], planes.upper[g][:, None], recv_lo[None], recv_hi[None])
            near = dist <= np.minimum(reach[g][:, None], recv_reach[None, :])
            near &= receiver[None, :] & (g[:, None] != np.arange(G)[None, :])
            _, box_front = _box_support(recv_lo[None], recv_hi[None], lit_normal[gi][:, None], lit_offset[gi][:, None])
            near &= box_front > tolerance
            rows, cols = np.nonzero(near)
            if len(rows) == 0:
                continue
            front = _max_over_group_vertices(planes, cols, lit_normal[gi[rows]], lit_offset[gi[rows]]) > tolerance
            rows, cols = rows[front], cols[front]
            if len(rows) == 0:
                continue
            pairs += len(rows)
            s, r = g[rows], cols
            pair_reach = np.minimum(reach[s], recv_reach[r])[:, None]
            # The sender within reach of the receiver's part, and that part within reach of the sender.
            for a_lo, a_hi, b_lo, b_hi in (
                (planes.lower[s], planes.upper[s], recv_lo[r], recv_hi[r]),
                (recv_lo[r], recv_hi[r], planes.lower[s], planes.upper[s]),
            ):
                lo = np.maximum(a_lo, b_lo - pair_reach)
                hi = np.minimum(a_hi, b_hi + pair_reach)
                ok = np.all(lo <= hi, axis=1)
                if ok.any():
                    region_lo = np.minimum(region_lo, lo[ok].min(axis=0))
                    region_hi = np.maximum(region_hi, hi[ok].max(axis=0))
    if not senders_seen:
        return None
    return region_lo, region_hi, len(senders_seen), pairs


def nothing_lit_message(scene: SceneData) -> str:
    if all(s.direction[2] > 0.0 for s in scene.suns):
        return "the sun is below the horizon and lights no surface that reflects light: nothing to bake"
    return ("the sun lights no surface that reflects light (every surface it reaches is black, or something "
            "blocks it, such as a sky dome or a large object: exclude it from the bake)")


# --- resolution ----------------------------------------------------------------------------------


def grid_decision(lower, upper, auto_margin: bool, scene: SceneData, settings: Settings, backend: str):
    """The grid over [lower, upper] (plus a margin cell per axis for automatic bounds) from the
    resolution, or the cell size within the memory budget; with its Decision."""
    grid, decision = _grid_decision(lower, upper, auto_margin, scene, settings, backend)
    if settings.transport != "rays":
        return grid, decision
    aligned, shifts = align_to_surfaces(grid, lower, upper, scene)
    if aligned != grid:
        grown = [a for a, n, m in zip("xyz", grid.dims, aligned.dims) if m > n]
        moved = ", ".join(f"{s:+.2f} along {a}" for a, s in zip("xyz", shifts) if s)
        what = "; ".join(part for part in (f"grown by a cell along {', '.join(grown)}" if grown else "",
                                           f"shifted by {moved} cells" if moved else "") if part)
        decision.reason += f"; {what} so that axis-aligned surfaces lie between the probes"
        decision.value = list(aligned.dims)
    return aligned, decision


def _grid_decision(lower, upper, auto_margin: bool, scene: SceneData, settings: Settings, backend: str):
    margin = 1 if auto_margin else 0
    budgeted = settings.transport == "rays" and settings.cell_size is None and settings.probe_budget is not None
    if settings.cell_size is None and not budgeted:
        grid = grid_for((lower, upper), None if auto_margin else (lower, upper), settings.resolution)
        return grid, Decision("resolution", list(grid.dims), f"{settings.resolution} cells along the longest side (set in the settings)", False)
    extent = np.asarray(upper) - np.asarray(lower)
    if budgeted:
        cell, why = budget_cell_size(scene, lower, upper, settings.probe_budget)
        grid, decision = _sized_grid(lower, upper, extent, cell, margin, scene, settings, backend)
        if grid.cell_size <= cell * (1.0 + 1e-9):
            decision.reason = f"{grid.cell_size:.3g} m cells: {why}"
        else:
            decision.reason = f"{why}; {decision.reason}"
        return grid, decision
    return _sized_grid(lower, upper, extent, float(settings.cell_size), margin, scene, settings, backend)


def _sized_grid(lower, upper, extent, cell: float, margin: int, scene: SceneData, settings: Settings, backend: str):
    """The grid of cells of about `cell` over the box, coarsened until it fits the memory budget."""
    budget = settings.memory_budget_bytes or memory.available_memory_bytes()
    asked = cell
    for _ in range(64):
        dims = tuple(max(1, math.ceil(e / cell - 1e-9)) + margin for e in extent)
        grid = make_grid(lower, upper, dims, margin_cells=margin)
        # 'auto' occlusion counts as built: the estimate is an upper bound.
        probe = dataclasses.replace(settings, occlusion=bool(settings.occlusion),
                                    rsm_size=auto_rsm_size(grid, scene) if settings.rsm_size == AUTO else settings.rsm_size)
        need = memory.estimate_bake_bytes(grid, probe, scene, backend)["peak"]
        if budget is None or need <= budget:
            break
        cell *= 2.0 ** (1.0 / 3.0)  # halves the cells per step, about
    else:
        raise memory.BakeTooLarge(f"no cell size fits the memory budget of {budget / 1e9:.2g} GB")
    if cell == asked:
        reason = f"{grid.cell_size:.3g} m cells from the cell size {asked:.3g} m"
    else:
        reason = (f"the cell size {asked:.3g} m needs more than the memory budget ({budget / 1e9:.2g} GB): "
                  f"coarsened to {grid.cell_size:.3g} m")
    return grid, Decision("resolution", list(grid.dims), reason, True)


def auto_rsm_size(grid: Grid, scene: SceneData) -> int:
    """The power of two that gives RSM_TEXELS_PER_CELL texels across a cell for every sun's view
    of the grid, within RSM_SIZE_LIMITS."""
    need = 1
    for sun in scene.suns:
        side = rsm.make_view(grid, scene, sun, 1).texel_size  # a 1-texel map: its texel is the side
        need = max(need, math.ceil(side / grid.cell_size * RSM_TEXELS_PER_CELL))
    size = 1 << max(0, math.ceil(math.log2(need)))
    return int(min(max(size, RSM_SIZE_LIMITS[0]), RSM_SIZE_LIMITS[1]))


def crossing_steps(scene: SceneData, grid: Grid) -> int:
    """Steps light needs to cross the cells the triangles occupy (their box's cell counts, summed)."""
    lo, hi = scene.bounds()
    origin, h = np.asarray(grid.origin), grid.cell_size
    dims = np.asarray(grid.dims)
    first = np.clip(np.floor((lo - origin) / h), 0, dims - 1)
    last = np.clip(np.floor((hi - origin) / h), 0, dims - 1)
    return int(np.sum(last - first + 1))


# --- occlusion -----------------------------------------------------------------------------------


def occlusion_needed(planes: Optional[PlaneGroups], grid: Grid, scene: SceneData) -> tuple[bool, str]:
    """Whether to build the geometry volume, with the reason, for the plan. It is built whenever a
    surface lies inside the volume: besides blocking light between surfaces, a surface's own
    geometry volume damps the lattice's spread of its bounce light back onto itself (measured with
    the accuracy tool: window_room 76.6% rRMSE without it, 64.2% with; the analytic sunlit floor's
    self-illumination 0.248 without, 0.174 with: docs/accuracy/planner.md). So it is skipped only
    when no surface lies inside the volume (bounds over open air that bounce light crosses). The
    reason also says whether a surface lies between two others (blocking_plane)."""
    lo, hi = np.asarray(grid.origin), np.asarray(grid.upper)
    damping = "its surfaces' own geometry volume also keeps their bounce light from spreading back onto them"
    if planes is None:
        tris = scene.triangles
        touching = np.all(tris.max(axis=1) >= lo, axis=1) & np.all(tris.min(axis=1) <= hi, axis=1)
        if not touching.any():
            return False, "skipped: no surface lies inside the volume, so nothing can block light there"
        return True, f"built: surfaces lie inside the volume (more than {MAX_PLANES} planes, not analysed); {damping}"
    inside = np.flatnonzero(np.all(planes.upper >= lo, axis=1) & np.all(planes.lower <= hi, axis=1))
    clipped = _clipped_points(planes, inside, lo, hi) if len(inside) else None
    if len(inside) == 0 or (clipped is not None and len(clipped[0]) == 0):
        return False, "skipped: no surface lies inside the volume, so nothing can block light there"
    if clipped is None:
        return True, f"built: {len(inside)} planes in the volume (not analysed); {damping}"
    blocker = blocking_plane(planes, inside, *clipped)
    if blocker is None:
        return True, f"built: no surface lies between two others, but {damping}"
    t = planes.triangles(blocker)[0]
    return True, (f"built: surfaces lie on both sides of the plane of triangle {int(t)} (normal "
                  f"{_fmt(planes.normal[blocker])}), so it can block light between them")


def blocking_plane(planes: PlaneGroups, groups: np.ndarray, points: np.ndarray, owner: np.ndarray) -> Optional[int]:
    """A group whose plane has other surfaces (points, owned by groups) strictly on both sides, or
    None. A surface can block light between two points only if they lie on opposite sides of its
    plane (the segment between them crosses it there): with none such, nothing blocks any path (a
    lone floor, two facing walls, the inside of a convex room, one convex object)."""
    tolerance = SIDE_TOLERANCE * planes.scale
    for g in groups:
        side = points @ planes.normal[g] - planes.offset[g]
        others = owner != g
        if np.any(others & (side > tolerance)) and np.any(others & (side < -tolerance)):
            return int(g)
    return None


def _clipped_points(planes: PlaneGroups, groups: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """The vertices of the groups' triangles clipped to the box [lo, hi] (Sutherland-Hodgman
    against its 6 planes; triangles wholly inside keep their 3 vertices), with their groups; None
    when more than MAX_CLIPPED triangles cross the box (the clipping is a Python loop)."""
    tris = np.concatenate([planes.triangles(g) for g in groups])
    owner_of = planes.group_of[tris]
    v = planes.vertices[tris]
    whole = np.all((v >= lo) & (v <= hi), axis=(1, 2))
    if np.count_nonzero(~whole) > MAX_CLIPPED:
        return None
    points = [v[whole].reshape(-1, 3)]
    owners = [np.repeat(owner_of[whole], 3)]
    for t, g in zip(v[~whole], owner_of[~whole]):
        polygon = clip_polygon_to_box(list(t), lo, hi)
        if polygon:
            points.append(np.asarray(polygon))
            owners.append(np.full(len(polygon), g))
    return np.concatenate(points), np.concatenate(owners)


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"
