"""Transport 'ordinates' end to end (bake.py's _bake_ordinates): the face transmittance along the
axes, flux bookkeeping, both backends, walls, bounces and accuracy against the exact first bounce."""

import numpy as np
import pytest

from addon.engine import Settings, bake, occlusion
from addon.engine.grid import make_grid
from lpv_testing import box, quad, random_scene, relative_cell_difference

ORDINATES = dict(transport="ordinates", ordinate_resolution=4, rsm_size=256, iterations=48)


def test_axis_transmittance_a_wall_on_a_face_plane_closes_it_and_a_floor_blocks_nothing_sideways():
    grid = make_grid((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0), 8)  # h = 0.5: x = 0.5 is a face plane
    floor = quad((-2, -2, 0), (4, 0, 0), (0, 4, 0))
    wall = quad((0.5, -2, 0), (0, 4, 0), (0, 0, 2))
    prepared = occlusion.prepare_triangles(np.concatenate([floor, wall]), grid)
    tx, ty, tz = occlusion.axis_face_transmittance(prepared, grid)
    assert tx.shape == (1, 4, 8, 7) and ty.shape == (1, 4, 7, 8) and tz.shape == (1, 3, 8, 8)
    face = int(round((0.5 + 2.0) / 0.5)) - 1  # the x-face at x = 0.5: entry 4
    np.testing.assert_array_equal(tx[0, :, :, face], 0.0)  # the wall covers its faces whole
    others = np.delete(tx[0], face, axis=2)
    np.testing.assert_array_equal(others, 1.0)  # the floor blocks no light running along it
    np.testing.assert_array_equal(ty, 1.0)
    np.testing.assert_array_equal(tz, 1.0)  # nor light rising from it (it lies on the grid's bottom)


def test_axis_transmittance_of_a_tilted_plane_covers_each_row_once():
    """A plane at 30 degrees to the x-faces: in every row of x-faces (fixed y, z cell) it crosses,
    its piece there projects along x onto the whole face (length h / cos 30 in the row's slab,
    times |n_x| = cos 30): the row's blocking sums to 1 whatever the tilt, split between the one
    or two faces whose boxes the piece falls in."""
    grid = make_grid((0.0, 0.0, 0.0), (4.0, 4.0, 4.0), 8)
    angle = np.radians(30.0)
    along = np.array([-np.sin(angle), np.cos(angle), 0.0])
    plane = quad(np.array([2.0, 2.0, 0.0]) - 6 * along, 12 * along, (0.0, 0.0, 4.0))
    tx, _, _ = occlusion.axis_face_transmittance(occlusion.prepare_triangles(plane, grid), grid)
    rows = (1.0 - tx[0]).sum(axis=2)  # (z, y)
    # Sub-triangles (edges up to a quarter cell) are binned whole, by their centroid, which moves
    # up to a tenth of a row's cover into the next row (measured 0.90-1.05); the mean is exact.
    np.testing.assert_allclose(rows, 1.0, rtol=0.12)
    assert rows.mean() == pytest.approx(1.0, rel=0.02)


