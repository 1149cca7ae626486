"""Write-back into Blender: EXR atlases, the "LPV Indirect" node group, material insertion, the
Volume object, clear() and the all-or-nothing behaviour, for single volumes and cascaded ones. The
key tests render the node group in Cycles and EEVEE and compare it with LightVolume.irradiance at
the same points. The bpy-free file formats (atlas, EXR, names, sidecar, VDB bytes) are tested
without Blender in tests/test_formats.py."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os

import bpy
import numpy as np
import pytest
from mathutils import Vector  # ships with bpy

from addon.blender import frames, marks, nodegroup, nodelookup, properties, writeback
from addon.engine import LightVolume, lookup, planner, sh, visibility
from addon.engine.cascade_layout import MAX_RAYS_CASCADES
from addon.engine.grid import Grid, make_grid
from addon.formats import atlas, exr, frame_files, vdb
from blender_testing import EEVEE, new_material, render_to_array, sample_blend, snapshot, top_level_node_groups
from lpv_testing import ROOT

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
    """A smooth, non-trivial 'offset' light volume (the 'lpv' transport's): per colour a positive
    band 0 with low-frequency variation and a band-1 vector up to 0.4 of it (so irradiance is
    positive everywhere), given as radiance and converted back to the intensity SH that transport
    accumulates (LightVolume.from_intensity)."""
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
    return LightVolume.from_intensity(grid, intensity.astype(np.float32))


def _quad_triangles(corners) -> list:
    a, b, c, d = (tuple(map(float, p)) for p in corners)
    return [(a, b, c), (a, c, d)]


RIDGE_X, RIDGE_SLOPE = -1.1, float(np.tan(np.radians(15.0)))


def visibility_triangles() -> np.ndarray:
    """What the 'visible' test volumes' probe mask and planes are analysed from: the render scene's
    planes (PLANES, as build_render_scene makes them) and two walls that are not in the render
    scene: one across the first plane's strip, one slanted across the second's, so that shading
    points near them lose the probes behind them."""
    triangles = []
    for plane in PLANES:
        (x0, x1), (y0, y1) = plane[0], plane[1]
        triangles += _quad_triangles([(x, y, _plane_height(plane, x, y)) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))])
    triangles += _quad_triangles([(-0.83, -1.2, -0.4), (-0.83, 1.2, -0.4), (-0.83, 1.2, 1.6), (-0.83, -1.2, 1.6)])
    triangles += _quad_triangles([(-0.05, -1.2, -0.4), (0.45, 1.2, -0.4), (0.45, 1.2, 1.6), (-0.05, -1.2, 1.6)])
    # Two walls 0.8 cells apart standing on the first plane, between two probe rows (y = 0.325 and
    # 0.575): on the strip between them the planes drop every probe, and a point on no piece
    # falls back to the probes in front of it that the walls do not stop (lookup.py's f_i).
    for y in (0.35, 0.55):
        triangles += _quad_triangles([(-1.3, y, 0.35), (-0.4, y, 0.35), (-0.4, y, 1.6), (-1.3, y, 1.6)])
    # A layer 2 cm under half of the tilted plane (a floor laid over the ground): their pieces
    # have a half thickness, and the points on the plane lie off the pieces' planes by 0.04 cells.
    tilted = PLANES[1]
    triangles += _quad_triangles([(x, y, _plane_height(tilted, x, y) - 0.02) for x, y in ((0.2, -1.05), (0.65, -1.05), (0.65, 1.05), (0.2, 1.05))])
    # A plane 15 degrees off the first one, crossing it along x = RIDGE_X (a shallow roof's ridge
    # seen from inside): points on the first plane near that line lie within the tolerance of both
    # planes, and only the piece whose plane they face along counts (lookup.ON_PIECE_FACING).
    ridge = ((-1.25, -1.05), (-0.95, -1.05), (-0.95, 0.3), (-1.25, 0.3))
    triangles += _quad_triangles([(x, y, 0.35 + RIDGE_SLOPE * (x - RIDGE_X)) for x, y in ridge])
    return np.array(triangles, dtype=np.float64)


def visible_volume(grid: Grid = GRID, seed: int = 0, scale: float = 1.0) -> LightVolume:
    """A 'visible' light volume (the 'rays' transport's): probe mask, planes and pieces from
    visibility.analyse of visibility_triangles, random SH9 radiance whose irradiance is positive
    for every normal (band 1 up to 0.15 and band 2 up to 0.1 of band 0), and a large radiance on
    the probes outside the mask (which the lookup must never read)."""
    surfaces = visibility.analyse(visibility_triangles(), grid)
    rng = np.random.default_rng(seed)
    band0 = scale * rng.uniform(0.5, 1.5, (3, 1) + grid.shape_zyx)
    radiance = np.concatenate([band0, band0 * rng.uniform(-0.15, 0.15, (3, 3) + grid.shape_zyx),
                               band0 * rng.uniform(-0.1, 0.1, (3, 5) + grid.shape_zyx)], axis=1)
    radiance[:, 0][:, ~surfaces.probe_mask] = 50.0
    assert surfaces.plane_visibility is not None, "the pieces' visibility needs Embree (embreex)"
    return LightVolume(grid, radiance.astype(np.float32), probe_mask=surfaces.probe_mask, planes=surfaces.planes, lookup="visible",
                       plane_visibility=surfaces.plane_visibility, anchors=surfaces.anchors)


def planes_volume(grid: Grid = GRID, seed: int = 0, scale: float = 1.0) -> LightVolume:
    """visible_volume without its pieces: the planes' tests alone, as a bake without Embree."""
    return dataclasses.replace(visible_volume(grid, seed, scale), plane_visibility=None, anchors=None)


VOLUME_KINDS = {"offset": smooth_volume, "visible": visible_volume, "planes": planes_volume}


# The finest level of the cascaded test volumes: small enough that the camera's shading points
# (PLANES below) fall inside it, in its blend band and outside it, and likewise for level 1.
CASCADE_GRID = Grid(origin=(-0.425, -0.5, 0.1), cell_size=0.0625, dims=(20, 16, 12))
LEVEL_SCALES = (0.8, 1.3, 0.6)  # each level's light differs, so a wrong blend shows


def coarser_grid(grid: Grid, keep_floor: bool = False) -> Grid:
    """The next cascade level: twice the box about the same centre, twice the cell size. With
    keep_floor its box starts at the same height (a face cut by the bounds: the coarser level does
    not reach below it, and that face does not count for the finer level's weight)."""
    lower, upper = np.array(grid.origin), np.array(grid.upper)
    centre, size = 0.5 * (lower + upper), upper - lower
    coarser = make_grid(centre - size, centre + size, tuple(grid.dims))
    if keep_floor:
        coarser = Grid((coarser.origin[0], coarser.origin[1], grid.origin[2]), coarser.cell_size, coarser.dims)
    return coarser


def cascaded_volume(count: int, seed: int = 0, grid: Grid = CASCADE_GRID, kind: str = "offset") -> LightVolume:
    """`count` levels from `grid` out, each with its own light; with three levels, level 1 keeps
    level 0's floor (so one of level 0's faces does not count)."""
    grids = [grid]
    for k in range(1, count):
        grids.append(coarser_grid(grids[-1], keep_floor=(count == 3 and k == 1)))
    return volume_on(grids, seed, kind)


def volume_on(grids: list[Grid], seed: int = 0, kind: str = "offset") -> LightVolume:
    """A volume with a level on each grid (finest first), each with its own light."""
    levels = [VOLUME_KINDS[kind](g, seed=seed + 10 * k, scale=LEVEL_SCALES[k % len(LEVEL_SCALES)]) for k, g in enumerate(grids)]
    finest = levels[0]
    finest.cascades = levels[1:]
    return finest


def volume_with_levels(count: int, seed: int = 0, kind: str = "offset") -> LightVolume:
    return cascaded_volume(count, seed, kind=kind) if count > 1 else VOLUME_KINDS[kind](CASCADE_GRID, seed=seed)


def finest_only(volume: LightVolume) -> LightVolume:
    return dataclasses.replace(volume, cascades=[])


def quad_object(name: str, corners, material=None):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, c)) for c in corners], [], [(0, 1, 2, 3)])
    if material is not None:
        mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def principled_material(name: str, base_color=(0.2, 0.5, 0.7, 1.0)):
    material = new_material(name)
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
    mixed = new_material("Mixed")
    tree = mixed.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (0.9, 0.1, 0.3, 1.0)
    mix = tree.nodes.new("ShaderNodeMixShader")
    tree.links.new(diffuse.outputs[0], mix.inputs[1])
    tree.links.new(tree.nodes.new("ShaderNodeBsdfGlossy").outputs[0], mix.inputs[2])
    tree.links.new(mix.outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    glow = new_material("Glow")
    tree = glow.node_tree
    tree.nodes.remove(tree.nodes["Principled BSDF"])
    tree.links.new(tree.nodes.new("ShaderNodeEmission").outputs[0], tree.nodes["Material Output"].inputs["Surface"])
    square = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    names = []
    for name, material in (("A", plain), ("B", plain), ("C", textured), ("D", mixed), ("E", glow)):
        names.append(quad_object(name, square, material).name)
    return names


# --- files -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["offset", "visible"])
def test_exr_files_load_as_rgba_float_images(scene, kind):
    volume = VOLUME_KINDS[kind]()
    report = writeback.write_back(scene, volume, 7, [])
    kinds = ("probes",) if kind == "offset" else ("probes", "planes")
    assert [os.path.basename(p) for p in report["files"]["exr"]] == [f"lpv_{k}_0007.exr" for k in kinds]
    assert not [name for name in os.listdir(report["output_dir"]) if name.endswith((".tmp", ".old"))]
    probes, planes = frame_files.level_layouts(volume)

    pixels = {}
    for image_kind, path, layout in zip(kinds, report["files"]["exr"], (probes, planes)):
        image = bpy.data.images[writeback.IMAGE_NAMES[image_kind]]
        assert image.source == "SEQUENCE"
        assert image.colorspace_settings.name == "Non-Color"
        assert image.alpha_mode == "CHANNEL_PACKED"
        assert image[writeback.KIND_PROPERTY] == image_kind and image[writeback.LEVEL_PROPERTY] == 0
        assert bpy.path.abspath(image.filepath) == path
        # The same file loaded as a still, the way Blender decodes it: plain RGBA float, the mask's
        # zero alpha leaving the colour alone.
        still = bpy.data.images.load(path, check_existing=False)
        still.colorspace_settings.name = "Non-Color"
        still.alpha_mode = "CHANNEL_PACKED"
        assert still.type == "IMAGE" and still.is_float and still.channels == 4
        assert tuple(still.size) == (layout.width, layout.height)
        values = np.empty(layout.width * layout.height * 4, dtype=np.float32)
        still.pixels.foreach_get(values)
        pixels[image_kind] = values.reshape(layout.height, layout.width, 4)
        bpy.data.images.remove(still)
    radiance, mask = atlas.volume_from_probes(pixels["probes"], probes)
    np.testing.assert_allclose(radiance, volume.radiance_sh, rtol=1e-6, atol=1e-7)
    if kind == "visible":
        np.testing.assert_array_equal(mask, volume.probe_mask)
        assert not mask.all()
        read_planes, read_visibility, read_anchors = atlas.planes_from_image(pixels["planes"], planes, volume.planes.shape[0])
        for got, wanted in ((read_planes, volume.planes), (read_visibility, volume.plane_visibility), (read_anchors, volume.anchors)):
            np.testing.assert_allclose(got, wanted, rtol=1e-6, atol=1e-7)
    else:
        assert mask.all()

    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    textures = [n for n in nodegroup.all_nodes(group) if n.bl_idname == "ShaderNodeTexImage"]
    # 8 corner probes x the pages of the bands that hold light (4: band 0-1; 9: band 0-2), and the
    # surfaces' pages (4 planes, 4 anchors, 2 x 4 visibility, the 4 anchors again for the fallback).
    assert len(textures) == TEXTURES_PER_LEVEL[kind]
    for node in textures:
        assert node.interpolation == "Closest" and node.extension == "EXTEND"
        assert node.image_user.use_auto_refresh
    assert list(group["lpv_dims"]) == list(volume.grid.dims)
    assert group["lpv_cell_size"] == volume.grid.cell_size


def _evaluated_file_frame(scene, frame: int, node: str = "Probe 000 Page 0") -> int:
    scene.frame_set(frame)
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    tree = next(t for t in [group, *nodegroup.parts_of(group)] if marks.NODE_PREFIX + node in t.nodes)  # the part that holds the node
    evaluated = tree.evaluated_get(bpy.context.evaluated_depsgraph_get())
    return evaluated.nodes[marks.NODE_PREFIX + node].image_user.frame_current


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
# first leaves the grid in x and y and the third lies above it (the light fades beyond the box,
# lookup.bounds_fade); the second is tilted across three z slices.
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
    material = new_material(name)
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


# The renders' pixel filter is 0.01 pixel wide (blender_testing.render_to_array). Cycles takes one
# sample at the pixel centre; EEVEE averages 16 over the filter, up to half its width from the
# centre: 0.375 mm here.
FOOTPRINTS = {"CYCLES": 0.0, EEVEE: 0.005 * CAMERA_WIDTH / RESOLUTION}
# Both renderers' shading positions are float32, from a camera 10 m away: off the plane by up to
# about 10 m x 6e-8 (float32's epsilon) along the view, the normal here. The 'visible' lookup's
# fallback weight (1 - o) (lookup.py) ramps over a millimetre of the distance from a piece's plane
# where a point on no piece borders one: there a 1e-7 m step moved the engine's light from 8e-6 to
# 3e-4 of its mean.
DEPTH = 1e-6


def _footprint_errors(light, rendered: np.ndarray, points: np.ndarray, normals: np.ndarray, footprint: float) -> np.ndarray:
    """Each pixel's relative distance from the range of the engine's light (`light(points,
    normals)`) over the footprint the render averages: the centre and 24 points on the surface
    within `footprint` of it. Where the field is smooth the range is the centre's value to 1e-3;
    where a 'visible' lookup switches surface pieces (an anchors' boundary) it spans both sides,
    and a render that averages its samples over the footprint (EEVEE) lies between them. Each
    point is also moved up to DEPTH along its normal."""
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.random.default_rng(7).uniform(-footprint, footprint, size=(24, len(points), 3))
    offsets -= np.sum(offsets * unit, axis=2, keepdims=True) * unit  # along the surface, not off it
    offsets += np.random.default_rng(8).uniform(-DEPTH, DEPTH, size=(24, len(points), 1)) * unit  # and the depth's float32 error
    centre = light(points, normals).astype(np.float64)
    around = np.stack([centre] + [light(points + o, normals) for o in offsets])
    outside = np.maximum(around.min(axis=0) - rendered, rendered - around.max(axis=0)).clip(min=0.0)
    return np.max(outside / np.maximum(centre, 1e-6), axis=1)


@pytest.mark.parametrize("engine", ["CYCLES", EEVEE])
@pytest.mark.parametrize("kind", ["offset", "visible", "planes"])
def test_node_group_irradiance_matches_engine(scene, tmp_path, engine, kind):
    """The node group computes lookup.volume_irradiance_cpu: the 'offset' lookup of an 'lpv'
    volume and the 'visible' lookup (mask, back-face ramp, the dual cells' planes) of a 'rays'
    one, with its pieces and without ('planes': where the planes drop every probe of a point on no
    piece it reads those in front of it), within 2% at every pixel (of the engine's light over
    its footprint)."""
    volume = VOLUME_KINDS[kind](scale=0.8)
    if kind == "visible":
        # The pieces with a half thickness (the layer under the tilted plane) see the corners in
        # a pattern the plane tests do not give, so that counting a point as on them or not (the
        # thickness) changes its light.
        h = volume.grid.cell_size
        thickness, positive, negative = visibility.unpack_anchor_w(volume.anchors[:, 3], h)
        layered = (thickness > 0.0)[:, None]
        pattern = np.array([1.0, 0.2, 0.6, 1.0, 0.3, 1.0, 0.8, 0.4], dtype=np.float32)[None, :, None, None, None]
        # So do the pieces of the plane across the first one (visibility_triangles' ridge), so
        # that counting a point beside the ridge as on them or not changes its light too.
        ridge = np.array([-RIDGE_SLOPE, 0.0, 1.0]) / np.hypot(RIDGE_SLOPE, 1.0)
        ridge = (np.abs(np.einsum("kczyx,c->kzyx", volume.planes[:, :3], ridge)) > 0.999)[:, None]
        volume = dataclasses.replace(volume, plane_visibility=np.where(layered | ridge, volume.plane_visibility * pattern, volume.plane_visibility))
        # The two walls on the first plane (visibility_triangles) close both their sides, so that
        # the fallback keeps their tests for the points between them (visibility.closed_sides).
        walls = np.abs(volume.planes[:, 1]) > 0.999
        anchors = volume.anchors.copy()
        anchors[:, 3] = visibility.pack_anchor_w(thickness, np.where(walls, 3, positive + 2 * negative).astype(np.int64), h)
        volume = dataclasses.replace(volume, anchors=anchors)
    scene.lpv.intensity = 1.25
    writeback.write_back(scene, volume, 1, [])
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    material = _emission_material("Irradiance Only", group)
    build_render_scene(scene, lambda index: material)
    rendered, seconds = render_to_array(scene, engine, str(tmp_path / f"render_{engine}.exr"))
    points, normals, pixels, _ = shading_points()
    expected = 1.25 * volume.irradiance(points, normals).astype(np.float64)
    if kind == "visible":  # the visibility changes the light: a test of it, not of trilinear light
        plain = LightVolume(volume.grid, volume.radiance_sh, lookup="visible")
        assert _max_relative_error(1.25 * plain.irradiance(points, normals), expected) > 0.2
        planes_only = dataclasses.replace(volume, plane_visibility=None, anchors=None)  # and the pieces change it too
        print(f"\npieces change the light by up to {_max_relative_error(1.25 * planes_only.irradiance(points, normals), expected):.2f}")
        thickness, positive, negative = visibility.unpack_anchor_w(volume.anchors[:, 3], h)
        flags = (positive + 2 * negative).astype(np.int64)
        flat = volume.anchors.copy()
        flat[:, 3] = visibility.pack_anchor_w(0.0 * thickness, flags, h)  # and the pieces' half thickness (the layer under the tilted plane)
        thickness_change = _max_relative_error(1.25 * dataclasses.replace(volume, anchors=flat).irradiance(points, normals), expected)
        print(f"half thickness changes the light by up to {thickness_change:.3f}")
        assert thickness_change > 0.03
        open_sides = volume.anchors.copy()
        open_sides[:, 3] = thickness  # and the closed sides (the walls on the first plane)
        closed_change = _max_relative_error(1.25 * dataclasses.replace(volume, anchors=open_sides).irradiance(points, normals), expected)
        print(f"closed sides change the light by up to {closed_change:.3f}")
        assert closed_change > 0.03
        with pytest.MonkeyPatch.context() as patch:  # and the facing test (the points beside the ridge)
            patch.setattr(lookup, "ON_PIECE_FACING", (lookup.ON_PIECE_ALIGNMENT, lookup.ON_PIECE_ALIGNMENT + 0.2))
            facing_change = _max_relative_error(1.25 * volume.irradiance(points, normals), expected)
        print(f"the facing test changes the light by up to {facing_change:.3f}")
        assert facing_change > 0.03
    error = float(_footprint_errors(lambda p, n: 1.25 * volume.irradiance(p, n), rendered[pixels[:, 0], pixels[:, 1]],
                                    points, normals, FOOTPRINTS[engine]).max())
    print(f"\n{engine} {kind}: {len(points)} points, max relative error {error:.2e}, render {seconds:.2f} s, {len(nodegroup.all_nodes(group))} nodes")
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
    assert top_level_node_groups() == [writeback.NODE_GROUP_NAME]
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
    exr_before = exr.read_exr(first["files"]["exr"][0])
    vdbs = sorted(os.listdir(first["output_dir"]))
    quick = writeback.write_back(scene, smooth_volume(seed=5, scale=0.3), 1, [], write_volume=False)
    assert quick["volume_written"] is False and quick["files"]["vdb"] is None
    assert sorted(os.listdir(first["output_dir"])) == vdbs  # no file added, none renamed
    assert bpy.data.objects[writeback.VOLUME_OBJECT_NAME].data.as_pointer() == data.as_pointer()
    assert quick["files"]["exr"][0] == first["files"]["exr"][0]  # the images show the new light
    assert not np.allclose(exr.read_exr(quick["files"]["exr"][0]), exr_before)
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


def _render_mean(scene, engine: str, path: str) -> float:
    """The mean pixel of the scene's own render in `engine` (its camera, lights and materials):
    Cycles with Max Bounces 0 as the README says, 16 samples each."""
    if engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.samples = 16
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False
        scene.cycles.max_bounces = 0
    else:
        scene.eevee.taa_render_samples = 16
    rgb, _ = render_to_array(scene, engine, path, configure=False)
    return float(rgb.mean())


def test_eevee_and_cycles_agree_in_a_closed_room(scene, tmp_path):
    """sample_scenes/window_room.blend (a room lit through a window: every ray from a surface hits
    another) baked with the add-on's settings, rendered in EEVEE and in Cycles with Max Bounces 0:
    the means agree within 3%. The inserted emission is not seen by diffuse rays: Cycles follows one
    BSDF-sampled ray from every camera hit even with Max Bounces 0 (for the emission it meets), and
    when those rays saw the baked light each surface got the bounce light of the surfaces around it
    on top of its own (measured: 1.32 x EEVEE's mean)."""
    bpy.ops.wm.open_mainfile(filepath=str(sample_blend(ROOT / "sample_scenes" / "window_room.blend")))
    room = bpy.context.scene
    room.lpv.output_dir = str(tmp_path / "lpv") + os.sep
    room.lpv.backend = "cpu"
    room.render.resolution_percentage = 25
    direct = _render_mean(room, "CYCLES", str(tmp_path / "direct.exr"))
    report = frames.bake_frames(room, [room.frame_current])
    assert report["transport"] == "rays" and report["write_back"]["lookups"] == ["visible"]
    eevee = _render_mean(room, EEVEE, str(tmp_path / "eevee.exr"))
    cycles = _render_mean(room, "CYCLES", str(tmp_path / "cycles.exr"))
    # What it was: the emission at full strength for every ray.
    for material in bpy.data.materials:
        emission = material.node_tree.nodes.get(marks.NODE_PREFIX + "Emission") if material.node_tree else None
        if emission is not None:
            material.node_tree.links.remove(emission.inputs["Strength"].links[0])
            emission.inputs["Strength"].default_value = 1.0 / math.pi
    seen_by_every_ray = _render_mean(room, "CYCLES", str(tmp_path / "cycles_old.exr"))
    print(f"\nwindow_room: mean direct only {direct:.5f}, EEVEE {eevee:.5f}, Cycles {cycles:.5f} ({cycles / eevee:.4f} x), "
          f"Cycles with diffuse rays seeing the bake {seen_by_every_ray:.5f} ({seen_by_every_ray / eevee:.4f} x)")
    assert cycles > 1.2 * direct  # the bounce light is a good part of the picture
    assert abs(cycles / eevee - 1.0) < 0.03
    assert seen_by_every_ray > 1.15 * eevee


# --- insertion, clear, transactions ----------------------------------------------------------


def _inserted_nodes(material) -> list[str]:
    return sorted(n.name for n in material.node_tree.nodes if n.get(marks.MARKER))


def test_insertion_and_clear_restore_everything(scene):
    names = insertion_scene()
    before = snapshot()
    report = writeback.write_back(scene, smooth_volume(), 1, names)
    assert report["materials"] == ["Plain", "Textured", "Mixed"]  # "Plain" once, though shared
    assert set(report["materials_skipped"]) == {"Glow"}

    plain = bpy.data.materials["Plain"].node_tree
    surface_source = plain.nodes["Material Output"].inputs["Surface"].links[0].from_node
    assert surface_source.name.startswith(marks.NODE_PREFIX) and surface_source.bl_idname == "ShaderNodeAddShader"
    assert tuple(plain.nodes[marks.NODE_PREFIX + "Albedo"].outputs[0].default_value) == pytest.approx((0.2, 0.5, 0.7, 1.0))
    textured = bpy.data.materials["Textured"].node_tree
    multiply = textured.nodes[marks.NODE_PREFIX + "Albedo x Irradiance"]
    assert {l.from_node.name for l in textured.links if l.to_node == multiply} == {"Checker Texture", marks.NODE_PREFIX + "Indirect"}
    group_node = textured.nodes[marks.NODE_PREFIX + "Indirect"]
    assert group_node.inputs["Normal"].links[0].from_node.name == "Bump"
    mixed = bpy.data.materials["Mixed"].node_tree
    albedo = mixed.nodes[marks.NODE_PREFIX + "Albedo"].outputs[0].default_value
    assert tuple(albedo) == pytest.approx((0.9, 0.1, 0.3, 1.0))
    assert json.loads(bpy.data.materials["Mixed"][marks.MARKER])["outputs"][0]["from_node"] == "Mix Shader"
    # The baked light is seen, never sampled as a light by Cycles, and diffuse rays do not see it
    # (either would light other surfaces with it a second time).
    assert all(bpy.data.materials[m].cycles.emission_sampling == "NONE" for m in report["materials"])
    strength = plain.nodes[marks.NODE_PREFIX + "Emission"].inputs["Strength"].links[0].from_node
    assert strength.inputs[0].links[0].from_socket.name == "Is Diffuse Ray"
    assert (strength.operation, strength.inputs[1].default_value, strength.inputs[2].default_value) == \
        ("MULTIPLY_ADD", pytest.approx(-1.0 / math.pi), pytest.approx(1.0 / math.pi))

    once = {m: _inserted_nodes(bpy.data.materials[m]) for m in report["materials"]}
    writeback.write_back(scene, smooth_volume(seed=1), 1, names)
    writeback.write_back(scene, smooth_volume(seed=2), 2, names)
    assert {m: _inserted_nodes(bpy.data.materials[m]) for m in report["materials"]} == once
    assert top_level_node_groups() == [writeback.NODE_GROUP_NAME]
    assert [i.name for i in bpy.data.images] == [writeback.IMAGE_NAMES["probes"]]  # an 'offset' volume has no planes
    assert [v.name for v in bpy.data.volumes] == [writeback.VOLUME_OBJECT_NAME]

    files = sorted(os.listdir(report["output_dir"]))
    cleared = writeback.clear(scene)
    assert snapshot() == before
    assert sorted(os.listdir(report["output_dir"])) == files  # clear() keeps the files
    assert "not deleted" in cleared["note"]


class InjectedFailure(Exception):
    pass


def _fail_on_call(monkeypatch, module, name: str, call: int):
    original = getattr(module, name)
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == call:
            raise InjectedFailure(name)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, failing)


