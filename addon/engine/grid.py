"""The cell grid: cubic cells of side `cell_size`, `dims` = (nx, ny, nz) cells from `origin`.

Arrays over the grid are indexed [z, y, x] (x fastest), the order the GPU buffers use too, so
cell (x, y, z) is element x + nx * (y + ny * z)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

# Points are binned into cells as floor(u + BOUNDARY_NUDGE), u the position in cells from the
# origin: VPLs in injection (cells), surface samples in the geometry volume (corner cells), on both
# backends. Points exactly on a boundary are common, not rare: auto bounds put the scene's lowest
# surface on a cell-centre plane, which is a corner-cell boundary, and its VPLs (half a cell above)
# lie on a cell boundary; float64 on the CPU and float32 on the GPU round such points to different
# sides (measured: 136% cell difference on a floor-and-tower scene before this). With the nudge
# both send them to the upper cell while their rounding errors stay below 2^-14 cell (float32
# holds u to ~3e-5 cell up to |u| ~ 250). Costs: a point moves by at most 6e-5 of a cell; a point
# within that distance below a boundary goes up while its mirror image goes down (no floor()
# binning is mirror-symmetric at a tie; this only moves the asymmetric window from exactly on the
# boundary to a sliver below it); an upward-facing surface on the grid's top cell-centre plane puts
# its VPLs on the grid's top face, and the nudge sends them out (outside_grid_at_injection): the
# cell in front of that surface is outside. Pushing VPL ties along the normal ("the cell in
# front", mirror-symmetric) would be better; it needs a change to shaders/inject.comp, and the
# origin shift (nudged_origin) is what the shaders allow as they are.
# Surface samples are many and randomly placed, so their asymmetric sliver matters more: the
# geometry volume uses a nudge of 2^-20 cell, which still resolves exact ties a few cells from the
# origin in float32 (a floor on the first corner-cell boundary is 2^-20 / 2^-24 = 16 ulps away).
BOUNDARY_NUDGE = 1.0 / 16384.0
GEOMETRY_NUDGE = 1.0 / 1048576.0


def nudged_origin(origin, cell_size: float, nudge: float = BOUNDARY_NUDGE) -> tuple[float, float, float]:
    """The origin a shader computing floor((p - origin) / h) should use to get floor(u + nudge)."""
    return tuple(float(o) - nudge * cell_size for o in origin)


@dataclass(frozen=True)
class Grid:
    origin: tuple[float, float, float]
    cell_size: float
    dims: tuple[int, int, int]  # (nx, ny, nz)

    @property
    def shape_zyx(self) -> tuple[int, int, int]:
        nx, ny, nz = self.dims
        return (nz, ny, nx)

    @property
    def cell_count(self) -> int:
        nx, ny, nz = self.dims
        return nx * ny * nz

    @property
    def upper(self) -> tuple[float, float, float]:
        return tuple(o + n * self.cell_size for o, n in zip(self.origin, self.dims))

    def corners(self) -> np.ndarray:
        """The 8 corners of the grid's box, (8, 3) float64."""
        lo, hi = np.array(self.origin), np.array(self.upper)
        idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=bool)
        return np.where(idx, hi, lo)

    def to_json(self) -> dict:
        return {"origin": list(self.origin), "cell_size": self.cell_size, "dims": list(self.dims)}

    @staticmethod
    def from_json(d: dict) -> "Grid":
        return Grid(tuple(map(float, d["origin"])), float(d["cell_size"]), tuple(map(int, d["dims"])))


def make_grid(
    lower: Sequence[float],
    upper: Sequence[float],
    resolution: Union[int, Sequence[int]],
    margin_cells: int = 0,
) -> Grid:
    """Cubic cells over the box [lower, upper].

    An int resolution is the number of cells along the box's longest side; the other axes get as
    many cells as they need (at least one), and the grid is centred on the box. Three ints fix the
    cell counts; the cell size is then the smallest that covers the box. `margin_cells` extra cells
    per axis (half on each side) keep surfaces on the box's faces inside the grid (auto bounds)."""
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    extent = hi - lo
    centre = 0.5 * (lo + hi)
    if isinstance(resolution, (int, np.integer)):
        n_long = max(int(resolution) - margin_cells, 1)
        longest = float(extent.max())
        cell = longest / n_long if longest > 0.0 else 1.0
        dims = tuple(max(1, math.ceil(e / cell - 1e-9) + margin_cells) for e in extent)
    else:
        dims = tuple(int(n) for n in resolution)
        ratios = [e / max(n - margin_cells, 1) for e, n in zip(extent, dims)]
        cell = max(ratios) if max(ratios) > 0.0 else 1.0
    origin = centre - 0.5 * cell * np.asarray(dims, dtype=np.float64)
    return Grid(tuple(float(v) for v in origin), float(cell), dims)


def grid_for(scene_bounds: tuple[np.ndarray, np.ndarray], bounds: Optional[tuple], resolution) -> Grid:
    """Explicit bounds are used as given; auto bounds are the scene's box with one cell to spare."""
    if bounds is not None:
        return make_grid(bounds[0], bounds[1], resolution)
    return make_grid(scene_bounds[0], scene_bounds[1], resolution, margin_cells=1)
