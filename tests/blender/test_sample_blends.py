"""tools/build_sample_blends.py: every sample scene becomes a small .blend that, reopened, holds
the same triangles, albedos, sun, camera and bake bounds as procedural.py."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
from mathutils import Vector  # ships with bpy

from sample_scenes import procedural

ROOT = Path(__file__).resolve().parents[2]
MAX_FILE_BYTES = 2 * 1024 * 1024
BOUNDS_OBJECT_NAME = "LPV Bounds"


@pytest.fixture(scope="module")
def blend_dir(tmp_path_factory) -> Path:
    output_dir = tmp_path_factory.mktemp("blends")
    result = subprocess.run(
        [sys.executable, "-m", "tools.build_sample_blends", "--output-dir", str(output_dir)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, f"build_sample_blends failed:\n{result.stdout}\n{result.stderr}"
    return output_dir


@pytest.fixture(params=sorted(procedural.SCENES))
def opened(request, blend_dir):
    """(the procedural scene, the path of its .blend), with the .blend open in bpy."""
    sample = procedural.load(request.param)
    path = blend_dir / f"{sample.name}.blend"
    assert path.is_file()
    bpy.ops.wm.open_mainfile(filepath=str(path))
    return sample, path


def test_file_is_small(opened):
    _, path = opened
    assert path.stat().st_size < MAX_FILE_BYTES


@pytest.mark.parametrize("name", sorted(procedural.SCENES))
def test_every_scene_has_its_blend_in_the_repository(name):
    path = ROOT / "sample_scenes" / f"{name}.blend"
    assert path.is_file(), f"run: python -m tools.build_sample_blends --scene {name}"
    assert path.stat().st_size < MAX_FILE_BYTES


def world_axis(obj, axis: int) -> np.ndarray:
    """The object's local axis (0 = X, 1 = Y, 2 = Z) in world space, unit length."""
    return np.array(obj.matrix_world.to_3x3().col[axis].normalized())


def test_sun_matches(opened):
    sample, _ = opened
    suns = [obj for obj in bpy.data.objects if obj.type == "LIGHT" and obj.data.type == "SUN"]
    assert len(suns) == len(sample.scene.suns) and len(bpy.data.lights) == len(suns)
    for light, sun in zip(suns, sample.scene.suns):
        np.testing.assert_allclose(-world_axis(light, 2), sun.direction, atol=1e-6)  # shines along -Z
        irradiance = light.data.energy * np.array(light.data.color)
        np.testing.assert_allclose(irradiance, sun.irradiance, rtol=1e-6)
        assert 0.0 < light.data.angle < math.radians(1.0)


def mesh_triangles_by_colour(obj) -> tuple[tuple[float, ...], np.ndarray]:
    """The object's material Base Color (RGB) and its faces as world-space triangles (T, 3, 3)."""
    mesh = obj.data
    loop_total = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", loop_total)
    assert np.all(loop_total == 3), f"{obj.name} has non-triangles"
    loop_start = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_start", loop_start)
    corner_vertex = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corner_vertex)
    local = np.empty(3 * len(mesh.vertices), dtype=np.float32)
    mesh.vertices.foreach_get("co", local)
    matrix = np.array(obj.matrix_world)
    vertices = local.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    faces = corner_vertex[loop_start[:, None] + np.arange(3)]
    principled = next(n for n in mesh.materials[0].node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    assert principled.inputs["Roughness"].default_value == 1.0
    assert principled.inputs["Specular IOR Level"].default_value == 0.0
    return tuple(principled.inputs["Base Color"].default_value[:3]), vertices[faces]


def doubled_area_normals(triangles: np.ndarray) -> np.ndarray:
    """Each triangle's normal scaled by twice its area, following its winding."""
    return np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])


def total_area(triangles: np.ndarray) -> float:
    return float(0.5 * np.linalg.norm(doubled_area_normals(triangles), axis=1).sum())