# (levels of the failing write-back and their lookup, the module and function that fails, on which
# call). Cascaded volumes fail in a coarser level's images, its sidecar entry, its image datablock
# and its part of the node group. 'visible' levels come from the rays transport: at most
# MAX_LEVELS['visible'] of them (cascade_layout.MAX_RAYS_CASCADES).
FAILURES = [
    (1, "offset", writeback, "insert_into_material", 2),
    (1, "visible", writeback, "load_volume_data", 1),
    (1, "offset", writeback, "write_vdb", 1),
    (2, "offset", writeback, "write_exr", 2),  # level 1's probes image
    (2, "visible", writeback, "write_exr", 4),  # level 1's planes image, the last one
    (2, "visible", writeback, "write_levels_file", 1),
    (2, "visible", writeback, "load_image", 3),  # level 1's probes image
    (3, "offset", nodegroup, "level_irradiance", 3),  # level 2's sub-tree of the node group
    (2, "visible", nodelookup, "visibility_factors", 2),  # level 1's visibility weights
    (3, "offset", nodegroup, "_cascade_weight", 2),  # level 1's blend weight
    (2, "visible", writeback, "insert_into_material", 2),
    (3, "offset", writeback, "load_volume_data", 1),
]
GROUP_BUILDING = {"level_irradiance", "_cascade_weight", "visibility_factors"}  # not called when the group is kept
MAX_LEVELS = {"offset": 3, "visible": MAX_RAYS_CASCADES}


