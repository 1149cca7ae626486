"""The sample scenes and the main job: every scene builds, bakes and renders; the geometry is what
each scene's docstring says (sizes, triangle counts, windings, tiles, the sealed room sealed); the
job's contract (files written, one-line error and non-zero exit on failure) holds."""

import dataclasses
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from addon.engine import Settings, bake
from lpv_testing import ROOT
from sample_scenes import procedural
from tools import raycast

# Scenes where no light can reach what the camera sees: their exact indirect light there is 0, so
# a bake's bounce light there is a leak, never something to require.
SEALED = {"sealed_room"}


@pytest.mark.parametrize("name", sorted(procedural.SCENES))
def test_scene_bakes_and_bounce_light_only_adds(name):
    sample = procedural.load(name)
    lo, hi = (np.array(b) for b in sample.bounds)
    assert np.all(hi > lo)
    vol = bake(sample.scene, Settings(resolution=12, bounds=sample.bounds, iterations=8, rsm_size=128, backend="cpu"))
    assert np.all(np.array(vol.stats["flux"]["injected"]) > 0)
    camera = dataclasses.replace(sample.camera, width=48, height=36)
    hits = raycast.trace_camera(sample.scene, camera)
    assert hits.hit.mean() > 0.5  # the camera looks at the scene
    direct = raycast.direct_irradiance(sample.scene, hits)
    indirect = np.zeros_like(direct)
    indirect[hits.hit] = vol.irradiance(hits.position[hits.hit], hits.normal[hits.hit])
    assert np.all(np.isfinite(indirect)) and indirect.min() >= 0.0
    if name in SEALED:
        assert raycast.luminance(direct).max() == 0.0  # no sunlight gets in
        return
    assert indirect.max() > 0.0
    # Somewhere in the image the sun does not reach but bounce light does.
    shadowed = hits.hit & (raycast.luminance(direct) == 0.0)
    assert (raycast.luminance(indirect)[shadowed] > 0.0).any()


def triangle_normals(triangles: np.ndarray) -> np.ndarray:
    """Unit normals following each triangle's winding."""
    tris = triangles.astype(np.float64)
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return cross / np.linalg.norm(cross, axis=1, keepdims=True)


def triangle_areas(triangles: np.ndarray) -> np.ndarray:
    tris = triangles.astype(np.float64)
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


@pytest.mark.parametrize("name", sorted(procedural.SCENES))
def test_tiles_are_small_and_not_degenerate(name):
    """Every triangle is half of a tile no longer than MAX_TILE_EDGE: its two shorter edges are
    at most that long (the longest may be the tile's diagonal)."""
    triangles = procedural.load(name).scene.triangles.astype(np.float64)
    edges = np.sort(np.linalg.norm(triangles - np.roll(triangles, 1, axis=1), axis=2), axis=1)
    assert edges[:, 1].max() <= procedural.MAX_TILE_EDGE + 1e-5
    assert triangle_areas(triangles).min() > 1e-8


@pytest.mark.parametrize("name", sorted(procedural.SCENES))
def test_the_camera_sees_only_front_faces(name):
    """The windings mean something: every surface the camera sees faces it (walls face into the
    space they bound, solids face out)."""
    pytest.importorskip("embreex")
    from addon.engine.rays import CpuRayTracer

    sample = procedural.load(name)
    camera = dataclasses.replace(sample.camera, width=160, height=120)
    origins, directions = raycast.camera_rays(camera)
    with CpuRayTracer(sample.scene.triangles) as tracer:
        hits = tracer.intersect(np.ascontiguousarray(origins, dtype=np.float32), directions.astype(np.float32))
    seen = hits.primitive >= 0
    assert seen.mean() > 0.5
    facing_away = np.einsum("ij,ij->i", hits.normal[seen], directions[seen]) >= 0.0
    assert not facing_away.any(), f"{facing_away.sum()} pixels see a back face, e.g. triangle {hits.primitive[seen][facing_away][0]}"


ROOM = procedural.PLANE_ROOM_SIZE


def inside_room_box(points: np.ndarray, tolerance: float = 1e-5) -> np.ndarray:
    return np.all((points >= -tolerance) & (points <= np.array(ROOM) + tolerance), axis=-1)


