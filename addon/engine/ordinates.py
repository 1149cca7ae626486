"""Direction-preserving propagation (discrete ordinates), an alternative to propagate.py.

propagate.py re-projects band 0+1 SH every step, which diffuses light: a uniform directional field
loses ~63% of its directional part per step. Here the radiance is kept in D fixed directions per
cell and each direction is advected on its own by a first-order upwind step. Every constant below
is derived; none is tuned.

Directions. A cube map: n x n texels on each of the 6 faces, D = 6 n^2. w_d is the normalised
texel centre, dOmega_d the texel's exact solid angle: for the rectangle [x0, x1] x [y0, y1] of a
face at distance 1, Omega = A(x1, y1) - A(x0, y1) - A(x1, y0) + A(x0, y0) with A(x, y) = atan2(x y,
sqrt(x^2 + y^2 + 1)). The texels tile the sphere, so the dOmega_d sum to 4 pi, and the set is
symmetric under the grid's axis flips and permutations. n is even: then no texel centre lies on a
coordinate plane, every direction lies inside one octant, and the directions are stored octant by
octant (octant = [w_x > 0] + 2 [w_y > 0] + 4 [w_z > 0]), D / 8 in each. Seen as (2, 2, 2, D / 8),
the directions moving up (or down) an axis are one slice, so each upwind shift is a strided view.

State. L[d, colour, z, y, x], float32 radiance (W m^-2 sr^-1) travelling along w_d.

Step (Jacobi). Light along w enters a cube through its upwind faces; the cube's projected area
along w is h^2 ||w||_1 (||w||_1 = |w_x| + |w_y| + |w_z|), of which the face normal to axis a is
h^2 |w_a|. So the new radiance of cell c is the upwind neighbours' radiance in those proportions:
    L'_c = sum_a (|w_a| / ||w||_1) t_a L_{c - s_a e_a},   s_a = sign(w_a),
with 0 from outside the grid and t_a the transmittance of the face the two cells share (1 without
occlusion). The weights sum to 1: a uniform field is unchanged (away from the upwind boundary),
and per direction sum_cells L is conserved except what leaves the grid or is occluded.

Flux. Radiance L through a face of area h^2 with normal e_a carries L |w_a| h^2 dOmega; a step
moves each cell's light through its downwind faces once, so the flux of a state is
    F = h^2 sum_d ||w_d||_1 dOmega_d sum_cells L_d      (W, per colour).

Accumulation and sources. The bake's result J = sum_k L^k (source and every step) solves J = S +
step(J), i.e. sum_a |w_a| (J_c - J_{c - s_a e_a}) = ||w||_1 S_c: the upwind discretisation of
w . grad J = q on cells of side h when S = q h / ||w||_1, q the cell-averaged emission (W m^-3
sr^-1). Across an emitting sheet the radiance jumps by its radiance L_e, so a patch of area A with
normal n in a cell has q = L_e max(0, n.w) A / h^3, and a Lambertian VPL of flux Phi (L_e = Phi /
(pi A)) gives S_d = Phi max(0, n.w_d) / (pi h^2 ||w_d||_1). Check: an infinite emitting plane has J
uniform along it, so |w_z| J = ||w||_1 S: J = L_e in every upward direction, exactly. The flux of
that S is Phi sum_d max(0, n.w_d) dOmega_d / pi, the midpoint rule of the cosine's integral pi
(+8.9% at n = 2, +2.1% at n = 4, +0.9% at n = 6 for an axis normal); inject_vpls divides by the
discrete sum instead of pi so that each VPL's flux is exactly Phi. The radiance of the plane is then
L_e pi / sum_d max(0, w_z) dOmega_d, and the irradiance it gives (the same quadrature) pi L_e.

Transmittance. The list occlusion.face_transmittance returns (the classic step's input):
transmittance[axis] is (5, ...) over the interior faces normal to axis, one entry per target face
of propagate.FACES. Light of any ordinate crosses the shared face once and goes on in the
destination cell; we use entry SHARED_FACE = 0, FACES' 'far' face, evaluated for the direction
normal to the shared face (FACES.central_direction[d, 0] = the axis; its transmittance_index is 0
for both signs since blocking is even): the fraction of the shared face the geometry volume
leaves open. The other entries stand for oblique rays towards the destination's side faces of the
SH scheme; an ordinate's own direction would need the blocking SH at w_d itself.

Output. to_radiance_sh: incident radiance SH9 (sh.SH9_ORDER) over the direction light arrives
from, which is -w_d for light travelling along w_d: coefficient k = sum_d L_d Y_k(-w_d) dOmega_d,
the convention of volume.LightVolume.radiance_sh (read with lookup="offset").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import numpy as np

from . import inject, sh
from .gl import dispatch_size
from .grid import Grid
from .probes_gpu import _buffer, _empty_buffer
from .propagate import DIRECTIONS, LATERAL, converged, run_gpu_steps

# The classic tables' 'far' face (propagate.FACES): the transmittance of the face two cells share,
# evaluated straight through it (module docstring; tests/test_ordinates.py checks it against FACES).
SHARED_FACE = 0  # FACES order: far, +b, -b, +c, -c (propagate.FACES_PER_DIRECTION)
OCTANTS = 8


def _corner_solid_angle(x, y):
    """A(x, y): the solid angle of the rectangle [0, x] x [0, y] of a cube face at distance 1."""
    return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))


def texel_solid_angle(x0, x1, y0, y1):
    """Exact solid angle of the rectangle [x0, x1] x [y0, y1] of a cube face at distance 1."""
    A = _corner_solid_angle
    return A(x1, y1) - A(x0, y1) - A(x1, y0) + A(x0, y0)


@dataclass(frozen=True, eq=False)  # compared by identity: the fields are arrays
class Directions:
    """The ordinates of a cube map of `resolution`^2 texels per face, stored octant by octant.
    vectors (D, 3) unit w_d; solid_angle (D,) dOmega_d; l1_norm (D,) ||w_d||_1; axis_weight (D, 3)
    |w_a| / ||w||_1, the share of a cell's inflow through its face normal to axis a."""

    resolution: int
    vectors: np.ndarray
    solid_angle: np.ndarray
    l1_norm: np.ndarray
    axis_weight: np.ndarray

    @property
    def count(self) -> int:
        return len(self.vectors)

    @property
    def per_octant(self) -> int:
        return self.count // OCTANTS

    def flux_factor(self, cell_size: float) -> np.ndarray:
        """(D,) float64 h^2 ||w_d||_1 dOmega_d: a state's flux is sum_d factor_d sum_cells L_d."""
        return cell_size * cell_size * self.l1_norm * self.solid_angle


