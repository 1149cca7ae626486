"""One grid, or one set of cascade levels, for every frame of a sequence.

A frame sequence (a moving sun, moving objects, a moving camera) is written into one image and
VDB sequence, which holds frames on one grid only. With explicit bounds every frame plans the same
grid anyway. With automatic bounds each frame would fit a box of its own, so the sequence is
planned once here:

    regions = {frame: frame_region(scene_at_frame, settings)}      what automatic bounds cover
    plan = plan_sequence(regions, settings, scene, backend)        one layout for the union
    bake(scene_at_frame, settings, layout=plan.layout(frame))      every frame on that layout

The union's grid is sized as the planner sizes automatic bounds (margin cell, cell size or
resolution, memory budget of the backend that runs); with a cell size and cascades the levels are
planned over the union grown by a finest cell (the margin that keeps surfaces on its faces
inside), centred where the caller says (the add-on: the camera at the first frame, the same on
every machine of a farm that splits the range). A sequence already baked (`KeptGrid`) keeps its
grid when that grid still holds the union with the automatic rule's margin and was sized the same
way, so its earlier frames stay in the sequence. Each frame's layout carries the decisions made
here (the frame's own bounds decision, widened to the union, and the resolution or cascades)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from . import cascade_layout, planner
from .backends import with_transport
from .decision import Decision
from .grid import Grid
from .planner import VolumeLayout
from .scene import SceneData
from .settings import Settings


@dataclass
class FrameRegion:
    """What automatic bounds cover at one frame, before the grid's margin, and the planner's
    bounds decision for it."""

    lower: np.ndarray
    upper: np.ndarray
    decision: Decision


def frame_region(scene: SceneData, settings: Settings) -> FrameRegion:
    """The frame's region (planner.bounds_decision). Raises planner.NothingToBake: a sun without
    strength; with the 'lit' rule, the planner's reasons."""
    planner.require_light(scene)
    planes = planner.PlaneGroups.of(scene) if settings.bounds is None and settings.bounds_rule == "lit" else None
    lower, upper, _, decision = planner.bounds_decision(scene, settings, planes)
    return FrameRegion(np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64), decision)


def sizing(settings: Settings) -> dict:
    """What a sequence grid was sized with: a stored grid is kept only for the same sizing."""
    resolution = list(settings.resolution) if isinstance(settings.resolution, (tuple, list)) else int(settings.resolution)
    return {"rule": settings.bounds_rule, "resolution": resolution, "cell_size": settings.cell_size,
            "probe_budget": settings.probe_budget, "transport": settings.transport}


@dataclass
class KeptGrid:
    """The grid of a sequence already baked, what it was sized with (sizing()), and the frames of
    it that this run does not bake (they stay in the sequence only if the grid is kept)."""

    grid: Grid
    sizing: dict
    frames: list[int]


PLAN_FORMAT = 1


@dataclass
class SequencePlan:
    """levels: the grids every frame fills, finest first (one for a single grid). bounds: the box
    of a single grid, or the bounds the cascade levels were planned in. decisions: per frame, the
    layout decisions made for it. kept: whether a baked sequence's grid was kept."""

    levels: list[Grid]
    bounds: tuple
    decisions: dict[int, list[Decision]]
    sizing: Optional[dict]
    kept: bool = False
    default_decisions: list[Decision] = field(default_factory=list)

    @property
    def grid(self) -> Grid:
        return self.levels[0]

    @property
    def cascaded(self) -> bool:
        return len(self.levels) > 1

    @classmethod
    def of_grid(cls, grid: Grid) -> "SequencePlan":
        """A sequence on a grid found elsewhere (the one in the file, for a frame with nothing to
        bake and nothing to plan from); sizing None: nothing to store for it."""
        decision = Decision("bounds", [list(grid.origin), list(grid.upper)], "nothing to bake at this frame: the baked sequence's grid", False)
        return cls([grid], (tuple(grid.origin), tuple(grid.upper)), {}, None, True, [decision])

    def layout(self, frame: int) -> VolumeLayout:
        """The layout frame `frame` bakes with."""
        return VolumeLayout(list(self.levels), list(self.decisions.get(frame, self.default_decisions)))

    # A farm plans once and ships the plan to every machine (the CLI's `plan` command and --plan):
    # the JSON keeps every float exactly (Python writes the shortest repr that reads back the same),
    # so each machine bakes on the same grids with the same decisions, hence the same frame keys.
    def to_json(self) -> dict:
        return {"format": PLAN_FORMAT, "levels": [level.to_json() for level in self.levels],
                "bounds": [[float(v) for v in corner] for corner in self.bounds],
                "decisions": {str(frame): [d.to_json() for d in ds] for frame, ds in self.decisions.items()},
                "sizing": self.sizing, "kept": self.kept,
                "default_decisions": [d.to_json() for d in self.default_decisions]}

    @classmethod
    def from_json(cls, data: dict) -> "SequencePlan":
        if data.get("format") != PLAN_FORMAT:
            raise ValueError(f"not a sequence plan of format {PLAN_FORMAT} (format {data.get('format')!r})")
        return cls([Grid.from_json(level) for level in data["levels"]],
                   tuple(tuple(float(v) for v in corner) for corner in data["bounds"]),
                   {int(frame): [Decision.from_json(d) for d in ds] for frame, ds in data["decisions"].items()},
                   data["sizing"], bool(data["kept"]), [Decision.from_json(d) for d in data["default_decisions"]])


