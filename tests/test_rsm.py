"""The reflective shadow map: units, visibility, rasterisation rules, and texel-for-texel agreement
of the numpy rasteriser with the GPU's."""

import numpy as np
import pytest

from addon.engine import SceneData, Sun
from addon.engine import rsm as rsm_stage
from addon.engine.grid import make_grid
from lpv_testing import quad, random_scene


def render(backend, scene, grid, size, sun_index=0):
    sun = scene.suns[sun_index]
    view = rsm_stage.make_view(grid, scene, sun, size)
    return backend.read_rsm(backend.render_rsm(rsm_stage.prepare_triangles(scene, sun, view), view))


def test_flux_is_albedo_times_irradiance_times_footprint(cpu):
    # A tilted plane larger than the grid: every texel sees it, and carries albedo * E * t^2, no
    # extra cosine (the footprint is measured perpendicular to the sun).
    tris = quad((-5, -5, -1), (10, 0, 2), (0, 10, 0))
    scene = SceneData(tris, np.array([0.4, 0.5, 0.6], np.float32), Sun((0.3, 0.1, -1.0), (2.0, 3.0, 4.0)))
    grid = make_grid((-1, -1, -1), (1, 1, 1), 8)
    r = render(cpu, scene, grid, 64)
    assert r.covered.all()
    t = r.view.texel_size
    np.testing.assert_allclose(r.flux[r.covered], np.broadcast_to([0.8 * t * t, 1.5 * t * t, 2.4 * t * t], r.flux[r.covered].shape), rtol=1e-6)
    # The normal faces the sun whichever way the triangle winds.
    assert np.all(r.normal[r.covered] @ r.view.forward < 0)


def test_nearest_surface_wins_and_positions_lie_on_it(cpu, gpu):
    upper = quad((-2, -2, 1.0), (4, 0, 0), (0, 4, 0))
    lower = quad((-2, -2, 0.0), (4, 0, 0), (0, 4, 0))
    scene = SceneData(np.concatenate([lower, upper]), np.array([[0.2] * 3] * 2 + [[0.9] * 3] * 2, np.float32), Sun((0, 0, -1), (1, 1, 1)))
    grid = make_grid((-1, -1, 0), (1, 1, 2), 4)
    for backend in (cpu, gpu):
        r = render(backend, scene, grid, 32)
        np.testing.assert_allclose(r.position[r.covered][:, 2], 1.0, atol=1e-6)
        np.testing.assert_allclose(r.flux[r.covered] / r.view.texel_size**2, 0.9, rtol=1e-5)


def test_shared_edges_cover_each_texel_once(cpu):
    # A fan of triangles around a centre on a texel corner, edges through texel centres: the fill
    # rule must give every texel of the square to exactly one triangle.
    size = 16
    grid = make_grid((-1, -1, 0), (1, 1, 0.1), (16, 16, 1))
    ring = np.array([[-1, -1], [0, -1], [1, -1], [1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0]], np.float64) * (1 - 1.0 / size)
    tris = np.array([[[0, 0, 0.05], [*ring[k], 0.05], [*ring[(k + 1) % 8], 0.05]] for k in range(8)], np.float32)
    scene = SceneData(tris, np.ones((8, 3), np.float32), Sun((0, 0, -1), (1, 1, 1)))
    sun = scene.suns[0]
    view = rsm_stage.make_view(grid, scene, sun, size)
    prepared = rsm_stage.prepare_triangles(scene, sun, view)
    covered_total = np.zeros((size, size), int)
    for k in range(8):
        single = rsm_stage.RsmTriangles(*(getattr(prepared, f)[k : k + 1] for f in ("window_fixed", "depth", "world", "normal", "flux", "source")))
        covered_total += rsm_stage.render_rsm_cpu(single, view).covered
    union = rsm_stage.render_rsm_cpu(prepared, view).covered
    assert covered_total.max() == 1
    np.testing.assert_array_equal(covered_total.astype(bool), union)


@pytest.mark.parametrize("seed", range(4))
def test_cpu_rasteriser_matches_gpu_texel_for_texel(cpu, gpu, seed):
    scene, bounds = random_scene(seed, n_loose=200)
    grid = make_grid(*bounds, 16)
    size = (97, 128, 255, 512)[seed]
    a = render(cpu, scene, grid, size)
    b = render(gpu, scene, grid, size)
    np.testing.assert_array_equal(a.covered, b.covered)
    both = a.covered
    np.testing.assert_array_equal(a.flux[both], b.flux[both])
    np.testing.assert_array_equal(a.normal[both], b.normal[both])
    # Positions: the same plane equation in float64 and float32.
    error = np.abs(a.position[both] - b.position[both]).max(axis=1)
    assert np.median(error) < 1e-6 and np.percentile(error, 99.9) < 1e-4


def test_large_triangles_are_split_into_row_bands(cpu, gpu, monkeypatch):
    # Force tiny chunks: the banded path must give the same image as the GPU.
    monkeypatch.setattr(rsm_stage, "_PIXELS_PER_CHUNK", 500)
    scene, bounds = random_scene(11, n_loose=30)
    grid = make_grid(*bounds, 16)
    a, b = render(cpu, scene, grid, 200), render(gpu, scene, grid, 200)
    np.testing.assert_array_equal(a.covered, b.covered)
    np.testing.assert_array_equal(a.flux, b.flux)
