"""The 'rays' transport against exact answers: an infinite sunlit floor, a floor-wall corner
against the polygon form factor, sealed boxes on sunlit ground (no light may enter, whatever the
wall thickness), and bounces in a closed box.

Exact values. A floor of albedo rho under a zenith sun of strength S has the radiance rho S / pi.
A receiver with unit normal n at x sees a polygon of uniform radiance L with the irradiance
E = L / 2 * sum_i beta_i (n . g_i) (Lambert's formula: beta_i the angle the polygon's edge i subtends
at x, g_i the unit normal of the plane through x and that edge), the polygon clipped to the
receiver's front half-space first. An infinite floor seen from a vertical receiver is a half-plane
filling half its hemisphere: E = rho S / 2; from an upward receiver on the floor: 0."""

from __future__ import annotations

import math

import numpy as np
import pytest

from addon.engine import SceneData, Settings, Sun, bake
from lpv_testing import box, quad, window_room

pytest.importorskip("embreex")

ALBEDO, SUN = 0.5, 2.0
ZENITH = Sun((0.0, 0.0, -1.0), (SUN, SUN, SUN))


def polygon_irradiance(points: np.ndarray, normals: np.ndarray, polygon: np.ndarray, radiance: float) -> np.ndarray:
    """Lambert's polygon formula (module docstring) for each point, the polygon (V, 3) convex and
    lying in front of every point's surface (the caller clips)."""
    out = np.zeros(len(points))
    for k, (x, n) in enumerate(zip(points, normals)):
        r = polygon - x
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        total = 0.0
        for i in range(len(r)):
            a, b = r[i], r[(i + 1) % len(r)]
            cross = np.cross(a, b)
            length = np.linalg.norm(cross)
            if length < 1e-15:
                continue
            beta = math.atan2(length, float(a @ b))
            total += beta * float(n @ (cross / length))
        out[k] = 0.5 * radiance * abs(total)
    return out


def test_polygon_formula_matches_the_square_form_factor():
    # A square of side a seen from height z above its centre: rho S 4 F(A, A), A = a / (2 z).
    a, z = 2.0, 0.7
    big = a / (2 * z)
    corner = (big / math.sqrt(1 + big * big) * math.atan(big / math.sqrt(1 + big * big))) * 2 / (2 * math.pi)
    square = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    e = polygon_irradiance(np.array([[0, 0, z]]), np.array([[0, 0, -1.0]]), square, 1.0)
    assert e[0] == pytest.approx(math.pi * 4 * corner, rel=1e-9)


def infinite_floor() -> SceneData:
    """A 2 km floor at z = 0: from a 4 m volume at its centre it is a half-space to 0.1%."""
    tris = quad((-1000, -1000, 0), (2000, 0, 0), (0, 2000, 0))
    return SceneData(tris, np.full((len(tris), 3), ALBEDO, np.float32), ZENITH)


@pytest.mark.parametrize("resolution", [16, 32, 64])
def test_infinite_floor_does_not_light_itself_and_lights_a_wall_by_half(resolution):
    bounds = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0))
    vol = bake(infinite_floor(), Settings(transport="rays", resolution=resolution, bounds=bounds, rays=512, backend="cpu"))
    rng = np.random.default_rng(resolution)
    on_floor = np.column_stack([rng.uniform(-1.8, 1.8, (50, 2)), np.zeros(50)])
    up = vol.irradiance(on_floor, np.tile([0.0, 0.0, 1.0], (50, 1)))
    assert np.max(up) <= 0.01 * ALBEDO * SUN, np.max(up) / (ALBEDO * SUN)
    # Vertical receivers near the floor (where probes are traced: the floor's dual cells), facing
    # any horizontal direction.
    heights = rng.uniform(0.01, 1.4, 50) * vol.grid.cell_size
    angle = rng.uniform(0, 2 * math.pi, 50)
    points = np.column_stack([rng.uniform(-1.8, 1.8, (50, 2)), heights])
    normals = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(50)])
    side = vol.irradiance(points, normals)
    np.testing.assert_allclose(side, ALBEDO * SUN / 2, rtol=0.05)



def prism(centre, radius: float, height: float, sides: int) -> np.ndarray:
    """A closed vertical prism of `sides` faces round (x, y) = centre, z in [0, height]."""
    angles = np.linspace(0.0, 2 * math.pi, sides + 1)
    ring = np.column_stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)])
    tris = []
    for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:]):
        tris += [[(x0, y0, 0), (x1, y1, 0), (x1, y1, height)], [(x0, y0, 0), (x1, y1, height), (x0, y0, height)]]
        tris.append([(centre[0], centre[1], height), (x0, y0, height), (x1, y1, height)])
    return np.asarray(tris, dtype=np.float32)


