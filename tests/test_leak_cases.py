"""The cases of tools.accuracy.leaks are what they claim: the sealed space is closed (the exact
light in it is 0, so any light the bake reads there is a leak) and the lit room beside it is
open to the sun. Rays only, no bake."""

import numpy as np
import pytest

from tools.accuracy.leaks import SHAPES, face_points, inner_points, sealed_room

pytest.importorskip("embreex")


def escaping(room, points, normals, rays_per_point=8, seed=0):
    """The share of random rays from points (moved 2 mm along their normals) that hit nothing
    within 100 m."""
    from addon.engine.rays import CpuRayTracer

    rng = np.random.default_rng(seed)
    origins = np.repeat(points + 2e-3 * normals, rays_per_point, axis=0)
    directions = rng.normal(size=origins.shape)
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    with CpuRayTracer(room.scene.triangles) as tracer:
        hit = tracer.occluded(origins.astype(np.float32), directions.astype(np.float32), np.full(len(origins), 100.0, np.float32))
    return float(np.mean(~hit))


@pytest.mark.parametrize("rotated", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
def test_the_sealed_space_of_every_case_is_closed(shape, rotated):
    for seed in range(6):
        room = sealed_room(seed, rotated=rotated, shape=shape)
        points, normals = inner_points(room)
        assert len(points) > 1000
        assert escaping(room, points, normals, seed=seed) == 0.0, f"seed {seed}: {room.describe()}"


@pytest.mark.parametrize("shape", ["partition", "door"])
def test_the_lit_room_beside_the_sealed_one_is_open_to_the_sun_through_its_skylight(shape):
    for seed in range(6):
        room = sealed_room(seed, rotated=True, shape=shape)
        points, normals = inner_points(room, room.lit_faces)
        assert escaping(room, points, normals, seed=seed) > 0.002, f"seed {seed}: {room.describe()}"
        sun = np.asarray(room.scene.sun.direction, dtype=np.float64)
        assert -sun[2] / np.linalg.norm(sun) > np.sin(0.5)  # high enough to reach in


def test_face_points_reach_two_millimetres_from_every_edge_and_stay_inside_a_triangle():
    room = sealed_room(3, shape="gable")
    triangle = next(face for face in room.faces if face.triangle)
    points, normals = face_points(triangle)
    # Barycentric coordinates within the triangle corner, corner + a, corner + b.
    basis = np.stack([triangle.edge_a, triangle.edge_b], axis=1)
    s, t = np.linalg.lstsq(basis, (points - triangle.corner).T, rcond=None)[0]
    assert np.all(s >= 0.0) and np.all(t >= 0.0) and np.all(s + t <= 1.0)
    assert np.isclose(s.min() * np.linalg.norm(triangle.edge_a), 0.002)
    assert np.allclose(normals @ triangle.edge_a, 0.0) and np.allclose(normals @ triangle.edge_b, 0.0)
