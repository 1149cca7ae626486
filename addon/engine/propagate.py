"""Stage 4: propagation (Kaplanyan 2009, 6 neighbours x 5 faces), made flux-conserving.

Each step every cell gathers from its 6 face neighbours. Seen from a source cell's centre, the face
it shares with the destination subtends 2 pi / 3 sr; rays through it leave the destination cell
through its far face (0.4006696846 sr) or one of its 4 side faces (0.4234313545 sr each). The flux
through face f is re-emitted from the destination's centre as a cosine lobe along f's normal.

What we do differently from the classic scheme, and why:
- Face flux is the exact integral of the source's SH intensity over the face's solid angle,
  Phi_f = sum_k a_k B_fk with B_fk = integral over face f of Y_k (closed form below), not the SH
  value at the face centre times the solid angle. The 30 faces tile the sphere, so the sum of B_f
  over them is (2 sqrt(pi), 0, 0, 0): the face fluxes add up to the cell's flux exactly.
- Band 0+1 SH goes negative behind a lobe (a fresh cosine lobe is Phi/pi (1/4 + 1/2 cos), < 0 past
  120 degrees). Negative face fluxes are clamped to zero, which alone would *add* flux (the classic
  scheme's first-step gain); the remaining face fluxes of that cell are then scaled so that they
  again add up to the cell's flux. The scale is <= 1 and is the only normalisation: no fudge factor.
  The amount moved this way is reported as `flux_redistributed`.
- Re-emission. Kaplanyan re-emits the flux through a face as a cosine lobe along the face's normal
  (REEMISSION 'cosine'). That turns light that crossed a side face while travelling mostly forward
  into light travelling sideways, and half of that turns back at the next step: the scheme's strong
  diffusion. 'beam' re-emits it as light spread evenly over the directions of the face's solid
  angle, I(w) = Phi_f / Omega_f on Omega_f, whose SH is Phi_f B_f / Omega_f: on the analytic floor
  (tests/test_analytic_floor.py) that halves the fall-off with height. By default ('directional')
  we re-emit what actually crossed: the source's intensity restricted to the face's solid angle,
  projected to band 0+1, i.e. the SH product sum_j a_j T_f[j, k] with T_f[j, k] = integral over
  face f of Y_j Y_k (FaceTables.product). Beam forgets how the light was spread inside the face's
  cone: light from a floor that crossed a lateral face travelling upwards comes out half upward,
  half downward, and the downward half lights the floor itself (near-field self-illumination).
  Directional keeps the tilt. Each lobe carries exactly the face's flux: band 0 of the beam lobe
  is Phi_f Y00, and row 0 of T_f is Y00 B_f, so band 0 of the directional lobe is Y00 (a . B_f).
- Occlusion multiplies each face flux by the transmittance of the shared face (occlusion.py); what
  it removes is reported as `flux_occluded`. Flux whose destination lies outside the grid leaves
  and is reported as `flux_left_grid`. Nothing else changes the total.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from . import settings, sh
from .gl import dispatch_size
from .grid import Grid

# Directions in a fixed order, and for each axis its two lateral axes (increasing order).
DIRECTIONS = [(0, +1), (0, -1), (1, +1), (1, -1), (2, +1), (2, -1)]  # (axis, sign): +x -x +y -y +z -z
LATERAL = {0: (1, 2), 1: (0, 2), 2: (0, 1)}
FACES_PER_DIRECTION = 5  # far, +b, -b, +c, -c (b, c = the lateral axes)


def polygon_solid_angle(vertices: np.ndarray) -> float:
    """Solid angle of a planar convex polygon seen from the origin (fan of Van Oosterom-Strackee
    triangles: tan(Omega/2) = |a.(b x c)| / (abc + (a.b)c + (a.c)b + (b.c)a))."""
    total = 0.0
    a = vertices[0]
    for b, c in zip(vertices[1:-1], vertices[2:]):
        la, lb, lc = np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(c)
        num = abs(float(np.dot(a, np.cross(b, c))))
        den = la * lb * lc + np.dot(a, b) * lc + np.dot(a, c) * lb + np.dot(b, c) * la
        total += 2.0 * math.atan2(num, den)
    return total


def polygon_direction_integral(vertices: np.ndarray) -> np.ndarray:
    """integral of w over the polygon's solid angle (Arvo 1995, by Stokes' theorem):
    (1/2) sum over edges of theta_e * unit(v_i x v_i+1), theta_e the edge's angle at the origin;
    the sign is fixed so that the result points towards the polygon."""
    total = np.zeros(3)
    n = len(vertices)
    for i in range(n):
        a, b = vertices[i], vertices[(i + 1) % n]
        cross = np.cross(a, b)
        theta = math.atan2(np.linalg.norm(cross), float(np.dot(a, b)))
        total += 0.5 * theta * cross / np.linalg.norm(cross)
    if np.dot(total, vertices.mean(axis=0)) < 0.0:
        total = -total
    return total


def _unit(axis: int, sign: float = 1.0) -> np.ndarray:
    v = np.zeros(3)
    v[axis] = sign
    return v


def _square(centre, a, b) -> np.ndarray:
    """Vertices of the unit square centred at `centre` spanned by unit vectors a and b, in order."""
    return np.array([centre - 0.5 * a - 0.5 * b, centre + 0.5 * a - 0.5 * b, centre + 0.5 * a + 0.5 * b, centre - 0.5 * a + 0.5 * b])


@dataclass(frozen=True)
class FaceTables:
    """For direction d (DIRECTIONS order) and face f (far, +b, -b, +c, -c):
    basis_integral[d, f]: integral of [Y00, Y1-1, Y10, Y11] over the face's solid angle (4,)
    reemission[mode][d, f]: SH of the re-emitted light per watt (4,): 'cosine', cosine_lobe_sh(normal)
    / pi; 'beam', basis_integral / solid_angle
    product[d, f]: T_f[j, k] = integral over the face of Y_j Y_k (4, 4), for 'directional': the
    band 0+1 projection of (intensity a restricted to the face) is a @ T_f
    solid_angle[d, f], normal[d, f], central_direction[d, f] (source centre to face centre)
    transmittance_index[d, f]: which of the shared face's 5 transmittances applies (occlusion.py
    evaluates them for the positive direction; blocking is even, so for a negative direction the
    +side and -side entries swap)."""

    basis_integral: np.ndarray  # (6, 5, 4)
    reemission: dict  # mode -> (6, 5, 4) ('beam', 'cosine')
    product: np.ndarray  # (6, 5, 4, 4)
    solid_angle: np.ndarray  # (6, 5)
    normal: np.ndarray  # (6, 5, 3)
    central_direction: np.ndarray  # (6, 5, 3)
    transmittance_index: np.ndarray  # (6, 5) int


# Gauss-Legendre nodes per side of a face for its second moment (below). The integrand is analytic
# on the face (the source centre is at least half a cell from the face's plane), so the rule
# converges exponentially: 48 nodes reproduce the closed-form solid angle to ~1e-15
# (tests/test_sh_constants.py checks trace(M) = Omega and the sum over the 30 faces).
SECOND_MOMENT_NODES = 48


def face_second_moment(vertices: np.ndarray) -> np.ndarray:
    """M = integral of w w^T over the solid angle of the parallelogram vertices[0..3] (3, 3).
    With p(u, v) = v0 + u (v1 - v0) + v (v3 - v0), u, v in [0, 1], the solid angle element is
    dOmega = |n . p| / |p|^3 |e1 x e2| du dv; w = p / |p|."""
    nodes, weights = np.polynomial.legendre.leggauss(SECOND_MOMENT_NODES)
    t, wt = 0.5 * (nodes + 1.0), 0.5 * weights
    e1, e2 = vertices[1] - vertices[0], vertices[3] - vertices[0]
    area_normal = np.cross(e1, e2)
    p = vertices[0] + t[:, None, None] * e1 + t[None, :, None] * e2  # (m, m, 3)
    r = np.linalg.norm(p, axis=-1)
    d_omega = np.abs(p @ area_normal) / r**3 * np.outer(wt, wt)
    w = p / r[..., None]
    moment = np.einsum("uv,uvi,uvj->ij", d_omega, w, w)
    return 0.5 * (moment + moment.T)  # exactly symmetric (the GPU reads it either way round)


def face_product_table(basis_integral: np.ndarray, second_moment: np.ndarray) -> np.ndarray:
    """T[j, k] = integral of Y_j Y_k over the face for [Y00, Y1-1, Y10, Y11] = [Y00, Y1 y, Y1 z, Y1 x]:
    row and column 0 are Y00 times the face's basis integral (Y00 is a constant), the band-1 block
    is Y1^2 M in SH order."""
    order = [1, 2, 0]  # SH order y, z, x
    T = np.empty((4, 4))
    T[0, :] = T[:, 0] = sh.Y00 * basis_integral
    T[1:, 1:] = sh.Y1 * sh.Y1 * second_moment[np.ix_(order, order)]
    return T


def _build_face_tables() -> FaceTables:
    basis = np.zeros((6, 5, 4))
    product = np.zeros((6, 5, 4, 4))
    reemit = np.zeros((6, 5, 4))
    omega = np.zeros((6, 5))
    normals = np.zeros((6, 5, 3))
    central = np.zeros((6, 5, 3))
    t_index = np.zeros((6, 5), dtype=np.int64)
    for d, (axis, sign) in enumerate(DIRECTIONS):
        D = _unit(axis, sign)
        b_axis, c_axis = LATERAL[axis]
        faces = [(D, _square(1.5 * D, _unit(b_axis), _unit(c_axis)), D)]
        for lat, other in ((b_axis, c_axis), (c_axis, b_axis)):
            for s in (+1.0, -1.0):
                n = _unit(lat, s)
                faces.append((n, _square(D + 0.5 * n, D, _unit(other)), D + 0.5 * n))
        for f, (n, verts, centre) in enumerate(faces):
            omega[d, f] = polygon_solid_angle(verts)
            vec = polygon_direction_integral(verts)
            basis[d, f] = [sh.Y00 * omega[d, f], sh.Y1 * vec[1], sh.Y1 * vec[2], sh.Y1 * vec[0]]
            product[d, f] = face_product_table(basis[d, f], face_second_moment(verts))
            reemit[d, f] = sh.cosine_lobe_sh(n) / math.pi
            normals[d, f] = n
            central[d, f] = centre / np.linalg.norm(centre)
            t_index[d, f] = f if (sign > 0 or f == 0) else (f + 1 if f % 2 == 1 else f - 1)
    beam = basis / omega[..., None]
    return FaceTables(basis, {"beam": beam, "cosine": reemit}, product, omega, normals, central, t_index)


FACES = _build_face_tables()
REEMISSION_MODES = settings.REEMISSION_MODES


def total_flux(intensity_sh: np.ndarray) -> np.ndarray:
    """Flux (W, per colour) of an intensity SH grid (3, 4, ...): band 0 times 2 sqrt(pi)."""
    return intensity_sh[:, 0].reshape(3, -1).astype(np.float64).sum(axis=1) * sh.FLUX_PER_BAND0


@dataclass
class Propagation:
    accumulated: np.ndarray  # (3, 4, nz, ny, nx) float32: injected + every step
    flux_injected: np.ndarray  # (3,) W in the injected state
    final: np.ndarray  # (3, 4, nz, ny, nx) float32: the last step alone
    flux_occluded: np.ndarray  # (3,) W, summed over steps
    flux_left_grid: np.ndarray  # (3,) W, summed over steps
    flux_redistributed: np.ndarray  # (3,) W moved by the negative-lobe clamp, summed over steps
    iterations_run: int  # steps taken: the requested count, or fewer where converge_fraction stopped it
    step_flux: list[float]  # W per step taken, summed over colours (GPU: only when it measured them)


def converged(previous_flux: Optional[float], flux: float, accumulated_flux: float, fraction: float) -> bool:
    """Whether propagation can stop after a step whose state carries `flux` (W, summed over
    colours), the step before it `previous_flux` (None for the first step), with `accumulated_flux`
    the flux of the accumulated volume so far (injected + every step, this one included).

    The accumulated volume's flux is the sum of the steps' fluxes, so stopping after step k leaves
    out F_k+1 + F_k+2 + ... The decay is measured, not assumed: r = F_k / F_k-1 from the last two
    steps. If it stays geometric, what is still to come is F_k (r + r^2 + ...) = F_k r / (1 - r);
    stop when that is below `fraction` of the flux accumulated so far (the accumulated flux is then
    within `fraction` of its limit). r >= 1 means the light has not started to decay (in free space
    a step conserves flux until light reaches the boundary): no estimate, go on. A step with no
    flux left has only zero steps after it. fraction 0 never stops: exactly the requested steps."""
    if fraction <= 0.0:
        return False
    if flux == 0.0:
        return True
    if previous_flux is None or flux >= previous_flux:
        return False
    r = flux / previous_flux
    return flux * r / (1.0 - r) < fraction * accumulated_flux


# --- CPU ------------------------------------------------------------------------------------------

_ARRAY_AXIS = {0: 4, 1: 3, 2: 2}  # grid axis -> axis of a (3, k, nz, ny, nx) array


def _slices(axis: int, sign: int, n: int, ndim: int = 5) -> tuple[tuple, tuple, tuple]:
    """Index tuples (sources that have a destination, their destinations, sources on the
    boundary whose destination is outside) for a shift along `axis` by `sign`."""
    ax = _ARRAY_AXIS[axis]

    def along(s):
        idx = [slice(None)] * ndim
        idx[ax] = s
        return tuple(idx)

    if sign > 0:
        return along(slice(0, n - 1)), along(slice(1, n)), along(slice(n - 1, n))
    return along(slice(1, n)), along(slice(0, n - 1)), along(slice(0, 1))


# The numpy step works on the float32 state with float32 copies of the face tables and float32
# temporaries, summing into float64: the products round as the GPU's do (2^-24 relative), and
# numpy moves half the bytes. A directional face lobe (tensordot + bound) costs 2.3 ms in float32
# against 12.5 ms in float64 on a 32x32x24 state (ad-hoc timing, this machine).
_BASIS_32 = FACES.basis_integral.astype(np.float32)
_PRODUCT_32 = FACES.product.astype(np.float32)
_LOBES_32 = {mode: lobes.astype(np.float32) for mode, lobes in FACES.reemission.items()}


def outflow_normalisation(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell and colour, the scale that makes the clamped face fluxes add up to the cell's
    flux, and the flux the clamp would have added (3, nz, ny, nx) each, float64."""
    state = np.asarray(state, dtype=np.float32)
    positive = np.zeros((3,) + state.shape[2:])
    for d in range(6):
        positive += np.maximum(_face_values(_BASIS_32[d], state), 0.0).sum(axis=1, dtype=np.float64)
    flux = state[:, 0].astype(np.float64) * sh.FLUX_PER_BAND0
    scale = np.divide(flux, positive, out=np.zeros_like(flux), where=positive > 0.0)
    return scale, positive - flux


