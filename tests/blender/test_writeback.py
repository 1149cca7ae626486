"""Write-back into Blender: EXR atlases, the "LPV Indirect" node group, material insertion, the
Volume object, clear() and the all-or-nothing behaviour. The key test renders the node group in
Cycles and EEVEE and compares it with LightVolume.irradiance at the same points."""

from __future__ import annotations

import json
import math
import os

import bpy
import numpy as np
import pytest
from mathutils import Vector  # ships with bpy

from addon.blender import properties, writeback
from addon.engine import LightVolume, sh
from addon.engine.grid import Grid
from blender_testing import render_to_array, snapshot

# nx != ny != nz, several z slices, an origin off the integers.
GRID = Grid(origin=(-1.0, -0.8, -0.2), cell_size=0.25, dims=(10, 7, 5))
RENDER_TOLERANCE = 0.02


@pytest.fixture
def scene(tmp_path):
    """An empty factory scene with scene.lpv registered and its output folder in tmp_path."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    properties.register()
    current = bpy.context.scene
    current.lpv.output_dir = str(tmp_path / "lpv") + os.sep
    yield current
    properties.unregister()


def smooth_volume(grid: Grid = GRID, seed: int = 0, scale: float = 1.0) -> LightVolume:
    """A smooth, non-trivial light volume: per colour a positive band 0 with low-frequency
    variation and a band-1 vector up to 0.4 of it (so irradiance is positive everywhere), given
    as radiance and converted back to the intensity SH the engine stores."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in grid.shape_zyx), indexing="ij")
    radiance = np.zeros((3, 4) + grid.shape_zyx)

    def wave():
        k = rng.uniform(0.15, 0.6, 3)
        return np.sin(k[0] * x + k[1] * y + k[2] * z + rng.uniform(0, 2 * np.pi))

    for colour in range(3):
        radiance[colour, 0] = scale * (1.0 + 0.4 * wave())
        for k in range(1, 4):
            radiance[colour, k] = 0.23 * radiance[colour, 0] * wave()
    intensity = radiance * grid.cell_size**2 / sh.MEAN_INVERSE_PROJECTED_AREA
    return LightVolume(grid, intensity.astype(np.float32))


def quad_object(name: str, corners, material=None):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, c)) for c in corners], [], [(0, 1, 2, 3)])
    if material is not None:
        mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def principled_material(name: str, base_color=(0.2, 0.5, 0.7, 1.0)):
    material = bpy.data.materials.new(name)
    material.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = base_color
    return material


