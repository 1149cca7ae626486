"""Irradiance lookup: interpolation, offsets, normalisation, and GPU/CPU agreement."""

import math

import numpy as np
from test_sh_constants import DIRS, WEIGHTS

from addon.engine import LightVolume, sh
from addon.engine.grid import make_grid
from addon.engine.lookup import bounds_fade, irradiance_cpu


def uniform_volume(grid, coefficients) -> np.ndarray:
    nz, ny, nx = grid.shape_zyx
    out = np.zeros((3, 4, nz, ny, nx), np.float32)
    out[:] = np.asarray(coefficients, np.float32)[None, :, None, None, None]
    return out


def test_continuum_field_above_an_infinite_floor_reads_back_its_irradiance():
    # The intensity a cube of side h accumulates from radiance L(w) is L h^2 P(w) (docs/physics.md).
    # Above an infinite Lambertian floor L = rho S / pi upwards; a downward receiver sees rho S.
    # Projected to band 0+1 and read back, the lookup must give rho S up to the SH truncation of
    # that hemispherical field (1.6% here).
    h, radiance = 0.25, 1.0 / math.pi
    up = DIRS[:, 2] > 0
    accumulated = radiance * h * h * np.abs(DIRS).sum(axis=1) * up
    coeffs = (sh.eval_band01(DIRS) * (accumulated * WEIGHTS)[:, None]).sum(axis=0)
    grid = make_grid((0, 0, 0), (1, 1, 1), 4)
    e = irradiance_cpu(uniform_volume(grid, coeffs), grid, [[0.5, 0.5, 0.5]], [[0, 0, -1]])
    assert abs(e[0, 0] / (math.pi * radiance) - 1.0) < 0.02


def test_isotropic_field():
    # Uniform radiance L everywhere: E = pi L on any receiver. Band 0 of A = L h^2 P is
    # Y00 L h^2 * integral(P) = Y00 L h^2 6 pi (<P> = 1.5); the band-0 read-back is exact.
    h, radiance = 0.5, 2.0
    grid = make_grid((0, 0, 0), (2, 2, 2), 4)
    a0 = sh.Y00 * radiance * h * h * 1.5 * 4 * math.pi
    e = irradiance_cpu(uniform_volume(grid, [a0, 0, 0, 0]), grid, [[1, 1, 1]] * 2, [[0, 0, 1], [0.6, 0.8, 0]])
    np.testing.assert_allclose(e, math.pi * radiance * 1.5 * sh.MEAN_INVERSE_PROJECTED_AREA, rtol=1e-6)


def test_trilinear_between_centres_and_half_cell_normal_offset():
    grid = make_grid((0, 0, 0), (4, 1, 1), (4, 1, 1))  # 1 m cells along x
    vol = np.zeros((3, 4) + grid.shape_zyx, np.float32)
    vol[:, 0, 0, 0, :] = np.arange(4, dtype=np.float32)  # band 0 = x index
    # A receiver at x = 1.0 with normal +x reads at x = 1.5, the centre of cell 1.
    e = irradiance_cpu(vol, grid, [[1.0, 0.5, 0.5], [1.25, 0.5, 0.5], [-5, 0.5, 0.5]], [[1, 0, 0], [1, 0, 0], [1, 0, 0]])
    scale = sh.MEAN_INVERSE_PROJECTED_AREA * sh.COSINE_LOBE_BAND0
    np.testing.assert_allclose(e[:, 0], [1.0 * scale, 1.25 * scale, 0.0], rtol=1e-6)


def test_zero_normal_and_negative_ringing_give_zero():
    grid = make_grid((0, 0, 0), (1, 1, 1), 2)
    vol = uniform_volume(grid, [1.0, 0.0, 1.5, 0.0])  # a strong +z lobe
    e = irradiance_cpu(vol, grid, [[0.5, 0.5, 0.5]] * 2, [[0, 0, 0], [0, 0, 1]])
    assert np.all(e == 0.0)  # the upward receiver sees the lobe's negative back: clamped


def test_gpu_lookup_matches_cpu(cpu, gpu):
    rng = np.random.default_rng(2)
    grid = make_grid((-1, -2, 0), (3, 2, 1.5), (9, 7, 5))
    vol = rng.uniform(0.0, 1.0, (3, 4) + grid.shape_zyx).astype(np.float32)
    vol[:, 1:] -= 0.5
    points = rng.uniform([-2, -3, -1], [4, 3, 2.5], (5000, 3))
    normals = rng.normal(size=(5000, 3))
    expected = cpu.irradiance(vol, grid, points, normals)
    got = gpu.irradiance(vol, grid, points, normals)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5 * expected.max())
    # The public entry point takes the same path, and fades beyond the box (lookup.bounds_fade).
    lv = LightVolume.from_intensity(grid, vol)
    np.testing.assert_allclose(lv.irradiance(points, normals, backend="gpu"), got * bounds_fade(grid, points)[:, None], rtol=1e-6)


def test_a_level_fades_to_zero_within_a_cell_beyond_its_box():
    # Inside the box the level reads its light as before; past a face it fades linearly to 0 over
    # one cell (lookup.bounds_fade), by the largest distance over the axes; both lookups, and the
    # volume's irradiance, which blends cascades from the coarsest level.
    from addon.engine.lookup import OUTSIDE_FADE_CELLS, volume_irradiance_cpu

    grid = make_grid((0, 0, 0), (2, 2, 2), 4)  # h = 0.5
    h = grid.cell_size
    assert OUTSIDE_FADE_CELLS == 1.0
    a0 = sh.Y00 * 2.0 * h * h * 1.5 * 4 * math.pi  # isotropic L = 2: E = 2 pi (test_isotropic_field)
    offset = LightVolume.from_intensity(grid, uniform_volume(grid, [a0, 0, 0, 0]))
    sh9 = np.zeros((3, 9) + grid.shape_zyx, np.float32)
    sh9[:, 0] = 2.0 * math.sqrt(4.0 * math.pi)
    visible = LightVolume(grid, sh9, probe_mask=np.ones(grid.shape_zyx, bool), lookup="visible")
    points = np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [2.0 + 0.25 * h, 1.0, 1.0], [1.0, -0.5 * h, 1.0],
                       [2.0 + 0.5 * h, 2.0 + 0.25 * h, 1.0], [1.0, 1.0, 2.0 + h], [-3.0, 1.0, 1.0]])
    fade = np.array([1.0, 1.0, 0.75, 0.5, 0.5, 0.0, 0.0])
    normals = np.tile([[0.0, 0.0, 1.0]], (len(points), 1))
    for volume in (offset, visible):
        for e in (volume_irradiance_cpu(volume, points, normals), volume.irradiance(points, normals)):
            np.testing.assert_allclose(e[0], 2.0 * math.pi, rtol=0.02)  # <1/P> 1.5 is 1 to 1.1% (test_isotropic_field)
            np.testing.assert_allclose(e, e[0] * fade[:, None], rtol=1e-5, atol=1e-6)
