"""The evaluated depsgraph -> the engine's input: world-space triangles, their albedo, the suns.

What is baked is what the depsgraph yields in `object_instances` (collection instances, vertex and
face instancing and geometry-nodes instances expanded, modifiers applied), filtered so that the bake
sees what F12 renders:

- The depsgraph itself drops what its mode hides: a viewport depsgraph (the one operators get from
  `context.evaluated_depsgraph_get()`) yields no object hidden in the view layer (eye icon,
  "Disable in Viewports", excluded collections); a render depsgraph yields no object disabled for
  render. Modifiers use the depsgraph's levels (viewport or render).
- On top of that an object with `hide_render` ("Disable in Renders") is skipped, as F12 skips it.
  For an instance the instancer's `hide_render` counts, and the instanced object's own too where
  Blender's instancing honours it: members of an instanced collection and children of vertex/face
  instancing. An object that geometry nodes reference (Object Info, Instance on Points) is
  instanced even when it is hidden itself, the usual way to set up a scatter, so there it does not.
- `lpv_exclude` on the object or on its instancer leaves it out (suns included).

Curves, text, surfaces and metaballs need no special case: the depsgraph yields their evaluated
geometry as MESH instances beside the object itself (calling to_mesh() on them would count it twice).

Albedo is one linear RGB per material, read from the Principled or Diffuse BSDF on the Material
Output's Surface (an Image Texture on the colour counts as the mean of its pixels). Everything the
extraction had to guess is listed in `Extraction.warnings`, one line per kind of problem."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import bpy
import numpy as np

from ..engine import SceneData, SceneError, Sun
from ..engine.planner import NothingToBake
from . import marks

DEFAULT_ALBEDO = (0.8, 0.8, 0.8)

# Colour input of each supported surface shader, by node type.
SHADER_COLOUR_INPUTS = {"ShaderNodeBsdfPrincipled": "Base Color", "ShaderNodeBsdfDiffuse": "Color"}

# Colour spaces whose pixel values are already linear (Blender 4.2 to 5.0 names).
LINEAR_COLOURSPACES = {"Non-Color", "Linear Rec.709", "Linear", "Linear CIE-XYZ D65", "Linear CIE-XYZ E",
                       "Linear DCI-P3 D65", "Linear FilmLight E-Gamut", "Linear Rec.2020", "ACEScg", "ACES2065-1"}

# The custom property writeback.MARKER that marks the nodes the write-back inserts into materials.

# Many instances of one small mesh are transformed together, this many vertices per numpy call:
# large enough to amortise the per-call overhead, small enough to keep the float64 copy modest.
BATCH_VERTICES = 1 << 21

# Kinds of warning: (one name, several names). {count} and {names} are filled in.
NO_MATERIAL = ("1 object has no material: grey 0.8 used ({names})",
               "{count} objects have no material: grey 0.8 used ({names})")
UNSUPPORTED_SURFACE = (
    "1 material has no Principled or Diffuse BSDF on its Surface: its viewport colour used ({names})",
    "{count} materials have no Principled or Diffuse BSDF on their Surface: their viewport colour used ({names})")
UNSUPPORTED_COLOUR_LINK = (
    "1 material takes its colour from a node other than an Image Texture: the unlinked colour used ({names})",
    "{count} materials take their colour from nodes other than an Image Texture: the unlinked colour used ({names})")
IMAGE_WITHOUT_PIXELS = (
    "1 material's Image Texture has no pixels (no image or a missing file): the unlinked colour used ({names})",
    "{count} materials' Image Textures have no pixels (no image or a missing file): the unlinked colour used ({names})")
UNKNOWN_COLOURSPACE = ("1 image is in a colour space not converted here: its pixels read as linear ({names})",
                       "{count} images are in colour spaces not converted here: their pixels read as linear ({names})")
ALBEDO_CLAMPED = ("1 material has a colour outside 0..1: clamped ({names})",
                  "{count} materials have colours outside 0..1: clamped ({names})")
DARK_SUN = ("1 sun gives no light (strength or colour 0) and is left out ({names})",
            "{count} suns give no light (strength or colour 0) and are left out ({names})")


@dataclass
class Extraction:
    """What extract() read: the engine's SceneData and what the panel and report show about it."""

    scene: SceneData
    object_names: list[str]  # original objects that gave triangles (for instances the instanced one)
    triangle_count: int
    bounds: tuple[np.ndarray, np.ndarray]  # (min, max) of all triangles, float64
    sun_names: list[str]
    warnings: list[str]
    # The depsgraph the extraction came from, so volume_bounds() evaluates the bounds object in the
    # same state (frame, modifiers). Only valid while that depsgraph lives.
    depsgraph: Optional[bpy.types.Depsgraph] = field(default=None, repr=False, compare=False)


