"""Scenes and comparisons shared by the engine tests (a module of its own: a conftest.py cannot be
imported by name once tests/blender has a conftest.py too)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from addon.engine import SceneData, Sun
from tools.accuracy.leaks import box, quad  # noqa: F401  (the tests build their scenes from these)
from tools.accuracy.sources import floor_scene  # noqa: F401  (the floor the tests bake; tests may import tools)

ROOT = Path(__file__).resolve().parent.parent


def random_scene(seed: int, n_boxes: int = 3, n_loose: int = 20) -> tuple[SceneData, tuple]:
    """A floor, a few boxes and loose random triangles, random albedo, a sun from above.
    Returns the scene and bounds that hold it."""
    rng = np.random.default_rng(seed)
    parts = [quad((-2, -2, 0), (4, 0, 0), (0, 4, 0))]
    for _ in range(n_boxes):
        lo = rng.uniform([-1.7, -1.7, 0.0], [1.0, 1.0, 0.5])
        parts.append(box(lo, lo + rng.uniform(0.2, 0.8, 3)))
    centres = rng.uniform([-1.5, -1.5, 0.3], [1.5, 1.5, 1.8], (n_loose, 1, 3))
    parts.append((centres + rng.normal(0.0, 0.25, (n_loose, 3, 3))).astype(np.float32))
    tris = np.concatenate(parts).astype(np.float32)
    albedo = rng.uniform(0.05, 0.95, (len(tris), 3)).astype(np.float32)
    direction = rng.normal(size=3)
    direction[2] = -abs(direction[2]) - 0.5
    sun = Sun(direction=tuple(direction), irradiance=tuple(rng.uniform(1.0, 5.0, 3)))
    return SceneData(tris, albedo, sun), ((-2.0, -2.0, -0.01), (2.0, 2.0, 2.0))


def relative_cell_difference(a: np.ndarray, b: np.ndarray, threshold: float = 1e-3) -> float:
    """Largest |a - b| over cells holding at least `threshold` of the peak, relative to each cell's
    magnitude (the band-0 value, which bounds the band-1 values of a non-negative lobe; for
    (k, nz, ny, nx) arrays without colour the largest |coefficient|)."""
    if a.ndim == 5:  # (3, 4, nz, ny, nx): per colour and cell
        magnitude = np.abs(a[:, 0])[:, None]
    else:
        magnitude = np.abs(a).max(axis=0, keepdims=True)
    significant = np.broadcast_to(magnitude >= threshold * magnitude.max(), a.shape)
    diff = np.abs(a.astype(np.float64) - b) / np.maximum(np.broadcast_to(magnitude, a.shape), 1e-30)
    return float(diff[significant].max()) if significant.any() else 0.0


def window_room() -> SceneData:
    """A 4 x 4 x 2.5 m room of single planes whose x = 0 wall has a 2 x 1.2 m opening from 0.8 m to
    2.0 m high (a 0.5 m lintel above it), on a sunlit 40 m ground; a low sun shines in through it."""
    walls = box((0, 0, 0), (4, 4, 2.5))
    walls = walls[~np.isclose(walls[:, :, 0], 0.0).all(axis=1)]
    opening_wall = [quad((0, 0, 0), (0, 4, 0), (0, 0, 0.8)), quad((0, 0, 2.0), (0, 4, 0), (0, 0, 0.5)),
                    quad((0, 0, 0.8), (0, 1, 0), (0, 0, 1.2)), quad((0, 3, 0.8), (0, 1, 0), (0, 0, 1.2))]
    ground = quad((-20, -20, -0.001), (40, 0, 0), (0, 40, 0))
    tris = np.concatenate([walls] + opening_wall + [ground])
    return SceneData(tris, np.full((len(tris), 3), 0.6, np.float32), Sun((0.8, 0.1, -0.5), (3.0, 3.0, 3.0)))
