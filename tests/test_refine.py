"""The refined level (refine.py): the sparse surface analysis and lookup it reads with agree with
the dense ones, its probes are of the kinds the module says, and at a concave corner by an
opening it reads closer to the exact light than the coarse level does."""

from __future__ import annotations

import numpy as np
import pytest

from addon.engine import Settings, bake, lookup, refine, visibility
from addon.engine.grid import Grid
from addon.engine.probes import point_irradiance_cpu
from lpv_testing import window_room

pytest.importorskip("embreex")


# The room's bounds with a margin that puts its walls and ceiling between the probes and away
# from the middles between them at 16 cells (phases 0.21 and 0.38 of a cell), where the refined
# level can refine them (refine.on_midplanes).
BOUNDS = ((-0.55, -0.55, -0.3), (4.6, 4.6, 2.8))


@pytest.fixture(scope="module")
def room():
    scene = window_room()
    return scene, bake(scene, Settings(transport="rays", resolution=16, bounds=BOUNDS, rays=128, backend="cpu"))


def test_region_analysis_matches_the_whole_grid(room):
    """visibility.analyse over a region (every dual cell, or some with only the triangles near
    them sampled) gives each of its cells the pieces the whole grid's analysis gives it."""
    scene, vol = room
    grid = refine.nested_grid(vol.grid)
    whole = visibility.analyse(scene.triangles, grid)
    every = np.arange(int(np.prod(visibility.dual_dims(grid))))
    sparse = visibility.analyse(scene.triangles, grid, every)
    for name in ("planes", "anchors", "plane_visibility"):
        np.testing.assert_array_equal(getattr(sparse, name), getattr(whole, name).reshape(getattr(whole, name).shape[:2] + (-1,)))
    np.testing.assert_array_equal(sparse.probe_mask, whole.probe_mask)
    flags = refine.refinement_flags(vol)
    region = refine.region_of(flags, grid)
    near = refine.triangles_near(scene.triangles, vol.grid, flags)
    assert 0 < len(near) < len(scene.triangles) or len(scene.triangles) < 40
    part = visibility.analyse(scene.triangles, grid, region, near)
    for name in ("planes", "anchors"):
        np.testing.assert_array_equal(getattr(part, name), getattr(whole, name).reshape(getattr(whole, name).shape[:2] + (-1,))[:, :, region])


def test_sparse_lookup_reads_as_the_dense_one(room):
    """lookup.probe_irradiance_cpu over a region (the dual cells the points lie in) and a probe
    list (the traced probes) reads what the dense lookup reads."""
    scene, vol = room
    rng = np.random.default_rng(5)
    points = rng.uniform((0.05, 0.05, 0.05), (3.95, 3.95, 2.45), (200, 3))
    points[:, 2] = np.where(rng.random(200) < 0.5, 0.0, 2.5)  # floor and ceiling
    normals = np.where(points[:, 2:3] > 1.0, [[0.0, 0.0, -1.0]], [[0.0, 0.0, 1.0]])
    # and points in the air, whose dual cells hold no surface and some untraced corner probes
    air = rng.uniform((0.5, 0.5, 0.9), (3.5, 3.5, 1.6), (100, 3))
    points, normals = np.concatenate([points, air]), np.concatenate([normals, rng.normal(size=(100, 3))])
    dense = lookup.probe_irradiance_cpu(vol.radiance_sh, vol.probe_mask, vol.planes, vol.grid, points, normals,
                                        vol.plane_visibility, vol.anchors)
    K = vol.planes.shape[0]
    dual = visibility.dual_cell(vol.grid, points)
    ddims = visibility.dual_dims(vol.grid)
    cells = np.unique(dual[:, 0] + ddims[0] * (dual[:, 1] + ddims[1] * dual[:, 2]))
    probes = np.flatnonzero(vol.probe_mask.reshape(-1))
    assert len(cells) < vol.planes[0, 0].size and len(probes) < vol.probe_mask.size

    def columns(data, width):
        return data.reshape(K, width, -1)[:, :, cells]

    sparse = lookup.probe_irradiance_cpu(vol.radiance_sh.reshape(3, 9, -1)[:, :, probes], np.ones(len(probes), dtype=bool),
                                         columns(vol.planes, 4), vol.grid, points, normals, columns(vol.plane_visibility, 8),
                                         columns(vol.anchors, 4), region=cells, probe_ids=probes)
    assert dense[:200].max() > 0.0 and dense[200:].max() > 0.0
    np.testing.assert_allclose(sparse, dense, rtol=1e-6, atol=1e-9)


