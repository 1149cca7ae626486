"""Further bounces: surface samples cover the scene inside the grid, reinjection re-emits exactly
rho E A from both sides of every patch and keeps every watt of it, and the estimated extra
fraction tells a bright closed box (worth a second bounce) from a dark one (not worth it)."""

import math

import numpy as np
import pytest

from addon.engine import SceneData, Settings, Sun, bake, sh
from addon.engine.bounce import CHUNK_SAMPLES, estimated_extra_fraction, reinjection, surface_samples
from addon.engine.grid import make_grid
from addon.engine.propagate import total_flux
from lpv_testing import quad, random_scene

SUN = Sun((0.0, 0.0, -1.0), (1.0, 1.0, 1.0))


def triangle_areas(tris: np.ndarray) -> np.ndarray:
    t = tris.astype(np.float64)
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def uniform_volume(grid, intensity) -> np.ndarray:
    """Every cell holds the same isotropic intensity (band 0 only), per colour."""
    volume = np.zeros((3, 4) + grid.shape_zyx, dtype=np.float32)
    volume[:, 0] = np.asarray(intensity, dtype=np.float32)[:, None, None, None]
    return volume


def uniform_irradiance(grid, intensity) -> np.ndarray:
    """lookup.irradiance_cpu on a uniform isotropic volume, for any point and normal: trilinear
    interpolation (and clamp to edge) of a constant is that constant, band 1 is zero, so
    E = <1/P> / h^2 * 0.886227 * A00."""
    return sh.MEAN_INVERSE_PROJECTED_AREA / grid.cell_size**2 * sh.COSINE_LOBE_BAND0 * np.asarray(intensity)


# --- surface samples --------------------------------------------------------------------------------


def test_samples_inside_the_grid_carry_the_triangles_area_and_albedo():
    grid = make_grid((-1, -1, -1), (1, 1, 1), 8)
    rng = np.random.default_rng(3)
    inside = (rng.uniform(-0.6, 0.6, (30, 1, 3)) + rng.uniform(-0.3, 0.3, (30, 3, 3))).astype(np.float32)
    degenerate = np.array([[[0, 0, 0], [0.5, 0.5, 0.5], [1, 1, 1]]], dtype=np.float32) * 0.5
    outside = quad((2, 2, 2), (1, 0, 0), (0, 1, 0))
    # Reaches 10 m across a 2 m grid: clipped to the grid (each triangle keeps 1 m^2 of it).
    huge_floor = quad((-5, -0.5, 0.1), (10, 0, 0), (0, 1, 0))
    tris = np.concatenate([inside, degenerate, outside, huge_floor])
    albedo = rng.uniform(0.0, 1.0, (len(tris), 3)).astype(np.float32)
    samples = surface_samples(SceneData(tris, albedo, SUN), grid)

    expected_area = triangle_areas(inside).sum() + 2.0
    np.testing.assert_allclose(samples.area.sum(), expected_area, rtol=1e-9)
    # Each patch carries its own triangle's albedo (the clipped pieces are reordered internally).
    expected_reflectance = triangle_areas(inside) @ albedo[: len(inside)] + albedo[-2] + albedo[-1]
    np.testing.assert_allclose(samples.albedo.T @ samples.area, expected_reflectance, rtol=1e-6)
    assert np.all((samples.points >= grid.origin) & (samples.points <= grid.upper))
    np.testing.assert_allclose(np.linalg.norm(samples.normals, axis=1), 1.0, rtol=1e-12)
    # Every patch is a triangle with edges <= spacing * h, so its area is at most sqrt(3)/4 of the
    # square of that (the equilateral triangle's).
    assert samples.area.max() <= math.sqrt(3.0) / 4.0 * (0.5 * grid.cell_size) ** 2 * (1 + 1e-12)


