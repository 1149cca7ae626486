"""addon.blender.extract: the evaluated depsgraph -> triangles, albedo and suns for the engine."""

from __future__ import annotations

import math
import time

import bpy
import numpy as np
import pytest
from mathutils import Euler, Matrix, Vector

from addon.blender.extract import extract, volume_bounds
from addon.engine import SceneError
from blender_testing import new_material


def extract_scene():
    return extract(bpy.context.evaluated_depsgraph_get())


def assert_bounds(extraction, lower, upper):
    np.testing.assert_allclose(extraction.bounds[0], lower, atol=1e-6)
    np.testing.assert_allclose(extraction.bounds[1], upper, atol=1e-6)


def hidden_collection(name: str) -> bpy.types.Collection:
    """A collection in the scene but excluded from the view layer: its objects are only seen
    through instances."""
    collection = bpy.data.collections.new(name)
    bpy.context.scene.collection.children.link(collection)
    bpy.context.view_layer.layer_collection.children[name].exclude = True
    return collection


def collection_instance(name, collection, matrix) -> bpy.types.Object:
    empty = bpy.data.objects.new(name, None)
    empty.instance_type = "COLLECTION"
    empty.instance_collection = collection
    empty.matrix_world = matrix
    bpy.context.scene.collection.objects.link(empty)
    return empty


