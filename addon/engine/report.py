"""What a bake did, as one typed record: built by bake.py (and by the constructors below for a
volume that no engine run made), saved inside the light volume, read by the add-on's panels, the
CLI and the pipeline.

`BakeReport.to_json()` is the dictionary the add-on stores and shows (`scene.lpv.last_report`
adds the Blender side's fields to it); `LightVolume.stats` is that dictionary, so scripts written
against the earlier dict keep working. `BakeReport.from_json()` reads it back, and also the stats
dict that volumes saved before the report existed hold (same keys; a missing key takes its
default, an unknown one is ignored).

Flux figures are watts per colour (R, G, B); seconds are wall-clock seconds per stage."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

RGB = list  # three floats, watts

_ZERO: tuple = (0.0, 0.0, 0.0)


def _rgb(values=_ZERO) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != 3:
        raise ValueError(f"a flux needs three colours, got {len(out)}")
    return out


@dataclass
class FluxReport:
    """The flux bookkeeping of a bake (W per colour): reflected_in_rsm = injected +
    outside_grid_at_injection; injected = in_last_step + occluded + left_grid (to float
    rounding); redistributed_by_clamp is what the negative-lobe clamp moved between faces."""

    reflected_in_rsm: RGB = field(default_factory=_rgb)
    injected: RGB = field(default_factory=_rgb)
    outside_grid_at_injection: RGB = field(default_factory=_rgb)
    occluded: RGB = field(default_factory=_rgb)
    left_grid: RGB = field(default_factory=_rgb)
    redistributed_by_clamp: RGB = field(default_factory=_rgb)
    in_last_step: RGB = field(default_factory=_rgb)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, _rgb(getattr(self, f.name)))


@dataclass
class LevelReport:
    """One level of a cascaded bake (finest first)."""

    grid: dict
    cells: int
    iterations: int
    rsm_size: Any
    occlusion: Any
    bounces: int
    seconds: dict
    reused: list
    memory_estimate_bytes: int
    plan: list


@dataclass
class BakeReport:
    """backend: 'gpu', 'cpu', or for a volume no engine run made 'none' (nothing to bake) or
    'files' (read back from a frame's files); backend_reason: why; device: the GL renderer or
    'numpy'. grid: Grid.to_json() of the finest level; cells: over every level. iterations: the
    propagation steps that ran (iterations_cap: the most allowed). plan: the planner's decisions,
    Decision.to_json() each, in order. reused: the stage-cache stages taken instead of computed.
    levels: per cascade level (empty for one grid). transport: 'rays' or 'lpv' (Settings.transport);
    the flux bookkeeping and the shadow map, occlusion and iteration fields are the 'lpv'
    transport's, the probe and ray counts the 'rays' transport's."""

    backend: str = ""
    backend_reason: str = ""
    device: str = ""
    grid: dict = field(default_factory=dict)
    cells: int = 0
    iterations: int = 0
    iterations_cap: int = 0
    rsm_size: Any = None
    rsm_texel_size: list = field(default_factory=list)
    occlusion: Any = None
    bounces: int = 0
    bounce_flux: list = field(default_factory=list)
    # Bounces 'auto': the light of the bounces after the last one baked, added as the geometric tail
    # of the last two (bounce.bounce_tail), band 0 per colour as bounce_flux; zeros otherwise.
    bounce_tail: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    suns: int = 0
    triangles: int = 0
    seconds: dict = field(default_factory=dict)
    memory_estimate_bytes: int = 0
    warnings: list = field(default_factory=list)
    plan: list = field(default_factory=list)
    reused: list = field(default_factory=list)
    flux: FluxReport = field(default_factory=FluxReport)
    levels: list = field(default_factory=list)
    # Transport 'rays' (probes.py): the probes traced, rays per probe, primary and shadow rays of
    # every bounce, the plane groups visibility.analyse dropped over its per-dual-cell limit.
    transport: str = "lpv"
    probes: int = 0
    rays_per_probe: int = 0
    rays: int = 0
    shadow_rays: int = 0
    dropped_planes: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.flux, dict):
            self.flux = FluxReport(**{k: v for k, v in self.flux.items() if k in _FLUX_FIELDS})
        self.levels = [LevelReport(**{k: v for k, v in level.items() if k in _LEVEL_FIELDS}) if isinstance(level, dict) else level
                       for level in self.levels]

    @property
    def total_seconds(self) -> float:
        return float(self.seconds.get("total", 0.0))

    def to_json(self) -> dict:
        """A plain dict (JSON types only). `levels` is left out for a single grid, as the
        earlier stats dict did."""
        out = dataclasses.asdict(self)
        if not self.levels:
            del out["levels"]
        return out

    @classmethod
    def from_json(cls, data: Optional[dict]) -> "BakeReport":
        """The report from to_json()'s dict, or from an older volume's stats dict: keys it does
        not know are ignored, missing ones take their defaults. A non-list `levels` (volumes read
        back from files once stored a level count there) is dropped."""
        data = dict(data or {})
        if not isinstance(data.get("levels", []), list):
            del data["levels"]
        return cls(**{k: v for k, v in data.items() if k in _REPORT_FIELDS})

    @classmethod
    def nothing_to_bake(cls, grid_json: dict, cells: int, message: str) -> "BakeReport":
        """The report of a frame with nothing to bake: an all-black volume, no engine run."""
        return cls(backend="none", device="nothing to bake", grid=grid_json, cells=cells,
                   seconds={"total": 0.0},
                   plan=[{"decision": "nothing to bake", "value": True, "reason": message, "automatic": True}])

    @classmethod
    def read_back(cls, level_grids: list, frame: int, iterations: int, rsm_size) -> "BakeReport":
        """The report of a volume read back from another frame's files (same inputs): level_grids
        the Grid.to_json() and cell count of each level, finest first."""
        levels = [LevelReport(grid=g, cells=c, iterations=iterations, rsm_size=rsm_size, occlusion=None, bounces=0,
                              seconds={"total": 0.0}, reused=[], memory_estimate_bytes=0, plan=[]) for g, c in level_grids]
        return cls(backend="files", device=f"read back from frame {frame}", grid=level_grids[0][0], cells=sum(c for _, c in level_grids),
                   iterations=iterations, rsm_size=rsm_size, seconds={"total": 0.0}, levels=levels if len(levels) > 1 else [])


_REPORT_FIELDS = frozenset(f.name for f in dataclasses.fields(BakeReport))
_FLUX_FIELDS = frozenset(f.name for f in dataclasses.fields(FluxReport))
_LEVEL_FIELDS = frozenset(f.name for f in dataclasses.fields(LevelReport))
