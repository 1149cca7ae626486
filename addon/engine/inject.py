"""Stage 2: injection. Every RSM texel is a virtual point light (VPL) whose radiant intensity is
    I(w) = Phi / pi * max(0, n.w)     (W/sr; it integrates to Phi over the sphere)
projected to SH band 0+1 (sh.cosine_lobe_sh) and summed into the cell that holds the VPL's position
moved half a cell along its normal (so a surface lights the cell in front of it, not itself).

Output: intensity_sh, float32 (3 colours, 4 coefficients, nz, ny, nx).

GPU choice: OpenGL 4.3 has no float atomics, so the GPU splats the VPLs as points with additive
blending into a 2D atlas of z-slices (three RGBA32F targets: one SH vector per colour). Blending is
IEEE float32 addition and GL applies it in primitive order, so the sum is deterministic, needs no
quantisation (integer atomics would bound the error by the fixed-point step times the VPL count)
and no sort (a gather would need one). VPLs that land outside the grid are splatted into one
extra texel so that the flux they carry is reported, not silently dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import sh
from .grid import Grid
from .gl import dispatch_size
from .rsm import Rsm


@dataclass
class Injection:
    intensity_sh: np.ndarray  # (3, 4, nz, ny, nx) float32
    flux_outside: np.ndarray  # (3,) watts of VPLs whose cell lies outside the grid


def vpl_cells(positions: np.ndarray, normals: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index of each VPL and whether it lies inside the grid."""
    h = grid.cell_size
    p = positions.astype(np.float64) + 0.5 * h * normals.astype(np.float64)
    cell = np.floor((p - np.asarray(grid.origin)) / h)
    dims = np.asarray(grid.dims)
    inside = np.all((cell >= 0) & (cell < dims), axis=1)
    c = cell[inside].astype(np.int64)
    flat = c[:, 0] + dims[0] * (c[:, 1] + dims[1] * c[:, 2])
    return flat, inside


def inject_cpu(rsms: list[Rsm], grid: Grid) -> Injection:
    """Every RSM (one per sun) adds to the same grid."""
    lit = [r.covered & np.any(r.flux > 0.0, axis=-1) for r in rsms]
    pos = np.concatenate([r.position[m] for r, m in zip(rsms, lit)])
    nrm = np.concatenate([r.normal[m] for r, m in zip(rsms, lit)])
    flux = np.concatenate([r.flux[m] for r, m in zip(rsms, lit)]).astype(np.float64)
    flat, inside = vpl_cells(pos, nrm, grid)
    lobe = sh.cosine_lobe_sh(nrm[inside])  # (N, 4)
    weights = flux[inside] / math.pi  # (N, 3)
    n_cells = grid.cell_count
    out = np.empty((3, 4, n_cells), dtype=np.float32)
    for c in range(3):
        for k in range(4):
            out[c, k] = np.bincount(flat, weights=weights[:, c] * lobe[:, k], minlength=n_cells)
    nz, ny, nx = grid.shape_zyx
    return Injection(out.reshape(3, 4, nz, ny, nx), flux[~inside].sum(axis=0))


# --- GPU ------------------------------------------------------------------------------------------


def atlas_layout(grid: Grid) -> tuple[int, int, int]:
    """(columns, width, height) of the z-slice atlas; one extra row holds the outside texel."""
    nx, ny, nz = grid.dims
    cols = math.ceil(math.sqrt(nz))
    rows = math.ceil(nz / cols)
    return cols, nx * cols, ny * rows + 1


def inject_gpu(gpu, rsms_gpu: list, grid: Grid):
    """Splat RSMs (textures on the GPU; every sun's adds up) into a planar float32 SSBO laid out as
    intensity_sh. Returns (buffer, flux_outside)."""
    ctx, mgl = gpu.ctx, gpu.moderngl
    cols, width, height = atlas_layout(grid)
    targets = [ctx.texture((width, height), 4, dtype="f4") for _ in range(3)]
    fbo = ctx.framebuffer(color_attachments=targets)
    prog = gpu.program("inject.vert", "inject.frag")
    nx, ny, nz = grid.dims
    prog["grid_origin"].value = tuple(grid.origin)
    prog["cell_size"].value = grid.cell_size
    prog["grid_dims"].value = (nx, ny, nz)
    prog["atlas_columns"].value = cols
    prog["atlas_size"].value = (width, height)
    prog["lobe"].value = (sh.COSINE_LOBE_BAND0 / math.pi, sh.COSINE_LOBE_BAND1 / math.pi)
    for unit, name in enumerate(("rsm_position", "rsm_normal", "rsm_flux")):
        prog[name].value = unit
    vao = ctx.vertex_array(prog, [])
    fbo.use()
    fbo.viewport = (0, 0, width, height)
    fbo.clear(0.0, 0.0, 0.0, 0.0)
    ctx.enable(mgl.BLEND)
    ctx.blend_func = mgl.ONE, mgl.ONE
    ctx.blend_equation = mgl.FUNC_ADD
    for rsm_gpu in rsms_gpu:
        for unit, tex in enumerate((rsm_gpu.position, rsm_gpu.normal, rsm_gpu.flux)):
            tex.use(location=unit)
        prog["rsm_size"].value = rsm_gpu.size
        vao.render(mgl.POINTS, vertices=rsm_gpu.size * rsm_gpu.size)
    ctx.disable(mgl.BLEND)
    vao.release()

    out = ctx.buffer(reserve=12 * 4 * grid.cell_count)
    copy = gpu.compute("atlas_to_grid.comp")
    copy["grid_dims"].value = (nx, ny, nz)
    copy["atlas_columns"].value = cols
    for unit, tex in enumerate(targets):
        tex.use(location=unit)
        copy[f"atlas_{'rgb'[unit]}"].value = unit
    out.bind_to_storage_buffer(0)
    copy.run(*dispatch_size(grid.dims))
    outside = [
        np.frombuffer(fbo.read(viewport=(0, height - 1, 1, 1), components=4, attachment=i, dtype="f4"), np.float32)[0]
        for i in range(3)
    ]
    flux_outside = np.array(outside, dtype=np.float64) * sh.FLUX_PER_BAND0
    fbo.release()
    for t in targets:
        t.release()
    return out, flux_outside
