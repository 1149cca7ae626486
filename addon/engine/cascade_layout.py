"""Cascade levels (Kaplanyan & Dachsbacher 2010): nested grids, each twice the cell size of the one
inside it, centred on a point and snapped to their own cells; how many a bake gets and why
(cascade_decision_for, called by planner.py and sequence.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .decision import Decision
from .grid import Grid
from .settings import AUTO, Settings

# The most cascade levels of the 'rays' transport: Blender's node group reads each of its levels
# with about 590 nodes (probes, planes and the pieces' visibility), and EEVEE compiles a material
# with at most 64 KiB of node inputs (its uniform block): 3 levels need 66,960 bytes and fail to
# compile (measured with Blender 5.0, tests/blender/test_writeback.py), 2 compile.
MAX_RAYS_CASCADES = 2


def cascade_decision_for(lower, upper, auto_margin: bool, settings: Settings) -> tuple[list[Grid], Decision]:
    """The cascade levels (finest first; [] for one grid) and the Decision."""
    levels, decision = _cascade_levels(lower, upper, auto_margin, settings)
    if settings.transport == "rays" and len(levels) > MAX_RAYS_CASCADES:
        if settings.cascades != AUTO:
            raise ValueError(f"the 'rays' transport bakes at most {MAX_RAYS_CASCADES} cascade levels (EEVEE cannot compile the "
                             f"node group of more), not {settings.cascades}")
        capped = dataclasses.replace(settings, cascades=MAX_RAYS_CASCADES)
        levels, decision = _cascade_levels(lower, upper, auto_margin, capped)
        reason = decision.reason.replace(" (set in the settings)", "")
        decision = Decision("cascades", MAX_RAYS_CASCADES, reason + " (the 'rays' transport's most: EEVEE cannot compile "
                            "the node group of more levels)", True)
    return levels, decision


def _cascade_levels(lower, upper, auto_margin: bool, settings: Settings) -> tuple[list[Grid], Decision]:
    n = settings.resolution if isinstance(settings.resolution, int) else max(settings.resolution)
    extent = float(np.max(np.asarray(upper) - np.asarray(lower)))
    wanted = settings.cascades
    if wanted == 1:
        return [], Decision("cascades", 1, "one grid (set in the settings)", False)
    if wanted == AUTO:
        if settings.cell_size is None:
            return [], Decision("cascades", 1, "one grid: the resolution spreads over the bounds (cascades need a cell size)", True)
        needed = extent / settings.cell_size
        if needed <= n:
            return [], Decision("cascades", 1, f"one grid: the bounds need {math.ceil(needed)} cells of {settings.cell_size:.3g} m, "
                                                f"no more than the {n} of a level", True)
        count = 1 + math.ceil(math.log2(needed / n) - 1e-9)
        cell = settings.cell_size
    else:
        count = int(wanted)
        # The coarsest level must span the bounds with its n cells; each finer one halves the cell.
        # A cell size finer than that allows is coarsened (the reason gives the cells used).
        cell = max(settings.cell_size or 0.0, extent / n / 2 ** (count - 1))
    if n < 4:
        raise ValueError("cascades need a resolution of at least 4 cells per level")
    centre = (np.clip(np.asarray(settings.cascade_centre), lower, upper) if settings.cascade_centre is not None
              else focus_centre(lower, upper, settings.focus_planes))
    levels = cascade_grids(lower, upper, centre, n, cell, count, auto_margin)
    reason = (f"{count} nested levels of {n} cells around ({', '.join(f'{c:.3g}' for c in centre)}), cells "
              + ", ".join(f"{g.cell_size:.3g}" for g in levels) + " m" + (" (set in the settings)" if wanted != AUTO else
              f": the bounds span {extent:.3g} m, {extent / cell:.0f} cells of {cell:.3g} m"))
    return levels, Decision("cascades", count, reason, wanted == AUTO)


def focus_centre(lower, upper, focus_planes) -> np.ndarray:
    """Where the finest cascade level is centred: the middle of the focus region (the camera's
    view within the bounds) where one is given, else the middle of the bounds."""
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    if focus_planes is not None:
        box = focus_box(np.asarray(focus_planes, dtype=np.float64), lower, upper)
        if box is not None:
            return 0.5 * (box[0] + box[1])
    return 0.5 * (lower + upper)


def cascade_grids(lower, upper, centre, n: int, cell: float, count: int, margin: bool = True) -> list[Grid]:
    """`count` nested grids, finest first. Level k has cells of cell * 2^k; its box is the cube of
    n cells around `centre`, its corner snapped down to a multiple of its cell (so a moving centre
    changes a level only when it crosses one of that level's cells, and the cells of every level
    stay at fixed world positions: no flicker), clipped to the bounds (grown by a cell with
    `margin`, snapped outwards to the level's cells); the coarsest level is that whole box. Level k holds level k-1: its cube is twice as
    wide around the same centre and, for n >= 4, the snapping moves either by less than the
    difference; a coarser snap of the bounds is wider."""
    lower, upper, centre = (np.asarray(v, dtype=np.float64) for v in (lower, upper, centre))
    grids = []
    for k in range(count):
        h = cell * 2.0**k
        lo = np.floor((centre - 0.5 * n * h) / h) * h
        hi = lo + n * h
        pad = h if margin else 0.0
        bound_lo = np.floor((lower - pad) / h + 1e-9) * h
        bound_hi = np.ceil((upper + pad) / h - 1e-9) * h
        # The coarsest level covers the whole bounds, wherever the centre is.
        lo, hi = (bound_lo, bound_hi) if k == count - 1 else (np.maximum(lo, bound_lo), np.minimum(hi, bound_hi))
        dims = tuple(max(1, int(round((b - a) / h))) for a, b in zip(lo, hi))
        grids.append(Grid(tuple(float(v) for v in lo), float(h), dims))
    return grids


def focus_box(planes: np.ndarray, lower, upper):
    """The box of {x in [lower, upper] : a x + b y + c z + d >= 0 for every plane}, from the
    polytope's vertices (every triple of its planes, the box's six included, that meets inside
    all of them), or None when the region is empty."""
    faces = [np.asarray(p, dtype=np.float64) for p in planes]
    for axis in range(3):
        unit = np.eye(3)[axis]
        faces.append(np.concatenate([unit, [-float(lower[axis])]]))
        faces.append(np.concatenate([-unit, [float(upper[axis])]]))
    faces = np.asarray(faces)
    scale = max(float(np.max(np.abs(np.concatenate([lower, upper])))), 1.0)
    vertices = []
    for i in range(len(faces)):
        for j in range(i + 1, len(faces)):
            for k in range(j + 1, len(faces)):
                m = faces[[i, j, k], :3]
                if abs(np.linalg.det(m)) < 1e-12:
                    continue
                x = np.linalg.solve(m, -faces[[i, j, k], 3])
                if np.all(faces[:, :3] @ x + faces[:, 3] >= -1e-9 * scale):
                    vertices.append(x)
    if not vertices:
        return None
    v = np.asarray(vertices)
    return v.min(axis=0), v.max(axis=0)
