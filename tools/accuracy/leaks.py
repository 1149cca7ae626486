"""`python -m tools.accuracy.leaks`: hunt for light read through walls, in sealed rooms.

A sealed room has no light inside at one bounce whatever the sun does outside, so every reading
inside above 0 is light let through a wall by the lookup or the visibility data, and the exact
answer needs no reference render. Each case (`sealed_room(seed)`) draws a box room 1.5-6 m wide
and 2-3.5 m high at a random offset from the grid, of single planes or of slab walls 5 or 15 cm
thick built as overlapping boxes (as artists model them: the walls' faces run on inside each
other), standing on a sunlit 40 m ground 0, 1 or 20 mm under its floor, under a random sun, baked
with the rays transport at 10-39 cells along the room's padded box (64 rays per probe: the
leaks are in the visibility, not the noise), or with --planned the add-on's defaults for a new
scene (the planner's bounds, and cells from the probe budget). --shape picks what is sealed:

- box: the room itself;
- partition: the room split across x by an inner wall (a single plane, or a slab as thick as the
  outer walls), the first part lit by a skylight in its ceiling, the second sealed: the light to
  keep out is next door, behind one wall, where the corners of three walls and a floor meet;
- door: as partition, with a doorway in the inner wall closed by a door leaf that fills it (its
  faces meet the jambs exactly, flush with the sealed side);
- l_plan: an L-shaped room (a concave corner inside);
- gable: a room under a gable roof with no ceiling (sloped planes meeting walls and each other).

The points read lie on every face of the sealed space (for partition and door: of the sealed part
only), on a grid that is dense within 8 cm of the edges, down to 2 mm from them and from the
corners. --rotated turns each case about the vertical, so no wall lies along the cells' faces.

A case leaks when its brightest point inside reads more than LEAK_SHARE of the light a wall
facing the sunlit ground gets from it, rho E_ground / 2 (rho = 0.6). The tool prints one line
per case (for partition and door also the mean light in the lit room, which shows the light is
there) and the leaking ones' worst points; tests/test_rays_transport.py bakes the seeds that
leaked before the mends named in lookup.py and visibility.py, tests/test_leak_cases.py checks
that every sealed space is closed.

    .venv/bin/python -m tools.accuracy.leaks [--shape box] [--seeds 0:300] [--rotated] [--planned]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from addon.engine import SceneData, Sun
from addon.engine.bake import bake
from addon.engine.settings import PLANNED, Settings

ALBEDO = 0.6
SUN_IRRADIANCE = 3.0
LEAK_SHARE = 0.01
NEAR_EDGES = (0.002, 0.005, 0.01, 0.02, 0.04, 0.08)  # metres from the inner edges


def quad(corner, edge_a, edge_b) -> np.ndarray:
    """Two triangles covering the parallelogram corner + s edge_a + t edge_b, s, t in [0, 1]."""
    c, a, b = (np.asarray(v, dtype=np.float64) for v in (corner, edge_a, edge_b))
    return np.array([[c, c + a, c + a + b], [c, c + a + b, c + b]], dtype=np.float32)


def box(lower, upper) -> np.ndarray:
    """The 12 triangles of an axis-aligned box."""
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    ex, ey, ez = np.diag(hi - lo)
    return np.concatenate([quad(lo, ey, ex), quad(lo + ez, ex, ey),  # bottom, top
                           quad(lo, ex, ez), quad(lo + ey, ez, ex),  # front, back
                           quad(lo, ez, ey), quad(lo + ex, ey, ez)])  # left, right


def turn(yaw: float) -> np.ndarray:
    """The matrix that turns row vectors by `yaw` radians about the vertical (v @ turn(yaw))."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def prism(corner, edge_a, edge_b, edge_c) -> np.ndarray:
    """The 12 triangles of the parallelepiped corner + r edge_a + s edge_b + t edge_c, r, s, t in [0, 1]."""
    c, a, b, e = (np.asarray(v, dtype=np.float64) for v in (corner, edge_a, edge_b, edge_c))
    return np.concatenate([quad(c, a, b), quad(c + e, a, b), quad(c, a, e), quad(c + b, a, e), quad(c, b, e), quad(c + a, b, e)])


