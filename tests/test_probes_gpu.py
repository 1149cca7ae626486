"""Transport 'rays' on the GPU (engine/probes_gpu.py, shaders/gather_probes.comp and
lookup_probes.comp) against the CPU (probes.gather_cpu with Embree, lookup.volume_irradiance_cpu).

Both backends trace the same rays; the GPU's float32 triangle test (Embree's formula, bvh.glsl)
may decide a ray that meets exactly an edge shared by two triangles, or grazes a surface,
differently from Embree. Such a ray is counted, not failed: it must be a tiny fraction of the rays
(RAY_DISAGREEMENT), and every probe whose rays all agree must agree to 1e-4 of its band 0."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from addon.engine import LightVolume, SceneData, Sun, lookup, probes, probes_gpu, sh, surface_light, visibility
from addon.engine.grid import Grid, make_grid
from addon.engine.lookup import volume_irradiance_cpu
from addon.engine.rays import CpuRayTracer
from addon.engine.scene import SceneError
from lpv_testing import box, quad, random_scene

RAYS = 64
MAX_PROBES = 120  # per scene: a subset of the probe mask keeps the tests fast on llvmpipe
RAY_DISAGREEMENT = 2e-3  # the fraction of rays that may meet another triangle on the two backends
SH_TOLERANCE = 1e-4  # of the probe's band 0, where its rays agree


def floor_and_wall() -> tuple[SceneData, Grid]:
    tris = np.concatenate([quad((0, 0, 0), (4, 0, 0), (0, 4, 0)), quad((3, 0, 0), (0, 4, 0), (0, 0, 2.5))])
    albedo = np.array([[0.8, 0.7, 0.6], [0.7, 0.8, 0.6], [0.2, 0.6, 0.9], [0.3, 0.5, 0.9]], np.float32)
    scene = SceneData(tris, albedo, Sun(direction=(0.5, 0.3, -0.8), irradiance=(3.0, 2.5, 2.0)))
    return scene, make_grid((-0.1, -0.1, -0.1), (4.1, 4.1, 2.6), 10)


def probes_under_the_floor() -> tuple[SceneData, Grid]:
    """The floor and wall on a grid whose lowest probes lie 1e-5 cells under the floor: the rays
    that meet it that close are traced again from past it (probes.on_surface_distance)."""
    scene, _ = floor_and_wall()
    h = 0.42
    return scene, Grid((-0.1, -0.1, -0.5 * h - 1e-5 * h), h, (10, 10, 7))


def box_with_a_hole() -> tuple[SceneData, Grid]:
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([2.0, 2.0, 1.5])
    walls = np.delete(box(lo, hi), [2, 3], axis=0)  # all but the top (box: bottom, top, front, back, left, right)
    top = [quad((0, 0, 1.5), (0.8, 0, 0), (0, 2, 0)), quad((1.2, 0, 1.5), (0.8, 0, 0), (0, 2, 0)),
           quad((0.8, 0, 1.5), (0.4, 0, 0), (0, 0.8, 0)), quad((0.8, 1.2, 1.5), (0.4, 0, 0), (0, 0.8, 0))]
    tris = np.concatenate([walls] + top)
    albedo = np.random.default_rng(2).uniform(0.3, 0.9, (len(tris), 3)).astype(np.float32)
    scene = SceneData(tris, albedo, Sun(direction=(0.1, 0.05, -1.0), irradiance=(5.0, 5.0, 5.0)))
    return scene, make_grid((-0.2, -0.2, -0.2), (2.2, 2.2, 1.7), 9)


def random_with_suns() -> tuple[SceneData, Grid]:
    base, bounds = random_scene(4)
    albedo = base.albedo.copy()
    albedo[::7] = 0.0  # black surfaces send nothing back and trace no shadow rays
    suns = [base.suns[0], Sun(direction=(-0.3, 0.6, -0.5), irradiance=(1.0, 0.5, 0.2)), Sun(direction=(0, 0, -1), irradiance=(0, 0, 0))]
    return SceneData(base.triangles, albedo, suns), make_grid(*bounds, 12)


def one_cell() -> tuple[SceneData, Grid]:
    tris = np.concatenate([quad((-1, -1, 0), (2, 0, 0), (0, 2, 0)), quad((0.3, -1, 0), (0, 2, 0), (0.2, 0, 1))])
    scene = SceneData(tris, np.full((len(tris), 3), 0.6, np.float32), Sun(direction=(0.4, 0.2, -1.0), irradiance=(2.0, 2.0, 2.0)))
    return scene, Grid((-0.6, -0.6, -0.3), 1.2, (1, 1, 1))


SCENES = {"floor_and_wall": floor_and_wall, "probes_under_the_floor": probes_under_the_floor, "box_with_a_hole": box_with_a_hole,
          "random_scene": random_with_suns, "one_cell": one_cell}


def probe_subset(scene: SceneData, grid: Grid, seed: int = 0) -> tuple[np.ndarray, visibility.SurfaceData]:
    surfaces = visibility.analyse(scene.triangles, grid)
    cells = np.flatnonzero(surfaces.probe_mask.reshape(-1))
    if len(cells) > MAX_PROBES:
        cells = np.sort(np.random.default_rng(seed).choice(cells, MAX_PROBES, replace=False))
    mask = np.zeros(grid.cell_count, bool)
    mask[cells] = True
    return mask.reshape(grid.shape_zyx), surfaces


def cpu_rays(scene: SceneData, grid: Grid, mask: np.ndarray, rays: int, previous=None):
    """What each ray of probes.gather_cpu meets (primitive after the retrace rule) and brings back
    (radiance), per probe in flat cell order: (P, R) and (P, R, 3)."""
    nx, ny, _ = grid.dims
    cells = np.flatnonzero(mask.reshape(-1))
    h = grid.cell_size
    lo, hi = scene.bounds()
    scale = float(np.max(np.abs(np.concatenate([lo, hi])))) + 1e-30
    centres = np.asarray(grid.origin) + (np.stack([cells % nx, (cells // nx) % ny, cells // (nx * ny)], axis=1) + 0.5) * h
    origins = np.repeat(centres.astype(np.float32), rays, axis=0)
    directions = probes.direction_sets(rays)[probes.set_of(cells)].reshape(-1, 3)
    towards, irradiance = probes.sun_terms(scene)
    on_surface = probes.on_surface_distance(h, scale)
    with CpuRayTracer(scene.triangles) as tracer:
        radiance, _, _ = probes.hit_radiance(tracer, origins, directions, towards, irradiance, scene.albedo, scale,
                                             on_surface, previous)
        hits = tracer.intersect(origins, directions)
        close = np.flatnonzero(hits.distance < on_surface)
        if len(close):
            again = tracer.intersect(origins[close] + directions[close] * np.float32(2.0 * on_surface), directions[close])
            hits.primitive[close] = again.primitive
    return hits.primitive.reshape(len(cells), rays), radiance.reshape(len(cells), rays, 3)


def projected(radiance: np.ndarray, cells: np.ndarray, rays: int) -> np.ndarray:
    """The SH (P, 3, 9) of per-ray radiance (P, R, 3), as probes.gather_cpu projects it."""
    sets = probes.direction_sets(rays)
    basis = sh.eval_band2(sets.reshape(-1, 3).astype(np.float64)).reshape(probes.DIRECTION_SETS, rays, 9) * (4.0 * math.pi / rays)
    return np.matmul(radiance.astype(np.float64).transpose(0, 2, 1), basis[probes.set_of(cells)])


def compare_gathers(gpu, cpu, scene, grid, mask, previous=None) -> dict:
    """GPU against CPU: counts equal, rays that disagree few, probes whose rays agree equal."""
    expected = cpu.gather(scene, grid, mask, RAYS, previous=previous)
    got, record = probes_gpu.gather_gpu(gpu.gpu, scene, grid, mask, RAYS, previous=previous, record_rays=True)
    cells = record["cells"]
    assert len(cells) > 0
    assert (got.probes, got.rays, got.shadow_rays, got.retraced) == (expected.probes, expected.rays, expected.shadow_rays, expected.retraced)
    assert np.array_equal(got.probe_mask, expected.probe_mask)
    primitive, radiance = cpu_rays(scene, grid, mask, RAYS, previous)
    peak = max(float(np.abs(radiance).max()), 1e-30)
    ray_agrees = (record["primitive"] == primitive) & np.all(
        np.abs(record["radiance"] - radiance) <= 1e-4 * np.abs(radiance) + 1e-6 * peak, axis=2)
    disagree = int(np.count_nonzero(~ray_agrees))
    assert disagree <= RAY_DISAGREEMENT * ray_agrees.size, f"{disagree} of {ray_agrees.size} rays differ"

    a = expected.radiance_sh.reshape(3, 9, -1)[:, :, cells].transpose(2, 0, 1).astype(np.float64)  # (P, 3, 9)
    b = got.radiance_sh.reshape(3, 9, -1)[:, :, cells].transpose(2, 0, 1).astype(np.float64)
    band0 = np.abs(a[:, :, 0]).max(axis=1)[:, None, None] + 1e-7 * max(float(np.abs(a[:, :, 0]).max()), 1e-30)
    probe_agrees = np.all(ray_agrees, axis=1)
    error = (np.abs(a - b) / band0).max(axis=(1, 2))
    assert np.all(error[probe_agrees] <= SH_TOLERANCE), f"worst probe whose rays agree: {error[probe_agrees].max():.2e}"
    # Every probe's SH is the projection of the radiance its rays brought back.
    own = projected(record["radiance"], cells, RAYS)
    assert np.all(np.abs(own - b) / band0 <= 1e-5)
    # Cells outside the mask stay black.
    outside = np.ones(grid.cell_count, bool)
    outside[cells] = False
    assert not np.any(got.radiance_sh.reshape(3, 9, -1)[:, :, outside])
    return {"disagree": disagree, "rays": ray_agrees.size, "lit": int(np.count_nonzero(a[:, :, 0] > 0)), "result": got, "expected": expected}


@pytest.mark.parametrize("name", list(SCENES))
def test_first_bounce_matches_the_cpu(gpu, cpu, name):
    scene, grid = SCENES[name]()
    mask, _ = probe_subset(scene, grid)
    out = compare_gathers(gpu, cpu, scene, grid, mask)
    assert out["lit"] > 0
    assert out["expected"].shadow_rays > 0
    if name == "probes_under_the_floor":
        assert out["expected"].retraced > 0


@pytest.mark.parametrize("name, kind", [("box_with_a_hole", "visible"), ("random_scene", "visible"), ("floor_and_wall", "offset")])
def test_further_bounce_matches_the_cpu(gpu, cpu, name, kind):
    scene, grid = SCENES[name]()
    mask, surfaces = probe_subset(scene, grid)
    first = cpu.gather(scene, grid, surfaces.probe_mask, RAYS)
    if kind == "visible":
        previous = LightVolume(grid, first.radiance_sh, probe_mask=surfaces.probe_mask, planes=surfaces.planes,
                               plane_visibility=surfaces.plane_visibility, lookup="visible")
    else:
        previous = LightVolume(grid, first.radiance_sh, lookup="offset")
    # The previous bounce's light on the triangles' lattice (surface_light.py), read on the CPU
    # once: both backends then interpolate the same values at their hits.
    light = surface_light.surface_light(previous, scene.triangles, grid, functools.partial(volume_irradiance_cpu, previous))
    out = compare_gathers(gpu, cpu, scene, grid, mask, light)
    assert out["result"].shadow_rays == 0
    assert out["lit"] > 0


def test_the_backend_gathers_on_the_gpu_with_progress_and_cancellation(gpu, monkeypatch):
    scene, grid = floor_and_wall()
    mask, _ = probe_subset(scene, grid)
    monkeypatch.setattr(probes_gpu, "FIRST_SLICE_RAYS", 16 * RAYS)  # several slices
    monkeypatch.setattr(probes_gpu, "SLICE_SECONDS", 1e-6)
    seen = []
    result = gpu.gather(scene, grid, mask, RAYS, progress=seen.append)
    assert result.probes == int(mask.sum()) and result.rays == result.probes * RAYS
    assert len(seen) > 2 and seen == sorted(seen) and seen[-1] == 1.0
    direct = probes_gpu.gather_gpu(gpu.gpu, scene, grid, mask, RAYS)
    assert np.array_equal(result.radiance_sh, direct.radiance_sh)
    calls = []
    assert gpu.gather(scene, grid, mask, RAYS, should_cancel=lambda: len(calls.append(0) or calls) > 1) is None
    assert len(calls) == 2


def test_no_probes_and_no_triangles(gpu, cpu):
    scene, grid = floor_and_wall()
    empty = np.zeros(grid.shape_zyx, bool)
    result = gpu.gather(scene, grid, empty, RAYS)
    assert (result.probes, result.rays, result.shadow_rays) == (0, 0, 0) and not result.radiance_sh.any()
    nothing = SceneData(np.zeros((0, 3, 3), np.float32), np.zeros((0, 3), np.float32), scene.suns[0])
    for backend in (cpu, gpu):
        with pytest.raises(SceneError):
            backend.gather(nothing, grid, np.ones(grid.shape_zyx, bool), RAYS)


def random_points(rng, grid: Grid, count: int):
    lo, hi = np.asarray(grid.origin), np.asarray(grid.upper)
    margin = 0.3 * (hi - lo)
    points = rng.uniform(lo - margin, hi + margin, (count, 3))  # about a third outside the grid
    normals = rng.normal(size=(count, 3)) * rng.uniform(0.1, 3.0, (count, 1))  # not unit: the lookup normalises
    normals[::37] = 0.0
    return points, normals


def assert_irradiance_close(got, expected):
    peak = max(float(np.abs(expected).max()), 1e-30)
    excess = np.abs(got - expected) - (1e-5 * np.abs(expected) + 1e-6 * peak)
    assert np.all(excess <= 0.0), f"worst excess {excess.max():.3e} over a peak of {peak:.3e}"


@pytest.mark.parametrize("name", ["random_scene", "box_with_a_hole", "one_cell"])
def test_lookups_match_the_cpu(gpu, cpu, name):
    scene, grid = SCENES[name]()
    surfaces = visibility.analyse(scene.triangles, grid)
    rng = np.random.default_rng(3)
    # Light in every cell (traced probes, and random SH elsewhere), so every weight matters.
    radiance = probes.gather_cpu(scene, grid, surfaces.probe_mask, 32).radiance_sh
    radiance = radiance + np.where(surfaces.probe_mask, 0.0, 1.0) * rng.uniform(0.0, 0.2, radiance.shape).astype(np.float32)
    points, normals = random_points(rng, grid, 6000)
    # Points on the surfaces too, where the planes and the back-face ramp decide.
    tris = scene.triangles[rng.integers(0, len(scene.triangles), 3000)].astype(np.float64)
    on = np.einsum("nk,nkj->nj", rng.dirichlet((1, 1, 1), 3000), tris)
    points = np.concatenate([points, on])
    normals = np.concatenate([normals, np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]) * rng.choice([-1, 1], (3000, 1))])
    # The planes' traced visibility: the analysis's where it traces it, and random fractions.
    random_visibility = rng.uniform(0.0, 1.0, (surfaces.planes.shape[0], 8) + surfaces.planes.shape[2:]).astype(np.float32)
    random_visibility[rng.uniform(size=random_visibility.shape) < 0.3] = 0.0
    levels = [
        LightVolume(grid, radiance, probe_mask=surfaces.probe_mask, planes=surfaces.planes, lookup="visible"),
        LightVolume(grid, radiance, probe_mask=surfaces.probe_mask, planes=surfaces.planes, plane_visibility=random_visibility, lookup="visible"),
        LightVolume(grid, radiance, lookup="visible"),  # no mask, no planes
        *([LightVolume(grid, radiance, probe_mask=surfaces.probe_mask, planes=surfaces.planes, plane_visibility=surfaces.plane_visibility,
                       lookup="visible")] if surfaces.plane_visibility is not None else []),
        LightVolume(grid, radiance, lookup="offset"),
    ]
    for level in levels:
        expected = lookup.volume_irradiance_cpu(level, points, normals)
        got = gpu.volume_irradiance(level, points, normals)
        assert got.shape == expected.shape == (len(points), 3) and got.dtype == np.float32
        assert np.any(expected > 0.0)
        assert_irradiance_close(got, expected)
        assert not np.any(got[np.all(normals == 0.0, axis=1)])


def test_offset_lookup_of_intensity_matches_the_cpu(gpu):
    grid = make_grid((0, 0, 0), (2, 1, 1), 6)
    rng = np.random.default_rng(4)
    intensity = rng.uniform(0.0, 1.0, (3, 4) + grid.shape_zyx).astype(np.float32)
    intensity[:, 1:] *= 0.5
    level = LightVolume.from_intensity(grid, intensity)
    points, normals = random_points(rng, grid, 4000)
    expected = lookup.volume_irradiance_cpu(level, points, normals)
    assert_irradiance_close(probes_gpu.volume_irradiance_gpu(gpu.gpu, level, points, normals), expected)
    assert_irradiance_close(gpu.volume_irradiance(level, points, normals), expected)  # lookup.comp
    assert probes_gpu.volume_irradiance_gpu(gpu.gpu, level, np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 3)
