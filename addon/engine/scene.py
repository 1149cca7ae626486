"""What a bake reads: triangles in world metres, their albedo, and the sun(s). No bpy here."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


class SceneError(ValueError):
    """Input the engine cannot bake; the message is one line meant for the artist."""


@dataclass(frozen=True)
class Sun:
    """A distant light. `direction` is the direction the light travels (towards the ground for a
    sun above), `irradiance` the RGB irradiance in W/m^2 on a surface facing the sun (Blender's
    sun strength times its colour)."""

    direction: tuple[float, float, float]
    irradiance: tuple[float, float, float]

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=np.float64).reshape(-1)
        e = np.asarray(self.irradiance, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or e.shape != (3,):
            raise SceneError("a sun needs a 3-vector direction and an RGB irradiance")
        length = float(np.linalg.norm(d))
        if not np.isfinite(length) or length < 1e-12:
            raise SceneError("the sun direction must be a finite, non-zero vector")
        if not np.all(np.isfinite(e)) or np.any(e < 0.0):
            raise SceneError("the sun irradiance must be finite and non-negative")
        object.__setattr__(self, "direction", tuple(float(v) for v in d / length))
        object.__setattr__(self, "irradiance", tuple(float(v) for v in e))


@dataclass
class SceneData:
    """Triangles (T, 3, 3) float32 in world metres, albedo (T, 3) float32 linear RGB, and one sun
    or a sequence of suns (every sun contributes).

    `warnings` lists what was corrected on the way in (one line each, for the artist; a bake copies
    them into stats["warnings"]): an albedo above 1 would reflect more than it receives, so it is
    clamped to 1. Callers may append their own."""

    triangles: np.ndarray
    albedo: np.ndarray
    sun: Sun | Sequence[Sun]
    suns: tuple[Sun, ...] = field(init=False, repr=False)
    warnings: list[str] = field(init=False, repr=False, default_factory=list)

    def __post_init__(self) -> None:
        tris = np.ascontiguousarray(np.asarray(self.triangles, dtype=np.float32))
        if tris.ndim != 3 or tris.shape[1:] != (3, 3):
            raise SceneError(f"triangles must have shape (T, 3, 3), got {tris.shape}")
        albedo = np.asarray(self.albedo, dtype=np.float32)
        if albedo.ndim == 1 and albedo.shape == (3,):
            albedo = np.broadcast_to(albedo, (len(tris), 3))
        albedo = np.ascontiguousarray(albedo, dtype=np.float32)
        if albedo.shape != (len(tris), 3):
            raise SceneError(f"albedo must have shape ({len(tris)}, 3), got {albedo.shape}")
        if not np.all(np.isfinite(tris)):
            bad = int(np.argmax(~np.all(np.isfinite(tris), axis=(1, 2))))
            raise SceneError(f"triangle {bad} has a NaN or infinite vertex position")
        if not np.all(np.isfinite(albedo)) or np.any(albedo < 0.0):
            raise SceneError("albedo must be finite and non-negative")
        bright = albedo > 1.0
        if bright.any():
            rows = np.flatnonzero(bright.any(axis=1))
            self.warnings.append(
                f"{len(rows)} triangle(s) have an albedo above 1 (up to {float(albedo.max()):.3g}, first: triangle "
                f"{int(rows[0])}); clamped to 1 (a surface cannot reflect more light than it receives)"
            )
            albedo = np.minimum(albedo, np.float32(1.0))
        suns = (self.sun,) if isinstance(self.sun, Sun) else tuple(self.sun)
        if not suns or not all(isinstance(s, Sun) for s in suns):
            raise SceneError("the scene needs at least one Sun")
        self.triangles = tris
        self.albedo = albedo
        self.suns = suns

    def sun_parameters(self) -> np.ndarray:
        """(S, 6) float64: each sun's direction and irradiance, what content hashes of a bake read."""
        return np.asarray([s.direction + s.irradiance for s in self.suns], dtype=np.float64)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (min, max) of all triangles, float64 (copies: callers may change
        them). Kept for as long as `triangles` is the same array: the planner and the stages ask
        often, and a million triangles take ~70 ms to scan."""
        if len(self.triangles) == 0:
            raise SceneError("the scene has no triangles")
        cached = self.__dict__.get("_bounds")
        if cached is None or cached[0] is not self.triangles:
            pts = self.triangles.reshape(-1, 3)  # min and max are exact in float32
            cached = (self.triangles, pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64))
            self.__dict__["_bounds"] = cached
        return cached[1].copy(), cached[2].copy()