def triangular_prism(p0, p1, p2, edge) -> np.ndarray:
    """The 8 triangles of triangle (p0, p1, p2) swept along `edge`."""
    p = [np.asarray(v, dtype=np.float64) for v in (p0, p1, p2)]
    e = np.asarray(edge, dtype=np.float64)
    caps = np.array([p, [v + e for v in p]])
    sides = [quad(p[k], p[(k + 1) % 3] - p[k], e) for k in range(3)]
    return np.concatenate([caps.astype(np.float32), *sides])


def rectangle_with_hole(axis: int, at: float, lower, upper, hole_lower, hole_upper, thickness: float, inward: float) -> np.ndarray:
    """An axis-aligned wall in the plane `axis` = at over the rectangle lower-upper of the other two
    axes (in their order), less the opening hole_lower-hole_upper: four single-plane quads, or with
    `thickness` four boxes from `at` towards `at + inward * thickness`."""
    u, v = [a for a in range(3) if a != axis]
    (lu, lv), (hu, hv), (ou, ov), (pu, pv) = lower, upper, hole_lower, hole_upper
    rects = [((lu, lv), (hu, ov)), ((lu, pv), (hu, hv)), ((lu, ov), (ou, pv)), ((pu, ov), (hu, pv))]
    parts = []
    for (au, av), (bu, bv) in rects:
        if bu - au <= 0.0 or bv - av <= 0.0:
            continue
        lo, hi = np.zeros(3), np.zeros(3)
        lo[u], lo[v], hi[u], hi[v] = au, av, bu, bv
        if thickness == 0.0:
            lo[axis] = hi[axis] = at
            edge_a, edge_b = np.zeros(3), np.zeros(3)
            edge_a[u], edge_b[v] = bu - au, bv - av
            parts.append(quad(lo, edge_a, edge_b))
        else:
            lo[axis], hi[axis] = sorted((at, at + inward * thickness))
            parts.append(box(lo, hi))
    return np.concatenate(parts)


def shell(lower, upper, t: float, top: bool = True) -> list:
    """A box room: six single planes (t = 0) or six slab walls t thick inside lower-upper,
    overlapping at the edges as artists model them; without its top (the ceiling) if not `top`."""
    if t == 0.0:
        planes = box(lower, upper)  # box's order: bottom, top, front, back, left, right
        return [planes if top else np.delete(planes, [2, 3], axis=0)]
    lo, hi = lower, upper
    slabs = [((lo[0], lo[1], lo[2]), (hi[0], hi[1], lo[2] + t))] + ([((lo[0], lo[1], hi[2] - t), (hi[0], hi[1], hi[2]))] if top else []) + [
        ((lo[0], lo[1], lo[2]), (lo[0] + t, hi[1], hi[2])), ((hi[0] - t, lo[1], lo[2]), (hi[0], hi[1], hi[2])),
        ((lo[0], lo[1], lo[2]), (hi[0], lo[1] + t, hi[2])), ((lo[0], hi[1] - t, lo[2]), (hi[0], hi[1], hi[2]))]
    return [box(a, b) for a, b in slabs]


@dataclass
class Face:
    """A planar patch whose every point lies inside the sealed space (on a surface or in the air)
    and the normal that the points are read with: corner + s edge_a + t edge_b, s, t in [0, 1]
    (s + t <= 1 for a triangle)."""

    corner: np.ndarray
    edge_a: np.ndarray
    edge_b: np.ndarray
    normal: np.ndarray
    triangle: bool = False


def box_faces(lower, upper) -> list:
    """The six inner faces of the box lower-upper, normals into it."""
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    faces = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        edge_a, edge_b = np.zeros(3), np.zeros(3)
        edge_a[u], edge_b[v] = hi[u] - lo[u], hi[v] - lo[v]
        for side in (0, 1):
            corner = lo.copy()
            corner[axis] = lo[axis] if side == 0 else hi[axis]
            normal = np.zeros(3)
            normal[axis] = 1.0 if side == 0 else -1.0
            faces.append(Face(corner, edge_a, edge_b, normal))
    return faces