@lru_cache(maxsize=None)
def cube_directions(resolution: int) -> Directions:
    """The D = 6 n^2 directions of a cube map with n = `resolution` (even) texels along a face."""
    n = int(resolution)
    if n < 2 or n % 2:
        raise ValueError(f"the cube-map resolution must be even and at least 2 (no texel centre on a coordinate plane), got {resolution}")
    edges = np.linspace(-1.0, 1.0, n + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    lo_b, lo_c = np.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    hi_b, hi_c = np.meshgrid(edges[1:], edges[1:], indexing="ij")
    mid_b, mid_c = np.meshgrid(centres, centres, indexing="ij")
    omega = texel_solid_angle(lo_b, hi_b, lo_c, hi_c).ravel()
    points, angles = [], []
    for axis, sign in DIRECTIONS:
        b, c = LATERAL[axis]
        p = np.zeros((n * n, 3))
        p[:, axis] = sign
        p[:, b] = mid_b.ravel()
        p[:, c] = mid_c.ravel()
        points.append(p)
        angles.append(omega)
    vectors = np.concatenate(points)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    solid_angle = np.concatenate(angles)
    octant = (vectors > 0.0) @ np.array([1, 2, 4])
    order = np.argsort(octant, kind="stable")
    vectors, solid_angle = vectors[order], solid_angle[order]
    l1 = np.abs(vectors).sum(axis=1)
    weights = np.abs(vectors) / l1[:, None]
    for array in (vectors, solid_angle, l1, weights):
        array.setflags(write=False)
    return Directions(n, vectors, solid_angle, l1, weights)


def _octants(axis: int, positive: bool) -> tuple:
    """Index into a (2, 2, 2, D / 8, ...) view (octant bits z, y, x) selecting the directions
    that move up (positive) or down `axis`."""
    index = [slice(None)] * 3
    index[2 - axis] = int(positive)
    return tuple(index)


def _along(axis: int, s: slice) -> tuple:
    """Index applying slice `s` to grid `axis` of an array whose last three axes are (z, y, x)."""
    return (Ellipsis, s) + (slice(None),) * axis


def _upwind_slices(axis: int, positive: bool, n: int) -> tuple[slice, slice, slice]:
    """Along `axis` (n cells): the upstream cells that have a downstream neighbour, those
    neighbours, and the cells whose downstream neighbour lies outside the grid."""
    if positive:
        return slice(0, n - 1), slice(1, n), slice(n - 1, n)
    return slice(1, n), slice(0, n - 1), slice(0, 1)


def state_shape(grid: Grid, directions: Directions) -> tuple[int, ...]:
    return (directions.count, 3) + grid.shape_zyx


def total_flux(state: np.ndarray, grid: Grid, directions: Directions) -> np.ndarray:
    """Flux (W, per colour) of a state or accumulated volume (D, 3, nz, ny, nx), summed in float64."""
    sums = np.asarray(state).reshape(directions.count, 3, -1).sum(axis=2, dtype=np.float64)
    return directions.flux_factor(grid.cell_size) @ sums


def _check_inputs(state: np.ndarray, transmittance, grid: Grid, directions: Directions) -> None:
    if state.shape != state_shape(grid, directions):
        raise ValueError(f"the state must have shape {state_shape(grid, directions)}, got {state.shape}")
    if transmittance is None:
        return
    for axis in range(3):
        faces = list(grid.shape_zyx)
        faces[2 - axis] -= 1
        shape = np.shape(transmittance[axis])
        if len(shape) != 4 or tuple(shape[1:]) != tuple(faces):
            raise ValueError(f"transmittance[{axis}] must have shape (5, {', '.join(map(str, faces))}), got {shape}")


# --- CPU ------------------------------------------------------------------------------------------


def step_cpu(state: np.ndarray, transmittance: Optional[list], grid: Grid, directions: Directions):
    """One upwind step of every direction. transmittance: occlusion.face_transmittance's list
    (entry SHARED_FACE is used) or None. Returns (new state, occluded (3,), left_grid (3,)) with
    the fluxes in W, float64. Per axis two strided views (the directions moving up it and those
    moving down it), each a float32 multiply-add over every direction at once."""
    state = np.asarray(state, dtype=np.float32)
    m = directions.per_octant
    octant_shape = (2, 2, 2, m)
    view = state.reshape(octant_shape + state.shape[1:])
    new = np.zeros_like(state)
    new_view = new.reshape(view.shape)
    weights = directions.axis_weight.reshape(octant_shape + (3,))
    factor = directions.flux_factor(grid.cell_size).reshape(octant_shape)
    occluded = np.zeros(3)
    left = np.zeros(3)
    for axis in range(3):
        n = state.shape[-1 - axis]
        for positive in (True, False):
            octants = _octants(axis, positive)
            light = view[octants]  # (2, 2, m, 3, nz, ny, nx)
            weight = weights[octants + (slice(None), axis)]  # (2, 2, m)
            moved_flux = factor[octants] * weight  # W per unit radiance crossing a face normal to axis
            upstream, downstream, edge = _upwind_slices(axis, positive, n)
            leaving = light[_along(axis, edge)].sum(axis=(-3, -2, -1), dtype=np.float64)  # (2, 2, m, 3)
            left += np.tensordot(moved_flux, leaving, axes=3)
            if n < 2:
                continue
            moved = light[_along(axis, upstream)] * weight.astype(np.float32)[..., None, None, None, None]
            if transmittance is not None:
                t = np.asarray(transmittance[axis][SHARED_FACE], dtype=np.float32)
                # What the face removes, summed over directions first (float32, <= D / 2 terms),
                # then over cells in float64.
                moved_watts = np.tensordot(factor[octants].astype(np.float32), moved, axes=3)  # (3, ...)
                occluded += (moved_watts * (1.0 - t)).sum(axis=(1, 2, 3), dtype=np.float64)
                moved *= t
            new_view[octants][_along(axis, downstream)] += moved
    return new, occluded, left


@dataclass
class OrdinatesPropagation:
    """What propagate_cpu and OrdinatesGpu.read return (fields as propagate.Propagation's)."""

    accumulated: np.ndarray  # (D, 3, nz, ny, nx) float32 radiance: the source state + every step
    flux_injected: np.ndarray  # (3,) W in the source state
    final: np.ndarray  # (D, 3, nz, ny, nx) float32: the last step alone
    flux_occluded: np.ndarray  # (3,) W, summed over steps
    flux_left_grid: np.ndarray  # (3,) W, summed over steps
    iterations_run: int  # steps taken: the requested count, or fewer where converge_fraction stopped it
    step_flux: list[float]  # W per step taken, summed over colours (GPU: only when it measured them)


def propagate_cpu(source: np.ndarray, transmittance, grid: Grid, iterations: int, directions: Directions, progress=None, *,
                  converge_fraction: float = 0.0) -> OrdinatesPropagation:
    """At most `iterations` steps from the source state (D, 3, nz, ny, nx); fewer where
    propagate.converged says the rest would add less than `converge_fraction` of the accumulated
    flux (0: exactly `iterations`). Accumulates in float32, as the GPU does."""
    state = np.asarray(source, dtype=np.float32)
    _check_inputs(state, transmittance, grid, directions)
    accumulated = state.copy()
    occluded, left = np.zeros(3), np.zeros(3)
    flux_injected = total_flux(state, grid, directions)
    accumulated_flux = float(flux_injected.sum())
    step_flux: list[float] = []
    for k in range(iterations):
        state, occ, lft = step_cpu(state, transmittance, grid, directions)
        accumulated += state
        occluded += occ
        left += lft
        previous = step_flux[-1] if step_flux else None
        step_flux.append(float(total_flux(state, grid, directions).sum()))
        accumulated_flux += step_flux[-1]
        if progress is not None:
            progress(k + 1, iterations)
        if converged(previous, step_flux[-1], accumulated_flux, converge_fraction):
            break
    return OrdinatesPropagation(accumulated, flux_injected, state, occluded, left, len(step_flux), step_flux)


# --- injection and output ---------------------------------------------------------------------------

VPL_CHUNK = 1 << 15  # VPLs whose (N, D) lobes are held at once: 56 MB at D = 216


def inject_vpls(positions: np.ndarray, normals: np.ndarray, flux: np.ndarray, grid: Grid, directions: Directions):
    """The source state (D, 3, nz, ny, nx) float32 of Lambertian VPLs (positions, unit normals
    (N, 3), flux (N, 3) W), each in the cell inject.vpl_cells puts it in (half a cell in front of
    its surface): S_d = Phi max(0, n.w_d) / (h^2 ||w_d||_1 sum_d' max(0, n.w_d') dOmega_d'), whose
    flux (total_flux) is exactly Phi. Returns (source, flux_outside (3,) W of VPLs outside the
    grid). A VPL without a normal emits nothing."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    flux = np.asarray(flux, dtype=np.float64).reshape(-1, 3)
    flat, inside = inject.vpl_cells(positions, normals, grid)
    flux_outside = flux[~inside].sum(axis=0)
    normals, flux = normals[inside], flux[inside]
    h2 = grid.cell_size**2
    out = np.zeros((directions.count, 3, grid.cell_count))
    for start in range(0, len(flat), VPL_CHUNK):
        chunk = slice(start, start + VPL_CHUNK)
        order = np.argsort(flat[chunk], kind="stable")
        cells = flat[chunk][order]
        cosine = np.maximum(normals[chunk][order] @ directions.vectors.T, 0.0)  # (N, D)
        discrete_pi = cosine @ directions.solid_angle
        scale = np.divide(1.0, h2 * discrete_pi, out=np.zeros_like(discrete_pi), where=discrete_pi > 0.0)
        lobe = cosine * scale[:, None] / directions.l1_norm
        # Sum the chunk's VPLs cell by cell: runs of equal cells after the sort.
        starts = np.flatnonzero(np.r_[True, cells[1:] != cells[:-1]])
        for colour in range(3):
            sums = np.add.reduceat(lobe * flux[chunk][order, colour, None], starts, axis=0)  # (cells in chunk, D)
            out[:, colour, cells[starts]] += sums.T
    source = out.astype(np.float32).reshape(state_shape(grid, directions))
    return source, flux_outside


def to_radiance_sh(accumulated: np.ndarray, directions: Directions) -> np.ndarray:
    """Incident radiance SH9 (3, 9, nz, ny, nx) float32 of an accumulated state: coefficient k =
    sum_d L_d Y_k(-w_d) dOmega_d (light travelling along w_d arrives from -w_d), for
    LightVolume(grid, radiance_sh, lookup="offset")."""
    basis = (sh.eval_band2(-directions.vectors) * directions.solid_angle[:, None]).astype(np.float32)  # (D, 9)
    a = np.asarray(accumulated, dtype=np.float32)
    return np.ascontiguousarray(np.tensordot(basis, a, axes=([0], [0])).transpose(1, 0, 2, 3, 4))


# --- GPU ------------------------------------------------------------------------------------------


class OrdinatesGpu:
    """The same step on the GPU (shaders/ordinates_step.comp): two ping-pong state buffers and an
    accumulated one, laid out as the numpy state ((d * 3 + colour) * cells + cell), one dispatch
    per step. A work group is 4^3 cells (gl.LOCAL_SIZE) of one octant and loops over that
    octant's D / 8 directions, so its upwind neighbours and faces are the same for every
    direction it handles. Buffers (binding points): 0 state read, 1 state written, 2 accumulated,
    3 report, 4 direction table, 5-7 transmittance of the x, y, z faces.
    The report holds per work group and colour, in three sections of 3 * groups floats: the
    occluded and the left-grid flux summed over the steps so far, and the flux of the state
    written last (for converge_fraction; only that section is read back). One invocation per group
    sums the group's values in a fixed order: deterministic, no atomics."""

    REPORT_SECTIONS = 3  # occluded, left grid, flux of the last state

    def __init__(self, gpu, grid: Grid, source: np.ndarray, transmittance, directions: Directions):
        """source: the source state (D, 3, nz, ny, nx). transmittance: None, the classic list of
        numpy arrays (only entry SHARED_FACE is uploaded), or the buffers occlusion's
        face_transmittance_gpu returns (entry SHARED_FACE = 0 comes first in each)."""
        source = np.ascontiguousarray(source, dtype=np.float32)
        arrays = transmittance is not None and isinstance(transmittance[0], np.ndarray)
        _check_inputs(source, transmittance if arrays else None, grid, directions)
        self.gpu, self.grid, self.directions = gpu, grid, directions
        ctx = gpu.ctx
        self.flux_injected = total_flux(source, grid, directions)
        self.state = _buffer(gpu, source, "ordinates state")
        self.spare = _empty_buffer(gpu, source.nbytes, "ordinates state")
        self.accumulated = _buffer(gpu, source, "ordinates accumulated volume")
        table = np.empty((directions.count, 4), dtype=np.float32)
        table[:, :3] = np.sign(directions.vectors) * directions.axis_weight  # signed: the sign is the upwind side
        table[:, 3] = directions.flux_factor(grid.cell_size)
        self.table = _buffer(gpu, table, "ordinates direction table")
        cell_groups = dispatch_size(grid.dims)
        self.groups = (cell_groups[0], cell_groups[1], cell_groups[2] * OCTANTS)
        self.group_count = int(np.prod(self.groups))
        self.report = _empty_buffer(gpu, 4 * self.REPORT_SECTIONS * 3 * self.group_count, "ordinates report")
        self.report.clear()
        self.owned = [self.state, self.spare, self.accumulated, self.table, self.report]
        self.occlusion = transmittance is not None
        if not self.occlusion:
            self.transmittance = [self.table] * 3  # bound in place of the transmittance, never read
        elif arrays:
            self.transmittance = [_buffer(gpu, np.asarray(t[SHARED_FACE], dtype=np.float32), "transmittance") for t in transmittance]
            self.owned += self.transmittance
        else:
            self.transmittance = list(transmittance)
        self.prog = gpu.compute("ordinates_step.comp")
        self.prog["grid_dims"].value = grid.dims
        self.prog["directions_per_octant"].value = directions.per_octant
        self.prog["z_groups"].value = cell_groups[2]
        self.prog["use_occlusion"].value = int(self.occlusion)
        self.iterations_run = 0
        self.step_flux: list[float] = []
        ctx.finish()

    def _report_section(self, section: int) -> np.ndarray:
        """(3,) float64: a report section summed over the work groups."""
        size = 4 * 3 * self.group_count
        values = np.frombuffer(self.report.read(size=size, offset=section * size), dtype=np.float32)
        return values.reshape(3, -1).sum(axis=1, dtype=np.float64)

    def run(self, iterations: int, progress=None, converge_fraction: float = 0.0) -> None:
        """At most `iterations` more steps. With converge_fraction > 0 each step's flux is read
        back (the work groups' sums: 3 floats per group; the read waits for the step) and
        propagate.converged decides, as on the CPU."""
        measure = converge_fraction > 0.0
        previous = None
        if measure and len(self.step_flux) == self.iterations_run:  # every step so far was measured
            accumulated_flux = float(self.flux_injected.sum()) + sum(self.step_flux)
            previous = self.step_flux[-1] if self.step_flux else None
        elif measure:  # an earlier run() did not measure: the accumulated volume's flux, read once
            accumulated = np.frombuffer(self.accumulated.read(), dtype=np.float32)
            accumulated_flux = float(total_flux(accumulated, self.grid, self.directions).sum())
        self.accumulated.bind_to_storage_buffer(2)
        self.report.bind_to_storage_buffer(3)
        self.table.bind_to_storage_buffer(4)
        for axis, buf in enumerate(self.transmittance):
            buf.bind_to_storage_buffer(5 + axis)
        def step() -> None:
            self.state.bind_to_storage_buffer(0)
            self.spare.bind_to_storage_buffer(1)
            self.prog.run(*self.groups)
            self.gpu.ctx.memory_barrier()
            self.state, self.spare = self.spare, self.state

        def measured() -> float:
            return float(self._report_section(2).sum())

        run_gpu_steps(self, step, measured if measure else None, iterations, progress, converge_fraction, previous,
                      accumulated_flux if measure else 0.0)

    def read(self) -> OrdinatesPropagation:
        shape = state_shape(self.grid, self.directions)
        final = np.frombuffer(self.state.read(), dtype=np.float32).reshape(shape).copy()
        accumulated = np.frombuffer(self.accumulated.read(), dtype=np.float32).reshape(shape).copy()
        return OrdinatesPropagation(accumulated, self.flux_injected.copy(), final, self._report_section(0), self._report_section(1),
                                    self.iterations_run, list(self.step_flux))

    def release(self) -> None:
        for buf in self.owned:
            buf.release()
        self.owned = []


# --- memory ---------------------------------------------------------------------------------------


def memory_bytes(grid: Grid, directions_count: int, backend: str = "cpu", occlusion: bool = True) -> dict[str, int]:
    """Bytes per buffer the ordinates propagation allocates, with C cells and D directions (one
    state is float32 D x 3 x C, 12 D B per cell), for a planner's memory budget. 'source' is the
    caller's source state (on the GPU it is copied into the first state buffer); 'transmittance' the
    classic list as the caller holds it (5 float32 per interior face) or, on the GPU, the uploaded
    SHARED_FACE entries (1 float32 per interior face)."""
    C = grid.cell_count
    interior_faces = sum(C // n * (n - 1) for n in grid.dims)
    state = 12 * int(directions_count) * C
    out = {"state": state, "next_state": state, "accumulated": state, "source": state}
    # inject_vpls (numpy on both backends): the float64 sums (twice a state) and a chunk's lobes,
    # cosines and weighted lobes (float64 (VPL_CHUNK, D) each).
    out["inject_temporaries"] = 2 * state + 3 * 8 * VPL_CHUNK * int(directions_count)
    if backend == "cpu":
        out["transmittance"] = 5 * 4 * interior_faces if occlusion else 0
        # step_cpu: the upstream light times its weights for one axis and sign (half a state),
        # and its flux summed over directions (3 float32 per cell) with occlusion.
        out["step_temporaries"] = state // 2 + (12 * C if occlusion else 0)
    else:
        out["transmittance"] = 4 * interior_faces if occlusion else 0
        groups = int(np.prod(dispatch_size(grid.dims))) * OCTANTS
        # The per-work-group report and the direction table (a vec4 per direction).
        out["report"] = 4 * OrdinatesGpu.REPORT_SECTIONS * 3 * groups + 16 * int(directions_count)
        # read(): the final and accumulated states copied to the host.
        out["readback"] = 2 * state
    return out
