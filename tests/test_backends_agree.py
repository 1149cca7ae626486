"""Two backends, one result: the whole bake on random scenes, stage by stage and end to end."""

import numpy as np
import pytest

from addon.engine import Settings, bake, occlusion
from addon.engine import rsm as rsm_stage
from addon.engine.grid import grid_for
from lpv_testing import random_scene, relative_cell_difference


def receivers(seed: int, n: int = 3000):
    rng = np.random.default_rng(seed)
    points = rng.uniform([-1.9, -1.9, 0.05], [1.9, 1.9, 1.9], (n, 3))
    normals = rng.normal(size=(n, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


@pytest.mark.parametrize("seed", range(3))
def test_stage_by_stage(cpu, gpu, seed):
    scene, bounds = random_scene(seed)
    grid = grid_for(scene.bounds(), bounds, 12)
    sun = scene.suns[0]
    view = rsm_stage.make_view(grid, scene, sun, 256)
    prepared = rsm_stage.prepare_triangles(scene, sun, view)
    rsm_cpu = cpu.render_rsm(prepared, view)
    rsm_gpu = gpu.render_rsm(prepared, view)
    np.testing.assert_array_equal(rsm_cpu.covered, gpu.read_rsm(rsm_gpu).covered)
    inj_cpu, _ = cpu.inject([rsm_cpu], grid)
    inj_gpu, _ = gpu.inject([rsm_gpu], grid)
    assert relative_cell_difference(inj_cpu, gpu.read_grid(inj_gpu, grid, 4)) < 1e-3
    samples = occlusion.prepare_triangles(scene.triangles, grid)
    gv_cpu = cpu.geometry_volume(samples, grid)
    gv_gpu = gpu.geometry_volume(samples, grid)
    assert relative_cell_difference(gv_cpu, gpu.read_grid(gv_gpu, grid, 6, corners=True)) < 1e-3
    t_cpu = cpu.face_transmittance(gv_cpu, grid)
    t_gpu = gpu.face_transmittance(gv_gpu, grid)
    for a, b in zip(t_cpu, gpu.read_transmittance(t_gpu, grid)):
        np.testing.assert_allclose(a, b, atol=1e-4)
    p_cpu = cpu.propagate(inj_cpu, t_cpu, grid, 8)
    p_gpu = gpu.propagate(inj_gpu, t_gpu, grid, 8)
    assert relative_cell_difference(p_cpu.accumulated, p_gpu.accumulated) < 1e-3


@pytest.mark.parametrize("seed", range(3))
def test_final_irradiance(seed):
    scene, bounds = random_scene(seed)
    common = dict(resolution=(10, 12, 14)[seed], bounds=bounds, iterations=10, rsm_size=384, occlusion=True)
    vol_cpu = bake(scene, Settings(backend="cpu", **common))
    vol_gpu = bake(scene, Settings(backend="gpu", **common))
    assert vol_cpu.stats["backend"] == "cpu" and vol_gpu.stats["backend"] == "gpu"
    assert relative_cell_difference(vol_cpu.intensity_sh, vol_gpu.intensity_sh) < 1e-3
    points, normals = receivers(seed)
    e_cpu = vol_cpu.irradiance(points, normals)
    e_gpu = vol_gpu.irradiance(points, normals)
    significant = e_cpu >= 1e-3 * e_cpu.max()
    rel = np.abs(e_gpu - e_cpu)[significant] / e_cpu[significant]
    print(f"\nseed {seed}: largest relative irradiance difference {rel.max():.2e} over {significant.sum()} values")
    assert rel.max() < 1e-3
    for key in ("injected", "occluded", "left_grid", "in_last_step"):
        np.testing.assert_allclose(vol_gpu.stats["flux"][key], vol_cpu.stats["flux"][key], rtol=1e-3, err_msg=key)


@pytest.mark.parametrize("seed", range(2))
def test_rays_transport_bakes_alike(seed):
    """Transport 'rays': the GPU traces the probes' rays in a compute shader over bvh.py's tree,
    the CPU with Embree; the same rays give the same probes and the same light at receivers."""
    pytest.importorskip("embreex")
    scene, bounds = random_scene(seed)
    common = dict(transport="rays", resolution=(10, 13)[seed], bounds=bounds, rays=64)
    vol_cpu = bake(scene, Settings(backend="cpu", **common))
    vol_gpu = bake(scene, Settings(backend="gpu", **common))
    assert vol_cpu.stats["backend"] == "cpu" and vol_gpu.stats["backend"] == "gpu"
    assert vol_cpu.stats["rays"] == vol_gpu.stats["rays"] and vol_cpu.stats["shadow_rays"] == vol_gpu.stats["shadow_rays"]
    band0 = np.abs(vol_cpu.radiance_sh[:, :1]).max()
    assert np.abs(vol_cpu.radiance_sh - vol_gpu.radiance_sh).max() <= 1e-3 * band0
    points, normals = receivers(seed)
    e_cpu, e_gpu = vol_cpu.irradiance(points, normals), vol_gpu.irradiance(points, normals, backend="gpu")
    np.testing.assert_allclose(e_gpu, e_cpu, rtol=1e-3, atol=1e-4 * e_cpu.max())