@pytest.mark.parametrize("levels, kind, module, failing, call", FAILURES, ids=[f"{n}-{k}-levels-{f}-{c}" for n, k, _, f, c in FAILURES])
def test_failure_leaves_everything_as_it_was(scene, monkeypatch, levels, kind, module, failing, call):
    """With nothing baked, after a bake with as many levels of the same lookup and after one with
    another number of levels of the other lookup: the failed write-back leaves every file and
    datablock as it was."""
    names = insertion_scene()
    directory = writeback.output_directory(scene)
    other_kind = "visible" if kind == "offset" else "offset"
    other = (MAX_LEVELS[other_kind] if levels == 1 else 1, other_kind)
    for earlier in (None, (levels, kind), other):
        if earlier is not None:  # bake for real, then fail a re-bake of the same frame
            writeback.write_back(scene, volume_with_levels(earlier[0], kind=earlier[1]), 1, names)
            if earlier == (levels, kind) and failing in GROUP_BUILDING:
                continue  # the same levels keep the node group: nothing is built that could fail
        before = snapshot(directory)
        with monkeypatch.context() as patch:
            _fail_on_call(patch, module, failing, call)
            with pytest.raises(InjectedFailure):
                writeback.write_back(scene, volume_with_levels(levels, seed=5, kind=kind), 1, names)
        assert snapshot(directory) == before, f"after a bake with {earlier} levels"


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
        # Before 5.0 Blender bounds a volume by its voxel centres, half a cell inside each face,
        # and 4.2's evaluated object has no bound_box (all zeros): the original object has it.
        inset = 0.0 if bpy.app.version >= (5, 0, 0) else 0.5 * grid.cell_size
        boxed = evaluated if bpy.app.version >= (5, 0, 0) else obj
        corners = np.array([obj.matrix_world @ Vector(corner) for corner in boxed.bound_box])
        leaf_upper = lower + np.ceil(np.array(grid.dims) / 8) * 8 * grid.cell_size
        np.testing.assert_allclose(corners.min(axis=0), lower + inset, atol=1e-5)
        np.testing.assert_allclose(corners.max(axis=0), leaf_upper - inset, atol=1e-5)
        # The voxel transform itself maps voxel (i, j, k)'s box exactly onto cell (i, j, k).
        index_to_world = np.array(obj.matrix_world @ evaluated.data.grids["density"].matrix_object)
        voxel_box = np.array([[-0.5, -0.5, -0.5, 1.0], [*(n - 0.5 for n in grid.dims), 1.0]])
        world_box = (index_to_world @ voxel_box.T).T[:, :3]
        np.testing.assert_allclose(world_box, [lower, upper], atol=1e-6)


