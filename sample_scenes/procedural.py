"""The sample scenes as plain geometry: triangles in metres (Z up), per-triangle linear albedo, a
sun, a camera and the bake bounds. No bpy: the main job renders these directly, and a Blender
build script can turn the same triangles into meshes.

Every quad is built as two triangles whose normal is edge_u x edge_v, so the winding says which
side a surface faces (walls face into the space they bound). Large quads are tiled into pieces no
longer than MAX_TILE_EDGE, which keeps the meshes pleasant to edit in Blender and gives a renderer
vertices to interpolate over; the engine itself treats every triangle as two-sided.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from addon.engine import SceneData, Sun
from addon.engine.settings import Bounds

MAX_TILE_EDGE = 1.5  # metres

WHITE = (0.73, 0.73, 0.73)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.09)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera looking from `position` at `target`; `fov_deg` is the vertical field of
    view; the image is `width` x `height` pixels."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 50.0
    width: int = 320
    height: int = 240


@dataclass(frozen=True)
class SampleScene:
    name: str
    scene: SceneData
    camera: Camera
    bounds: Bounds  # the light volume's box: the geometry whose bounce light matters


def sun_from_angles(elevation_deg: float, azimuth_deg: float, irradiance) -> Sun:
    """A sun `elevation_deg` above the horizon whose light travels towards compass azimuth
    `azimuth_deg` (0 = +X, 90 = +Y)."""
    elevation, azimuth = math.radians(elevation_deg), math.radians(azimuth_deg)
    horizontal = math.cos(elevation)
    travel = (horizontal * math.cos(azimuth), horizontal * math.sin(azimuth), -math.sin(elevation))
    return Sun(direction=travel, irradiance=tuple(irradiance))


class MeshBuilder:
    """Collects triangles and their albedo."""

    def __init__(self) -> None:
        self._triangles: list[np.ndarray] = []
        self._albedo: list[np.ndarray] = []

    def quad(self, corner, edge_u, edge_v, albedo) -> None:
        """The parallelogram corner + s edge_u + t edge_v (s, t in [0, 1]), facing edge_u x edge_v,
        tiled so that no tile edge exceeds MAX_TILE_EDGE."""
        corner, edge_u, edge_v = (np.asarray(a, dtype=np.float64) for a in (corner, edge_u, edge_v))
        nu = max(1, math.ceil(np.linalg.norm(edge_u) / MAX_TILE_EDGE - 1e-9))
        nv = max(1, math.ceil(np.linalg.norm(edge_v) / MAX_TILE_EDGE - 1e-9))
        s, t = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        tile_corner = corner + (s.reshape(-1, 1) / nu) * edge_u + (t.reshape(-1, 1) / nv) * edge_v
        du, dv = edge_u / nu, edge_v / nv
        first = np.stack([tile_corner, tile_corner + du, tile_corner + du + dv], axis=1)
        second = np.stack([tile_corner, tile_corner + du + dv, tile_corner + dv], axis=1)
        triangles = np.concatenate([first, second])
        self._triangles.append(triangles)
        self._albedo.append(np.broadcast_to(np.asarray(albedo, dtype=np.float64), (len(triangles), 3)))

    def quad_with_hole(self, corner, edge_u, edge_v, hole_u, hole_v, albedo) -> None:
        """The quad of `quad` with the rectangle hole_u x hole_v cut out; hole_u = (s0, s1) and
        hole_v = (t0, t1) are distances in metres along edge_u and edge_v from the corner. Built
        from the up to four strips around the hole: below and above it across the full width,
        left and right of it between them."""
        corner, edge_u, edge_v = (np.asarray(a, dtype=np.float64) for a in (corner, edge_u, edge_v))
        length_u, length_v = np.linalg.norm(edge_u), np.linalg.norm(edge_v)
        unit_u, unit_v = edge_u / length_u, edge_v / length_v
        (s0, s1), (t0, t1) = hole_u, hole_v
        if not (0.0 <= s0 < s1 <= length_u and 0.0 <= t0 < t1 <= length_v):
            raise ValueError("the hole must lie inside the quad")
        strips = [  # (s_start, s_end, t_start, t_end)
            (0.0, length_u, 0.0, t0),
            (0.0, length_u, t1, length_v),
            (0.0, s0, t0, t1),
            (s1, length_u, t0, t1),
        ]
        for sa, sb, ta, tb in strips:
            if sb - sa > 1e-9 and tb - ta > 1e-9:
                self.quad(corner + sa * unit_u + ta * unit_v, (sb - sa) * unit_u, (tb - ta) * unit_v, albedo)

    def box(self, centre_xy, size, yaw_deg, albedo, base_z: float = 0.0, top: bool = True, bottom: bool = False) -> None:
        """A box standing on z = base_z, turned yaw_deg about Z, faces pointing outwards. It has no
        bottom face: it stands on a floor, where a bottom could never be seen or lit. `top=False`
        leaves the lid off too (for a box whose top another surface already covers); `bottom=True`
        adds the bottom face, for a box held up in the air (a beam, a handrail)."""
        yaw = math.radians(yaw_deg)
        axis_x = np.array([math.cos(yaw), math.sin(yaw), 0.0]) * size[0]
        axis_y = np.array([-math.sin(yaw), math.cos(yaw), 0.0]) * size[1]
        height = np.array([0.0, 0.0, size[2]])
        low = np.array([centre_xy[0], centre_xy[1], base_z]) - 0.5 * axis_x - 0.5 * axis_y
        # Walk round the base counter-clockwise (seen from above): each side then faces out as
        # side_edge x height.
        base_corners = [low, low + axis_x, low + axis_x + axis_y, low + axis_y]
        for start, end in zip(base_corners, base_corners[1:] + base_corners[:1]):
            self.quad(start, end - start, height, albedo)
        if top:
            self.quad(low + height, axis_x, axis_y, albedo)
        if bottom:
            self.quad(low, axis_y, axis_x, albedo)

    def surface(self, points, albedo) -> None:
        """The grid of quads between neighbouring points of `points` (..., nu + 1, nv + 1, 3): a
        curved surface sampled along two parameters u and v (any leading axes are a batch of such
        grids). Each cell is two triangles facing d/du x d/dv, as `quad`'s tiles face
        edge_u x edge_v. Cells that collapse (at a pole, or the axis of a lathe) lose their
        degenerate triangle. The caller samples finely enough that cells stay below MAX_TILE_EDGE."""
        points = np.asarray(points, dtype=np.float64)
        points = points.reshape((-1,) + points.shape[-3:])
        a, b = points[:, :-1, :-1], points[:, 1:, :-1]
        c, d = points[:, 1:, 1:], points[:, :-1, 1:]
        triangles = np.concatenate([np.stack([a, b, c], axis=-2).reshape(-1, 3, 3), np.stack([a, c, d], axis=-2).reshape(-1, 3, 3)])
        doubled_area = np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)
        triangles = triangles[doubled_area > 1e-12]
        self._triangles.append(triangles)
        self._albedo.append(np.broadcast_to(np.asarray(albedo, dtype=np.float64), (len(triangles), 3)))

    def lathe(self, centres, profile, segments: int, albedo, base_z=0.0) -> None:
        """Surfaces of revolution about vertical axes through `centres` (N, 2) (x, y), one for
        each, their height measured from `base_z` (a number, or one per centre). `profile` (K, 2) is
        the (radius, height) polyline swept round the axis; walked counter-clockwise round the
        solid's cross-section (up its outside, inwards over its top), the surface faces out of
        the solid: a cylinder's side is [(r, z0), (r, z1)], its lid [(r, z1), (0, z1)]."""
        centres = np.atleast_2d(np.asarray(centres, dtype=np.float64))
        base_z = np.broadcast_to(np.asarray(base_z, dtype=np.float64), (len(centres),))
        profile = np.asarray(profile, dtype=np.float64)
        angle = np.linspace(0.0, 2.0 * math.pi, segments + 1)
        cos, sin = np.cos(angle), np.sin(angle)
        cos[-1], sin[-1] = cos[0], sin[0]  # the seam closes exactly
        radius, height = profile[:, 0], profile[:, 1]
        points = np.empty((len(centres), segments + 1, len(profile), 3))
        points[..., 0] = centres[:, 0, None, None] + cos[None, :, None] * radius[None, None, :]
        points[..., 1] = centres[:, 1, None, None] + sin[None, :, None] * radius[None, None, :]
        points[..., 2] = base_z[:, None, None] + height[None, None, :]
        self.surface(points, albedo)

    def build(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.concatenate(self._triangles).astype(np.float32),
            np.concatenate(self._albedo).astype(np.float32),
        )


