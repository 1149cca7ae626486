"""Write a baked LightVolume back into Blender: EXR atlases, the "LPV Indirect" node group, the
material insertions that add the indirect light, and the "LPV Volume" object.

Files (one set per frame, in scene.lpv.output_dir):
    lpv_r_0001.exr, lpv_g_0001.exr, lpv_b_0001.exr   one RGBA float atlas per colour (level 0)
    lpv_r_l1_0001.exr, lpv_g_l1_0001.exr, ...         the same for cascade level k >= 1 (tag lk)
    lpv_levels_0001.json                              the frame's levels: grid, atlas, files
    lpv_volume_g1_0001.vdb                            OpenVDB float grids for the Volume object
The level tag comes before the frame number, which stays the last digits of the name (Blender's
image sequences replace those). The JSON sidecar (levels_record) is what frames.py reads a frame
back from (frame_levels): the number of levels, each level's grid and atlas layout, its files.

Atlas layout. There is no 3D image node, so the nz z-slices of the grid are tiles of a 2D image,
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

Scale. The files hold radiance SH, L = A * <1/P> / h^2 (addon.engine.lookup.irradiance_scale), so
values are O(radiance) whatever the cell size, and the node group evaluates
    E = max(0, 0.886227 L00 - 1.023327 (L1 . n)) * scene.lpv.intensity
which is exactly lookup.irradiance_cpu. The scale, the grid and the atlas layout are stored on the
node group as custom properties (prefix "lpv_") and as the defaults of its constant nodes.

Cascades. A LightVolume with cascades (volume.levels: the finest level first, each coarser one's
box holding the one before it with twice its cell size) is written level by level: level k gets
its own three atlases and images ("LPV Radiance R", level k >= 1 "LPV Radiance R L1", ...) and its
own copy of the irradiance sub-tree in the node group (_level_irradiance, level 0's nodes named
as without cascades, level k's prefixed "Lk "). The group then blends the levels as
LightVolume.irradiance does: starting from the coarsest level's E, for each finer level k
    E = w_k E_k + (1 - w_k) E,   w_k = clamp(d_k - 1, 0, 1)
d_k being the distance from the shading position to the nearest face of level k's box that level
k + 1 reaches beyond (lookup.cascade_faces), in level k's cells (lookup.cascade_weight;
_cascade_weight builds it from math nodes). The group records every level's grid ("lpv_levels")
and its signature holds them all, so another cascade set rebuilds it (and restarts the sequence).
The OpenVDB file and the Volume object show level 0 only: they are a display aid, the lighting is
in the images.

Transactions. write_back writes every file under a temporary name first, then moves the frame's
old files aside and renames the new ones into place, then builds new datablocks under temporary
names and only at the very end swaps them in for the old ones (ID.user_remap). If anything fails,
every datablock change is undone, the old files are put back, and the exception propagates.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import struct
import time
import uuid
from dataclasses import asdict, dataclass
from typing import Callable, Optional

import bpy
import numpy as np

from ..engine import lookup, sh
from ..engine.grid import Grid

log = logging.getLogger(__name__)

NODE_GROUP_NAME = "LPV Indirect"
VOLUME_OBJECT_NAME = "LPV Volume"

# Every datablock and node this module creates carries this custom property, and every inserted
# node's name starts with NODE_PREFIX, so clear() and re-bakes find exactly what was added.
MARKER = "lpv_writeback"
NODE_PREFIX = "LPV "

COLOURS = ("r", "g", "b")
IMAGE_NAMES = {c: f"LPV Radiance {c.upper()}" for c in COLOURS}  # level 0's images
LEVEL_PROPERTY = "lpv_level"  # on every image: the cascade level it holds
# (engine SH index, atlas channel): RGB = band 1 in xyz order, A = band 0 (see module docstring).
SH_TO_CHANNEL = ((3, 0), (1, 1), (2, 2), (0, 3))
SH_GRID_NAMES = ("Y00", "Y1-1", "Y10", "Y11")
REC709_LUMINANCE = (0.2126, 0.7152, 0.0722)
PENDING_SUFFIX = " (pending)"  # names of new datablocks until they replace the old ones


# --- atlas -------------------------------------------------------------------------------------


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
    128^3: 158 ms for the three against 245 ms, python -m addon.blender.bench --parts writeback).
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
    # at 128^3 for a relative difference of 6e-8 (python -m addon.blender.bench).
    return volume.intensity_sh.astype(np.float32, copy=False) * np.float32(lookup.irradiance_scale(volume.grid))


# --- files -------------------------------------------------------------------------------------


def output_directory(scene) -> str:
    """scene.lpv.output_dir as an absolute path. '//' is the .blend file's folder; an unsaved file
    has none, so (as Blender's own caches do) it falls back to the session's temporary folder."""
    settings = getattr(scene, "lpv", None)
    configured = settings.output_dir if settings is not None else "//lpv/"
    if configured.startswith("//") and not bpy.data.filepath:
        return os.path.join(bpy.app.tempdir, configured[2:])
    return bpy.path.abspath(configured)


def level_file_names(frame: int, level: int) -> dict[str, str]:
    """The atlas names of one level of a frame, by colour: level 0 "lpv_r_0001.exr", level k >= 1
    "lpv_r_lk_0001.exr"."""
    tag = "" if level == 0 else f"l{level}_"
    return {c: f"lpv_{c}_{tag}{frame:04d}.exr" for c in COLOURS}


def levels_file_name(frame: int) -> str:
    """The frame's sidecar: its levels' grids, atlas layouts and files (levels_record)."""
    return f"lpv_levels_{frame:04d}.json"


def frame_file_names(frame: int, generation: int, levels: int = 1) -> dict[str, str]:
    """Every file of a frame: level 0's atlases under "r", "g", "b", level k's under "r_lk",
    "g_lk", "b_lk", the sidecar under "levels", the OpenVDB file under "volume"."""
    names = dict(level_file_names(frame, 0))
    for level in range(1, levels):
        names.update({f"{c}_l{level}": name for c, name in level_file_names(frame, level).items()})
    names["levels"] = levels_file_name(frame)
    names["volume"] = vdb_file_name(frame, generation)
    return names


def vdb_file_name(frame: int, generation: int) -> str:
    """Blender caches every .vdb it reads by path for the whole session and never re-reads it, so
    a re-bake must not reuse a path: the name carries a generation (one per write_back) before
    the frame number (the last digits, which Blender's sequence replaces)."""
    return f"lpv_volume_g{generation}_{frame:04d}.vdb"


def write_exr(path: str, rgba_bottom_up: np.ndarray) -> None:
    import OpenEXR

    # Uncompressed: ZIP saved 12% of a 128^3 bake's atlases (94.7 MB against 107 MB; float SH
    # data hardly compresses) for 1.5 s of the write-back's 3.6 s (python -m addon.blender.bench).
    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
    # EXR scanlines run top to bottom; Blender's pixel rows run bottom to top. For an atlas from
    # atlas_from_volume (a bottom-up view of a top-down array) this is that array, not a copy.
    pixels = np.ascontiguousarray(rgba_bottom_up[::-1], dtype=np.float32)
    try:
        OpenEXR.File(header, {"RGBA": pixels}).write(path)
    except RuntimeError as exc:  # OpenEXR reports I/O failures (no folder, disk full) this way
        raise OSError(f"could not write {path}: {' '.join(str(exc).split())}") from exc


class OutputError(RuntimeError):
    """The output folder cannot take the bake's files. Its message is the one line the artist
    sees: it names the folder and says why (the log keeps the underlying error)."""


def _output_error(directory: str, exc: OSError) -> OutputError:
    if isinstance(exc, (FileExistsError, NotADirectoryError)) and exc.filename and os.path.exists(exc.filename):
        reason = f"{exc.filename} is a file, not a folder"
    elif exc.strerror:
        reason = exc.strerror
    else:
        reason = " ".join(str(exc).split())
    return OutputError(f"cannot write the bake's files to the output folder {directory}: {reason}")


def read_exr(path: str) -> np.ndarray:
    """RGBA float32 (height, width, 4), rows from the bottom (the inverse of write_exr)."""
    import OpenEXR

    with OpenEXR.File(path) as exr:
        return np.ascontiguousarray(exr.channels()["RGBA"].pixels[::-1], dtype=np.float32)


LEVELS_FORMAT = 1


def levels_record(frame: int, levels: list) -> dict:
    """The sidecar of a frame written with `levels` (LightVolume levels, finest first)."""
    entries = []
    for k, level in enumerate(levels):
        layout = AtlasLayout.for_grid(level.grid)
        entries.append({"level": k, "grid": level.grid.to_json(),
                        "atlas": {**asdict(layout), "width": layout.width, "height": layout.height},
                        "radiance_scale": lookup.irradiance_scale(level.grid), "files": level_file_names(frame, k)})
    return {"format": LEVELS_FORMAT, "frame": int(frame), "levels": entries}


def write_levels_file(path: str, record: dict) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(record, f, indent=1)


@dataclass(frozen=True)
class FrameLevel:
    """One level of a frame on disk, as its sidecar describes it: paths by colour."""

    grid: Grid
    layout: AtlasLayout
    paths: dict


def frame_levels(directory: str, frame: int) -> Optional[list[FrameLevel]]:
    """The levels of the frame's files (finest first) from its sidecar; None when the sidecar is
    missing, unreadable or not this format (a frame written before sidecars: its levels are
    unknown, so it counts as not on disk)."""
    try:
        with open(os.path.join(directory, levels_file_name(frame)), encoding="utf-8") as f:
            record = json.load(f)
        if record.get("format") != LEVELS_FORMAT or int(record.get("frame")) != int(frame) or not record["levels"]:
            return None
        levels = []
        for k, entry in enumerate(record["levels"]):
            grid = Grid.from_json(entry["grid"])
            layout = AtlasLayout.for_grid(grid)
            if int(entry["level"]) != k or {key: int(entry["atlas"][key]) for key in asdict(layout)} != asdict(layout):
                return None
            paths = {c: os.path.join(directory, os.path.basename(entry["files"][c])) for c in COLOURS}
            levels.append(FrameLevel(grid, layout, paths))
        return levels
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def read_level_radiance(level: FrameLevel) -> np.ndarray:
    """A level's radiance SH (3, 4, nz, ny, nx) from its three atlases; ValueError when a file
    does not have the level's atlas size."""
    atlases = [read_exr(level.paths[c]) for c in COLOURS]
    expected = (level.layout.height, level.layout.width, 4)
    for colour, atlas in zip(COLOURS, atlases):
        if atlas.shape != expected:
            raise ValueError(f"{level.paths[colour]} is {atlas.shape[1]} x {atlas.shape[0]}, the level's atlas is "
                             f"{expected[1]} x {expected[0]}")
    return volume_from_atlas(atlases, level.layout)


def _import_openvdb():
    """Blender's bundled OpenVDB module (the tests read the written files back with it)."""
    bpy.utils.expose_bundled_modules()
    import openvdb

    return openvdb


def write_vdb(path: str, radiance: np.ndarray, grid: Grid) -> list[str]:
    """One float grid per colour and SH coefficient (radiance SH) plus 'density', the luminance of
    the mean radiance (L00 * Y00), for display. Voxel (i, j, k) is cell (i, j, k): the transform
    scales by the cell size and puts voxel centres on cell centres, so the object needs no matrix.
    Every cell is an active voxel (zeros included), so the grids' extent is the bake's extent.
    Returns the grid names.

    The file is written by _VdbWriter, not by the bundled openvdb module: openvdb.write always
    Blosc-compresses every 8^3 leaf, twice (once more for its delayed-load metadata), and holds
    the GIL while it does: 1.1-1.4 s of a 128^3 write-back, for 83 MB instead of 116 MB (float SH
    data hardly compresses). This writes the same format uncompressed in 0.2-0.3 s (python -m
    addon.blender.bench --parts writeback)."""
    density = radiance[0, 0] * np.float32(REC709_LUMINANCE[0] * sh.Y00)
    for c in (1, 2):
        density += radiance[c, 0] * np.float32(REC709_LUMINANCE[c] * sh.Y00)
    grids = [("density", density)]
    for c, colour in enumerate(COLOURS):
        for k, coefficient in enumerate(SH_GRID_NAMES):
            grids.append((f"{colour}_{coefficient}", radiance[c, k]))
    writer = _VdbWriter(grid)
    with open(path, "wb") as f:
        writer.write(f, grids)
    return [name for name, _ in grids]


class _VdbWriter:
    """Dense float grids on one Grid to an uncompressed OpenVDB file (format 224, what Blender
    5.0's OpenVDB 12 writes), laid out as openvdb::io::File::write lays out a FloatGrid
    (Tree_float_5_4_3) whose voxels [0, nx) x [0, ny) x [0, nz) are all active and whose
    background is 0 (tests/blender/test_writeback.py compares the two):

        header: magic, format and library version, "has grid offsets", a UUID; no file metadata;
                the grid count
        per grid: descriptor (name, type, no instance parent, the grid's start, buffers and end
                offsets), compression flags, metadata (name and the statistics OpenVDB
                adds: bounding box, voxel count, memory estimate, compression), the transform
                (UniformScaleTranslateMap), the topology (root with one child at the origin, the
                5-level node, then depth first each 4-level node and its leaves' value masks),
                then every leaf's value mask and its 512 values, x slowest, z fastest.

    The grids' compression flags say "active mask" only (io::COMPRESS_ACTIVE_MASK; no ZIP, no
    Blosc), and node values go out as openvdb::io::writeCompressedValues writes them then: a
    flag byte, then the values it says are stored. The internal nodes have no active tiles, so
    their flag is "inactive values are the background" (0) and no values follow; a leaf's flag
    is "all values" (6) and its 512 values follow (inactive ones, outside the grid, are 0). The
    topology is the same for all the grids, so it is built once; a grid's leaves are its array
    reordered into one record per leaf."""

    FILE_VERSION = 224
    LIBRARY_VERSION = (12, 0)
    MAGIC = 0x56444220
    COMPRESSION = 2  # io::COMPRESS_ACTIVE_MASK, nothing else: no ZIP, no Blosc
    ALL_VALUES, BACKGROUND_ONLY = 6, 0  # io::NO_MASK_AND_ALL_VALS, io::NO_MASK_OR_INACTIVE_VALS
    LEAF, LOWER, UPPER = 8, 128, 4096  # voxels per side of a leaf, a 4-level node, a 5-level node
    # What OpenVDB 12 reports as a float tree's memory use (file_mem_bytes): a fixed part and
    # one amount per 5-level node, 4-level node and leaf (measured with FloatGrid.memUsage()).
    MEMORY = (1304, 270348, 33804, 2144)

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        nx, ny, nz = grid.dims
        if max(grid.dims) > self.UPPER:
            raise ValueError(f"grid {grid.dims} is wider than one 5-level VDB node ({self.UPPER} cells)")
        self.blocks = tuple(-(-n // self.LEAF) for n in (nx, ny, nz))  # leaves along x, y, z
        per_lower = self.LOWER // self.LEAF
        lowers = [range(0, b, per_lower) for b in self.blocks]
        # 4-level nodes in file order (x slowest): (first leaf x, y, z, leaves along x, y, z).
        self.lowers = [(bx, by, bz, min(per_lower, self.blocks[0] - bx), min(per_lower, self.blocks[1] - by),
                        min(per_lower, self.blocks[2] - bz)) for bx in lowers[0] for by in lowers[1] for bz in lowers[2]]
        self.leaf_count = self.blocks[0] * self.blocks[1] * self.blocks[2]
        self.record = np.dtype([("mask", "u1", (64,)), ("flag", "u1"), ("values", "<f4", (512,))])
        self.records = np.empty(self.leaf_count, dtype=self.record)
        self.records["flag"] = self.ALL_VALUES
        masks = self._leaf_masks()
        self.records["mask"] = masks
        self.topology = self._topology(masks)

    def _leaf_masks(self) -> np.ndarray:
        """(leaves, 64) bytes in file order: bit x * 64 + y * 8 + z set where the voxel is in the grid."""
        masks = []
        for bx, by, bz, cx, cy, cz in self.lowers:
            inside = np.ones((cx, cy, cz, self.LEAF, self.LEAF, self.LEAF), dtype=bool)
            for axis, (first, count, n) in enumerate(zip((bx, by, bz), (cx, cy, cz), self.grid.dims)):
                voxel = (first + np.arange(count))[:, None] * self.LEAF + np.arange(self.LEAF)[None, :]
                shape = [1] * 6
                shape[axis], shape[axis + 3] = count, self.LEAF
                inside &= (voxel < n).reshape(shape)
            masks.append(np.packbits(inside.reshape(-1, 512), axis=1, bitorder="little"))
        return np.concatenate(masks)

    def _topology(self, masks: np.ndarray) -> bytes:
        per_lower = self.LOWER // self.LEAF
        upper_children = np.zeros(32**3, dtype=bool)
        parts = []
        start = 0
        for bx, by, bz, cx, cy, cz in self.lowers:
            upper_children[((bx // per_lower) << 10) | ((by // per_lower) << 5) | (bz // per_lower)] = True
            leaves = np.zeros((per_lower,) * 3, dtype=bool)
            leaves[:cx, :cy, :cz] = True
            count = cx * cy * cz
            parts.append(self._node(leaves.reshape(-1)) + masks[start : start + count].tobytes())
            start += count
        root = struct.pack("<ifII3i", 1, 0.0, 0, 1, 0, 0, 0)  # buffer count, background, tiles, children, origin
        return root + self._node(upper_children) + b"".join(parts)

    def _node(self, children: np.ndarray) -> bytes:
        """An internal node's topology: child mask, value mask (no active tiles), its tile values:
        with mask compression only the active ones, so none ("inactive values are background")."""
        return np.packbits(children, bitorder="little").tobytes() + bytes(children.size // 8) + bytes([self.BACKGROUND_ONLY])

    def _metadata(self, name: str) -> bytes:
        def entry(key: str, kind: str, value: bytes) -> bytes:
            return _vdb_string(key) + _vdb_string(kind) + struct.pack("<I", len(value)) + value

        nx, ny, nz = self.grid.dims
        lowers, uppers = len(self.lowers), 1
        memory = self.MEMORY[0] + uppers * self.MEMORY[1] + lowers * self.MEMORY[2] + self.leaf_count * self.MEMORY[3]
        entries = [  # sorted by key, as a MetaMap is
            entry("file_bbox_max", "vec3i", struct.pack("<3i", nx - 1, ny - 1, nz - 1)),
            entry("file_bbox_min", "vec3i", struct.pack("<3i", 0, 0, 0)),
            entry("file_compression", "string", b"active values"),
            entry("file_mem_bytes", "int64", struct.pack("<q", memory)),
            entry("file_voxel_count", "int64", struct.pack("<q", nx * ny * nz)),
            entry("name", "string", name.encode()),
        ]
        return struct.pack("<I", len(entries)) + b"".join(entries)

    def _transform(self) -> bytes:
        size = float(self.grid.cell_size)
        translation = [float(o) + 0.5 * size for o in self.grid.origin]
        # UniformScaleTranslateMap: translation, scale, voxel size, 1 / scale, 1 / scale^2, 1 / (2 scale).
        values = translation + [size] * 3 + [size] * 3 + [1.0 / size] * 3 + [1.0 / size**2] * 3 + [0.5 / size] * 3
        return _vdb_string("UniformScaleTranslateMap") + struct.pack("<18d", *values)

    def _fill(self, values_zyx: np.ndarray) -> None:
        """The records' values from one (nz, ny, nx) array (cells outside the grid: 0)."""
        bx, by, bz = self.blocks
        nx, ny, nz = self.grid.dims
        values = np.asarray(values_zyx, dtype=np.float32)
        if (nx, ny, nz) != (bx * self.LEAF, by * self.LEAF, bz * self.LEAF):
            padded = np.zeros((bz * self.LEAF, by * self.LEAF, bx * self.LEAF), dtype=np.float32)
            padded[:nz, :ny, :nx] = values
            values = padded
        # [leaf x, leaf y, leaf z, voxel x, voxel y, voxel z] as a view of the [z, y, x] array.
        leaves = values.reshape(bz, self.LEAF, by, self.LEAF, bx, self.LEAF).transpose(4, 2, 0, 5, 3, 1)
        start = 0
        for x0, y0, z0, cx, cy, cz in self.lowers:
            target = self.records["values"][start : start + cx * cy * cz].reshape(cx, cy, cz, self.LEAF, self.LEAF, self.LEAF)
            target[...] = leaves[x0 : x0 + cx, y0 : y0 + cy, z0 : z0 + cz]
            start += cx * cy * cz

    def write(self, f, grids: list[tuple[str, np.ndarray]]) -> None:
        f.write(struct.pack("<qIIIb", self.MAGIC, self.FILE_VERSION, *self.LIBRARY_VERSION, 1))
        f.write(str(uuid.uuid4()).upper().encode())
        f.write(struct.pack("<Ii", 0, len(grids)))  # no file metadata; the grid count
        transform = self._transform()
        for name, values in grids:
            self._fill(values)
            head = _vdb_string(name) + _vdb_string("Tree_float_5_4_3") + _vdb_string("")
            grid_start = f.tell() + len(head) + 24
            prefix = struct.pack("<I", self.COMPRESSION) + self._metadata(name) + transform + self.topology
            buffers_start = grid_start + len(prefix)
            end = buffers_start + self.records.nbytes
            f.write(head + struct.pack("<3q", grid_start, buffers_start, end) + prefix)
            f.write(self.records.view(np.uint8).data)
            if f.tell() != end:
                raise OSError(f"VDB grid {name} ends at byte {f.tell()} of {getattr(f, 'name', 'the file')}, expected {end}")


def _vdb_string(text: str) -> bytes:
    data = text.encode()
    return len(data).to_bytes(4, "little") + data


class _StagedFiles:
    """Files written under temporary names, renamed into place together, and put back as they
    were (old contents restored, new files removed) if the write-back fails later on."""

    def __init__(self) -> None:
        self._pending: list[tuple[str, str]] = []  # (temporary, final)
        self._placed: list[tuple[str, Optional[str]]] = []  # (final, backup of the old file or None)
        self._created_directories: list[str] = []  # deepest last
        self._moved: list[tuple[str, str]] = []  # (from, to)
        self._obsolete: list[str] = []  # deleted on commit

    def make_directory(self, directory: str) -> None:
        missing = []
        path = os.path.abspath(directory)
        while not os.path.isdir(path):
            missing.append(path)
            path = os.path.dirname(path)
        for path in reversed(missing):
            os.mkdir(path)
            self._created_directories.append(path)

    def stage(self, final_path: str, write: Callable[[str], object]) -> None:
        temporary = f"{final_path}.{os.getpid()}.tmp"
        self._pending.append((temporary, final_path))
        write(temporary)

    def move(self, source: str, destination: str) -> None:
        os.replace(source, destination)
        self._moved.append((source, destination))

    def delete_on_commit(self, path: str) -> None:
        self._obsolete.append(path)

    def place(self) -> None:
        for temporary, final_path in self._pending:
            backup = None
            if os.path.exists(final_path):
                backup = f"{final_path}.{os.getpid()}.old"
                os.replace(final_path, backup)
            self._placed.append((final_path, backup))
            os.replace(temporary, final_path)
        self._pending.clear()

    def commit(self) -> None:
        for _, backup in self._placed:
            if backup is not None and os.path.exists(backup):
                os.unlink(backup)
        for path in self._obsolete:
            if os.path.exists(path):
                os.unlink(path)
        self._placed.clear()
        self._moved.clear()
        self._obsolete.clear()

    def rollback(self) -> None:
        # Every step is tried even when one fails (a folder that refuses writes may refuse the
        # clean-up too): the error being rolled back is the one that gets raised.
        for temporary, _ in self._pending:
            _quietly(lambda: os.path.exists(temporary) and os.unlink(temporary))
        for final_path, backup in reversed(self._placed):
            if backup is not None:
                _quietly(lambda: os.replace(backup, final_path))
            else:
                _quietly(lambda: os.path.exists(final_path) and os.unlink(final_path))
        for source, destination in reversed(self._moved):
            _quietly(lambda: os.replace(destination, source))
        for path in reversed(self._created_directories):
            _quietly(lambda: os.listdir(path) or os.rmdir(path))
        self._pending.clear()
        self._placed.clear()
        self._moved.clear()
        self._obsolete.clear()
        self._created_directories.clear()


def _quietly(step: Callable[[], object]) -> None:
    try:
        step()
    except OSError as exc:
        log.warning("LPV: could not undo a file change: %s", exc)


class _UndoLog:
    """Datablock changes register how to undo themselves before they are made; rollback runs
    them newest first."""

    def __init__(self) -> None:
        self._steps: list[Callable[[], None]] = []

    def push(self, undo: Callable[[], None]) -> None:
        self._steps.append(undo)

    def rollback(self) -> None:
        while self._steps:
            step = self._steps.pop()
            try:
                step()
            except Exception:  # keep undoing the rest; the original error is what gets raised
                pass


# --- frames ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SequenceFrames:
    """How an Image Texture's ImageUser and a Volume datablock map scene frames to files.

    Blender computes the image file number as clamp(frame - start + 1, 0, duration) + offset
    (with cycling when use_cyclic), the volume's as clamp(frame - start + 1, 1, duration) + offset
    (sequence_mode EXTEND). Both give file N at scene frame N inside the baked range; past the end
    both hold the last file. Before the first baked frame the image clamp stops at 0, one frame
    short, so a single baked frame is made cyclic: one file then serves every scene frame."""

    start: int
    duration: int
    offset: int
    cyclic: bool

    @staticmethod
    def for_frames(frames) -> "SequenceFrames":
        first, last = min(frames), max(frames)
        return SequenceFrames(first, last - first + 1, first - 1, cyclic=(first == last))


def _apply_to_image_user(image_user, frames: SequenceFrames) -> None:
    image_user.frame_start = frames.start
    image_user.frame_duration = frames.duration
    image_user.frame_offset = frames.offset
    image_user.use_cyclic = frames.cyclic
    image_user.use_auto_refresh = True


# --- node group --------------------------------------------------------------------------------


class _NodeBuilder:
    """Adds nodes to a tree, links or sets their inputs, and lays them out left to right by
    dependency depth so the group reads like the formula."""

    COLUMN_WIDTH = 220.0
    ROW_HEIGHT = 170.0

    def __init__(self, tree) -> None:
        self.tree = tree
        self._depth: dict[str, int] = {}
        self._rows: dict[int, int] = {}

    def add(self, bl_idname: str, label: str = "", inputs: Optional[dict] = None, **properties):
        node = self.tree.nodes.new(bl_idname)
        node.name = NODE_PREFIX + label if label else node.name
        node.label = label
        for key, value in properties.items():
            setattr(node, key, value)
        depth = 0
        for key, value in (inputs or {}).items():
            socket = node.inputs[key]
            if isinstance(value, bpy.types.NodeSocket):
                self.tree.links.new(value, socket)
                depth = max(depth, self._depth.get(value.node.name, 0) + 1)
            else:
                socket.default_value = value
        self._place(node, depth)
        return node

    def _place(self, node, depth: int) -> None:
        row = self._rows.get(depth, 0)
        self._rows[depth] = row + 1
        self._depth[node.name] = depth
        node.location = (depth * self.COLUMN_WIDTH, -row * self.ROW_HEIGHT)

    def math(self, operation: str, a, b=0.0, c=0.0, label: str = ""):
        node = self.add("ShaderNodeMath", label or operation.title(), {0: a, 1: b, 2: c}, operation=operation)
        return node.outputs[0]

    def vector_math(self, operation: str, a, b=(0.0, 0.0, 0.0), c=(0.0, 0.0, 0.0), label: str = ""):
        node = self.add("ShaderNodeVectorMath", label or operation.title(), {0: a, 1: b, 2: c}, operation=operation)
        return node.outputs["Value" if operation in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else "Vector"]

    def mix(self, data_type: str, factor, a, b, label: str):
        # ShaderNodeMix keeps one socket set per data type; pick the ones of this type by name.
        node = self.tree.nodes.new("ShaderNodeMix")
        node.data_type = data_type
        node.clamp_factor = True
        node.name = NODE_PREFIX + label
        node.label = label
        kind = {"FLOAT": "NodeSocketFloat", "VECTOR": "NodeSocketVector"}[data_type]
        sockets = [s for s in node.inputs if s.enabled]
        factor_socket = sockets[0]
        a_socket, b_socket = [s for s in sockets[1:] if s.bl_idname.startswith(kind)]
        for socket, value in ((factor_socket, factor), (a_socket, a), (b_socket, b)):
            self.tree.links.new(value, socket)
        depth = 1 + max(self._depth.get(v.node.name, 0) for v in (factor, a, b))
        self._place(node, depth)
        return next(s for s in node.outputs if s.enabled)

    def separate(self, vector, label: str):
        return self.add("ShaderNodeSeparateXYZ", label, {0: vector}).outputs

    def combine(self, x, y, z, label: str):
        return self.add("ShaderNodeCombineXYZ", label, {0: x, 1: y, 2: z}).outputs[0]


TEXEL_CORNERS = ((0, 0), (1, 0), (0, 1), (1, 1))


def _tile_texel(build: _NodeBuilder, slice_index, texel_xy, layout: AtlasLayout, name: str):
    """Atlas pixel (column, row) of texel texel_xy (integers (x, y, 0)) of slice `slice_index`."""
    # (s + 0.5) / columns keeps floor() away from an exact integer, where a GPU's approximate
    # division could round 2.0 down to 1.9999999 and pick the wrong tile row.
    row = build.math("FLOOR", build.math("DIVIDE", build.math("ADD", slice_index, 0.5), float(layout.columns)), label=f"{name} Row")
    column = build.math("MULTIPLY_ADD", row, -float(layout.columns), slice_index, label=f"{name} Column")
    tile = build.combine(column, row, 0.0, f"{name} Tile")
    # + 1 skips the gutter.
    first_texel = build.vector_math(
        "MULTIPLY_ADD", tile, (float(layout.tile_width), float(layout.tile_height), 0.0), (1.0, 1.0, 0.0), label=f"{name} Tile Corner"
    )
    return build.vector_math("ADD", first_texel, texel_xy, label=f"{name} Texel")


def _corner_uvs(build: _NodeBuilder, texel, layout: AtlasLayout, name: str) -> list:
    """UVs of the centres of the 2 x 2 texels from `texel` up (TEXEL_CORNERS order). The upper
    ones lie in the gutter at the tile's last texel, where their weight is 0."""
    uvs = []
    for dx, dy in TEXEL_CORNERS:
        centre = build.vector_math("ADD", texel, (dx + 0.5, dy + 0.5, 0.0), label=f"{name} Texel {dx}{dy}")
        uvs.append(build.vector_math("MULTIPLY", centre, (1.0 / layout.width, 1.0 / layout.height, 0.0), label=f"{name} UV {dx}{dy}"))
    return uvs


def _bilinear(build: _NodeBuilder, textures: list, fraction_x, fraction_y, name: str):
    """Band 1 (vector) and band 0 (float) of the texels in TEXEL_CORNERS order, bilinearly."""
    result = []
    for data_type, output in (("VECTOR", "Color"), ("FLOAT", "Alpha")):
        bottom = build.mix(data_type, fraction_x, textures[0].outputs[output], textures[1].outputs[output], f"{name} {output} Bottom")
        top = build.mix(data_type, fraction_x, textures[2].outputs[output], textures[3].outputs[output], f"{name} {output} Top")
        result.append(build.mix(data_type, fraction_y, bottom, top, f"{name} {output}"))
    return result


@dataclass(frozen=True)
class GroupLevel:
    """What the node group reads one level from: its grid, atlas layout and images by colour."""

    grid: Grid
    layout: AtlasLayout
    images: dict


def _level_tag(level: int) -> str:
    """The prefix of a level's node labels: none for level 0 (its nodes are named as in a group
    without cascades), "L1 ", "L2 ", ... for the coarser levels."""
    return "" if level == 0 else f"L{level} "


def _level_irradiance(build: _NodeBuilder, level: int, source: GroupLevel, position, normal, frames: SequenceFrames):
    """The irradiance sub-tree of one level, lookup.irradiance_cpu on its grid: the position moved
    half of this level's cell along the normal, trilinear between cell centres (clamped to the
    edge cells) from 'Closest' texels of the level's atlases, E = max(0, 0.886227 L00 - 1.023327
    (L1 . n)) per colour. Returns E (before the intensity) as a vector socket, one colour per
    component."""
    tag = _level_tag(level)
    grid, layout = source.grid, source.layout
    # Cell coordinates with cell centres on integers, clamped to the edge cells like the engine.
    h = grid.cell_size
    lookup_point = build.vector_math("MULTIPLY_ADD", normal, (0.5 * h,) * 3, position, label=f"{tag}Half Cell Along Normal")
    cell = build.vector_math(
        "MULTIPLY_ADD", lookup_point, (1.0 / h,) * 3, tuple(-o / h - 0.5 for o in grid.origin), label=f"{tag}Grid Origin"
    )
    cell = build.vector_math("MAXIMUM", cell, (0.0, 0.0, 0.0), label=f"{tag}Clamp Low")
    cell = build.vector_math("MINIMUM", cell, tuple(float(n - 1) for n in grid.dims), label=f"{tag}Grid Dims")
    cell_x, cell_y, cell_z = build.separate(cell, f"{tag}Cell")[:3]

    # Bilinear filtering inside a slice is done here, from four 'Closest' texels, rather than by
    # 'Linear' image sampling: EEVEE samples 'Linear' images with mipmaps chosen from screen-space
    # UV derivatives, and the UV jumps by a tile where the lower slice changes, so pixels along
    # every slice boundary would read a blurred mip level (seams of tens of percent, measured).
    cell_xy = build.combine(cell_x, cell_y, 0.0, f"{tag}Cell XY")
    texel_xy = build.vector_math("FLOOR", cell_xy, label=f"{tag}Texel XY")
    fraction_x, fraction_y = build.separate(
        build.vector_math("SUBTRACT", cell_xy, texel_xy, label=f"{tag}Texel Fraction"), f"{tag}Fraction"
    )[:2]

    # The two nearest slices and the fraction between them (lookup.interpolate's i0, i1, f).
    nz = grid.dims[2]
    lower = build.math("MINIMUM", build.math("FLOOR", cell_z, label=f"{tag}Floor Z"), float(max(nz - 2, 0)), label=f"{tag}Lower Slice")
    upper = build.math("MINIMUM", build.math("ADD", lower, 1.0, label=f"{tag}Next Slice"), float(nz - 1), label=f"{tag}Upper Slice")
    fraction = build.math("SUBTRACT", cell_z, lower, label=f"{tag}Slice Fraction")
    slice_uvs = {
        which: _corner_uvs(build, _tile_texel(build, index, texel_xy, layout, f"{tag}{which}"), layout, f"{tag}{which}")
        for which, index in (("Lower", lower), ("Upper", upper))
    }

    irradiance = []
    for colour in COLOURS:
        name = colour.upper()
        per_slice = []
        for which, uvs in slice_uvs.items():
            textures = []
            for (dx, dy), uv in zip(TEXEL_CORNERS, uvs):
                texture = build.add(
                    "ShaderNodeTexImage", f"{tag}{which} {name} {dx}{dy}", {"Vector": uv}, interpolation="Closest", extension="EXTEND"
                )
                texture.image = source.images[colour]
                _apply_to_image_user(texture.image_user, frames)
                textures.append(texture)
            per_slice.append(_bilinear(build, textures, fraction_x, fraction_y, f"{tag}{which} {name}"))
        (band1_lower, band0_lower), (band1_upper, band0_upper) = per_slice
        band1 = build.mix("VECTOR", fraction, band1_lower, band1_upper, f"{tag}Band 1 {name}")
        band0 = build.mix("FLOAT", fraction, band0_lower, band0_upper, f"{tag}Band 0 {name}")
        # E = 0.886227 L00 - 1.023327 (L1 . n), clamped at 0 (sh.py derives both constants).
        band1_term = build.vector_math("DOT_PRODUCT", band1, normal, label=f"{tag}Band 1 . N {name}")
        band0_term = build.math("MULTIPLY", band0, sh.COSINE_LOBE_BAND0, label=f"{tag}Band 0 Lobe {name}")
        value = build.math("MULTIPLY_ADD", band1_term, -sh.COSINE_LOBE_BAND1, band0_term, label=f"{tag}Irradiance {name}")
        irradiance.append(build.math("MAXIMUM", value, 0.0, label=f"{tag}Clamp {name}"))
    return build.combine(*irradiance, f"{tag}Irradiance")


# The distance, in cells, that a face which does not count for the weight reads as: far beyond the
# ramp (the weight clamps to 1), as lookup.cascade_weight's infinity does.
FAR_CELLS = 1.0e6


def _cascade_weight(build: _NodeBuilder, level: int, grid: Grid, outer: Grid, position):
    """lookup.cascade_weight against the next coarser level `outer`: w = clamp(d - 1, 0, 1), d the
    distance from `position` to the nearest of the level's faces that `outer` reaches beyond
    (lookup.cascade_faces), in the level's cells. Each axis gets its distance above the low face
    and below the high face as one vector each; a face that does not count reads FAR_CELLS (its
    scale 0 and offset FAR_CELLS), so the same nodes serve every set of faces."""
    tag = _level_tag(level)
    h = grid.cell_size
    faces = set(lookup.cascade_faces(grid, outer))
    low_scale = tuple(1.0 / h if (axis, -1) in faces else 0.0 for axis in range(3))
    low_offset = tuple(-grid.origin[axis] / h if (axis, -1) in faces else FAR_CELLS for axis in range(3))
    high_scale = tuple(-1.0 / h if (axis, +1) in faces else 0.0 for axis in range(3))
    high_offset = tuple(grid.upper[axis] / h if (axis, +1) in faces else FAR_CELLS for axis in range(3))
    above_low = build.vector_math("MULTIPLY_ADD", position, low_scale, low_offset, label=f"{tag}Cells Above Low Faces")
    below_high = build.vector_math("MULTIPLY_ADD", position, high_scale, high_offset, label=f"{tag}Cells Below High Faces")
    nearest = build.vector_math("MINIMUM", above_low, below_high, label=f"{tag}Nearest Face Per Axis")
    x, y, z = build.separate(nearest, f"{tag}Face Distances")[:3]
    distance = build.math("MINIMUM", build.math("MINIMUM", x, y, label=f"{tag}Nearest Face XY"), z, label=f"{tag}Nearest Face")
    return build.add("ShaderNodeMath", f"{tag}Cascade Weight", {0: distance, 1: -1.0}, operation="ADD", use_clamp=True).outputs[0]


def _build_node_group(name: str, levels: list[GroupLevel], frames: SequenceFrames, intensity: float):
    """The "LPV Indirect" group over `levels` (finest first; one level without cascades): each
    level's _level_irradiance, blended from the coarsest level in by _cascade_weight, times the
    intensity. A failure part way removes the half-built group (write_back's undo log only sees
    the finished one)."""
    tree = bpy.data.node_groups.new(name, "ShaderNodeTree")
    tree[MARKER] = True
    try:
        _fill_node_group(tree, levels, frames, intensity)
    except BaseException:
        bpy.data.node_groups.remove(tree)
        raise
    return tree


def _fill_node_group(tree, levels: list[GroupLevel], frames: SequenceFrames, intensity: float) -> None:
    normal_socket = tree.interface.new_socket("Normal", in_out="INPUT", socket_type="NodeSocketVector")
    normal_socket.hide_value = True
    normal_socket.default_value = (0.0, 0.0, 0.0)
    normal_socket.description = "Shading normal (world space); the geometry normal when not connected"
    tree.interface.new_socket("Irradiance", in_out="OUTPUT", socket_type="NodeSocketColor").description = (
        "Baked indirect irradiance in W/m^2 (albedo * Irradiance / pi is the diffuse radiance)"
    )
    build = _NodeBuilder(tree)
    group_input = build.add("NodeGroupInput", "Group Input")
    geometry = build.add("ShaderNodeNewGeometry", "Geometry")
    position = geometry.outputs["Position"]

    # An unconnected group input reads its default (0, 0, 0): use the geometry normal then.
    given = group_input.outputs["Normal"]
    is_given = build.math("GREATER_THAN", build.vector_math("LENGTH", given, label="Normal Length"), 1e-6, label="Normal Given")
    normal = build.mix("VECTOR", is_given, geometry.outputs["Normal"], build.vector_math("NORMALIZE", given, label="Normalize"), "Normal")

    per_level = [_level_irradiance(build, k, level, position, normal, frames) for k, level in enumerate(levels)]
    irradiance = per_level[-1]
    for k in reversed(range(len(levels) - 1)):  # coarse to fine: E = w_k E_k + (1 - w_k) E
        weight = _cascade_weight(build, k, levels[k].grid, levels[k + 1].grid, position)
        irradiance = build.mix("VECTOR", weight, irradiance, per_level[k], f"{_level_tag(k)}Cascade Blend")

    intensity_node = build.add("ShaderNodeValue", "Intensity")
    intensity_node.outputs[0].default_value = intensity
    scaled = build.add("ShaderNodeVectorMath", "Times Intensity", {0: irradiance, "Scale": intensity_node.outputs[0]}, operation="SCALE")
    group_output = build.add("NodeGroupOutput", "Group Output", {"Irradiance": scaled.outputs["Vector"]})
    group_output.is_active_output = True

    grid, layout = levels[0].grid, levels[0].layout
    tree["lpv_grid_origin"] = list(grid.origin)
    tree["lpv_cell_size"] = grid.cell_size
    tree["lpv_dims"] = list(grid.dims)
    tree["lpv_atlas"] = json.dumps({**asdict(layout), "width": layout.width, "height": layout.height, "gutter": 1})
    tree["lpv_channels"] = "RGB = band 1 (Y11 x, Y1-1 y, Y10 z), A = band 0 (Y00)"
    tree["lpv_radiance_scale"] = lookup.irradiance_scale(grid)  # file value = intensity SH * this
    # Every level, finest first (level 0 repeats the properties above): the grids a sequence shares.
    tree["lpv_level_count"] = len(levels)
    tree["lpv_levels"] = json.dumps([
        {"level": k, "grid": level.grid.to_json(),
         "atlas": {**asdict(level.layout), "width": level.layout.width, "height": level.layout.height, "gutter": 1},
         "radiance_scale": lookup.irradiance_scale(level.grid),
         "images": [level.images[c].name.removesuffix(PENDING_SUFFIX) for c in COLOURS],
         # (axis, side) of the faces the weight against the next level measures from; none for the coarsest
         "blend_faces": [list(f) for f in lookup.cascade_faces(level.grid, levels[k + 1].grid)] if k + 1 < len(levels) else []}
        for k, level in enumerate(levels)
    ])


# Bump when _build_node_group changes what it builds: a group with another signature is rebuilt.
NODE_GROUP_VERSION = 2  # 2: cascade levels, the intensity as one vector scale


def _group_signature(levels: list[GroupLevel], frames: list[int], intensity: float) -> str:
    """Everything the node group is a function of: every level's grid and atlas layout, the
    sequence's frames and the intensity (not the light: that is in the images)."""
    return json.dumps({"version": NODE_GROUP_VERSION,
                       "levels": [{"grid": level.grid.to_json(), "layout": asdict(level.layout)} for level in levels],
                       "frames": [int(f) for f in frames], "intensity": float(intensity)}, sort_keys=True)


def _group_frames(group) -> list[int]:
    return [int(f) for f in group.get("lpv_frames", [])] if group is not None else []


def group_grids(group) -> list[Grid]:
    """The grids of every level the node group reads (finest first); [] without a group. A group
    from before cascades records level 0 only."""
    if group is None:
        return []
    if "lpv_levels" in group:
        return [Grid.from_json(entry["grid"]) for entry in json.loads(group["lpv_levels"])]
    if "lpv_dims" in group:
        return [Grid(tuple(group["lpv_grid_origin"]), float(group["lpv_cell_size"]), tuple(int(n) for n in group["lpv_dims"]))]
    return []


def same_grid(a: Grid, b: Grid) -> bool:
    return list(a.dims) == list(b.dims) and np.allclose(a.origin, b.origin) and math.isclose(a.cell_size, b.cell_size)


def _same_grids(group, grids: list[Grid]) -> bool:
    """Whether the group reads exactly these levels (a sequence shares every level's grid)."""
    recorded = group_grids(group)
    return len(recorded) == len(grids) and all(same_grid(a, b) for a, b in zip(recorded, grids))


# --- material insertion ------------------------------------------------------------------------


def _is_ours(item) -> bool:
    return bool(item.get(MARKER, False))


def _active_outputs(tree) -> list:
    outputs = []
    for target in ("ALL", "EEVEE", "CYCLES"):
        node = tree.get_output_node(target)
        if node is not None and node not in outputs and not _is_ours(node):
            outputs.append(node)
    return outputs


def _find_diffuse_bsdf(tree, outputs):
    """The Principled or Diffuse BSDF upstream of the output's Surface (nearest first), or None."""
    queue = [link.from_node for out in outputs for link in out.inputs["Surface"].links]
    seen = set()
    while queue:
        node = queue.pop(0)
        if node.name in seen:
            continue
        seen.add(node.name)
        if node.bl_idname in ("ShaderNodeBsdfPrincipled", "ShaderNodeBsdfDiffuse"):
            return node
        queue.extend(link.from_node for socket in node.inputs for link in socket.links)
    return None


def _socket_by_identifier(sockets, identifier: str):
    return next((s for s in sockets if s.identifier == identifier), None)


def _insert_into_material(material, group) -> Optional[str]:
    """Add albedo * Irradiance / pi as emission to the material's surface. Returns None when done,
    else why the material was left alone."""
    tree = material.node_tree
    if tree is None:
        return "no node tree"
    outputs = _active_outputs(tree)
    if not outputs:
        return "no material output"
    bsdf = _find_diffuse_bsdf(tree, outputs)
    if bsdf is None:
        return "no Principled or Diffuse BSDF feeds the surface"

    # Written before any change, so a failure part way leaves a record that removal can follow.
    record = {
        "active_node": tree.nodes.active.name if tree.nodes.active is not None else "",
        "outputs": [
            {
                "node": out.name,
                "from_node": link.from_node.name if link else "",
                "from_socket": link.from_socket.identifier if link else "",
            }
            for out in outputs
            for link in [out.inputs["Surface"].links[0] if out.inputs["Surface"].links else None]
        ],
    }
    cycles = getattr(material, "cycles", None)
    if cycles is not None:
        # Cycles treats emissive surfaces as lights and would light other surfaces with the baked
        # indirect light (counting it twice); the emission must only be seen, never sampled.
        record["emission_sampling"] = cycles.emission_sampling
    material[MARKER] = json.dumps(record)
    if cycles is not None:
        cycles.emission_sampling = "NONE"

    def add(bl_idname: str, label: str, location):
        node = tree.nodes.new(bl_idname)
        node[MARKER] = True
        node.name = node.label = NODE_PREFIX + label
        node.location = location
        node.parent = frame
        return node

    x, y = outputs[0].location.x, outputs[0].location.y - 350.0
    frame = tree.nodes.new("NodeFrame")
    frame[MARKER] = True
    frame.name = NODE_PREFIX + "Indirect Light"
    frame.label = "LPV Indirect Light (baked, removed by Clear)"
    group_node = add("ShaderNodeGroup", "Indirect", (x - 700.0, y))
    group_node.node_tree = group
    normal_input = bsdf.inputs["Normal"]
    if normal_input.is_linked:
        tree.links.new(normal_input.links[0].from_socket, group_node.inputs["Normal"])

    albedo_input = bsdf.inputs["Base Color" if bsdf.bl_idname == "ShaderNodeBsdfPrincipled" else "Color"]
    if albedo_input.is_linked:
        albedo = albedo_input.links[0].from_socket
    else:
        albedo_node = add("ShaderNodeRGB", "Albedo", (x - 700.0, y - 200.0))
        albedo_node.outputs[0].default_value = albedo_input.default_value
        albedo = albedo_node.outputs[0]

    multiply = add("ShaderNodeMix", "Albedo x Irradiance", (x - 450.0, y))
    multiply.data_type = "RGBA"
    multiply.blend_type = "MULTIPLY"
    multiply.inputs["Factor"].default_value = 1.0
    colour_inputs = [s for s in multiply.inputs if s.enabled and s.bl_idname.startswith("NodeSocketColor")]
    tree.links.new(albedo, colour_inputs[0])
    tree.links.new(group_node.outputs["Irradiance"], colour_inputs[1])
    emission = add("ShaderNodeEmission", "Emission", (x - 250.0, y))
    tree.links.new(next(s for s in multiply.outputs if s.enabled), emission.inputs["Color"])
    # Diffuse radiance of irradiance E is albedo * E / pi.
    emission.inputs["Strength"].default_value = 1.0 / math.pi

    for out in outputs:
        surface = out.inputs["Surface"]
        original = surface.links[0].from_socket if surface.links else None
        add_shader = add("ShaderNodeAddShader", f"Add Indirect ({out.name})", (x, y + 150.0))
        if original is not None:
            tree.links.new(original, add_shader.inputs[0])
        tree.links.new(emission.outputs[0], add_shader.inputs[1])
        tree.links.new(add_shader.outputs[0], surface)
    _restore_active_node(tree, record["active_node"])
    return None


def _restore_active_node(tree, name: str) -> None:
    # New nodes become active; the user's active node is part of the state clear() restores.
    if name in tree.nodes:
        tree.nodes.active = tree.nodes[name]


def _remove_from_material(material) -> bool:
    """Remove every inserted node and restore the Surface links and active node. Returns whether
    the material had an insertion."""
    record_text = material.get(MARKER)
    tree = material.node_tree
    if record_text is None and (tree is None or not any(_is_ours(n) for n in tree.nodes)):
        return False
    if tree is not None:
        for node in [n for n in tree.nodes if _is_ours(n)]:
            tree.nodes.remove(node)
        record = json.loads(record_text) if record_text else {"outputs": [], "active_node": ""}
        for entry in record["outputs"]:
            out, source = tree.nodes.get(entry["node"]), tree.nodes.get(entry["from_node"])
            socket = _socket_by_identifier(source.outputs, entry["from_socket"]) if source is not None else None
            if out is not None and socket is not None:
                tree.links.new(socket, out.inputs["Surface"])
        _restore_active_node(tree, record["active_node"])
        if "emission_sampling" in record and getattr(material, "cycles", None) is not None:
            material.cycles.emission_sampling = record["emission_sampling"]
    if record_text is not None:
        del material[MARKER]
    return True


def _materials_of(object_names) -> list:
    """Unique materials of the named objects, in first-seen order (a shared material once)."""
    materials = []
    for name in object_names:
        obj = bpy.data.objects.get(name)
        if obj is None:
            continue
        for slot in obj.material_slots:
            if slot.material is not None and slot.material not in materials:
                materials.append(slot.material)
    return materials


# --- datablocks --------------------------------------------------------------------------------


def image_name(colour: str, level: int) -> str:
    """Level 0: "LPV Radiance R" (IMAGE_NAMES); level k >= 1: "LPV Radiance R Lk"."""
    return IMAGE_NAMES[colour] if level == 0 else f"{IMAGE_NAMES[colour]} L{level}"


def _load_image(name: str, path: str, level: int = 0):
    image = bpy.data.images.load(path, check_existing=False)
    image.name = name
    image[MARKER] = True
    image[LEVEL_PROPERTY] = level
    image.source = "SEQUENCE"
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "CHANNEL_PACKED"
    image.use_half_precision = False  # band-1 differences need float precision, not half's 11 bits
    image.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
    return image


def _load_volume_data(name: str, path: str, frames: SequenceFrames):
    data = bpy.data.volumes.new(name)
    data[MARKER] = True
    data.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
    # Load (and so check) this frame's file before making it a sequence: an original datablock's
    # sequence frame is only set during depsgraph evaluation, so load() would look for frame 0.
    if not data.grids.load():
        message = data.grids.error_message
        bpy.data.volumes.remove(data)
        raise RuntimeError(f"Blender could not load {path}: {message}")
    data.is_sequence = True
    data.frame_start = frames.start
    data.frame_duration = frames.duration
    data.frame_offset = frames.offset
    data.sequence_mode = "EXTEND"
    return data


def _replace(old, new, final_name: str, collection) -> None:
    """Point every user of `old` at `new`, remove `old`, and give `new` the final name."""
    if old is not None:
        old.user_remap(new)
        collection.remove(old)
    new.name = final_name


def _existing(collection, name: str):
    item = collection.get(name)
    return item if item is not None and _is_ours(item) else None


def write_back(scene, volume, frame: int, object_names: list[str], write_volume: bool = True) -> dict:
    """Write the frame's files and (re)create the datablocks that show the volume (every cascade
    level of it); see the module docstring. Returns a report: files, image names, node group,
    volume object, materials, levels. write_volume=False leaves the OpenVDB file and the Volume
    object as they are (the live preview's intermediate steps: the VDB is the display aid that
    costs most to write, and the lighting is in the images)."""
    started = time.perf_counter()
    levels = list(getattr(volume, "levels", [volume]))
    grid = volume.grid
    layouts = [AtlasLayout.for_grid(level.grid) for level in levels]
    radiances = [radiance_sh(level) for level in levels]
    if not all(np.all(np.isfinite(radiance)) for radiance in radiances):
        raise ValueError("the light volume holds NaN or infinite values")
    settings = getattr(scene, "lpv", None)
    intensity = float(settings.intensity) if settings is not None else 1.0

    old_group = _existing(bpy.data.node_groups, NODE_GROUP_NAME)
    # A sequence shares its grids (every level's): the node group decodes every frame's atlases
    # the same way. Another grid or another cascade set restarts the sequence.
    same_levels = _same_grids(old_group, [level.grid for level in levels])
    frames_baked = sorted(set((_group_frames(old_group) if same_levels else []) + [int(frame)]))
    frames = SequenceFrames.for_frames(frames_baked)

    directory = output_directory(scene)
    old_volume_data = _existing(bpy.data.volumes, VOLUME_OBJECT_NAME)
    old_generation = int(old_volume_data.get("lpv_generation", 0)) if old_volume_data is not None else 0
    generation = old_generation + 1 if write_volume else old_generation
    names = frame_file_names(frame, generation, len(levels))
    paths = {key: os.path.join(directory, name) for key, name in names.items()}
    level_paths = [{c: os.path.join(directory, name) for c, name in level_file_names(frame, k).items()} for k in range(len(levels))]

    files = _StagedFiles()
    undo = _UndoLog()
    try:
        grid_names: list[str] = []
        try:
            files.make_directory(directory)
            for k, (radiance, layout) in enumerate(zip(radiances, layouts)):
                for colour, atlas in zip(COLOURS, atlas_from_volume(radiance, layout)):
                    files.stage(level_paths[k][colour], lambda tmp, atlas=atlas: write_exr(tmp, atlas))
            files.stage(paths["levels"], lambda tmp: write_levels_file(tmp, levels_record(frame, levels)))
            if write_volume:  # level 0 only: a display aid
                files.stage(paths["volume"], lambda tmp: grid_names.extend(write_vdb(tmp, radiances[0], grid)))
            files.place()
            # The other frames of the sequence move to this generation's names; this frame's old
            # file goes once the new one is in use.
            for other in frames_baked if write_volume else []:
                old_path = os.path.join(directory, vdb_file_name(other, old_generation))
                if other != frame and os.path.exists(old_path):
                    files.move(old_path, os.path.join(directory, vdb_file_name(other, generation)))
            # Atlases of deeper levels an earlier bake of this frame wrote go with the new files.
            for path in _extra_level_files(directory, frame, len(levels)):
                files.delete_on_commit(path)
        except OSError as exc:  # missing, read-only or full: say which folder, in one line
            raise _output_error(directory, exc) from exc
        if write_volume:
            files.delete_on_commit(os.path.join(directory, vdb_file_name(frame, old_generation)))

        images: list[dict] = []
        for k in range(len(levels)):
            images.append({})
            for colour in COLOURS:
                image = images[k][colour] = _load_image(image_name(colour, k) + PENDING_SUFFIX, level_paths[k][colour], k)
                undo.push(lambda image=image: bpy.data.images.remove(image))
        group_levels = [GroupLevel(level.grid, layout, level_images) for level, layout, level_images in zip(levels, layouts, images)]
        # The node group is a function of the grids, the atlas layouts, the sequence's frames and
        # the intensity, not of the light: when those are unchanged (a re-bake of the same frame,
        # every step of the live preview) the old group is kept and only its images are swapped.
        signature = _group_signature(group_levels, frames_baked, intensity)
        reuse_group = old_group is not None and old_group.get("lpv_signature") == signature
        if reuse_group:
            group = old_group
        else:
            group = _build_node_group(NODE_GROUP_NAME + PENDING_SUFFIX, group_levels, frames, intensity)
            undo.push(lambda: bpy.data.node_groups.remove(group))
            group["lpv_frames"] = frames_baked
            group["lpv_signature"] = signature

        volume_data = volume_object = None
        if write_volume:
            volume_data = _load_volume_data(VOLUME_OBJECT_NAME + PENDING_SUFFIX, paths["volume"], frames)
            undo.push(lambda: bpy.data.volumes.remove(volume_data))
            volume_data["lpv_generation"] = generation
            volume_object = _existing(bpy.data.objects, VOLUME_OBJECT_NAME)
        if write_volume and volume_object is None:
            volume_object = bpy.data.objects.new(VOLUME_OBJECT_NAME, volume_data)
            volume_object[MARKER] = True
            undo.push(lambda: bpy.data.objects.remove(volume_object))
            # A display aid: it would fog F12 renders, and the indirect light is in the materials.
            volume_object.hide_render = True
            volume_object.display_type = "WIRE"
            scene.collection.objects.link(volume_object)

        touched, skipped = [], {}
        for material in _materials_of(object_names):
            # A re-bake rebuilds the insertion from scratch, so it can never be inserted twice; the
            # insertion is a function of the untouched material, so undo rebuilds it as it was.
            had_insertion = _remove_from_material(material)

            def undo_material(material=material, had_insertion=had_insertion):
                _remove_from_material(material)
                if had_insertion and old_group is not None:
                    _insert_into_material(material, old_group)

            undo.push(undo_material)
            reason = _insert_into_material(material, group)
            if reason is None:
                touched.append(material.name)
            else:
                skipped[material.name] = reason

        # The swap: nothing above touched the old datablocks' users, and nothing here can fail
        # short of Blender itself failing.
        if write_volume:
            displaced_data = volume_object.data if volume_object.data is not volume_data else None
            _replace(displaced_data, volume_data, VOLUME_OBJECT_NAME, bpy.data.volumes)
        if not reuse_group:
            _replace(old_group, group, NODE_GROUP_NAME, bpy.data.node_groups)
        for k, level_images in enumerate(images):  # a kept group's image nodes follow the remap
            for colour, image in level_images.items():
                final = image_name(colour, k)
                _replace(_existing(bpy.data.images, final), image, final, bpy.data.images)
        # Images of levels this volume does not have (a deeper cascade set baked before): the old
        # group that read them is gone (another level count never keeps the group).
        for image in [i for i in bpy.data.images if _is_ours(i) and int(i.get(LEVEL_PROPERTY, 0)) >= len(levels)]:
            bpy.data.images.remove(image)
    except BaseException:
        undo.rollback()
        files.rollback()
        raise
    files.commit()

    return {
        "frame": int(frame),
        "frames_in_sequence": frames_baked,
        "output_dir": directory,
        "files": {"exr": [paths[c] for c in COLOURS], "vdb": paths["volume"] if write_volume else None,
                  "exr_levels": [[level_paths[k][c] for c in COLOURS] for k in range(len(levels))],
                  "levels": paths["levels"]},
        "volume_written": write_volume,
        "levels": len(levels),
        "images": [image_name(c, k) for k in range(len(levels)) for c in COLOURS],
        "node_group": NODE_GROUP_NAME,
        "node_group_reused": reuse_group,
        "volume_object": VOLUME_OBJECT_NAME,
        "vdb_grids": grid_names,
        "atlas": {**asdict(layouts[0]), "width": layouts[0].width, "height": layouts[0].height},
        "level_atlases": [{**asdict(layout), "width": layout.width, "height": layout.height} for layout in layouts],
        "materials": touched,
        "materials_skipped": skipped,
        "seconds": time.perf_counter() - started,
    }


def _extra_level_files(directory: str, frame: int, levels: int) -> list[str]:
    """This frame's atlases of levels >= `levels` in the folder (a deeper bake of the frame)."""
    pattern = re.compile("lpv_[" + "".join(COLOURS) + r"]_l(\d+)_" + re.escape(f"{frame:04d}") + r"\.exr")
    found = []
    for name in sorted(os.listdir(directory)):
        match = pattern.fullmatch(name)
        if match and int(match.group(1)) >= levels:
            found.append(os.path.join(directory, name))
    return found


def clear(scene) -> dict:
    """Undo every write_back: remove the inserted nodes (restoring the Surface links), the node
    group, the images (every cascade level's), the Volume object and its data. Files on disk are
    kept."""
    started = time.perf_counter()
    materials = [m.name for m in bpy.data.materials if _remove_from_material(m)]
    removed = {"materials": materials}
    for key, collection in (("objects", bpy.data.objects), ("node_groups", bpy.data.node_groups), ("images", bpy.data.images), ("volumes", bpy.data.volumes)):
        ours = [item for item in collection if _is_ours(item)]
        removed[key] = [item.name for item in ours]
        for item in ours:
            collection.remove(item)
    removed["files_kept"] = output_directory(scene)
    removed["note"] = "files on disk are not deleted"
    removed["seconds"] = time.perf_counter() - started
    return removed