def face_fluxes(state, scale, direction: int) -> np.ndarray:
    """Clamped, normalised flux through the 5 faces of `direction` for every source cell
    (3, 5, nz, ny, nx) float32, before occlusion."""
    phi = _face_values(_BASIS_32[direction], np.asarray(state, dtype=np.float32))
    return np.maximum(phi, 0.0) * scale.astype(np.float32, copy=False)[:, None]


def _face_values(rows: np.ndarray, state: np.ndarray) -> np.ndarray:
    """rows (m, 4) applied to every cell's SH: (3, m, nz, ny, nx), one matrix product per colour
    over the contiguous cells (no transposed copies)."""
    return np.matmul(rows, state.reshape(3, 4, -1)).reshape((3, len(rows)) + state.shape[2:])


# A non-negative intensity's band 1 is at most sqrt(3) times its band 0 (|integral of I w| <= the
# integral of I, and Y1 / Y00 = sqrt(3)): a single ray. a @ T_f can exceed it where a face's flux
# is small but the source lobe is negative over part of the face; the excess is cut (band 1 scaled
# back, band 0 and with it the flux untouched), which also keeps the lobe continuous as the face
# flux goes to 0 and is clamped away.
MAX_DIRECTIONALITY = math.sqrt(3.0)


def bound_directionality(lobe: np.ndarray) -> np.ndarray:
    """lobe (3, 4, ...): band 1 scaled down to at most MAX_DIRECTIONALITY x band 0 (>= 0)."""
    band0 = np.maximum(lobe[:, 0], 0.0)
    length = np.sqrt(np.sum(lobe[:, 1:] ** 2, axis=1))
    limit = MAX_DIRECTIONALITY * band0
    factor = np.divide(limit, length, out=np.ones_like(length), where=length > limit)
    out = lobe.copy()
    out[:, 0] = band0
    out[:, 1:] *= factor[:, None]
    return out