ALL_WALLS = ("-x", "+x", "-y", "+y")


def _room_shell(mesh: MeshBuilder, origin, size, albedo, *, floor=True, ceiling=True, walls=ALL_WALLS, window=None) -> None:
    """The inward-facing floor, ceiling and walls of the box origin + [0, sx] x [0, sy] x [0, sz].
    `albedo` maps "floor", "ceiling" and each wall to a colour; a wall is named by the axis its
    outside lies along. `window` = (wall, hole_u, hole_v) cuts a hole in that wall: hole_u is the
    span in metres along the wall's edge_u from its frame corner (below), hole_v the span in
    height."""
    sx, sy, sz = size
    # corner, edge_u, edge_v with edge_u x edge_v pointing into the room; each wall's edge_v is
    # its height, so edge_u's direction is forced by the inward normal.
    frames = {
        "floor": ((0, 0, 0), (sx, 0, 0), (0, sy, 0)),
        "ceiling": ((0, 0, sz), (0, sy, 0), (sx, 0, 0)),
        "-x": ((0, 0, 0), (0, sy, 0), (0, 0, sz)),
        "+x": ((sx, sy, 0), (0, -sy, 0), (0, 0, sz)),
        "-y": ((sx, 0, 0), (-sx, 0, 0), (0, 0, sz)),
        "+y": ((0, sy, 0), (sx, 0, 0), (0, 0, sz)),
    }
    parts = (["floor"] if floor else []) + (["ceiling"] if ceiling else []) + list(walls)
    for part in parts:
        corner, edge_u, edge_v = frames[part]
        corner = np.asarray(origin, dtype=np.float64) + corner
        if window is not None and window[0] == part:
            mesh.quad_with_hole(corner, edge_u, edge_v, window[1], window[2], albedo[part])
        else:
            mesh.quad(corner, edge_u, edge_v, albedo[part])