def column_on_the_floor(resolution: int):
    """The column test's bake, and points on the column's side with their normals."""
    bounds = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0))
    h = 4.0 / resolution
    radius = 0.3 * h
    tris = np.concatenate([infinite_floor().triangles, prism((0.03 * h, -0.02 * h), radius, 1.5, 24)])
    scene = SceneData(tris, np.full((len(tris), 3), ALBEDO, np.float32), ZENITH)
    vol = bake(scene, Settings(transport="rays", resolution=resolution, bounds=bounds, rays=512, backend="cpu"))
    rng = np.random.default_rng(resolution)
    angle = rng.uniform(0.0, 2 * math.pi, 60)
    normals = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(60)])
    # On the side, a little outside the faces (the circle's chords lie inside it), from a cell
    # above the floor (nearer, the floor's corner with the column is a concave contact) to 1.3 m.
    points = np.column_stack([0.03 * h + radius * normals[:, 0], -0.02 * h + radius * normals[:, 1], rng.uniform(h, 1.3, 60)])
    return vol, points, normals


@pytest.mark.parametrize("resolution", [16, 32])
def test_a_column_thinner_than_a_cell_reads_the_floor_on_every_side(resolution):
    """A round column 0.6 cells across standing on the infinite sunlit floor under a zenith sun:
    its side is convex, so every point on it sees the floor's half-plane, rho S / 2 (its footprint,
    the one shadow, lies behind the tangent plane). Its 24 faces are more planes than a dual cell
    keeps pieces of, and the tangent planes of the faces beside a point's own drop every probe
    round it; the lookup then reads the probes in front of the point (lookup.py). Before it did,
    these points read 0."""
    vol, points, normals = column_on_the_floor(resolution)
    side = vol.irradiance(points, normals)[:, 0]
    np.testing.assert_allclose(np.median(side), ALBEDO * SUN / 2, rtol=0.05)
    assert side.min() >= 0.7 * ALBEDO * SUN / 2, side.min() / (ALBEDO * SUN / 2)


def test_the_gpu_lookup_reads_the_column_as_the_cpu_does(gpu):
    """The fallback to the probes in front (lookup.py) in probe_lookup.glsl: the same light."""
    vol, points, normals = column_on_the_floor(16)
    np.testing.assert_allclose(vol.irradiance(points, normals, backend="gpu"), vol.irradiance(points, normals), rtol=1e-3, atol=1e-5)

def floor_and_wall(resolution: int):
    """A 4 x 4 m floor (y in [0, 4]) lit from the zenith and an unlit 2 m wall along its y = 0 edge,
    facing +y: the wall receives the floor's light only."""
    floor = quad((-2, 0, 0), (4, 0, 0), (0, 4, 0))
    wall = quad((-2, 0, 0), (0, 0, 2), (4, 0, 0))
    tris = np.concatenate([floor, wall])
    scene = SceneData(tris, np.full((len(tris), 3), ALBEDO, np.float32), ZENITH)
    bounds = ((-2.0, 0.0, 0.0), (2.0, 4.0, 2.0))
    return scene, bake(scene, Settings(transport="rays", resolution=resolution, bounds=bounds, rays=1024, backend="cpu"))


@pytest.mark.parametrize("resolution", [16, 32])
def test_floor_wall_corner_matches_the_form_factor(resolution):
    scene, vol = floor_and_wall(resolution)
    h = vol.grid.cell_size
    rng = np.random.default_rng(7)
    # Wall receivers more than a cell above the floor and from the wall's side edges.
    x = rng.uniform(-2 + h, 2 - h, 40)
    z = rng.uniform(h, 2 - h, 40)
    points = np.column_stack([x, np.zeros(40), z])
    normals = np.tile([0.0, 1.0, 0.0], (40, 1))
    floor = np.array([[-2, 0, 0], [2, 0, 0], [2, 4, 0], [-2, 4, 0]], float)
    exact = polygon_irradiance(points, normals, floor, ALBEDO * SUN / math.pi)
    got = vol.irradiance(points, normals)[:, 0]
    np.testing.assert_allclose(got, exact, rtol=0.05)


