"""Rendering helpers shared by the Blender tests."""

from __future__ import annotations

import hashlib
import os
import time

import bpy
import numpy as np
import OpenEXR
import pytest

from addon.blender.versions import EEVEE, new_material  # noqa: F401  (the tests take them from here)

# bpy before 5.0 (the PyPI module) crashes (4.2: a segfault in bpy_class_free) or hangs (4.5) in
# its C exit handlers once a Python class or timer has been registered. A child Blender process
# that has printed its result ends with this snippet instead of the normal exit.
EXIT_BEFORE_BLENDER_EXIT = """
if bpy.app.version < (5, 0, 0):
    import os as _os, sys as _sys
    _sys.stdout.flush()
    _sys.stderr.flush()
    _os._exit(0)
"""


def sample_blend(path):
    """A committed sample .blend (saved by Blender 5.0), or a skip where the running Blender
    cannot read it: 4.5 opens 5.0 files (warning of a newer file), 4.2 rejects their header."""
    if bpy.app.version < (4, 5, 0):
        pytest.skip(f"Blender {bpy.app.version_string} cannot read .blend files saved by 5.0 ({path.name})")
    return path




def render_to_array(scene, engine: str, path: str, configure: bool = True) -> tuple[np.ndarray, float]:
    """Render with `engine` into a 32-bit EXR and read it back: RGB float (H, W, 3), rows from the
    top, and the seconds the render took. `configure` sets the exact-comparison sampling below
    (one centred sample, no bounces); without it the scene's own settings render."""
    scene.render.engine = engine
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    if configure and engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.samples = 1
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False
        scene.cycles.max_bounces = 0  # camera rays see the emission; nothing else is wanted
        scene.cycles.pixel_filter_type = "BOX"
        scene.cycles.filter_width = 0.01
    elif configure:
        # EEVEE places even a single sample off the pixel centre; 16 samples with a narrow filter
        # average the (smooth) field over the pixel, which is its value at the centre.
        scene.eevee.taa_render_samples = 16
        scene.eevee.use_raytracing = False
        scene.render.filter_size = 0.01
    scene.render.filepath = path
    started = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    seconds = time.perf_counter() - started
    with OpenEXR.File(path) as exr:
        channels = exr.channels()
        if "RGBA" in channels:
            rgb = channels["RGBA"].pixels[..., :3]
        else:
            rgb = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
    return np.asarray(rgb, dtype=np.float64), seconds


# --- snapshots of everything the write-back may touch --------------------------------------------


def _plain(value):
    if hasattr(value, "to_dict"):
        return value.to_dict()
    if hasattr(value, "to_list"):
        return value.to_list()
    if hasattr(value, "__len__") and not isinstance(value, str):
        return [round(float(v), 6) for v in value]
    if isinstance(value, float):
        return round(value, 6)
    return value if isinstance(value, (int, str, bool)) or value is None else repr(value)


def _custom_props(data) -> dict:
    """The datablock's custom properties, as plain data. Before 5.0, items() also holds the
    storage of properties that Python registers (a material's 'cycles' settings), which the first
    read or write of such a setting creates; those are compared through their settings instead."""
    registered = data.bl_rna.properties
    return {k: _plain(v) for k, v in data.items() if k not in registered}


def _tree_state(tree) -> dict:
    nodes = {}
    for node in tree.nodes:
        nodes[node.name] = {
            "type": node.bl_idname,
            "parent": node.parent.name if node.parent else None,
            "inputs": [(s.identifier, _plain(getattr(s, "default_value", None))) for s in node.inputs],
            "props": {k: _plain(v) for k, v in node.items()},
            "tree": node.node_tree.name if getattr(node, "node_tree", None) else None,
            "image": node.image.name if getattr(node, "image", None) else None,
        }
    links = sorted((l.from_node.name, l.from_socket.identifier, l.to_node.name, l.to_socket.identifier) for l in tree.links)
    return {"nodes": nodes, "links": links, "active": tree.nodes.active.name if tree.nodes.active else None}


def snapshot(directory=None, scene=None) -> dict:
    """Everything write_back may touch, as plain data (and the files under `directory`; with
    `scene`, also the scene's custom properties and scene.lpv.last_report, which a bake writes)."""
    state = {
        "materials": {
            m.name: {"props": _custom_props(m), "tree": _tree_state(m.node_tree), "emission_sampling": m.cycles.emission_sampling}
            for m in bpy.data.materials
        },
        "node_groups": {g.name: _tree_state(g) for g in bpy.data.node_groups},
        "images": {i.name: (i.filepath, i.source) for i in bpy.data.images},
        "objects": {o.name: (o.data.name if o.data else None, [c.name for c in o.users_collection]) for o in bpy.data.objects},
        "volumes": sorted(v.name for v in bpy.data.volumes),
    }
    if directory is not None:
        # Files only: the engine's stage cache (a folder inside the output folder, made when the
        # engine runs) is a cache that any bake, failed or not, may fill.
        names = sorted(os.listdir(directory)) if os.path.isdir(directory) else []
        state["files"] = {
            name: hashlib.sha256(open(os.path.join(directory, name), "rb").read()).hexdigest()
            for name in names if os.path.isfile(os.path.join(directory, name))
        }
    if scene is not None:
        state["scene_props"] = {k: v for k, v in _custom_props(scene).items() if k != "lpv"}
        state["last_report"] = scene.lpv.last_report
        state["frame"] = (scene.frame_current, scene.frame_subframe)
    return state


def top_level_node_groups() -> list[str]:
    """The names of the node groups that are not parts nested in another (nodebuild.subgroup), in
    bpy.data's order; asserts that every nested part belongs to one of them (none is left
    behind by a group that was removed)."""
    from addon.blender import nodebuild

    tops = [g for g in bpy.data.node_groups if not g.get(nodebuild.PART_OF)]
    owned = {p.as_pointer() for t in tops for p in nodebuild.parts_of(t)}
    orphans = [g.name for g in bpy.data.node_groups if g.get(nodebuild.PART_OF) and g.as_pointer() not in owned]
    assert not orphans, f"nested node groups without their group: {orphans}"
    return [g.name for g in tops]
