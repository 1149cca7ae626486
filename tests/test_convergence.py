"""Adaptive iteration count: propagation stops once the measured decay says the steps still to come
would add less than `converge_fraction` of the accumulated flux (propagate.converged), on both
backends at the same step; with fraction 0 it runs exactly the steps asked for."""

import math

import numpy as np

from addon.engine import occlusion, sh
from addon.engine.grid import make_grid
from addon.engine.propagate import converged, propagate_cpu, step_cpu, total_flux
from lpv_testing import box, relative_cell_difference

FRACTION = 0.01
CAP = 100  # far more steps than the closed box needs


def flux(volume: np.ndarray) -> float:
    return float(total_flux(volume).sum())


def lobes_in_centre(dims, seed: int = 1) -> np.ndarray:
    """Random cosine lobes in the 2 x 2 x 2 cells at the centre of a (nz, ny, nx) grid."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(2, 2, 2, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    lobes = np.moveaxis(sh.cosine_lobe_sh(normals), -1, 0)  # (4, 2, 2, 2)
    state = np.zeros((3, 4) + tuple(dims), dtype=np.float32)
    centre = tuple(slice(n // 2 - 1, n // 2 + 1) for n in dims)
    state[(slice(None), slice(None)) + centre] = lobes[None] * rng.uniform(0.2, 1.0, (3, 1, 2, 2, 2)) / math.pi
    return state


# Light inside a closed box of walls (real geometry, through the geometry volume): the walls absorb
# it, so each step's flux decays (by about 0.65 per step once it reaches them).
BOX_GRID = make_grid((-1, -1, -1), (1, 1, 1), 10)
BOX_WALLS = box((-0.7, -0.7, -0.7), (0.7, 0.7, 0.7))
BOX_LIGHT = lobes_in_centre(BOX_GRID.shape_zyx)


def wall_transmittance(backend):
    blocking = backend.geometry_volume(occlusion.prepare_triangles(BOX_WALLS, BOX_GRID), BOX_GRID)
    transmittance = backend.face_transmittance(blocking, BOX_GRID)
    backend.release(blocking)
    return transmittance


def test_fraction_zero_runs_every_step_as_before():
    # A one-cell grid: all light leaves in the first step, so every later step has zero flux, which
    # stops any positive fraction at once. With 0 the steps are still all taken, and the result is
    # the plain step-by-step sum.
    injected = lobes_in_centre((2, 2, 2))[:, :, :1, :1, :1].copy()
    result = propagate_cpu(injected, None, 5)
    assert result.iterations_run == 5 and result.step_flux == [0.0] * 5
    assert propagate_cpu(injected, None, 5, converge_fraction=FRACTION).iterations_run == 1

    injected = lobes_in_centre((6, 7, 8))
    rng = np.random.default_rng(2)
    transmittance = [rng.uniform(0.3, 1.0, [5] + shape).astype(np.float32) for shape in ([6, 7, 7], [6, 6, 8], [5, 7, 8])]
    result = propagate_cpu(injected, transmittance, 6)
    state, total, fluxes = injected, injected.astype(np.float64), []
    for _ in range(6):
        state = step_cpu(state, transmittance)[0]
        total += state
        fluxes.append(flux(state))
    assert result.iterations_run == 6
    np.testing.assert_array_equal(result.accumulated, total.astype(np.float32))
    np.testing.assert_array_equal(result.final, state)
    assert result.step_flux == fluxes


def test_closed_box_stops_early_within_the_fraction(cpu):
    injected, transmittance = BOX_LIGHT, wall_transmittance(cpu)
    result = cpu.propagate(injected, transmittance, BOX_GRID, CAP, converge_fraction=FRACTION)
    assert 2 <= result.iterations_run < CAP / 4, result.iterations_run
    # The stop is where the criterion first holds on the fluxes the run reported.
    fluxes, accumulated = result.step_flux, flux(injected)
    decisions = []
    for k, f in enumerate(fluxes):
        accumulated += f
        decisions.append(converged(fluxes[k - 1] if k else None, f, accumulated, FRACTION))
    assert decisions == [False] * (result.iterations_run - 1) + [True]
    np.testing.assert_allclose(flux(result.accumulated), accumulated, rtol=1e-5)

    # Against a run 4x as long (its own remainder is ~FRACTION^4): within the fraction ...
    reference = cpu.propagate(injected, transmittance, BOX_GRID, 4 * result.iterations_run)
    converged_flux = flux(reference.accumulated)
    error = (converged_flux - flux(result.accumulated)) / converged_flux
    assert 0.0 < error < FRACTION * (1 + 1e-4), error
    # ... and not later than it needed: one step fewer would have missed the fraction.
    one_fewer = flux(result.accumulated - result.final)
    assert (converged_flux - one_fewer) / converged_flux > FRACTION


def test_light_still_travelling_runs_every_step(cpu):
    # No occlusion and a grid large enough that nothing reaches its boundary in 9 steps: each step
    # conserves flux (r = 1 to float rounding), so nothing says the light is fading. (A criterion
    # that compared one step with the accumulated flux alone would stop at step 5: 1/6 < 0.2.)
    dims = (20, 20, 20)
    grid = make_grid((0, 0, 0), dims, dims)
    result = cpu.propagate(lobes_in_centre(dims), None, grid, 9, converge_fraction=0.2)
    assert result.iterations_run == 9
    np.testing.assert_array_equal(result.flux_left_grid, 0.0)
    np.testing.assert_allclose(result.step_flux, result.step_flux[0], rtol=1e-5)


def test_backends_stop_at_the_same_step(cpu, gpu):
    # Each backend with its own geometry volume and transmittance, as in a bake.
    expected = cpu.propagate(BOX_LIGHT, wall_transmittance(cpu), BOX_GRID, CAP, converge_fraction=FRACTION)
    buffers = wall_transmittance(gpu)
    try:
        got = gpu.propagate(gpu.upload_grid(BOX_LIGHT), buffers, BOX_GRID, CAP, converge_fraction=FRACTION)
    finally:
        gpu.release(buffers)
    assert expected.iterations_run < CAP
    assert got.iterations_run == expected.iterations_run
    np.testing.assert_allclose(got.step_flux, expected.step_flux, rtol=1e-4)
    assert relative_cell_difference(expected.accumulated, got.accumulated) < 1e-3
    assert relative_cell_difference(expected.final, got.final) < 1e-3
    # Without a fraction the GPU neither stops nor reads anything back.
    plain = gpu.propagate(gpu.upload_grid(BOX_LIGHT), None, BOX_GRID, 3)
    assert plain.iterations_run == 3 and plain.step_flux == []


def test_criterion_on_a_geometric_sequence():
    # Injected flux 1, step k carries 0.5^k: the tail after step k is 0.5^k, the accumulated flux
    # 2 - 0.5^k. Tail < 0.01 x accumulated first holds at k = 6 (0.0156 < 0.0198; k = 5: 0.03125).
    accumulated, previous = 1.0, None
    for k in range(1, 8):
        f = 0.5**k
        accumulated += f
        assert converged(previous, f, accumulated, 0.01) == (k >= 6), k
        previous = f
    assert converged(0.5**5, 0.5**6, 2 - 0.5**6, 0.5**6 / (2 - 0.5**6) * (1 + 1e-9))
    assert not converged(0.5**5, 0.5**6, 2 - 0.5**6, 0.5**6 / (2 - 0.5**6) * (1 - 1e-9))
    assert not converged(None, 1e-9, 1.0, 0.5)  # the first step: no decay measured yet
    assert not converged(1e-9, 1e-9, 1.0, 0.5)  # r = 1: not decaying
    assert not converged(1e-9, 2e-9, 1.0, 0.5)  # growing
    assert converged(None, 0.0, 1.0, 0.01) and converged(1.0, 0.0, 2.0, 0.01)  # nothing left
    assert not converged(1.0, 0.0, 2.0, 0.0)  # fraction 0: exactly the requested steps
