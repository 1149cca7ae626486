"""The material side of the write-back: the "LPV Indirect" group inserted into a material's
surface as albedo * Irradiance / pi emission, and taken out again.

insert_into_material finds the Principled or Diffuse BSDF that feeds the active output's Surface
(find_diffuse_bsdf), adds a frame of marked nodes (the group, albedo x irradiance, an Emission
with strength 1 / pi that diffuse rays do not see, an Add Shader per output) and records on the
material (custom property MARKER) what it relinked: remove_from_material follows that record to
restore the Surface links, the active node and Cycles' emission sampling exactly.

Why diffuse rays must not see it. The emission is the surface's own diffuse bounce light: the
light the LPV gives every other surface is in that surface's own emission already. Cycles does
not sample it as a light (emission_sampling NONE), but with Max Bounces 0 it still follows one
ray from every camera hit: Cycles lights a surface from lamps by next-event estimation and by the
BSDF-sampled ray its multiple importance sampling needs, which it traces to the next surface and
stops there ("terminate on next surface") so that the emission it hits still counts as direct
light. Those rays are diffuse rays; what they hit on an LPV surface is its baked bounce light, so
every surface received the bounce light twice, once from its own insertion and once more from the
emission of the surfaces it sees: in a closed room, where every such ray hits an LPV surface,
Cycles rendered 1.35 times EEVEE's light. The strength is times 1 - Is Diffuse Ray (Light Path),
so camera, glossy and transmission rays see the baked light and diffuse rays do not (EEVEE's
render is a camera view, its light probe bakes are diffuse rays: it does not bake the LPV into
them either).
"""

from __future__ import annotations

import json
import math
from typing import Optional

import bpy

from .marks import MARKER, NODE_PREFIX, is_ours


def _active_outputs(tree) -> list:
    outputs = []
    for target in ("ALL", "EEVEE", "CYCLES"):
        node = tree.get_output_node(target)
        if node is not None and node not in outputs and not is_ours(node):
            outputs.append(node)
    return outputs


def find_diffuse_bsdf(tree, outputs):
    """The Principled or Diffuse BSDF upstream of the output's Surface (nearest first), or None."""
    queue = [link.from_node for out in outputs for link in out.inputs["Surface"].links]
    seen = set()
    while queue:
        node = queue.pop(0)
        if node.name in seen:
            continue
        seen.add(node.name)
        if node.bl_idname in ("ShaderNodeBsdfPrincipled", "ShaderNodeBsdfDiffuse"):
            return node
        queue.extend(link.from_node for socket in node.inputs for link in socket.links)
    return None


def _socket_by_identifier(sockets, identifier: str):
    return next((s for s in sockets if s.identifier == identifier), None)


