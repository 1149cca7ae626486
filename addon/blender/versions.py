"""What differs between the Blender versions the add-on runs on (4.2 LTS, 4.5 LTS, 5.0), for the
add-on's tools and tests (the add-on itself needs none of it: the APIs it uses are the same).

    EEVEE               the render engine id: BLENDER_EEVEE_NEXT in 4.2-4.5, BLENDER_EEVEE in 5.0
    new_material(name)  bpy.data.materials.new with its node tree (Principled BSDF into Material
                        Output): 5.0 gives every new material one, 4.x only with use_nodes
"""

from __future__ import annotations

import bpy

EEVEE = "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"


def new_material(name: str) -> bpy.types.Material:
    material = bpy.data.materials.new(name)
    if material.node_tree is None:  # 4.x
        material.use_nodes = True
    return material
