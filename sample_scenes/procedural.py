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

    def box(self, centre_xy, size, yaw_deg, albedo, base_z: float = 0.0, top: bool = True) -> None:
        """A box standing on z = base_z, turned yaw_deg about Z, faces pointing outwards. It has no
        bottom face: it stands on a floor, where a bottom could never be seen or lit. `top=False`
        leaves the lid off too (for a box whose top another surface already covers)."""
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

    def build(self) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.concatenate(self._triangles).astype(np.float32),
            np.concatenate(self._albedo).astype(np.float32),
        )


ALL_WALLS = ("-x", "+x", "-y", "+y")


def _room_shell(mesh: MeshBuilder, origin, size, albedo, *, ceiling=True, walls=ALL_WALLS, window=None) -> None:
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
    parts = ["floor"] + (["ceiling"] if ceiling else []) + list(walls)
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


SCENES: dict[str, Callable[[], SampleScene]] = {
    "cornell_open": cornell_open,
    "window_room": window_room,
    "courtyard": courtyard,
}


def load(name: str) -> SampleScene:
    if name not in SCENES:
        raise KeyError(f"no sample scene {name!r}; choose one of {', '.join(SCENES)}")
    return SCENES[name]()
