"""Building blocks of the "LPV Indirect" node group (nodegroup.py): how image sequences map
scene frames to files (SequenceFrames), and a node builder that adds nodes, links or sets their
inputs, lays them out by dependency depth and builds parts of the tree as nested node groups.

Why nested groups: every change Blender's Python API makes to a node tree (a new node, a link, a
property) runs the tree's update, which walks the whole tree, so building a tree of n nodes costs
n^2. Measured (Blender 5.0, one core): 300 nodes 0.5 s, 1,200 nodes 14 s; a 'visible' level of
1,163 nodes took 41 s to build. A part built as its own group of m nodes costs m^2 however big the
rest is (100 nodes: 0.065 s, with or without a 1,200-node tree beside it). Cycles and EEVEE
inline nested groups when they compile a material, so the shader is the same."""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import Optional

import bpy

from .marks import MARKER, NODE_PREFIX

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


def apply_to_image_user(image_user, frames: SequenceFrames) -> None:
    image_user.frame_start = frames.start
    image_user.frame_duration = frames.duration
    image_user.frame_offset = frames.offset
    image_user.use_cyclic = frames.cyclic
    image_user.use_auto_refresh = True


# --- node building -----------------------------------------------------------------------------


def _socket(sockets, key):
    """A node's socket by index, identifier or name (enabled ones first: a Mix or Map Range node
    keeps one socket set per data type under the same names)."""
    if isinstance(key, int):
        return sockets[key]
    for match in (lambda s: s.enabled and s.identifier == key, lambda s: s.enabled and s.name == key, lambda s: s.identifier == key):
        found = next((s for s in sockets if match(s)), None)
        if found is not None:
            return found
    raise KeyError(key)


# The interface socket type that carries a socket of each type into or out of a nested group.
_INTERFACE_TYPES = {"VALUE": "NodeSocketFloat", "VECTOR": "NodeSocketVector", "RGBA": "NodeSocketColor"}
# The custom properties that tie a tree's nested groups to it: the tree's PARTS_ID, and each
# nested group's PART_OF, the same string (nested groups may be renamed by Blender on a clash).
PARTS_ID = "lpv_parts"
PART_OF = "lpv_part_of"


def parts_of(tree) -> list:
    """The nested groups built for `tree` (NodeBuilder.subgroup), at every depth."""
    key = tree.get(PARTS_ID) if tree is not None else None
    return [g for g in bpy.data.node_groups if key is not None and g.get(PART_OF) == key]


def remove_tree(tree) -> None:
    """Remove a tree built by a NodeBuilder and its nested groups."""
    for part in parts_of(tree):
        bpy.data.node_groups.remove(part)
    bpy.data.node_groups.remove(tree)


def all_nodes(tree) -> list:
    """The nodes of `tree` and of its nested groups."""
    return list(tree.nodes) + [node for part in parts_of(tree) for node in part.nodes]