def holds(grid: Grid, lower, upper) -> bool:
    """Whether a sequence grid keeps the box [lower, upper] inside with the auto rule's margin
    (half a cell on every side)."""
    margin = 0.5 * grid.cell_size * (1.0 - 1e-6)
    return bool(np.all(np.asarray(lower) >= np.asarray(grid.origin) + margin)
                and np.all(np.asarray(upper) <= np.asarray(grid.upper) - margin))


def frame_ranges(frames) -> str:
    """Frames as ranges: [1, 2, 3, 7] -> '1-3, 7'."""
    frames = sorted(frames)
    out, start = [], None
    for i, f in enumerate(frames):
        if start is None:
            start = f
        if i + 1 == len(frames) or frames[i + 1] != f + 1:
            out.append(str(start) if start == f else f"{start}-{f}")
            start = None
    return ", ".join(out)


def plan_sequence(regions: dict[int, FrameRegion], frames, settings: Settings, scene: SceneData, backend: str,
                  kept: Optional[KeptGrid] = None, centre=None, box: Optional[tuple] = None) -> SequencePlan:
    """One layout for `frames` (module docstring). regions: the frames' regions (frames with
    nothing to bake have none); box: the (lower, upper) to use when no frame has a region (a
    frame with nothing to bake still gets a black volume on a grid). settings and scene: a frame's
    (the memory estimate of a cell size reads its triangles); backend: the one that runs;
    centre: where the finest cascade level is centred. A transport 'auto' is decided first, as
    each frame's bake decides it (backends.with_transport): the grid depends on it."""
    settings, _ = with_transport(settings)
    frames = sorted(set(int(f) for f in frames))
    if regions:
        lower = np.min([r.lower for r in regions.values()], axis=0)
        upper = np.max([r.upper for r in regions.values()], axis=0)
    elif box is not None:
        lower, upper = (np.asarray(v, dtype=np.float64) for v in box)
    else:
        raise ValueError("plan_sequence needs a region or a box")
    several = len(frames) > 1

    def bounds_of(frame: int, value, note: str, empty_reason: str) -> Decision:
        region = regions.get(frame)
        if region is None:
            return Decision("bounds", value, empty_reason + note, False)
        return Decision("bounds", value, region.decision.reason + note, region.decision.automatic)

    if settings.cell_size is not None and settings.cascades != 1:
        bounds = (tuple(lower - settings.cell_size), tuple(upper + settings.cell_size))
        levels, decision = cascade_layout.cascade_decision_for(
            bounds[0], bounds[1], False, dataclasses.replace(settings, bounds=bounds, cascade_centre=centre))
        if len(levels) > 1:
            value = [list(bounds[0]), list(bounds[1])]
            note = f"; the union over frames {frame_ranges(frames)}, one set of cascade levels"
            per_frame = {f: [bounds_of(f, value, note, "nothing to bake at this frame"), decision] for f in frames}
            return SequencePlan(levels, bounds, per_frame, sizing(settings), False,
                                [bounds_of(-1, value, note, "nothing to bake at this frame"), decision])
    wanted = sizing(settings)
    is_kept = kept is not None and bool(kept.frames) and kept.sizing == wanted and holds(kept.grid, lower, upper)
    if is_kept:
        grid = kept.grid
        resolution = Decision("resolution", list(grid.dims),
                              f"kept from the baked sequence (frames {frame_ranges(kept.frames)}), whose grid holds these frames", True)
        value = [list(grid.origin), list(grid.upper)]
        note = f"; the baked sequence's volume (frames {frame_ranges(kept.frames)}) holds it and is kept"
    else:
        grid, resolution = planner.grid_decision(lower, upper, True, scene, settings, backend)
        value = [lower.tolist(), upper.tolist()]
        note = f"; widened to the union over frames {frame_ranges(frames)}, one grid for the sequence" if several else ""
    _, cascades = cascade_layout.cascade_decision_for(lower, upper, True, settings)
    empty = "nothing to bake at this frame: the sequence's box"
    per_frame = {f: [bounds_of(f, value, note, empty), resolution, cascades] for f in frames}
    return SequencePlan([grid], (tuple(grid.origin), tuple(grid.upper)), per_frame, wanted, is_kept,
                        [bounds_of(-1, value, note, empty), resolution, cascades])
