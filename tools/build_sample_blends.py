"""Build the sample scenes of procedural.py as .blend files, with Blender as a Python module.

    .venv/bin/python -m tools.build_sample_blends [--output-dir sample_scenes/] [--scene NAME]

(from the repository root)

Each <name>.blend holds the scene as the engine sees it, so that baking it in Blender and baking
procedural.py's geometry directly give the same light volume:
  - one mesh object per albedo (procedural.py does not record which part a triangle belongs to),
    every triangle kept as a triangle with its winding, each with a Principled BSDF material whose
    Base Color is the albedo (linear), roughness 1 and specular off (IOR level 0), so the material
    is the diffuse reflector the engine assumes;
  - each sun as a Sun light whose -Z axis is the direction its light travels, strength x colour =
    its irradiance, with the real sun's angular diameter;
  - the camera (vertical field of view, render resolution);
  - a black world: bpy.data.worlds.new() gives a 0.05 grey background that would light the scene;
  - the bake bounds as an Empty named "LPV Bounds" (cube display of size 1, scaled to half the
    extent, so its cube is the bounds) for the add-on's 'OBJECT' bounds mode.
The render engine stays Blender's default (EEVEE).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from addon.blender import versions
from sample_scenes import procedural
from sample_scenes.held_out import HELD_OUT
from sample_scenes.procedural import Camera, SampleScene

SAMPLE_SCENES = Path(__file__).resolve().parents[1] / "sample_scenes"  # where the .blend files live

BOUNDS_OBJECT_NAME = "LPV Bounds"
SUN_ANGULAR_DIAMETER = math.radians(0.53)  # the real sun's; small, so shadows stay crisp
SUN_DISTANCE = 10.0  # metres from the bounds' centre; a sun's position does not light anything
MAX_FILE_BYTES = 2 * 1024 * 1024
# Vertices closer than this are one vertex: quads are tiled, so tiles share their corners.
WELD_DECIMALS = 5

NAMED_COLOURS = {procedural.WHITE: "White", procedural.RED: "Red", procedural.GREEN: "Green"}


def albedo_name(albedo: tuple[float, float, float]) -> str:
    """A readable name for a material (and its object): the colour's name where procedural.py
    names it, "Grey 0.50" for a grey, the RGB triple otherwise."""
    key = tuple(round(float(c), 6) for c in albedo)
    for colour, name in NAMED_COLOURS.items():
        if np.allclose(key, colour, atol=1e-6):
            return name
    if np.ptp(key) < 1e-6:
        return f"Grey {key[0]:.2f}"
    return "Albedo " + " ".join(f"{c:.3f}" for c in key)


def diffuse_material(name: str, albedo: tuple[float, float, float]) -> bpy.types.Material:
    material = versions.new_material(name)
    colour = (*albedo, 1.0)
    material.diffuse_color = colour  # what the viewport's solid mode shows
    principled = next(node for node in material.node_tree.nodes if node.type == "BSDF_PRINCIPLED")
    principled.inputs["Base Color"].default_value = colour
    principled.inputs["Roughness"].default_value = 1.0
    principled.inputs["Specular IOR Level"].default_value = 0.0
    return material


def triangle_mesh(name: str, triangles: np.ndarray) -> bpy.types.Mesh:
    """A mesh of exactly these triangles (T, 3, 3), in their vertex order so that each face's
    normal is the triangle's, with shared corners welded."""
    corners = np.round(triangles.reshape(-1, 3).astype(np.float64), WELD_DECIMALS)
    vertices, first_corner, corner_to_vertex = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    # Number the vertices in the order the triangles first use them (np.unique sorts them by
    # position): neighbouring faces then have nearby indices, which compresses far better.
    order = np.argsort(first_corner)
    renumber = np.empty_like(order)
    renumber[order] = np.arange(len(order))
    vertices, faces = vertices[order], renumber[corner_to_vertex.reshape(-1)].reshape(-1, 3)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(vertices.tolist(), [], faces.tolist())
    mesh.validate()
    return mesh


def add_meshes(scene: bpy.types.Scene, sample: SampleScene) -> None:
    albedos, triangle_albedo = np.unique(sample.scene.albedo, axis=0, return_inverse=True)
    for index, albedo in enumerate(albedos):
        name = albedo_name(tuple(albedo))
        mesh = triangle_mesh(name, sample.scene.triangles[triangle_albedo.reshape(-1) == index])
        mesh.materials.append(diffuse_material(name, tuple(float(c) for c in albedo)))
        scene.collection.objects.link(bpy.data.objects.new(name, mesh))