def sealed_box(thickness: float):
    """A closed 2 m box standing on a sunlit 40 m ground, lit by a low sun from the side: single
    planes (thickness 0) or slabs `thickness` thick. Returns the scene and receivers inside on
    every inner face and outside on the lit walls."""
    parts = [quad((-20, -20, 0), (40, 0, 0), (0, 40, 0))]
    if thickness == 0.0:
        parts.append(box((-1, -1, 0), (1, 1, 2)))
    else:
        t = thickness
        for lo, hi in (((-1, -1, 0), (1, 1, t)), ((-1, -1, 2 - t), (1, 1, 2)),
                       ((-1, -1, 0), (-1 + t, 1, 2)), ((1 - t, -1, 0), (1, 1, 2)),
                       ((-1, -1, 0), (1, -1 + t, 2)), ((-1, 1 - t, 0), (1, 1, 2))):
            parts.append(box(lo, hi))
    tris = np.concatenate(parts)
    scene = SceneData(tris, np.full((len(tris), 3), 0.6, np.float32), Sun((0.6, 0.3, -0.5), (3.0, 3.0, 3.0)))
    inset = thickness + 1e-3
    rng = np.random.default_rng(3)
    inside, inside_n = [], []
    for axis in range(3):
        for side in (-1, 1):
            p = rng.uniform(-0.9, 0.9, (10, 3))
            p[:, 2] = rng.uniform(0.1, 1.9, 10)
            p[:, axis] = side * (1 - inset) if axis < 2 else (inset if side < 0 else 2 - inset)
            n = np.zeros((10, 3))
            n[:, axis] = -side
            inside.append(p)
            inside_n.append(n)
    outside = np.column_stack([np.full(20, -1.0 - 1e-3), rng.uniform(-0.9, 0.9, 20), rng.uniform(0.1, 1.9, 20)])
    outside_n = np.tile([-1.0, 0.0, 0.0], (20, 1))
    return scene, np.concatenate(inside), np.concatenate(inside_n), outside, outside_n


@pytest.mark.parametrize("thickness_cells, resolution, bounces", [(0.0, 16, 1), (0.1, 16, 1), (0.0, 32, 1), (0.1, 32, 1), (0.0, 16, 3)])
def test_sealed_box_stays_dark_inside(thickness_cells, resolution, bounces):
    """With bounces the later ones read the bounce before them on the surfaces: at the box's
    corners too (surface_light.INSET), where reading it on the walls' own edges let the outside in."""
    bounds = ((-1.5, -1.5, 0.0), (1.5, 1.5, 2.5))
    cell = 3.0 / resolution
    scene, inside, inside_n, outside, outside_n = sealed_box(thickness_cells * cell)
    vol = bake(scene, Settings(transport="rays", resolution=resolution, bounds=bounds, rays=64, backend="cpu", bounces=bounces))
    assert vol.stats["bounces"] == bounces
    outer = vol.irradiance(outside, outside_n)
    inner = vol.irradiance(inside, inside_n)
    assert outer.mean() > 0.3  # the ground lights the outer wall
    assert inner.max() <= 0.01 * outer.mean(), inner.max() / outer.mean()


def test_closed_box_bounces_sum_to_the_geometric_series():
    """A closed box of albedo rho lit from inside by a sunlit patch: every bounce of the light in
    the box reflects rho of what it receives, so bounce k carries rho^(k-1) of the first bounce's
    flux (to the extent the box is closed and uniform): the bounces' light sums to the series."""
    rho = 0.5
    scene = _skylit_box(rho)
    settings = Settings(transport="rays", resolution=16, bounds=((-1, -1, 0), (1, 1, 2)), rays=128, backend="cpu", bounces=4)
    vol = bake(scene, settings)
    flux = [sum(b) for b in vol.stats["bounce_flux"]]
    ratios = [flux[k + 1] / flux[k] for k in range(len(flux) - 1)]
    # Later bounces lose what escapes through the 0.2 x 0.2 m hole (1% of the box's surface).
    for r in ratios[1:]:
        assert r == pytest.approx(rho, rel=0.1), ratios