def instance_on_points(host: bpy.types.Object, source: bpy.types.Object) -> None:
    """Give `host` a geometry-nodes modifier that puts an instance of `source` on each of its points."""
    tree = bpy.data.node_groups.new("Scatter", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_input, group_output = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    scatter, object_info = tree.nodes.new("GeometryNodeInstanceOnPoints"), tree.nodes.new("GeometryNodeObjectInfo")
    object_info.inputs["Object"].default_value = source
    object_info.inputs["As Instance"].default_value = True
    tree.links.new(group_input.outputs["Geometry"], scatter.inputs["Points"])
    tree.links.new(object_info.outputs["Geometry"], scatter.inputs["Instance"])
    tree.links.new(scatter.outputs["Instances"], group_output.inputs["Geometry"])
    host.modifiers.new("Scatter", "NODES").node_group = tree


def material_with_shader(name, shader_type, colour_input=None, colour=None) -> bpy.types.Material:
    """A material whose Surface is a fresh node of `shader_type` (the default Principled removed)."""
    material = new_material(name)
    nodes = material.node_tree.nodes
    nodes.remove(nodes["Principled BSDF"])
    shader = nodes.new(shader_type)
    if colour_input is not None:
        shader.inputs[colour_input].default_value = (*colour, 1.0)
    material.node_tree.links.new(shader.outputs[0], nodes["Material Output"].inputs["Surface"])
    return material


def link_to_base_colour(material: bpy.types.Material, node_type: str) -> bpy.types.Node:
    nodes = material.node_tree.nodes
    source = nodes.new(node_type)
    material.node_tree.links.new(source.outputs[0], nodes["Principled BSDF"].inputs["Base Color"])
    return source


def srgb_to_linear(value):
    value = np.asarray(value, dtype=np.float64)
    return np.where(value <= 0.04045, value / 12.92, ((value + 0.055) / 1.055) ** 2.4)


# --- geometry -----------------------------------------------------------------------------------


def test_exact_triangles_and_bounds_in_world_space(build):
    build.sun()
    quad = build.mesh_object("Quad", [(0, 0, 0), (1, 0, 0), (1, 2, 0), (0, 2, 0)], [(0, 1, 2, 3)])
    quad.matrix_world = Matrix.Translation((3, 0, 1)) @ Matrix.Rotation(math.pi / 2, 4, "Z") @ Matrix.Scale(2, 4)
    build.box_object("Box", size=2.0, location=(0, 0, -1))

    extraction = extract_scene()

    assert extraction.triangle_count == 2 + 12 == len(extraction.scene.triangles)
    assert extraction.object_names == ["Box", "Quad"]
    # Quad: x' = 3 - 2y, y' = 2x, z' = 1, so x -1..3, y 0..2; the box spans -1..1, -1..1, -2..0.
    assert_bounds(extraction, (-1, -1, -2), (3, 2, 1))
    expected_corners = {tuple(np.round(quad.matrix_world @ Vector(v.co), 5)) for v in quad.data.vertices}
    quad_triangles = extraction.scene.triangles[np.isclose(extraction.scene.triangles[:, :, 2], 1).all(axis=1)]
    assert len(quad_triangles) == 2
    assert {tuple(np.round(p, 5)) for p in quad_triangles.reshape(-1, 3)} == expected_corners
    assert extraction.scene.triangles.dtype == np.float32 and extraction.scene.albedo.dtype == np.float32
    assert extraction.bounds[0].dtype == np.float64


def test_modifiers_are_applied(build):
    build.sun()
    arrayed = build.box_object("Arrayed", size=2.0)
    array = arrayed.modifiers.new("Array", "ARRAY")
    array.count = 3  # relative offset 1: cubes at x = 0, 2, 4
    smoothed = build.box_object("Smoothed", size=2.0, location=(0, 10, 0))
    subdivision = smoothed.modifiers.new("Subdivision", "SUBSURF")
    subdivision.levels = subdivision.render_levels = 2

    depsgraph = bpy.context.evaluated_depsgraph_get()
    extraction = extract(depsgraph)

    evaluated_triangles = sum(len(o.evaluated_get(depsgraph).data.loop_triangles) for o in (arrayed, smoothed))
    assert evaluated_triangles == 3 * 12 + 6 * 16 * 2
    assert extraction.triangle_count == evaluated_triangles
    arrayed_x = extraction.scene.triangles[..., 0][extraction.scene.triangles[..., 1].max(axis=1) < 5]
    assert (arrayed_x.min(), arrayed_x.max()) == pytest.approx((-1.0, 5.0))


def test_collection_instances_appear_at_the_instance_transform(build):
    build.sun()
    props = hidden_collection("Props")
    build.box_object("PropBox", size=2.0, collection=props)
    placement = Matrix.Translation((10, 0, 0)) @ Matrix.Rotation(math.pi / 4, 4, "Z") @ Matrix.Scale(0.5, 4)
    collection_instance("PropA", props, placement)
    collection_instance("PropB", props, Matrix.Translation((0, 0, 20)))

    extraction = extract_scene()

    assert extraction.triangle_count == 24
    assert extraction.object_names == ["PropBox"]
    half_diagonal = math.sqrt(2) / 2  # a unit cube turned 45 degrees
    assert_bounds(extraction, (-1, -1, -0.5), (10 + half_diagonal, 1, 21))
    placed_a = extraction.scene.triangles[extraction.scene.triangles[..., 0].min(axis=1) > 5]
    np.testing.assert_allclose(placed_a.reshape(-1, 3).min(axis=0), (10 - half_diagonal, -half_diagonal, -0.5), atol=1e-6)


def test_geometry_nodes_instances_of_a_render_hidden_source(build):
    """Scatter set-up: the source object is hidden for render (so it is not baked where it stands)
    but its instances are, as F12 renders them."""
    build.sun()
    source = build.box_object("Source", size=2.0, location=(0, 0, 100))
    source.hide_render = True
    points = [(0, 0, 0), (5, 0, 0), (0, 5, 3)]
    host = build.mesh_object("Host", points, [])
    instance_on_points(host, source)

    extraction = extract_scene()

    assert extraction.triangle_count == 3 * 12
    assert extraction.object_names == ["Source"]  # the host's points give no triangles
    assert_bounds(extraction, (-1, -1, -1), (6, 6, 4))


def test_hidden_and_excluded_objects_are_absent(build):
    """Rule: what the viewport depsgraph yields (it already drops objects hidden in the view layer,
    disabled in viewports, or in excluded collections), minus objects disabled for render and
    objects marked lpv_exclude; an instanced collection's members keep their own render toggle."""
    build.sun()
    build.box_object("Visible")
    build.box_object("RenderDisabled", location=(10, 0, 0)).hide_render = True
    build.box_object("ViewportDisabled", location=(20, 0, 0)).hide_viewport = True
    build.box_object("HiddenInViewLayer", location=(30, 0, 0)).hide_set(True)
    build.box_object("Excluded", location=(40, 0, 0)).lpv_exclude = True
    build.box_object("InExcludedCollection", location=(50, 0, 0), collection=hidden_collection("Off"))
    members = hidden_collection("Members")
    build.box_object("Member", location=(0, 0, 10), collection=members)
    build.box_object("RenderDisabledMember", location=(0, 0, 20), collection=members).hide_render = True
    collection_instance("MemberInstance", members, Matrix())
    collection_instance("ExcludedInstance", members, Matrix.Translation((0, 50, 0))).lpv_exclude = True

    depsgraph = bpy.context.evaluated_depsgraph_get()
    yielded = {instance.object.original.name for instance in depsgraph.object_instances}
    assert "HiddenInViewLayer" not in yielded and "ViewportDisabled" not in yielded
    assert "RenderDisabled" in yielded  # the viewport depsgraph keeps these: extract() drops them

    extraction = extract(depsgraph)

    assert extraction.object_names == ["Member", "Visible"]
    assert extraction.triangle_count == 24
    assert_bounds(extraction, (-1, -1, -1), (1, 1, 11))


# --- albedo -------------------------------------------------------------------------------------


def albedo_of_single_object(build, material=None):
    """Extract a scene of one box with `material` (or none); returns the (12, 3) albedo."""
    build.sun()
    box = build.box_object("Box")
    if material is not None:
        build.assign(box, material)
    extraction = extract_scene()
    return extraction.scene.albedo, extraction.warnings


def test_albedo_from_principled_base_colour(build):
    albedo, warnings = albedo_of_single_object(build, build.principled_material("Red", (0.7, 0.2, 0.1)))
    np.testing.assert_allclose(albedo, np.tile((0.7, 0.2, 0.1), (12, 1)), atol=1e-6)
    assert warnings == []


def test_albedo_from_diffuse_bsdf(build):
    material = material_with_shader("Matte", "ShaderNodeBsdfDiffuse", "Color", (0.1, 0.5, 0.3))
    albedo, warnings = albedo_of_single_object(build, material)
    np.testing.assert_allclose(albedo, np.tile((0.1, 0.5, 0.3), (12, 1)), atol=1e-6)
    assert warnings == []


@pytest.mark.parametrize("float_buffer", [False, True], ids=["byte-srgb", "float-linear"])
def test_albedo_from_image_texture_is_the_mean_linear_pixel(build, float_buffer):
    image = bpy.data.images.new("Checker", 2, 2, float_buffer=float_buffer)
    pixels = np.array([[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 1.0],
                       [0.0, 0.0, 1.0, 1.0], [0.2, 0.6, 0.4, 1.0]], dtype=np.float32)
    image.pixels.foreach_set(pixels.reshape(-1))
    material = build.principled_material("Textured", (0.9, 0.9, 0.9))
    link_to_base_colour(material, "ShaderNodeTexImage").image = image

    albedo, warnings = albedo_of_single_object(build, material)

    if float_buffer:
        assert image.colorspace_settings.name != "sRGB"
        expected = pixels[:, :3].mean(axis=0)
    else:  # byte images hold 8-bit sRGB-encoded values
        assert image.colorspace_settings.name == "sRGB"
        expected = srgb_to_linear(np.round(pixels[:, :3] * 255) / 255).mean(axis=0)
    np.testing.assert_allclose(albedo[0], expected, atol=1e-6)
    assert warnings == []


def test_colour_linked_to_another_node_uses_the_unlinked_colour_with_a_warning(build):
    material = build.principled_material("Noisy", (0.3, 0.3, 0.3))
    link_to_base_colour(material, "ShaderNodeTexNoise")
    albedo, warnings = albedo_of_single_object(build, material)
    np.testing.assert_allclose(albedo[0], (0.3, 0.3, 0.3), atol=1e-6)
    assert len(warnings) == 1 and "Image Texture" in warnings[0] and "'Noisy'" in warnings[0]


def test_unsupported_surface_falls_back_to_the_viewport_colour(build):
    material = material_with_shader("Glow", "ShaderNodeEmission")
    material.diffuse_color = (0.25, 0.5, 0.75, 1.0)
    albedo, warnings = albedo_of_single_object(build, material)
    np.testing.assert_allclose(albedo[0], (0.25, 0.5, 0.75), atol=1e-6)
    assert len(warnings) == 1 and "viewport colour" in warnings[0] and "'Glow'" in warnings[0]


def test_no_material_is_grey_with_a_warning(build):
    albedo, warnings = albedo_of_single_object(build)
    np.testing.assert_allclose(albedo, np.full((12, 3), 0.8), atol=1e-6)
    assert warnings == ["1 object has no material: grey 0.8 used ('Box')"]


def test_albedo_above_one_is_clamped_with_a_warning(build):
    albedo, warnings = albedo_of_single_object(build, build.principled_material("Hot", (2.0, 0.5, 1.5)))
    np.testing.assert_allclose(albedo[0], (1.0, 0.5, 1.0), atol=1e-6)
    assert len(warnings) == 1 and "clamped" in warnings[0] and "'Hot'" in warnings[0]


def test_albedo_follows_each_triangles_material_slot(build):
    build.sun()
    two_faces = build.mesh_object("TwoFaces", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)],
                                  [(0, 1, 2, 3), (1, 4, 5, 2)])
    build.assign(two_faces, build.principled_material("Left", (1.0, 0.0, 0.0)),
                 build.principled_material("Right", (0.0, 0.0, 1.0)))
    two_faces.data.polygons[1].material_index = 1

    extraction = extract_scene()

    right_half = extraction.scene.triangles[..., 0].mean(axis=1) > 1
    np.testing.assert_allclose(extraction.scene.albedo[~right_half], np.tile((1, 0, 0), (2, 1)))
    np.testing.assert_allclose(extraction.scene.albedo[right_half], np.tile((0, 0, 1), (2, 1)))