def cornell_open() -> SampleScene:
    """A Cornell box with neither ceiling nor front wall (the front is at y = 0, the floor spans
    x in [-2, 2]), lit by a sun from the front left, 47 degrees up.

    The sun is lower and more from the side than straight overhead so that the inside of the
    green wall is well lit and the red wall's shadow covers the left of the floor: lit white
    floor would otherwise drown the coloured bounce light everywhere. The tall box turns a shaded
    face towards both the green wall and the camera, which is where the green bleeding shows."""
    width, depth, height = 4.0, 4.0, 3.0
    mesh = MeshBuilder()
    albedo = {"floor": WHITE, "-x": RED, "+x": GREEN, "+y": WHITE}
    open_front = ("-x", "+x", "+y")
    _room_shell(mesh, (-width / 2, 0.0, 0.0), (width, depth, height), albedo, ceiling=False, walls=open_front)
    mesh.box((-0.8, 1.3), (1.2, 1.2, 1.2), 15.0, WHITE)  # short box, front left
    mesh.box((0.75, 2.5), (1.2, 1.2, 2.4), -28.0, WHITE)  # tall box, back right
    sun = Sun(direction=(0.55, 0.4, -0.73), irradiance=(3.0, 3.0, 3.0))  # Sun normalises it
    camera = Camera(position=(0.0, -5.2, 1.5), target=(0.0, 2.0, 1.3), fov_deg=40.0)
    bounds = ((-width / 2, 0.0, 0.0), (width / 2, depth, height))
    return SampleScene("cornell_open", SceneData(*mesh.build(), sun), camera, bounds)