def step_cpu(state: np.ndarray, transmittance: Optional[list[np.ndarray]], reemission: str = settings.DEFAULT_REEMISSION):
    """One propagation step. transmittance[axis] has shape (5, nz, ny, nx) with the grid axis
    shortened by one (interior faces), or None without occlusion.
    Returns (new_state, occluded (3,), left_grid (3,), redistributed (3,))."""
    state = np.asarray(state, dtype=np.float32)
    nz, ny, nx = state.shape[2:]
    n_along = {0: nx, 1: ny, 2: nz}
    new = np.zeros(state.shape, dtype=np.float32)  # 30 float32 contributions per cell, as on the GPU
    occluded = np.zeros(3)
    left = np.zeros(3)
    scale, redistributed = outflow_normalisation(state)
    scale_32 = scale.astype(np.float32)
    for d, (axis, sign) in enumerate(DIRECTIONS):
        phi = face_fluxes(state, scale_32, d)  # (3, 5, nz, ny, nx)
        src, dst, edge = _slices(axis, sign, n_along[axis])
        left += phi[edge].sum(axis=(1, 2, 3, 4), dtype=np.float64)
        through = phi[src]
        # Face f's weight for directional re-emission: what the clamp, the normalisation and the
        # occlusion apply to its flux (the outflow scale where the flux is positive, else 0, times
        # the transmittance).
        weight = (through > 0.0) * scale_32[src[:1] + src[2:]][:, None]  # (3, 5, ...)
        if transmittance is not None:
            t = np.asarray(transmittance[axis][FACES.transmittance_index[d]], dtype=np.float32)  # (5, ...)
            occluded += (through * (1.0 - t)).sum(axis=(1, 2, 3, 4), dtype=np.float64)
            through = through * t
            weight = weight * t
        if reemission == "directional":
            # Face f re-emits (a @ T_f), its band 1 bounded, times its weight.
            for f in range(FACES_PER_DIRECTION):
                # T_f is symmetric: a @ T_f = T_f a, every cell at once, then the sources' part.
                lobe = _face_values(_PRODUCT_32[d, f], state)[src]
                new[dst] += weight[:, f][:, None] * bound_directionality(lobe)
        else:
            new[dst] += np.tensordot(through, _LOBES_32[reemission][d], axes=([1], [0])).transpose(0, 4, 1, 2, 3)
    return new, occluded, left, redistributed.sum(axis=(1, 2, 3))