def test_warnings_name_every_object_once(build):
    build.sun()
    for index in range(3):
        build.box_object(f"Bare{index}", location=(index * 3, 0, 0))
    props = hidden_collection("Props")
    build.box_object("BareProp", collection=props)
    for index in range(2):
        collection_instance(f"Prop{index}", props, Matrix.Translation((0, 10 * (index + 1), 0)))

    warnings = extract_scene().warnings

    assert warnings == ["4 objects have no material: grey 0.8 used ('Bare0', 'Bare1', 'Bare2', 'BareProp')"]


# --- suns ---------------------------------------------------------------------------------------


def test_sun_direction_and_irradiance(build):
    rotation = (30.0, -20.0, 60.0)
    build.sun("Key", energy=3.0, color=(1.0, 0.5, 0.25), rotation=rotation)
    build.sun("Off", energy=10.0).hide_render = True
    build.box_object("Floor")

    extraction = extract_scene()

    assert extraction.sun_names == ["Key"]
    (sun,) = extraction.scene.suns
    local_down = Euler([math.radians(a) for a in rotation], "XYZ").to_matrix() @ Vector((0, 0, -1))
    np.testing.assert_allclose(sun.direction, tuple(local_down), atol=1e-6)
    np.testing.assert_allclose(sun.irradiance, (3.0, 1.5, 0.75), atol=1e-6)


