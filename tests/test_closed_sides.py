"""The sides of a plane that a piece closes (visibility.closed_sides), packed beside its half
thickness (pack_anchor_w), and the fallback that keeps such a plane's test whatever side of x's
surface its anchor lies (lookup._fallback_sides)."""

import numpy as np
import pytest

from addon.engine import visibility
from addon.engine.bake import bake
from addon.engine.grid import Grid


def test_the_flags_and_the_half_thickness_read_back_from_one_float32():
    h = 0.327
    thickness = np.array([0.0, 0.0, 1e-4, 0.05, 0.15, 0.4, 0.0, 0.2])
    flags = np.array([0, 1, 2, 3, 1, 2, 3, 0])
    w = visibility.pack_anchor_w(thickness, flags, h)
    assert w.dtype == np.float32
    got_thickness, positive, negative = visibility.unpack_anchor_w(w.astype(np.float64), h)
    np.testing.assert_allclose(got_thickness, thickness, atol=1e-6)
    np.testing.assert_array_equal(positive + 2 * negative, flags)
    # an anchor saved before the flags: its w is the half thickness alone, nothing closed
    _, positive, negative = visibility.unpack_anchor_w(thickness, h)
    assert not positive.any() and not negative.any()


def test_a_slab_ceilings_inner_face_closes_its_upper_side_and_a_single_plane_does_not():
    """One dual cell; a piece that sees the probes above it (a single-plane ceiling under the sky)
    closes neither side; one that sees none of them (a slab's inner face) closes its upper side."""
    grid = Grid((0.0, 0.0, 0.0), 1.0, (2, 2, 2))
    planes = np.zeros((1, 2, 4))
    planes[0, :, :3] = (0.0, 0.0, 1.0)  # z = centre: corners 0-3 below (negative side), 4-7 above
    visibility_ = np.ones((1, 2, 8))
    visibility_[0, 1, 4:] = 0.0  # the slab's inner face: nothing above
    visibility_[0, 1, 4] = 0.5  # a little through an edge: still closed (a mean of 1/8)
    flags = visibility.closed_sides(grid, planes, visibility_)
    assert flags[0, 0] == 0
    assert flags[0, 1] == 1  # bit 0: the positive side (above)


# Sealed rooms (`python -m tools.accuracy.leaks`) that read the sunlit outside through a wall
# before the closed sides, where a point on no piece lies under a slab ceiling whose piece's anchor
# lies behind the point's own wall (inside the wall's top, or across a concave corner), so the
# fallback took the ceiling for a plane behind it: turned L plans of 15 cm slabs (1, 51: 33% and
# 34% of a wall facing the sunlit ground), turned partitions and doors of 5 and 15 cm slabs (13,
# 80; 51: 77%), a gable of 5 cm slabs (16).
CLOSED_SIDE_LEAKED_BEFORE = [("l_plan", 1, True), ("l_plan", 51, True), ("partition", 13, True), ("partition", 80, True),
                             ("door", 51, True), ("gable", 16, False)]


# Sealed rooms that read the sunlit outside through variants of the fallback that kept a trace
# (1e-5) of what a closed side's test drops, so that a point with no other probe left reads them
# (docs/accuracy.md): a point on a slab ceiling 3 mm from a turned room's corner, its probes in
# front all inside or beyond walls whose faces close them (4.3% of a wall facing the sunlit ground
# with the trace for every closed plane), and a point on a turned gable's roof slab 1 mm over the
# top face of its wall, which closes both sides (3.2% with the trace wherever x faces the closed
# side).
CLOSED_TRACE_LEAKED = [("box", 53, True), ("gable", 72, True)]


@pytest.mark.parametrize("shape, seed, rotated", CLOSED_SIDE_LEAKED_BEFORE + CLOSED_TRACE_LEAKED)
def test_a_sealed_room_under_a_slab_ceiling_stays_dark_in_its_corners(shape, seed, rotated):
    from tools.accuracy.leaks import LEAK_SHARE, sealed_room, worst_inside

    room = sealed_room(seed, False, rotated, shape)
    share, point, normal = worst_inside(room)
    assert share <= LEAK_SHARE, f"{room.describe()}: {share:.2%} at {point} (normal {normal})"


