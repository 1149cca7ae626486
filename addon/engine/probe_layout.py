"""Where the 'rays' transport's probes go (planner.py's grid decision calls these): the cell size
that puts a probe budget on the surfaces inside the bounds (budget_cell_size), and the grid moved
off the axis-aligned surfaces so that no probe lies on one (align_to_surfaces)."""

from __future__ import annotations

import math

import numpy as np

from .grid import Grid
from .occlusion import clip_polygon_to_box
from .scene import SceneData

# Triangles crossing a box that are clipped exactly (a Python loop); beyond, the rest count by the
# fraction of their own box inside (surface_area_in, planner's occlusion analysis).
MAX_CLIPPED = 20000

# Probes per square metre of surface per cell-area: measured on the sample scenes (cornell_open at
# 48 cells: 72 m^2 of surface, h = 1/12 m, 22,400 probes, 2.15 A / h^2; window_room and courtyard
# 2.0-2.4): each surface's dual cells hold about two layers of probes on each side.
PROBES_PER_CELL_AREA = 2.2
# The budget's cells along the longest side of the bounds stay within these.
BUDGET_CELLS = (8, 256)


def budget_cell_size(scene: SceneData, lower, upper, probe_budget: int) -> tuple[float, str]:
    """The cell size that puts about `probe_budget` probes on the surfaces inside [lower, upper]
    (PROBES_PER_CELL_AREA A / h^2 = budget), within BUDGET_CELLS cells along the longest side, and
    why."""
    area = surface_area_in(scene, lower, upper)
    longest = float(np.max(np.asarray(upper) - np.asarray(lower)))
    h = math.sqrt(PROBES_PER_CELL_AREA * area / probe_budget) if area > 0.0 else longest / BUDGET_CELLS[0]
    h = min(max(h, longest / BUDGET_CELLS[1]), longest / BUDGET_CELLS[0]) if longest > 0.0 else max(h, 1e-6)
    return h, f"{area:.3g} m^2 of surfaces in the bounds, about {probe_budget:,} probes (the probe budget)"


def surface_area_in(scene: SceneData, lower, upper) -> float:
    """Area (m^2) of the triangles' parts inside the box: whole triangles inside count whole,
    those crossing its faces are clipped (clip_polygon_to_box; beyond MAX_CLIPPED crossing
    triangles, the rest count by the fraction of their box inside)."""
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    total = 0.0
    crossing_left = MAX_CLIPPED
    for start in range(0, len(scene.triangles), 1 << 18):
        v = scene.triangles[start : start + (1 << 18)].astype(np.float64)
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        t_lo, t_hi = v.min(axis=1), v.max(axis=1)
        inside = np.all((t_lo >= lo) & (t_hi <= hi), axis=1)
        touching = np.all((t_hi >= lo) & (t_lo <= hi), axis=1) & ~inside & (area > 0.0)
        total += float(area[inside].sum())
        for t in np.flatnonzero(touching):
            if crossing_left > 0:
                crossing_left -= 1
                polygon = clip_polygon_to_box(list(v[t]), lo, hi)
                if len(polygon) >= 3:
                    p = np.asarray(polygon)
                    total += 0.5 * float(np.linalg.norm(np.cross(p[1:-1] - p[0], p[2:] - p[0]), axis=1).sum())
            else:
                span = np.maximum(t_hi[t] - t_lo[t], 1e-12)
                overlap = np.clip(np.minimum(t_hi[t], hi) - np.maximum(t_lo[t], lo), 0.0, None)
                total += float(area[t] * np.prod(np.where(span > 1e-9, overlap / span, 1.0)))
    return total


# Candidate shifts per axis when aligning a grid to the surfaces (align_to_surfaces): 1/64 of the
# slack apart.
ALIGN_STEPS = 64
# How far (in cells) axis-aligned surfaces are kept from the probe planes. Not as far as possible:
# a receiver reads the probes in front of it, and the closer they are the less they see its
# surroundings from another place (on courtyard at 32 cells, moving its floor from 0.17 cell to
# half a cell below its probes raised the relative RMSE from 12.3% to 13.8%); a tenth of a cell
# keeps a probe clear of its surface in float32 and of the lookup's 0.05-cell ramps.
PROBE_CLEARANCE = 0.1
# Axis-aligned planes considered per axis: the largest by area (a million-triangle scene has few
# distinct ones that matter).
ALIGN_PLANES = 4096