def test_unrotated_sun_shines_straight_down(build):
    build.sun(energy=1.0)
    build.box_object("Floor")
    np.testing.assert_allclose(extract_scene().scene.suns[0].direction, (0, 0, -1), atol=1e-7)


# --- errors -------------------------------------------------------------------------------------


def test_no_sun_is_an_error(build):
    build.box_object("Floor")
    with pytest.raises(SceneError, match="The scene has no sun lamp: add a Sun light to bake bounce light"):
        extract_scene()


def test_suns_of_strength_zero_are_an_error(build):
    build.sun(energy=0.0)
    build.box_object("Floor")
    with pytest.raises(SceneError, match="strength 0"):
        extract_scene()


def test_non_finite_vertex_names_its_object(build):
    build.sun()
    build.box_object("Fine")
    build.mesh_object("Broken", [(0, 0, 0), (1, 0, 0), (0, math.nan, 0)], [(0, 1, 2)])
    with pytest.raises(SceneError, match="Object 'Broken' has non-finite vertex positions"):
        extract_scene()


def test_nothing_visible_is_an_error(build):
    build.sun()
    build.box_object("Hidden").hide_render = True
    build.box_object("Excluded").lpv_exclude = True
    with pytest.raises(SceneError, match="Nothing to bake: no visible mesh objects"):
        extract_scene()