def _vdb_metadata(openvdb, path: str, name: str) -> dict:
    return next(dict(g.metadata) for g in openvdb.readAllGridMetadata(path) if g.name == name)


# 130 > 128 cells along x: two 4-level VDB nodes; 5 and 9: leaves only partly inside the grid.
@pytest.mark.parametrize("dims", [(8, 16, 8), (130, 5, 9)])
def test_vdb_file_holds_the_radiance_sh(scene, tmp_path, dims):
    """The VDB file (formats.vdb.VdbWriter, not openvdb.write) read back with Blender's bundled
    openvdb: every grid holds its colour and band 0-1 SH coefficient of the radiance SH at voxel (i, j, k)
    = cell (i, j, k) bit for bit, 'density' the luminance of L00 * Y00, and a grid has the
    topology, transform and metadata that openvdb.write gives the same values (compression
    aside)."""
    grid = Grid((-1.0, 0.5, -0.25), 0.2, dims)
    volume = visible_volume(grid)
    report = writeback.write_back(scene, volume, 1, [])
    path = report["files"]["vdb"]
    radiance = volume.radiance_sh  # band 0-1 of the incident radiance
    if not hasattr(bpy.utils, "expose_bundled_modules"):
        pytest.skip(f"bpy {bpy.app.version_string} bundles no openvdb Python module (no bpy.utils.expose_bundled_modules; 4.5 has both)")
    openvdb = writeback.import_openvdb()
    grids = {g.name: g for g in openvdb.readAll(path)[0]}
    assert sorted(grids) == sorted(report["vdb_grids"]) and len(grids) == 13

    expected = {f"{colour}_{coefficient}": radiance[c, k] for c, colour in enumerate(vdb.COLOURS)
                for k, coefficient in enumerate(vdb.SH_GRID_NAMES)}
    for name, values in expected.items():
        read = np.full(dims, np.nan, dtype=np.float32)  # [x, y, z]
        grids[name].copyToArray(read)
        np.testing.assert_array_equal(read, values.transpose(2, 1, 0), err_msg=name)
        assert grids[name].activeVoxelCount() == volume.grid.cell_count
    density = sum(w * sh.Y00 * radiance[c, 0].astype(np.float64) for c, w in enumerate(vdb.REC709_LUMINANCE))
    read = np.full(dims, np.nan, dtype=np.float32)
    grids["density"].copyToArray(read)
    np.testing.assert_allclose(read, density.transpose(2, 1, 0), rtol=1e-6)

    name = "g_Y10"
    reference = openvdb.FloatGrid()
    reference.name = name
    reference.copyFromArray(np.ascontiguousarray(expected[name].transpose(2, 1, 0)), tolerance=-1.0)
    transform = openvdb.createLinearTransform(voxelSize=grid.cell_size)
    transform.postTranslate(tuple(o + 0.5 * grid.cell_size for o in grid.origin))
    reference.transform = transform
    reference_path = str(tmp_path / "reference.vdb")
    openvdb.write(reference_path, grids=[reference])
    ours, theirs = grids[name], openvdb.read(reference_path, name)
    assert ours.transform == theirs.transform
    assert ours.background == theirs.background == 0.0
    assert (ours.leafCount(), ours.nonLeafCount(), ours.evalActiveVoxelBoundingBox(), ours.evalMinMax()) == \
        (theirs.leafCount(), theirs.nonLeafCount(), theirs.evalActiveVoxelBoundingBox(), theirs.evalMinMax())
    ours, theirs = _vdb_metadata(openvdb, path, name), _vdb_metadata(openvdb, reference_path, name)
    assert ours.pop("file_compression") == "active values"  # openvdb.write: "blosc + active values"
    theirs.pop("file_compression")
    theirs.pop("file_delayed_load", None)  # openvdb.write's per-leaf Blosc sizes
    assert ours == theirs


