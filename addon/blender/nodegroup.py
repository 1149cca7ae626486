"""The "LPV Indirect" node group: the baked light volume's irradiance at the shading point, read
from each level's probes image (and planes image) as addon.formats.atlas lays them out.

Irradiance. Each level has a sub-tree that computes exactly lookup.volume_irradiance_cpu for
that level's lookup (the engine's lookup.py defines both):
  - 'offset' (_offset_level; transport 'lpv'): the position moved half a cell along the normal,
    trilinear between cell centres (clamped to the edge cells) from the 8 corner probes;
  - 'visible' (_visible_level; transport 'rays'): the 8 corner probes of the point's dual cell,
    each weighed by u_i = w_i m_i b_i prod_j p_ij: trilinear weight, probe mask (page 0's alpha),
    back-face ramp b_i and the tests against the dual cell's K planes (read once, at the dual
    cell, from the planes image), blended, for a point on one of the dual cell's surface pieces,
    with the piece's traced visibility of each corner (_piece_visibility: the pieces' anchors and
    visibility pages); where the visible probes hold less than FALLBACK of the traced ones'
    trilinear weight, a point on a piece fades to 0 and a point on no piece blends in the probes in
    front of it (u_i + kappa w_i m_i b_i, lookup.py's comment block; _visibility_factors,
    _weight_tree).
Every corner's probe is read from 'Closest' texels: its tile texel is computed once per z slice
(_slice_uv), and each page's, corner's and slice's texel is that UV plus a constant offset (a
Mapping node: _offset_uv). The coefficients are blended over the corners first (E is linear in
them; a colour Mix tree, whose factors for 'visible' carry the weights), then
    E = max(0, sum_j A_j Y_j(n) L_j)            (sh.IRRADIANCE_SH9, sh.eval_band2)
with the normal's basis values A_j Y_j(n) built once for the whole group (_Shared.basis), each
page added to E as soon as it is read (_irradiance). A level reads the pages of the SH bands that
hold light in its sequence (GroupLevel.bands: 'lpv' volumes have no band 2) and nothing else. The
Beyond a level's box its E fades to 0 over
OUTSIDE_FADE_CELLS cells (nodelookup._bounds_fade, lookup.bounds_fade). The result is times
scene.lpv.intensity.

Cycles. Its SVM compiler keeps every value on a stack of 255 floats and compiles the nodes in
passes over the graph in the order they were made (each pass the nodes whose inputs are done);
an implicit type conversion (a vector into a texture's point input, a colour into a vector) is
a node made after all others, and delays what follows it by a pass. So the group makes values
where they are used and avoids conversions on its long paths (Mapping nodes for texel UVs,
colour Mix nodes for colours), and it orders what would otherwise be compiled too early by data
dependencies that change nothing (+ 1e-30 times a value): a 'visible' level reads its pages 1-8
after its weights (_ProbeReader.after), and each level reads the position after the level before
it. Without them a 'visible' level of 9 pages or three cascade levels ran out of stack (Cycles
then renders the material black).

Cascades. A LightVolume with cascades (volume.levels: the finest level first, each coarser one's
box holding the one before it with twice its cell size) has its images per level ("LPV Probes",
level k >= 1 "LPV Probes L1", ...) and its own irradiance sub-tree (level 0's nodes named as
without cascades, level k's prefixed "Lk "). The group then blends the levels as
LightVolume.irradiance does: starting from the coarsest level's E, for each finer level k
    E = w_k E_k + (1 - w_k) E,   w_k = clamp(d_k - 1, 0, 1)
d_k being the distance from the shading position to the nearest face of level k's box that level
k + 1 reaches beyond (lookup.cascade_faces), in level k's cells (lookup.cascade_weight;
_cascade_weight builds it from math nodes). The group records every level ("lpv_levels": grid,
lookup, bands, planes, layouts, images) and its signature holds them all, so another set of
levels rebuilds it (and, with other grids, lookups or planes, restarts the sequence).

Frames. The images are sequences, one file per baked frame; SequenceFrames maps scene frames to
files, and the group records the frames it was built for ("lpv_frames", group_frames).
"""

from __future__ import annotations

import json
import math

import bpy
import numpy as np

from ..engine import lookup
from ..engine.grid import Grid
from .marks import MARKER, PENDING_SUFFIX
from .nodebuild import NodeBuilder, SequenceFrames, all_nodes, parts_of, remove_tree
from .nodelookup import GroupLevel, Shared, level_irradiance, level_tag

__all__ = ["GroupLevel", "SequenceFrames", "all_nodes", "build_node_group", "parts_of", "remove_tree",
           "group_frames", "group_grids", "group_levels", "group_signature",
           "same_grid", "same_grids", "same_sequence", "sequence_bands"]

# The distance, in cells, that a face which does not count for the weight reads as: far beyond the
# ramp (the weight clamps to 1), as lookup.cascade_weight's infinity does.
FAR_CELLS = 1.0e6