# --- volume bounds ------------------------------------------------------------------------------


@pytest.fixture
def scene_with_box(build):
    build.sun()
    build.box_object("Box", size=2.0)
    return bpy.context.scene.lpv, extract_scene()


def test_scene_bounds_mode_leaves_the_box_to_the_engine(scene_with_box):
    lpv, extraction = scene_with_box
    lpv.bounds_mode = "SCENE"
    assert volume_bounds(lpv, extraction) is None


def test_manual_bounds(scene_with_box):
    lpv, extraction = scene_with_box
    lpv.bounds_mode = "MANUAL"
    lpv.bounds_min, lpv.bounds_max = (-2, -3, -4), (2, 3, 4)
    assert volume_bounds(lpv, extraction) == ((-2, -3, -4), (2, 3, 4))
    lpv.bounds_max = (2, -3.5, 4)
    with pytest.raises(SceneError, match="Max is below Min along Y"):
        volume_bounds(lpv, extraction)


def test_object_bounds_use_the_evaluated_bounding_box_in_world_space(scene_with_box, build):
    lpv, extraction = scene_with_box
    lpv.bounds_mode = "OBJECT"
    with pytest.raises(SceneError, match="no bounds object"):
        volume_bounds(lpv, extraction)
    marker = build.box_object("VolumeMarker", size=2.0)
    marker.modifiers.new("Array", "ARRAY").count = 2  # evaluated box: x -1..3, the mesh's only -1..1
    marker.matrix_world = Matrix.Translation((1, 0, 0)) @ Matrix.Rotation(math.pi / 2, 4, "Z")
    lpv.bounds_object = marker
    lower, upper = volume_bounds(lpv, extract_scene())
    # Rotating by 90 degrees about Z sends local x -1..3 to world y -1..3, local y -1..1 to x 0..2.
    np.testing.assert_allclose(lower, (0, -1, -1), atol=1e-6)
    np.testing.assert_allclose(upper, (2, 3, 1), atol=1e-6)


def test_object_bounds_of_an_empty_are_its_display_cube(scene_with_box):
    lpv, extraction = scene_with_box
    empty = bpy.data.objects.new("VolumeEmpty", None)
    empty.empty_display_type = "CUBE"
    empty.empty_display_size = 1.5
    empty.scale = (2, 1, 1)
    bpy.context.scene.collection.objects.link(empty)
    lpv.bounds_mode, lpv.bounds_object = "OBJECT", empty
    lower, upper = volume_bounds(lpv, extract_scene())
    np.testing.assert_allclose(lower, (-3, -1.5, -1.5), atol=1e-6)
    np.testing.assert_allclose(upper, (3, 1.5, 1.5), atol=1e-6)


def test_bounds_that_miss_every_object_are_an_error(scene_with_box):
    lpv, extraction = scene_with_box
    lpv.bounds_mode = "MANUAL"
    lpv.bounds_min, lpv.bounds_max = (5, 5, 5), (6, 6, 6)
    with pytest.raises(SceneError, match="contain none of the baked objects"):
        volume_bounds(lpv, extraction)


# --- speed (printed, never asserted: machines differ) -------------------------------------------


def test_print_extraction_time_for_a_million_triangles(build):
    build.sun()
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=708, y_subdivisions=708, size=10.0)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    start = time.perf_counter()
    extraction = extract(depsgraph)
    seconds = time.perf_counter() - start
    print(f"\nextract: {extraction.triangle_count:,} triangles in {seconds:.3f} s")
    assert extraction.triangle_count > 1_000_000


def test_print_extraction_time_for_ten_thousand_instances(build):
    build.sun()
    source = build.box_object("Pebble", size=0.1)
    source.hide_render = True
    grid = np.stack(np.meshgrid(np.arange(100.0), np.arange(100.0), [0.0]), axis=-1).reshape(-1, 3)
    instance_on_points(build.mesh_object("Field", grid, []), source)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    start = time.perf_counter()
    extraction = extract(depsgraph)
    seconds = time.perf_counter() - start
    print(f"\nextract: {len(grid):,} instances, {extraction.triangle_count:,} triangles in {seconds:.3f} s")
    assert extraction.triangle_count == 12 * len(grid)
