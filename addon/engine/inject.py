"""Stage 2: injection. Every RSM texel is a virtual point light (VPL) whose radiant intensity is
    I(w) = Phi / pi * max(0, n.w)     (W/sr; it integrates to Phi over the sphere)
projected to SH band 0+1 (sh.cosine_lobe_sh) and summed into the cell that holds the VPL's position
moved half a cell along its normal (so a surface lights the cell in front of it, not itself).

Output: intensity_sh, float32 (3 colours, 4 coefficients, nz, ny, nx).

GPU choice: OpenGL 4.3 has no float atomics. Additive blending of points into a float32 atlas
works but rounds in float32 in primitive order: with ~1000 VPLs per cell the sums drift by ~1e-5 and
a mirrored scene (VPLs added in mirrored order) no longer gives a mirrored volume. A gather needs a
sort. We use integer atomics on 64-bit fixed point (gl.FixedPointSum, shaders/fixed_point.glsl):
exact, order-independent sums, with an error bound of half a quantum per VPL (stated there) that is
far below float32 rounding. VPLs that land outside the grid go to one extra slot per coefficient so
that the flux they carry is reported, not silently dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import sh
from .gl import FixedPointSum
from .grid import BOUNDARY_NUDGE, Grid, nudged_origin
from .rsm import Rsm


@dataclass
class Injection:
    intensity_sh: np.ndarray  # (3, 4, nz, ny, nx) float32
    flux_outside: np.ndarray  # (3,) watts of VPLs whose cell lies outside the grid


def vpl_cells(positions: np.ndarray, normals: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Flat cell index of each VPL and whether it lies inside the grid."""
    h = grid.cell_size
    p = positions.astype(np.float64) + 0.5 * h * normals.astype(np.float64)
    cell = np.floor((p - np.asarray(grid.origin)) / h + BOUNDARY_NUDGE)  # ties: grid.BOUNDARY_NUDGE
    dims = np.asarray(grid.dims)
    inside = np.all((cell >= 0) & (cell < dims), axis=1)
    c = cell[inside].astype(np.int64)
    flat = c[:, 0] + dims[0] * (c[:, 1] + dims[1] * c[:, 2])
    return flat, inside


def splat_vpls(positions: np.ndarray, normals: np.ndarray, flux: np.ndarray, grid: Grid) -> Injection:
    """Sum Lambertian VPLs, I(w) = flux / pi * max(0, n.w) with flux (N, 3) in watts and unit
    normals (N, 3), into the cell half a cell in front of each position (vpl_cells). The one copy
    of the injection rule: the first bounce's RSM texels and the later bounces' surface samples
    (bounce.py) go through it."""
    flux = np.asarray(flux, dtype=np.float64).reshape(-1, 3)
    flat, inside = vpl_cells(positions, normals, grid)
    lobe = sh.cosine_lobe_sh(normals[inside])  # (N, 4)
    weights = flux[inside] / math.pi  # (N, 3)
    n_cells = grid.cell_count
    out = np.empty((3, 4, n_cells), dtype=np.float32)
    for c in range(3):
        for k in range(4):
            out[c, k] = np.bincount(flat, weights=weights[:, c] * lobe[:, k], minlength=n_cells)
    nz, ny, nx = grid.shape_zyx
    return Injection(out.reshape(3, 4, nz, ny, nx), flux[~inside].sum(axis=0))


def rsm_vpls(rsms: list[Rsm]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The VPLs of every RSM (one per sun): each lit texel's (position, normal, flux), (N, 3) each."""
    lit = [r.covered & np.any(r.flux > 0.0, axis=-1) for r in rsms]
    pos = np.concatenate([r.position[m] for r, m in zip(rsms, lit)])
    nrm = np.concatenate([r.normal[m] for r, m in zip(rsms, lit)])
    flux = np.concatenate([r.flux[m] for r, m in zip(rsms, lit)])
    return pos, nrm, flux


def inject_cpu(rsms: list[Rsm], grid: Grid) -> Injection:
    """Every RSM (one per sun) adds to the same grid: each lit texel is a VPL of its flux."""
    return splat_vpls(*rsm_vpls(rsms), grid)


# --- GPU ------------------------------------------------------------------------------------------


def inject_gpu(gpu, rsms_gpu: list, grid: Grid):
    """Inject RSMs held on the GPU (every sun's adds up) into a planar float32 SSBO laid out as
    intensity_sh. Returns (buffer, flux_outside)."""
    cells = grid.cell_count
    # The largest coefficient of one VPL: its flux / pi times the larger lobe factor (band 1).
    bound = max((r.max_texel_flux for r in rsms_gpu), default=0.0) / math.pi * sh.COSINE_LOBE_BAND1
    vpls = sum(r.size * r.size for r in rsms_gpu)
    sums = FixedPointSum(gpu, coefficients=12, slots=cells + 1, bound=bound, contributions=vpls)
    prog = gpu.compute("inject.comp")
    prog["grid_origin"].value = nudged_origin(grid.origin, grid.cell_size)
    prog["cell_size"].value = grid.cell_size
    prog["grid_dims"].value = grid.dims
    prog["lobe"].value = (sh.COSINE_LOBE_BAND0 / math.pi, sh.COSINE_LOBE_BAND1 / math.pi)
    for unit, name in enumerate(("rsm_position", "rsm_normal", "rsm_flux")):
        prog[name].value = unit
    sums.bind(prog)
    for rsm_gpu in rsms_gpu:
        for unit, tex in enumerate((rsm_gpu.position, rsm_gpu.normal, rsm_gpu.flux)):
            tex.use(location=unit)
        prog["rsm_size"].value = rsm_gpu.size
        groups = -(-rsm_gpu.size // 8)
        prog.run(groups, groups)
    gpu.ctx.memory_barrier()
    out = sums.resolve(values_per_coefficient=cells)
    outside_slots = [(colour * 4) * (cells + 1) + cells for colour in range(3)]  # band 0 of each colour
    flux_outside = sums.read_slots(outside_slots) * sh.FLUX_PER_BAND0
    sums.release()
    return out, flux_outside


# --- memory ---------------------------------------------------------------------------------------


def memory_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict[str, int]:
    """Bytes per buffer injection allocates (memory.py sums the stages), with P = rsm_size^2 texels
    per sun and C cells."""
    P = int(settings.rsm_size) ** 2
    suns = len(scene.suns)
    C = grid.cell_count
    out: dict[str, int] = {}
    # inject_cpu: the lit VPLs' positions and normals (float32 3, twice), flux and weights
    # (float64 3, twice), the offset positions and cell indices (float64/int64 3, three arrays),
    # the lobe (float64 4) and the flat index: ~200 B per VPL; the bincount result (float64 per
    # cell). On the GPU: 64-bit fixed-point counters, 12 coefficients x (C + 1) slots (one term with
    # the geometry volume's: occlusion.memory_bytes).
    if backend == "gpu":
        out["fixed_point_counters"] = 8 * 12 * (C + 1)
        out["inject_temporaries"] = 0
    else:
        out["inject_temporaries"] = 200 * suns * P + 8 * C
    # The injected volume: float32 (3, 4, nz, ny, nx) = 48 B per cell.
    out["injected_volume"] = 48 * C
    return out