def _cascade_weight(build: NodeBuilder, level: int, grid: Grid, outer: Grid, position):
    """lookup.cascade_weight against the next coarser level `outer`: w = clamp(d - 1, 0, 1), d the
    distance from `position` to the nearest of the level's faces that `outer` reaches beyond
    (lookup.cascade_faces), in the level's cells. Each axis gets its distance above the low face
    and below the high face as one vector each; a face that does not count reads FAR_CELLS (its
    scale 0 and offset FAR_CELLS), so the same nodes serve every set of faces."""
    tag = level_tag(level)
    h = grid.cell_size
    faces = set(lookup.cascade_faces(grid, outer))
    low_scale = tuple(1.0 / h if (axis, -1) in faces else 0.0 for axis in range(3))
    low_offset = tuple(-grid.origin[axis] / h if (axis, -1) in faces else FAR_CELLS for axis in range(3))
    high_scale = tuple(-1.0 / h if (axis, +1) in faces else 0.0 for axis in range(3))
    high_offset = tuple(grid.upper[axis] / h if (axis, +1) in faces else FAR_CELLS for axis in range(3))
    above_low = build.vector_math("MULTIPLY_ADD", position, low_scale, low_offset, label=f"{tag}Cells Above Low Faces")
    below_high = build.vector_math("MULTIPLY_ADD", position, high_scale, high_offset, label=f"{tag}Cells Below High Faces")
    nearest = build.vector_math("MINIMUM", above_low, below_high, label=f"{tag}Nearest Face Per Axis")
    x, y, z = build.separate(nearest, f"{tag}Face Distances")[:3]
    distance = build.math("MINIMUM", build.math("MINIMUM", x, y, label=f"{tag}Nearest Face XY"), z, label=f"{tag}Nearest Face")
    return build.math("ADD", distance, -1.0, label=f"{tag}Cascade Weight", clamp=True)


def build_node_group(name: str, levels: list[GroupLevel], frames: SequenceFrames, intensity: float):
    """The "LPV Indirect" group over `levels` (finest first; one level without cascades): each
    level's level_irradiance, blended from the coarsest level in by _cascade_weight, times the
    intensity. A failure part way removes the half-built group (write_back's undo log only sees
    the finished one)."""
    tree = bpy.data.node_groups.new(name, "ShaderNodeTree")
    tree[MARKER] = True
    try:
        _fill_node_group(tree, levels, frames, intensity)
    except BaseException:
        remove_tree(tree)
        raise
    return tree


def _fill_node_group(tree, levels: list[GroupLevel], frames: SequenceFrames, intensity: float) -> None:
    normal_socket = tree.interface.new_socket("Normal", in_out="INPUT", socket_type="NodeSocketVector")
    normal_socket.hide_value = True
    normal_socket.default_value = (0.0, 0.0, 0.0)
    normal_socket.description = "Shading normal (world space); the geometry normal when not connected"
    tree.interface.new_socket("Irradiance", in_out="OUTPUT", socket_type="NodeSocketColor").description = (
        "Baked indirect irradiance in W/m^2 (albedo * Irradiance / pi is the diffuse radiance)"
    )
    build = NodeBuilder(tree)
    group_input = build.add("NodeGroupInput", "Group Input")
    geometry = build.add("ShaderNodeNewGeometry", "Geometry")
    position = geometry.outputs["Position"]

    # An unconnected group input reads its default (0, 0, 0): use the geometry normal then.
    given = group_input.outputs["Normal"]
    is_given = build.math("GREATER_THAN", build.vector_math("LENGTH", given, label="Normal Length"), 1e-6, label="Normal Given")
    normal = build.mix("VECTOR", is_given, geometry.outputs["Normal"], build.vector_math("NORMALIZE", given, label="Normalize"), "Normal")
    shared = Shared(build, position, normal)

    # Level by level: each level's sub-tree reads the position through a dependency on the level
    # before it (+ 1e-30 times its irradiance, nothing in float32), so that Cycles compiles one
    # level after the other and holds one level's values on its stack at a time (see _ProbeReader).
    per_level = []
    for k, level in enumerate(levels):
        if per_level:
            shared.position = build.vector_math("MULTIPLY_ADD", per_level[-1], (1e-30,) * 3, position,
                                                label=f"{level_tag(k)}Position After Level {k - 1}")
        per_level.append(level_irradiance(build, k, level, shared, frames))
    shared.position = position
    irradiance = per_level[-1]
    for k in reversed(range(len(levels) - 1)):  # coarse to fine: E = w_k E_k + (1 - w_k) E
        weight = _cascade_weight(build, k, levels[k].grid, levels[k + 1].grid, position)
        irradiance = build.mix("VECTOR", weight, irradiance, per_level[k], f"{level_tag(k)}Cascade Blend")

    intensity_node = build.add("ShaderNodeValue", "Intensity")
    intensity_node.outputs[0].default_value = intensity
    scaled = build.scale(irradiance, intensity_node.outputs[0], "Times Intensity")
    group_output = build.add("NodeGroupOutput", "Group Output", {"Irradiance": scaled})
    group_output.is_active_output = True

    grid = levels[0].grid
    tree["lpv_grid_origin"] = list(grid.origin)
    tree["lpv_cell_size"] = grid.cell_size
    tree["lpv_dims"] = list(grid.dims)
    tree["lpv_probes"] = json.dumps(levels[0].probes_layout.to_json())
    tree["lpv_channels"] = ("probes: page j = SH9_ORDER coefficient j, RGB = red, green, blue, A = 1 (page 0: the probe mask); "
                            "planes: page k = plane k, RGBA = (nx, ny, nz, d); with pieces page K + m = piece m's anchor (RGB) "
                            "and half thickness with its closed sides (A, visibility.pack_anchor_w), "
                            "pages 2K + 2m, 2K + 2m + 1 = its traced visibility of corners 0-3, 4-7")
    # Every level, finest first (level 0 repeats the properties above): what a sequence shares.
    tree["lpv_level_count"] = len(levels)
    tree["lpv_levels"] = json.dumps([
        {"level": k, **level.spec(),
         "probes": level.probes_layout.to_json(),
         "planes_layout": level.planes_layout.to_json() if level.planes else None,
         "images": {kind: image.name.removesuffix(PENDING_SUFFIX) for kind, image in level.images.items()},
         # (axis, side) of the faces the weight against the next level measures from; none for the coarsest
         "blend_faces": [list(f) for f in lookup.cascade_faces(level.grid, levels[k + 1].grid)] if k + 1 < len(levels) else []}
        for k, level in enumerate(levels)
    ])