def propagate_cpu(
    injected: np.ndarray,
    transmittance,
    iterations: int,
    reemission: str = settings.DEFAULT_REEMISSION,
    progress=None,
    *,
    converge_fraction: float = 0.0,
) -> Propagation:
    """At most `iterations` steps; fewer where `converged` says the rest would add less than
    `converge_fraction` of the accumulated flux (0: exactly `iterations`)."""
    state = injected.astype(np.float32)
    accumulated = state.astype(np.float64)
    occluded = np.zeros(3)
    left = np.zeros(3)
    redistributed = np.zeros(3)
    flux_injected = total_flux(injected)
    accumulated_flux = float(flux_injected.sum())
    step_flux: list[float] = []
    for k in range(iterations):
        state, occ, lft, red = step_cpu(state, transmittance, reemission)
        accumulated += state
        occluded += occ
        left += lft
        redistributed += red
        previous = step_flux[-1] if step_flux else None
        step_flux.append(float(total_flux(state).sum()))
        accumulated_flux += step_flux[-1]
        if progress is not None:
            progress(k + 1, iterations)
        if converged(previous, step_flux[-1], accumulated_flux, converge_fraction):
            break
    return Propagation(accumulated.astype(np.float32), flux_injected, state, occluded, left, redistributed, len(step_flux), step_flux)


