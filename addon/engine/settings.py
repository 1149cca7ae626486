"""Bake settings. The field names are public API: the add-on's scene properties and the scripting
API's overrides use the same names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

BACKENDS = ("auto", "gpu", "cpu")
AUTO = "auto"  # a setting the planner decides from the scene (planner.py)
BOUNDS_RULES = ("all", "lit")  # what automatic bounds cover (planner.py)
REEMISSION_MODES = ("directional", "beam", "cosine")  # how propagated light is re-emitted (propagate.py)
DEFAULT_REEMISSION = "directional"
# How the light gets from the sunlit surfaces into the cells: 'rays' (probes.py: rays from every
# cell against the real triangles, read with visibility, lookup.probe_irradiance_cpu), 'lpv'
# (the classic light propagation volume: shadow-map injection and cell-to-cell propagation of
# band 0+1 SH) or 'ordinates' (the same injection and propagation with the radiance kept in fixed
# directions, which a step carries on unchanged: ordinates.py).
TRANSPORTS = ("rays", "lpv", "ordinates")
# The lookup each transport's volume is read with (lookup.volume_irradiance_cpu): the propagating
# 'ordinates' one is read as the probes are.
TRANSPORT_LOOKUPS = {"rays": "visible", "lpv": "offset", "ordinates": "visible"}
# Directions per cube-face edge: D = 6 n^2 = 96, the knee of the measured curve (python -m
# tools.accuracy.transports, docs/accuracy.md): 24 directions rise again at 64^3, 216 gain 0.1-1.2
# points of the mean error for 1.3-2.1x the time and 1.2-1.8x the memory.
DEFAULT_ORDINATE_RESOLUTION = 4
DEFAULT_TRANSPORT = "lpv"  # the engine API default for now; the add-on bakes with "rays"

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]

# Final's rays per probe, what rays 'auto' bakes (planner.rays_decision). Chosen on the sample
# scenes' front (one bounce against one-bounce Cycles, 2 cores, nothing else running; python -m
# tools.accuracy.presets) from 256 rays at 40,000 probes: 512 rays took the bake from 3.0-5.6 s to
# 4.7-7.8 s and the error from 6.3/8.7/6.8/11.5/29.6% to 5.1/6.4/5.5/9.5/27.1% (cornell_open,
# window_room, courtyard, plane_room, atrium), where 80,000 probes at 256 rays took 6.1-9.9 s for
# 5.3/9.1/6.7/10.0/24.6% and 60,000 at 384 5.8-8.8 s for 4.4/7.1/5.2/9.1/23.5%. Checked on the
# held-out living room (python -m tools.accuracy.held_out), where 512 rays gave 15.1% -> 14.3%
# and 60,000 x 384 15.2%.
AUTO_RAYS = 512

# The quality presets a user picks from (panel buttons, docs/manual.md): points of the accuracy
# sweep (python -m tools.accuracy, docs/accuracy.md) on the rays transport's measured front against
# Cycles. They fix the probe budget (the cell size follows from the surfaces in the bounds:
# probe_layout.budget_cell_size) and the rays per probe; they bake every bounce that carries light
# (bounces 'auto', then the geometric tail: Cycles' diffuse GI is what an artist compares with,
# and one bounce is 28-72% darker than it on the sample scenes, python -m
# tools.accuracy.bounces); `resolution` and `iterations` are the 'lpv' transport's.
PRESETS = {
    "preview": {"transport": "rays", "probe_budget": 5000, "rays": 64, "resolution": 16, "iterations": 8, "rsm_size": 1024,
                "bounces": AUTO},
    "balanced": {"transport": "rays", "probe_budget": 20000, "rays": 128, "resolution": 32, "iterations": 16, "rsm_size": 1024,
                 "bounces": AUTO},
    "final": {"transport": "rays", "probe_budget": 40000, "rays": AUTO_RAYS, "resolution": 32, "iterations": 32, "rsm_size": 1024,
              "bounces": AUTO},
}

# The planner's settings (planner.py): the transport it picks (backends.transport_decision: the
# rays transport wherever a ray tracer runs, the ordinates one elsewhere), Final's probe budget and
# rays per probe left to the planner, the bounces the measured light calls for (bounces 'auto', as
# the presets), bounds from the lit surfaces. The add-on's defaults for a
# new scene are these. `iterations` etc. are the 'lpv' transport's, for a user who switches to it:
# there `iterations` is only the cap: propagation stops when the flux still to come is under 1% of
# what is baked (the tail bound in propagate.converged), or when light has crossed the occupied
# cells.
PLANNED = {
    "transport": AUTO,
    "probe_budget": 40000,
    "rays": AUTO,
    "resolution": 16,
    "iterations": 64,
    "rsm_size": AUTO,
    "occlusion": AUTO,
    "converge_fraction": 0.01,
    "bounces": AUTO,
    "bounds_rule": "lit",
    "cascades": 1,
}


@dataclass(frozen=True)
class Settings:
    """resolution: cells along the longest side of the bounds (cells are cubes), or (nx, ny, nz).
    cell_size: the cell side in metres; when set it replaces `resolution` (the cells the bounds
    need), and a grid over the memory budget is coarsened to fit instead of refused.
    bounds: ((xmin, ymin, zmin), (xmax, ymax, zmax)) in metres, or None for automatic bounds.
    bounds_rule: what automatic bounds cover: 'all' (the box of every triangle) or 'lit' (the
    surfaces that send or receive bounce light: planner.py; a distant ground plane is cut to the
    part near what it lights).
    focus_planes: optional half-spaces (a, b, c, d), inside where a x + b y + c z + d >= 0 (a
    camera's frustum): with bounds_rule 'lit' only receivers that reach inside them count.
    iterations: propagation steps (light moves one cell per step); with converge_fraction > 0 the
    most steps.
    converge_fraction: stop propagating once the flux still to come (the geometric tail of the
    last steps) is below this fraction of the flux baked so far; 0 runs every iteration.
    rsm_size: side of the reflective shadow map in texels, or 'auto' (planner.RSM_TEXELS_PER_CELL
    texels across a cell).
    occlusion: build the geometry volume and let it block propagation; 'auto': only where a surface
    can lie between a lit surface and a receiver (planner.py).
    bounces: light bounces to simulate (1: sun -> surface -> receiver); 'auto': add bounces while
    the next one's flux, measured before it is propagated, is at least bounce_threshold of the flux
    baked so far (at most planner.MAX_AUTO_BOUNCES; transport 'rays' goes on to at most
    planner.MOST_AUTO_BOUNCES while the geometric tail has not settled, bounce.tail_unsettled).
    bounce_threshold: see bounces.
    cascades: nested grids (Kaplanyan & Dachsbacher 2010): level 0 has `resolution` cells along
    each axis around the centre of the focus (or of the bounds), each further level twice the cell
    size, every level snapped to its own cells; 1: one grid over the bounds; 'auto': as many as
    the bounds need at `cell_size` (one grid without a cell size). cascade_layout.cascade_grids.
    cascade_centre: where the finest level is centred (the add-on passes the camera's position);
    None: the middle of the focus region, else of the bounds.
    backend: 'gpu' (moderngl compute), 'cpu' (numpy), or 'auto' (gpu where an OpenGL 4.3 context
    can be created, else cpu, with the reason in the bake's stats).
    reemission: how light that crossed a cell face travels on: 'directional' (the light that crossed,
    with its spread of directions inside the face's solid angle; the default), 'beam' (spread evenly
    over the face's solid angle) or 'cosine' (Kaplanyan's cosine lobe along the face normal, the
    classic scheme); see propagate.py.
    transport: 'rays' (the first bounce traced from every probe against the real triangles,
    probes.py; further bounces traced again from the probes), 'lpv' (shadow-map injection and
    cell-to-cell propagation, the classic light propagation volume; kept to compare against),
    'ordinates' (the same with direction-preserving propagation, ordinates.py) or 'auto' (the
    planner picks: 'rays' wherever a ray tracer runs, else 'ordinates'; backends.transport_decision).
    ordinate_resolution: transport 'ordinates': directions per edge of each cube-map face, even,
    2 to 16 (D = 6 n^2 directions per cell).
    rays: rays per probe (transport 'rays'), or 'auto' (planner.rays_decision).
    probe_budget: transport 'rays' without a cell size: the cell size is chosen so that about
    this many probes cover the surfaces inside the bounds (probe_layout.budget_cell_size); None: the
    resolution decides.
    memory_budget_bytes: the most memory the bake may need (memory.estimate_bake_bytes, checked
    before anything is allocated; over it bake() raises memory.BakeTooLarge). None: the machine's
    available memory (/proc/meminfo MemAvailable, else os.sysconf free pages; see memory.py)."""

    resolution: Union[int, Sequence[int]] = 32
    bounds: Optional[Bounds] = None
    iterations: int = 32
    rsm_size: Union[int, str] = 512
    occlusion: Union[bool, str] = True
    backend: str = "auto"
    reemission: str = DEFAULT_REEMISSION
    memory_budget_bytes: Optional[int] = None
    cell_size: Optional[float] = None
    bounds_rule: str = "all"
    focus_planes: Optional[tuple] = None
    converge_fraction: float = 0.0
    bounces: Union[int, str] = 1
    bounce_threshold: float = 0.02
    cascades: Union[int, str] = 1
    cascade_centre: Optional[tuple] = None
    transport: str = DEFAULT_TRANSPORT
    rays: Union[int, str] = 256
    probe_budget: Optional[int] = None
    ordinate_resolution: int = DEFAULT_ORDINATE_RESOLUTION

    def __post_init__(self) -> None:
        res = np.asarray(self.resolution).reshape(-1)
        if res.shape not in ((1,), (3,)) or not np.all(res == np.round(res)) or np.any(res < 1):
            raise ValueError("resolution must be a positive integer or three positive integers")
        if int(self.iterations) < 0:
            raise ValueError("iterations must be >= 0")
        if self.rsm_size != AUTO and int(self.rsm_size) < 1:
            raise ValueError("rsm_size must be >= 1 or 'auto'")
        if self.occlusion not in (True, False, AUTO):
            raise ValueError(f"occlusion must be True, False or 'auto', got {self.occlusion!r}")
        if self.bounces != AUTO and (int(self.bounces) != self.bounces or int(self.bounces) < 1):
            raise ValueError("bounces must be a positive integer or 'auto'")
        if self.cascades != AUTO and (int(self.cascades) != self.cascades or not 1 <= int(self.cascades) <= 16):
            raise ValueError("cascades must be an integer from 1 to 16 or 'auto'")
        if self.bounds_rule not in BOUNDS_RULES:
            raise ValueError(f"bounds_rule must be one of {BOUNDS_RULES}, got {self.bounds_rule!r}")
        if self.cell_size is not None and not (np.isfinite(self.cell_size) and float(self.cell_size) > 0.0):
            raise ValueError("cell_size must be a positive number of metres or None")
        for name in ("converge_fraction", "bounce_threshold"):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and 0.0 <= value < 1.0):
                raise ValueError(f"{name} must be in [0, 1)")
            object.__setattr__(self, name, value)
        if self.cascade_centre is not None:
            centre = np.asarray(self.cascade_centre, dtype=np.float64).reshape(-1)
            if centre.shape != (3,) or not np.all(np.isfinite(centre)):
                raise ValueError("cascade_centre must be a finite (x, y, z) or None")
            object.__setattr__(self, "cascade_centre", tuple(map(float, centre)))
        if self.focus_planes is not None:
            planes = np.asarray(self.focus_planes, dtype=np.float64)
            if planes.ndim != 2 or planes.shape[1] != 4 or len(planes) == 0 or not np.all(np.isfinite(planes)):
                raise ValueError("focus_planes must be a sequence of (a, b, c, d) half-spaces")
            object.__setattr__(self, "focus_planes", tuple(tuple(map(float, p)) for p in planes))
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.transport not in TRANSPORTS + (AUTO,):
            raise ValueError(f"transport must be one of {TRANSPORTS + (AUTO,)}, got {self.transport!r}")
        if self.rays != AUTO and (int(self.rays) != self.rays or not 1 <= int(self.rays) <= 1 << 16):
            raise ValueError("rays must be an integer from 1 to 65536 or 'auto'")
        if self.probe_budget is not None:
            if int(self.probe_budget) != self.probe_budget or int(self.probe_budget) < 8:
                raise ValueError("probe_budget must be an integer of at least 8, or None")
            object.__setattr__(self, "probe_budget", int(self.probe_budget))
        n = self.ordinate_resolution
        if int(n) != n or not 2 <= int(n) <= 16 or int(n) % 2:
            raise ValueError("ordinate_resolution must be an even integer from 2 to 16")
        object.__setattr__(self, "ordinate_resolution", int(n))
        if self.reemission not in REEMISSION_MODES:
            raise ValueError(f"reemission must be one of {REEMISSION_MODES}, got {self.reemission!r}")
        if self.memory_budget_bytes is not None:
            if int(self.memory_budget_bytes) != self.memory_budget_bytes or int(self.memory_budget_bytes) < 1:
                raise ValueError("memory_budget_bytes must be a positive integer or None")
            object.__setattr__(self, "memory_budget_bytes", int(self.memory_budget_bytes))
        if self.bounds is not None:
            lo, hi = (np.asarray(b, dtype=np.float64) for b in self.bounds)
            if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite([lo, hi])):
                raise ValueError("bounds must be ((xmin, ymin, zmin), (xmax, ymax, zmax))")
            if np.any(hi < lo):
                raise ValueError("bounds: every max must be >= its min")
            object.__setattr__(self, "bounds", (tuple(map(float, lo)), tuple(map(float, hi))))
        resolution = int(res[0]) if res.shape == (1,) else tuple(int(v) for v in res)
        object.__setattr__(self, "resolution", resolution)
        object.__setattr__(self, "iterations", int(self.iterations))
        if self.rsm_size != AUTO:
            object.__setattr__(self, "rsm_size", int(self.rsm_size))
        if self.bounces != AUTO:
            object.__setattr__(self, "bounces", int(self.bounces))
        if self.cascades != AUTO:
            object.__setattr__(self, "cascades", int(self.cascades))
        if self.rays != AUTO:
            object.__setattr__(self, "rays", int(self.rays))
        if self.cell_size is not None:
            object.__setattr__(self, "cell_size", float(self.cell_size))
