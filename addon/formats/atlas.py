"""A grid's radiance SH as 2D RGBA atlases, one per colour (what the EXR files and the node group's
image textures hold).

Layout. There is no 3D image node, so the nz z-slices of the grid are tiles of a 2D image,
`columns` tiles per row, tile s at column s % columns, row s // columns (rows counted from the
bottom, as Blender's image space counts them). Each tile holds nx * ny texels plus a one-texel
gutter that repeats the tile's edge texels, so a bilinear footprint at a tile's last texel never
reaches into the neighbouring tile. Texel (x, y) of slice s has its centre at
    u = (column * (nx + 2) + 1.5 + x) / width,  v = (row * (ny + 2) + 1.5 + y) / height.
The node group reads 'Closest' texels and does both interpolations itself (within a slice from
2 x 2 texels, then between the two nearest slices): EEVEE samples 'Linear' images through
mipmaps picked from screen-space UV derivatives, which jump by a tile wherever the slice changes
and blur a seam along every slice boundary (up to 70% off, measured); 'Closest' reads level 0.

Channels. Each colour's image holds that colour's 4 SH coefficients as
    R = Y11 (x), G = Y1-1 (y), B = Y10 (z), A = Y00
i.e. RGB is the band-1 vector in xyz order (so the node group takes one dot product with the
normal) and alpha is band 0. Band 0 goes to alpha because it is the one coefficient that is never
negative (it is the mean of a non-negative intensity), and image loaders treat alpha specially
(clamping, zeroing colour where alpha is 0); where band 0 is 0 so is band 1, so nothing is lost.

Scale. The atlases hold radiance SH, L = A * <1/P> / h^2 (addon.engine.lookup.irradiance_scale),
so values are O(radiance) whatever the cell size (radiance_sh).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..engine import lookup
from ..engine.grid import Grid

COLOURS = ("r", "g", "b")  # one atlas per colour, in this order
# (engine SH index, atlas channel): RGB = band 1 in xyz order, A = band 0 (see module docstring).
SH_TO_CHANNEL = ((3, 0), (1, 1), (2, 2), (0, 3))


@dataclass(frozen=True)
class AtlasLayout:
    nx: int
    ny: int
    nz: int
    columns: int
    rows: int

    @staticmethod
    def for_grid(grid: Grid) -> "AtlasLayout":
        nx, ny, nz = grid.dims
        # Near-square atlases stay under GPU texture size limits (16384) for grids up to ~100^3
        # even where a single row of 100 tiles would not.
        columns = max(1, math.ceil(math.sqrt(nz * (ny + 2) / (nx + 2))))
        columns = min(columns, nz)
        return AtlasLayout(nx, ny, nz, columns, math.ceil(nz / columns))

    @property
    def tile_width(self) -> int:
        return self.nx + 2

    @property
    def tile_height(self) -> int:
        return self.ny + 2

    @property
    def width(self) -> int:
        return self.columns * self.tile_width

    @property
    def height(self) -> int:
        return self.rows * self.tile_height

    def tile_corner(self, z: int) -> tuple[int, int]:
        """Pixel (column, row) of the gutter's lower-left texel of slice z, rows from the bottom."""
        return (z % self.columns) * self.tile_width, (z // self.columns) * self.tile_height


def atlas_from_volume(radiance_sh: np.ndarray, layout: AtlasLayout) -> list[np.ndarray]:
    """(3, 4, nz, ny, nx) -> one float32 (height, width, 4) RGBA atlas per colour, rows from the
    bottom (Blender's image order). Each atlas is a bottom-up view (atlas[::-1]) of a top-down
    array, the order EXR scanlines take, so write_exr needs no flipped copy. The slices go
    straight into the atlas through a view of its tiles, (tile row, y, tile column, x, channel):
    the full rows of tiles, then the last row's first tiles; no intermediate padded tiles (at
    128^3: 158 ms for the three against 245 ms, python -m tools.bench.blender --parts writeback).
    Unused tiles of the last row stay 0."""
    nx, ny, columns = layout.nx, layout.ny, layout.columns
    height, width = layout.tile_height, layout.tile_width
    full_rows, rest = divmod(layout.nz, columns)
    atlases = []
    for colour in range(3):
        atlas = np.zeros((layout.height, layout.width, 4), dtype=np.float32)[::-1]
        blocks = []  # (tiles view, first slice, tile rows, tile columns)
        if full_rows:
            blocks.append((atlas[: full_rows * height].reshape(full_rows, height, columns, width, 4), 0, full_rows, columns))
        if rest:
            last_row = atlas[full_rows * height : (full_rows + 1) * height, : rest * width]
            blocks.append((last_row.reshape(1, height, rest, width, 4), full_rows * columns, 1, rest))
        for tiles, first, rows, cols in blocks:
            for sh_index, channel in SH_TO_CHANNEL:
                slices = radiance_sh[colour, sh_index, first : first + rows * cols].reshape(rows, cols, ny, nx)
                tiles[:, 1 : ny + 1, :, 1 : nx + 1, channel] = slices.transpose(0, 2, 1, 3)
            # The gutter repeats the edge texels: rows first, then columns (so a corner repeats
            # the corner texel, as 'edge' padding of y and then x does).
            tiles[:, 0] = tiles[:, 1]
            tiles[:, ny + 1] = tiles[:, ny]
            tiles[:, :, :, 0] = tiles[:, :, :, 1]
            tiles[:, :, :, nx + 1] = tiles[:, :, :, nx]
        atlases.append(atlas)
    return atlases


def volume_from_atlas(atlases: list[np.ndarray], layout: AtlasLayout) -> np.ndarray:
    """The inverse of atlas_from_volume (gutters dropped): -> float32 (3, 4, nz, ny, nx)."""
    out = np.zeros((3, 4, layout.nz, layout.ny, layout.nx), dtype=np.float32)
    for colour, atlas in enumerate(atlases):
        for z in range(layout.nz):
            x0, y0 = layout.tile_corner(z)
            tile = atlas[y0 + 1 : y0 + 1 + layout.ny, x0 + 1 : x0 + 1 + layout.nx]
            for sh_index, channel in SH_TO_CHANNEL:
                out[colour, sh_index, z] = tile[..., channel]
    return out


def radiance_sh(volume) -> np.ndarray:
    """The volume's accumulated intensity SH turned into radiance SH (what the files store)."""
    # In float32: the product is stored as float32 anyway, and a float64 round trip cost 0.2-0.7 s
    # at 128^3 for a relative difference of 6e-8 (python -m tools.bench.blender).
    return volume.intensity_sh.astype(np.float32, copy=False) * np.float32(lookup.irradiance_scale(volume.grid))