SHAPES = ("box", "partition", "door", "l_plan", "gable")


@dataclass
class SealedRoom:
    scene: SceneData  # in the world: the room turned by `yaw` about the vertical through the origin
    settings: Settings
    faces: list  # Face: where the points inside are read, in the room's own frame
    thickness: float  # of its walls (0: single planes)
    ground_below: float  # how far the ground lies under the floor's underside
    ground_irradiance: float  # the sun's on the ground, W/m^2
    yaw: float = 0.0  # radians
    shape: str = "box"
    inner_lower: np.ndarray = None  # the box around the sealed space's faces, room frame, metres
    inner_upper: np.ndarray = None
    lit_faces: list = field(default_factory=list)  # Face: the lit room beside the sealed one ('partition', 'door')

    def to_world(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors) @ turn(self.yaw)

    def describe(self) -> str:
        walls = "single planes" if self.thickness == 0.0 else f"{self.thickness * 100:.0f} cm slabs"
        walls += f" turned {np.degrees(self.yaw):.0f} deg" if self.yaw else ""
        cells = "planned" if self.settings.probe_budget else f"{self.settings.resolution} cells"
        return (f"{self.shape}, {walls}, ground {self.ground_below * 1000:.0f} mm under, inside {np.round(self.inner_lower, 2)}-"
                f"{np.round(self.inner_upper, 2)}, {cells}")


def _box_room(rng, lower, upper, t):
    """The plain sealed box: its walls, the sealed space's faces and a lit room's (none)."""
    return shell(lower, upper, t), box_faces(lower + t, upper - t), []


def _partition_room(rng, lower, upper, t, door: bool):
    """Two rooms under one roof split by an inner wall across x, the first lit by a skylight in its
    ceiling, the second sealed; with `door`, the inner wall has a doorway closed by a door leaf that
    fills it (its faces meet the jambs exactly), flush with the sealed side."""
    split = lower[0] + rng.uniform(0.35, 0.65) * (upper[0] - lower[0])
    inner_lo, inner_hi = lower + t, upper - t
    margin = rng.uniform(0.1, 0.3, 2) * [split - inner_lo[0], inner_hi[1] - inner_lo[1]]
    hole_lo = (inner_lo[0] + margin[0], inner_lo[1] + margin[1])
    hole_hi = (split - 0.5 * t - margin[0], inner_hi[1] - margin[1])
    lo, hi = lower, upper
    parts = shell(lower, upper, t, top=False)
    parts.append(rectangle_with_hole(2, hi[2], (lo[0], lo[1]), (hi[0], hi[1]), hole_lo, hole_hi, t, -1.0))
    dark_face = split + 0.5 * t  # the sealed side's face of the inner wall
    if door:
        width = min(rng.uniform(0.7, 1.0), 0.6 * (inner_hi[1] - inner_lo[1]))
        y0 = inner_lo[1] + rng.uniform(0.1, 0.9) * (inner_hi[1] - inner_lo[1] - width)
        height = min(2.0, 0.8 * (inner_hi[2] - inner_lo[2]))
        opening_lo, opening_hi = (y0, inner_lo[2]), (y0 + width, inner_lo[2] + height)
        leaf = t if t > 0.0 else 0.04
        parts.append(box((dark_face - leaf, y0, inner_lo[2]), (dark_face, y0 + width, inner_lo[2] + height)))
    else:
        opening_lo = opening_hi = (lo[1], lo[2])
    parts.append(rectangle_with_hole(0, split - 0.5 * t, (lo[1], lo[2]), (hi[1], hi[2]), opening_lo, opening_hi, t, 1.0))
    dark_lo = np.array([dark_face, inner_lo[1], inner_lo[2]])
    lit_hi = np.array([split - 0.5 * t - (0.04 if door and t == 0.0 else 0.0), inner_hi[1], inner_hi[2]])
    return parts, box_faces(dark_lo, inner_hi), box_faces(inner_lo, lit_hi)