def extract(depsgraph: bpy.types.Depsgraph) -> Extraction:
    """Read every visible, non-excluded mesh and sun of the evaluated depsgraph."""
    warnings = _Warnings()
    visibility = _RenderVisibility()
    geometry = _GeometryGatherer(warnings)
    suns: list[Sun] = []
    sun_names: list[str] = []
    for instance in depsgraph.object_instances:
        obj = instance.object
        if obj.type not in {"MESH", "LIGHT"} or not visibility.is_baked(instance):
            continue
        if obj.type == "MESH":
            geometry.add(instance)
        elif obj.data.type == "SUN":
            sun = _sun_of(instance)
            if max(sun.irradiance) > 0.0:
                suns.append(sun)
                sun_names.append(obj.original.name)
            else:
                warnings.add(DARK_SUN, obj.original.name)

    triangles, albedo, bounds = geometry.assemble()
    if len(triangles) == 0:
        raise SceneError("Nothing to bake: no visible mesh objects")
    if not suns:
        if warnings.has(DARK_SUN):
            raise NothingToBake("Every sun lamp has strength 0 (or a black colour): nothing to bounce")
        raise NothingToBake("The scene has no sun lamp: add a Sun light to bake bounce light")
    return Extraction(
        scene=SceneData(triangles, albedo, sun=suns),
        object_names=geometry.object_names(),
        triangle_count=len(triangles),
        bounds=bounds,
        sun_names=sun_names,
        warnings=warnings.lines(),
        depsgraph=depsgraph,
    )


def volume_bounds(lpv_settings, extraction: Extraction) -> Optional[tuple]:
    """The light volume's world box ((xmin, ymin, zmin), (xmax, ymax, zmax)) for the engine's
    Settings.bounds, or None in 'SCENE' mode (the engine then takes the scene's box plus a cell).
    A box wholly outside the baked triangles' bounding box is an error: light that starts outside
    the volume is lost, so such a bake would come out black."""
    mode = lpv_settings.bounds_mode
    if mode == "SCENE":
        return None
    if mode == "MANUAL":
        lower, upper = tuple(lpv_settings.bounds_min), tuple(lpv_settings.bounds_max)
        inverted = [axis for axis, lo, hi in zip("XYZ", lower, upper) if hi < lo]
        if inverted:
            raise SceneError(f"Manual volume bounds: Max is below Min along {', '.join(inverted)}")
    elif mode == "OBJECT":
        lower, upper = _object_world_box(lpv_settings.bounds_object, extraction.depsgraph)
    else:
        raise SceneError(f"Unknown volume bounds mode {mode!r}")
    scene_lower, scene_upper = extraction.bounds
    if np.any(np.asarray(upper) < scene_lower) or np.any(np.asarray(lower) > scene_upper):
        raise SceneError("The light volume's bounds contain none of the baked objects: move or enlarge them")
    return lower, upper


# --- visibility -------------------------------------------------------------------------------


