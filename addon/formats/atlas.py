"""A light volume level as 2D RGBA images (what the EXR files and the node group's image textures
hold): the "probes" image (its radiance SH and probe mask) and, for 'visible' levels, the "planes"
image (its dual cells' surface planes).

Slice atlas (AtlasLayout). There is no 3D image node, so the nz z-slices of a grid are tiles of a
2D page, `columns` tiles per row, tile s at column s % columns, row s // columns (rows counted
from the bottom, as Blender's image space counts them). Each tile holds nx * ny texels plus a
one-texel gutter that repeats the tile's edge texels, so a footprint at a tile's last texel never
reaches into the neighbouring tile. Texel (x, y) of slice s has its centre at
    u = (column * (nx + 2) + 1.5 + x) / page width,  v = (row * (ny + 2) + 1.5 + y) / page height
within its page. The node group reads 'Closest' texels and does every interpolation itself:
EEVEE samples 'Linear' images through mipmaps picked from screen-space UV derivatives, which jump
by a tile wherever the slice changes and blur a seam along every slice boundary (up to 70% off,
measured); 'Closest' reads level 0.

Pages (PagedLayout). An image is a grid of equal pages, each one slice atlas: page j at column
j % page_columns, row j // page_columns (rows from the bottom), so texel (x, y) of slice s of page
j is the same texel of page 0 moved by (j % page_columns, j // page_columns) page sizes, i.e. by a
constant UV offset. One image per kind and level: EEVEE limits the samplers of a material, and
cascades multiply the levels.

- probes: PROBE_PAGES = 9 pages in 3 x 3 on the grid's slice atlas. Page j holds SH coefficient j
  of sh.SH9_ORDER of the incident radiance (W / (m^2 sr)): RGB = the red, green and blue
  coefficients; A = 1, except page 0's A = the probe mask (1 traced, 0 not; all 1 for a volume
  without a mask). The alpha is never premultiplied (the images are CHANNEL_PACKED).
- planes: the dual cells' surface data of visibility.py on the DUAL grid's slice atlas
  (dual_dims: max(n - 1, 1) cells per axis), in a near-square grid of pages. With K planes:
    page k          plane k, RGBA = (nx, ny, nz, d), s(x) = n . (x - dual centre) + d (unused: 0);
  and for a level with pieces (plane_visibility and anchors; 4 K pages, 4 x 4 for K = 4):
    page K + m      piece m's anchor (from the dual cell's centre, metres): RGB, A = its half
                    thickness (metres; 0 in images written before it existed) plus the sides
                    of its plane it closes (visibility.pack_anchor_w);
    page 2K + 2m    piece m's traced visibility of corners 0-3 (corner c = px + 2 py + 4 pz) as RGBA,
    page 2K + 2m + 1  of corners 4-7.

Unused tiles of a page's last row stay 0, and so do pixels of an image outside its pages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..engine.grid import Grid

PROBE_PAGES = 9  # sh.SH9_ORDER
PROBE_PAGE_COLUMNS = 3


@dataclass(frozen=True)
class AtlasLayout:
    """The slice atlas of an nx x ny x nz grid (see the module docstring)."""

    nx: int
    ny: int
    nz: int
    columns: int
    rows: int

    @staticmethod
    def for_dims(dims) -> "AtlasLayout":
        nx, ny, nz = (int(n) for n in dims)
        # Near-square atlases stay under GPU texture size limits for larger grids than a single
        # row of tiles would.
        columns = max(1, math.ceil(math.sqrt(nz * (ny + 2) / (nx + 2))))
        columns = min(columns, nz)
        return AtlasLayout(nx, ny, nz, columns, math.ceil(nz / columns))

    @staticmethod
    def for_grid(grid: Grid) -> "AtlasLayout":
        return AtlasLayout.for_dims(grid.dims)

    @staticmethod
    def for_dual(grid: Grid) -> "AtlasLayout":
        """The slice atlas of the grid's dual cells (max(n - 1, 1) per axis, visibility.dual_dims)."""
        return AtlasLayout.for_dims(dual_dims(grid))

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


def dual_dims(grid: Grid) -> tuple[int, int, int]:
    """Dual cells per axis (x, y, z): one fewer than cells, at least one (visibility.dual_dims)."""
    return tuple(max(int(n) - 1, 1) for n in grid.dims)