def test_traced_corner_visibility_reads_as_the_baked_pieces_on_a_plain_wall():
    """tools.accuracy.limits reads the probes with segments traced from each point to its corner
    probes (the lookup's corner_visibility) to measure what the baked visibility loses. On the lit
    outer wall of the sealed box (single planes) the baked pieces are exact, so both read the same
    light; with every segment blocked a point reads 0 (shut off from its probes, as on a piece)."""
    from addon.engine import lookup
    from tools.accuracy.limits import traced_corner_visibility

    scene, _, _, points, normals = sealed_box(0.0)
    vol = bake(scene, Settings(transport="rays", resolution=16, bounds=((-1.5, -1.5, 0.0), (1.5, 1.5, 2.5)), rays=64, backend="cpu"))
    seen = traced_corner_visibility(scene, vol.grid, points, normals)
    assert seen.min() == 0.0 and seen.max() == 1.0  # the probes inside the box are cut off, those outside are not

    def read(visibility):
        return lookup.volume_irradiance_cpu(vol, points, normals, corner_visibility=visibility)[:, 0]

    baked = vol.irradiance(points, normals)[:, 0]
    assert baked.min() > 0.0
    np.testing.assert_allclose(read(seen), baked, rtol=0.01)
    assert np.all(read(np.zeros_like(seen)) == 0.0)


def test_a_point_just_off_its_surface_beside_a_single_plane_wall_reads_no_light_through_it():
    """A point on a ceiling 1-3 cm from a single-plane wall with sunlit ground outside, and the
    same point 1-6 mm under the ceiling (a curved or displaced surface is off its plane by as
    much): both count as on the ceiling's piece and read the same light. Before the lookup left
    the piece's own plane out of its side tests (lookup.py, g_jk), the point 1 mm off read 0.90
    W/m^2 of the sunlit outside through the wall against 0.24 on the ceiling."""
    scene = window_room()
    vol = bake(scene, Settings(transport="rays", resolution=16, bounds=((-0.5, -0.5, -0.2), (4.5, 4.5, 2.7)), rays=128, backend="cpu"))
    ys = np.linspace(1.2, 2.8, 9)
    on_ceiling = None
    for off in (0.0, 1e-3, 3e-3, 6e-3):
        points = np.array([[x, y, 2.5 - off] for x in (0.01, 0.02, 0.03) for y in ys])
        light = vol.irradiance(points, np.tile([0.0, 0.0, -1.0], (len(points), 1)))[:, 0]
        if on_ceiling is None:
            on_ceiling = light
            assert 0.0 < light.max() < 0.4  # the room's light by the lintel, not the outside's (about 1 W/m^2)
        np.testing.assert_allclose(light, on_ceiling, rtol=0.05, err_msg=f"{off} m under the ceiling")


def window_room_floor(resolution):
    """window_room baked at `resolution` in a box 0.5 m round the room (None: Settings' default,
    32 cells along the 40 m ground: 1.29 m cells), and points on its floor (N, 3) with their up normals, denser within 8 cm of the walls."""
    size = {} if resolution is None else dict(resolution=resolution, bounds=((-0.5, -0.5, -0.2), (4.5, 4.5, 2.7)))
    vol = bake(window_room(), Settings(transport="rays", rays=128, backend="cpu", **size))
    near = np.array([0.005, 0.01, 0.02, 0.03, 0.05, 0.08])
    t = np.concatenate([near, np.linspace(0.1, 3.9, 20), 4.0 - near])
    x, y = np.meshgrid(t, t)
    floor = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    return vol, floor, np.tile([0.0, 0.0, 1.0], (len(floor), 1))


@pytest.mark.parametrize("resolution", [16, 24, 32, None])
def test_the_floor_of_a_room_of_single_planes_reads_no_light_from_the_sunlit_ground_outside_its_corners(resolution):
    """window_room's floor gets no one-bounce light (the sun lights only the floor and the ground;
    the floor sees the walls, the ceiling and the sky through the window), and its walls are
    single planes with the sunlit ground 1 mm under the floor outside them. Everywhere on the floor,
    out to 5 mm from the walls and in the corners, it reads at most 2% of what the outer face of
    the opening wall reads, at 16^3, 24^3, 32^3 and 1.29 m cells. Seen failing before
    each of three mends (lookup.py, visibility._pieces): at 16^3 0.09 W/m^2 in the corner by the
    opening (a piece's own plane counted a little in its side tests), at 32^3 0.23 (the floor and
    ground pieces took every slot of the corner's dual cell and the walls' planes were gone; then
    the inner floor's piece was dropped and the plane tests let the probes outside through within
    2 tolerances of the wall), at 1.29 m cells 0.17 along the whole opening wall (5 mm from it the
    point counted 22% as on the ground's piece outside); the outer wall reads 0.45. With the
    add-on's defaults (settings.PLANNED, 0.16 m cells) the floor read 0.27 in a corner."""
    vol, floor, up = window_room_floor(resolution)
    light = vol.irradiance(floor, up)[:, 0]
    outer_wall = vol.irradiance(np.array([[-0.01, 2.0, 0.4]]), np.array([[-1.0, 0.0, 0.0]]))[0, 0]
    assert outer_wall > 0.3
    worst = int(np.argmax(light))
    assert light[worst] <= 0.02 * outer_wall, f"{light[worst]:.3f} W/m^2 at {floor[worst, :2]} (outer wall {outer_wall:.3f})"