# --- cascades ----------------------------------------------------------------------------------


def _weights_from_every_face(grid: Grid, points: np.ndarray) -> np.ndarray:
    """The blend weight if every face of the level counted (what lookup.cascade_weight is not
    where the coarser level shares a face)."""
    lower, upper = np.asarray(grid.origin), np.asarray(grid.upper)
    distance = np.minimum(points - lower, upper - points).min(axis=1) / grid.cell_size
    return np.clip(distance - 1.0, 0.0, 1.0)


@pytest.mark.parametrize("engine", ["CYCLES", EEVEE])
# 'visible' levels come from the rays transport, which bakes at most 2 (cascade_layout.MAX_RAYS_CASCADES:
# EEVEE cannot compile the node group of 3).
@pytest.mark.parametrize("kind, count", [("offset", 2), ("offset", 3), ("visible", 2)])
def test_cascaded_node_group_irradiance_matches_engine(scene, tmp_path, engine, kind, count):
    """The node group blends the levels as LightVolume.irradiance does, at points inside each finer
    level, in its blend band and outside it (three levels: level 1 shares level 0's floor, so that
    face of level 0 does not count), for levels of either lookup."""
    volume = cascaded_volume(count, kind=kind)
    scene.lpv.intensity = 1.25
    report = writeback.write_back(scene, volume, 1, [])
    assert report["levels"] == count and len(report["files"]["exr_levels"]) == count
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    assert group["lpv_level_count"] == count
    assert all(nodegroup.same_grid(a, b.grid) for a, b in zip(nodegroup.group_grids(group), volume.levels))
    material = _emission_material("Irradiance Only", group)
    build_render_scene(scene, lambda index: material)
    rendered, seconds = render_to_array(scene, engine, str(tmp_path / f"render_{engine}_{count}.exr"))
    points, normals, pixels, _ = shading_points()
    expected = 1.25 * volume.irradiance(points, normals).astype(np.float64)
    got = rendered[pixels[:, 0], pixels[:, 1]]
    errors = _footprint_errors(lambda p, n: 1.25 * volume.irradiance(p, n), got, points, normals, FOOTPRINTS[engine])
    # The blend shows: the finest level alone is far from the blended light.
    assert _max_relative_error(1.25 * finest_only(volume).irradiance(points, normals).astype(np.float64), expected) > 0.2
    lines = []
    for k, (level, outer) in enumerate(zip(volume.levels, volume.levels[1:])):
        weight = lookup.cascade_weight(level.grid, outer.grid, points)
        regions = {"inside": weight == 1.0, "blend band": (weight > 0.0) & (weight < 1.0), "outside": weight == 0.0}
        if count == 3 and k == 0:  # where the shared floor would have lowered the weight
            regions["by the shared floor"] = _weights_from_every_face(level.grid, points) < weight - 0.05
        for region, where in regions.items():
            assert where.sum() >= 3, f"level {k}: only {where.sum()} points {region}"
            lines.append(f"level {k} {region} ({where.sum()} points): {errors[where].max():.2e}")
    error = float(errors.max())
    print(f"\n{engine}, {count} {kind} levels: {len(points)} points, max relative error {error:.2e}, render {seconds:.2f} s, "
          f"{len(nodegroup.all_nodes(group))} nodes; " + "; ".join(lines))
    assert error < RENDER_TOLERANCE
    assert np.all(rendered[:, 0] == 0.0)


