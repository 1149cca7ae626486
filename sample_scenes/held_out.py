"""Scenes held out of every choice of a default: the bake's settings are chosen on the sample
scenes (procedural.SCENES) and then checked here, on scenes of the kind artists make that no
setting was tuned on. They are not in SCENES, so the tests and the accuracy tools' default runs
do not bake them; `procedural.load` finds them by name, and tools.build_sample_blends --scene
builds their .blend files (not shipped: `python -m tools.accuracy.held_out` builds them under
out/).

living_room: a furnished room with a sliding door's opening onto a sunlit terrace. What it has
that the sample scenes have not: legs and a lamp pole thinner than a cell (4-5 cm, the column
case of the 'visible' lookup), a chair back and shelves a few centimetres from walls, a sofa
(a concave nest of boxes), sunlight falling on the floor, a table top and a chair seat.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from addon.engine import SceneData

from .procedural import ALL_WALLS, Camera, MeshBuilder, SampleScene, _room_shell, sun_from_angles

ROOM = (7.0, 5.0, 2.8)  # x in [0, 7], y in [0, 5]
WALLS = (0.8, 0.78, 0.72)  # an off-white paint
FLOOR = (0.45, 0.3, 0.18)  # oak boards
WOOD = (0.5, 0.36, 0.22)
FABRIC = (0.16, 0.22, 0.45)  # a blue sofa
TERRACE = (0.38, 0.37, 0.35)  # concrete paving


def _chair(mesh: MeshBuilder, x: float, y: float, yaw_deg: float) -> None:
    """A 0.45 m chair: seat at 0.45 m on four 3.5 cm legs, a back rest on the side `yaw` faces away."""
    yaw = math.radians(yaw_deg)
    forward = np.array([math.cos(yaw), math.sin(yaw)])
    side = np.array([-forward[1], forward[0]])
    for a in (-1, 1):
        for b in (-1, 1):
            leg = np.array([x, y]) + 0.19 * a * forward + 0.19 * b * side
            mesh.box(tuple(leg), (0.035, 0.035, 0.45), yaw_deg, WOOD)
    mesh.box((x, y), (0.45, 0.45, 0.04), yaw_deg, WOOD, base_z=0.45, bottom=True)
    back = np.array([x, y]) - 0.21 * forward
    mesh.box(tuple(back), (0.03, 0.45, 0.45), yaw_deg, WOOD, base_z=0.49, bottom=True)


def living_room() -> SampleScene:
    """A 7 x 5 x 2.8 m living room of single-plane walls (x in [0, 7], y in [0, 5]) with a
    2.4 x 2.2 m opening in its y = 0 wall onto a 24 x 24 m sunlit terrace level with its floor.
    A 38-degree sun from the terrace side shines in onto the floor, the dining table (a 4 cm top
    on 5 cm legs) and its chairs; the sofa, the coffee table, the bookshelf against the x = 7 wall
    and the floor lamp get bounce light only."""
    sx, sy, sz = ROOM
    mesh = MeshBuilder()
    albedo = {"floor": FLOOR, **dict.fromkeys(("ceiling",) + ALL_WALLS, WALLS)}
    # The -y wall's frame runs from x = 7 towards x = 0: the opening spans x in [2.6, 5.0].
    _room_shell(mesh, (0.0, 0.0, 0.0), ROOM, albedo, window=("-y", (2.0, 4.4), (0.0, 2.2)))
    # Dining table at (2.3, 2.4): top 1.6 x 0.9 at 0.72-0.76 m, legs 5 cm square.
    table = (2.3, 2.4)
    for dx in (-0.72, 0.72):
        for dy in (-0.37, 0.37):
            mesh.box((table[0] + dx, table[1] + dy), (0.05, 0.05, 0.72), 0.0, WOOD)
    mesh.box(table, (1.6, 0.9, 0.04), 0.0, WOOD, base_z=0.72, bottom=True)
    for x, y, yaw in ((1.9, 1.7, 90.0), (2.7, 1.7, 90.0), (1.9, 3.1, -90.0), (2.7, 3.1, -90.0)):
        _chair(mesh, x, y, yaw)
    # The sofa against the y = 5 wall: a seat block, a back 3 cm off the wall, two arms.
    mesh.box((5.2, 4.5), (2.2, 0.9, 0.42), 0.0, FABRIC)
    mesh.box((5.2, 4.82), (2.2, 0.24, 0.42), 0.0, FABRIC, base_z=0.42, bottom=True)
    for x in (4.2, 6.2):
        mesh.box((x, 4.45), (0.2, 0.8, 0.22), 0.0, FABRIC, base_z=0.42, bottom=True)
    mesh.box((5.2, 3.3), (1.1, 0.6, 0.4), 0.0, WOOD)  # the coffee table
    # The bookshelf 2 cm off the x = 7 wall: two sides, a back panel, five shelves.
    shelf_x = sx - 0.02 - 0.175
    for y in (1.0, 2.2):
        mesh.box((shelf_x, y), (0.35, 0.02, 2.0), 0.0, WOOD)
    mesh.box((sx - 0.02 - 0.005, 1.6), (0.01, 1.18, 2.0), 0.0, WOOD)
    for k in range(5):
        mesh.box((shelf_x, 1.6), (0.34, 1.18, 0.02), 0.0, WOOD, base_z=0.05 + 0.45 * k, bottom=True)
    # The floor lamp: a 3 cm pole on a round foot, a conical shade.
    lamp = [(0.45, 4.5)]  # in the far corner
    mesh.lathe(lamp, [(0.18, 0.0), (0.18, 0.03), (0.015, 0.03), (0.015, 1.45), (0.22, 1.45), (0.12, 1.7), (0.0, 1.7)], 24, WALLS)
    # The terrace, level with the floor, with a hole exactly under the room.
    side = 24.0
    centre = (sx / 2, sy / 2)
    under_u = (side / 2 - sx / 2, side / 2 + sx / 2)
    under_v = (side / 2 - sy / 2, side / 2 + sy / 2)
    mesh.quad_with_hole((centre[0] - side / 2, centre[1] - side / 2, 0.0), (side, 0.0, 0.0), (0.0, side, 0.0), under_u, under_v, TERRACE)
    sun = sun_from_angles(elevation_deg=38.0, azimuth_deg=105.0, irradiance=(3.0, 3.0, 3.0))
    # From behind the sofa's end, looking across the room at the sunlit table, the opening and
    # the lamp's corner.
    camera = Camera(position=(6.6, 4.7, 1.7), target=(2.2, 1.8, 0.7), fov_deg=70.0)
    margin = 0.5
    bounds = ((-margin, -margin, -margin), (sx + margin, sy + margin, sz + margin))
    return SampleScene("living_room", SceneData(*mesh.build(), sun), camera, bounds)


HELD_OUT: dict[str, Callable[[], SampleScene]] = {"living_room": living_room}
