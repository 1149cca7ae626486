"""`python -m tools.accuracy.leaks`: hunt for light read through walls, in sealed rooms.

A sealed room has no light inside at one bounce whatever the sun does outside, so every reading
inside above 0 is light let through a wall by the lookup or the visibility data, and the exact
answer needs no reference render. Each case (`sealed_room(seed)`) draws a box room 1.5-6 m wide
and 2-3.5 m high at a random offset from the grid, of single planes or of slab walls 5 or 15 cm
thick built as six overlapping boxes (as artists model them: the walls' faces run on inside each
other), standing on a sunlit 40 m ground 0, 1 or 20 mm under its floor, under a random sun, baked
with the rays transport at 10-39 cells along the room's padded box (64 rays per probe: the
leaks are in the visibility, not the noise), or with --planned the add-on's defaults for a new
scene (the planner's bounds, and cells from the probe budget). The points read lie on all six inner faces, on a
grid that is dense within 8 cm of the edges, down to 2 mm from them and from the corners.

A case leaks when its brightest point inside reads more than LEAK_SHARE of the light a wall
facing the sunlit ground gets from it, rho E_ground / 2 (rho = 0.6). The tool prints one line
per case and the leaking ones' worst points; tests/test_rays_transport.py bakes the seeds that
leaked before the mends named in lookup.py and visibility.py.

    .venv/bin/python -m tools.accuracy.leaks [--seeds 0:300]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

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


@dataclass
class SealedRoom:
    scene: SceneData  # in the world: the room turned by `yaw` about the vertical through the origin
    settings: Settings
    inner_lower: np.ndarray  # the room's inside, metres
    inner_upper: np.ndarray
    thickness: float  # of its walls (0: single planes)
    ground_below: float  # how far the ground lies under the floor's underside
    ground_irradiance: float  # the sun's on the ground, W/m^2
    yaw: float = 0.0  # radians; inner_lower and inner_upper are in the room's own frame

    def to_world(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors) @ turn(self.yaw)

    def describe(self) -> str:
        walls = "single planes" if self.thickness == 0.0 else f"{self.thickness * 100:.0f} cm slabs"
        walls += f" turned {np.degrees(self.yaw):.0f} deg" if self.yaw else ""
        cells = "planned" if self.settings.probe_budget else f"{self.settings.resolution} cells"
        return (f"{walls}, ground {self.ground_below * 1000:.0f} mm under, inside {np.round(self.inner_lower, 2)}-"
                f"{np.round(self.inner_upper, 2)}, {cells}")


def sealed_room(seed: int, planned: bool = False, rotated: bool = False) -> SealedRoom:
    """Case `seed` of the module docstring (deterministic). planned: baked with the add-on's
    defaults for a new scene instead (settings.PLANNED: the planner's bounds and cells from the
    probe budget, one bounce, 64 rays). rotated: the room (and its ground) turned about the
    vertical by a random angle, so no wall is parallel to the cells' faces."""
    rng = np.random.default_rng(seed)
    size = rng.uniform([1.5, 1.5, 2.0], [6.0, 6.0, 3.5])
    lower = rng.uniform(-1, 1, 3) * [1, 1, 0]
    upper = lower + size
    ground_below = float(rng.choice([0.0, 0.001, 0.02]))
    t = float(rng.choice([0.0, 0.0, 0.05, 0.15]))
    parts = [quad((-20, -20, -ground_below), (40, 0, 0), (0, 40, 0))]
    if t == 0.0:
        parts.append(box(lower, upper))
    else:
        lo, hi = lower, upper
        for a, b in (((lo[0], lo[1], lo[2]), (hi[0], hi[1], lo[2] + t)), ((lo[0], lo[1], hi[2] - t), (hi[0], hi[1], hi[2])),
                     ((lo[0], lo[1], lo[2]), (lo[0] + t, hi[1], hi[2])), ((hi[0] - t, lo[1], lo[2]), (hi[0], hi[1], hi[2])),
                     ((lo[0], lo[1], lo[2]), (hi[0], lo[1] + t, hi[2])), ((lo[0], hi[1] - t, lo[2]), (hi[0], hi[1], hi[2]))):
            parts.append(box(a, b))
    triangles = np.concatenate(parts)
    yaw = float(np.random.default_rng(seed + 1_000_003).uniform(0.05, np.pi / 2 - 0.05)) if rotated else 0.0
    triangles = (triangles.astype(np.float64) @ turn(yaw)).astype(np.float32)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 1.2)
    direction = (-np.cos(elevation) * np.cos(azimuth), -np.cos(elevation) * np.sin(azimuth), -np.sin(elevation))
    scene = SceneData(triangles, np.full((len(triangles), 3), ALBEDO, np.float32), Sun(direction, (SUN_IRRADIANCE,) * 3))
    resolution = int(rng.integers(10, 40))
    pad = rng.uniform(0.1, 1.0)
    corners = np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1]) for z in (lower[2], upper[2])]) @ turn(yaw)
    box_lower, box_upper = corners.min(axis=0) - pad, corners.max(axis=0) + pad
    settings = Settings(transport="rays", resolution=resolution, bounds=(tuple(box_lower), tuple(box_upper)), rays=64, backend="cpu")
    if planned:
        settings = Settings(**{**PLANNED, "bounces": 1, "rays": 64, "transport": "rays", "backend": "cpu"})
    return SealedRoom(scene, settings, lower + t, upper - t, t, ground_below, SUN_IRRADIANCE * float(np.sin(elevation)), yaw)