@pytest.mark.parametrize("name", ["plane_room", "sealed_room"])
def test_plane_rooms_are_planes_on_open_ground(name):
    sample = procedural.load(name)
    triangles = sample.scene.triangles.astype(np.float64)
    normals, areas = triangle_normals(triangles), triangle_areas(triangles)
    centroids = triangles.mean(axis=1)
    in_room = np.all(inside_room_box(triangles), axis=1)
    # The ground: everything not in the room, level with the floor, facing up, 30 x 30 m less the
    # room's footprint, which is exactly the hole.
    ground = ~in_room
    assert np.all(np.abs(triangles[ground][..., 2]) < 1e-6) and np.all(normals[ground, 2] > 0.999)
    side = procedural.PLANE_ROOM_GROUND_SIDE
    assert areas[ground].sum() == pytest.approx(side * side - ROOM[0] * ROOM[1], rel=1e-6)
    centre = np.array([ROOM[0] / 2, ROOM[1] / 2])
    np.testing.assert_allclose(triangles[ground][..., :2].reshape(-1, 2).min(axis=0), centre - side / 2, atol=1e-5)
    np.testing.assert_allclose(triangles[ground][..., :2].reshape(-1, 2).max(axis=0), centre + side / 2, atol=1e-5)
    # The room's shell: single planes on the faces of its box, each facing into the room.
    on_box_face = np.zeros(len(triangles), dtype=bool)
    for axis in range(3):
        for value in (0.0, ROOM[axis]):
            on_box_face |= np.all(np.abs(triangles[..., axis] - value) < 1e-6, axis=1)
    shell = in_room & on_box_face
    towards_middle = np.array(ROOM) / 2 - centroids[shell]
    assert np.all(np.einsum("ij,ij->i", normals[shell], towards_middle) > 0.0)
    floor = shell & (np.abs(centroids[:, 2]) < 1e-6)
    assert areas[floor].sum() == pytest.approx(ROOM[0] * ROOM[1], rel=1e-6)  # the floor is whole, under the room
    ceiling = shell & (np.abs(centroids[:, 2] - ROOM[2]) < 1e-6)
    assert areas[ceiling].sum() == pytest.approx(ROOM[0] * ROOM[1], rel=1e-6)
    walls = shell & ~floor & ~ceiling
    wall_area = 2 * (ROOM[0] + ROOM[1]) * ROOM[2]
    window = procedural.PLANE_ROOM_WINDOW
    window_area = np.ptp(window[1]) * np.ptp(window[2])
    assert areas[walls].sum() == pytest.approx(wall_area - (window_area if name == "plane_room" else 0.0), rel=1e-6)
    # The furniture stands on the floor, clear of the walls and the ceiling.
    furniture = triangles[in_room & ~shell].reshape(-1, 3)
    assert len(furniture) and furniture[:, 2].min() == 0.0 and furniture[:, 2].max() < ROOM[2] - 0.1
    assert np.all((furniture[:, :2] > 0.01) & (furniture[:, :2] < np.array(ROOM[:2]) - 0.01))
    # Bounds: the room's box grown by the margin on every side.
    margin = procedural.PLANE_ROOM_MARGIN
    np.testing.assert_allclose(sample.bounds[0], (-margin,) * 3)
    np.testing.assert_allclose(sample.bounds[1], np.array(ROOM) + margin)
    assert inside_room_box(np.array(sample.camera.position)) and inside_room_box(np.array(sample.camera.target))
    assert np.all(sample.scene.suns[0].direction[2] < 0.0)
    elevation = math.degrees(math.asin(-sample.scene.suns[0].direction[2]))
    assert elevation == pytest.approx(35.0, abs=1e-4)


def test_sealed_room_is_plane_room_without_its_window():
    plane, sealed = procedural.load("plane_room"), procedural.load("sealed_room")
    assert (plane.camera, plane.bounds) == (sealed.camera, sealed.bounds)
    assert plane.scene.suns == sealed.scene.suns
    # Everything off the window wall (y = 0, inside the room's span) is the same.
    def off_window_wall(scene):
        tris = scene.triangles.astype(np.float64)
        wall = np.all(np.abs(tris[..., 1]) < 1e-6, axis=1) & np.all(inside_room_box(tris), axis=1)
        return tris[~wall], scene.albedo[~wall]
    for a, b in zip(off_window_wall(plane.scene), off_window_wall(sealed.scene)):
        np.testing.assert_array_equal(a, b)