@pytest.mark.parametrize("seed", range(2))
def test_flux_is_conserved_and_the_backends_agree(cpu, gpu, seed):
    """Injected = occluded + left the grid + still in the last step (a fixed step count), on
    both backends, and the two backends' volumes and irradiance agree."""
    scene, bounds = random_scene(seed)
    common = dict(resolution=12, bounds=bounds, occlusion=True, **ORDINATES, converge_fraction=0.0)
    volumes = [bake(scene, Settings(backend=b, **common)) for b in ("cpu", "gpu")]
    for vol in volumes:
        f = vol.stats["flux"]
        balance = sum(f["occluded"]) + sum(f["left_grid"]) + sum(f["in_last_step"])
        assert balance == pytest.approx(sum(f["injected"]), rel=1e-4)
    assert volumes[1].stats["backend"] == "gpu"
    assert relative_cell_difference(volumes[0].radiance_sh, volumes[1].radiance_sh) < 1e-3
    rng = np.random.default_rng(seed)
    points = rng.uniform([-1.9, -1.9, 0.05], [1.9, 1.9, 1.9], (500, 3))
    normals = rng.normal(size=(500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    a, b = (v.irradiance(points, normals) for v in volumes)
    significant = a >= 1e-3 * a.max()
    assert np.max(np.abs(a - b)[significant] / a[significant]) < 1e-3


def test_walls_on_face_planes_keep_almost_all_light_out():
    """A closed single-plane box on a sunlit ground, its walls on the cells' face planes: the
    transmittance closes the faces they cover, so its inner faces stay nearly dark however thin
    the walls are. Not entirely: sub-triangles are binned whole by their centroid, so a face
    along a triangle's edges gets 0.9-1.05 of its cover (the tilted-plane test) and lets up to a
    tenth through; measured 4.4% of the lit outside wall at most. (Walls that cut a cell are not
    sealed: that cell holds the light of both sides; the rays transport's probes are what seal
    those.)"""
    ground = quad((-20, -20, 0), (40, 0, 0), (0, 40, 0))
    tris = np.concatenate([ground, box((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))])
    from addon.engine import SceneData, Sun

    scene = SceneData(tris, np.full((len(tris), 3), 0.6, np.float32), Sun((0.6, 0.3, -0.5), (3.0, 3.0, 3.0)))
    vol = bake(scene, Settings(bounds=((-2.0, -2.0, 0.0), (2.0, 2.0, 3.0)), resolution=16, backend="cpu", **ORDINATES))
    rng = np.random.default_rng(1)
    inside, inside_n = [], []  # on every inner face, facing into the box
    for axis in range(3):
        for side in (-1, 1):
            # Within the last interior cells' centres (+-0.875 m, 0.125-1.875 m): the trilinear
            # lookup of a point beyond them reads a cell outside.
            p = rng.uniform(-0.85, 0.85, (30, 3))
            p[:, 2] = rng.uniform(0.15, 1.85, 30)
            p[:, axis] = side * (1 - 1e-3) if axis < 2 else (1e-3 if side < 0 else 2 - 1e-3)
            n = np.zeros((30, 3))
            n[:, axis] = -side
            inside.append(p)
            inside_n.append(n)
    inside, inside_n = np.concatenate(inside), np.concatenate(inside_n)
    outside = np.column_stack([np.full(50, -1.0 - 1e-3), rng.uniform(-0.9, 0.9, 50), rng.uniform(0.1, 1.9, 50)])
    lit = vol.irradiance(outside, np.tile([-1.0, 0.0, 0.0], (50, 1)))  # the sunlit side, facing the lit ground
    dark = vol.irradiance(inside, inside_n)
    assert lit.mean() > 0.1
    print(f"\ninside at most {dark.max() / lit.mean():.2%} of the lit outside wall")
    classic = bake(scene, Settings(bounds=((-2.0, -2.0, 0.0), (2.0, 2.0, 3.0)), resolution=16, backend="cpu", transport="lpv",
                                   rsm_size=256, iterations=48))
    classic_dark = classic.irradiance(inside, inside_n)
    print(f"median inside {np.median(dark) / lit.mean():.2%}, the classic kernel's {np.median(classic_dark) / lit.mean():.2%}")
    assert dark.max() <= 0.06 * lit.mean()
    assert np.median(dark) <= 0.02 * lit.mean()
    assert np.median(dark) <= 0.3 * np.median(classic_dark)  # measured 0.17


def test_a_closed_box_reemits_rho_of_what_it_receives():
    """Bounce 2 is re-emitted from the surfaces lit by bounce 1: in a box closed but for a small
    opening, what bounce 1 carries arrives on the walls (the lookup of the propagated light), so
    bounce 2's flux is about rho times bounce 1's: the propagation and the lookup neither lose
    nor add light to the next bounce."""
    from addon.engine import SceneData, Sun

    rho = 0.5
    walls = box((-1, -1, 0), (1, 1, 2))
    walls = walls[~np.isclose(walls[:, :, 2], 2.0).all(axis=1)]
    lid = [quad((-1, -1, 2), (2, 0, 0), (0, 0.75, 0)), quad((-1, 0.25, 2), (2, 0, 0), (0, 0.75, 0)),
           quad((-1, -0.25, 2), (0.75, 0, 0), (0, 0.5, 0)), quad((0.25, -0.25, 2), (0.75, 0, 0), (0, 0.5, 0))]
    tris = np.concatenate([walls] + lid)
    scene = SceneData(tris, np.full((len(tris), 3), rho, np.float32), Sun((0.0, 0.0, -1.0), (3.0, 3.0, 3.0)))
    vol = bake(scene, Settings(bounds=((-1, -1, 0), (1, 1, 2)), resolution=16, backend="cpu", bounces=3,
                               **{**ORDINATES, "iterations": 96}, converge_fraction=0.001))
    flux = [sum(b) for b in vol.stats["bounce_flux"]]
    ratios = [flux[k + 1] / flux[k] for k in range(len(flux) - 1)]
    print(f"\nbounce flux ratios {ratios}")
    for r in ratios:
        assert r == pytest.approx(rho, rel=0.1), ratios


def test_error_falls_with_resolution_and_beats_the_classic_kernel_on_cornell_open():
    """Against the exact one-bounce irradiance at points on cornell_open's surfaces, the error
    falls from 16^3 to 32^3 (the classic kernel's rises) and is below the classic kernel's."""
    from test_rays_transport import surface_points

    from addon.engine import probes
    from sample_scenes import procedural

    sample = procedural.load("cornell_open")
    points, normals = surface_points(sample.scene, sample.bounds, 400)
    exact = probes.point_irradiance_cpu(sample.scene, points, normals, 1024).astype(np.float64)

    def error(**settings) -> float:
        vol = bake(sample.scene, Settings(bounds=sample.bounds, backend="cpu", rsm_size=1024, converge_fraction=0.01, **settings))
        e = vol.irradiance(points, normals).astype(np.float64)
        return float(np.sqrt(np.mean((e - exact) ** 2) / np.mean(exact**2)))

    ordinates = [error(transport="ordinates", resolution=r, iterations=4 * r) for r in (16, 32)]
    classic = error(transport="lpv", resolution=32, iterations=128)
    print(f"\nordinates {ordinates}, classic at 32^3 {classic:.3f}")
    assert ordinates[1] < ordinates[0]
    assert ordinates[1] < 0.6 * classic


def test_a_moving_sun_reuses_the_surfaces_from_the_stage_cache(tmp_path):
    """The lookup's surface pieces (the rays transport's stage 'surfaces') depend on the triangles
    and the grid only: a second frame with another sun reads them from the cache, with the face
    transmittance, and still reads every cell (its probe mask is all set)."""
    from addon.engine import SceneData, Sun
    from addon.engine.cache import StageCache

    scene, bounds = random_scene(1)
    cache = StageCache(tmp_path)
    settings = Settings(resolution=10, bounds=bounds, backend="cpu", **ORDINATES)
    first = bake(scene, settings, cache=cache)
    assert "surfaces" not in first.stats["reused"]
    moved = SceneData(scene.triangles, scene.albedo, Sun((0.3, -0.2, -1.0), (3.0, 3.0, 3.0)))
    second = bake(moved, settings, cache=cache)
    assert {"surfaces", "occlusion"} <= set(second.stats["reused"])
    assert first.probe_mask.all() and second.probe_mask.all()