def test_a_cascaded_rebake_keeps_the_node_group_and_shows_every_levels_new_light(scene, tmp_path):
    writeback.write_back(scene, cascaded_volume(3), 1, [])
    group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
    second_volume = cascaded_volume(3, seed=4)
    assert writeback.write_back(scene, second_volume, 1, [])["node_group_reused"] is True
    assert bpy.data.node_groups[writeback.NODE_GROUP_NAME].as_pointer() == group.as_pointer()
    material = _emission_material("Irradiance Only", group)
    build_render_scene(scene, lambda index: material)
    rendered, _ = render_to_array(scene, "CYCLES", str(tmp_path / "render.exr"))
    points, normals, pixels, _ = shading_points()
    error = _max_relative_error(rendered[pixels[:, 0], pixels[:, 1]], second_volume.irradiance(points, normals).astype(np.float64))
    print(f"\nkept group, new light in 3 levels (Cycles): max relative error {error:.2e}")
    assert error < RENDER_TOLERANCE


def _our_images() -> list[str]:
    return sorted(i.name for i in bpy.data.images if marks.is_ours(i))


KINDS_OF_IMAGES = {"offset": ("probes",), "visible": ("probes", "planes")}
# 8 corners x the pages of the bands with light, + the planes, the pieces' anchors and visibility (4 K pages, K = 4), and the
# anchors again for the fallback (K)
TEXTURES_PER_LEVEL = {"offset": 8 * 4, "visible": 8 * 9 + 4 * 4 + 4}


