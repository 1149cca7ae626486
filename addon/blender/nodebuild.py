"""Building blocks of the "LPV Indirect" node group (nodegroup.py): how image sequences map
scene frames to files (SequenceFrames), and a node builder that adds nodes, links or sets their
inputs and lays them out by dependency depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import bpy

from .marks import NODE_PREFIX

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


class NodeBuilder:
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
            socket = _socket(node.inputs, key)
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