@pytest.mark.parametrize("shape, seed, rotated", CLOSED_SIDE_LEAKED_BEFORE[1:3])
def test_the_gpu_lookup_reads_the_closed_sides_as_the_cpu_does(gpu, shape, seed, rotated):
    from tools.accuracy.leaks import inner_points, sealed_room

    room = sealed_room(seed, False, rotated, shape)
    vol = bake(room.scene, room.settings)
    _, positive, negative = visibility.unpack_anchor_w(vol.anchors[:, 3], vol.grid.cell_size)
    assert positive.any() and negative.any()
    points, normals = inner_points(room)
    np.testing.assert_allclose(vol.irradiance(points, normals, backend="gpu"), vol.irradiance(points, normals), rtol=1e-3, atol=1e-5)


def _gap_over_a_closed_top(lower_radiance: float):
    """One dual cell (h = 1, centre 0) and a point x 0.05 over the plane z = 0, facing down and
    out (n = -(1, 1, 1) / sqrt 3: its probes in front are the lower corners 0, 1, 2 and the upper
    corner 4), on no piece: as on a column base's torus 1.4 cm over its plinth. Piece 0, on z = 0,
    sees nothing below it (it closes its underside) and its anchor lies behind x (so without the
    closed side the fallback leaves its test out). Piece 1, on z = 0.3, sees every probe; its
    plane test drops the upper probes, and its anchor lies behind x, so the fallback leaves its
    test out. Between them the plane tests drop every probe, so x reads the fallback. The lower corners'
    radiance is `lower_radiance`, the upper ones' 1 (band 0). Returns the volume, x and n."""
    from addon.engine import volume as volume_module

    h = 1.0
    grid = Grid((-h, -h, -h), h, (2, 2, 2))
    planes = np.zeros((2, 4, 1, 1, 1), dtype=np.float32)
    planes[:, :3, 0, 0, 0] = (0.0, 0.0, 1.0)
    planes[1, 3, 0, 0, 0] = -0.3  # s_1(c) = c_z - 0.3
    seen = np.ones((2, 8, 1, 1, 1), dtype=np.float32)
    seen[0, :4] = 0.0  # piece 0 sees none of the probes below it
    anchors = np.zeros((2, 4, 1, 1, 1), dtype=np.float32)
    anchors[0, :3, 0, 0, 0] = (0.3, 0.3, 0.0)  # behind x: n . (anchor - x) < 0
    anchors[1, :3, 0, 0, 0] = (0.4, 0.4, 0.3)  # behind x too
    flags = visibility.closed_sides(grid, planes[None, :, :, 0, 0, 0], seen[None, :, :, 0, 0, 0])[0]  # (D = 1, K, ...)
    assert list(flags) == [2, 0]  # bit 1: piece 0 closes its negative side (below); piece 1 nothing
    anchors[:, 3, 0, 0, 0] = visibility.pack_anchor_w(np.zeros(2), flags, h)
    radiance = np.zeros((3, 9, 2, 2, 2), dtype=np.float32)
    radiance[:, 0, 0] = lower_radiance  # band 0 only: E = A_0 Y_00 L_00 wherever the probes read count
    radiance[:, 0, 1] = 1.0
    vol = volume_module.LightVolume(grid=grid, radiance_sh=radiance, probe_mask=np.ones((2, 2, 2), dtype=bool), planes=planes,
                                    plane_visibility=seen, anchors=anchors)
    x = np.array([[0.0, 0.0, 0.05]])
    n = -np.ones((1, 3)) / np.sqrt(3.0)
    return vol, x, n


def test_the_probes_a_closed_side_drops_stay_out_where_another_probe_is_left():
    """The fallback keeps the upper probe in front of x, so the lower ones, 10x as bright behind
    the closed top, add nothing (a leak if they counted)."""
    from addon.engine import sh

    vol, x, n = _gap_over_a_closed_top(10.0)
    np.testing.assert_allclose(vol.irradiance(x, n), sh.IRRADIANCE_BAND[0] * sh.Y00, rtol=1e-5)


def test_the_gpu_lookup_keeps_the_probes_a_closed_side_drops_out_as_the_cpu_does(gpu):
    vol, x, n = _gap_over_a_closed_top(10.0)
    np.testing.assert_allclose(vol.irradiance(x, n, backend="gpu"), vol.irradiance(x, n), rtol=1e-3)
