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


@pytest.mark.parametrize("shape, seed, rotated", CLOSED_SIDE_LEAKED_BEFORE)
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