class _RenderVisibility:
    """Decides which depsgraph instances F12 would render and the artist has not excluded (the rule
    is in the module docstring). Caches the members of each instanced collection."""

    def __init__(self) -> None:
        self._collection_members: dict[int, set[int]] = {}

    def is_baked(self, instance: bpy.types.DepsgraphObjectInstance) -> bool:
        obj = instance.object.original
        if not instance.is_instance:
            return instance.show_self and not (obj.hide_render or _excluded(obj))
        instancer = instance.parent.original
        if instancer.hide_render or _excluded(instancer) or _excluded(obj):
            return False
        return not (obj.hide_render and self._instancing_honours_own_visibility(instancer, obj))

    def _instancing_honours_own_visibility(self, instancer: bpy.types.Object, obj: bpy.types.Object) -> bool:
        if instancer.instance_type in {"VERTS", "FACES"}:
            return True
        if instancer.instance_type != "COLLECTION" or instancer.instance_collection is None:
            return False  # geometry nodes (or a curve's own mesh, whose instancer is itself)
        key = instancer.as_pointer()
        if key not in self._collection_members:
            members = instancer.instance_collection.all_objects
            self._collection_members[key] = {member.as_pointer() for member in members}
        return obj.as_pointer() in self._collection_members[key]


def _excluded(obj: bpy.types.Object) -> bool:
    # getattr: scripts may extract without the add-on's properties registered.
    return getattr(obj, "lpv_exclude", False)


# --- geometry ---------------------------------------------------------------------------------