@pytest.mark.parametrize("spacing", [0.5, 0.125])
def test_a_triangle_cut_by_the_grid_keeps_its_area_inside(spacing):
    # 1 m x 1 m, half of it beyond the grid's x = 1 face. Patches are kept by their centroid, so
    # the kept area misses the exact 0.5 m^2 by at most the patches the face cuts: the cut's
    # length (1 m) times a patch's width (<= spacing * h).
    grid = make_grid((-1, -1, -1), (1, 1, 1), 8)
    tris = quad((0.5, -0.5, 0.3), (1, 0, 0), (0, 1, 0))
    samples = surface_samples(SceneData(tris, np.full((2, 3), 0.5, np.float32), SUN), grid, spacing)
    assert abs(samples.area.sum() - 0.5) <= 1.0 * spacing * grid.cell_size
    assert samples.points[:, 0].max() <= 1.0


# --- reinjection ------------------------------------------------------------------------------------


@pytest.mark.parametrize("chunk", [CHUNK_SAMPLES, 499])
def test_reinjection_reemits_rho_e_a_from_both_sides_and_keeps_it(chunk):
    scene, bounds = random_scene(1)
    grid = make_grid(*bounds, 10)
    samples = surface_samples(scene, grid)
    assert len(samples) > 3 * 499  # the small chunk really splits the samples
    intensity = (0.3, 1.0, 2.0)
    result = reinjection(uniform_volume(grid, intensity), grid, samples, chunk=chunk)
    expected = 2.0 * (samples.albedo.T @ samples.area) * uniform_irradiance(grid, intensity)
    np.testing.assert_allclose(result.flux, expected, rtol=1e-5)
    # The floor lies on the grid's bottom layer: its back side's VPLs land below the grid.
    assert result.flux_outside.min() > 0.0
    np.testing.assert_allclose(total_flux(result.intensity_sh) + result.flux_outside, result.flux, rtol=1e-5)


def test_each_side_lights_the_cell_in_front_of_it():
    grid = make_grid((0, 0, 0), (1, 1, 1), 4)  # h = 0.25
    tris = np.array([[[0.375, 0.375, 0.5], [0.5, 0.375, 0.5], [0.375, 0.5, 0.5]]], dtype=np.float32)
    samples = surface_samples(SceneData(tris, np.full((1, 3), 0.5, np.float32), SUN), grid)
    result = reinjection(uniform_volume(grid, (1.0, 1.0, 1.0)), grid, samples)
    band0 = result.intensity_sh[0, 0]
    lit = np.argwhere(band0 > 0.0)
    # The patch at z = 0.5 (a cell boundary) lights cell z = 2 from its front (+z) and z = 1 from
    # its back, half the flux each, each with its side's cosine lobe.
    np.testing.assert_array_equal(lit, [[1, 1, 1], [2, 1, 1]])
    ratio = sh.COSINE_LOBE_BAND1 / sh.COSINE_LOBE_BAND0
    np.testing.assert_allclose(result.intensity_sh[0, 2, 2, 1, 1] / band0[2, 1, 1], ratio, rtol=1e-6)
    np.testing.assert_allclose(result.intensity_sh[0, 2, 1, 1, 1] / band0[1, 1, 1], -ratio, rtol=1e-6)
    np.testing.assert_allclose(band0[2, 1, 1], band0[1, 1, 1], rtol=1e-6)


def test_no_albedo_or_no_light_reemits_nothing():
    scene, bounds = random_scene(2)
    grid = make_grid(*bounds, 8)
    dark = SceneData(scene.triangles, np.zeros_like(scene.albedo), scene.sun)
    for volume, sampled in (
        (uniform_volume(grid, (1.0, 1.0, 1.0)), dark),
        (np.zeros((3, 4) + grid.shape_zyx, np.float32), scene),
    ):
        result = reinjection(volume, grid, surface_samples(sampled, grid))
        np.testing.assert_array_equal(result.flux, 0.0)
        np.testing.assert_array_equal(result.flux_outside, 0.0)
        assert not result.intensity_sh.any()