@dataclass(frozen=True)
class PagedLayout:
    """An image of `pages` equal pages, each the slice atlas `page`, page_columns per row."""

    page: AtlasLayout
    pages: int
    page_columns: int

    @property
    def page_rows(self) -> int:
        return math.ceil(self.pages / self.page_columns)

    @property
    def width(self) -> int:
        return self.page_columns * self.page.width

    @property
    def height(self) -> int:
        return self.page_rows * self.page.height

    def page_corner(self, j: int) -> tuple[int, int]:
        """Pixel (column, row) of page j's lower-left corner, rows from the bottom."""
        return (j % self.page_columns) * self.page.width, (j // self.page_columns) * self.page.height

    def page_offset(self, j: int) -> tuple[float, float]:
        """Page j's UV offset from page 0: (column, row) page sizes in UV units."""
        x, y = self.page_corner(j)
        return x / self.width, y / self.height

    def to_json(self) -> dict:
        return {"page": {"nx": self.page.nx, "ny": self.page.ny, "nz": self.page.nz, "columns": self.page.columns,
                         "rows": self.page.rows},
                "pages": self.pages, "page_columns": self.page_columns, "width": self.width, "height": self.height}

    @staticmethod
    def probes(grid: Grid) -> "PagedLayout":
        return PagedLayout(AtlasLayout.for_grid(grid), PROBE_PAGES, PROBE_PAGE_COLUMNS)

    @staticmethod
    def planes(grid: Grid, count: int, pieces: bool = False) -> "PagedLayout":
        """The planes image of `count` (K) planes on the dual grid, with the pieces' pages when
        `pieces` (surface_pages), in a near-square grid of pages (2 x 2 for 4, 4 x 4 for 16)."""
        pages = surface_pages(count, pieces)
        return PagedLayout(AtlasLayout.for_dual(grid), pages, math.ceil(math.sqrt(pages)))


def surface_pages(planes: int, pieces: bool) -> int:
    """Pages of a planes image: K planes, and K anchors and 2 K visibility pages with pieces."""
    planes = int(planes)
    if planes < 1:
        raise ValueError(f"a planes image needs at least one plane, got {planes}")
    return planes * (4 if pieces else 1)


def anchor_page(planes: int, piece: int) -> int:
    return planes + piece


def visibility_page(planes: int, piece: int, half: int) -> int:
    """The page of piece `piece`'s traced visibility of corners 4 half .. 4 half + 3."""
    return 2 * planes + 2 * piece + half


def _empty_image(layout: PagedLayout) -> np.ndarray:
    """A zero float32 (height, width, 4) image, rows from the bottom: a bottom-up view (image[::-1])
    of a top-down array, the order EXR scanlines take, so write_exr needs no flipped copy."""
    return np.zeros((layout.height, layout.width, 4), dtype=np.float32)[::-1]


def _fill_page(image: np.ndarray, layout: PagedLayout, j: int, channels) -> None:
    """Page j of `image` from four channels, each (nz, ny, nx) or a constant. The slices go
    straight into the image through a view of the page's tiles, (tile row, y, tile column, x,
    channel): the full rows of tiles, then the last row's first tiles, with no intermediate padded
    tiles (splitting axes of a view is always a view, so these writes land in `image`)."""
    page = layout.page
    nx, ny, columns = page.nx, page.ny, page.columns
    height, width = page.tile_height, page.tile_width
    x0, y0 = layout.page_corner(j)
    view = image[y0 : y0 + page.height, x0 : x0 + page.width]
    full_rows, rest = divmod(page.nz, columns)
    blocks = []  # (tiles view, first slice, tile rows, tile columns)
    if full_rows:
        blocks.append((view[: full_rows * height].reshape(full_rows, height, columns, width, 4), 0, full_rows, columns))
    if rest:
        last_row = view[full_rows * height : (full_rows + 1) * height, : rest * width]
        blocks.append((last_row.reshape(1, height, rest, width, 4), full_rows * columns, 1, rest))
    for tiles, first, rows, cols in blocks:
        assert np.may_share_memory(tiles, image)
        for channel, values in enumerate(channels):
            if np.ndim(values) == 0:
                tiles[:, 1 : ny + 1, :, 1 : nx + 1, channel] = values
            else:
                slices = np.asarray(values)[first : first + rows * cols].reshape(rows, cols, ny, nx)
                tiles[:, 1 : ny + 1, :, 1 : nx + 1, channel] = slices.transpose(0, 2, 1, 3)
        # The gutter repeats the edge texels: rows first, then columns (so a corner repeats the
        # corner texel, as 'edge' padding of y and then x does).
        tiles[:, 0] = tiles[:, 1]
        tiles[:, ny + 1] = tiles[:, ny]
        tiles[:, :, :, 0] = tiles[:, :, :, 1]
        tiles[:, :, :, nx + 1] = tiles[:, :, :, nx]


def _read_page(image: np.ndarray, layout: PagedLayout, j: int) -> np.ndarray:
    """Page j's texels without gutters: float32 (4, nz, ny, nx)."""
    page = layout.page
    x0, y0 = layout.page_corner(j)
    out = np.empty((4, page.nz, page.ny, page.nx), dtype=np.float32)
    for z in range(page.nz):
        tx, ty = page.tile_corner(z)
        tile = image[y0 + ty + 1 : y0 + ty + 1 + page.ny, x0 + tx + 1 : x0 + tx + 1 + page.nx]
        out[:, z] = np.moveaxis(tile, -1, 0)
    return out


def _check_image(image: np.ndarray, layout: PagedLayout, what: str) -> None:
    if image.shape != (layout.height, layout.width, 4):
        raise ValueError(f"{what} is {image.shape[1]} x {image.shape[0]}, its layout is {layout.width} x {layout.height}")


def probes_image(radiance_sh: np.ndarray, probe_mask: Optional[np.ndarray], layout: PagedLayout) -> np.ndarray:
    """(3, 9, nz, ny, nx) radiance SH and the (nz, ny, nx) probe mask (None: every probe) -> the
    probes image, float32 (height, width, 4), rows from the bottom (see the module docstring)."""
    page = layout.page
    expected = (3, PROBE_PAGES, page.nz, page.ny, page.nx)
    if radiance_sh.shape != expected:
        raise ValueError(f"radiance_sh must have shape {expected}, got {radiance_sh.shape}")
    image = _empty_image(layout)
    for j in range(PROBE_PAGES):
        alpha = 1.0 if j != 0 or probe_mask is None else np.asarray(probe_mask, dtype=np.float32)
        _fill_page(image, layout, j, [radiance_sh[0, j], radiance_sh[1, j], radiance_sh[2, j], alpha])
    return image


def volume_from_probes(image: np.ndarray, layout: PagedLayout) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of probes_image: (radiance SH float32 (3, 9, nz, ny, nx), probe mask bool
    (nz, ny, nx): page 0's alpha)."""
    _check_image(image, layout, "the probes image")
    page = layout.page
    radiance = np.empty((3, PROBE_PAGES, page.nz, page.ny, page.nx), dtype=np.float32)
    mask = None
    for j in range(PROBE_PAGES):
        texels = _read_page(image, layout, j)
        radiance[:, j] = texels[:3]
        if j == 0:
            mask = texels[3] > 0.5
    return radiance, mask


def planes_image(planes: np.ndarray, layout: PagedLayout, plane_visibility: Optional[np.ndarray] = None,
                 anchors: Optional[np.ndarray] = None) -> np.ndarray:
    """(K, 4, dz, dy, dx) planes, and with pieces their (K, 8, ...) visibility and (K, 4, ...)
    anchors -> the planes image, float32 (height, width, 4), rows from the bottom (the pages of
    the module docstring)."""
    page = layout.page
    count = planes.shape[0]
    pieces = plane_visibility is not None
    if pieces != (anchors is not None):
        raise ValueError("plane_visibility and anchors go together")
    shapes = {"planes": (planes, 4)} | ({"plane_visibility": (plane_visibility, 8), "anchors": (anchors, 4)} if pieces else {})
    for name, (array, channels) in shapes.items():
        expected = (count, channels, page.nz, page.ny, page.nx)
        if array.shape != expected:
            raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    if layout.pages != surface_pages(count, pieces):
        raise ValueError(f"a planes image of {count} planes{' with pieces' if pieces else ''} has "
                         f"{surface_pages(count, pieces)} pages, the layout {layout.pages}")
    image = _empty_image(layout)
    for k in range(count):
        _fill_page(image, layout, k, list(planes[k]))
        if pieces:
            _fill_page(image, layout, anchor_page(count, k), list(anchors[k]))
            for half in range(2):
                _fill_page(image, layout, visibility_page(count, k, half), list(plane_visibility[k, 4 * half : 4 * half + 4]))
    return image


def planes_from_image(image: np.ndarray, layout: PagedLayout, count: int) -> tuple:
    """The inverse of planes_image for `count` planes: (planes float32 (K, 4, dz, dy, dx),
    plane_visibility (K, 8, ...) and anchors (K, 4, ...), both None without pieces)."""
    _check_image(image, layout, "the planes image")
    pieces = layout.pages == surface_pages(count, True)
    planes = np.stack([_read_page(image, layout, k) for k in range(count)])
    if not pieces:
        return planes, None, None
    anchors = np.stack([_read_page(image, layout, anchor_page(count, k)) for k in range(count)])
    visibility = np.stack([np.concatenate([_read_page(image, layout, visibility_page(count, k, half)) for half in range(2)])
                           for k in range(count)])
    return planes, visibility, anchors


def sh_bands(radiance_sh: np.ndarray) -> int:
    """How many SH bands of the radiance hold light: 3 (band 2 not all zero), 2 (band 1 not all
    zero) or 1. The node group reads the pages of these bands only (bands^2 pages): the 'lpv'
    transport's volumes have no band 2 (lookup.intensity_to_radiance)."""
    if np.any(radiance_sh[:, 4:9]):
        return 3
    if np.any(radiance_sh[:, 1:4]):
        return 2
    return 1
