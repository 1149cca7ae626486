"""Injection: every lit RSM texel becomes a cosine lobe of its flux, in the cell half a cell in
front of its surface; nothing is lost without being counted; both backends agree."""

import math

import numpy as np
import pytest

from addon.engine import SceneData, Sun, sh
from addon.engine import rsm as rsm_stage
from addon.engine.grid import make_grid
from addon.engine.propagate import total_flux
from lpv_testing import floor_scene, random_scene, relative_cell_difference


def rsms_for(backend, scene, grid, size):
    out = []
    for sun in scene.suns:
        view = rsm_stage.make_view(grid, scene, sun, size)
        out.append(backend.render_rsm(rsm_stage.prepare_triangles(scene, sun, view), view))
    return out


def test_floor_lights_the_layer_above_it(cpu):
    scene = floor_scene(side=2.0, albedo=0.5, irradiance=2.0)
    grid = make_grid((-1, -1, 0), (1, 1, 1), 8)
    injected, outside = cpu.inject(rsms_for(cpu, scene, grid, 64), grid)
    # All flux (albedo * S * area = 4 W per colour) sits in layer 0, none is lost.
    np.testing.assert_allclose(total_flux(injected), 4.0, rtol=1e-5)
    np.testing.assert_array_equal(outside, 0.0)
    assert np.all(injected[:, :, 1:] == 0.0)
    # Each cell of layer 0 holds a cosine lobe facing up: band 1 along z only, 1.155 x band 0.
    layer = injected[:, :, 0]
    np.testing.assert_allclose(layer[:, 2] / layer[:, 0], sh.COSINE_LOBE_BAND1 / sh.COSINE_LOBE_BAND0, rtol=1e-5)
    np.testing.assert_allclose(layer[:, [1, 3]], 0.0, atol=1e-9)
    np.testing.assert_allclose(layer[0, 0], 4.0 / 64 / math.pi * sh.COSINE_LOBE_BAND0, rtol=1e-5)


def test_vpls_outside_the_grid_are_counted(cpu, gpu):
    # The floor is twice as wide as the grid, and the RSM covers only the grid's footprint, so
    # a tilted sun makes the map see floor outside the grid.
    scene = SceneData(
        floor_scene(side=4.0).triangles, np.full((2, 3), 0.5, np.float32), Sun((0.7, 0.0, -0.7), (1.0, 1.0, 1.0))
    )
    grid = make_grid((-1, -1, 0), (1, 1, 1), 8)
    for backend in (cpu, gpu):
        rsms = rsms_for(backend, scene, grid, 64)
        seen = sum(r.flux.reshape(-1, 3).astype(np.float64).sum(axis=0) for r in map(backend.read_rsm, rsms))
        injected, outside = backend.inject(rsms, grid)
        injected = backend.read_grid(injected, grid, 4)
        assert outside.min() > 0.0
        np.testing.assert_allclose(total_flux(injected) + outside, seen, rtol=1e-5)


def test_every_sun_adds(cpu):
    base = floor_scene(side=2.0)
    two = SceneData(base.triangles, base.albedo, [Sun((0, 0, -1), (2, 2, 2)), Sun((0.2, 0.1, -1), (1, 0, 3))])
    grid = make_grid((-1, -1, 0), (1, 1, 1), 8)
    injected, _ = cpu.inject(rsms_for(cpu, two, grid, 64), grid)
    # Both suns see the whole floor (2 x 2 m, albedo 0.5) at normal-ish incidence... projected:
    # flux = albedo * E * (area projected perpendicular to each sun).
    d2 = np.array([0.2, 0.1, -1.0]) / np.linalg.norm([0.2, 0.1, -1.0])
    expected = 0.5 * 4.0 * (np.array([2, 2, 2]) + np.array([1, 0, 3]) * abs(d2[2]))
    np.testing.assert_allclose(total_flux(injected), expected, rtol=2e-3)


@pytest.mark.parametrize("seed", range(4))
def test_gpu_injection_matches_cpu_on_the_same_rsm(cpu, gpu, seed):
    scene, bounds = random_scene(seed)
    grid = make_grid(*bounds, (8, 11, 16)[seed % 3])
    rsms = rsms_for(cpu, scene, grid, 256)
    expected, out_cpu = cpu.inject(rsms, grid)
    buffer, out_gpu = gpu.inject([gpu.upload_rsm(r) for r in rsms], grid)
    got = gpu.read_grid(buffer, grid, 4)
    assert relative_cell_difference(expected, got) < 1e-3
    np.testing.assert_allclose(total_flux(got), total_flux(expected), rtol=1e-4)
    np.testing.assert_allclose(out_gpu, out_cpu, rtol=1e-4, atol=1e-9)