def _l_plan_room(rng, lower, upper, t):
    """A sealed L-shaped room: the box less the corner over (notch x, notch y)-upper."""
    notch = lower[:2] + rng.uniform(0.35, 0.7, 2) * (upper[:2] - lower[:2])
    (lx, ly, lz), (hx, hy, hz), (nx, ny) = lower, upper, notch
    parts = []
    wings = (((lx, ly), (nx, hy)), ((lx, ly), (hx, ny)))
    if t == 0.0:
        for z in (lz, hz):
            parts += [quad((lx, ly, z), (nx - lx, 0, 0), (0, hy - ly, 0)), quad((nx, ly, z), (hx - nx, 0, 0), (0, ny - ly, 0))]
        for (x0, y0), (x1, y1) in (((lx, ly), (lx, hy)), ((lx, ly), (hx, ly)), ((hx, ly), (hx, ny)), ((nx, ny), (hx, ny)),
                                   ((nx, ny), (nx, hy)), ((lx, hy), (nx, hy))):
            parts.append(quad((x0, y0, lz), (x1 - x0, y1 - y0, 0), (0, 0, hz - lz)))
    else:
        for (x0, y0), (x1, y1) in wings:
            parts += [box((x0, y0, lz), (x1, y1, lz + t)), box((x0, y0, hz - t), (x1, y1, hz))]
        for a, b in (((lx, ly), (lx + t, hy)), ((lx, ly), (hx, ly + t)), ((hx - t, ly), (hx, ny)), ((nx, ny - t), (hx, ny)),
                     ((nx - t, ny - t), (nx, hy)), ((lx, hy - t), (nx, hy))):
            parts.append(box((a[0], a[1], lz), (b[0], b[1], hz)))
    # The surfaces only: a wing's box face between the wings is air, where no shading point lies.
    a, b, c, d, e, f = lx + t, ly + t, hx - t, hy - t, nx - t, ny - t
    faces = [Face(np.array([x0, y0, z]), np.array([x1 - x0, 0, 0]), np.array([0, y1 - y0, 0]), np.array([0, 0, up]))
             for (x0, y0), (x1, y1) in (((a, b), (e, d)), ((a, b), (c, f))) for z, up in ((lz + t, 1.0), (hz - t, -1.0))]
    for (x0, y0), (x1, y1), normal in (((a, b), (a, d), (1, 0, 0)), ((a, b), (c, b), (0, 1, 0)), ((c, b), (c, f), (-1, 0, 0)),
                                       ((e, f), (c, f), (0, -1, 0)), ((e, f), (e, d), (-1, 0, 0)), ((a, d), (e, d), (0, -1, 0))):
        faces.append(Face(np.array([x0, y0, lz + t]), np.array([x1 - x0, y1 - y0, 0]), np.array([0, 0, hz - lz - 2 * t]),
                          np.array(normal, dtype=np.float64)))
    return parts, faces, []