def nearest_within(points: np.ndarray, candidates: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """For each of `points` (N, 3): the index of the nearest of `candidates` (M, 3) and its
    distance, exact wherever that nearest lies within `radius` (-1 and inf where no candidate lies
    in the 27 grid cells of side `radius` around the point). A grid, not an N x M distance table:
    the atrium has 10^5 triangles."""
    cells = np.floor(candidates / radius).astype(np.int64)
    low = cells.min(axis=0) - 1
    shape = cells.max(axis=0) - low + 2

    def cell_key(c: np.ndarray) -> np.ndarray:
        c = np.clip(c - low, 0, shape - 1)
        return (c[:, 0] * shape[1] + c[:, 1]) * shape[2] + c[:, 2]

    order = np.argsort(cell_key(cells), kind="stable")
    sorted_keys = cell_key(cells)[order]
    best_index = np.full(len(points), -1)
    best_distance = np.full(len(points), np.inf)
    own = np.floor(points / radius).astype(np.int64)
    for offset in itertools.product((-1, 0, 1), repeat=3):
        key = cell_key(own + np.array(offset))
        first, stop = np.searchsorted(sorted_keys, key, "left"), np.searchsorted(sorted_keys, key, "right")
        for rank in range(int((stop - first).max(initial=0))):
            present = first + rank < stop
            index = order[np.minimum(first + rank, len(order) - 1)]
            distance = np.linalg.norm(points - candidates[index], axis=1)
            better = present & (distance < best_distance)
            best_index[better], best_distance[better] = index[better], distance[better]
    return best_index, best_distance


def test_meshes_hold_the_scene_triangles_per_albedo(opened):
    sample, _ = opened
    meshes = [mesh_triangles_by_colour(obj) for obj in bpy.data.objects if obj.type == "MESH"]
    assert sum(len(triangles) for _, triangles in meshes) == len(sample.scene.triangles)
    for colour, triangles in meshes:
        of_this_albedo = np.all(np.isclose(sample.scene.albedo, colour, atol=1e-6), axis=1)
        assert of_this_albedo.sum() == len(triangles), f"albedo {colour}"
        expected = sample.scene.triangles[of_this_albedo].astype(np.float64)
        assert total_area(triangles) == pytest.approx(total_area(expected), rel=1e-5)
        # Every triangle is there, facing the same way (the winding says which side is the front):
        # pair each with the nearest by centroid, one to one.
        nearest, distance = nearest_within(expected.mean(axis=1), triangles.mean(axis=1), radius=1e-3)
        assert np.all(nearest >= 0) and len(np.unique(nearest)) == len(expected) and distance.max() < 1e-4
        np.testing.assert_allclose(doubled_area_normals(triangles[nearest]), doubled_area_normals(expected), atol=1e-4)


def test_bounds_empty_spans_the_bounds(opened):
    sample, _ = opened
    empty = bpy.data.objects[BOUNDS_OBJECT_NAME]
    assert empty.type == "EMPTY" and empty.empty_display_type == "CUBE"
    size = empty.empty_display_size  # the cube spans -size..size on each local axis
    corners = np.array([empty.matrix_world @ Vector((x, y, z)) for x in (-size, size) for y in (-size, size) for z in (-size, size)])
    np.testing.assert_allclose(corners.min(axis=0), sample.bounds[0], atol=1e-6)
    np.testing.assert_allclose(corners.max(axis=0), sample.bounds[1], atol=1e-6)


def test_camera_and_render_settings(opened):
    sample, _ = opened
    camera, scene = sample.camera, bpy.context.scene
    assert scene.camera is not None and scene.camera.data.sensor_fit == "VERTICAL"
    np.testing.assert_allclose(scene.camera.matrix_world.translation, camera.position, atol=1e-6)
    forward = np.subtract(camera.target, camera.position)
    np.testing.assert_allclose(-world_axis(scene.camera, 2), forward / np.linalg.norm(forward), atol=1e-6)
    assert world_axis(scene.camera, 1) @ np.array(camera.up) > 0  # not upside down
    assert scene.camera.data.angle_y == pytest.approx(math.radians(camera.fov_deg), rel=1e-6)
    assert (scene.render.resolution_x, scene.render.resolution_y) == (camera.width, camera.height)
    assert scene.render.resolution_percentage == 100


def test_world_is_black(opened):
    world = bpy.context.scene.world
    background = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    assert background.inputs["Strength"].default_value == 0.0
