"""The geometry volume: two-sided projected area as band 0+2 SH on cell corners, face
transmittances, and walls that actually stop light."""


import numpy as np
import pytest

from addon.engine import SceneData, Settings, Sun, bake, occlusion, sh
from addon.engine.grid import make_grid
from lpv_testing import box, quad, random_scene, relative_cell_difference


def test_subdivision_samples_cover_each_triangle_evenly():
    for m in (1, 2, 3, 7):
        q = np.arange(m * m)
        u, v = occlusion.sub_triangle_barycentrics(q, np.full(m * m, m))
        assert np.all((u > 0) & (v > 0) & (u + v < 1))
        # Centroids of the m^2 congruent sub-triangles average to the triangle's centroid.
        assert u.mean() == pytest.approx(1 / 3) and v.mean() == pytest.approx(1 / 3)
        assert len(set(zip(np.round(u, 9), np.round(v, 9)))) == m * m


def test_blocking_band0_adds_up_to_the_area(cpu):
    # Band 0 of |n.w| is sqrt(pi) for every normal, so the band-0 sum is sqrt(pi) * area / h^2.
    scene, bounds = random_scene(5)
    grid = make_grid((-3, -3, -1), (3, 3, 3), 12)  # holds every triangle
    prepared = occlusion.prepare_triangles(scene.triangles, grid)
    gv = cpu.geometry_volume(prepared, grid)
    area = 0.5 * np.linalg.norm(np.cross(scene.triangles[:, 1] - scene.triangles[:, 0], scene.triangles[:, 2] - scene.triangles[:, 0]), axis=1).sum()
    assert gv[0].sum() == pytest.approx(sh.ABS_COSINE_BAND0 * area / grid.cell_size**2, rel=1e-5)


def test_a_wall_on_a_face_blocks_light_across_it_not_along_it(cpu):
    grid = make_grid((0, 0, 0), (4, 4, 4), 4)  # 1 m cells
    wall = quad((2.0, -1.0, -1.0), (0, 6, 0), (0, 0, 6))  # the plane x = 2, a corner plane
    prepared = occlusion.prepare_triangles(wall, grid)
    tx, ty, tz = cpu.face_transmittance(cpu.geometry_volume(prepared, grid), grid)
    # Across the wall, straight ahead: fully blocked. Everywhere else along x: open.
    np.testing.assert_allclose(tx[0, :, :, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.delete(tx, 1, axis=3), 1.0)
    # Faces normal to y and z that touch the wall see it edge-on along their main direction.
    assert tz[0].min() > 0.8 and ty[0].min() > 0.8


def test_thin_wall_stops_light_leaking_into_a_closed_box():
    # A sunlit floor outside a closed box made of single-sided planes: the interior gets light only
    # by leaking. With occlusion it must be far darker than without.
    outside = quad((-4, -4, 0), (8, 0, 0), (0, 8, 0))
    room = box((-1, -1, 0.01), (1, 1, 2))
    tris = np.concatenate([outside, room])
    scene = SceneData(tris, np.full((len(tris), 3), 0.8, np.float32), Sun((0.4, 0.3, -1.0), (3, 3, 3)))
    points = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 0.6]])
    normals = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    common = dict(resolution=24, bounds=((-3, -3, 0), (3, 3, 3)), iterations=24, rsm_size=256, backend="cpu")
    open_e = bake(scene, Settings(occlusion=False, **common)).irradiance(points, normals)
    closed_e = bake(scene, Settings(occlusion=True, **common)).irradiance(points, normals)
    print(f"\ninside the box: {closed_e[:, 0]} W/m^2 with occlusion, {open_e[:, 0]} without")
    assert np.all(closed_e < 0.25 * open_e)


@pytest.mark.parametrize("seed", range(3))
def test_gpu_geometry_volume_matches_cpu(cpu, gpu, seed):
    scene, bounds = random_scene(seed, n_boxes=4, n_loose=60)
    grid = make_grid(*bounds, (8, 13, 20)[seed])
    prepared = occlusion.prepare_triangles(scene.triangles, grid)
    expected = cpu.geometry_volume(prepared, grid)
    buffer = gpu.geometry_volume(prepared, grid)
    got = gpu.read_grid(buffer, grid, 6, corners=True)
    assert relative_cell_difference(expected, got) < 1e-3
    # Face transmittances from the same geometry volume.
    t_cpu = cpu.face_transmittance(expected, grid)
    t_gpu = gpu.read_transmittance(gpu.face_transmittance(gpu.upload_grid(expected), grid), grid)
    for a, b in zip(t_cpu, t_gpu):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_huge_triangles_are_clipped_to_the_volume():
    # A 10 km ground plane under a 4 m volume: clipping keeps the sample count small.
    grid = make_grid((-2, -2, 0), (2, 2, 4), 16)
    ground = quad((-5000, -5000, 0.5), (10000, 0, 0), (0, 10000, 0))
    prepared = occlusion.prepare_triangles(ground, grid)
    assert prepared.sample_count < 100_000  # unclipped it would be ~10^13
    inside_area = (4.0 + grid.cell_size) ** 2
    assert prepared.area.sum() == pytest.approx(inside_area, rel=1e-6)


def test_geometry_volume_is_the_same_in_any_chunks(monkeypatch):
    """The samples are made in chunks of whole triangles; each chunk must place its samples on its
    own triangles (a chunk after the first once took its sample indices from the scene's start)."""
    from addon.engine.occlusion import geometry_volume_cpu, prepare_triangles

    rng = np.random.default_rng(5)
    tris = rng.uniform(-1.0, 1.0, (40, 3, 3)).astype(np.float32)
    grid = make_grid((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 12)
    prepared = prepare_triangles(tris, grid)
    whole = geometry_volume_cpu(prepared, grid)
    monkeypatch.setattr("addon.engine.occlusion.SAMPLE_CHUNK", 97)
    np.testing.assert_allclose(geometry_volume_cpu(prepared, grid), whole, rtol=1e-5, atol=1e-7)