# --- GPU ------------------------------------------------------------------------------------------


def _face_uniforms(prog, reemission: str) -> None:
    prog["basis_integral"].write(FACES.basis_integral.astype(np.float32).tobytes())
    if "directional" in prog:
        prog["directional"].value = int(reemission == "directional")
    if "reemission" in prog:
        lobes = FACES.reemission.get(reemission, FACES.reemission["beam"])  # unused when directional
        prog["reemission"].write(lobes.astype(np.float32).tobytes())
    if "face_product" in prog:
        # T_f is symmetric, so GLSL's column-major mat4 reads it the same either way.
        prog["face_product"].write(FACES.product.astype(np.float32).tobytes())
    if "transmittance_index" in prog:
        prog["transmittance_index"].write(FACES.transmittance_index.astype(np.int32).tobytes())


# Variants of the step kernel (propagate.comp), the same maths: 'buffer' reads each source cell
# from the storage buffer for each of its (up to 6) destinations; 'tiled' loads a work group's
# cells and their face neighbours into shared memory once. Which is faster depends on the device's
# caches: the benchmark times every variant (python -m tools.bench.kernels).
# A '-half' kernel keeps the states between steps as 16-bit floats (the accumulated volume and
# the injected state stay float32): half the bytes of the state's read and write per step, at a
# relative rounding of 2^-11 per value and step (tests/test_propagation.py bounds the difference).
GPU_KERNELS = {
    "buffer": (),
    "tiled": ("SOURCE_TILE",),
    "buffer-half": ("HALF_STATE",),
    "tiled-half": ("SOURCE_TILE", "HALF_STATE"),
}
DEFAULT_GPU_KERNEL = "buffer"