def fibonacci_directions(count: int) -> np.ndarray:
    """`count` unit vectors spread evenly over the sphere."""
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    azimuth = math.pi * (1.0 + math.sqrt(5.0)) * k
    radial = np.sqrt(1.0 - z * z)
    return np.stack([radial * np.cos(azimuth), radial * np.sin(azimuth), z], axis=1)


# Points in the room's air, clear of the table and the cabinet: the middle, the corners, near the
# window and under the ceiling.
ROOM_POINTS = np.array([(2.5, 2.0, 1.4), (0.8, 0.6, 0.4), (4.6, 0.4, 2.5), (4.7, 3.7, 0.2), (0.9, 2.0, 2.6), (2.2, 0.3, 1.5), (2.6, 3.8, 1.0)])


def escaping_rays(name: str, directions: np.ndarray):
    """(origins, directions) of the rays from ROOM_POINTS in `directions` that hit nothing at all."""
    pytest.importorskip("embreex")
    from addon.engine.rays import CpuRayTracer

    scene = procedural.load(name).scene
    origins = np.repeat(ROOM_POINTS, len(directions), axis=0)
    rays = np.tile(directions, (len(ROOM_POINTS), 1))
    with CpuRayTracer(scene.triangles) as tracer:
        blocked = tracer.occluded(origins.astype(np.float32), rays.astype(np.float32))
    return origins[~blocked], rays[~blocked]


def test_sealed_room_is_sealed():
    """No ray from inside the closed room gets out, in any direction: no light can get in."""
    assert np.all(inside_room_box(ROOM_POINTS))
    origins, _ = escaping_rays("sealed_room", fibonacci_directions(20_000))
    assert len(origins) == 0, f"{len(origins)} rays escape, e.g. from {origins[0]}"


def test_plane_room_lets_light_in_through_its_window_only():
    origins, rays = escaping_rays("plane_room", fibonacci_directions(20_000))
    assert len(origins) > 100
    # Each escaping ray leaves through the window: where it crosses the window wall's plane (y = 0)
    # is inside the window's opening (x in [1.4, 3.0], z in [0.9, 2.2]).
    assert np.all(rays[:, 1] < 0.0)
    t = -origins[:, 1] / rays[:, 1]
    crossing = origins + t[:, None] * rays
    wall, hole_u, hole_v = procedural.PLANE_ROOM_WINDOW
    x_span = (ROOM[0] - hole_u[1], ROOM[0] - hole_u[0])  # the -y wall's edge_u runs from x = 5 to 0
    assert wall == "-y"
    assert np.all((crossing[:, 0] > x_span[0] - 1e-4) & (crossing[:, 0] < x_span[1] + 1e-4))
    assert np.all((crossing[:, 2] > hole_v[0] - 1e-4) & (crossing[:, 2] < hole_v[1] + 1e-4))


def test_plane_room_sun_patch_is_on_the_floor_inside():
    """The sun shines in through the window onto the floor: a patch the size of the window's
    opening projected along the sun, less the table's shadow."""
    sample = procedural.load("plane_room")
    grid = np.meshgrid(np.linspace(0.05, ROOM[0] - 0.05, 60), np.linspace(0.05, ROOM[1] - 0.05, 48), [0.001], indexing="ij")
    floor_points = np.stack(grid, axis=-1).reshape(-1, 3)
    pytest.importorskip("embreex")
    from addon.engine.rays import CpuRayTracer

    towards_sun = -np.asarray(sample.scene.suns[0].direction, dtype=np.float32)
    with CpuRayTracer(sample.scene.triangles) as tracer:
        lit = ~tracer.occluded(floor_points.astype(np.float32), np.broadcast_to(towards_sun, floor_points.shape).copy())
    lit_area = lit.mean() * ROOM[0] * ROOM[1]
    # The window's opening projected along the sun onto the floor, less the table's shadow.
    _, hole_u, hole_v = procedural.PLANE_ROOM_WINDOW
    patch_area = np.ptp(hole_u) * np.ptp(hole_v) * abs(towards_sun[1]) / towards_sun[2]
    assert 0.7 * patch_area < lit_area < 1.05 * patch_area