@pytest.mark.parametrize("resolution", [32, None])
def test_the_gpu_lookup_reads_the_room_corners_as_the_cpu_does(gpu, resolution):
    """The side tests of the floor test above (the plane tests' sharp ramp for a plane x's surface
    crosses, g_jk's first tolerance) in probe_lookup.glsl: the same light."""
    vol, floor, up = window_room_floor(resolution)
    np.testing.assert_allclose(vol.irradiance(floor, up, backend="gpu"), vol.irradiance(floor, up), rtol=1e-3, atol=1e-5)


# Sealed rooms of tools.accuracy.leaks that read the outside through a wall before the mends named
# in visibility.py and lookup.py (each seed is one kind of leak: single planes on ground 1 mm
# under the floor, 5 and 15 cm slab walls as overlapping boxes, ground 2 cm under, a piece that drew
# no visibility sample).
LEAKED_BEFORE = [0, 5, 7, 19, 41, 69, 84, 147, 150, 279]


@pytest.mark.parametrize("seed", LEAKED_BEFORE)
def test_a_sealed_room_stays_dark_out_to_its_corners(seed):
    """Every point inside, on a grid down to 2 mm from the edges and corners, reads at most 1% of
    what a wall facing the sunlit ground gets (the exact light inside is 0). Before: 2% to 126%."""
    from tools.accuracy.leaks import LEAK_SHARE, sealed_room, worst_inside

    room = sealed_room(seed)
    share, point, normal = worst_inside(room)
    assert share <= LEAK_SHARE, f"{room.describe()}: {share:.2%} at {point} (normal {normal})"


# Sealed rooms turned about the vertical (`leaks --rotated`) that leaked before the fallback's
# plane tests (lookup.py's f_i), anchors cleared of the planes crossing their piece's
# (visibility._clear_of_crossing_planes: 67 and 91) and
# probes.ON_SURFACE at 1e-4 cells (23: a probe 0.1 mm inside a wall saw through it): single planes
# and 5 and 15 cm slabs, 3.6-254% of the outer wall's light inside before.
TURNED_LEAKED_BEFORE = [0, 5, 18, 19, 23, 29, 51, 67, 91]


@pytest.mark.parametrize("seed", TURNED_LEAKED_BEFORE)
def test_a_turned_sealed_room_stays_dark_out_to_its_corners(seed):
    """As above, with the room turned 3-87 degrees about the vertical, so that no wall lies along
    the cells' faces and the dual cells of its corners hold more pieces than they keep."""
    from tools.accuracy.leaks import LEAK_SHARE, sealed_room, worst_inside

    room = sealed_room(seed, rotated=True)
    share, point, normal = worst_inside(room)
    assert share <= LEAK_SHARE, f"{room.describe()}: {share:.2%} at {point} (normal {normal})"


# Sealed rooms beside a lit one (`leaks --shape partition|door`) that read the lit room or the
# sunlit outside through a wall before the rules of slots.py, each one kind (planned: the add-on's
# defaults): an inner slab wall dropped for the outer wall's faces (41, 25), a ceiling that lost
# all its pieces (26), a wall's plane moved towards a door leaf merged with it (door 17), a buried
# piece kept for its plane (turned 19), at the add-on's defaults (partition 0). 1.7-107% of a
# wall facing the sunlit ground before.
BESIDE_A_LIT_ROOM_LEAKED_BEFORE = [("partition", 41, False, False), ("partition", 25, False, False), ("partition", 26, False, False),
                                   ("door", 17, False, False), ("partition", 19, True, False), ("partition", 0, False, True)]


@pytest.mark.parametrize("shape, seed, rotated, planned", BESIDE_A_LIT_ROOM_LEAKED_BEFORE)
def test_a_sealed_room_beside_a_lit_one_stays_dark(shape, seed, rotated, planned):
    """The sealed room reads at most 1% of a wall facing the sunlit ground, out to 2 mm from its
    corners, while the lit room next door, behind one wall, holds its light."""
    from tools.accuracy.leaks import LEAK_SHARE, lit_room_light, sealed_room, worst_inside

    room = sealed_room(seed, planned, rotated, shape)
    vol = bake(room.scene, room.settings)
    share, point, normal = worst_inside(room, vol)
    assert share <= LEAK_SHARE, f"{room.describe()}: {share:.2%} at {point} (normal {normal})"
    assert lit_room_light(room, vol) > 0.02