def test_estimated_extra_fraction():
    assert estimated_extra_fraction([0.1, 0.2, 0.3], [1.0, 2.0, 3.0]) == pytest.approx(0.1)
    assert estimated_extra_fraction(np.zeros(3), np.zeros(3)) == 0.0
    assert estimated_extra_fraction([1e-9, 0.0, 0.0], np.zeros(3)) == math.inf


# --- when is a second bounce worth it ---------------------------------------------------------------


def box_with_opening(albedo: float) -> SceneData:
    """A closed unit box with a 0.4 m x 0.4 m hole in its ceiling; the sun shines in through it
    (and on the outside of the ceiling and two walls, whose light leaves)."""
    ceiling = [
        quad((0, 0, 1), (1, 0, 0), (0, 0.3, 0)),
        quad((0, 0.7, 1), (1, 0, 0), (0, 0.3, 0)),
        quad((0, 0.3, 1), (0.3, 0, 0), (0, 0.4, 0)),
        quad((0.7, 0.3, 1), (0.3, 0, 0), (0, 0.4, 0)),
    ]
    walls = [
        quad((0, 0, 0), (0, 1, 0), (1, 0, 0)),  # floor
        quad((0, 0, 0), (1, 0, 0), (0, 0, 1)),
        quad((0, 1, 0), (0, 0, 1), (1, 0, 0)),
        quad((0, 0, 0), (0, 0, 1), (0, 1, 0)),
        quad((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ]
    tris = np.concatenate(walls + ceiling)
    return SceneData(tris, np.full((len(tris), 3), albedo, np.float32), Sun((0.1, 0.05, -1.0), (3.0, 3.0, 3.0)))


def second_bounce(albedo: float) -> tuple[float, np.ndarray]:
    scene = box_with_opening(albedo)
    # Bounds with a margin, so that the lit ceiling's VPLs are in the grid too (all flux counted).
    settings = Settings(backend="cpu", resolution=12, bounds=((-0.25,) * 3, (1.25,) * 3), iterations=12, rsm_size=128)
    volume = bake(scene, settings)
    baked = np.asarray(volume.stats["flux"]["injected"])
    np.testing.assert_array_equal(volume.stats["flux"]["outside_grid_at_injection"], 0.0)
    result = reinjection(volume.intensity_sh, volume.grid, surface_samples(scene, volume.grid))
    np.testing.assert_allclose(total_flux(result.intensity_sh) + result.flux_outside, result.flux, rtol=1e-5)
    return estimated_extra_fraction(result.flux, baked), result.flux


def test_a_bright_closed_box_wants_a_second_bounce_and_a_dark_one_does_not():
    bright, bright_flux = second_bounce(0.9)
    dark, dark_flux = second_bounce(0.02)
    assert bright > 5 * 0.02  # measured 0.142
    assert dark < 0.02  # measured 0.0032
    # A bounce reflects at most rho of the light before it.
    assert bright < 0.9
    # Uniform albedo: the first bounce's flux, hence the whole (linear, scale-free) propagated
    # volume, scales with rho, and the reinjected flux with rho^2: the fraction goes as rho.
    np.testing.assert_allclose(bright / dark, 0.9 / 0.02, rtol=1e-4)
    np.testing.assert_allclose(bright_flux / dark_flux, (0.9 / 0.02) ** 2, rtol=1e-4)


def test_bounce_tail_sums_a_geometric_series_and_stays_bounded():
    """Bounces whose light falls by r per bounce (per colour): the tail after bounce K is the
    series' rest, bounce K r / (1 - r); a ratio above the brightest albedo is cut to it."""
    from addon.engine.bounce import bounce_tail

    rng = np.random.default_rng(3)
    shape = rng.uniform(0.5, 1.5, (3, 9, 4, 5, 6))
    r = np.array([0.3, 0.6, 0.9])
    bounce_k = [shape * (r ** k)[:, None, None, None, None] for k in range(3)]
    tail, ratio = bounce_tail(bounce_k[1], bounce_k[2], albedo_max=(1.0, 1.0, 1.0))
    np.testing.assert_allclose(ratio, r)
    exact = sum(shape * (r ** k)[:, None, None, None, None] for k in range(3, 400))
    np.testing.assert_allclose(tail, exact, rtol=1e-9)
    capped, ratio = bounce_tail(bounce_k[1], bounce_k[2], albedo_max=(0.5, 0.5, 0.5))
    np.testing.assert_allclose(ratio, [0.3, 0.5, 0.5])
    np.testing.assert_allclose(capped[1], bounce_k[2][1])  # 0.5 / (1 - 0.5) = 1
    nothing, ratio = bounce_tail(np.zeros_like(shape), bounce_k[2], albedo_max=(1.0, 1.0, 1.0))
    assert not np.any(nothing) and not np.any(ratio)


def test_bounces_auto_weighs_each_probes_own_gain_not_the_volumes_sum():
    """light_gain: 90 bright probes over sunlit ground whose light dies (bounce 3 adds 1%) and 10
    dim ones in a white room that still gain 30% each bounce. Summed, the bounce adds 1.3% of the
    light, under the 2% threshold; at the mean probe 3.9%: bounces 'auto' goes on (bake.py says
    what stopping there cost on the held-out living room). Probes with no light do not count."""
    from addon.engine.bake import light_gain

    so_far = np.zeros((3, 9, 1, 1, 110))
    so_far[:, 0, 0, 0, :90] = 100.0
    so_far[:, 0, 0, 0, 90:100] = 10.0  # the last 10 stay dark: a sealed room's inside
    added = np.zeros_like(so_far)
    added[:, 0, 0, 0, :90] = 1.0
    added[:, 0, 0, 0, 90:100] = 3.0
    summed = added[:, 0].sum() / so_far[:, 0].sum()
    assert summed == pytest.approx(120 / 9100) and summed < 0.02
    assert light_gain(added, so_far) == pytest.approx((90 * 0.01 + 10 * 0.3) / 100)
    assert light_gain(added, np.zeros_like(so_far)) == 0.0


def test_the_tail_settles_once_the_bounce_ratio_stops_changing():
    """tail_unsettled: gain |f(r_K) - f(r_K-1)|, f(r) = r / (1 - r). Bounces of one ratio have a
    settled tail; a room (ratio 0.7) in sunlit ground (0.2) whose light dominates the sum at first
    moves its tail by more than 1% of the light until the room's ratio has taken over."""
    from addon.engine.bounce import TAIL_SETTLED_FRACTION, tail_unsettled

    shape = np.random.default_rng(5).uniform(0.5, 1.5, (3, 9, 2, 3, 4))
    one = [shape * 0.6**k for k in range(4)]
    assert tail_unsettled(one[1], one[2], one[3], 0.3, (0.9, 0.9, 0.9)) == pytest.approx(0.0, abs=1e-12)

    def two(k):
        b = np.zeros((3, 9, 1, 1, 20))
        b[:, 0, 0, 0, :18] = 100.0 * 0.2**k  # the ground
        b[:, 0, 0, 0, 18:] = 10.0 * 0.7**k  # the room
        return b

    def f(r):
        return r / (1.0 - r)

    moved = [tail_unsettled(two(k - 2), two(k - 1), two(k), 0.2, (0.9, 0.9, 0.9)) for k in range(2, 13)]
    ratios = [two(k)[0, 0].sum() / two(k - 1)[0, 0].sum() for k in range(1, 13)]
    np.testing.assert_allclose(moved, [0.2 * abs(f(ratios[k]) - f(ratios[k - 1])) for k in range(1, 12)], rtol=1e-9)
    assert max(moved) > TAIL_SETTLED_FRACTION and moved[-1] < TAIL_SETTLED_FRACTION
    # A ratio above the brightest albedo is bounded to it, as bounce_tail bounds it.
    assert tail_unsettled(one[1], one[2], one[3] * 3.0, 1.0, (0.65, 0.65, 0.65)) == pytest.approx(f(0.65) - f(0.6))
