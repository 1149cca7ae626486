"""Fixtures for tests that drive Blender through the bpy module: an empty factory scene with the
add-on's properties registered, and small builders for meshes, materials and suns.

The builders are handed out as a fixture (`build`) so that tests need not import this file."""

from __future__ import annotations

import math
from types import SimpleNamespace

import bpy
import numpy as np
import pytest

from addon.blender import properties
from blender_testing import new_material


@pytest.fixture
def blender():
    """bpy on an empty factory scene with scene.lpv and object.lpv_exclude registered.

    Registration is guarded: if the properties are already registered (the whole add-on was left
    enabled by another test), they are used as they are and left for their owner to remove."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    registered_here = not hasattr(bpy.types.Object, "lpv_exclude")
    if registered_here:
        properties.register()
    try:
        yield bpy
    finally:
        if registered_here:
            properties.unregister()


def _link(obj: bpy.types.Object, collection: bpy.types.Collection | None) -> bpy.types.Object:
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def mesh_object(name, vertices, faces, location=(0.0, 0.0, 0.0), collection=None) -> bpy.types.Object:
    """A mesh object from (V, 3) vertex positions and a list of faces (vertex index lists)."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(vertices, dtype=np.float64).tolist(), [], [list(f) for f in faces])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    return _link(obj, collection)


def box_object(name, size=2.0, location=(0.0, 0.0, 0.0), collection=None) -> bpy.types.Object:
    """An axis-aligned cube of side `size` centred on its origin: 6 quads, 12 triangles."""
    h = size / 2.0
    corners = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return mesh_object(name, corners, faces, location, collection)


def principled_material(name, base_color) -> bpy.types.Material:
    """A material whose Principled BSDF has the given base colour (RGB)."""
    material = new_material(name)
    material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (*base_color, 1.0)
    return material


def assign(obj: bpy.types.Object, *materials: bpy.types.Material) -> bpy.types.Object:
    """Append the materials to the object's mesh slots (slot i is material_index i)."""
    for material in materials:
        obj.data.materials.append(material)
    return obj


def sun(name="Sun", energy=3.0, color=(1.0, 1.0, 1.0), rotation=(0.0, 0.0, 0.0), collection=None) -> bpy.types.Object:
    """A sun lamp; `rotation` is XYZ Euler in degrees (no rotation shines straight down)."""
    light = bpy.data.lights.new(name, type="SUN")
    light.energy = energy
    light.color = color
    obj = bpy.data.objects.new(name, light)
    obj.rotation_euler = [math.radians(a) for a in rotation]
    return _link(obj, collection)


@pytest.fixture
def build(blender):
    """The scene builders above, on the `blender` fixture's fresh scene."""
    return SimpleNamespace(
        mesh_object=mesh_object,
        box_object=box_object,
        principled_material=principled_material,
        assign=assign,
        sun=sun,
    )


# bpy before 5.0 crashes (4.2: a segfault in bpy_class_free) or can hang (4.5) in its C exit
# handlers once a Python class or timer has been registered, which would turn a green run into
# exit code 139. There pytest ends itself after its last unconfigure hook, with its own status.
_exit_status = [0]


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    _exit_status[0] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if bpy.app.version < (5, 0, 0):
        import os
        import sys

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status[0])