@dataclass
class _MeshArrays:
    """One evaluated mesh in object space, read once however many instances use it."""

    positions: np.ndarray  # (V, 3) float32
    triangle_vertices: np.ndarray  # (T, 3) int32
    material_index: np.ndarray  # (T,) int32
    used: Optional[np.ndarray]  # (V,) bool, the vertices some triangle uses; None when all are

    @classmethod
    def read(cls, mesh: bpy.types.Mesh) -> "_MeshArrays":
        mesh.calc_loop_triangles()
        triangle_count = len(mesh.loop_triangles)
        positions = np.empty((len(mesh.vertices), 3), dtype=np.float32)
        mesh.vertices.foreach_get("co", positions.reshape(-1))
        triangle_vertices = np.empty((triangle_count, 3), dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", triangle_vertices.reshape(-1))
        used = np.zeros(len(positions), dtype=bool)
        used[triangle_vertices.reshape(-1)] = True
        return cls(positions, triangle_vertices, _triangle_material_index(mesh, triangle_count),
                   None if used.all() else used)


def _triangle_material_index(mesh: bpy.types.Mesh, triangle_count: int) -> np.ndarray:
    """Material slot of each loop triangle. Read through the face attribute and
    loop_triangle_polygons (both raw arrays) rather than loop_triangles' material_index, which
    RNA fetches triangle by triangle (0.13 s against 1 ms for a million triangles)."""
    attribute = mesh.attributes.get("material_index")
    if attribute is None or attribute.domain != "FACE" or triangle_count == 0:
        return np.zeros(triangle_count, dtype=np.int32)  # no attribute: every face uses slot 0
    face_material = np.empty(len(mesh.polygons), dtype=np.int32)
    attribute.data.foreach_get("value", face_material)
    triangle_face = np.empty(triangle_count, dtype=np.int32)
    mesh.loop_triangle_polygons.foreach_get("value", triangle_face)
    return face_material[triangle_face]


@dataclass
class _InstanceGroup:
    """Every placement of one mesh by one original object: the mesh's triangles and albedo are
    the same for all of them, only the world matrix differs."""

    name: str  # the original object's name
    mesh: _MeshArrays
    albedo: np.ndarray  # (T, 3) float32
    matrices: list[np.ndarray] = field(default_factory=list)  # (4, 4) float64 each


class _GeometryGatherer:
    """Collects mesh instances while the depsgraph is iterated (evaluated data is only valid during
    the iteration, so meshes and materials are read at once and cached), then writes all triangles
    into one preallocated array."""

    def __init__(self, warnings: "_Warnings") -> None:
        self._warnings = warnings
        self._meshes: dict[int, _MeshArrays] = {}
        self._groups: dict[tuple[int, int], _InstanceGroup] = {}
        self._materials = _MaterialAlbedo(warnings)

    def add(self, instance: bpy.types.DepsgraphObjectInstance) -> None:
        obj = instance.object
        mesh = obj.data
        # The mesh of an evaluated object (or of a temporary instance object) is the evaluated
        # mesh, alive for the whole iteration, so its address identifies it. Material slots can be
        # linked to the object, so the group is per mesh and original object.
        mesh_key = mesh.as_pointer()
        group_key = (mesh_key, obj.original.as_pointer())
        group = self._groups.get(group_key)
        if group is None:
            arrays = self._meshes.get(mesh_key)
            if arrays is None:
                arrays = self._meshes[mesh_key] = _MeshArrays.read(mesh)
            albedo = self._triangle_albedo(obj, arrays)
            group = self._groups[group_key] = _InstanceGroup(obj.original.name, arrays, albedo)
        group.matrices.append(np.array(instance.matrix_world, dtype=np.float64))

    def _triangle_albedo(self, obj: bpy.types.Object, mesh: _MeshArrays) -> np.ndarray:
        if len(mesh.triangle_vertices) == 0:
            return np.empty((0, 3), dtype=np.float32)  # nothing to colour, nothing to warn about
        slot_albedo = []
        for slot in obj.material_slots:
            if slot.material is None:
                self._warnings.add(NO_MATERIAL, obj.original.name)
                slot_albedo.append(DEFAULT_ALBEDO)
            else:
                slot_albedo.append(self._materials.albedo(slot.material))
        if not slot_albedo:
            self._warnings.add(NO_MATERIAL, obj.original.name)
            slot_albedo.append(DEFAULT_ALBEDO)
        # Indices past the last slot use the last slot, as Cycles does.
        slot_of_triangle = np.clip(mesh.material_index, 0, len(slot_albedo) - 1)
        return np.asarray(slot_albedo, dtype=np.float32)[slot_of_triangle]

    def object_names(self) -> list[str]:
        return sorted({g.name for g in self._groups.values() if len(g.mesh.triangle_vertices)})

    def assemble(self) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """All triangles in world space (T, 3, 3) float32, their albedo (T, 3) float32, and their
        bounds (float64 of the float32 positions)."""
        groups = [g for g in self._groups.values() if len(g.mesh.triangle_vertices)]
        total = sum(len(g.mesh.triangle_vertices) * len(g.matrices) for g in groups)
        triangles = np.empty((total, 3, 3), dtype=np.float32)
        albedo = np.empty((total, 3), dtype=np.float32)
        lower, upper = np.full(3, np.inf), np.full(3, -np.inf)
        start = 0
        for group in groups:
            mesh = group.mesh
            per_instance = len(mesh.triangle_vertices)
            batch = max(1, BATCH_VERTICES // max(1, len(mesh.positions)))
            for first in range(0, len(group.matrices), batch):
                matrices = np.stack(group.matrices[first:first + batch])
                end = start + per_instance * len(matrices)
                world = _transform(mesh.positions, matrices)  # (K, V, 3) float32
                used = world if mesh.used is None else world[:, mesh.used]
                if not np.isfinite(used).all():
                    raise SceneError(f"Object '{group.name}' has non-finite vertex positions")
                out = triangles[start:end].reshape(len(matrices), per_instance, 3, 3)
                np.take(world, mesh.triangle_vertices, axis=1, out=out)
                albedo[start:end].reshape(len(matrices), per_instance, 3)[:] = group.albedo
                points = used.reshape(-1, 3)
                # Column by column: numpy reduces a (N, 3) array along axis 0 ten times slower.
                lower = np.minimum(lower, [points[:, axis].min() for axis in range(3)])
                upper = np.maximum(upper, [points[:, axis].max() for axis in range(3)])
                start = end
        return triangles, albedo, (lower.astype(np.float64), upper.astype(np.float64))


def _transform(positions: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """Object-space positions (V, 3) through K world matrices (K, 4, 4): (K, V, 3) float32,
    computed in float64 so large offsets do not lose the mesh's own precision first."""
    rotation_scale = matrices[:, :3, :3].transpose(0, 2, 1)
    translation = matrices[:, None, :3, 3]
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite input is reported by the caller
        world = np.matmul(positions.astype(np.float64)[None], rotation_scale) + translation
        return world.astype(np.float32)


# --- materials --------------------------------------------------------------------------------


class _MaterialAlbedo:
    """Linear RGB albedo of a material (clamped to 0..1), cached per material and per image."""

    def __init__(self, warnings: "_Warnings") -> None:
        self._warnings = warnings
        self._by_material: dict[int, tuple[float, float, float]] = {}
        self._by_image: dict[int, Optional[np.ndarray]] = {}

    def albedo(self, material: bpy.types.Material) -> tuple[float, float, float]:
        key = material.as_pointer()
        if key not in self._by_material:
            colour = np.asarray(self._unclamped(material), dtype=np.float64)
            if np.any(colour < 0.0) or np.any(colour > 1.0):
                self._warnings.add(ALBEDO_CLAMPED, material.name)
            self._by_material[key] = tuple(float(c) for c in np.clip(colour, 0.0, 1.0))
        return self._by_material[key]

    def _unclamped(self, material: bpy.types.Material):
        viewport_colour = tuple(material.diffuse_color)[:3]
        if material.node_tree is None or (bpy.app.version < (5, 0, 0) and not material.use_nodes):
            return viewport_colour  # what Cycles and EEVEE shade such a material with
        shader = surface_shader(material.node_tree)
        colour_input = SHADER_COLOUR_INPUTS.get(shader.bl_idname) if shader is not None else None
        if colour_input is None:
            self._warnings.add(UNSUPPORTED_SURFACE, material.name)
            return viewport_colour
        socket = shader.inputs[colour_input]
        unlinked_colour = tuple(socket.default_value)[:3]
        source = upstream_node(socket)
        if source is None:
            return unlinked_colour
        if source.bl_idname != "ShaderNodeTexImage":
            self._warnings.add(UNSUPPORTED_COLOUR_LINK, material.name)
            return unlinked_colour
        image_colour = self._image_mean(source.image) if source.image is not None else None
        if image_colour is None:
            self._warnings.add(IMAGE_WITHOUT_PIXELS, material.name)
            return unlinked_colour
        return image_colour

    def _image_mean(self, image: bpy.types.Image) -> Optional[np.ndarray]:
        """Mean linear RGB of the image's pixels, None when it has none."""
        key = image.as_pointer()
        if key not in self._by_image:
            self._by_image[key] = self._read_image_mean(image)
        return self._by_image[key]

    def _read_image_mean(self, image: bpy.types.Image) -> Optional[np.ndarray]:
        pixels = np.empty(len(image.pixels), dtype=np.float32)  # len() loads the file if needed
        if pixels.size == 0 or image.channels < 1:
            return None
        image.pixels.foreach_get(pixels)
        pixels = pixels.reshape(-1, image.channels)
        rgb = pixels[:, :3] if image.channels >= 3 else np.repeat(pixels[:, :1], 3, axis=1)
        # Blender keeps float buffers in scene-linear; byte buffers hold the file's encoded values.
        colourspace = image.colorspace_settings.name
        if not image.is_float:
            if colourspace == "sRGB":
                rgb = _srgb_to_linear(rgb)
            elif colourspace not in LINEAR_COLOURSPACES:
                self._warnings.add(UNKNOWN_COLOURSPACE, f"{image.name} ({colourspace})")
        return rgb.mean(axis=0, dtype=np.float64)


def surface_shader(tree: bpy.types.NodeTree) -> Optional[bpy.types.Node]:
    """The shader node on the Material Output's Surface (Cycles' output: the reference renderer).
    A baked material's Surface comes from the write-back's Add Shader (original shader + LPV
    emission): read through it, or every re-bake would find no BSDF and use grey."""
    output = tree.get_output_node("CYCLES")
    shader = upstream_node(output.inputs["Surface"]) if output is not None else None
    while shader is not None and shader.bl_idname == "ShaderNodeAddShader" and shader.get(marks.MARKER):
        shader = upstream_node(shader.inputs[0])
    return shader


def upstream_node(socket: bpy.types.NodeSocket) -> Optional[bpy.types.Node]:
    """The node feeding an input socket, through reroutes; None if unlinked or the link is muted."""
    while socket.is_linked:
        link = socket.links[0]
        if link.is_muted or not link.is_valid:
            return None
        node = link.from_node
        if node.bl_idname != "NodeReroute":
            return node
        socket = node.inputs[0]
    return None


def _srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """The sRGB transfer function's inverse (IEC 61966-2-1), which Blender's 'sRGB' space uses."""
    encoded = encoded.astype(np.float64)
    return np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)


# --- suns and bounds --------------------------------------------------------------------------


def _sun_of(instance: bpy.types.DepsgraphObjectInstance) -> Sun:
    """Blender lights shine down their local -Z axis; strength is W/m^2, tinted by the colour."""
    light = instance.object.data
    name = instance.object.original.name
    z_axis = np.array(instance.matrix_world, dtype=np.float64)[:3, 2]
    length = float(np.linalg.norm(z_axis))
    if not np.isfinite(length) or length < 1e-12:
        raise SceneError(f"Sun '{name}' has no direction (its scale is zero or not finite)")
    if light.energy < 0.0:
        raise SceneError(f"Sun '{name}' has a negative strength")
    irradiance = light.energy * np.asarray(light.color, dtype=np.float64)
    return Sun(direction=tuple(-z_axis / length), irradiance=tuple(irradiance))


def _object_world_box(obj: Optional[bpy.types.Object], depsgraph: Optional[bpy.types.Depsgraph]):
    """World AABB of the evaluated object's local bounding box (an empty: its display cube)."""
    if obj is None:
        raise SceneError("Volume bounds are set to Object, but no bounds object is chosen")
    evaluated = _evaluated(obj, depsgraph)
    if evaluated.type == "EMPTY":
        size = evaluated.empty_display_size
        corners = np.array([(x, y, z) for x in (-size, size) for y in (-size, size) for z in (-size, size)])
    else:
        corners = np.array([tuple(corner) for corner in evaluated.bound_box], dtype=np.float64)
    matrix = np.array(evaluated.matrix_world, dtype=np.float64)
    world = corners @ matrix[:3, :3].T + matrix[:3, 3]
    return tuple(float(v) for v in world.min(axis=0)), tuple(float(v) for v in world.max(axis=0))


def evaluated_depsgraph(scene) -> bpy.types.Depsgraph:
    """The scene's evaluated depsgraph at its current frame: the context's for the context's
    scene (what the viewport shows, un-keyed edits included), else its first view layer's,
    brought up to date."""
    context = bpy.context
    if context.scene == scene and context.view_layer is not None:
        return context.evaluated_depsgraph_get()
    depsgraph = scene.view_layers[0].depsgraph
    depsgraph.update()
    return depsgraph


def _evaluated(obj: bpy.types.Object, depsgraph: Optional[bpy.types.Depsgraph]) -> bpy.types.Object:
    """The object as the extraction's depsgraph evaluated it; the context's depsgraph when the
    extraction carries none or its depsgraph has been freed (a render's, after the render)."""
    if depsgraph is not None:
        try:
            return obj.evaluated_get(depsgraph)
        except ReferenceError:
            pass
    return obj.evaluated_get(bpy.context.evaluated_depsgraph_get())


# --- warnings ---------------------------------------------------------------------------------


class _Warnings:
    """Problems collected by kind, so the artist reads one line per kind with the names in it."""

    NAMES_SHOWN = 5

    def __init__(self) -> None:
        self._names: dict[tuple[str, str], dict[str, None]] = {}  # dict: ordered, without repeats

    def add(self, kind: tuple[str, str], name: str) -> None:
        self._names.setdefault(kind, {})[name] = None

    def has(self, kind: tuple[str, str]) -> bool:
        return kind in self._names

    def lines(self) -> list[str]:
        lines = []
        for (one, several), names in self._names.items():
            quoted = [f"'{name}'" for name in names]
            shown = ", ".join(quoted[: self.NAMES_SHOWN])
            if len(quoted) > self.NAMES_SHOWN:
                shown += f" and {len(quoted) - self.NAMES_SHOWN} more"
            lines.append((one if len(names) == 1 else several).format(count=len(names), names=shown))
        return lines
