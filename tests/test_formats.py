"""The bake's file formats without Blender (addon.formats): the probes and planes images, EXR
files, file names and the levels sidecar, the OpenVDB file's bytes and the file transaction.
Nothing here imports bpy; the same files read by Blender (images, the Volume object, Blender's
own openvdb) are tested in tests/blender/test_writeback.py."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from addon.engine import LightVolume, lookup, sh, visibility
from addon.engine.grid import Grid, make_grid
from addon.formats import atlas, exr, frame_files, staging, vdb
from lpv_testing import ROOT

# nx != ny != nz, several z slices, an origin off the integers (as in tests/blender/test_writeback.py).
GRID = Grid(origin=(-1.0, -0.8, -0.2), cell_size=0.25, dims=(10, 7, 5))


def smooth_volume(grid: Grid = GRID, seed: int = 0, scale: float = 1.0) -> LightVolume:
    """A smooth, non-trivial 'offset' light volume (the 'lpv' transport's kind): per colour a
    positive band 0 with low-frequency variation and a band-1 vector up to 0.4 of it, given as
    radiance and converted back to the intensity SH that transport accumulates
    (tests/blender/test_writeback.py's smooth_volume)."""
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


def wall_triangles(grid: Grid) -> np.ndarray:
    """A floor and two crossing walls through the grid's box (T, 3, 3)."""
    lo, hi = np.array(grid.origin), np.array(grid.upper)
    mid = 0.5 * (lo + hi)
    quads = [
        [(lo[0], lo[1], mid[2] - 0.3 * (hi[2] - lo[2])), (hi[0], lo[1], mid[2] - 0.3 * (hi[2] - lo[2])),
         (hi[0], hi[1], mid[2] - 0.3 * (hi[2] - lo[2])), (lo[0], hi[1], mid[2] - 0.3 * (hi[2] - lo[2]))],
        [(mid[0] + 0.07, lo[1], lo[2]), (mid[0] + 0.07, hi[1], lo[2]), (mid[0] + 0.07, hi[1], hi[2]), (mid[0] + 0.07, lo[1], hi[2])],
        [(lo[0], mid[1] - 0.11, lo[2]), (hi[0], mid[1] - 0.11, hi[2]), (hi[0], mid[1] - 0.11, hi[2] + 1.0), (lo[0], mid[1] - 0.11, lo[2] + 1.0)],
    ]
    triangles = []
    for a, b, c, d in quads:
        triangles += [(a, b, c), (a, c, d)]
    return np.array(triangles, dtype=np.float64)


def visible_volume(grid: Grid = GRID, seed: int = 0) -> LightVolume:
    """A 'visible' light volume (the 'rays' transport's kind): the probe mask, planes and pieces
    (with Embree: their traced visibility and anchors) of walls through the grid
    (visibility.analyse), random SH9 radiance on every probe (traced or not)."""
    surfaces = visibility.analyse(wall_triangles(grid), grid)
    assert surfaces.probe_mask.any() and not surfaces.probe_mask.all() and np.any(surfaces.planes[1] != 0.0)
    radiance = np.random.default_rng(seed).uniform(-1.0, 1.0, (3, 9) + grid.shape_zyx).astype(np.float32)
    radiance[:, 0] += 2.0
    return LightVolume(grid, radiance, probe_mask=surfaces.probe_mask, planes=surfaces.planes, lookup="visible",
                       plane_visibility=surfaces.plane_visibility, anchors=surfaces.anchors)


def cascaded_volume(count: int = 3, kind=smooth_volume) -> LightVolume:
    """`count` levels about the same centre, each with twice the box and cell size of the last."""
    grids = [GRID]
    for _ in range(1, count):
        lower, upper = np.array(grids[-1].origin), np.array(grids[-1].upper)
        centre, size = 0.5 * (lower + upper), upper - lower
        grids.append(make_grid(centre - size, centre + size, tuple(grids[-1].dims)))
    levels = [kind(g, seed=k) for k, g in enumerate(grids)]
    finest = levels[0]
    finest.cascades = levels[1:]
    return finest


def mixed_volume() -> LightVolume:
    """Three levels: 'visible', 'offset', 'visible' without planes or mask."""
    volume = cascaded_volume(3, visible_volume)
    volume.cascades[0] = smooth_volume(volume.cascades[0].grid, seed=4)
    bare = volume.cascades[1]
    volume.cascades[1] = LightVolume(bare.grid, bare.radiance_sh, lookup="visible")
    return volume


def assert_same_level(read: LightVolume, level: LightVolume) -> None:
    """Bit for bit: grid, lookup, radiance SH, probe mask and planes."""
    assert read.grid == level.grid and read.lookup == level.lookup
    np.testing.assert_array_equal(read.radiance_sh, level.radiance_sh)
    assert read.radiance_sh.dtype == np.float32
    for name in ("probe_mask", "planes"):
        a, b = getattr(read, name), getattr(level, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a, b, err_msg=name)


# --- the layer's boundaries ------------------------------------------------------------------------


def test_formats_import_without_bpy_and_the_engine_never_imports_them():
    code = ("import sys; sys.modules['bpy'] = None\n"  # any import of bpy fails
            "import addon.engine, addon.engine.bake, addon.engine.volume\n"
            "print(any(m.startswith('addon.formats') for m in sys.modules))\n"
            "import addon.formats, addon.formats.atlas, addon.formats.exr, addon.formats.vdb\n"
            "import addon.formats.frame_files, addon.formats.staging\n"
            "print(any(m.startswith('addon.blender') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_no_formats_module_imports_bpy_or_the_blender_side_and_no_engine_module_imports_formats():
    for path in (ROOT / "addon" / "formats").rglob("*.py"):
        text = path.read_text()
        assert "import bpy" not in text and "from bpy" not in text, path
        assert "from ..blender" not in text and "from .. import blender" not in text and "from addon.blender" not in text, path
    for path in (ROOT / "addon" / "engine").rglob("*.py"):
        text = path.read_text()
        assert "from ..formats" not in text and "from .. import formats" not in text and "addon.formats" not in text, path


# --- images ----------------------------------------------------------------------------------------


def _tiles_repeat_their_edges(page: np.ndarray, layout: atlas.AtlasLayout) -> None:
    for z in range(layout.nz):
        x0, y0 = layout.tile_corner(z)
        tile = page[y0 : y0 + layout.tile_height, x0 : x0 + layout.tile_width]
        np.testing.assert_array_equal(tile[0, 1:-1], tile[1, 1:-1])
        np.testing.assert_array_equal(tile[-1, 1:-1], tile[-2, 1:-1])
        np.testing.assert_array_equal(tile[:, 0], tile[:, 1])
        np.testing.assert_array_equal(tile[:, -1], tile[:, -2])


def test_probes_and_planes_images_round_trip_with_gutters():
    volume = visible_volume()
    probes, planes = frame_files.level_layouts(volume)
    image = atlas.probes_image(volume.radiance_sh, volume.probe_mask, probes)
    assert image.shape == (probes.height, probes.width, 4) and image.dtype == np.float32
    radiance, mask = atlas.volume_from_probes(image, probes)
    np.testing.assert_array_equal(radiance, volume.radiance_sh)
    np.testing.assert_array_equal(mask, volume.probe_mask)
    plane_image = atlas.planes_image(volume.planes, planes, volume.plane_visibility, volume.anchors)
    read_planes, read_visibility, read_anchors = atlas.planes_from_image(plane_image, planes, volume.planes.shape[0])
    np.testing.assert_array_equal(read_planes, volume.planes)
    if volume.plane_visibility is not None:  # the pieces' pages: 4 K pages in all
        assert planes.pages == 4 * volume.planes.shape[0]
        np.testing.assert_array_equal(read_visibility, volume.plane_visibility)
        np.testing.assert_array_equal(read_anchors, volume.anchors)
    # Without the pieces, K pages and nothing else read back.
    bare = atlas.PagedLayout.planes(volume.grid, volume.planes.shape[0])
    assert atlas.planes_from_image(atlas.planes_image(volume.planes, bare), bare, volume.planes.shape[0])[1:] == (None, None)
    for layout, picture in ((probes, image), (planes, plane_image)):
        for j in range(layout.pages):
            x0, y0 = layout.page_corner(j)
            _tiles_repeat_their_edges(picture[y0 : y0 + layout.page.height, x0 : x0 + layout.page.width], layout.page)
    # Without a mask every probe's alpha is 1.
    radiance, mask = atlas.volume_from_probes(atlas.probes_image(volume.radiance_sh, None, probes), probes)
    assert mask.all()
    with pytest.raises(ValueError, match="the probes image is"):
        atlas.volume_from_probes(image[:-1], probes)


@pytest.mark.parametrize("dims", [(10, 7, 5), (4, 4, 1), (3, 9, 13), (16, 16, 16), (1, 1, 7), (2, 1, 1)])
def test_image_layout_places_every_texel_and_channel(dims):
    """Probes: 9 pages in 3 x 3 (page j at column j % 3, row j // 3 from the bottom), each the
    grid's slice atlas: tile s at column s % columns, row s // columns from the bottom, texel
    (x, y) one texel in from the tile's corner; RGB = coefficient j of the three colours, A = 1
    except page 0's A = the mask. Planes: K pages in 2 x 2 on the dual grid's slice atlas, RGBA =
    (nx, ny, nz, d). Unused tiles stay 0. The images are bottom-up views of top-down arrays (what
    EXR scanlines take)."""
    grid = Grid((0.0, 0.0, 0.0), 0.5, dims)
    rng = np.random.default_rng(1)
    probes = atlas.PagedLayout.probes(grid)
    page = probes.page
    nx, ny, nz = dims
    assert (page.nx, page.ny, page.nz) == dims and (probes.pages, probes.page_columns, probes.page_rows) == (9, 3, 3)
    assert page.columns * page.rows >= nz > (page.rows - 1) * page.columns
    assert (page.width, page.height) == (page.columns * (nx + 2), page.rows * (ny + 2))
    assert (probes.width, probes.height) == (3 * page.width, 3 * page.height)
    radiance = rng.uniform(-1.0, 1.0, (3, 9, nz, ny, nx)).astype(np.float32)
    mask = rng.uniform(size=(nz, ny, nx)) < 0.5
    image = atlas.probes_image(radiance, mask, probes)
    assert image[::-1].flags.c_contiguous
    used = np.zeros(image.shape[:2], dtype=bool)
    for j in range(9):
        px, py = probes.page_corner(j)
        assert (px, py) == ((j % 3) * page.width, (j // 3) * page.height)
        assert probes.page_offset(j) == pytest.approx(((j % 3) / 3, (j // 3) / 3))
        for z in range(nz):
            x0, y0 = page.tile_corner(z)
            x0, y0 = x0 + px, y0 + py
            texels = image[y0 + 1 : y0 + 1 + ny, x0 + 1 : x0 + 1 + nx]
            for colour in range(3):
                np.testing.assert_array_equal(texels[..., colour], radiance[colour, j, z])
            np.testing.assert_array_equal(texels[..., 3], mask[z] if j == 0 else 1.0)
            used[y0 : y0 + ny + 2, x0 : x0 + nx + 2] = True
    assert not np.any(image[~used])

    planes_layout = atlas.PagedLayout.planes(grid, 4)
    dual = tuple(max(n - 1, 1) for n in dims)
    assert (planes_layout.page.nx, planes_layout.page.ny, planes_layout.page.nz) == dual
    assert (planes_layout.page_columns, planes_layout.page_rows) == (2, 2)
    planes = rng.uniform(-1.0, 1.0, (4, 4) + dual[::-1]).astype(np.float32)
    image = atlas.planes_image(planes, planes_layout)
    for k in range(4):
        px, py = planes_layout.page_corner(k)
        assert (px, py) == ((k % 2) * planes_layout.page.width, (k // 2) * planes_layout.page.height)
        for z in range(dual[2]):
            x0, y0 = planes_layout.page.tile_corner(z)
            texels = image[py + y0 + 1 : py + y0 + 1 + dual[1], px + x0 + 1 : px + x0 + 1 + dual[0]]
            for channel in range(4):
                np.testing.assert_array_equal(texels[..., channel], planes[k, channel, z])


def test_sh_bands_says_which_bands_hold_light():
    volume = smooth_volume()
    assert atlas.sh_bands(volume.radiance_sh) == 2  # the 'lpv' transport has no band 2
    assert atlas.sh_bands(visible_volume().radiance_sh) == 3
    assert atlas.sh_bands(np.zeros((3, 9, 1, 1, 1), dtype=np.float32)) == 1
    # The incident radiance of an 'lpv' volume: band 0 scaled, band 1 scaled and negated.
    scale = lookup.irradiance_scale(volume.grid)
    np.testing.assert_allclose(volume.radiance_sh[:, 0], volume.intensity_sh[:, 0] * scale, rtol=1e-6)
    np.testing.assert_allclose(volume.radiance_sh[:, 1:4], -volume.intensity_sh[:, 1:4] * scale, rtol=1e-6)


# --- EXR -------------------------------------------------------------------------------------------


def test_exr_round_trip_is_exact_uncompressed_and_top_down_on_disk(tmp_path):
    volume = smooth_volume()
    layout = atlas.PagedLayout.probes(GRID)
    image = atlas.probes_image(volume.radiance_sh, None, layout)
    path = str(tmp_path / "probes.exr")
    exr.write_exr(path, image)
    back = exr.read_exr(path)
    assert back.dtype == np.float32 and back.shape == (layout.height, layout.width, 4)
    np.testing.assert_array_equal(back, image)
    with OpenEXR.File(path) as raw:  # EXR scanlines run top to bottom: row 0 is the image's top row
        assert raw.header()["compression"] == OpenEXR.NO_COMPRESSION
        pixels = raw.channels()["RGBA"].pixels
        assert pixels.dtype == np.float32
        np.testing.assert_array_equal(pixels, image[::-1])
    # Any (height, width, 4) array, not only a view from probes_image.
    plain = np.arange(2 * 3 * 4, dtype=np.float64).reshape(2, 3, 4)
    exr.write_exr(path, plain)
    np.testing.assert_array_equal(exr.read_exr(path), plain.astype(np.float32))


def test_exr_write_failures_are_os_errors(tmp_path):
    path = str(tmp_path / "missing" / "probes.exr")
    with pytest.raises(OSError, match="could not write .*probes.exr"):
        exr.write_exr(path, np.zeros((2, 2, 4), dtype=np.float32))


# --- file names and the levels sidecar ------------------------------------------------------------


def test_file_names():
    assert frame_files.level_file_names(7, 0) == {"probes": "lpv_probes_0007.exr", "planes": "lpv_planes_0007.exr"}
    assert frame_files.level_file_names(12, 2) == {"probes": "lpv_probes_l2_0012.exr", "planes": "lpv_planes_l2_0012.exr"}
    assert frame_files.levels_file_name(3) == "lpv_levels_0003.json"
    assert frame_files.vdb_file_name(3, 5) == "lpv_volume_g5_0003.vdb"
    assert frame_files.frame_file_names(7, 0) == {"probes": "lpv_probes_0007.exr", "planes": "lpv_planes_0007.exr",
                                                  "levels": "lpv_levels_0007.json", "volume": "lpv_volume_g0_0007.vdb"}
    names = frame_files.frame_file_names(1, 2, levels=3)
    assert names == {**frame_files.level_file_names(1, 0),
                     **{f"{kind}_l{k}": n for k in (1, 2) for kind, n in frame_files.level_file_names(1, k).items()},
                     "levels": "lpv_levels_0001.json", "volume": "lpv_volume_g2_0001.vdb"}
    # The frame number stays the last digits (Blender's image sequences replace those).
    assert all(os.path.splitext(n)[0].endswith("_0001") for n in names.values())
    assert frame_files.level_file_names(12345, 0)["probes"] == "lpv_probes_12345.exr"
    assert frame_files.level_images(visible_volume()) == ("probes", "planes")
    assert frame_files.level_images(smooth_volume()) == ("probes",)


def test_stale_level_files_are_the_frames_images_not_kept(tmp_path):
    for name in ["lpv_probes_0004.exr", "lpv_planes_0004.exr", "lpv_probes_l1_0004.exr", "lpv_planes_l1_0004.exr",
                 "lpv_probes_l2_0004.exr", "lpv_r_0004.exr", "lpv_g_l1_0004.exr", "lpv_probes_l2_0005.exr",
                 "lpv_x_l2_0004.exr", "lpv_probes_l2_0004.exr.1.tmp", "lpv_levels_0004.json", "lpv_volume_g1_0004.vdb"]:
        (tmp_path / name).write_bytes(b"")
    keep = {"lpv_probes_0004.exr", "lpv_planes_0004.exr", "lpv_probes_l1_0004.exr"}
    found = frame_files.stale_level_files(str(tmp_path), 4, keep)
    assert found == [str(tmp_path / n) for n in ("lpv_g_l1_0004.exr", "lpv_planes_l1_0004.exr", "lpv_probes_l2_0004.exr",
                                                  "lpv_r_0004.exr")]
    assert len(frame_files.stale_level_files(str(tmp_path), 5, set())) == 1


def write_frame(directory, frame: int, volume: LightVolume) -> None:
    """The frame's images and sidecar as write_back writes them."""
    for k, level in enumerate(volume.levels):
        probes, planes = frame_files.level_layouts(level)
        names = frame_files.level_file_names(frame, k)
        exr.write_exr(os.path.join(directory, names["probes"]), atlas.probes_image(level.radiance_sh, level.probe_mask, probes))
        if planes is not None:
            exr.write_exr(os.path.join(directory, names["planes"]),
                          atlas.planes_image(level.planes, planes, level.plane_visibility, level.anchors))
    path = os.path.join(directory, frame_files.levels_file_name(frame))
    frame_files.write_levels_file(path, frame_files.levels_record(frame, volume.levels))


def test_levels_record_describes_every_level():
    volume = mixed_volume()
    record = frame_files.levels_record(5, volume.levels)
    assert record["format"] == frame_files.LEVELS_FORMAT and record["frame"] == 5 and len(record["levels"]) == 3
    expected = [("visible", True, 3, True), ("offset", False, 2, False), ("visible", False, 3, False)]
    for k, (entry, level, (kind, mask, bands, planes)) in enumerate(zip(record["levels"], volume.levels, expected)):
        assert entry["level"] == k and Grid.from_json(entry["grid"]) == level.grid
        assert (entry["lookup"], entry["probe_mask"], entry["bands"]) == (kind, mask, bands)
        assert entry["probes"] == atlas.PagedLayout.probes(level.grid).to_json()
        page = atlas.AtlasLayout.for_grid(level.grid)
        assert entry["probes"]["page"] == {"nx": page.nx, "ny": page.ny, "nz": page.nz, "columns": page.columns, "rows": page.rows}
        assert (entry["probes"]["width"], entry["probes"]["height"]) == (3 * page.width, 3 * page.height)
        names = frame_files.level_file_names(5, k)
        if planes:
            assert entry["planes"] == atlas.PagedLayout.planes(level.grid, 4, pieces=level.plane_visibility is not None).to_json()
            assert entry["plane_count"] == 4
            assert entry["files"] == names
        else:
            assert entry["planes"] is None and entry["files"] == {"probes": names["probes"]}
    json.dumps(record)  # plain JSON


@pytest.mark.parametrize("make", [visible_volume, smooth_volume, mixed_volume], ids=["visible", "offset", "mixed cascade"])
def test_a_frame_reads_back_every_level_bit_for_bit(tmp_path, make):
    volume = make()
    write_frame(str(tmp_path), 2, volume)
    levels = frame_files.frame_levels(str(tmp_path), 2)
    assert len(levels) == len(volume.levels)
    for k, (read, level) in enumerate(zip(levels, volume.levels)):
        assert read.grid == level.grid and read.lookup == level.lookup and read.probes == atlas.PagedLayout.probes(level.grid)
        names = frame_files.level_file_names(2, k)
        assert read.paths == {kind: str(tmp_path / names[kind]) for kind in frame_files.level_images(level)}
        back = frame_files.read_level(read)
        assert_same_level(back, level)
        points = np.random.default_rng(k).uniform(level.grid.origin, level.grid.upper, (200, 3))
        normals = np.random.default_rng(k + 1).normal(size=(200, 3))
        np.testing.assert_allclose(lookup.volume_irradiance_cpu(back, points, normals),
                                   lookup.volume_irradiance_cpu(level, points, normals), rtol=1e-5, atol=1e-6)
    assert frame_files.frame_levels(str(tmp_path), 3) is None  # no sidecar: not on disk


def _rewrite_sidecar(path, change):
    with open(path, encoding="utf-8") as f:
        record = json.load(f)
    change(record)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(record, f)


@pytest.mark.parametrize("change", [
    lambda r: r.update(format=1),
    lambda r: r.update(frame=3),
    lambda r: r.update(levels=[]),
    lambda r: r["levels"][1].update(level=2),
    lambda r: r["levels"][0]["probes"]["page"].update(columns=99),
    lambda r: r["levels"][0]["planes"].update(width=1),
    lambda r: r["levels"][0].update(lookup="nearest"),
    lambda r: r["levels"][0].update(lookup="offset"),
    lambda r: r["levels"][0]["files"].pop("planes"),
    lambda r: r["levels"][0].pop("files"),
    lambda r: r["levels"][0]["grid"].pop("dims"),
], ids=["format", "frame", "no levels", "level index", "probes layout", "planes layout", "lookup", "planes without visibility",
        "planes file", "files", "grid"])
def test_a_sidecar_that_does_not_describe_the_frame_reads_as_missing(tmp_path, change):
    volume = cascaded_volume(2, visible_volume)
    volume.cascades[0] = smooth_volume(volume.cascades[0].grid)
    write_frame(str(tmp_path), 1, volume)
    path = tmp_path / frame_files.levels_file_name(1)
    assert frame_files.frame_levels(str(tmp_path), 1) is not None
    _rewrite_sidecar(path, change)
    assert frame_files.frame_levels(str(tmp_path), 1) is None


def test_an_unreadable_sidecar_reads_as_missing_and_paths_stay_in_the_folder(tmp_path):
    write_frame(str(tmp_path), 1, smooth_volume())
    path = tmp_path / frame_files.levels_file_name(1)
    _rewrite_sidecar(path, lambda r: r["levels"][0]["files"].update(probes="/elsewhere/lpv_probes_0001.exr"))
    assert frame_files.frame_levels(str(tmp_path), 1)[0].paths["probes"] == str(tmp_path / "lpv_probes_0001.exr")
    path.write_text("{ not json")
    assert frame_files.frame_levels(str(tmp_path), 1) is None


def test_read_level_refuses_an_image_of_another_size(tmp_path):
    write_frame(str(tmp_path), 1, visible_volume())
    level = frame_files.frame_levels(str(tmp_path), 1)[0]
    exr.write_exr(level.paths["planes"], np.zeros((3, 5, 4), dtype=np.float32))
    with pytest.raises(ValueError, match=r"lpv_planes_0001.exr is 5 x 3, the level's image is"):
        frame_files.read_level(level)


# --- the OpenVDB file ------------------------------------------------------------------------------


def _string(data: bytes, at: int) -> tuple[str, int]:
    (length,) = struct.unpack_from("<I", data, at)
    return data[at + 4 : at + 4 + length].decode(), at + 4 + length


def _bits(data: bytes, at: int, count: int) -> tuple[np.ndarray, int]:
    size = count // 8
    return np.unpackbits(np.frombuffer(data, np.uint8, size, at), bitorder="little").astype(bool), at + size


def read_vdb(path: str) -> dict:
    """An independent reader of the layout VdbWriter's docstring gives (no compression, active
    mask only): the file header and, per grid, its type, metadata, transform and dense values
    [x, y, z] over the leaves' voxels, with the offsets checked against where things are."""
    data = open(path, "rb").read()
    magic, version, major, minor, has_offsets = struct.unpack_from("<qIIIb", data, 0)
    uuid_text = data[21:57].decode()
    file_metadata, count = struct.unpack_from("<Ii", data, 57)
    at = 65
    result = {"header": (magic, version, major, minor, has_offsets, file_metadata), "uuid": uuid_text, "grids": {}}
    for _ in range(count):
        name, at = _string(data, at)
        kind, at = _string(data, at)
        parent, at = _string(data, at)
        grid_start, buffers_start, end = struct.unpack_from("<3q", data, at)
        at += 24
        assert at == grid_start
        (compression, entries), at = struct.unpack_from("<II", data, at), at + 8
        metadata = {}
        for _ in range(entries):
            key, at = _string(data, at)
            kind_of_value, at = _string(data, at)
            (size,) = struct.unpack_from("<I", data, at)
            metadata[key] = (kind_of_value, data[at + 4 : at + 4 + size])
            at += 4 + size
        map_type, at = _string(data, at)
        transform = struct.unpack_from("<18d", data, at)
        at += 18 * 8
        buffers, background, tiles, children, *origin = struct.unpack_from("<ifII3i", data, at)
        at += struct.calcsize("<ifII3i")
        assert (buffers, background, tiles, children, origin) == (1, 0.0, 0, 1, [0, 0, 0])
        upper_children, at = _bits(data, at, 32**3)
        upper_values, at = _bits(data, at, 32**3)
        assert not upper_values.any() and data[at] == 0
        at += 1
        leaves = []  # (x, y, z) origin of each leaf, in file order
        for u in np.flatnonzero(upper_children):
            lower_origin = np.array([u >> 10, (u >> 5) & 31, u & 31]) * 128
            lower_children, at = _bits(data, at, 16**3)
            lower_values, at = _bits(data, at, 16**3)
            assert not lower_values.any() and data[at] == 0
            at += 1
            for leaf in np.flatnonzero(lower_children):
                leaf_origin = lower_origin + np.array([leaf >> 8, (leaf >> 4) & 15, leaf & 15]) * 8
                mask, at = _bits(data, at, 512)
                leaves.append((leaf_origin, mask))
        assert at == buffers_start
        extent = np.max([o for o, _ in leaves], axis=0) + 8
        values = np.full(extent, np.nan, dtype=np.float32)
        active = np.zeros(extent, dtype=bool)
        for leaf_origin, mask in leaves:
            buffer_mask, at = _bits(data, at, 512)
            assert np.array_equal(buffer_mask, mask) and data[at] == 6  # io::NO_MASK_AND_ALL_VALS
            x, y, z = leaf_origin
            values[x : x + 8, y : y + 8, z : z + 8] = np.frombuffer(data, "<f4", 512, at + 1).reshape(8, 8, 8)
            active[x : x + 8, y : y + 8, z : z + 8] = mask.reshape(8, 8, 8)
            at += 1 + 512 * 4
        assert at == end
        result["grids"][name] = {"type": kind, "parent": parent, "compression": compression, "metadata": metadata,
                                 "map": map_type, "transform": transform, "values": values, "active": active}
    assert at == len(data)
    return result


# 130 > 128 cells along x: two 4-level VDB nodes; 5 and 9: leaves only partly inside the grid.
@pytest.mark.parametrize("dims", [(8, 16, 8), (130, 5, 9)])
def test_vdb_bytes_hold_the_radiance_sh(tmp_path, dims):
    """Every grid holds its colour and band 0-1 SH coefficient of the radiance SH at voxel (i, j, k) = cell
    (i, j, k) bit for bit (0 outside the grid, and only the grid's voxels active), 'density' the
    luminance of L00 * Y00; the header, metadata and transform are what OpenVDB 12 writes
    (tests/blender/test_writeback.py reads the same files with Blender's openvdb)."""
    grid = Grid((-1.0, 0.5, -0.25), 0.2, dims)
    radiance = visible_volume(grid).radiance_sh
    path = str(tmp_path / "volume.vdb")
    names = vdb.write_vdb(path, radiance, grid)
    expected = {f"{colour}_{coefficient}": radiance[c, k] for c, colour in enumerate(vdb.COLOURS)
                for k, coefficient in enumerate(vdb.SH_GRID_NAMES)}
    assert names == ["density"] + list(expected)
    read = read_vdb(path)
    assert read["header"] == (0x56444220, 224, 12, 0, 1, 0)
    assert len(read["uuid"]) == 36 and read["uuid"] == read["uuid"].upper()
    assert list(read["grids"]) == names
    nx, ny, nz = dims
    inside = np.zeros(read["grids"]["density"]["values"].shape, dtype=bool)
    inside[:nx, :ny, :nz] = True
    size = grid.cell_size
    translation = [o + 0.5 * size for o in grid.origin]
    for name, g in read["grids"].items():
        assert (g["type"], g["parent"], g["compression"], g["map"]) == ("Tree_float_5_4_3", "", 2, "UniformScaleTranslateMap")
        np.testing.assert_allclose(g["transform"], translation + [size] * 6 + [1 / size] * 3 + [1 / size**2] * 3 + [0.5 / size] * 3)
        assert np.array_equal(g["active"], inside)
        assert not np.any(g["values"][~inside])
        metadata = g["metadata"]
        assert list(metadata) == sorted(metadata)
        assert metadata["name"] == ("string", name.encode())
        assert metadata["file_compression"] == ("string", b"active values")
        assert metadata["file_bbox_min"] == ("vec3i", struct.pack("<3i", 0, 0, 0))
        assert metadata["file_bbox_max"] == ("vec3i", struct.pack("<3i", nx - 1, ny - 1, nz - 1))
        assert metadata["file_voxel_count"] == ("int64", struct.pack("<q", nx * ny * nz))
        assert metadata["file_mem_bytes"][0] == "int64"
    for name, values in expected.items():
        np.testing.assert_array_equal(read["grids"][name]["values"][:nx, :ny, :nz], values.transpose(2, 1, 0), err_msg=name)
    density = sum(w * sh.Y00 * radiance[c, 0].astype(np.float64) for c, w in enumerate(vdb.REC709_LUMINANCE))
    np.testing.assert_allclose(read["grids"]["density"]["values"][:nx, :ny, :nz], density.transpose(2, 1, 0), rtol=1e-6)


def test_vdb_files_differ_only_in_their_uuid(tmp_path):
    grid = Grid((0.0, 0.0, 0.0), 0.5, (9, 3, 4))
    radiance = smooth_volume(grid).radiance_sh
    first, second = (tmp_path / "a.vdb"), (tmp_path / "b.vdb")
    vdb.write_vdb(str(first), radiance, grid)
    vdb.write_vdb(str(second), radiance, grid)
    a, b = first.read_bytes(), second.read_bytes()
    assert a[21:57] != b[21:57] and a[:21] + a[57:] == b[:21] + b[57:]


def test_vdb_writer_refuses_a_grid_wider_than_one_upper_node():
    with pytest.raises(ValueError, match="wider than one 5-level VDB node"):
        vdb.VdbWriter(Grid((0.0, 0.0, 0.0), 1.0, (4097, 1, 1)))


# --- the file transaction --------------------------------------------------------------------------


def _write(text: str):
    def write(path: str) -> None:
        with open(path, "w") as f:
            f.write(text)

    return write


def _folder(directory) -> dict:
    return {os.path.relpath(os.path.join(root, name), directory): open(os.path.join(root, name)).read()
            for root, _, names in os.walk(directory) for name in names}


def test_staged_files_commit(tmp_path):
    (tmp_path / "old.txt").write_text("old")
    (tmp_path / "obsolete.txt").write_text("obsolete")
    (tmp_path / "moved.txt").write_text("moved")
    files = staging.StagedFiles()
    files.make_directory(str(tmp_path / "new" / "deeper"))
    files.stage(str(tmp_path / "old.txt"), _write("new contents"))
    files.stage(str(tmp_path / "new" / "deeper" / "a.txt"), _write("a"))
    assert (tmp_path / "old.txt").read_text() == "old"  # staged, not yet in place
    files.place()
    files.move(str(tmp_path / "moved.txt"), str(tmp_path / "renamed.txt"))
    files.delete_on_commit(str(tmp_path / "obsolete.txt"))
    files.delete_on_commit(str(tmp_path / "never there.txt"))
    files.commit()
    assert _folder(tmp_path) == {"old.txt": "new contents", os.path.join("new", "deeper", "a.txt"): "a", "renamed.txt": "moved"}


def test_staged_files_rollback_after_place_puts_everything_back(tmp_path):
    (tmp_path / "old.txt").write_text("old")
    (tmp_path / "obsolete.txt").write_text("obsolete")
    (tmp_path / "moved.txt").write_text("moved")
    before = _folder(tmp_path)
    files = staging.StagedFiles()
    files.make_directory(str(tmp_path / "new" / "deeper"))
    files.stage(str(tmp_path / "old.txt"), _write("new contents"))
    files.stage(str(tmp_path / "new" / "deeper" / "a.txt"), _write("a"))
    files.place()
    files.move(str(tmp_path / "moved.txt"), str(tmp_path / "renamed.txt"))
    files.delete_on_commit(str(tmp_path / "obsolete.txt"))
    files.rollback()
    assert _folder(tmp_path) == before
    assert sorted(os.listdir(tmp_path)) == ["moved.txt", "obsolete.txt", "old.txt"]  # the new folders are gone


def test_staged_files_rollback_of_a_failed_stage_removes_the_temporaries(tmp_path):
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "old.txt").write_text("old")
    files = staging.StagedFiles()
    files.make_directory(str(tmp_path / "keep"))  # exists: not created, so not removed
    files.stage(str(tmp_path / "keep" / "old.txt"), _write("new"))

    def half_written(path: str) -> None:
        _write("half")(path)
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        files.stage(str(tmp_path / "keep" / "b.txt"), half_written)
    files.rollback()
    assert _folder(tmp_path) == {os.path.join("keep", "old.txt"): "old"}


def test_staged_files_rollback_keeps_a_created_folder_that_is_not_empty(tmp_path):
    files = staging.StagedFiles()
    files.make_directory(str(tmp_path / "made"))
    (tmp_path / "made" / "someone else's.txt").write_text("x")
    files.rollback()
    assert _folder(tmp_path) == {os.path.join("made", "someone else's.txt"): "x"}