# Sealed rooms of single planes under a gable roof (`leaks --shape gable`) whose ridge read the
# sunlit outside before lookup.ON_PIECE_FACING: a point within a tolerance of both slopes counted
# as on both pieces, and the other slope's piece sees the probes over the roof from its outer
# side (288%, 204% and 163% of a wall facing the sunlit ground; slopes 10-20 degrees).
UNDER_A_RIDGE_LEAKED_BEFORE = [8, 39, 63]


@pytest.mark.parametrize("seed", UNDER_A_RIDGE_LEAKED_BEFORE)
def test_a_sealed_room_under_a_shallow_gable_roof_stays_dark_up_to_its_ridge(seed):
    from tools.accuracy.leaks import LEAK_SHARE, sealed_room, worst_inside

    room = sealed_room(seed, shape="gable")
    share, point, normal = worst_inside(room)
    assert share <= LEAK_SHARE, f"{room.describe()}: {share:.2%} at {point} (normal {normal})"


def test_the_gpu_lookup_reads_a_gable_ridge_as_the_cpu_does(gpu):
    """lookup.ON_PIECE_FACING in probe_lookup.glsl: the same light under the ridge."""
    from tools.accuracy.leaks import inner_points, sealed_room

    room = sealed_room(UNDER_A_RIDGE_LEAKED_BEFORE[0], shape="gable")
    vol = bake(room.scene, room.settings)
    points, normals = inner_points(room)
    np.testing.assert_allclose(vol.irradiance(points, normals, backend="gpu"), vol.irradiance(points, normals), rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("seed", [5, 51])
def test_the_gpu_lookup_reads_the_turned_rooms_as_the_cpu_does(gpu, seed):
    """The fallback's plane tests and the sharp g_jk in probe_lookup.glsl: the same light inside
    the turned rooms, on single planes (5) and 15 cm slabs (51)."""
    from tools.accuracy.leaks import inner_points, sealed_room

    room = sealed_room(seed, rotated=True)
    vol = bake(room.scene, room.settings)
    points, normals = inner_points(room)
    np.testing.assert_allclose(vol.irradiance(points, normals, backend="gpu"), vol.irradiance(points, normals), rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 84])
def test_the_gpu_lookup_reads_the_sealed_rooms_as_the_cpu_does(gpu, seed):
    """The pieces' half thickness (slab walls' two faces as one piece, a floor slab over the
    ground) in probe_lookup.glsl: the same light inside and outside the room."""
    from tools.accuracy.leaks import inner_points, sealed_room

    room = sealed_room(seed)
    assert room.thickness > 0.0
    vol = bake(room.scene, room.settings)
    assert np.any(vol.anchors[:, 3] > 0.0)
    points, normals = inner_points(room)
    outside = np.column_stack([np.full(50, room.inner_lower[0] - room.thickness - 1e-3), np.linspace(room.inner_lower[1], room.inner_upper[1], 50),
                               np.linspace(0.1, room.inner_upper[2], 50)])
    points, normals = np.concatenate([points, outside]), np.concatenate([normals, np.tile([-1.0, 0.0, 0.0], (50, 1))])
    np.testing.assert_allclose(vol.irradiance(points, normals, backend="gpu"), vol.irradiance(points, normals), rtol=1e-3, atol=1e-5)