def test_atrium_is_large_fast_and_in_its_bounds():
    seconds = []
    for _ in range(3):
        start = time.perf_counter()
        sample = procedural.load("atrium")
        seconds.append(time.perf_counter() - start)
    assert min(seconds) < 2.0
    triangles = sample.scene.triangles
    assert 100_000 <= len(triangles) <= 200_000
    # The bounds are the building's box: they hold all of it, and it fills them.
    points = triangles.reshape(-1, 3)
    np.testing.assert_allclose(points.min(axis=0), sample.bounds[0], atol=1e-5)
    np.testing.assert_allclose(points.max(axis=0), sample.bounds[1], atol=1e-5)
    np.testing.assert_allclose(sample.bounds[1], (procedural.ATRIUM_SIDE, procedural.ATRIUM_SIDE, procedural.ATRIUM_HEIGHT))
    # Light stone with one coloured wall among the albedos; the camera on the ground floor.
    assert any(np.allclose(a, procedural.OCHRE) for a in np.unique(sample.scene.albedo, axis=0))
    assert 0.0 < sample.camera.position[2] < 3.4


def test_atrium_sun_reaches_the_court_floor_and_one_arcade():
    """Through the skylight the sun lights part of the court's floor and the court face of the
    x = 9 arcade; the x = 3 arcade's court face turns away from it."""
    pytest.importorskip("embreex")
    from addon.engine.rays import CpuRayTracer

    sample = procedural.load("atrium")
    triangles = sample.scene.triangles.astype(np.float64)
    normals, areas, centroids = triangle_normals(triangles), triangle_areas(triangles), triangles.mean(axis=1)
    towards_sun = -np.asarray(sample.scene.suns[0].direction)
    origins = centroids + 1e-3 * normals
    with CpuRayTracer(sample.scene.triangles) as tracer:
        shadowed = tracer.occluded(origins.astype(np.float32), np.broadcast_to(towards_sun, origins.shape).astype(np.float32))
    lit = (normals @ towards_sun > 0.0) & ~shadowed
    court = np.all((centroids[:, :2] > 3.2) & (centroids[:, :2] < 8.8), axis=1)
    floor = court & (np.abs(centroids[:, 2]) < 1e-6)
    assert areas[floor & lit].sum() > 3.0
    def arcade_face(x, facing):
        return (np.abs(centroids[:, 0] - x) < 1e-6) & (normals[:, 0] * facing > 0.999)
    east, west = arcade_face(8.8, -1.0), arcade_face(3.2, 1.0)
    assert areas[east & lit].sum() > 0.5 * areas[east].sum() and areas[west & lit].sum() == 0.0
    assert not lit[np.all(np.isclose(sample.scene.albedo, procedural.OCHRE), axis=1)].any()  # bounce light only


def run_main_job(*args):
    job = [sys.executable, "-m", "tools.main_job", "--scene", "cornell_open", "--backend", "cpu", *args]
    return subprocess.run(job, cwd=ROOT, capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("renderer", ["raycast", "cycles"])
def test_main_job_writes_its_files(tmp_path, renderer):
    done = run_main_job("--renderer", renderer, "--output", str(tmp_path))
    assert done.returncode == 0, done.stderr
    suffixes = ("_before.png", "_after.png", ".npz") + (("_indirect.png",) if renderer == "raycast" else ())
    for suffix in suffixes:
        assert (tmp_path / f"cornell_open{suffix}").stat().st_size > 0
    assert f"cornell_open: renderer={renderer} backend=cpu" in done.stdout
    if renderer == "cycles":  # the renders read the files the bake wrote
        assert list((tmp_path / "cornell_open_lpv").glob("*.exr"))


def test_main_job_fails_with_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    failed = run_main_job("--renderer", "raycast", "--output", str(blocker))
    assert failed.returncode != 0
    assert len(failed.stderr.strip().splitlines()) == 1 and "main_job failed" in failed.stderr