def align_to_surfaces(grid: Grid, lower, upper, scene: SceneData) -> tuple[Grid, tuple[float, float, float]]:
    """The grid moved (by at most half a cell, keeping [lower, upper] covered) so that no
    axis-aligned surface lies within PROBE_CLEARANCE of a probe plane (the cell centres'
    coordinates), and its shift in cells per axis: a probe on a surface would see both its sides
    (probes.py), and a receiver on it would read it from behind. The smallest shift that clears
    every such surface; where the grid has no room to move (bounds a whole number of cells long),
    it first grows by one cell along that axis, half a cell on each side; where no shift clears
    them all, the one that keeps them farthest (ties: the smallest)."""
    h = grid.cell_size
    origin = np.asarray(grid.origin, dtype=np.float64)
    dims = list(grid.dims)
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    coordinates = _axis_aligned_planes(scene)
    shifts = [0.0, 0.0, 0.0]
    for axis in range(3):
        for grown in (False, True):
            if grown:
                dims[axis] += 1
                origin[axis] -= 0.5 * h
            chosen, clearance = _best_shift(origin[axis], dims[axis], h, lower[axis], upper[axis], coordinates[axis])
            if clearance >= PROBE_CLEARANCE - 1e-9 or grown:
                break
        shifts[axis] = float(chosen / h)
        origin[axis] += chosen
    moved = Grid(tuple(float(o) for o in origin), grid.cell_size, tuple(int(n) for n in dims))
    if moved == grid:
        return grid, (0.0, 0.0, 0.0)
    return moved, tuple(round(s, 6) for s in shifts)


def _best_shift(origin: float, cells: int, h: float, low_box: float, high_box: float, planes: np.ndarray) -> tuple[float, float]:
    """(shift, clearance in cells) along one axis: the smallest shift of the origin (keeping the
    box covered, at most half a cell) that keeps every plane PROBE_CLEARANCE from a probe plane,
    else the one with the largest clearance; (0, inf) when nothing constrains it."""
    top = origin + h * cells
    low, high = max(high_box - top, -0.5 * h), min(low_box - origin, 0.5 * h)  # the origin may move within [low, high]
    planes = planes[(planes >= origin + low) & (planes <= top + high)]
    if len(planes) == 0:
        return 0.0, math.inf
    if high - low < 1e-9 * h:
        candidates = np.array([0.0])
    else:
        candidates = np.concatenate([[0.0], np.linspace(low, high, ALIGN_STEPS + 1)])
    phase = np.mod((planes[None, :] - origin - candidates[:, None]) / h - 0.5, 1.0)
    clearance = np.min(np.minimum(phase, 1.0 - phase), axis=1)
    enough = np.flatnonzero(clearance >= PROBE_CLEARANCE - 1e-9)
    best = enough if len(enough) else np.flatnonzero(clearance >= clearance.max() - 1e-9)
    index = best[np.argmin(np.abs(candidates[best]))]
    return float(candidates[index]), float(clearance[index])


def _axis_aligned_planes(scene: SceneData) -> list[np.ndarray]:
    """Per axis: the distinct coordinates of the triangles facing along it (to 1e-6 of the
    scene's size), the ALIGN_PLANES largest by area; cached on the scene."""
    cached = scene.__dict__.get("_axis_aligned")
    if cached is not None and cached[0] is scene.triangles:
        return cached[1]
    lo, hi = scene.bounds()
    quantum = 1e-6 * max(float(np.max(hi - lo)), 1e-12)
    out: list[list] = [[], [], []]
    for start in range(0, len(scene.triangles), 1 << 18):
        v = scene.triangles[start : start + (1 << 18)].astype(np.float64)
        cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        for axis in range(3):
            facing = (area > 0.0) & (np.abs(cross[:, axis]) >= (1.0 - 1e-9) * 2.0 * area)
            out[axis].append((np.round(v[facing, 0, axis] / quantum), area[facing]))
    planes = []
    for axis in range(3):
        keys = np.concatenate([k for k, _ in out[axis]]) if out[axis] else np.zeros(0)
        areas = np.concatenate([a for _, a in out[axis]]) if out[axis] else np.zeros(0)
        unique, inverse = np.unique(keys, return_inverse=True)
        total = np.bincount(inverse.reshape(-1), weights=areas) if len(unique) else np.zeros(0)
        keep = np.argsort(-total, kind="stable")[:ALIGN_PLANES]
        planes.append(unique[keep] * quantum)
    scene.__dict__["_axis_aligned"] = (scene.triangles, planes)
    return planes
