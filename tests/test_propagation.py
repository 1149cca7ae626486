"""Propagation conserves flux: every step, the flux in the grid plus what left it (counted face by
face) plus what occlusion removed equals the flux before the step, to 1e-3 (in practice float
rounding), including the first step from a freshly injected cosine lobe; and both backends run the
same maths."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st

from addon.engine import sh
from addon.engine.grid import make_grid
from addon.engine.propagate import FACES, propagate_cpu, step_cpu, total_flux
from lpv_testing import relative_cell_difference

DIMS = (9, 9, 9)  # (nz, ny, nx)


def state_with(cell, coefficients) -> np.ndarray:
    state = np.zeros((3, 4) + DIMS, dtype=np.float32)
    state[(slice(None), slice(None)) + tuple(cell)] = np.asarray(coefficients, dtype=np.float32).T
    return state


def cosine_lobe(normal, flux=(1.0, 2.0, 0.5)) -> np.ndarray:
    n = np.asarray(normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    return np.outer(sh.cosine_lobe_sh(n), np.asarray(flux) / math.pi)  # (4, 3)


SOURCES = {
    "cosine lobe up": cosine_lobe((0, 0, 1)),
    "cosine lobe diagonal": cosine_lobe((1, -1, 1)),
    "cosine lobe grazing": cosine_lobe((1, 0.05, 0)),
    "isotropic": np.outer([1.0, 0.0, 0.0, 0.0], [0.3, 0.6, 0.9]),
}


@pytest.mark.parametrize("reemission", ["directional", "beam", "cosine"])
@pytest.mark.parametrize("source", sorted(SOURCES))
def test_each_step_conserves_flux_counting_what_leaves(source, reemission):
    state = state_with((4, 4, 4), SOURCES[source])
    before = total_flux(state)
    left_total = np.zeros(3)
    for step in range(12):  # long enough for light to reach every boundary
        state, occluded, left, _ = step_cpu(state, None, reemission)
        after = total_flux(state)
        np.testing.assert_allclose(after + left, before, rtol=1e-3, err_msg=f"step {step + 1}")
        np.testing.assert_array_equal(occluded, 0.0)
        left_total += left
        before = after
    assert left_total.min() > 0.0  # light did reach the boundary


def test_first_step_from_fresh_lobe_has_no_gain():
    # The classic scheme gains ~14% here. Ours: the grid is large enough that nothing leaves yet.
    for name in ("cosine lobe up", "cosine lobe diagonal", "cosine lobe grazing"):
        state = state_with((4, 4, 4), SOURCES[name])
        new, _, left, redistributed = step_cpu(state, None)
        np.testing.assert_array_equal(left, 0.0)
        np.testing.assert_allclose(total_flux(new), total_flux(state), rtol=1e-6, err_msg=name)
        assert redistributed.min() > 0.0  # the clamp did act, and was normalised away


def test_outflow_matches_explicit_boundary_faces():
    # A source next to the -x boundary: what step_cpu reports as left equals the SH flux through the
    # 5 faces of the -x direction, clamped and normalised like every other face.
    state = state_with((4, 4, 0), SOURCES["cosine lobe grazing"] * [[1], [1], [1], [-1]])
    new, _, left, _ = step_cpu(state, None)
    a = state[:, :, 4, 4, 0].astype(np.float64)  # (3, 4)
    phi = np.maximum(a @ FACES.basis_integral.reshape(30, 4).T, 0.0)  # (3, 30)
    scale = a[:, 0] * sh.FLUX_PER_BAND0 / phi.sum(axis=1)
    d = 1  # -x
    expected = (phi[:, 5 * d : 5 * d + 5] * scale[:, None]).sum(axis=1)
    np.testing.assert_allclose(left, expected, rtol=1e-6)
    np.testing.assert_allclose(total_flux(new) + left, total_flux(state), rtol=1e-6)


def test_occlusion_removes_flux_and_reports_it():
    state = state_with((4, 4, 4), SOURCES["isotropic"])
    half = [np.full((5, 9, 9, 8), 0.5, np.float32), np.full((5, 9, 8, 9), 0.5, np.float32), np.full((5, 8, 9, 9), 0.5, np.float32)]
    new, occluded, left, _ = step_cpu(state, half)
    np.testing.assert_allclose(occluded, 0.5 * total_flux(state), rtol=1e-6)
    np.testing.assert_allclose(total_flux(new) + occluded + left, total_flux(state), rtol=1e-6)


def test_accumulation_sums_every_step():
    injected = state_with((4, 4, 4), SOURCES["cosine lobe up"])
    result = propagate_cpu(injected, None, 3)
    state, total = injected, injected.astype(np.float64)
    for _ in range(3):
        state = step_cpu(state, None)[0]
        total += state
    np.testing.assert_allclose(result.accumulated, total, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(result.flux_injected, total_flux(injected))
    zero = propagate_cpu(injected, None, 0)
    np.testing.assert_array_equal(zero.accumulated, injected)


def random_state(seed: int, dims=(6, 7, 8)) -> np.ndarray:
    """Sums of random cosine lobes: non-negative intensity like a real injected grid."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=dims + (3,))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    lobes = np.moveaxis(sh.cosine_lobe_sh(normals), -1, 0)  # (4, nz, ny, nx)
    flux = rng.uniform(0.0, 1.0, (3,) + dims) * (rng.uniform(size=dims) < 0.3)
    return (lobes[None] * flux[:, None] / math.pi).astype(np.float32)