class NodeBuilder:
    """Adds nodes to a tree, links or sets their inputs, and lays them out left to right by
    dependency depth so the group reads like the formula.

    subgroup() gives a builder for a part of the tree built as a nested node group (module
    docstring). A socket of an enclosing tree handed to the part's nodes comes in through an input
    of the part's group (made on first use, through every level of nesting); finish() gives the
    part its outputs and adds its Group node to the enclosing tree."""

    COLUMN_WIDTH = 220.0
    ROW_HEIGHT = 170.0

    def __init__(self, tree, parent: Optional["NodeBuilder"] = None, label: str = "") -> None:
        self.tree = tree
        self.parent = parent
        self.label = label
        self._depth: dict[str, int] = {}
        self._rows: dict[int, int] = {}
        self._imports: dict[int, tuple] = {}  # outer socket's pointer: (outer socket, interface identifier)
        self._group_input = None
        if parent is None and PARTS_ID not in tree:
            tree[PARTS_ID] = uuid.uuid4().hex

    def _root(self) -> "NodeBuilder":
        return self if self.parent is None else self.parent._root()

    def local(self, value):
        """`value` (a socket) as a socket of this tree: itself, or the Group Input output through
        which a socket of an enclosing tree comes in."""
        if value.id_data == self.tree:
            return value
        if self.parent is None:
            raise ValueError(f"socket {value.name!r} of node {value.node.name!r} is not in tree {self.tree.name!r}")
        key = value.as_pointer()
        if key not in self._imports:
            outer = self.parent.local(value)
            if self._group_input is None:
                self._group_input = self.add("NodeGroupInput", f"{self.label} Input")
            item = self.tree.interface.new_socket(f"{value.node.label or value.node.name} {value.name}", in_out="INPUT",
                                                  socket_type=_INTERFACE_TYPES[value.type])
            self._imports[key] = (outer, item.identifier)
        identifier = self._imports[key][1]
        return next(s for s in self._group_input.outputs if s.identifier == identifier)

    def subgroup(self, label: str) -> "NodeBuilder":
        """A builder for a part of this tree built as its own node group (hidden from Blender's
        lists by the leading dot), tied to the root tree by PART_OF."""
        tree = bpy.data.node_groups.new("." + NODE_PREFIX + label, "ShaderNodeTree")
        tree[MARKER] = True
        tree[PART_OF] = self._root().tree[PARTS_ID]
        return NodeBuilder(tree, parent=self, label=label)

    def finish(self, outputs: dict) -> dict:
        """Give this part's group the `outputs` (name: socket of this tree) and add its Group node
        to the enclosing tree, its inputs linked to the sockets that came in; returns the Group
        node's outputs by name (sockets of the enclosing tree)."""
        identifiers = {}
        for name, socket in outputs.items():
            identifiers[name] = self.tree.interface.new_socket(name, in_out="OUTPUT", socket_type=_INTERFACE_TYPES[socket.type]).identifier
        output = self.add("NodeGroupOutput", f"{self.label} Output", {identifiers[name]: socket for name, socket in outputs.items()})
        output.is_active_output = True
        node = self.parent.add("ShaderNodeGroup", self.label, {identifier: outer for outer, identifier in self._imports.values()},
                               node_tree=self.tree)
        return {name: next(s for s in node.outputs if s.identifier == identifiers[name]) for name in outputs}

    def add(self, bl_idname: str, label: str = "", inputs: Optional[dict] = None, **properties):
        node = self.tree.nodes.new(bl_idname)
        node.name = NODE_PREFIX + label if label else node.name
        node.label = label
        for key, value in properties.items():
            setattr(node, key, value)
        depth = 0
        for key, value in (inputs or {}).items():
            socket = _socket(node.inputs, key)
            if isinstance(value, bpy.types.NodeSocket):
                value = self.local(value)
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

    def math(self, operation: str, a, b=0.0, c=0.0, label: str = "", clamp: bool = False):
        node = self.add("ShaderNodeMath", label or operation.title(), {0: a, 1: b, 2: c}, operation=operation, use_clamp=clamp)
        return node.outputs[0]

    def vector_math(self, operation: str, a, b=(0.0, 0.0, 0.0), c=(0.0, 0.0, 0.0), label: str = ""):
        node = self.add("ShaderNodeVectorMath", label or operation.title(), {0: a, 1: b, 2: c}, operation=operation)
        return node.outputs["Value" if operation in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else "Vector"]

    def scale(self, vector, factor, label: str):
        node = self.add("ShaderNodeVectorMath", label, {0: vector, "Scale": factor}, operation="SCALE")
        return node.outputs["Vector"]

    def mix(self, data_type: str, factor, a, b, label: str, blend_type: str = "MIX", clamp_factor: bool = True):
        properties = {"blend_type": blend_type} if data_type == "RGBA" else {}
        node = self.add("ShaderNodeMix", label, {"Factor": factor, "A": a, "B": b}, data_type=data_type, clamp_factor=clamp_factor,
                        **properties)
        return next(s for s in node.outputs if s.enabled)

    def map_range(self, value, from_min, from_max, to_min, to_max, label: str, vector: bool):
        """Clamped linear Map Range: to_min + (value - from_min) / (from_max - from_min) (to_max -
        to_min), clamped into the to range (either order); a zero from range gives to_min
        (FLOAT_VECTOR: a safe division) and, for FLOAT, 0 (so FLOAT gets constant ranges only)."""
        names = ("Vector", "From_Min_FLOAT3", "From_Max_FLOAT3", "To_Min_FLOAT3", "To_Max_FLOAT3") if vector else \
            ("Value", "From Min", "From Max", "To Min", "To Max")
        node = self.add("ShaderNodeMapRange", label, dict(zip(names, (value, from_min, from_max, to_min, to_max))),
                        data_type="FLOAT_VECTOR" if vector else "FLOAT", interpolation_type="LINEAR", clamp=True)
        return node.outputs["Vector" if vector else "Result"]

    def separate(self, vector, label: str):
        return self.add("ShaderNodeSeparateXYZ", label, {0: vector}).outputs

    def combine(self, x, y, z, label: str):
        return self.add("ShaderNodeCombineXYZ", label, {0: x, 1: y, 2: z}).outputs[0]
