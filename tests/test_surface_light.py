"""The previous bounce's light on a lattice (surface_light.py): the lattice interpolates
linearly, and a bounce gathered from it matches the one looked up ray by ray."""

import math

import numpy as np
import pytest

from addon.engine import SceneData, Sun, probes, visibility
from addon.engine.bake import probe_level
from addon.engine.grid import grid_for
from addon.engine.surface_light import MAX_SUBDIVISIONS, corners_and_weights, lattice_barycentrics, subdivisions, surface_light, vertex_index
from lpv_testing import box, quad

pytest.importorskip("embreex")


@pytest.mark.parametrize("m", [1, 2, 3, 7])
def test_the_lattice_interpolates_a_linear_function_exactly(m):
    """Vertices in vertex_index order sit at (a / m, b / m); any point's 3 corners and weights
    reproduce a linear function of (u, v) exactly, and the corners are the sub-triangle's own."""
    mm = np.array([m])
    tri, u, v = lattice_barycentrics(mm)
    assert len(tri) == (m + 1) * (m + 2) // 2
    a, b = np.rint(u * m).astype(int), np.rint(v * m).astype(int)
    np.testing.assert_array_equal(vertex_index(a, b, m), np.arange(len(tri)))
    rng = np.random.default_rng(m)
    w = rng.dirichlet((1, 1, 1), 5000)
    pu, pv = w[:, 1], w[:, 2]
    corners, weights = corners_and_weights(pu, pv, np.full(len(pu), m))
    assert corners.min() >= 0 and corners.max() < len(tri) and np.all(weights >= -1e-12)
    f = 0.3 + 2.0 * u - 1.5 * v  # a linear function at the vertices
    np.testing.assert_allclose(np.sum(weights * f[corners], axis=1), 0.3 + 2.0 * pu - 1.5 * pv, atol=1e-12)
    # The corners span at most one lattice step around the point.
    assert np.all(np.abs(u[corners] - pu[:, None]) * m <= 1.0 + 1e-9) and np.all(np.abs(v[corners] - pv[:, None]) * m <= 1.0 + 1e-9)


def _room():
    tris = box((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))
    tris = tris[~np.isclose(tris[:, :, 2], 2.0).all(axis=1)]
    lid = np.concatenate([quad((-1, -1, 2), (2, 0, 0), (0, 1.2, 0)), quad((-1, 0.6, 2), (2, 0, 0), (0, 0.4, 0))])
    block = box((-0.4, -0.3, 0.0), (0.2, 0.3, 0.8))
    tris = np.concatenate([tris, lid, block]).astype(np.float32)
    rng = np.random.default_rng(5)
    albedo = rng.uniform(0.3, 0.8, (len(tris), 3)).astype(np.float32)
    sun = Sun(tuple(np.array([0.3, 0.2, -1.0]) / np.linalg.norm([0.3, 0.2, -1.0])), (3.0, 3.0, 3.0))
    return SceneData(tris, albedo, sun)