def _level_image_names(count: int, kind: str = "offset") -> list[str]:
    return sorted(writeback.image_name(i, k) for k in range(count) for i in KINDS_OF_IMAGES[kind])


def test_levels_replace_cleanly_and_clear_removes_every_level(scene):
    """Single level, two, three and back to one, of either lookup: each write-back leaves exactly
    its levels' images (no leftover level datablocks, no planes image of a level that has none
    now), one node group reading them, the frame's files for its levels only; a changed cascade set
    or lookup restarts the sequence; clear() removes every level's datablocks."""
    names = insertion_scene()
    before = snapshot()
    directory = writeback.output_directory(scene)
    for frame in (1, 2):
        assert writeback.write_back(scene, volume_with_levels(1, seed=frame), frame, names)["frames_in_sequence"][-1] == frame
    inserted = {m: _inserted_nodes(bpy.data.materials[m]) for m in ("Plain", "Textured", "Mixed")}
    steps = ((2, 2, "offset", [2]), (2, 3, "offset", [2, 3]), (2, 3, "visible", [3]), (2, 4, "visible", [3, 4]),
             (3, 4, "offset", [4]), (1, 4, "visible", [4]), (2, 4, "visible", [4]))
    for count, frame, kind, sequence in steps:
        report = writeback.write_back(scene, volume_with_levels(count, seed=frame, kind=kind), frame, names)
        assert (report["levels"], report["frames_in_sequence"], report["node_group_reused"]) == (count, sequence, False)
        assert report["images"] == [writeback.image_name(i, k) for k in range(count) for i in KINDS_OF_IMAGES[kind]]
        assert report["lookups"] == [kind] * count
        assert top_level_node_groups() == [writeback.NODE_GROUP_NAME]
        group = bpy.data.node_groups[writeback.NODE_GROUP_NAME]
        assert sorted(i.name for i in bpy.data.images) == _our_images() == _level_image_names(count, kind)
        textures = [n for n in nodegroup.all_nodes(group) if n.bl_idname == "ShaderNodeTexImage"]
        assert len(textures) == TEXTURES_PER_LEVEL[kind] * count
        assert sorted({n.image.name for n in textures}) == _level_image_names(count, kind)
        assert group["lpv_level_count"] == count and len(nodegroup.group_grids(group)) == count
        assert [level["lookup"] for level in nodegroup.group_levels(group)] == [kind] * count
        for k in range(count):
            for image_kind in KINDS_OF_IMAGES[kind]:
                image = bpy.data.images[writeback.image_name(image_kind, k)]
                assert image[writeback.LEVEL_PROPERTY] == k and image[writeback.KIND_PROPERTY] == image_kind and image.users > 0
                path = frame_files.level_file_names(frame, k)[image_kind]
                assert bpy.path.abspath(image.filepath) == os.path.join(directory, path)
        # The frame's images are its levels' (deeper levels or planes of an earlier bake of it are gone).
        on_disk = {n for n in os.listdir(directory) if n.endswith(f"_{frame:04d}.exr")}
        assert on_disk == {frame_files.level_file_names(frame, k)[i] for k in range(count) for i in KINDS_OF_IMAGES[kind]}
        assert len(frame_files.frame_levels(directory, frame)) == count
        if sequence == [2, 3]:  # every level's images follow the sequence
            assert [_evaluated_file_frame(scene, f, "L1 Probe 110 Page 1") for f in (2, 3, 9)] == [2, 3, 3]
        if sequence == [3, 4]:
            assert [_evaluated_file_frame(scene, f, "L1 Plane 3") for f in (3, 4, 9)] == [3, 4, 4]
    assert {m: _inserted_nodes(bpy.data.materials[m]) for m in inserted} == inserted
    cleared = writeback.clear(scene)
    assert sorted(cleared["images"]) == _level_image_names(2, "visible")
    assert snapshot() == before
    assert not [i for i in bpy.data.images if marks.is_ours(i) or i.name.startswith("LPV")]


