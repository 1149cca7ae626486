"""A mirror-symmetric scene gives a mirror-symmetric light volume (1e-5 relative)."""

import numpy as np
import pytest

from addon.engine import SceneData, Settings, Sun, bake
from lpv_testing import box, quad, relative_cell_difference


def mirrored_scene() -> SceneData:
    rng = np.random.default_rng(4)
    # Every triangle has its mirror image, the floor's too (two quads meeting at x = 0).
    half = np.concatenate(
        [
            quad((0.0, -2.03, 0.0), (2.03, 0, 0), (0, 4.06, 0)),
            box((0.31, -0.73, 0.0), (1.13, 0.21, 0.67)),
            (rng.uniform([0.1, -1.5, 0.2], [1.7, 1.5, 1.6], (30, 1, 3)) + rng.normal(0, 0.2, (30, 3, 3))).astype(np.float32),
        ]
    )
    mirror = half * np.array([-1.0, 1.0, 1.0], np.float32)
    tris = np.concatenate([half, mirror])
    albedo_half = rng.uniform(0.1, 0.9, (len(half), 3))
    albedo = np.concatenate([albedo_half, albedo_half]).astype(np.float32)
    # The sun travels in the y-z plane, the mirror plane is x = 0.
    return SceneData(tris, albedo, Sun((0.0, 0.45, -1.0), (3.0, 2.0, 1.0)))


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_mirror_symmetric_volume(backend, request):
    if backend == "gpu":
        request.getfixturevalue("gpu")
    settings = Settings(resolution=16, bounds=((-2, -2, -0.01), (2, 2, 2)), iterations=12, rsm_size=512, backend=backend)
    vol = bake(mirrored_scene(), settings)
    a = vol.intensity_sh
    mirrored = a[..., ::-1].copy()
    mirrored[:, 3] *= -1.0  # the x coefficient changes sign under x -> -x
    assert relative_cell_difference(a, mirrored, threshold=1e-3) < 1e-5