def _gable_room(rng, lower, upper, t):
    """A sealed room under a gable roof with no ceiling: the ridge along x over the middle, the
    roof's slopes and the gable ends' triangles single planes or slabs t thick (the slopes overlap
    at the ridge, the walls reach into the roof's slabs)."""
    (lx, ly, lz), (hx, hy, hz) = lower, upper
    rise = rng.uniform(0.4, 1.5)
    mid = 0.5 * (ly + hy)
    eave, ridge = hz, hz + rise  # the roof's inner face: eave height at the walls' inner faces, ridge height at the middle
    il, ih = np.array([lx + t, ly + t, lz + t]), np.array([hx - t, hy - t, eave])
    parts, faces = shell(lower, upper, t, top=False), box_faces(il, ih)[:5]  # not its top: air under the roof
    if t == 0.0:
        for y in (ly, hy):
            parts.append(quad((lx, y, eave), (hx - lx, 0, 0), (0, mid - y, rise)))
        for x in (lx, hx):
            parts.append(np.array([[(x, ly, eave), (x, hy, eave), (x, mid, ridge)]], dtype=np.float32))
    else:
        for y, inner_y in ((ly, ly + t), (hy, hy - t)):
            run = mid - inner_y
            slope = np.array([0.0, run, rise])
            out = np.array([0.0, -rise * np.sign(run), abs(run)])
            out *= t / np.linalg.norm(out)
            start = np.array([lx, inner_y, eave]) - slope * (0.2 + t) / abs(run)  # past the eave by the overhang and the wall
            length = 1.0 + (0.2 + t + 2.0 * t) / abs(run)  # and past the ridge into the other slope
            parts.append(prism(start, (hx - lx, 0, 0), slope * length, out))
        for x in (lx, hx - t):
            parts.append(triangular_prism((x, ly, eave), (x, hy, eave), (x, mid, ridge + t), (t, 0, 0)))
    for y in (ih[1], il[1]):  # the slopes' inner faces, normals down into the room
        edge_b = np.array([0.0, mid - y, ridge - eave])
        normal = np.array([0.0, (ridge - eave) * np.sign(mid - y), -abs(mid - y)])  # across the ridge and down
        faces.append(Face(np.array([il[0], y, eave]), np.array([ih[0] - il[0], 0, 0]), edge_b, normal / np.linalg.norm(normal)))
    for x, n in ((il[0], 1.0), (ih[0], -1.0)):  # the gable ends' inner triangles
        faces.append(Face(np.array([x, il[1], eave]), np.array([0, ih[1] - il[1], 0]), np.array([0, mid - il[1], ridge - eave]),
                          np.array([n, 0, 0]), triangle=True))
    return parts, faces, []


def sealed_room(seed: int, planned: bool = False, rotated: bool = False, shape: str = "box") -> SealedRoom:
    """Case `seed` of the module docstring (deterministic). planned: baked with the add-on's
    defaults for a new scene instead (settings.PLANNED: the planner's bounds and cells from the
    probe budget, one bounce, 64 rays). rotated: the room (and its ground) turned about the
    vertical by a random angle, so no wall is parallel to the cells' faces. shape (SHAPES): the
    box, two rooms split by an inner wall with the first lit through a skylight (and, for 'door',
    a closed door in the inner wall), an L plan, or a gable roof."""
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}: one of {SHAPES}")
    rng = np.random.default_rng(seed)
    size = rng.uniform([1.5, 1.5, 2.0], [6.0, 6.0, 3.5])
    if shape in ("partition", "door"):
        size[0] = max(size[0], 3.0)  # two rooms side by side
        size[2] = max(size[2], 2.4)  # room for a door
    lower = rng.uniform(-1, 1, 3) * [1, 1, 0]
    upper = lower + size
    ground_below = float(rng.choice([0.0, 0.001, 0.02]))
    t = float(rng.choice([0.0, 0.0, 0.05, 0.15]))
    parts = [quad((-20, -20, -ground_below), (40, 0, 0), (0, 40, 0))]
    walls, faces, lit_faces = {"box": _box_room, "l_plan": _l_plan_room, "gable": _gable_room,
                    "partition": lambda *a: _partition_room(*a, door=False), "door": lambda *a: _partition_room(*a, door=True)}[shape](
        np.random.default_rng(seed + 7_000_001), lower, upper, t)
    triangles = np.concatenate(parts + walls)
    yaw = float(np.random.default_rng(seed + 1_000_003).uniform(0.05, np.pi / 2 - 0.05)) if rotated else 0.0
    triangles = (triangles.astype(np.float64) @ turn(yaw)).astype(np.float32)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 1.2)
    if shape in ("partition", "door"):
        elevation = 0.4 + 0.8 * elevation / 1.2  # high enough to reach the lit room's floor through its skylight
    direction = (-np.cos(elevation) * np.cos(azimuth), -np.cos(elevation) * np.sin(azimuth), -np.sin(elevation))
    scene = SceneData(triangles, np.full((len(triangles), 3), ALBEDO, np.float32), Sun(direction, (SUN_IRRADIANCE,) * 3))
    resolution = int(rng.integers(10, 40))
    pad = rng.uniform(0.1, 1.0)
    top = upper[2] + (1.5 + t) * (shape == "gable")
    corners = np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1]) for z in (lower[2], top)]) @ turn(yaw)
    box_lower, box_upper = corners.min(axis=0) - pad, corners.max(axis=0) + pad
    settings = Settings(transport="rays", resolution=resolution, bounds=(tuple(box_lower), tuple(box_upper)), rays=64, backend="cpu")
    if planned:
        settings = Settings(**{**PLANNED, "bounces": 1, "rays": 64, "transport": "rays", "backend": "cpu"})
    ends = np.array([f.corner + e for f in faces for e in (0.0, f.edge_a, f.edge_b) + ((f.edge_a + f.edge_b,) if not f.triangle else ())])
    return SealedRoom(scene, settings, faces, t, ground_below, SUN_IRRADIANCE * float(np.sin(elevation)), yaw, shape,
                      ends.min(axis=0), ends.max(axis=0), lit_faces)


