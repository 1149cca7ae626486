"""Bake settings. The field names are public API: the add-on's scene properties and the scripting
API's overrides use the same names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

BACKENDS = ("auto", "gpu", "cpu")
REEMISSION_MODES = ("directional", "beam", "cosine")  # how propagated light is re-emitted (propagate.py)
DEFAULT_REEMISSION = "directional"

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]

# The quality presets a user picks from (panel buttons, README): points of the accuracy sweep's
# resolution x iterations grid on its measured Pareto front against Cycles on all three sample
# scenes (docs/accuracy/accuracy.md). All are 16 cells: on every sample scene 32^3 to 128^3 had a
# higher error (the lattice's near-field self-illumination grows with the cells across a lit
# floor, docs/accuracy/sources.md); they differ in how far light travels (iterations).
PRESETS = {
    "preview": {"resolution": 16, "iterations": 8, "rsm_size": 1024},
    "balanced": {"resolution": 16, "iterations": 16, "rsm_size": 1024},
    "final": {"resolution": 16, "iterations": 32, "rsm_size": 1024},  # finer grids measured worse (README)
}


@dataclass(frozen=True)
class Settings:
    """resolution: cells along the longest side of the bounds (cells are cubes), or (nx, ny, nz).
    bounds: ((xmin, ymin, zmin), (xmax, ymax, zmax)) in metres, or None for the scene's bounds.
    iterations: propagation steps (light moves one cell per step).
    rsm_size: side of the reflective shadow map in texels.
    occlusion: build the geometry volume and let it block propagation.
    backend: 'gpu' (moderngl compute), 'cpu' (numpy), or 'auto' (gpu where an OpenGL 4.3 context
    can be created, else cpu, with the reason in the bake's stats).
    reemission: how light that crossed a cell face travels on: 'directional' (the light that crossed,
    with its spread of directions inside the face's solid angle; the default), 'beam' (spread evenly
    over the face's solid angle) or 'cosine' (Kaplanyan's cosine lobe along the face normal, the
    classic scheme); see propagate.py.
    memory_budget_bytes: the most memory the bake may need (memory.estimate_bake_bytes, checked
    before anything is allocated; over it bake() raises memory.BakeTooLarge). None: the machine's
    available memory (/proc/meminfo MemAvailable, else os.sysconf free pages; see memory.py)."""

    resolution: Union[int, Sequence[int]] = 32
    bounds: Optional[Bounds] = None
    iterations: int = 32
    rsm_size: int = 512
    occlusion: bool = True
    backend: str = "auto"
    reemission: str = DEFAULT_REEMISSION
    memory_budget_bytes: Optional[int] = None

    def __post_init__(self) -> None:
        res = np.asarray(self.resolution).reshape(-1)
        if res.shape not in ((1,), (3,)) or not np.all(res == np.round(res)) or np.any(res < 1):
            raise ValueError("resolution must be a positive integer or three positive integers")
        if int(self.iterations) < 0:
            raise ValueError("iterations must be >= 0")
        if int(self.rsm_size) < 1:
            raise ValueError("rsm_size must be >= 1")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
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
        object.__setattr__(self, "rsm_size", int(self.rsm_size))
        object.__setattr__(self, "occlusion", bool(self.occlusion))