def window_room() -> SampleScene:
    """A closed 6 x 4 x 3 m room, x in [0, 6], y in [0, 4], with one window in the x = 0 wall. A
    30-degree sun shines through it onto the floor; the walls, the ceiling and the window wall get
    bounce light only. A 20 x 20 m ground outside is lit too, but lies outside the light volume.

    The room stands on a 0.3 m plinth, its floor the plinth's top. The walls are thin planes and
    the bake's grid is whole cubic cells centred on the bounds, so it reaches a little past the
    4 m walls (22 cells of 6/32 m); ground touching those walls would inject its sunlight into the
    cells just inside them. Lowered by more than half a cell (true for 10 or more cells along the
    room), the ground injects below the grid instead."""
    size = (6.0, 4.0, 3.0)
    mesh = MeshBuilder()
    albedo = dict.fromkeys(("floor", "ceiling") + ALL_WALLS, WHITE)
    window = ("-x", (1.2, 2.8), (0.9, 2.3))  # 1.6 m wide, 1.4 m tall, sill at 0.9 m
    _room_shell(mesh, (0.0, 0.0, 0.0), size, albedo, window=window)
    plinth_height = 0.3
    centre = (size[0] / 2, size[1] / 2)
    mesh.box(centre, (size[0], size[1], plinth_height), 0.0, (0.5, 0.5, 0.5), base_z=-plinth_height, top=False)
    ground_side = 20.0
    ground_corner = (centre[0] - ground_side / 2, centre[1] - ground_side / 2, -plinth_height)
    # The ground has a hole under the plinth, where it could never be seen or lit.
    under_room_u = (ground_side / 2 - size[0] / 2, ground_side / 2 + size[0] / 2)
    under_room_v = (ground_side / 2 - size[1] / 2, ground_side / 2 + size[1] / 2)
    ground_edges = ((ground_side, 0.0, 0.0), (0.0, ground_side, 0.0))
    mesh.quad_with_hole(ground_corner, *ground_edges, under_room_u, under_room_v, (0.3, 0.3, 0.3))
    sun = sun_from_angles(elevation_deg=30.0, azimuth_deg=-15.0, irradiance=(3.0, 3.0, 3.0))
    camera = Camera(position=(5.7, 2.8, 1.7), target=(1.5, 1.3, 0.6), fov_deg=60.0)
    bounds = ((0.0, 0.0, 0.0), size)
    return SampleScene("window_room", SceneData(*mesh.build(), sun), camera, bounds)


def courtyard() -> SampleScene:
    """A 12 x 12 m courtyard (x, y in [0, 12]) with 2 m walls round it and a row of six 3 m
    columns across it; a 40-degree sun throws their shadows across the floor."""
    side, wall_height = 12.0, 2.0
    mesh = MeshBuilder()
    albedo = {"floor": (0.6, 0.6, 0.6), **dict.fromkeys(ALL_WALLS, (0.5, 0.5, 0.5))}
    _room_shell(mesh, (0.0, 0.0, 0.0), (side, side, wall_height), albedo, ceiling=False)
    column_height = 3.0
    for k in range(6):
        mesh.box((1.75 + 1.7 * k, 4.5), (0.4, 0.4, column_height), 0.0, (0.7, 0.7, 0.7))
    sun = sun_from_angles(elevation_deg=40.0, azimuth_deg=60.0, irradiance=(3.0, 3.0, 3.0))
    # Looking towards the sun: the columns show their shaded sides, lit by bounce light only.
    camera = Camera(position=(6.3, 11.5, 1.7), target=(5.9, 4.0, 0.7), fov_deg=62.0)
    # Headroom above the column tops: their sunlit tops inject half a cell upwards.
    bounds = ((0.0, 0.0, 0.0), (side, side, column_height + 0.5))
    return SampleScene("courtyard", SceneData(*mesh.build(), sun), camera, bounds)


# The plane rooms: a 5 x 4 x 2.8 m room, x in [0, 5], y in [0, 4], z in [0, 2.8], on open ground.
PLANE_ROOM_SIZE = (5.0, 4.0, 2.8)
PLANE_ROOM_WINDOW = ("-y", (2.0, 3.6), (0.9, 2.2))  # x in [1.4, 3.0] (edge_u runs from x = 5 to 0), sill 0.9 m
PLANE_ROOM_GROUND_SIDE = 30.0
PLANE_ROOM_MARGIN = 0.5  # the bounds reach this far past the room on every side


