"""The Volume object's OpenVDB file, written without the openvdb module: dense float grids on one
Grid as an uncompressed OpenVDB file (VdbWriter), and the grids a bake's file holds (write_vdb).
numpy and struct only; Blender's bundled openvdb (reachable through bpy only) reads the files
back in tests/blender/test_writeback.py, which compares them with what openvdb.write gives.
"""

from __future__ import annotations

import struct
import uuid

import numpy as np

from ..engine import sh
from ..engine.grid import Grid

COLOURS = ("r", "g", "b")
SH_GRID_NAMES = ("Y00", "Y1-1", "Y10", "Y11")  # grid "<colour>_<name>" holds SH coefficient k (band 0-1)
REC709_LUMINANCE = (0.2126, 0.7152, 0.0722)
GRID_NAMES = ("density",) + tuple(f"{colour}_{name}" for colour in COLOURS for name in SH_GRID_NAMES)  # write_vdb's, in order


def write_vdb(path: str, radiance: np.ndarray, grid: Grid) -> list[str]:
    """One float grid per colour and SH coefficient of band 0-1 of the incident radiance SH
    (radiance[:, :4] of a LightVolume's radiance_sh: a display aid, band 2 is left out) plus
    'density', the luminance of the mean radiance (L00 * Y00), for display. Voxel (i, j, k) is
    cell (i, j, k): the transform scales by the cell size and puts voxel centres on cell centres,
    so the object needs no matrix.
    Every cell is an active voxel (zeros included), so the grids' extent is the bake's extent.
    Returns the grid names.

    The file is written by VdbWriter, not by the bundled openvdb module: openvdb.write always
    Blosc-compresses every 8^3 leaf, twice (once more for its delayed-load metadata), and holds
    the GIL while it does: 1.1-1.4 s of a 128^3 write-back, for 83 MB instead of 116 MB (float SH
    data hardly compresses). This writes the same format uncompressed in 0.2-0.3 s (python -m
    tools.bench.blender --parts writeback)."""
    density = radiance[0, 0] * np.float32(REC709_LUMINANCE[0] * sh.Y00)
    for c in (1, 2):
        density += radiance[c, 0] * np.float32(REC709_LUMINANCE[c] * sh.Y00)
    grids = list(zip(GRID_NAMES, [density] + [radiance[c, k] for c in range(len(COLOURS)) for k in range(len(SH_GRID_NAMES))]))
    writer = VdbWriter(grid)
    with open(path, "wb") as f:
        writer.write(f, grids)
    return list(GRID_NAMES)


class VdbWriter:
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
