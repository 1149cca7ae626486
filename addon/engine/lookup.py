"""Stage 5: irradiance at shading points.

The accumulated intensity SH A is interpolated trilinearly between cell centres at the shading
point moved half a cell along its normal (so a surface reads the light in front of it, not the
cell its own light was injected into), turned into radiance SH by the cube's projected-area
normalisation L = <1/P> A / h^2 (sh.MEAN_INVERSE_PROJECTED_AREA), and integrated against the
receiver's clamped cosine:
    E(n) = <1/P> / h^2 * (0.886227 A00 - 1.023327 (A1 . n))      [W/m^2]
Negative values (SH ringing behind a lobe) are clamped to 0. Points outside the grid read the
nearest cell (clamp to edge), as a texture lookup would.
"""

from __future__ import annotations

import numpy as np

from . import sh
from .grid import Grid


def _check_points(points, normals) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if p.shape != n.shape:
        raise ValueError(f"points and normals must have the same shape, got {p.shape} and {n.shape}")
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0.0)
    return p, n


def irradiance_scale(grid: Grid) -> float:
    return sh.MEAN_INVERSE_PROJECTED_AREA / grid.cell_size**2


def interpolate(volume: np.ndarray, grid: Grid, positions: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of (3, 4, nz, ny, nx) between cell centres -> (N, 3, 4)."""
    h = grid.cell_size
    dims = np.asarray(grid.dims)
    u = (positions - np.asarray(grid.origin)) / h - 0.5
    u = np.clip(u, 0.0, dims - 1)
    i0 = np.minimum(np.floor(u).astype(np.int64), np.maximum(dims - 2, 0))
    f = u - i0
    i1 = np.minimum(i0 + 1, dims - 1)
    flat = volume.reshape(12, -1)
    out = np.zeros((len(positions), 12))
    nx, ny = int(dims[0]), int(dims[1])
    for corner in range(8):
        pick = [(corner >> a) & 1 for a in range(3)]
        idx = [np.where(pick[a], i1[:, a], i0[:, a]) for a in range(3)]
        w = np.prod([np.where(pick[a], f[:, a], 1.0 - f[:, a]) for a in range(3)], axis=0)
        out += w[:, None] * flat[:, idx[0] + nx * (idx[1] + ny * idx[2])].T
    return out.reshape(-1, 3, 4)


def cascade_faces(grid: Grid, outer: Grid) -> list[tuple[int, int]]:
    """The faces (axis, side: -1 low, +1 high) of a cascade level that count for its weight: those
    the next coarser level `outer` reaches beyond by more than one of its own cells. A face where
    the level was cut by the bounds has the coarser level only a snapping margin beyond it (no
    surface lies there), and a point near it keeps the finer level."""
    faces = []
    for axis in range(3):
        if grid.origin[axis] - outer.origin[axis] > outer.cell_size * (1.0 + 1e-6):
            faces.append((axis, -1))
        if outer.upper[axis] - grid.upper[axis] > outer.cell_size * (1.0 + 1e-6):
            faces.append((axis, +1))
    return faces


def cascade_weight(grid: Grid, outer: Grid, points: np.ndarray) -> np.ndarray:
    """How much a cascade level counts at points (N, 3), in [0, 1], against the next coarser level
    `outer`: d = the distance to the nearest of the level's counting faces (cascade_faces), in its
    cells; 0 for d <= 1, 1 for d >= 2, linear between (1 with no counting face). Within a cell of
    such a face the level's interpolation clamps to its edge cells and misses what the coarser
    level sees beyond it, so the coarser level is read there; the ramp over the next cell hides the
    seam. The node group computes the same (writeback.py)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.full(len(p), np.inf)
    for axis, side in cascade_faces(grid, outer):
        face = grid.upper[axis] if side > 0 else grid.origin[axis]
        d = np.minimum(d, side * (face - p[:, axis]))
    return np.clip(d / grid.cell_size - 1.0, 0.0, 1.0)


def irradiance_cpu(volume: np.ndarray, grid: Grid, points, normals) -> np.ndarray:
    p, n = _check_points(points, normals)
    a = interpolate(volume, grid, p + 0.5 * grid.cell_size * n)
    band1 = a[:, :, 3] * n[:, None, 0] + a[:, :, 1] * n[:, None, 1] + a[:, :, 2] * n[:, None, 2]
    e = irradiance_scale(grid) * (sh.COSINE_LOBE_BAND0 * a[:, :, 0] - sh.COSINE_LOBE_BAND1 * band1)
    e[~np.any(n != 0.0, axis=1)] = 0.0
    return np.maximum(e, 0.0).astype(np.float32)


def irradiance_gpu(gpu, volume_buffer, grid: Grid, points, normals) -> np.ndarray:
    p, n = _check_points(points, normals)
    count = len(p)
    if count == 0:
        return np.zeros((0, 3), dtype=np.float32)
    ctx = gpu.ctx
    data = np.zeros((count, 8), dtype=np.float32)
    data[:, 0:3] = p
    data[:, 4:7] = n
    inputs = ctx.buffer(data.tobytes())
    result = ctx.buffer(reserve=4 * 4 * count)
    prog = gpu.compute("lookup.comp")
    prog["grid_dims"].value = grid.dims
    prog["grid_origin"].value = tuple(grid.origin)
    prog["cell_size"].value = grid.cell_size
    prog["point_count"].value = count
    prog["irradiance_scale"].value = irradiance_scale(grid)
    prog["lobe"].value = (sh.COSINE_LOBE_BAND0, sh.COSINE_LOBE_BAND1)
    volume_buffer.bind_to_storage_buffer(0)
    inputs.bind_to_storage_buffer(1)
    result.bind_to_storage_buffer(2)
    groups = -(-count // 64)
    # Dispatch in slices: work-group counts per dimension are limited to 65535.
    for first in range(0, groups, 65535):
        prog["first_group"].value = first
        prog.run(min(65535, groups - first))
    out = np.frombuffer(result.read(), dtype=np.float32).reshape(count, 4)[:, :3].copy()
    inputs.release()
    result.release()
    return out