def test_emulated_sparse_level_reads_and_counts_only_the_flagged_cells():
    """tools.accuracy.limits emulates a sparse finer level with a whole finer bake: points in a
    flagged dual cell of the coarse level read the finer one, and the probes counted are the
    finer bake's at the corners of its dual cells inside the flagged cells; refinement_flags takes
    its share of the cells holding surfaces, those where pieces meet first. All flagged: every
    point, and every traced probe; none: nothing; the box's wall-ceiling edge (two pieces meet
    there): the cells where the count of pieces says so, and only probes near them."""
    from addon.engine.refine import pieces_per_dual_cell, refinement_flags
    from addon.engine.visibility import dual_cell
    from tools.accuracy.limits import emulated_sparse_level

    scene, _, _, points, normals = sealed_box(0.0)
    bounds = ((-1.5, -1.5, 0.0), (1.5, 1.5, 2.5))
    coarse = bake(scene, Settings(transport="rays", resolution=16, bounds=bounds, rays=16, backend="cpu"))
    fine = bake(scene, Settings(transport="rays", resolution=32, bounds=bounds, rays=16, backend="cpu"))
    pieces = pieces_per_dual_cell(coarse)
    every = np.ones(pieces.shape, dtype=bool)
    reads_fine, probes = emulated_sparse_level(coarse, fine, points, every)
    assert reads_fine.all() and probes == np.count_nonzero(fine.probe_mask)
    reads_fine, probes = emulated_sparse_level(coarse, fine, points, ~every)
    assert not reads_fine.any() and probes == 0
    edges = pieces >= 2
    assert 0 < np.count_nonzero(edges) < np.count_nonzero(pieces)  # where walls meet, not along a plain wall
    reads_fine, probes = emulated_sparse_level(coarse, fine, points, edges)
    cells = dual_cell(coarse.grid, points)
    np.testing.assert_array_equal(reads_fine, edges[cells[:, 2], cells[:, 1], cells[:, 0]])
    # A coarse dual cell spans about 2 fine cells per axis: at most 4^3 probes of the finer grid each.
    assert 0 < probes <= 64 * np.count_nonzero(edges) and probes < np.count_nonzero(fine.probe_mask)
    # The tool's choice: a share of the cells holding surfaces, those where pieces meet first.
    flags = refinement_flags(coarse, 0.5)
    assert np.count_nonzero(flags) == int(0.5 * np.count_nonzero(pieces)) and not np.any(flags & (pieces == 0))
    assert np.all(flags[edges]) if np.count_nonzero(edges) <= np.count_nonzero(flags) else np.all(edges[flags])


def _skylit_box(rho: float) -> SceneData:
    """test_closed_box_bounces_sum_to_the_geometric_series's box with its 0.2 m hole in the lid."""
    walls = box((-1, -1, 0), (1, 1, 2))
    walls = walls[~np.isclose(walls[:, :, 2], 2.0).all(axis=1)]
    lid = [quad((-1, -1, 2), (2, 0, 0), (0, 0.9, 0)), quad((-1, 0.1, 2), (2, 0, 0), (0, 0.9, 0)),
           quad((-1, -0.1, 2), (0.9, 0, 0), (0, 0.2, 0)), quad((0.1, -0.1, 2), (0.9, 0, 0), (0, 0.2, 0))]
    tris = np.concatenate([walls] + lid)
    return SceneData(tris, np.full((len(tris), 3), rho, np.float32), ZENITH)


@pytest.mark.parametrize("moved, expected", [(0.0, 4), (0.5, 6)])
def test_bounces_auto_goes_past_four_only_while_the_tail_moves(monkeypatch, moved, expected):
    """Bounces 'auto' (rays): from bounce 4 on it stops once the geometric tail has settled
    (bounce.tail_unsettled under 1% of the light), else it gathers on, to at most 6
    (planner.MOST_AUTO_BOUNCES); the white box keeps gaining more than the 2% threshold, so only
    the tail's rule stops it. The plan says why."""
    import sys

    from addon.engine import bounce, planner

    calls = []

    def unsettled(*args):
        calls.append(len(args))
        return moved

    monkeypatch.setattr(bounce, "tail_unsettled", unsettled)
    settings = Settings(transport="rays", resolution=8, bounds=((-1, -1, 0), (1, 1, 2)), rays=32, backend="cpu", bounces="auto")
    vol = bake(_skylit_box(0.8), settings)
    assert planner.MAX_AUTO_BOUNCES == 4 and planner.MOST_AUTO_BOUNCES == 6
    assert vol.stats["bounces"] == expected and len(calls) == expected - 3
    why = next(d for d in vol.stats["plan"] if d["decision"] == "bounces")["reason"]
    assert ("settled, the last one gathered" in why) == (expected == 4) and ("MOST_AUTO_BOUNCES" in why) == (expected == 6), why
    assert sys.modules["addon.engine.bake"].bounce is bounce


