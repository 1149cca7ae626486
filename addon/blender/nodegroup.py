"""The "LPV Indirect" node group: the baked light volume's irradiance at the shading point, read
from the atlas images (addon.formats.atlas describes their layout and channels).

Irradiance. The images hold radiance SH, and the group evaluates
    E = max(0, 0.886227 L00 - 1.023327 (L1 . n)) * scene.lpv.intensity
which is exactly lookup.irradiance_cpu. The scale, the grid and the atlas layout are stored on the
node group as custom properties (prefix "lpv_") and as the defaults of its constant nodes.

Cascades. A LightVolume with cascades (volume.levels: the finest level first, each coarser one's
box holding the one before it with twice its cell size) has three images per level ("LPV
Radiance R", level k >= 1 "LPV Radiance R L1", ...) and its own copy of the irradiance sub-tree
in the node group (_level_irradiance, level 0's nodes named as without cascades, level k's
prefixed "Lk "). The group then blends the levels as LightVolume.irradiance does: starting from
the coarsest level's E, for each finer level k
    E = w_k E_k + (1 - w_k) E,   w_k = clamp(d_k - 1, 0, 1)
d_k being the distance from the shading position to the nearest face of level k's box that level
k + 1 reaches beyond (lookup.cascade_faces), in level k's cells (lookup.cascade_weight;
_cascade_weight builds it from math nodes). The group records every level's grid ("lpv_levels")
and its signature holds them all, so another cascade set rebuilds it (and restarts the sequence).

Frames. The images are sequences, one file per baked frame; SequenceFrames maps scene frames to
files, and the group records the frames it was built for ("lpv_frames", group_frames).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from typing import Optional

import bpy
import numpy as np

from ..engine import lookup, sh
from ..engine.grid import Grid
from ..formats.atlas import COLOURS, AtlasLayout
from .marks import MARKER, NODE_PREFIX, PENDING_SUFFIX

# --- frames ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SequenceFrames:
    """How an Image Texture's ImageUser and a Volume datablock map scene frames to files.

    Blender computes the image file number as clamp(frame - start + 1, 0, duration) + offset
    (with cycling when use_cyclic), the volume's as clamp(frame - start + 1, 1, duration) + offset
    (sequence_mode EXTEND). Both give file N at scene frame N inside the baked range; past the end
    both hold the last file. Before the first baked frame the image clamp stops at 0, one frame
    short, so a single baked frame is made cyclic: one file then serves every scene frame."""

    start: int
    duration: int
    offset: int
    cyclic: bool

    @staticmethod
    def for_frames(frames) -> "SequenceFrames":
        first, last = min(frames), max(frames)
        return SequenceFrames(first, last - first + 1, first - 1, cyclic=(first == last))


def _apply_to_image_user(image_user, frames: SequenceFrames) -> None:
    image_user.frame_start = frames.start
    image_user.frame_duration = frames.duration
    image_user.frame_offset = frames.offset
    image_user.use_cyclic = frames.cyclic
    image_user.use_auto_refresh = True


# --- node group --------------------------------------------------------------------------------


class _NodeBuilder:
    """Adds nodes to a tree, links or sets their inputs, and lays them out left to right by
    dependency depth so the group reads like the formula."""

    COLUMN_WIDTH = 220.0
    ROW_HEIGHT = 170.0

    def __init__(self, tree) -> None:
        self.tree = tree
        self._depth: dict[str, int] = {}
        self._rows: dict[int, int] = {}

    def add(self, bl_idname: str, label: str = "", inputs: Optional[dict] = None, **properties):
        node = self.tree.nodes.new(bl_idname)
        node.name = NODE_PREFIX + label if label else node.name
        node.label = label
        for key, value in properties.items():
            setattr(node, key, value)
        depth = 0
        for key, value in (inputs or {}).items():
            socket = node.inputs[key]
            if isinstance(value, bpy.types.NodeSocket):
                self.tree.links.new(value, socket)
                depth = max(depth, self._depth.get(value.node.name, 0) + 1)
            else:
                socket.default_value = value
        self._place(node, depth)
        return node

    def _place(self, node, depth: int) -> None:
        row = self._rows.get(depth, 0)
        self._rows[depth] = row + 1
        self._depth[node.name] = depth
        node.location = (depth * self.COLUMN_WIDTH, -row * self.ROW_HEIGHT)

    def math(self, operation: str, a, b=0.0, c=0.0, label: str = ""):
        node = self.add("ShaderNodeMath", label or operation.title(), {0: a, 1: b, 2: c}, operation=operation)
        return node.outputs[0]

    def vector_math(self, operation: str, a, b=(0.0, 0.0, 0.0), c=(0.0, 0.0, 0.0), label: str = ""):
        node = self.add("ShaderNodeVectorMath", label or operation.title(), {0: a, 1: b, 2: c}, operation=operation)
        return node.outputs["Value" if operation in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else "Vector"]

    def mix(self, data_type: str, factor, a, b, label: str):
        # ShaderNodeMix keeps one socket set per data type; pick the ones of this type by name.
        node = self.tree.nodes.new("ShaderNodeMix")
        node.data_type = data_type
        node.clamp_factor = True
        node.name = NODE_PREFIX + label
        node.label = label
        kind = {"FLOAT": "NodeSocketFloat", "VECTOR": "NodeSocketVector"}[data_type]
        sockets = [s for s in node.inputs if s.enabled]
        factor_socket = sockets[0]
        a_socket, b_socket = [s for s in sockets[1:] if s.bl_idname.startswith(kind)]
        for socket, value in ((factor_socket, factor), (a_socket, a), (b_socket, b)):
            self.tree.links.new(value, socket)
        depth = 1 + max(self._depth.get(v.node.name, 0) for v in (factor, a, b))
        self._place(node, depth)
        return next(s for s in node.outputs if s.enabled)

    def separate(self, vector, label: str):
        return self.add("ShaderNodeSeparateXYZ", label, {0: vector}).outputs

    def combine(self, x, y, z, label: str):
        return self.add("ShaderNodeCombineXYZ", label, {0: x, 1: y, 2: z}).outputs[0]


TEXEL_CORNERS = ((0, 0), (1, 0), (0, 1), (1, 1))


def _tile_texel(build: _NodeBuilder, slice_index, texel_xy, layout: AtlasLayout, name: str):
    """Atlas pixel (column, row) of texel texel_xy (integers (x, y, 0)) of slice `slice_index`."""
    # (s + 0.5) / columns keeps floor() away from an exact integer, where a GPU's approximate
    # division could round 2.0 down to 1.9999999 and pick the wrong tile row.
    row = build.math("FLOOR", build.math("DIVIDE", build.math("ADD", slice_index, 0.5), float(layout.columns)), label=f"{name} Row")
    column = build.math("MULTIPLY_ADD", row, -float(layout.columns), slice_index, label=f"{name} Column")
    tile = build.combine(column, row, 0.0, f"{name} Tile")
    # + 1 skips the gutter.
    first_texel = build.vector_math(
        "MULTIPLY_ADD", tile, (float(layout.tile_width), float(layout.tile_height), 0.0), (1.0, 1.0, 0.0), label=f"{name} Tile Corner"
    )
    return build.vector_math("ADD", first_texel, texel_xy, label=f"{name} Texel")


def _corner_uvs(build: _NodeBuilder, texel, layout: AtlasLayout, name: str) -> list:
    """UVs of the centres of the 2 x 2 texels from `texel` up (TEXEL_CORNERS order). The upper
    ones lie in the gutter at the tile's last texel, where their weight is 0."""
    uvs = []
    for dx, dy in TEXEL_CORNERS:
        centre = build.vector_math("ADD", texel, (dx + 0.5, dy + 0.5, 0.0), label=f"{name} Texel {dx}{dy}")
        uvs.append(build.vector_math("MULTIPLY", centre, (1.0 / layout.width, 1.0 / layout.height, 0.0), label=f"{name} UV {dx}{dy}"))
    return uvs


