"""Which error source dominates: measurements that separate them (no bpy).

1. Near-field self-illumination by lattice diffusion. Above an infinite sunlit floor every ray
   that reaches an upward-facing point of the floor comes from above, where there is nothing: the
   exact indirect irradiance there is 0. Band 0+1 SH is not the culprit: the exact radiance just
   above the floor (uniform over the upper hemisphere) projects to band 0+1 coefficients whose
   irradiance towards +z is exactly 0 (pi Y00 c00 - 2pi/3 Y10 c10 = pi/2 - pi/2). What the
   engine reads there is light that the lattice spread sideways and back down, so its size,
   relative to the floor's radiosity rho S, measures the propagation's diffusion directly.
   `floor_self_illumination` bakes that floor at several resolutions over the same 8 m.
2. Where the error sits in the image: `error_by_orientation` splits a comparison's squared error
   among surfaces facing up, down and sideways, with each group's bias.
"""

from __future__ import annotations

import numpy as np

from addon.engine import SceneData, Settings, Sun, bake

ORIENTATIONS = {"facing up": (0.7, 1.01), "vertical": (-0.7, 0.7), "facing down": (-1.01, -0.7)}


def floor_scene(side: float = 8.0, albedo: float = 0.5, irradiance: float = 2.0) -> SceneData:
    """A square floor at z = 0 centred on the origin, two triangles facing +z, lit from the zenith
    (also the tests' floor: tests/lpv_testing.py)."""
    h = side / 2.0
    corners = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]], dtype=np.float32)
    triangles = np.stack([corners[[0, 1, 2]], corners[[0, 2, 3]]])
    return SceneData(triangles, np.full((2, 3), albedo, np.float32), Sun((0.0, 0.0, -1.0), (irradiance,) * 3))


def floor_self_illumination(resolutions=(16, 32, 64), side: float = 8.0, backend: str = "auto", **overrides) -> dict:
    """E_up / (rho S) on an upward-facing point at the floor's centre (exact: 0) and halfway to its
    edge, per resolution, iterations = resolution (light crosses the floor)."""
    albedo, sun = 0.5, 2.0
    result = {}
    for resolution in resolutions:
        settings = Settings(resolution=resolution, bounds=((-side / 2, -side / 2, 0.0), (side / 2, side / 2, side)),
                            iterations=resolution, rsm_size=1024, backend=backend, **overrides)
        volume = bake(floor_scene(side, albedo, sun), settings)
        points = np.array([[0.0, 0.0, 0.0], [side / 4, 0.0, 0.0]])
        up = volume.irradiance(points, np.tile([0.0, 0.0, 1.0], (2, 1)))[:, 1]
        result[resolution] = (up / (albedo * sun)).tolist()
    return result


def error_by_orientation(estimate: np.ndarray, reference: np.ndarray, normals: np.ndarray) -> dict:
    """{group: (share of the total squared error, share of the pixels, bias of the group)}."""
    squared = np.sum((estimate - reference) ** 2, axis=-1)
    total = float(squared.sum()) or 1.0
    out = {}
    for name, (lo, hi) in ORIENTATIONS.items():
        chosen = (normals[:, 2] >= lo) & (normals[:, 2] < hi)
        if not chosen.any():
            continue
        ref_sum = float(reference[chosen].sum())
        bias = float(estimate[chosen].sum()) / ref_sum - 1.0 if ref_sum > 0 else float("inf")
        out[name] = (float(squared[chosen].sum()) / total, float(chosen.mean()), bias)
    return out