def face_points(face: Face) -> tuple[np.ndarray, np.ndarray]:
    """Points on a face, on a grid that is dense within 8 cm of its edges (NEAR_EDGES), and their normals."""
    near = np.asarray(NEAR_EDGES)
    steps = []
    for edge in (face.edge_a, face.edge_b):
        length = float(np.linalg.norm(edge))
        steps.append(np.concatenate([near, np.linspace(0.1, length - 0.1, 8), length - near]) / length)
    s, t = (g.ravel() for g in np.meshgrid(*steps))
    if face.triangle:
        keep = s + t <= 1.0 - NEAR_EDGES[0] / max(np.linalg.norm(face.edge_a), np.linalg.norm(face.edge_b))
        s, t = s[keep], t[keep]
    points = face.corner + s[:, None] * face.edge_a + t[:, None] * face.edge_b
    return points, np.tile(face.normal, (len(points), 1))


def inner_points(room: SealedRoom, faces: Optional[list] = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) on the sealed space's faces (or on `faces`) and their normals into it, in the world."""
    points, normals = zip(*(face_points(face) for face in (room.faces if faces is None else faces)))
    return room.to_world(np.concatenate(points)), room.to_world(np.concatenate(normals))


def worst_inside(room: SealedRoom, volume=None) -> tuple[float, np.ndarray, np.ndarray]:
    """(the brightest reading inside over rho E_ground / 2, its point, its normal)."""
    volume = bake(room.scene, room.settings) if volume is None else volume
    points, normals = inner_points(room)
    light = volume.irradiance(points, normals)[:, 0]
    k = int(np.argmax(light))
    return float(light[k]) / (ALBEDO * room.ground_irradiance / 2.0), points[k], normals[k]


def lit_room_light(room: SealedRoom, volume) -> float:
    """The mean reading on the lit room's faces over rho E_ground / 2 (0 without a lit room): the
    light the inner wall must keep out of the sealed room is there."""
    if not room.lit_faces:
        return 0.0
    points, normals = inner_points(room, room.lit_faces)
    return float(np.mean(volume.irradiance(points, normals)[:, 0])) / (ALBEDO * room.ground_irradiance / 2.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:300", help="first:end (end excluded)")
    parser.add_argument("--planned", action="store_true", help="bake with the add-on's defaults (settings.PLANNED)")
    parser.add_argument("--rotated", action="store_true", help="turn each room about the vertical: no wall along the cells' faces")
    parser.add_argument("--shape", default="box", choices=SHAPES, help="the sealed space (sealed_room)")
    args = parser.parse_args(argv)
    first, end = (int(v) for v in args.seeds.split(":"))
    leaks = []
    for seed in range(first, end):
        room = sealed_room(seed, args.planned, args.rotated, args.shape)
        volume = bake(room.scene, room.settings)
        share, point, normal = worst_inside(room, volume)
        leaked = share > LEAK_SHARE
        lit = f"  lit room {lit_room_light(room, volume):6.1%}" if room.lit_faces else ""
        print(f"seed {seed:4d}  {room.describe():80s}  worst inside {share:7.2%}{lit}{'  LEAK at ' + str(np.round(point, 3)) if leaked else ''}",
              flush=True)
        leaks += [seed] if leaked else []
    print(f"{len(leaks)} of {end - first} sealed rooms leak (more than {LEAK_SHARE:.0%} of a wall facing the sunlit ground): {leaks}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