def stores_half_state(kernel: str) -> bool:
    """Whether `kernel` keeps the states between steps as 16-bit floats."""
    return "HALF_STATE" in GPU_KERNELS[kernel]


def state_peak(intensity_sh: np.ndarray) -> float:
    """The largest magnitude in a state (what a '-half' kernel scales by): PropagationGpu's
    injected_peak."""
    return float(np.abs(intensity_sh).max(initial=0.0))


HALF_STATE_PEAK = 2.0**8  # where a '-half' kernel puts the injected state's largest magnitude


def half_state_scale(peak: float) -> float:
    """The power of two that brings `peak` to at most HALF_STATE_PEAK (16-bit floats reach 65504,
    so later states may grow 256-fold before the kernel clamps; below, 16-bit normals reach
    6e-5, 2^-22 of the peak). Exact to multiply and divide by."""
    if not peak > 0.0 or not math.isfinite(peak):
        return 1.0
    return 2.0 ** max(-120, min(120, math.floor(math.log2(HALF_STATE_PEAK / peak))))


class PropagationGpu:
    """Ping-pong SSBOs on the GPU, one dispatch per step (propagate.comp; propagate_normalise.comp
    once, for the injected state). Buffers (binding points): 0 source state, 1 destination state,
    2 accumulated, 3 outflow scales (two halves: the state read, the state written), 4 per-work-group
    report (occluded, redistributed, and the last state's clamp excess and band 0; layout in
    propagate_common.glsl), 5-7 transmittance of the x, y, z faces. Eight storage blocks: the
    minimum every OpenGL 4.3 implementation offers a compute shader."""

    REPORT_STRIDE = 12  # floats per work group (propagate_common.glsl)

    def __init__(self, gpu, grid: Grid, injected_buffer, transmittance_buffers: Optional[list], reemission: str = settings.DEFAULT_REEMISSION,
                 kernel: str = DEFAULT_GPU_KERNEL, injected_peak: float = 0.0):
        """injected_peak: the injected state's largest magnitude, which a '-half' kernel scales by.
        The injected buffer becomes one of the two state buffers: it is overwritten and released."""
        if kernel not in GPU_KERNELS:
            raise ValueError(f"unknown propagation kernel {kernel!r}: one of {sorted(GPU_KERNELS)}")
        defines = GPU_KERNELS[kernel]
        self.half = stores_half_state(kernel)
        self.state_scale = half_state_scale(injected_peak) if self.half else 1.0
        ctx = gpu.ctx
        self.gpu = gpu
        self.grid = grid
        cells = grid.cell_count
        nbytes = 12 * 4 * cells
        self.state = injected_buffer
        self.spare = ctx.buffer(reserve=nbytes // 2 if self.half else nbytes)
        self.accumulated = ctx.buffer(reserve=nbytes)
        ctx.copy_buffer(self.accumulated, self.state)
        self.scales = ctx.buffer(reserve=2 * 3 * 4 * cells)
        self.groups = dispatch_size(grid.dims)
        self.report = ctx.buffer(reserve=self.REPORT_STRIDE * 4 * int(np.prod(self.groups)))
        self.report.clear()
        self.scale_half = 0  # which half of `scales` holds the current state's outflow scale
        self.occlusion = transmittance_buffers is not None
        self.dummy = None
        if self.occlusion:
            self.transmittance = transmittance_buffers
        else:
            self.dummy = ctx.buffer(reserve=16)  # bound in place of the transmittance, never read
            self.transmittance = [self.dummy] * 3
        self.norm_prog = gpu.compute("propagate_normalise.comp", tuple(d for d in defines if d == "HALF_STATE"))
        self.step_prog = gpu.compute("propagate.comp", defines)
        for prog in (self.norm_prog, self.step_prog):
            prog["grid_dims"].value = grid.dims
            _face_uniforms(prog, reemission)
            if "state_scale" in prog:
                prog["state_scale"].value = self.state_scale
        self.step_prog["use_occlusion"].value = int(self.occlusion)
        self.iterations_run = 0
        self.step_flux: list[float] = []
        self._set_scale_offsets(self.norm_prog, write=self.scale_half)
        self.state.bind_to_storage_buffer(0)
        self.spare.bind_to_storage_buffer(1)
        self.scales.bind_to_storage_buffer(3)
        self.report.bind_to_storage_buffer(4)
        self.norm_prog.run(*self.groups)
        ctx.memory_barrier()
        if self.half:  # the pass wrote the 16-bit state 0 into `spare`; the injected buffer is free
            self.state, self.spare = self.spare, self.state

    def _set_scale_offsets(self, prog, write: int, read: Optional[int] = None) -> None:
        """Point `prog` at the halves of `scales` it writes (and reads: the step pass)."""
        half = 3 * self.grid.cell_count
        if read is not None:
            prog["scale_read"].value = read * half
        prog["scale_write"].value = write * half

    def _report(self) -> np.ndarray:
        return np.frombuffer(self.report.read(), dtype=np.float32).reshape(-1, self.REPORT_STRIDE).astype(np.float64)

    def band0_flux(self, buffer) -> float:
        """Flux (W, summed over colours) of a state buffer from its band 0 alone: in the planar
        layout colour c's band 0 is one contiguous slice, a quarter of a full read."""
        cells = self.grid.cell_count
        band0 = [np.frombuffer(buffer.read(size=4 * cells, offset=4 * (4 * c) * cells), dtype=np.float32) for c in range(3)]
        return float(total_flux(np.stack(band0)[:, None]).sum())

    def pending_flux(self) -> float:
        """Flux (W, summed over colours) of the state written last, from the work groups' band 0
        sums: REPORT_STRIDE floats per 64 cells instead of the state itself."""
        return float(self._report()[:, 11].sum()) * sh.FLUX_PER_BAND0

    def run(self, iterations: int, progress=None, converge_fraction: float = 0.0) -> None:
        """At most `iterations` more steps. With converge_fraction > 0 every step's flux is read
        back (the work groups' sums; the read waits for the step) and `converged` decides, as on
        the CPU."""
        measure = converge_fraction > 0.0
        # The accumulated buffer holds the injected state and every step so far: the sum starts
        # there. Before the first step that is the injected state, whose flux the work groups hold.
        accumulated_flux = 0.0
        if measure:
            accumulated_flux = self.pending_flux() if self.iterations_run == 0 else self.band0_flux(self.accumulated)
        previous = None
        self.accumulated.bind_to_storage_buffer(2)
        self.scales.bind_to_storage_buffer(3)
        self.report.bind_to_storage_buffer(4)
        for axis, buf in enumerate(self.transmittance):
            buf.bind_to_storage_buffer(5 + axis)
        def step() -> None:
            self.state.bind_to_storage_buffer(0)
            self.spare.bind_to_storage_buffer(1)
            self._set_scale_offsets(self.step_prog, write=1 - self.scale_half, read=self.scale_half)
            self.step_prog.run(*self.groups)
            self.gpu.ctx.memory_barrier()
            self.state, self.spare = self.spare, self.state
            self.scale_half = 1 - self.scale_half

        run_gpu_steps(self, step, self.pending_flux if measure else None, iterations, progress, converge_fraction, previous,
                      accumulated_flux)

    def read(self, injected_flux: np.ndarray) -> Propagation:
        nz, ny, nx = self.grid.shape_zyx

        def grid_array(buf, k):
            return np.frombuffer(buf.read(), dtype=np.float32).reshape(3, k, nz, ny, nx)

        if self.half:  # uint (colour * 2 + pair) * cells + cell holds coefficients 2 pair, 2 pair + 1
            halves = np.frombuffer(self.state.read(size=24 * self.grid.cell_count), dtype=np.float16)
            final = (halves.reshape(3, 2, -1, 2).transpose(0, 1, 3, 2).reshape(3, 4, nz, ny, nx).astype(np.float32)
                     / np.float32(self.state_scale))
        else:
            final = grid_array(self.state, 4).copy()
        report = self._report()
        occluded = report[:, 0:3].sum(axis=0)
        redistributed = report[:, 4:7].sum(axis=0)
        # Every step conserves flux up to occlusion and the grid's boundary (tests prove it on the
        # CPU path, which counts the outflow face by face), so what left is the remainder.
        left = injected_flux - total_flux(final) - occluded
        accumulated = grid_array(self.accumulated, 4).copy()
        return Propagation(accumulated, injected_flux, final, occluded, left, redistributed, self.iterations_run, list(self.step_flux))

    def release(self) -> None:
        for buf in (self.state, self.spare, self.accumulated, self.scales, self.report, self.dummy):
            if buf is not None:
                buf.release()


# --- memory ---------------------------------------------------------------------------------------


def run_gpu_steps(run, step, measured_flux, iterations: int, progress, converge_fraction: float, previous: Optional[float],
                  accumulated_flux: float) -> None:
    """The GPU propagations' loop (PropagationGpu, ordinates.OrdinatesGpu): at most `iterations`
    calls of step() (one dispatch), counted in run.iterations_run; with measured_flux (the flux of
    the state just written, W) each step's flux goes to run.step_flux and `converged` decides, with
    `previous` the step before's flux and `accumulated_flux` the accumulated volume's so far."""
    for k in range(iterations):
        step()
        run.iterations_run += 1
        stop = False
        if measured_flux is not None:
            flux = measured_flux()
            run.step_flux.append(flux)
            accumulated_flux += flux
            stop = converged(previous, flux, accumulated_flux, converge_fraction)
            previous = flux
        if progress is not None:
            run.gpu.ctx.finish()
            progress(k + 1, iterations)
        if stop:
            break
    run.gpu.ctx.finish()


def memory_bytes(grid: Grid, settings, scene, backend: str = "cpu") -> dict[str, int]:
    """Bytes per buffer propagation allocates besides the injected volume and the transmittance it
    receives (memory.py sums the stages), with C cells. The scene does not enter."""
    C = grid.cell_count
    cpu = backend == "cpu"
    out: dict[str, int] = {}
    # The propagation state: float32 (3, 4, nz, ny, nx) = 48 B per cell; the GPU's ping-pong pair.
    out["state_volumes"] = 48 * C if cpu else 2 * 48 * C
    # The accumulated volume: float64 on the CPU (96 B per cell), float32 on the GPU, plus the GPU's
    # two per-cell outflow scales (3 floats each: the state read, the state written) and its
    # per-work-group report (PropagationGpu.REPORT_STRIDE floats per 64 cells).
    out["accumulated_volume"] = 96 * C if cpu else 48 * C + 24 * C + 4 * PropagationGpu.REPORT_STRIDE * (C // 64 + 1)
    # step_cpu (float32 temporaries, float64 sums): the new state (float32 48 B per cell), the
    # outflow scale and clamp excess (float64 3 each, 48 B) and the scale's float32 copy (12 B); for
    # one direction at a time its face arrays, float32 (3, 5, C) of 60 B each: the face fluxes, the
    # weights, both times the transmittance, and one temporary (300 B). 'beam' / 'cosine' add the
    # re-emitted lobes with tensordot's copies (~110 B); 'directional' instead one face's lobe
    # (float32 (3, 4, C), 48 B), bound_directionality's band 0, length, limit and factor (12 B each)
    # and its copy (48 B), and the weighted lobe (48 B): ~190 B per cell.
    # (tracemalloc over one 32^3 step with occlusion: 533 B per cell directional, 485 beam.)
    # On the GPU: the readback of the accumulated and final volumes (float32 48 B per cell each,
    # and their copies); the injected volume's readback before the steps (for its flux and peak)
    # is gone by then.
    lobes = 190 if getattr(settings, "reemission", "") == "directional" else 110
    out["propagation_temporaries"] = (48 + 48 + 12 + 300 + lobes) * C if cpu else 4 * 48 * C
    return out