def _bilinear(build: _NodeBuilder, textures: list, fraction_x, fraction_y, name: str):
    """Band 1 (vector) and band 0 (float) of the texels in TEXEL_CORNERS order, bilinearly."""
    result = []
    for data_type, output in (("VECTOR", "Color"), ("FLOAT", "Alpha")):
        bottom = build.mix(data_type, fraction_x, textures[0].outputs[output], textures[1].outputs[output], f"{name} {output} Bottom")
        top = build.mix(data_type, fraction_x, textures[2].outputs[output], textures[3].outputs[output], f"{name} {output} Top")
        result.append(build.mix(data_type, fraction_y, bottom, top, f"{name} {output}"))
    return result


@dataclass(frozen=True)
class GroupLevel:
    """What the node group reads one level from: its grid, atlas layout and images by colour."""

    grid: Grid
    layout: AtlasLayout
    images: dict


def _level_tag(level: int) -> str:
    """The prefix of a level's node labels: none for level 0 (its nodes are named as in a group
    without cascades), "L1 ", "L2 ", ... for the coarser levels."""
    return "" if level == 0 else f"L{level} "


def _level_irradiance(build: _NodeBuilder, level: int, source: GroupLevel, position, normal, frames: SequenceFrames):
    """The irradiance sub-tree of one level, lookup.irradiance_cpu on its grid: the position moved
    half of this level's cell along the normal, trilinear between cell centres (clamped to the
    edge cells) from 'Closest' texels of the level's atlases, E = max(0, 0.886227 L00 - 1.023327
    (L1 . n)) per colour. Returns E (before the intensity) as a vector socket, one colour per
    component."""
    tag = _level_tag(level)
    grid, layout = source.grid, source.layout
    # Cell coordinates with cell centres on integers, clamped to the edge cells like the engine.
    h = grid.cell_size
    lookup_point = build.vector_math("MULTIPLY_ADD", normal, (0.5 * h,) * 3, position, label=f"{tag}Half Cell Along Normal")
    cell = build.vector_math(
        "MULTIPLY_ADD", lookup_point, (1.0 / h,) * 3, tuple(-o / h - 0.5 for o in grid.origin), label=f"{tag}Grid Origin"
    )
    cell = build.vector_math("MAXIMUM", cell, (0.0, 0.0, 0.0), label=f"{tag}Clamp Low")
    cell = build.vector_math("MINIMUM", cell, tuple(float(n - 1) for n in grid.dims), label=f"{tag}Grid Dims")
    cell_x, cell_y, cell_z = build.separate(cell, f"{tag}Cell")[:3]

    # Bilinear filtering inside a slice is done here, from four 'Closest' texels, rather than by
    # 'Linear' image sampling: EEVEE samples 'Linear' images with mipmaps chosen from screen-space
    # UV derivatives, and the UV jumps by a tile where the lower slice changes, so pixels along
    # every slice boundary would read a blurred mip level (seams of tens of percent, measured).
    cell_xy = build.combine(cell_x, cell_y, 0.0, f"{tag}Cell XY")
    texel_xy = build.vector_math("FLOOR", cell_xy, label=f"{tag}Texel XY")
    fraction_x, fraction_y = build.separate(
        build.vector_math("SUBTRACT", cell_xy, texel_xy, label=f"{tag}Texel Fraction"), f"{tag}Fraction"
    )[:2]

    # The two nearest slices and the fraction between them (lookup.interpolate's i0, i1, f).
    nz = grid.dims[2]
    lower = build.math("MINIMUM", build.math("FLOOR", cell_z, label=f"{tag}Floor Z"), float(max(nz - 2, 0)), label=f"{tag}Lower Slice")
    upper = build.math("MINIMUM", build.math("ADD", lower, 1.0, label=f"{tag}Next Slice"), float(nz - 1), label=f"{tag}Upper Slice")
    fraction = build.math("SUBTRACT", cell_z, lower, label=f"{tag}Slice Fraction")
    slice_uvs = {
        which: _corner_uvs(build, _tile_texel(build, index, texel_xy, layout, f"{tag}{which}"), layout, f"{tag}{which}")
        for which, index in (("Lower", lower), ("Upper", upper))
    }

    irradiance = []
    for colour in COLOURS:
        name = colour.upper()
        per_slice = []
        for which, uvs in slice_uvs.items():
            textures = []
            for (dx, dy), uv in zip(TEXEL_CORNERS, uvs):
                texture = build.add(
                    "ShaderNodeTexImage", f"{tag}{which} {name} {dx}{dy}", {"Vector": uv}, interpolation="Closest", extension="EXTEND"
                )
                texture.image = source.images[colour]
                _apply_to_image_user(texture.image_user, frames)
                textures.append(texture)
            per_slice.append(_bilinear(build, textures, fraction_x, fraction_y, f"{tag}{which} {name}"))
        (band1_lower, band0_lower), (band1_upper, band0_upper) = per_slice
        band1 = build.mix("VECTOR", fraction, band1_lower, band1_upper, f"{tag}Band 1 {name}")
        band0 = build.mix("FLOAT", fraction, band0_lower, band0_upper, f"{tag}Band 0 {name}")
        # E = 0.886227 L00 - 1.023327 (L1 . n), clamped at 0 (sh.py derives both constants).
        band1_term = build.vector_math("DOT_PRODUCT", band1, normal, label=f"{tag}Band 1 . N {name}")
        band0_term = build.math("MULTIPLY", band0, sh.COSINE_LOBE_BAND0, label=f"{tag}Band 0 Lobe {name}")
        value = build.math("MULTIPLY_ADD", band1_term, -sh.COSINE_LOBE_BAND1, band0_term, label=f"{tag}Irradiance {name}")
        irradiance.append(build.math("MAXIMUM", value, 0.0, label=f"{tag}Clamp {name}"))
    return build.combine(*irradiance, f"{tag}Irradiance")