def _frames_scene(scene):
    """A floor and a block under a sun, Manual bounds: every frame has the same key."""
    scene.lpv.bounds_mode = "MANUAL"
    scene.lpv.bounds_min, scene.lpv.bounds_max = (-2.0, -2.0, -0.25), (2.0, 2.0, 1.5)
    scene.lpv.resolution = 12
    floor = quad_object("Floor", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], principled_material("White", (0.8, 0.8, 0.8, 1.0)))
    block = quad_object("Wall", [(0.5, -1, 0), (0.5, 1, 0), (0.5, 1, 1), (0.5, -1, 1)], principled_material("Red", (0.8, 0.2, 0.1, 1.0)))
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", type="SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (math.radians(30.0), 0.0, 0.0)
    scene.collection.objects.link(sun)
    return floor, block


# The rays transport bakes at most 2 levels (cascade_layout.MAX_RAYS_CASCADES), the LPV 3.
@pytest.mark.parametrize("transport, count", [("rays", 2), ("lpv", 3)])
def test_frames_read_back_a_cascaded_frame_with_every_level(scene, monkeypatch, transport, count):
    """frames.py reuses a frame with the same key from its files: every level (from the frame's
    sidecar) comes back as it was written (radiance SH, probe mask, planes, lookup), and a frame
    missing one level's file is not on disk. The engine is replaced by one that returns light on
    the levels the planner decides, of the lookup the transport gives."""
    _frames_scene(scene)
    scene.lpv.transport = transport
    kind = "visible" if transport == "rays" else "offset"
    baked = []

    def cascaded_engine(job, progress=None, should_cancel=None):
        grids = job.layout.levels if job.layout is not None else planner.volume_layout(job.extraction.scene, job.settings).levels
        assert len(grids) == count
        volume = volume_on(grids, seed=len(baked), kind=kind)
        baked.append(volume)
        future = concurrent.futures.Future()
        future.set_result(volume)
        return future

    monkeypatch.setattr(frames.pipeline, "run_engine", cascaded_engine)
    levels = {"cascades": count}
    first = frames.bake_frames(scene, [1], levels)
    assert [e["action"] for e in first["frames"]] == ["baked"] and first["write_back"]["levels"] == count
    later = frames.bake_frames(scene, [2], levels)  # a later call: frame 2 is read back from frame 1's files
    assert [(e["action"], e.get("from_frame")) for e in later["frames"]] == [("reused", 1)] and len(baked) == 1
    assert later["write_back"]["levels"] == count
    directory = writeback.output_directory(scene)
    one, two = frame_files.frame_levels(directory, 1), frame_files.frame_levels(directory, 2)
    assert len(one) == len(two) == count
    for a, b in zip(one, two):
        assert nodegroup.same_grid(a.grid, b.grid) and a.lookup == b.lookup == kind
        for name in ("radiance_sh", "probe_mask", "planes"):
            x, y = getattr(frame_files.read_level(a), name), getattr(frame_files.read_level(b), name)
            assert (x is None) == (y is None) and (x is None or np.array_equal(x, y)), name

    # The read-back volume itself: every level bit for bit.
    run = frames.BakeRun(scene, [2], levels)
    job = run._prepare_frame(2)
    back = run._read_back(1, job)
    assert len(back.levels) == count and len(back.stats["levels"]) == count and back.report.transport == transport
    for read, written in zip(back.levels, baked[0].levels):
        assert nodegroup.same_grid(read.grid, written.grid) and read.lookup == written.lookup == kind
        np.testing.assert_array_equal(read.radiance_sh, written.radiance_sh)
        for name in ("probe_mask", "planes"):
            x, y = getattr(read, name), getattr(written, name)
            assert (x is None) == (y is None) and (x is None or np.array_equal(x, y)), name
        points = np.random.default_rng(0).uniform(written.grid.origin, written.grid.upper, (300, 3))
        normals = np.random.default_rng(1).normal(size=(300, 3))
        np.testing.assert_allclose(lookup.volume_irradiance_cpu(read, points, normals),
                                   lookup.volume_irradiance_cpu(written, points, normals), rtol=1e-5, atol=1e-6)
    # Files on other grids than the settings bake (another resolution, or one level), or of the
    # other transport's lookup, are not taken.
    other_transport = "lpv" if transport == "rays" else "rays"
    for other in ({"resolution": 10}, *({"cascades": c} for c in range(1, count)), {"transport": other_transport}):
        assert run._read_back(1, dataclasses.replace(job, settings=dataclasses.replace(job.settings, **other))) is None

    assert frames.bake_frames(scene, [1, 2], levels)["summary"] == "2 frames: 0 baked, 0 reused, 2 already up to date"
    # Without one level's file the frame is not on disk: it is written again (from frame 2).
    missing = one[-1].paths["planes" if kind == "visible" else "probes"]
    os.remove(missing)
    assert run._files_exist(2) and not run._files_exist(1)
    again = frames.bake_frames(scene, [1], levels)
    assert [(e["action"], e.get("from_frame")) for e in again["frames"]] == [("reused", 2)] and len(baked) == 1
    assert os.path.isfile(missing) and run._files_exist(1)