def _plane_room(name: str, window: bool) -> SampleScene:
    """The room of plane_room and sealed_room, with or without its window."""
    size = PLANE_ROOM_SIZE
    mesh = MeshBuilder()
    albedo = {"floor": (0.45, 0.32, 0.2), **dict.fromkeys(("ceiling",) + ALL_WALLS, WHITE)}  # a wooden floor
    _room_shell(mesh, (0.0, 0.0, 0.0), size, albedo, window=PLANE_ROOM_WINDOW if window else None)
    mesh.box((3.9, 3.05), (1.4, 0.8, 0.75), 8.0, (0.35, 0.22, 0.12))  # a table-like box, one corner in the sun patch
    mesh.box((0.27, 3.1), (0.5, 1.1, 1.9), 0.0, (0.6, 0.6, 0.6))  # a cabinet 2 cm off the -x wall, in the back corner
    side = PLANE_ROOM_GROUND_SIDE
    centre = (size[0] / 2, size[1] / 2)
    # The ground is level with the room's floor; its hole is exactly the room's footprint, so the
    # floor is the room's own quad and meets the ground only along the walls' feet.
    under_room_u = (side / 2 - size[0] / 2, side / 2 + size[0] / 2)
    under_room_v = (side / 2 - size[1] / 2, side / 2 + size[1] / 2)
    ground_corner = (centre[0] - side / 2, centre[1] - side / 2, 0.0)
    mesh.quad_with_hole(ground_corner, (side, 0.0, 0.0), (0.0, side, 0.0), under_room_u, under_room_v, (0.35, 0.35, 0.35))
    # From the -y side, 35 degrees up, travelling a little towards +x: through the window onto
    # the floor (about x in [1.8, 4.1], y in [1.2, 3.0]) and the table.
    sun = sun_from_angles(elevation_deg=35.0, azimuth_deg=70.0, irradiance=(3.0, 3.0, 3.0))
    # From the corner right of the window, looking at the sun patch and the shaded back corner
    # behind the cabinet.
    camera = Camera(position=(4.7, 0.35, 1.65), target=(1.3, 3.2, 0.7), fov_deg=62.0)
    margin = PLANE_ROOM_MARGIN
    bounds = ((-margin, -margin, -margin), (size[0] + margin, size[1] + margin, size[2] + margin))
    return SampleScene(name, SceneData(*mesh.build(), sun), camera, bounds)


def plane_room() -> SampleScene:
    """A 5 x 4 x 2.8 m room (x in [0, 5], y in [0, 4]) built the way artists often build one: six
    single-sided planes, floor, four walls and ceiling, each facing into the room, with no
    thickness. It stands on a 30 x 30 m sunlit ground level with its floor (z = 0); the ground has
    a hole exactly under the room, so the floor is the room's own quad. A 35-degree sun shines
    through the one window (1.6 x 1.3 m, sill 0.9 m, in the y = 0 wall) onto the floor and a
    table-like box; a cabinet stands in the shaded back corner.

    The bounds are the room grown by 0.5 m on every side, so some sunlit ground and the walls'
    sunlit outsides lie in the light volume, a cell or two from the room's inside: their light
    must not leak through the walls, which are mere planes."""
    return _plane_room("plane_room", window=True)


def sealed_room() -> SampleScene:
    """plane_room without its window: the same six planes, furniture, sunlit ground, sun, camera
    and bounds, but closed. No light can enter, so the exact indirect light inside the room is
    0 everywhere; any bounce light a bake puts inside is light leaking through the planes (from
    the sunlit ground, the walls' sunlit outsides and the sunlit top of the ceiling)."""
    return _plane_room("sealed_room", window=False)


def _arcade_wall(mesh: MeshBuilder, start, along, length, arch_centres, radius, bay, z_spring, z_top, thickness, albedo, segments: int = 48) -> None:
    """A wall pierced by a row of round arches: the slab start + [0, length] along `along`
    (a horizontal unit vector) x [z_spring, z_top] in height x [-thickness/2, thickness/2] across,
    where `start` is on the wall's centre line. Each arch is a half circle of `radius` springing
    at z_spring, centred `arch_centres` (metres along the wall) in a bay `bay` wide; what stands
    below the springing (columns) is not part of the wall. Built: both faces, each bay's face
    fanned out from its arch's half circle to the bay's rectangle, and the half-cylinder soffit of
    each arch facing its axis; the top and the strips of underside between the arches are left
    for a slab and the capitals to cover."""
    along = np.asarray(along, dtype=np.float64)
    up = np.array([0.0, 0.0, 1.0])
    across = np.cross(up, along)  # a face grid stepping along the arch, then outwards, faces +across
    start = np.asarray(start, dtype=np.float64)
    centres = np.asarray(arch_centres, dtype=np.float64)
    half_bay, rise = bay / 2, z_top - z_spring
    corner_angle = math.atan2(rise, half_bay)
    angles = np.unique(np.concatenate([np.linspace(0.0, math.pi, segments + 1), [corner_angle, math.pi - corner_angle]]))
    cos, sin = np.cos(angles), np.sin(angles)
    # Where each ray from the arch's centre leaves the bay's rectangle (up to z_top, out to the
    # bay's sides).
    with np.errstate(divide="ignore"):
        reach = np.minimum(np.where(np.abs(cos) > 1e-12, half_bay / np.abs(cos), np.inf), np.where(sin > 1e-12, rise / sin, np.inf))
    rings = np.linspace(0.0, 1.0, 4)
    distance = radius + rings[None, :] * (reach[:, None] - radius)  # (angles, rings)
    s_local = cos[:, None] * distance  # along the wall from the arch's centre
    z_local = sin[:, None] * distance

    def placed(s, z, depth):
        """Points at wall coordinates (s along from `start`, z up, depth across)."""
        return start + s[..., None] * along + z[..., None] * up + depth[..., None] * across

    s_all = centres[:, None, None] + s_local[None]
    z_all = z_spring + np.broadcast_to(z_local, s_all.shape)
    for side in (1.0, -1.0):
        depth = np.full(s_all.shape, side * thickness / 2)
        face = placed(s_all, z_all, depth)  # (arch, angle, ring, 3): faces +across
        mesh.surface(face if side > 0 else face.transpose(0, 2, 1, 3), albedo)
    depths = np.linspace(-thickness / 2, thickness / 2, 3)
    s_arc = centres[:, None, None] + radius * cos[None, :, None] + 0 * depths[None, None, :]
    z_arc = z_spring + radius * np.broadcast_to(sin[None, :, None], s_arc.shape)
    soffit = placed(s_arc, z_arc, np.broadcast_to(depths[None, None, :], s_arc.shape))  # faces the arch's axis
    mesh.surface(soffit, albedo)
    # The solid wall before the first bay and after the last.
    first, last = centres.min() - half_bay, centres.max() + half_bay
    for s0, s1 in ((0.0, first), (last, length)):
        if s1 - s0 > 1e-9:
            low = start + s0 * along + z_spring * up
            mesh.quad(low + across * thickness / 2, up * rise, along * (s1 - s0), albedo)
            mesh.quad(low - across * thickness / 2, along * (s1 - s0), up * rise, albedo)