# The distance, in cells, that a face which does not count for the weight reads as: far beyond the
# ramp (the weight clamps to 1), as lookup.cascade_weight's infinity does.
FAR_CELLS = 1.0e6


def _cascade_weight(build: _NodeBuilder, level: int, grid: Grid, outer: Grid, position):
    """lookup.cascade_weight against the next coarser level `outer`: w = clamp(d - 1, 0, 1), d the
    distance from `position` to the nearest of the level's faces that `outer` reaches beyond
    (lookup.cascade_faces), in the level's cells. Each axis gets its distance above the low face
    and below the high face as one vector each; a face that does not count reads FAR_CELLS (its
    scale 0 and offset FAR_CELLS), so the same nodes serve every set of faces."""
    tag = _level_tag(level)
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
    return build.add("ShaderNodeMath", f"{tag}Cascade Weight", {0: distance, 1: -1.0}, operation="ADD", use_clamp=True).outputs[0]


def build_node_group(name: str, levels: list[GroupLevel], frames: SequenceFrames, intensity: float):
    """The "LPV Indirect" group over `levels` (finest first; one level without cascades): each
    level's _level_irradiance, blended from the coarsest level in by _cascade_weight, times the
    intensity. A failure part way removes the half-built group (write_back's undo log only sees
    the finished one)."""
    tree = bpy.data.node_groups.new(name, "ShaderNodeTree")
    tree[MARKER] = True
    try:
        _fill_node_group(tree, levels, frames, intensity)
    except BaseException:
        bpy.data.node_groups.remove(tree)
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
    build = _NodeBuilder(tree)
    group_input = build.add("NodeGroupInput", "Group Input")
    geometry = build.add("ShaderNodeNewGeometry", "Geometry")
    position = geometry.outputs["Position"]

    # An unconnected group input reads its default (0, 0, 0): use the geometry normal then.
    given = group_input.outputs["Normal"]
    is_given = build.math("GREATER_THAN", build.vector_math("LENGTH", given, label="Normal Length"), 1e-6, label="Normal Given")
    normal = build.mix("VECTOR", is_given, geometry.outputs["Normal"], build.vector_math("NORMALIZE", given, label="Normalize"), "Normal")

    per_level = [_level_irradiance(build, k, level, position, normal, frames) for k, level in enumerate(levels)]
    irradiance = per_level[-1]
    for k in reversed(range(len(levels) - 1)):  # coarse to fine: E = w_k E_k + (1 - w_k) E
        weight = _cascade_weight(build, k, levels[k].grid, levels[k + 1].grid, position)
        irradiance = build.mix("VECTOR", weight, irradiance, per_level[k], f"{_level_tag(k)}Cascade Blend")

    intensity_node = build.add("ShaderNodeValue", "Intensity")
    intensity_node.outputs[0].default_value = intensity
    scaled = build.add("ShaderNodeVectorMath", "Times Intensity", {0: irradiance, "Scale": intensity_node.outputs[0]}, operation="SCALE")
    group_output = build.add("NodeGroupOutput", "Group Output", {"Irradiance": scaled.outputs["Vector"]})
    group_output.is_active_output = True

    grid, layout = levels[0].grid, levels[0].layout
    tree["lpv_grid_origin"] = list(grid.origin)
    tree["lpv_cell_size"] = grid.cell_size
    tree["lpv_dims"] = list(grid.dims)
    tree["lpv_atlas"] = json.dumps({**asdict(layout), "width": layout.width, "height": layout.height, "gutter": 1})
    tree["lpv_channels"] = "RGB = band 1 (Y11 x, Y1-1 y, Y10 z), A = band 0 (Y00)"
    tree["lpv_radiance_scale"] = lookup.irradiance_scale(grid)  # file value = intensity SH * this
    # Every level, finest first (level 0 repeats the properties above): the grids a sequence shares.
    tree["lpv_level_count"] = len(levels)
    tree["lpv_levels"] = json.dumps([
        {"level": k, "grid": level.grid.to_json(),
         "atlas": {**asdict(level.layout), "width": level.layout.width, "height": level.layout.height, "gutter": 1},
         "radiance_scale": lookup.irradiance_scale(level.grid),
         "images": [level.images[c].name.removesuffix(PENDING_SUFFIX) for c in COLOURS],
         # (axis, side) of the faces the weight against the next level measures from; none for the coarsest
         "blend_faces": [list(f) for f in lookup.cascade_faces(level.grid, levels[k + 1].grid)] if k + 1 < len(levels) else []}
        for k, level in enumerate(levels)
    ])


# Bump when build_node_group changes what it builds: a group with another signature is rebuilt.
NODE_GROUP_VERSION = 2  # 2: cascade levels, the intensity as one vector scale


def group_signature(levels: list[GroupLevel], frames: list[int], intensity: float) -> str:
    """Everything the node group is a function of: every level's grid and atlas layout, the
    sequence's frames and the intensity (not the light: that is in the images)."""
    return json.dumps({"version": NODE_GROUP_VERSION,
                       "levels": [{"grid": level.grid.to_json(), "layout": asdict(level.layout)} for level in levels],
                       "frames": [int(f) for f in frames], "intensity": float(intensity)}, sort_keys=True)


def group_frames(group) -> list[int]:
    """The scene frames the group's sequence holds ("lpv_frames"); [] without a group."""
    return [int(f) for f in group.get("lpv_frames", [])] if group is not None else []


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
    """Whether the group reads exactly these levels (a sequence shares every level's grid)."""
    recorded = group_grids(group)
    return len(recorded) == len(grids) and all(same_grid(a, b) for a, b in zip(recorded, grids))