def insertion_scene():
    """Objects with a shared plain material, a material with linked albedo and normal, a Diffuse
    BSDF behind a Mix Shader, and an emission-only material (left alone)."""
    plain = principled_material("Plain")
    textured = principled_material("Textured")
    tree = textured.node_tree
    checker = tree.nodes.new("ShaderNodeTexChecker")
    bump = tree.nodes.new("ShaderNodeBump")
    bsdf = tree.nodes["Principled BSDF"]
    tree.links.new(checker.outputs["Color"], bsdf.inputs["Base Color"])
    tree.links.new(checker.outputs["Fac"], bump.inputs["Height"])
    tree.links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
    mixed = bpy.data.materials.new("Mixed")
    tree = mixed.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (0.9, 0.1, 0.3, 1.0)
    mix = tree.nodes.new("ShaderNodeMixShader")
    tree.links.new(diffuse.outputs[0], mix.inputs[1])
    tree.links.new(tree.nodes.new("ShaderNodeBsdfGlossy").outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    glow = bpy.data.materials.new("Glow")
    tree = glow.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    tree.links.new(tree.nodes.new("ShaderNodeEmission").outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    square = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    names = []
    for name, material in (("A", plain), ("B", plain), ("C", textured), ("D", mixed), ("E", glow)):
        names.append(quad_object(name, square, material).name)
    return names


# --- files -----------------------------------------------------------------------------------


def test_atlas_round_trip_and_gutters():
    volume = smooth_volume()
    layout = writeback.AtlasLayout.for_grid(volume.grid)
    radiance = writeback.radiance_sh(volume)
    atlases = writeback.atlas_from_volume(radiance, layout)
    assert atlases[0].shape == (layout.height, layout.width, 4)
    np.testing.assert_array_equal(writeback.volume_from_atlas(atlases, layout), radiance)
    # Every gutter texel repeats its tile's nearest edge texel.
    for z in range(layout.nz):
        x0, y0 = layout.tile_corner(z)
        tile = atlases[1][y0 : y0 + layout.tile_height, x0 : x0 + layout.tile_width]
        np.testing.assert_array_equal(tile[0, 1:-1], tile[1, 1:-1])
        np.testing.assert_array_equal(tile[-1, 1:-1], tile[-2, 1:-1])
        np.testing.assert_array_equal(tile[:, 0], tile[:, 1])
        np.testing.assert_array_equal(tile[:, -1], tile[:, -2])


def test_exr_files_load_as_rgba_float_images(scene):
    volume = smooth_volume()
    report = writeback.write_back(scene, volume, 7, [])
    layout = writeback.AtlasLayout.for_grid(volume.grid)
    assert [os.path.basename(p) for p in report["files"]["exr"]] == ["lpv_r_0007.exr", "lpv_g_0007.exr", "lpv_b_0007.exr"]
    assert not [name for name in os.listdir(report["output_dir"]) if name.endswith((".tmp", ".old"))]

    atlases = []
    for colour, path in zip(writeback.COLOURS, report["files"]["exr"]):
        image = bpy.data.images[writeback.IMAGE_NAMES[colour]]
        assert image.source == "SEQUENCE"
        assert image.colorspace_settings.name == "Non-Color"
        assert image.alpha_mode == "CHANNEL_PACKED"
        assert bpy.path.abspath(image.filepath) == path
        # The same file loaded as a still, the way Blender decodes it: plain RGBA float.
        still = bpy.data.images.load(path, check_existing=False)
        still.colorspace_settings.name = "Non-Color"
        assert still.type == "IMAGE" and still.is_float and still.channels == 4
        assert tuple(still.size) == (layout.width, layout.height)
        pixels = np.empty(layout.width * layout.height * 4, dtype=np.float32)
        still.pixels.foreach_get(pixels)
        atlases.append(pixels.reshape(layout.height, layout.width, 4))
        bpy.data.images.remove(still)
    np.testing.assert_allclose(writeback.volume_from_atlas(atlases, layout), writeback.radiance_sh(volume), rtol=1e-6, atol=1e-7)

    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    textures = [n for n in group.nodes if n.bl_idname == "ShaderNodeTexImage"]
    assert len(textures) == 24
    for node in textures:
        assert node.interpolation == "Closest" and node.extension == "EXTEND"
        assert node.image_user.use_auto_refresh
    assert list(group["lpv_dims"]) == list(volume.grid.dims)
    assert group["lpv_cell_size"] == volume.grid.cell_size


def _evaluated_file_frame(scene, frame: int) -> int:
    scene.frame_set(frame)
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME].evaluated_get(bpy.context.evaluated_depsgraph_get())
    return group.nodes[writeback.NODE_PREFIX + "Lower R 00"].image_user.frame_current


def test_image_sequence_follows_frames(scene):
    # The depsgraph evaluates (and sets the file frame of) node groups that a visible object uses.
    names = [quad_object("Floor", [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], principled_material("Floor")).name]
    writeback.write_back(scene, smooth_volume(), 3, names)
    assert [_evaluated_file_frame(scene, f) for f in (1, 3, 8)] == [3, 3, 3]  # one bake serves all
    writeback.write_back(scene, smooth_volume(seed=1), 4, names)
    writeback.write_back(scene, smooth_volume(seed=2), 5, names)
    assert [_evaluated_file_frame(scene, f) for f in (3, 4, 5, 9)] == [3, 4, 5, 5]
    assert list(bpy.data.node_groups[writeback.NODE_GROUP_NAME]["lpv_frames"]) == [3, 4, 5]


# --- the node group against the engine ----------------------------------------------------------

# Planes seen from above, each over its own x strip: (x range, y range, a point, normal). The
# first leaves the grid in x and y and the third lies above it (clamp to edge); the second is
# tilted across three z slices.
PLANES = (
    ((-1.25, -0.35), (-1.05, 1.05), (-0.8, 0.0, 0.35), (0.0, 0.0, 1.0)),
    ((-0.25, 0.65), (-1.05, 1.05), (0.2, 0.0, 0.55), (0.55, -0.3, 0.78)),
    ((0.75, 1.65), (-1.05, 1.05), (1.2, 0.0, 1.2), (0.0, 0.0, 1.0)),
)
CAMERA_CENTRE = (0.2, 0.0)
CAMERA_WIDTH = 3.0
RESOLUTION = 40


def _plane_height(plane, x, y):
    _, _, point, normal = plane
    n = np.asarray(normal) / np.linalg.norm(normal)
    return point[2] - (n[0] * (x - point[0]) + n[1] * (y - point[1])) / n[2]


def build_render_scene(scene, material_for_plane):
    for index, plane in enumerate(PLANES):
        (x0, x1), (y0, y1) = plane[0], plane[1]
        corners = [(x, y, _plane_height(plane, x, y)) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
        plane_object = quad_object(f"Plane {index}", corners, material_for_plane(index))
        # Only camera rays see the planes: Cycles samples emission as light even without
        # bounces, and one plane would light another through its BSDF.
        for ray in ("diffuse", "glossy", "transmission", "volume_scatter", "shadow"):
            setattr(plane_object, f"visible_{ray}", False)
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    camera.data.type = "ORTHO"
    camera.data.ortho_scale = CAMERA_WIDTH
    camera.data.clip_end = 100.0
    camera.location = (CAMERA_CENTRE[0], CAMERA_CENTRE[1], 10.0)  # looking down -z, +y up
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.world = None  # black background, no world light
    render = scene.render
    render.resolution_x = render.resolution_y = RESOLUTION
    render.resolution_percentage = 100
    render.film_transparent = False
    render.image_settings.file_format = "OPEN_EXR"
    render.image_settings.color_depth = "32"
    render.image_settings.color_mode = "RGBA"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def shading_points():
    """World positions and normals of the pixel centres well inside each plane, their (row from
    the top, column) indices and the index of the plane each lies on."""
    pixel = CAMERA_WIDTH / RESOLUTION
    centres = (np.arange(RESOLUTION) + 0.5 - RESOLUTION / 2) * pixel
    xs, ys = CAMERA_CENTRE[0] + centres, CAMERA_CENTRE[1] - centres  # columns left to right, rows top down
    points, normals, pixels, planes = [], [], [], []
    margin = 1.5 * pixel
    for index, plane in enumerate(PLANES):
        (x0, x1), (y0, y1) = plane[0], plane[1]
        normal = np.asarray(plane[3]) / np.linalg.norm(plane[3])
        for row, y in enumerate(ys):
            for column, x in enumerate(xs):
                if x0 + margin < x < x1 - margin and y0 + margin < y < y1 - margin:
                    points.append((x, y, _plane_height(plane, x, y)))
                    normals.append(normal)
                    pixels.append((row, column))
                    planes.append(index)
    return np.array(points), np.array(normals), np.array(pixels), np.array(planes)


def _emission_material(name: str, group):
    """A surface that is only Emission(Irradiance): its radiance in the render is E."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    group_node = tree.nodes.new("ShaderNodeGroup")
    group_node.node_tree = group
    emission = tree.nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    tree.links.new(group_node.outputs["Irradiance"], emission.inputs["Color"])
    tree.links.new(emission.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    return material


def _max_relative_error(rendered: np.ndarray, expected: np.ndarray) -> float:
    return float(np.max(np.abs(rendered - expected) / np.maximum(expected, 1e-6)))


@pytest.mark.parametrize("engine", ["CYCLES", "BLENDER_EEVEE"])
def test_node_group_irradiance_matches_engine(scene, tmp_path, engine):
    volume = smooth_volume(scale=0.8)
    scene.lpv.intensity = 1.25
    writeback.write_back(scene, volume, 1, [])
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    material = _emission_material("Irradiance Only", group)
    build_render_scene(scene, lambda index: material)
    rendered, seconds = render_to_array(scene, engine, str(tmp_path / f"render_{engine}.exr"))
    points, normals, pixels, _ = shading_points()
    expected = 1.25 * volume.irradiance(points, normals).astype(np.float64)
    error = _max_relative_error(rendered[pixels[:, 0], pixels[:, 1]], expected)
    print(f"\n{engine}: {len(points)} points, max relative error {error:.2e}, render {seconds:.2f} s")
    assert error < RENDER_TOLERANCE
    # Outside the planes the camera sees the black background.
    assert np.all(rendered[:, 0] == 0.0)


def test_a_rebake_on_the_same_grid_keeps_the_node_group_and_shows_the_new_light(scene, tmp_path):
    """The node group depends on the grid, the layout, the frames and the intensity only: a re-bake
    of the frame swaps its images and keeps the group (no rebuild), and renders the new light."""
    first = writeback.write_back(scene, smooth_volume(seed=0), 1, [])
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    assert first["node_group_reused"] is False
    second_volume = smooth_volume(seed=3, scale=0.5)
    second = writeback.write_back(scene, second_volume, 1, [])
    assert second["node_group_reused"] is True
    assert bpy.data.node_groups[writeback.NODE_GROUP_NAME].as_pointer() == group.as_pointer()
    assert len([g for g in bpy.data.node_groups if writeback._is_ours(g)]) == 1
    material = _emission_material("Irradiance Only", group)
    build_render_scene(scene, lambda index: material)
    rendered, _ = render_to_array(scene, "CYCLES", str(tmp_path / "render.exr"))
    points, normals, pixels, _ = shading_points()
    expected = second_volume.irradiance(points, normals).astype(np.float64)
    assert _max_relative_error(rendered[pixels[:, 0], pixels[:, 1]], expected) < RENDER_TOLERANCE
    # Built not to reuse: another intensity, or another frame in the sequence, rebuilds the group.
    scene.lpv.intensity = 2.0
    assert writeback.write_back(scene, second_volume, 1, [])["node_group_reused"] is False
    assert writeback.write_back(scene, second_volume, 2, [])["node_group_reused"] is False


def test_write_volume_false_keeps_the_vdb_and_volume_object(scene):
    first = writeback.write_back(scene, smooth_volume(seed=0), 1, [])
    data = bpy.data.objects[writeback.VOLUME_OBJECT_NAME].data
    exr_before = writeback.read_exr(first["files"]["exr"][0])
    vdbs = sorted(os.listdir(first["output_dir"]))
    quick = writeback.write_back(scene, smooth_volume(seed=5, scale=0.3), 1, [], write_volume=False)
    assert quick["volume_written"] is False and quick["files"]["vdb"] is None
    assert sorted(os.listdir(first["output_dir"])) == vdbs  # no file added, none renamed
    assert bpy.data.objects[writeback.VOLUME_OBJECT_NAME].data.as_pointer() == data.as_pointer()
    assert quick["files"]["exr"][0] == first["files"]["exr"][0]  # the images show the new light
    assert not np.allclose(writeback.read_exr(quick["files"]["exr"][0]), exr_before)
    assert writeback.write_back(scene, smooth_volume(seed=5), 1, [])["volume_written"] is True


def test_inserted_material_adds_albedo_irradiance_over_pi(scene, tmp_path):
    """The real path: Principled materials get albedo * E / pi added as emission (Cycles). The
    BSDF itself adds nothing: no lights, black world, no bounces, planes invisible to each other."""
    volume = smooth_volume(seed=3)
    white = principled_material("White", (1.0, 1.0, 1.0, 1.0))
    tinted = principled_material("Tinted")
    tree = tinted.node_tree
    rgb = tree.nodes.new("ShaderNodeRGB")
    rgb.outputs[0].default_value = (0.5, 0.25, 1.0, 1.0)
    tree.links.new(rgb.outputs[0], tree.nodes["Principled BSDF"].inputs["Base Color"])
    build_render_scene(scene, lambda index: tinted if index == 1 else white)
    report = writeback.write_back(scene, volume, 1, [f"Plane {i}" for i in range(len(PLANES))])
    assert sorted(report["materials"]) == ["Tinted", "White"]
    rendered, _ = render_to_array(scene, "CYCLES", str(tmp_path / "inserted.exr"))
    points, normals, pixels, planes = shading_points()
    albedo = np.where(planes[:, None] == 1, (0.5, 0.25, 1.0), 1.0)
    expected = albedo * volume.irradiance(points, normals) / math.pi
    error = _max_relative_error(rendered[pixels[:, 0], pixels[:, 1]], expected)
    print(f"\ninserted materials (Cycles): max relative error {error:.2e}")
    assert error < RENDER_TOLERANCE


# --- insertion, clear, transactions ----------------------------------------------------------


def _inserted_nodes(material) -> list[str]:
    return sorted(n.name for n in material.node_tree.nodes if n.get(writeback.MARKER))


def test_insertion_and_clear_restore_everything(scene):
    names = insertion_scene()
    before = snapshot()
    report = writeback.write_back(scene, smooth_volume(), 1, names)
    assert report["materials"] == ["Plain", "Textured", "Mixed"]  # "Plain" once, though shared
    assert set(report["materials_skipped"]) == {"Glow"}

    plain = bpy.data.materials["Plain"].node_tree
    surface_source = plain.nodes["Material Output"].inputs["Surface"].links[0].from_node
    assert surface_source.name.startswith(writeback.NODE_PREFIX) and surface_source.bl_idname == "ShaderNodeAddShader"
    assert tuple(plain.nodes[writeback.NODE_PREFIX + "Albedo"].outputs[0].default_value) == pytest.approx((0.2, 0.5, 0.7, 1.0))
    textured = bpy.data.materials["Textured"].node_tree
    multiply = textured.nodes[writeback.NODE_PREFIX + "Albedo x Irradiance"]
    assert {l.from_node.name for l in textured.links if l.to_node == multiply} == {"Checker Texture", writeback.NODE_PREFIX + "Indirect"}
    group_node = textured.nodes[writeback.NODE_PREFIX + "Indirect"]
    assert group_node.inputs["Normal"].links[0].from_node.name == "Bump"
    mixed = bpy.data.materials["Mixed"].node_tree
    albedo = mixed.nodes[writeback.NODE_PREFIX + "Albedo"].outputs[0].default_value
    assert tuple(albedo) == pytest.approx((0.9, 0.1, 0.3, 1.0))
    assert json.loads(bpy.data.materials["Mixed"][writeback.MARKER])["outputs"][0]["from_node"] == "Mix Shader"
    # The baked light is seen, never sampled as a light by Cycles (it would light other surfaces).
    assert all(bpy.data.materials[m].cycles.emission_sampling == "NONE" for m in report["materials"])

    once = {m: _inserted_nodes(bpy.data.materials[m]) for m in report["materials"]}
    writeback.write_back(scene, smooth_volume(seed=1), 1, names)
    writeback.write_back(scene, smooth_volume(seed=2), 2, names)
    assert {m: _inserted_nodes(bpy.data.materials[m]) for m in report["materials"]} == once
    assert [g.name for g in bpy.data.node_groups] == [writeback.NODE_GROUP_NAME]
    assert sorted(i.name for i in bpy.data.images) == sorted(writeback.IMAGE_NAMES.values())
    assert [v.name for v in bpy.data.volumes] == [writeback.VOLUME_OBJECT_NAME]

    files = sorted(os.listdir(report["output_dir"]))
    cleared = writeback.clear(scene)
    assert snapshot() == before
    assert sorted(os.listdir(report["output_dir"])) == files  # clear() keeps the files
    assert "not deleted" in cleared["note"]


class InjectedFailure(Exception):
    pass


def _fail_on_call(monkeypatch, name: str, call: int):
    original = getattr(writeback, name)
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            raise InjectedFailure(name)
        return original(*args, **kwargs)

    monkeypatch.setattr(writeback, name, failing)


@pytest.mark.parametrize("failing", [("_insert_into_material", 2), ("_load_volume_data", 1), ("write_vdb", 1)])
def test_failure_leaves_everything_as_it_was(scene, monkeypatch, failing):
    names = insertion_scene()
    directory = writeback.output_directory(scene)
    for first_bake in (True, False):
        before = snapshot(directory)
        with monkeypatch.context() as patch:
            _fail_on_call(patch, *failing)
            with pytest.raises(InjectedFailure):
                writeback.write_back(scene, smooth_volume(seed=5), 1, names)
        assert snapshot(directory) == before, f"first bake: {first_bake}"
        if first_bake:  # now bake for real, and fail a re-bake of the same frame
            writeback.write_back(scene, smooth_volume(), 1, names)


def test_volume_object_matches_bake_bounds(scene):
    # Blender reports a volume's bounds per 8^3 VDB leaf, so dims that are multiples of 8 give
    # the exact box; others give the same lower corner and an upper corner rounded up to a leaf.
    for grid in (Grid((-1.0, 0.5, -0.25), 0.2, (8, 16, 8)), GRID):
        report = writeback.write_back(scene, smooth_volume(grid), 1, [])
        obj = bpy.data.objects[writeback.VOLUME_OBJECT_NAME]
        assert obj.type == "VOLUME" and obj.hide_render
        data = obj.data
        assert data.is_sequence and bpy.path.abspath(data.filepath) == report["files"]["vdb"]
        evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        names = {g.name for g in evaluated.data.grids}
        assert {"density", "r_Y00", "g_Y1-1", "b_Y11"} <= names and len(names) == 13
        lower, upper = np.array(grid.origin), np.array(grid.upper)
        corners = np.array([obj.matrix_world @ Vector(corner) for corner in evaluated.bound_box])
        leaf_upper = lower + np.ceil(np.array(grid.dims) / 8) * 8 * grid.cell_size
        np.testing.assert_allclose(corners.min(axis=0), lower, atol=1e-5)
        np.testing.assert_allclose(corners.max(axis=0), leaf_upper, atol=1e-5)
        # The voxel transform itself maps voxel (i, j, k)'s box exactly onto cell (i, j, k).
        index_to_world = np.array(obj.matrix_world @ evaluated.data.grids["density"].matrix_object)
        voxel_box = np.array([[-0.5, -0.5, -0.5, 1.0], [*(n - 0.5 for n in grid.dims), 1.0]])
        world_box = (index_to_world @ voxel_box.T).T[:, :3]
        np.testing.assert_allclose(world_box, [lower, upper], atol=1e-6)