@pytest.mark.parametrize("rho", [0.5, 0.8])
def test_closed_box_with_a_uniform_source_gives_the_geometric_series_bounce_by_bounce(rho):
    """A closed box of albedo rho filled with uniform radiance L (the known source): every wall
    receives E = pi L and sends back rho E / pi = rho L, so bounce k + 1 is rho^k L at every probe,
    and the bounces sum to L (1 - rho^K) / (1 - rho). Each bounce is gathered once from the one
    before it alone (the bake's loop: the probes' rays meet the walls, the previous level's lookup
    gives their irradiance), so the test fails if the lookup misses or double-counts light, if the
    reflectance is not rho / pi, or if a bounce adds a previous one again."""
    from addon.engine import probes, sh, visibility
    from addon.engine.bake import probe_level
    from addon.engine.bounce import bounce_tail
    from addon.engine.grid import grid_for

    bounds = ((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0))
    tris = box(*bounds)
    scene = SceneData(tris, np.full((len(tris), 3), rho, np.float32), ZENITH)
    grid = grid_for(scene.bounds(), bounds, 10)
    surfaces = visibility.first_pass(tris, grid).finish()
    mask = surfaces.probe_mask
    band0 = 4.0 * math.pi * sh.Y00  # the band-0 coefficient of uniform radiance 1: its integral against Y00
    source = np.zeros((3, 9) + grid.shape_zyx, dtype=np.float32)
    source[:, 0][:, mask] = band0  # L = 1 W m^-2 sr^-1 at every probe, no direction
    bounces, total = [source], source.astype(np.float64)
    for _ in range(4):
        result = probes.gather_cpu(scene, grid, mask, 64, previous=probe_level(grid, surfaces, bounces[-1]))
        bounces.append(result.radiance_sh)
        total += result.radiance_sh
    for k, radiance in enumerate(bounces):
        at_probes = radiance[:, 0][:, mask] / band0  # (3, probes): the mean radiance at each probe
        assert at_probes.min() == pytest.approx(rho**k, rel=0.02) and at_probes.max() == pytest.approx(rho**k, rel=0.02), k
    series = (1.0 - rho**5) / (1.0 - rho)
    assert (total[:, 0][:, mask] / band0).mean() == pytest.approx(series, rel=0.02)
    # bounces 'auto' closes the series after the last bounce gathered with its geometric tail.
    tail, _ = bounce_tail(bounces[-2], bounces[-1], scene.albedo.max(axis=0))
    assert ((total + tail)[:, 0][:, mask] / band0).mean() == pytest.approx(1.0 / (1.0 - rho), rel=0.02)


def surface_points(scene: SceneData, bounds, count: int, seed: int = 0):
    """Random points on the triangles inside `bounds` (area-weighted), a small step off the
    surface along the winding normal (the sample scenes' triangles face the space they bound)."""
    rng = np.random.default_rng(seed)
    v = scene.triangles.astype(np.float64)
    cross = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    lo, hi = (np.asarray(b, float) for b in bounds)
    inside = np.all(v.min(axis=1) >= lo - 1e-6, axis=1) & np.all(v.max(axis=1) <= hi + 1e-6, axis=1) & (area > 0)
    pick = rng.choice(np.flatnonzero(inside), count, p=area[inside] / area[inside].sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    points = v[pick, 0] * (1 - s)[:, None] + v[pick, 1] * (s * (1 - r2))[:, None] + v[pick, 2] * (s * r2)[:, None]
    normals = cross[pick] / (2 * area[pick, None])
    return points, normals


@pytest.mark.parametrize("name", ["cornell_open", "window_room", "courtyard"])
def test_error_falls_with_resolution_on_the_sample_scenes(name):
    """Against the exact one-bounce irradiance at points on the scene's surfaces (no grid:
    probes.point_irradiance_cpu, checked above against the polygon formula), the relative RMSE
    falls at each step 16^3 -> 32^3 -> 64^3 (the classic LPV's rose)."""
    from addon.engine import probes
    from sample_scenes import procedural

    sample = procedural.load(name)
    points, normals = surface_points(sample.scene, sample.bounds, 400)
    exact = probes.point_irradiance_cpu(sample.scene, points, normals, 2048).astype(np.float64)
    errors = []
    for resolution in (16, 32, 64):
        vol = bake(sample.scene, Settings(transport="rays", resolution=resolution, bounds=sample.bounds, rays=256, backend="cpu"))
        e = vol.irradiance(points, normals).astype(np.float64)
        errors.append(math.sqrt(np.mean((e - exact) ** 2)) / math.sqrt(np.mean(exact**2)))
    print(f"\n{name}: relative RMSE at 16, 32, 64 cells: " + ", ".join(f"{100 * e:.1f}%" for e in errors))
    assert errors[0] > errors[1] > errors[2], errors