def _stone_column(mesh: MeshBuilder, centres, base_z, shaft_top, albedo, segments: int = 40) -> None:
    """Columns at `centres` (N, 2) standing on z = base_z: a square plinth, a torus moulding, a
    round shaft 0.3 m across up to shaft_top, a flared capital and a square abacus 0.4 m wide
    whose top (shaft_top + 0.25) carries an arch's springing."""
    centres = np.atleast_2d(centres)
    plinth, shaft_radius = 0.15, 0.15
    for x, y in centres:
        mesh.box((x, y), (0.4, 0.4, plinth), 0.0, albedo, base_z=base_z)
        mesh.box((x, y), (0.4, 0.4, 0.1), 0.0, albedo, base_z=shaft_top + 0.15, bottom=True)
    # The moulding: the outer half of a torus of section radius 0.04 on the plinth, counter-
    # clockwise round its section from the plinth up to its top, then in to the shaft's foot.
    torus = np.linspace(-math.pi / 2, math.pi / 2, 9)
    moulding = np.stack([shaft_radius + 0.04 * (1 + np.cos(torus)), plinth + 0.04 + 0.04 * np.sin(torus)], axis=1)
    moulding = np.vstack([moulding, [(shaft_radius, plinth + 0.08)]])
    mesh.lathe(centres, moulding, segments, albedo, base_z=base_z)
    shaft_z = np.linspace(plinth + 0.08, shaft_top - base_z, 7)
    mesh.lathe(centres, np.stack([np.full_like(shaft_z, shaft_radius), shaft_z], axis=1), segments, albedo, base_z=base_z)
    flare = np.linspace(0.0, 1.0, 4)
    capital = np.stack([shaft_radius + 0.045 * flare**2, shaft_top - base_z + 0.15 * flare], axis=1)  # under the abacus
    mesh.lathe(centres, capital, segments, albedo, base_z=base_z)


# The atrium: a 12 x 12 m, two-storey building (x, y in [0, 12]) round a 5.6 x 5.6 m court.
ATRIUM_SIDE = 12.0
ATRIUM_ARCADE = (3.0, 9.0)  # the arcades' centre lines (x and y), 4 bays of 1.5 m on each side
ATRIUM_HEIGHT = 7.2  # the roof's top
STONE = (0.66, 0.62, 0.55)
PALE_STONE = (0.75, 0.72, 0.66)
FLOOR_STONE = (0.55, 0.52, 0.47)
OCHRE = (0.7, 0.38, 0.16)
LEAVES = (0.1, 0.28, 0.06)
WATER = (0.08, 0.11, 0.13)