# Bump when build_node_group changes what it builds: a group with another signature is rebuilt.
NODE_GROUP_VERSION = 4  # 3: SH9 probes with the 'visible' and 'offset' lookups, a probes and a planes image per level; 4: pieces


def group_signature(levels: list[GroupLevel], frames: list[int], intensity: float) -> str:
    """Everything the node group is a function of: every level's grid, lookup, bands and planes,
    the sequence's frames and the intensity (not the light: that is in the images)."""
    return json.dumps({"version": NODE_GROUP_VERSION, "levels": [level.spec() for level in levels],
                       "frames": [int(f) for f in frames], "intensity": float(intensity)}, sort_keys=True)


def group_frames(group) -> list[int]:
    """The scene frames the group's sequence holds ("lpv_frames"); [] without a group."""
    return [int(f) for f in group.get("lpv_frames", [])] if group is not None else []


def group_levels(group) -> list[dict]:
    """The levels the node group reads (finest first) as GroupLevel.spec() dicts, with the grid as
    a Grid; [] without a group or for a group of an earlier version (its sequence is not kept)."""
    if group is None or "lpv_levels" not in group:
        return []
    entries = json.loads(group["lpv_levels"])
    if any("lookup" not in entry for entry in entries):
        return []
    return [{"grid": Grid.from_json(e["grid"]), "lookup": e["lookup"], "bands": int(e["bands"]), "planes": int(e["planes"]),
             "pieces": bool(e.get("pieces", False))} for e in entries]


def group_grids(group) -> list[Grid]:
    """The grids of every level the node group reads (finest first); [] without a group. A group
    from before cascades records level 0 only."""
    if group is None:
        return []
    if "lpv_levels" in group:
        return [Grid.from_json(entry["grid"]) for entry in json.loads(group["lpv_levels"])]
    if "lpv_dims" in group:
        return [Grid(tuple(group["lpv_grid_origin"]), float(group["lpv_cell_size"]), tuple(int(n) for n in group["lpv_dims"]))]
    return []


def same_grid(a: Grid, b: Grid) -> bool:
    return list(a.dims) == list(b.dims) and np.allclose(a.origin, b.origin) and math.isclose(a.cell_size, b.cell_size)


def same_grids(group, grids: list[Grid]) -> bool:
    """Whether the group reads exactly these levels' grids."""
    recorded = group_grids(group)
    return len(recorded) == len(grids) and all(same_grid(a, b) for a, b in zip(recorded, grids))


def same_sequence(group, levels: list[GroupLevel]) -> bool:
    """Whether a frame of `levels` joins the group's sequence: every level with the same grid,
    lookup and plane count (the images of every frame are read the same way; the bands read grow
    to the most any frame needs, sequence_bands)."""
    recorded = group_levels(group)
    return len(recorded) == len(levels) and all(
        same_grid(r["grid"], level.grid) and r["lookup"] == level.lookup and r["planes"] == level.planes and r["pieces"] == level.pieces
        for r, level in zip(recorded, levels))


def sequence_bands(group, bands: list[int]) -> list[int]:
    """The SH bands each level reads when a frame needing `bands` joins the group's sequence: the
    most of the frame's and the sequence's (a frame with band 2 makes every frame's band 2 read)."""
    recorded = group_levels(group)
    return [max(int(b), r["bands"]) for b, r in zip(bands, recorded)] if len(recorded) == len(bands) else list(bands)