def test_a_bounce_from_the_lattice_matches_the_per_ray_lookup():
    """Bounce 2 of a room lit through a slot in its lid, gathered with the previous bounce's light
    read from the lattice and looked up ray by ray: the probes' band 0 agrees to a few percent
    where there is light, and the total to a percent."""
    scene = _room()
    bounds = ((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))
    grid = grid_for(scene.bounds(), bounds, 12)
    surfaces = visibility.first_pass(scene.triangles, grid).finish()
    mask = surfaces.probe_mask
    first = probes.gather_cpu(scene, grid, mask, 64)
    level = probe_level(grid, surfaces, first.radiance_sh)
    lattice = probes.gather_cpu(scene, grid, mask, 64, previous=level).radiance_sh[:, 0][:, mask]

    from addon.engine import sh
    from addon.engine.rays import CpuRayTracer

    # The same rays, each hit looked up on its own (hit_radiance with the level itself).
    cells = np.flatnonzero(mask.reshape(-1))
    sets = probes.direction_sets(64)
    nx, ny, _ = grid.dims
    centres = np.asarray(grid.origin) + (np.stack([cells % nx, (cells // nx) % ny, cells // (nx * ny)], axis=1) + 0.5) * grid.cell_size
    lo, hi = scene.bounds()
    scale = float(np.max(np.abs(np.concatenate([lo, hi])))) + 1e-30
    towards, sun = probes.sun_terms(scene)
    with CpuRayTracer(scene.triangles) as tracer:
        s = probes.set_of(cells)
        directions = sets[s].reshape(-1, 3)
        origins = np.repeat(centres.astype(np.float32), 64, axis=0)
        radiance, _, _ = probes.hit_radiance(tracer, origins, directions, towards, sun, scene.albedo, scale,
                                             probes.on_surface_distance(grid.cell_size, scale), level)
    per_ray = (radiance.reshape(len(cells), 64, 3).mean(axis=1) * (4.0 * np.pi * sh.Y00)).T
    total_lattice, total_rays = lattice.sum(), per_ray.sum()
    assert total_lattice == pytest.approx(total_rays, rel=0.01)  # measured -0.3%
    lit = per_ray > 0.05 * per_ray.max()
    relative = np.abs(lattice[lit] - per_ray[lit]) / per_ray[lit]
    print(f"\ntotal {total_lattice / total_rays - 1:+.2%}, median {np.median(relative):.2%}, 90th percentile "
          f"{np.percentile(relative, 90):.2%}, 95th {np.percentile(relative, 95):.2%}")
    assert np.percentile(relative, 95) < 0.06, np.percentile(relative, 95)  # measured 5.0%


def test_a_huge_triangle_gets_no_lattice_and_is_looked_up_per_ray():
    """A ground plane far larger than the grid would need more than MAX_SUBDIVISIONS^2 sub-triangles."""
    ground = quad((-500.0, -500.0, 0.0), (1000.0, 0.0, 0.0), (0.0, 1000.0, 0.0))
    wall = quad((-1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 0.0, 2.0))
    tris = np.concatenate([ground, wall]).astype(np.float32)
    grid = grid_for((tris.min(axis=(0, 1)), tris.max(axis=(0, 1))), ((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0)), 8)
    m = subdivisions(tris, grid)
    assert np.all(m[:2] > MAX_SUBDIVISIONS) and np.all(m[2:] <= MAX_SUBDIVISIONS)
    calls = []

    def irradiance(points, normals):
        calls.append(len(points))
        return np.ones((len(points), 3), dtype=np.float32)

    light = surface_light(None, tris, grid, irradiance)
    assert np.all(light.first[:2] == -1) and light.vertices == int(((m[2:] + 1) * (m[2:] + 2) // 2).sum())
    assert sum(calls) == 2 * light.vertices  # both sides of every vertex, none of the ground's


def test_the_backends_bake_the_same_further_bounces(gpu):
    """A three-bounce bake of the room on both backends: the GPU reads the lattice in
    gather_probes.comp as surface_light.hit_irradiance does on the CPU."""
    from addon.engine import Settings, bake

    scene = _room()
    common = dict(transport="rays", resolution=10, bounds=((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0)), rays=32, bounces=3)
    cpu_volume = bake(scene, Settings(backend="cpu", **common))
    gpu_volume = bake(scene, Settings(backend="gpu", **common))
    assert gpu_volume.stats["backend"] == "gpu" and gpu_volume.stats["bounces"] == 3
    for a, b in zip(cpu_volume.stats["bounce_flux"], gpu_volume.stats["bounce_flux"]):
        np.testing.assert_allclose(b, a, rtol=2e-3)
    band0 = cpu_volume.radiance_sh[:, 0]
    lit = band0 > 1e-3 * band0.max()
    assert np.percentile(np.abs(gpu_volume.radiance_sh[:, 0][lit] - band0[lit]) / band0[lit], 99) < 1e-2


# --- beyond the volume's bounds ---------------------------------------------------------------------

FADE_GRID = ((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0))  # 8 x 8 x 4 cells of 0.25 m
FADE_PROBE = (4, 4, 3)  # the cell (x, y, z) whose probe gathers: centre (0.125, 0.125, 0.875)


def _uniform_level(grid, radiance: float):
    """A level of isotropic radiance L everywhere (E = pi L on any surface inside), every probe traced."""
    from addon.engine import LightVolume

    sh9 = np.zeros((3, 9) + grid.shape_zyx, dtype=np.float32)
    sh9[:, 0] = radiance * math.sqrt(4.0 * math.pi)  # L = c00 Y00, Y00 = 1 / sqrt(4 pi)
    return LightVolume(grid, sh9, probe_mask=np.ones(grid.shape_zyx, dtype=bool), lookup="visible")


def _faded_ground_irradiance(grid, probe, rho: float, radiance: float) -> float:
    """What a downward receiver at `probe` gets from a ground at z = 0 that reflects rho E / pi with
    E = pi L bounds_fade: the integral of rho L fade z^2 / r^4 over the ground (midpoint rule)."""
    from addon.engine.lookup import bounds_fade

    reach = 1.0 + 1.25 * grid.cell_size  # the fade is 0 from one cell beyond the box
    s = (np.arange(2400) + 0.5) / 2400 * 2.0 * reach - reach
    x, y = np.meshgrid(s, s, indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    z = probe[2]
    r2 = (x.ravel() - probe[0]) ** 2 + (y.ravel() - probe[1]) ** 2 + z * z
    return float(np.sum(rho * radiance * bounds_fade(grid, points) * z * z / r2**2) * (s[1] - s[0]) ** 2)


@pytest.mark.parametrize("backend_name", ["cpu", "gpu"])
@pytest.mark.parametrize("ground_size", [40.0, 400.0])  # a lattice, and per-ray lookups (MAX_SUBDIVISIONS)
def test_a_further_bounce_reads_no_light_beyond_the_volume(request, backend_name, ground_size):
    """The ground reaches far beyond the volume; the previous bounce's light fades to 0 within a
    cell outside the box (lookup.bounds_fade), so the probe above it gets the light of the ground
    inside the bounds only. Reading the edge probes there instead would light all of the ground:
    rho pi L over the whole lower hemisphere, 1.5x the faded value here."""
    from addon.engine import sh

    backend = request.getfixturevalue(backend_name)
    rho, radiance = 0.5, 2.0
    half = ground_size / 2.0
    tris = quad((-half, -half, 0.0), (ground_size, 0.0, 0.0), (0.0, ground_size, 0.0)).astype(np.float32)
    scene = SceneData(tris, np.full((2, 3), rho, dtype=np.float32), [Sun((0.0, 0.0, -1.0), (1.0, 1.0, 1.0))])
    grid = grid_for((tris.min(axis=(0, 1)), tris.max(axis=(0, 1))), FADE_GRID, 8)
    assert grid.dims == (8, 8, 4) and np.allclose(grid.origin, FADE_GRID[0])
    assert (subdivisions(tris, grid)[0] > MAX_SUBDIVISIONS) == (ground_size > 100.0)
    mask = np.zeros(grid.shape_zyx, dtype=bool)
    mask[FADE_PROBE[2], FADE_PROBE[1], FADE_PROBE[0]] = True
    result = backend.gather(scene, grid, mask, 4096, previous=_uniform_level(grid, radiance))
    centre = np.asarray(grid.origin) + (np.asarray(FADE_PROBE) + 0.5) * grid.cell_size
    coefficients = result.radiance_sh[:, :, FADE_PROBE[2], FADE_PROBE[1], FADE_PROBE[0]].astype(np.float64)  # (3, 9)
    downward = coefficients @ sh.irradiance_basis(np.array([[0.0, 0.0, -1.0]]))[0]
    expected = _faded_ground_irradiance(grid, centre, rho, radiance)
    assert expected < 0.7 * rho * math.pi * radiance  # the test tells the fade from the edge's light
    np.testing.assert_allclose(downward, expected, rtol=0.03)