def insert_into_material(material, group) -> Optional[str]:
    """Add albedo * Irradiance / pi as emission to the material's surface. Returns None when done,
    else why the material was left alone."""
    tree = material.node_tree
    if tree is None:
        return "no node tree"
    outputs = _active_outputs(tree)
    if not outputs:
        return "no material output"
    bsdf = find_diffuse_bsdf(tree, outputs)
    if bsdf is None:
        return "no Principled or Diffuse BSDF feeds the surface"

    # Written before any change, so a failure part way leaves a record that removal can follow.
    record = {
        "active_node": tree.nodes.active.name if tree.nodes.active is not None else "",
        "outputs": [
            {
                "node": out.name,
                "from_node": link.from_node.name if link else "",
                "from_socket": link.from_socket.identifier if link else "",
            }
            for out in outputs
            for link in [out.inputs["Surface"].links[0] if out.inputs["Surface"].links else None]
        ],
    }
    cycles = getattr(material, "cycles", None)
    if cycles is not None:
        # Cycles treats emissive surfaces as lights and would light other surfaces with the baked
        # indirect light (counting it twice); the emission must only be seen, never sampled.
        record["emission_sampling"] = cycles.emission_sampling
    material[MARKER] = json.dumps(record)
    if cycles is not None:
        cycles.emission_sampling = "NONE"

    def add(bl_idname: str, label: str, location):
        node = tree.nodes.new(bl_idname)
        node[MARKER] = True
        node.name = node.label = NODE_PREFIX + label
        node.location = location
        node.parent = frame
        return node

    x, y = outputs[0].location.x, outputs[0].location.y - 350.0
    frame = tree.nodes.new("NodeFrame")
    frame[MARKER] = True
    frame.name = NODE_PREFIX + "Indirect Light"
    frame.label = "LPV Indirect Light (baked, removed by Clear)"
    group_node = add("ShaderNodeGroup", "Indirect", (x - 700.0, y))
    group_node.node_tree = group
    normal_input = bsdf.inputs["Normal"]
    if normal_input.is_linked:
        tree.links.new(normal_input.links[0].from_socket, group_node.inputs["Normal"])

    albedo_input = bsdf.inputs["Base Color" if bsdf.bl_idname == "ShaderNodeBsdfPrincipled" else "Color"]
    if albedo_input.is_linked:
        albedo = albedo_input.links[0].from_socket
    else:
        albedo_node = add("ShaderNodeRGB", "Albedo", (x - 700.0, y - 200.0))
        albedo_node.outputs[0].default_value = albedo_input.default_value
        albedo = albedo_node.outputs[0]

    multiply = add("ShaderNodeMix", "Albedo x Irradiance", (x - 450.0, y))
    multiply.data_type = "RGBA"
    multiply.blend_type = "MULTIPLY"
    multiply.inputs["Factor"].default_value = 1.0
    colour_inputs = [s for s in multiply.inputs if s.enabled and s.bl_idname.startswith("NodeSocketColor")]
    tree.links.new(albedo, colour_inputs[0])
    tree.links.new(group_node.outputs["Irradiance"], colour_inputs[1])
    emission = add("ShaderNodeEmission", "Emission", (x - 250.0, y))
    tree.links.new(next(s for s in multiply.outputs if s.enabled), emission.inputs["Color"])
    # Diffuse radiance of irradiance E is albedo * E / pi; diffuse rays see none of it (module
    # docstring): strength (1 - Is Diffuse Ray) / pi.
    light_path = add("ShaderNodeLightPath", "Light Path", (x - 450.0, y - 200.0))
    strength = add("ShaderNodeMath", "Strength", (x - 250.0, y - 200.0))
    strength.operation = "MULTIPLY_ADD"
    tree.links.new(light_path.outputs["Is Diffuse Ray"], strength.inputs[0])
    strength.inputs[1].default_value = -1.0 / math.pi
    strength.inputs[2].default_value = 1.0 / math.pi
    tree.links.new(strength.outputs[0], emission.inputs["Strength"])

    for out in outputs:
        surface = out.inputs["Surface"]
        original = surface.links[0].from_socket if surface.links else None
        add_shader = add("ShaderNodeAddShader", f"Add Indirect ({out.name})", (x, y + 150.0))
        if original is not None:
            tree.links.new(original, add_shader.inputs[0])
        tree.links.new(emission.outputs[0], add_shader.inputs[1])
        tree.links.new(add_shader.outputs[0], surface)
    _restore_active_node(tree, record["active_node"])
    return None


def _restore_active_node(tree, name: str) -> None:
    # New nodes become active; the user's active node is part of the state clear() restores.
    if name in tree.nodes:
        tree.nodes.active = tree.nodes[name]


def remove_from_material(material) -> bool:
    """Remove every inserted node and restore the Surface links and active node. Returns whether
    the material had an insertion."""
    record_text = material.get(MARKER)
    tree = material.node_tree
    if record_text is None and (tree is None or not any(is_ours(n) for n in tree.nodes)):
        return False
    if tree is not None:
        for node in [n for n in tree.nodes if is_ours(n)]:
            tree.nodes.remove(node)
        record = json.loads(record_text) if record_text else {"outputs": [], "active_node": ""}
        for entry in record["outputs"]:
            out, source = tree.nodes.get(entry["node"]), tree.nodes.get(entry["from_node"])
            socket = _socket_by_identifier(source.outputs, entry["from_socket"]) if source is not None else None
            if out is not None and socket is not None:
                tree.links.new(socket, out.inputs["Surface"])
        _restore_active_node(tree, record["active_node"])
        if "emission_sampling" in record and getattr(material, "cycles", None) is not None:
            material.cycles.emission_sampling = record["emission_sampling"]
    if record_text is not None:
        del material[MARKER]
    return True


def materials_of(object_names) -> list:
    """Unique materials of the named objects, in first-seen order (a shared material once)."""
    materials = []
    for name in object_names:
        obj = bpy.data.objects.get(name)
        if obj is None:
            continue
        for slot in obj.material_slots:
            if slot.material is not None and slot.material not in materials:
                materials.append(slot.material)
    return materials