def random_transmittance(seed: int, dims, lowest: float) -> list[np.ndarray]:
    """Transmittances of the interior faces normal to x, y, z of a (nz, ny, nx) grid."""
    rng = np.random.default_rng(seed)
    shapes = []
    for array_axis in (2, 1, 0):  # x, y, z faces: that array axis is one shorter
        shape = list(dims)
        shape[array_axis] -= 1
        shapes.append(shape)
    return [rng.uniform(lowest, 1.0, [5] + shape).astype(np.float32) for shape in shapes]


@pytest.mark.parametrize("reemission", ["directional", "beam", "cosine"])
@pytest.mark.parametrize("occlusion", [False, True])
def test_gpu_propagation_matches_cpu(cpu, gpu, occlusion, reemission):
    injected = random_state(7)
    nz, ny, nx = injected.shape[2:]
    grid = make_grid((0, 0, 0), (nx, ny, nz), (nx, ny, nz))
    transmittance = random_transmittance(3, (nz, ny, nx), lowest=0.3) if occlusion else None
    expected = cpu.propagate(injected, transmittance, grid, 6, reemission)
    buffers = [gpu.upload_grid(t) for t in transmittance] if occlusion else None
    got = gpu.propagate(gpu.upload_grid(injected), buffers, grid, 6, reemission)
    assert relative_cell_difference(expected.accumulated, got.accumulated) < 1e-3
    assert relative_cell_difference(expected.final, got.final) < 1e-3
    for name in ("flux_injected", "flux_occluded", "flux_left_grid", "flux_redistributed"):
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), rtol=1e-3, atol=1e-6, err_msg=name)


# 16-bit states round each value by up to 2^-11 (4.9e-4) relative per step. Over 6 steps, against
# numpy (this test's cases, measured when it was written): accumulated 7.4e-4, last step 2.9e-3,
# reported fluxes 7.7e-5 worst; the float32 kernels 4.3e-7, 2.4e-6, 2.1e-7. The bounds leave ~3x.
HALF_CELL_TOLERANCE = 1e-2
HALF_FLUX_TOLERANCE = 2e-3


# Magnitudes far from 1 test the 16-bit state's scaling (the float32 kernels do not scale).
KERNEL_CASES = [("tiled", 1.0)] + [(kernel, scale) for kernel in ("buffer-half", "tiled-half") for scale in (1.0, 1e-7, 1e7)]


@pytest.mark.parametrize("kernel, scale", KERNEL_CASES)
@pytest.mark.parametrize("occlusion", [False, True])
def test_every_gpu_kernel_matches_cpu(cpu, gpu, kernel, occlusion, scale):
    # 6 x 7 x 9 cells: not a multiple of the 4^3 work group, so partial groups and tiles that
    # reach past the grid are exercised.
    from addon.engine.backends import GpuBackend

    variant = GpuBackend(gpu.gpu, propagation_kernel=kernel)
    injected = random_state(11, dims=(6, 7, 9)) * np.float32(scale)
    nz, ny, nx = injected.shape[2:]
    grid = make_grid((0, 0, 0), (nx, ny, nz), (nx, ny, nz))
    transmittance = random_transmittance(5, (nz, ny, nx), lowest=0.3) if occlusion else None
    expected = cpu.propagate(injected, transmittance, grid, 6)
    buffers = [gpu.upload_grid(t) for t in transmittance] if occlusion else None
    got = variant.propagate(variant.upload_grid(injected), buffers, grid, 6)
    half = kernel.endswith("-half")
    cell_tolerance, flux_tolerance = (HALF_CELL_TOLERANCE, HALF_FLUX_TOLERANCE) if half else (1e-3, 1e-3)
    assert relative_cell_difference(expected.accumulated, got.accumulated) < cell_tolerance
    assert relative_cell_difference(expected.final, got.final) < cell_tolerance
    for name in ("flux_injected", "flux_occluded", "flux_left_grid", "flux_redistributed"):
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), rtol=flux_tolerance, atol=1e-6 * scale, err_msg=name)




@hypothesis_settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    dims=st.tuples(st.integers(1, 5), st.integers(1, 5), st.integers(1, 5)),
    occlusion=st.booleans(),
    reemission=st.sampled_from(["directional", "beam", "cosine"]),
)
def test_conservation_holds_for_any_grid_and_state(seed, dims, occlusion, reemission):
    # Any non-negative state in any grid shape (one-cell and flat grids included), with or
    # without occlusion: in = out + occluded + left, and nothing becomes negative flux or NaN.
    state = random_state(seed, dims)
    transmittance = random_transmittance(seed, dims, lowest=0.0) if occlusion else None
    before = total_flux(state)
    new, occluded, left, _ = step_cpu(state, transmittance, reemission)
    assert np.all(np.isfinite(new))
    assert np.all(new[:, 0] >= 0.0)
    np.testing.assert_allclose(total_flux(new) + occluded + left, before, rtol=1e-5, atol=1e-12)