def atrium() -> SampleScene:
    """A skylit two-storey atrium, 12 x 12 x 7.2 m (x, y in [0, 12]): round a 5.6 x 5.6 m court
    (x, y in [3.2, 8.8]) run two storeys of arcades, four round arches on five columns a side:
    the ground floor's 3.4 m high, the upper one standing on the 0.3 m gallery slab behind a
    balustrade, 2.8 m deep galleries behind both. The 0.3 m roof over the galleries leaves the court
    open as a skylight, crossed by a grid of beams. In the court: a fountain on three steps and
    four planters with shrubs; benches in the ground-floor galleries. Light stone throughout, the
    outer wall at x = 12 ochre.

    A 65-degree sun from the -x side shines down through the skylight onto the east part of
    the court's floor (striped by the beams' shadows), the fountain and the x = 9 arcade's court
    face, and through that arcade's arches onto the floors of the galleries behind it; the ochre
    wall, the rest of the galleries and the other arcades get bounce light only. About 108k
    triangles: the columns, arches and balusters are finely tessellated, as modelled ones are."""
    side, (a0, a1), height = ATRIUM_SIDE, ATRIUM_ARCADE, ATRIUM_HEIGHT
    half_wall = 0.2  # the arcade walls are 0.4 m thick, centred on the arcade lines
    court = (a0 + half_wall, a1 - half_wall)  # the court's open square, and the skylight's
    mesh = MeshBuilder()
    outer = {"floor": FLOOR_STONE, "-x": PALE_STONE, "+x": OCHRE, "-y": PALE_STONE, "+y": PALE_STONE}
    _room_shell(mesh, (0.0, 0.0, 0.0), (side, side, height), outer, ceiling=False)
    bay = 1.5
    line = np.arange(a0, a1 + 1e-9, bay)  # the columns along one side: 3, 4.5, ..., 9
    columns = np.unique(np.concatenate([
        np.stack([line, np.full_like(line, a0)], 1), np.stack([line, np.full_like(line, a1)], 1),
        np.stack([np.full_like(line, a0), line], 1), np.stack([np.full_like(line, a1), line], 1),
    ]), axis=0)  # 16 round the court
    arch_centres = line[:-1] + bay / 2 - (a0 - half_wall)  # along each wall from its start
    # Each arch springs from the edges of its columns' 0.4 m abaci; the end arches of a side so
    # meet the court faces of the two walls across its ends, not cut into them.
    arch_radius = bay / 2 - 0.2
    wall_length = a1 - a0 + 2 * half_wall
    # (floor, top of the shaft, springing, top of the arcade wall = underside of the slab above)
    storeys = [(0.0, 2.4, 2.65, 3.4), (3.7, 5.9, 6.15, 6.9)]
    for floor_z, shaft_top, spring, wall_top in storeys:
        _stone_column(mesh, columns, floor_z, shaft_top, STONE)
        for start, along in (((a0 - half_wall, a0), (1, 0, 0)), ((a0 - half_wall, a1), (1, 0, 0)),
                             ((a0, a0 - half_wall), (0, 1, 0)), ((a1, a0 - half_wall), (0, 1, 0))):
            _arcade_wall(mesh, (*start, 0.0), along, wall_length, arch_centres, arch_radius, bay, spring, wall_top, 2 * half_wall, STONE)
    # The gallery slab and the roof: 0.3 m thick over the galleries, open over the court (their
    # undersides stop at the arcade walls, which they rest on).
    for bottom, top in ((3.4, 3.7), (6.9, 7.2)):
        mesh.quad_with_hole((0.0, 0.0, top), (side, 0, 0), (0, side, 0), court, court, PALE_STONE)
        wall_band = (a0 - half_wall, a1 + half_wall)
        mesh.quad_with_hole((0.0, 0.0, bottom), (0, side, 0), (side, 0, 0), wall_band, wall_band, PALE_STONE)
        edge_albedo = dict.fromkeys(ALL_WALLS, PALE_STONE)
        _room_shell(mesh, (court[0], court[0], bottom), (court[1] - court[0],) * 2 + (top - bottom,), edge_albedo, floor=False, ceiling=False)
    # The skylight's beams, three each way, ends buried in the roof; the x-beams sit inside the
    # y-beams' section where they cross, so no two faces coincide.
    beams = np.linspace(court[0], court[1], 5)[1:-1]
    beam_span = court[1] - court[0] + 0.4
    for b in beams:
        mesh.box((b, side / 2), (0.14, beam_span, 0.22), 0.0, PALE_STONE, base_z=6.93, bottom=True)
        mesh.box((side / 2, b), (beam_span, 0.1, 0.16), 0.0, PALE_STONE, base_z=6.97, bottom=True)
    # The balustrade on the gallery's edge: turned balusters between the upper columns under a
    # handrail that runs into the shafts.
    baluster_z = np.array([0.0, 0.06, 0.1, 0.2, 0.3, 0.38, 0.48, 0.56, 0.62, 0.72, 0.77, 0.85])
    baluster_r = np.array([0.05, 0.05, 0.03, 0.03, 0.045, 0.055, 0.05, 0.035, 0.025, 0.025, 0.045, 0.045])
    offsets = np.linspace(-0.42, 0.42, 7)
    centres_along = line[:-1] + bay / 2
    positions = []
    for c in centres_along:
        for fixed in (a0, a1):
            positions += [(c + o, fixed) for o in offsets] + [(fixed, c + o) for o in offsets]
            mesh.box((c, fixed), (bay - 0.2, 0.12, 0.08), 0.0, PALE_STONE, base_z=3.7 + 0.85, bottom=True)
            mesh.box((fixed, c), (0.12, bay - 0.2, 0.08), 0.0, PALE_STONE, base_z=3.7 + 0.85, bottom=True)
    mesh.lathe(np.array(positions), np.stack([baluster_r, baluster_z], axis=1), 12, PALE_STONE, base_z=3.7)
    # The fountain in the middle of the court, on three steps: a round basin with water, a bowl
    # on a stem.
    middle = side / 2
    for k, step_side in enumerate((2.8, 2.4, 2.0)):
        mesh.box((middle, middle), (step_side, step_side, 0.15), 0.0, STONE, base_z=0.15 * k)
    basin_z = 0.45
    basin = [(0.8, 0.0), (0.8, 0.5), (0.7, 0.5), (0.7, 0.15)]  # out, up, over the rim, down inside
    mesh.lathe([(middle, middle)], basin, 96, STONE, base_z=basin_z)
    mesh.lathe([(middle, middle)], [(0.7, 0.15), (0.35, 0.15), (0.0, 0.15)], 96, WATER, base_z=basin_z)
    bowl = [(0.12, 0.15), (0.12, 0.9), (0.14, 0.95), (0.45, 1.1), (0.45, 1.15), (0.0, 1.15)]
    mesh.lathe([(middle, middle)], bowl, 64, STONE, base_z=basin_z)
    # Four planters with round shrubs at the court's corners.
    inset = 0.9
    planters = [(x, y) for x in (court[0] + inset, court[1] - inset) for y in (court[0] + inset, court[1] - inset)]
    polar = np.linspace(-math.pi / 2, math.pi / 2, 17)
    shrub = np.stack([0.5 * np.cos(polar), 0.5 * np.sin(polar)], axis=1)  # bottom to top, outside
    shrub[0, 0] = shrub[-1, 0] = 0.0
    for x, y in planters:
        mesh.box((x, y), (0.9, 0.9, 0.55), 0.0, STONE)
    mesh.lathe(np.array(planters), shrub, 32, LEAVES, base_z=0.55 + 0.3)
    # Benches against the outer walls of the ground-floor galleries.
    for x, y, yaw in ((1.0, 6.0, 90.0), (11.0, 6.0, 90.0), (6.0, 1.0, 0.0), (6.0, 11.0, 0.0)):
        mesh.box((x, y), (1.6, 0.45, 0.45), yaw, STONE)
    sun = sun_from_angles(elevation_deg=65.0, azimuth_deg=15.0, irradiance=(3.0, 3.0, 3.0))
    # In the shaded -x gallery, looking across the court through an arch at the sunlit arcade.
    camera = Camera(position=(1.6, 4.6, 1.6), target=(10.0, 7.8, 1.6), fov_deg=64.0)
    bounds = ((0.0, 0.0, 0.0), (side, side, height))
    return SampleScene("atrium", SceneData(*mesh.build(), sun), camera, bounds)


SCENES: dict[str, Callable[[], SampleScene]] = {
    "cornell_open": cornell_open,
    "window_room": window_room,
    "courtyard": courtyard,
    "plane_room": plane_room,
    "sealed_room": sealed_room,
    "atrium": atrium,
}


def load(name: str) -> SampleScene:
    """A sample scene, or a held-out one (held_out.py) by name."""
    from .held_out import HELD_OUT

    scenes = {**SCENES, **HELD_OUT}
    if name not in scenes:
        raise KeyError(f"no sample scene {name!r}; choose one of {', '.join(scenes)}")
    return scenes[name]()