def bounds_centre(sample: SampleScene) -> Vector:
    low, high = (Vector(corner) for corner in sample.bounds)
    return (low + high) / 2


def add_suns(scene: bpy.types.Scene, sample: SampleScene) -> None:
    for sun in sample.scene.suns:
        light = bpy.data.lights.new("Sun", type="SUN")
        # Blender's sun strength times its colour is the irradiance: the strength carries the
        # brightest channel and the colour the ratios (white for the grey suns of the samples).
        strength = max(sun.irradiance)
        light.energy = strength
        light.color = [c / strength for c in sun.irradiance] if strength > 0 else (1.0, 1.0, 1.0)
        light.angle = SUN_ANGULAR_DIAMETER
        obj = bpy.data.objects.new(light.name, light)
        travel = Vector(sun.direction)
        obj.rotation_mode = "QUATERNION"
        obj.rotation_quaternion = travel.to_track_quat("-Z", "Y")  # a light shines along its -Z
        obj.location = bounds_centre(sample) - SUN_DISTANCE * travel
        scene.collection.objects.link(obj)


def camera_rotation(camera: Camera) -> Matrix:
    """The rotation that points Blender's camera (looking along -Z, up +Y) from its position at
    the target with `camera.up` as up."""
    forward = (Vector(camera.target) - Vector(camera.position)).normalized()
    right = forward.cross(Vector(camera.up)).normalized()
    up = right.cross(forward)
    return Matrix((right, up, -forward)).transposed()  # columns: camera X, Y, Z in world space


def add_camera(scene: bpy.types.Scene, camera: Camera) -> None:
    data = bpy.data.cameras.new("Camera")
    data.sensor_fit = "VERTICAL"  # Camera.fov_deg is the vertical field of view
    data.angle_y = math.radians(camera.fov_deg)
    obj = bpy.data.objects.new("Camera", data)
    obj.matrix_world = Matrix.Translation(camera.position) @ camera_rotation(camera).to_4x4()
    scene.collection.objects.link(obj)
    scene.camera = obj
    scene.render.resolution_x = camera.width
    scene.render.resolution_y = camera.height
    scene.render.resolution_percentage = 100


def add_black_world(scene: bpy.types.Scene) -> None:
    world = bpy.data.worlds.new("World")
    if world.node_tree is None:  # Blender 4.x: a new world gets its nodes with use_nodes
        world.use_nodes = True
    world.color = (0.0, 0.0, 0.0)
    background = next(node for node in world.node_tree.nodes if node.type == "BACKGROUND")
    background.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    background.inputs["Strength"].default_value = 0.0
    scene.world = world


def add_bounds_empty(scene: bpy.types.Scene, sample: SampleScene) -> None:
    empty = bpy.data.objects.new(BOUNDS_OBJECT_NAME, None)
    empty.empty_display_type = "CUBE"
    empty.empty_display_size = 1.0  # the cube spans -1..1 in object space
    low, high = (Vector(corner) for corner in sample.bounds)
    empty.location = bounds_centre(sample)
    empty.scale = (high - low) / 2
    scene.collection.objects.link(empty)


def build_blend(sample: SampleScene, path: Path) -> int:
    """Write `sample` as a compressed .blend at `path`; returns its size in bytes."""
    bpy.ops.wm.read_factory_settings(use_empty=True)  # no default cube, lamp or camera
    scene = bpy.context.scene
    scene.name = sample.name
    add_meshes(scene, sample)
    add_suns(scene, sample)
    add_camera(scene, sample.camera)
    add_black_world(scene)
    add_bounds_empty(scene, sample)
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.context.preferences.filepaths.save_version = 0  # no <name>.blend1 backup beside a rebuilt file
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, check_existing=False)
    return path.stat().st_size


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=Path, default=SAMPLE_SCENES)
    parser.add_argument("--scene", choices=sorted({**procedural.SCENES, **HELD_OUT}), action="append",
                        help="default: all the sample scenes (held_out.py's only by name)")
    args = parser.parse_args(argv)
    too_large = []
    for name in args.scene or procedural.SCENES:
        path = args.output_dir / f"{name}.blend"
        size = build_blend(procedural.load(name), path)
        print(f"{path} {size / 1024:.1f} KiB")
        if size >= MAX_FILE_BYTES:
            too_large.append(name)
    if too_large:
        print(f"build_sample_blends: over {MAX_FILE_BYTES // 2**20} MB: {', '.join(too_large)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