def inner_points(room: SealedRoom) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) on the six inner faces and their normals into the room."""
    lo, hi = room.inner_lower, room.inner_upper
    near = np.asarray(NEAR_EDGES)
    points, normals = [], []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        tu = np.concatenate([lo[u] + near, np.linspace(lo[u] + 0.1, hi[u] - 0.1, 8), hi[u] - near])
        tv = np.concatenate([lo[v] + near, np.linspace(lo[v] + 0.1, hi[v] - 0.1, 8), hi[v] - near])
        grid_u, grid_v = np.meshgrid(tu, tv)
        for side in (0, 1):
            p = np.zeros((grid_u.size, 3))
            p[:, u], p[:, v] = grid_u.ravel(), grid_v.ravel()
            p[:, axis] = lo[axis] if side == 0 else hi[axis]
            n = np.zeros_like(p)
            n[:, axis] = 1.0 if side == 0 else -1.0
            points.append(p)
            normals.append(n)
    return room.to_world(np.concatenate(points)), room.to_world(np.concatenate(normals))


def worst_inside(room: SealedRoom) -> tuple[float, np.ndarray, np.ndarray]:
    """(the brightest reading inside over rho E_ground / 2, its point, its normal)."""
    volume = bake(room.scene, room.settings)
    points, normals = inner_points(room)
    light = volume.irradiance(points, normals)[:, 0]
    k = int(np.argmax(light))
    return float(light[k]) / (ALBEDO * room.ground_irradiance / 2.0), points[k], normals[k]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:300", help="first:end (end excluded)")
    parser.add_argument("--planned", action="store_true", help="bake with the add-on's defaults (settings.PLANNED)")
    parser.add_argument("--rotated", action="store_true", help="turn each room about the vertical: no wall along the cells' faces")
    args = parser.parse_args(argv)
    first, end = (int(v) for v in args.seeds.split(":"))
    leaks = []
    for seed in range(first, end):
        room = sealed_room(seed, args.planned, args.rotated)
        share, point, normal = worst_inside(room)
        leaked = share > LEAK_SHARE
        print(f"seed {seed:4d}  {room.describe():80s}  worst inside {share:7.2%}{'  LEAK at ' + str(np.round(point, 3)) if leaked else ''}",
              flush=True)
        leaks += [seed] if leaked else []
    print(f"{len(leaks)} of {end - first} sealed rooms leak (more than {LEAK_SHARE:.0%} of a wall facing the sunlit ground): {leaks}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