def test_probe_kinds_and_the_ring():
    """Along an axis fine index 2i is coarse probe i, 2i + 1 the middle of coarse dual cell i; a
    probe is traced when a coarse dual cell holding it is flagged (with the ring) or when all of
    them are (without)."""
    flags = np.zeros((3, 3, 3), dtype=bool)
    flags[1, 1, 1] = True
    probes = np.array([[2, 2, 2], [3, 3, 3], [2, 3, 3], [4, 3, 3], [1, 1, 1], [3, 3, 5]])
    coarse, traced = refine.probe_kinds(flags, probes, ring=True)
    assert coarse.tolist() == [True, False, False, False, False, False]
    # inside cell (1, 1, 1); on its faces; in cell (0, 0, 0); in cell (1, 1, 2), which is not flagged
    assert traced.tolist() == [False, True, True, True, False, False]
    _, inside = refine.probe_kinds(flags, probes, ring=False)
    assert inside.tolist() == [False, True, False, False, False, False]  # a face probe has an unflagged neighbour
    ring = refine.dilated(flags)
    assert ring.sum() == 27 and refine.dilated(np.zeros_like(flags)).sum() == 0


def test_nested_grid_keeps_the_coarse_probes():
    grid = Grid((0.0, 1.0, -2.0), 0.4, (5, 6, 7))
    fine = refine.nested_grid(grid)
    assert fine.dims == (9, 11, 13) and fine.cell_size == pytest.approx(0.2)
    coarse_centres = np.asarray(grid.origin) + (np.array([[1, 2, 3]]) + 0.5) * grid.cell_size
    fine_centres = np.asarray(fine.origin) + (np.array([[2, 4, 6]]) + 0.5) * fine.cell_size
    np.testing.assert_allclose(fine_centres, coarse_centres)


def test_refined_level_reads_a_concave_corner_closer_to_the_exact_light(room):
    """On the ceiling 2-10 cm from the opening's wall the light falls from 0.11 to 0.07 W/m^2
    towards the lintel (exact, 1,024 rays per point), and the probes a cell away read 0.21. Its
    flagged cells are a line one cell thick along the corner: without the ring every fine probe
    they read lies on a face with an unflagged cell and holds the coarse light, so the level
    reads as the coarse one does; with the ring (the cells around traced too) its probes, half a
    cell away, read it with at most 0.6 of the coarse level's error. Farther along the ceiling
    neither is worse (30 points per distance)."""
    scene, vol = room
    ys = np.linspace(1.2, 2.8, 10)
    for ring, near_bound in ((False, 1.01), (True, 0.6)):
        level = refine.refine(scene, vol, 128, ring=ring)
        assert level.traced > 0 and level.interpolated > 0
        for distances, bound in (((0.02, 0.05, 0.1), near_bound), ((0.3, 0.5), 1.05)):
            points = np.array([[x, y, 2.5] for x in distances for y in ys])
            normals = np.tile([0.0, 0.0, -1.0], (len(points), 1))
            exact = point_irradiance_cpu(scene, points, normals, 1024)[:, 0]
            coarse = np.abs(vol.irradiance(points, normals)[:, 0] - exact).mean()
            refined = np.abs(refine.refined_irradiance_cpu(vol, level, points, normals)[:, 0] - exact).mean()
            assert refined <= bound * coarse, (ring, distances, refined, coarse, exact.mean())


def test_refine_takes_a_one_bounce_rays_level_only(room):
    scene, vol = room
    two = bake(scene, Settings(transport="rays", resolution=8, bounds=BOUNDS, rays=16, backend="cpu", bounces=2))
    with pytest.raises(ValueError, match="bounces"):
        refine.refine(scene, two, 16)
