"""Hard input, on both backends: grazing and upward suns, extreme strengths, albedos, scales and cell
sizes, odd grids, degenerate and very many triangles, empty scenes, several suns, very long
propagation, and property-based random scenes. Every output must be finite, irradiance
non-negative, and no step may hold more flux than was injected."""

from __future__ import annotations

import functools
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given
from hypothesis import settings as hyp_settings
from hypothesis import strategies as st

from addon.engine import SceneData, SceneError, Settings, Sun, bake, occlusion, planner, propagate
from addon.engine import rsm as rsm_stage
from addon.engine.gl import FixedPointSum
from addon.engine.grid import grid_for
from addon.engine.planner import NothingToBake
from lpv_testing import box, quad, relative_cell_difference

BACKENDS = ["cpu", "gpu"]


def need(backend, request):
    if backend == "gpu":
        request.getfixturevalue("gpu")


def floor(side, albedo=0.5, strength=2.0, sun=(0.0, 0.0, -1.0)) -> SceneData:
    h = side / 2.0
    tris = quad((-h, -h, 0.0), (side, 0.0, 0.0), (0.0, side, 0.0))
    return SceneData(tris, np.full((2, 3), albedo, np.float32), Sun(sun, (strength,) * 3))


def floor_bounds(side):
    """A box whose x-y extent is the floor: the RSM of a zenith sun then covers the floor exactly."""
    return ((-side / 2, -side / 2, -side / 16), (side / 2, side / 2, side / 2))


def sample_points(grid, n=500, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(grid.origin), np.array(grid.upper)
    p = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    return p, d / np.linalg.norm(d, axis=1, keepdims=True)


def projected_flux_bound(scene: SceneData, texel_sizes) -> np.ndarray:
    """An upper bound on the flux an RSM can see: per triangle albedo * E * (projected area +
    projected perimeter * t + 2 t^2). The texel centres inside a projected triangle have their
    texels inside the triangle grown by a square of side t, whose area is at most that, and every
    texel belongs to one triangle only."""
    tris = scene.triangles.astype(np.float64)
    total = np.zeros(3)
    for sun, t in zip(scene.suns, texel_sizes):
        d = np.asarray(sun.direction)
        proj = tris - (tris @ d)[..., None] * d
        area = 0.5 * np.linalg.norm(np.cross(proj[:, 1] - proj[:, 0], proj[:, 2] - proj[:, 0]), axis=1)
        perim = sum(np.linalg.norm(proj[:, b] - proj[:, a], axis=1) for a, b in ((0, 1), (1, 2), (2, 0)))
        total += (scene.albedo.astype(np.float64) * (area + perim * t + 2 * t * t)[:, None]).sum(axis=0) * np.asarray(sun.irradiance)
    return total


def check_sane(vol, scene=None, backend="cpu"):
    """Finite volume, finite non-negative irradiance on both lookups, flux bookkeeping within what
    was injected (and within what the RSM could see)."""
    assert np.all(np.isfinite(vol.intensity_sh))
    flux = {k: np.array(v) for k, v in vol.stats["flux"].items()}
    for k, v in flux.items():
        assert np.all(np.isfinite(v)), k
    injected = flux["injected"]
    assert np.all(injected >= 0.0)
    assert np.all(flux["in_last_step"] <= injected * (1 + 1e-4) + 1e-30)
    assert np.all(flux["occluded"] >= -1e-4 * injected - 1e-30)
    if scene is not None:
        bound = projected_flux_bound(scene, vol.stats["rsm_texel_size"])
        assert np.all(flux["reflected_in_rsm"] <= bound * (1 + 1e-5) + 1e-30)
    p, n = sample_points(vol.grid)
    for lookup in ("cpu", backend):
        e = vol.irradiance(p, n, backend=lookup)
        assert np.all(np.isfinite(e)) and np.all(e >= 0.0)
    return flux


def bake_both(scene, request, **kw):
    request.getfixturevalue("gpu")
    vols = [bake(scene, Settings(backend=b, **kw)) for b in BACKENDS]
    for vol, b in zip(vols, BACKENDS):
        check_sane(vol, scene, b)
    return vols


def assert_agree(vol_cpu, vol_gpu, tol=1e-3):
    assert relative_cell_difference(vol_cpu.intensity_sh, vol_gpu.intensity_sh) < tol
    np.testing.assert_allclose(vol_gpu.stats["flux"]["injected"], vol_cpu.stats["flux"]["injected"], rtol=tol)


# --- 1. sun directions -----------------------------------------------------------------------------

GRAZE = math.radians(0.1)
DIRECTIONS = {
    "grazing_x": (math.cos(GRAZE), 0.0, -math.sin(GRAZE)),
    "grazing_diagonal": (math.cos(GRAZE) / math.sqrt(2), math.cos(GRAZE) / math.sqrt(2), -math.sin(GRAZE)),
    "straight_down": (0.0, 0.0, -1.0),
    "from_below": (0.0, 0.0, 1.0),
    "along_x_axis": (1.0, 0.0, 0.0),
    "along_y_axis": (0.0, -1.0, 0.0),
    "diagonal_down": (1.0, 1.0, -1.0),
    "diagonal_up": (-1.0, 1.0, 1.0),
}


def floor_and_box(sun_direction) -> SceneData:
    tris = np.concatenate([quad((-2, -2, 0), (4, 0, 0), (0, 4, 0)), box((-0.53, -0.41, 0.0), (0.61, 0.47, 0.87))])
    return SceneData(tris, np.full((len(tris), 3), 0.6, np.float32), Sun(sun_direction, (3.0, 2.0, 1.0)))


@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_sun_directions(name, request):
    scene = floor_and_box(DIRECTIONS[name])
    vol_cpu, vol_gpu = bake_both(scene, request, resolution=8, bounds=((-2, -2, -1), (2, 2, 1.5)), iterations=6, rsm_size=64)
    assert_agree(vol_cpu, vol_gpu)
    assert np.all(np.array(vol_cpu.stats["flux"]["injected"]) > 0.0)  # the box is lit from every side


def test_sun_from_below_lights_the_underside():
    """A floor lit from below is the z-mirror of a floor lit from above (grid symmetric in z)."""
    bounds = ((-2, -2, -2), (2, 2, 2))
    kw = dict(resolution=8, bounds=bounds, iterations=8, rsm_size=64, backend="cpu")
    up = bake(floor(4.0, sun=(0, 0, 1)), Settings(**kw))
    down = bake(floor(4.0, sun=(0, 0, -1)), Settings(**kw))
    for vol in (up, down):
        np.testing.assert_allclose(vol.stats["flux"]["reflected_in_rsm"], 0.5 * 2.0 * 16.0, rtol=1e-5)
    mirrored = down.intensity_sh[:, :, ::-1].copy()
    mirrored[:, 2] *= -1.0  # the z coefficient changes sign under z -> -z
    assert relative_cell_difference(up.intensity_sh, mirrored) < 1e-4
    below = up.irradiance([(0.3, 0.2, -0.5)], [(0, 0, 1)])[0]
    above = up.irradiance([(0.3, 0.2, 0.5)], [(0, 0, -1)])[0]
    assert np.all(below > 10 * above)


# --- 2, 3, 7. strengths, albedo, scales, cell sizes -------------------------------------------------


@functools.lru_cache(maxsize=None)
def reference_ratio():
    """E / (albedo S) at receivers above an 8 m floor (unit scale): every scale and strength must
    give the same numbers at the corresponding points."""
    return _ratio(8.0, 2.0, "cpu")


def _receivers(side):
    heights = np.array([0.75, 1.25, 1.75, 2.25]) * side / 8
    points = np.stack([np.full(4, 0.1 * side / 8), np.full(4, -0.2 * side / 8), heights], axis=1)
    return points, np.tile([0.0, 0.0, -1.0], (4, 1))


def _ratio(side, strength, backend, albedo=0.5):
    scene = floor(side, albedo=albedo, strength=strength)
    vol = bake(scene, Settings(resolution=8, bounds=floor_bounds(side), iterations=8, rsm_size=64, backend=backend))
    p, n = _receivers(side)
    return vol, vol.irradiance(p, n, backend=backend)[:, 0] / (albedo * strength)


# (floor side in metres, sun strength W/m^2): scene scales 1e-3 and 1e4 m, cells 1e-4 and 1e3 m
# (8 cells across), strengths 1e-6 and 1e6, and the two storage-precision extremes: a very bright
# sun on tiny cells, a very dim one on huge cells.
EXTREMES = [(1e-3, 2.0), (1e4, 2.0), (8e-4, 2.0), (8e3, 2.0), (8.0, 1e-6), (8.0, 1e6), (8e-4, 1e6), (8e3, 1e-6), (8e-4, 1e-6), (8e3, 1e6)]


@pytest.mark.parametrize("side,strength", EXTREMES)
def test_extreme_scales_and_strengths(side, strength, request):
    request.getfixturevalue("gpu")
    ref = reference_ratio()[1]
    vols = []
    for backend in BACKENDS:
        vol, ratio = _ratio(side, strength, backend)
        check_sane(vol, None, backend)
        assert vol.grid.cell_size == pytest.approx(side / 8)
        # Injected flux = albedo * S * the floor's area (the RSM covers the floor exactly).
        np.testing.assert_allclose(vol.stats["flux"]["reflected_in_rsm"], 0.5 * strength * side * side, rtol=1e-5)
        # Irradiance scales as S, and as 1/h^2 in the lookup against h^2 in the flux: the
        # scale-free ratio is the same at every scale (no flush to zero, no overflow).
        assert np.all(ratio > 0.01)
        np.testing.assert_allclose(ratio, ref, rtol=1e-3)
        vols.append(vol)
    assert_agree(*vols)
    print(f"\nside {side:g} m, S {strength:g}: E/(rho S) = {np.round(ref, 4)}; cpu/gpu cell diff "
          f"{relative_cell_difference(vols[0].intensity_sh, vols[1].intensity_sh):.1e}")


def test_fixed_point_quantum_at_the_extremes(gpu):
    """The quantum stays a normal float32 (the shader's uniform) and no sum can overflow, for the
    brightest and dimmest texels the extremes above produce."""
    for bound in (1e-45, 1e-30, 1e-22, 1e-12, 1.0, 1e12, 1e16):  # 1e-45, 1e-30: the quantum's floor
        for n in (1, 1 << 12, 1 << 24):
            s = FixedPointSum(gpu.gpu, coefficients=1, slots=1, bound=bound, contributions=n)
            try:
                q = s.quantum
                assert np.isfinite(np.float32(q)) and np.float32(q) >= np.finfo(np.float32).tiny
                assert q == float(np.float32(q))  # what the shader's float uniform holds
                assert n * bound / q <= 2.0**62 * (1 + 1e-6)  # no overflow of the signed counter
                assert bound / q <= 2.0**52 * (1 + 1e-6)  # one contribution exact in a double
            finally:
                s.release()


@pytest.mark.parametrize("backend", BACKENDS)
def test_albedo_zero_one_and_above_one(backend, request):
    need(backend, request)
    kw = dict(resolution=8, bounds=floor_bounds(8.0), iterations=6, rsm_size=64, backend=backend)
    # A black floor reflects nothing: no bake, one line that says why (planner.NothingToBake).
    with pytest.raises(NothingToBake, match="lights no surface that reflects light"):
        bake(floor(8.0, albedo=0.0), Settings(**kw))
    white_scene = floor(8.0, albedo=1.0)
    assert white_scene.warnings == []
    white = bake(white_scene, Settings(**kw))
    np.testing.assert_allclose(white.stats["flux"]["reflected_in_rsm"], 2.0 * 64.0, rtol=1e-5)
    assert white.stats["warnings"] == []
    bright_scene = floor(8.0, albedo=2.5)
    assert np.all(bright_scene.albedo == 1.0)
    assert len(bright_scene.warnings) == 1 and "clamped to 1" in bright_scene.warnings[0]
    bright = bake(bright_scene, Settings(**kw))
    assert bright.stats["warnings"] == bright_scene.warnings
    np.testing.assert_array_equal(bright.intensity_sh, white.intensity_sh)
    # The constructor still takes (triangles, albedo, sun), by position or name.
    SceneData(triangles=white_scene.triangles, albedo=white_scene.albedo, sun=white_scene.sun)


@pytest.mark.parametrize("dims", [(1, 64, 3), (2, 2, 2), (1, 1, 1), (64, 1, 1), (3, 1, 5)])
def test_odd_grids(dims, request):
    scene = floor_and_box((0.3, 0.2, -1.0))
    vol_cpu, vol_gpu = bake_both(scene, request, resolution=dims, bounds=((-2, -2, -0.5), (2, 2, 1.5)), iterations=5, rsm_size=256)
    assert vol_cpu.grid.dims == dims
    assert_agree(vol_cpu, vol_gpu)


# --- 4. degenerate triangles ----------------------------------------------------------------------


def _bake_flux(tris, albedo=0.5, backend="cpu", rsm_size=64, resolution=8, **extra):
    scene = SceneData(np.asarray(tris, np.float32), np.full((len(tris), 3), albedo, np.float32), Sun((0, 0, -1), (2.0,) * 3))
    vol = bake(scene, Settings(resolution=resolution, bounds=floor_bounds(8.0), iterations=6, rsm_size=rsm_size, backend=backend, **extra))
    check_sane(vol, scene, backend)
    return vol


@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_triangles(backend, request):
    need(backend, request)
    base = quad((-4, -4, 0), (8, 0, 0), (0, 8, 0))
    ref = _bake_flux(base, backend=backend)
    ref_flux = np.array(ref.stats["flux"]["injected"])
    zero_area = np.array([[[1, 1, 1], [1, 1, 1], [1, 1, 1]], [[0, 0, 1], [1, 1, 1], [2, 2, 1]]], np.float32)  # point, collinear
    needle = np.array([[[-3, 0, 0.5], [3, 1e-7, 0.5], [3, 0, 0.5]], [[0.2, 0.3, 0.4], [0.2, 0.3, 0.4 + 1e-6], [0.2 + 1e-7, 0.3, 0.4]]], np.float32)
    for extra in (zero_area, needle):
        vol = _bake_flux(np.concatenate([base, extra]), backend=backend)
        # A texel sees one surface whatever it is; with one albedo its flux is unchanged.
        np.testing.assert_allclose(vol.stats["flux"]["injected"], ref_flux, rtol=1e-4)
    with pytest.raises(NothingToBake):  # nothing with an area: the sun lights nothing
        _bake_flux(zero_area, backend=backend)
    duplicated = _bake_flux(np.concatenate([base, base]), backend=backend)
    np.testing.assert_allclose(duplicated.stats["flux"]["injected"], ref_flux, rtol=1e-6)
    flipped = _bake_flux(base[:, ::-1], backend=backend)
    np.testing.assert_allclose(flipped.intensity_sh, ref.intensity_sh, rtol=1e-5, atol=1e-7 * np.abs(ref.intensity_sh).max())
    single = _bake_flux(base[:1], backend=backend)
    # Half the floor, give or take the texels on its diagonal (64 of 64^2).
    np.testing.assert_allclose(single.stats["flux"]["injected"], 0.5 * ref_flux, rtol=1.0 / 64)


def subdivided_floor(side: float, n: int) -> np.ndarray:
    """An n x n grid of quads (2 n^2 triangles) covering the same square as quad(); vertices shared
    exactly between neighbours."""
    g = np.linspace(-side / 2, side / 2, n + 1).astype(np.float32)
    x, y = np.meshgrid(g, g, indexing="xy")
    v = np.stack([x, y, np.zeros_like(x)], axis=-1)
    a, b, c, d = v[:-1, :-1], v[:-1, 1:], v[1:, 1:], v[1:, :-1]
    t1 = np.stack([a, b, c], axis=2).reshape(-1, 3, 3)
    t2 = np.stack([a, c, d], axis=2).reshape(-1, 3, 3)
    return np.concatenate([t1, t2])


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_million_coplanar_triangles(backend, request):
    need(backend, request)
    tris = subdivided_floor(8.0, 708)
    assert len(tris) > 1_000_000
    two = _bake_flux(quad((-4, -4, 0), (8, 0, 0), (0, 8, 0)), backend=backend, rsm_size=256, resolution=16)
    start = time.perf_counter()
    many = _bake_flux(tris, backend=backend, rsm_size=256, resolution=16)
    seconds = time.perf_counter() - start
    print(f"\n{backend}: {len(tris):,} coplanar triangles baked in {seconds:.2f} s "
          f"(stages: {', '.join(f'{k} {v:.2f}' for k, v in many.stats['seconds'].items())})")
    np.testing.assert_allclose(many.stats["flux"]["injected"], two.stats["flux"]["injected"], rtol=1e-4)
    # The RSM sees the same plane texel for texel, so without occlusion the volumes agree. (With
    # occlusion they differ near the floor: a sub-triangle adds its area to the corner cell of its
    # centroid, and the two tessellations put the 1/8-cell quantisation in different places.)
    free = [_bake_flux(t, backend=backend, rsm_size=256, resolution=16, occlusion=False) for t in (tris, quad((-4, -4, 0), (8, 0, 0), (0, 8, 0)))]
    assert relative_cell_difference(free[0].intensity_sh, free[1].intensity_sh) < 1e-3


# --- 5. empty scenes, several suns ------------------------------------------------------------------


@pytest.mark.parametrize("bounds", [None, ((-1, -1, -1), (1, 1, 1))])
def test_empty_scene_is_refused_at_bake_time(bounds):
    scene = SceneData(np.zeros((0, 3, 3)), np.zeros((0, 3)), Sun((0, 0, -1), (1, 1, 1)))
    with pytest.raises(SceneError, match="no triangles"):
        bake(scene, Settings(bounds=bounds, backend="cpu"))


@pytest.mark.parametrize("backend", BACKENDS)
def test_several_suns_add_up(backend, request):
    need(backend, request)
    tris = np.concatenate([quad((-2, -2, 0), (4, 0, 0), (0, 4, 0)), box((-0.53, -0.41, 0.0), (0.61, 0.47, 0.87))])
    albedo = np.full((len(tris), 3), 0.6, np.float32)
    suns = [Sun((0.3, 0.2, -1.0), (3.0, 2.0, 1.0)), Sun((-1.0, 0.5, -0.4), (0.5, 1.0, 2.0)), Sun((0, 0, 1), (1.0, 1.0, 1.0))]
    kw = dict(resolution=8, bounds=((-2, -2, -1), (2, 2, 1.5)), iterations=6, rsm_size=64, backend=backend)
    together = bake(SceneData(tris, albedo, suns), Settings(**kw))
    apart = [bake(SceneData(tris, albedo, s), Settings(**kw)) for s in suns]
    assert together.stats["suns"] == 3
    np.testing.assert_allclose(together.stats["flux"]["injected"], np.sum([v.stats["flux"]["injected"] for v in apart], axis=0), rtol=1e-5)
    check_sane(together, SceneData(tris, albedo, suns), backend)
    # Injection is linear in the suns: with no propagation the volumes add up cell by cell.
    # (Propagation is not linear: the negative-lobe clamp and its renormalisation act on each
    # cell's total, so the propagated volumes of separate suns do not add up exactly.)
    kw["iterations"] = 0
    injected = bake(SceneData(tris, albedo, suns), Settings(**kw)).intensity_sh
    total = np.sum([bake(SceneData(tris, albedo, s), Settings(**kw)).intensity_sh.astype(np.float64) for s in suns], axis=0)
    assert relative_cell_difference(injected, total) < 1e-4


# --- 6. ten thousand propagation steps ---------------------------------------------------------------

STEPS = 10_000


def _long_run_inputs(backend):
    scene = floor_and_box((0.3, 0.2, -1.0))
    grid = grid_for(scene.bounds(), ((-2, -2, -0.5), (2, 2, 3.5)), 6)
    assert grid.dims == (6, 6, 6)
    sun = scene.suns[0]
    view = rsm_stage.make_view(grid, scene, sun, 64)
    rsm = backend.render_rsm(rsm_stage.prepare_triangles(scene, sun, view), view)
    injected, _ = backend.inject([rsm], grid)
    blocking = backend.geometry_volume(occlusion.prepare_triangles(scene.triangles, grid), grid)
    transmittance = backend.face_transmittance(blocking, grid)
    backend.release(rsm, blocking)
    return grid, injected, transmittance


def _check_long_run(fluxes, accumulated_history, injected_flux):
    fluxes = np.array(fluxes)
    assert np.all(np.isfinite(fluxes))
    assert np.all(fluxes <= injected_flux * (1 + 1e-4)), float((fluxes / injected_flux).max())
    last, before = accumulated_history
    assert np.all(np.isfinite(last))
    change = np.abs(last - before).max() / np.abs(last).max()
    assert change < 1e-6, change
    return change


def test_ten_thousand_steps_cpu(cpu):
    grid, injected, transmittance = _long_run_inputs(cpu)
    injected_flux = propagate.total_flux(injected)
    state = injected.astype(np.float32)
    accumulated = state.astype(np.float64)
    fluxes, snapshot = [], None
    start = time.perf_counter()
    for k in range(STEPS):
        state, *_ = propagate.step_cpu(state, transmittance)
        accumulated += state
        fluxes.append(propagate.total_flux(state))
        if k == STEPS - 101:
            snapshot = accumulated.copy()
    change = _check_long_run(fluxes, (accumulated, snapshot), injected_flux)
    assert np.all(np.isfinite(state))
    print(f"\ncpu: {STEPS} steps in {time.perf_counter() - start:.1f} s, last-100-step change {change:.1e}, "
          f"flux in step 1 / injected {np.array(fluxes[0]) / injected_flux}")


def test_ten_thousand_steps_gpu(gpu):
    grid, injected, transmittance = _long_run_inputs(gpu)
    injected_flux = propagate.total_flux(gpu.read_grid(injected, grid, 4))
    run = propagate.PropagationGpu(gpu.gpu, grid, injected, transmittance)
    fluxes, snapshot = [], None
    start = time.perf_counter()
    try:
        for k in range(STEPS):
            run.run(1)
            state = np.frombuffer(run.state.read(), dtype=np.float32)
            fluxes.append(propagate.total_flux(state.reshape(3, 4, -1)))
            if k == STEPS - 101:
                snapshot = np.frombuffer(run.accumulated.read(), dtype=np.float32).astype(np.float64)
        accumulated = np.frombuffer(run.accumulated.read(), dtype=np.float32).astype(np.float64)
        assert np.all(np.isfinite(state))
    finally:
        run.release()
        gpu.release(transmittance)
    change = _check_long_run(fluxes, (accumulated, snapshot), injected_flux)
    print(f"\ngpu: {STEPS} steps in {time.perf_counter() - start:.1f} s, last-100-step change {change:.1e}")


# --- 8. property-based ----------------------------------------------------------------------------

unit = st.floats(-1.0, 1.0, allow_nan=False)
direction = st.tuples(unit, unit, unit).filter(lambda d: np.linalg.norm(d) > 0.1)  # upward included
albedo_value = st.one_of(st.just(0.0), st.floats(0.0, 1.0))


@st.composite
def small_scenes(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    n = draw(st.integers(1, 12))
    centres = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 0.9], (n, 1, 3))
    tris = np.concatenate([quad((-1, -1, 0), (2, 0, 0), (0, 2, 0)), centres + rng.normal(0, 0.3, (n, 3, 3))]).astype(np.float32)
    albedo = np.full((len(tris), 3), draw(albedo_value), np.float32)
    if draw(st.booleans()):
        albedo = rng.uniform(0.0, 1.0, albedo.shape).astype(np.float32)
    return SceneData(tris, albedo, Sun(draw(direction), (2.0, 1.0, 0.5)))


bake_settings = st.fixed_dictionaries(
    {
        "resolution": st.tuples(st.integers(1, 8), st.integers(1, 8), st.integers(1, 8)),
        "iterations": st.integers(0, 6),
        "rsm_size": st.integers(16, 64),
        "occlusion": st.booleans(),
    }
)
PROPERTY = hyp_settings(max_examples=15, deadline=None, derandomize=True,
                        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@PROPERTY
@given(scene=small_scenes(), kw=bake_settings)
def test_property_random_scenes_backends_agree(gpu, scene, kw):
    bounds = ((-1.2, -1.2, -0.3), (1.2, 1.2, 1.5))
    try:
        vol_cpu = bake(scene, Settings(bounds=bounds, backend="cpu", **kw))
    except NothingToBake:  # no texel of a small shadow map sees a lit surface: so on the GPU too
        with pytest.raises(NothingToBake):
            bake(scene, Settings(bounds=bounds, backend="gpu", **kw))
        return
    vol_gpu = bake(scene, Settings(bounds=bounds, backend="gpu", **kw))
    check_sane(vol_cpu, scene, "cpu")
    check_sane(vol_gpu, scene, "gpu")
    assert relative_cell_difference(vol_cpu.intensity_sh, vol_gpu.intensity_sh) < 1e-3
    p, n = sample_points(vol_cpu.grid, 300, seed=1)
    e_cpu, e_gpu = vol_cpu.irradiance(p, n), vol_gpu.irradiance(p, n, backend="gpu")
    significant = e_cpu >= 1e-3 * e_cpu.max() if e_cpu.max() > 0 else np.zeros(e_cpu.shape, bool)
    if significant.any():
        assert (np.abs(e_gpu - e_cpu)[significant] / e_cpu[significant]).max() < 1e-3


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), sun=st.tuples(unit, unit).filter(lambda d: abs(d[0]) + abs(d[1]) > 0.1), kw=bake_settings,
       half_size=st.integers(8, 32))
def test_property_mirror_symmetry(seed, sun, kw, half_size):
    """A scene mirrored in x with a sun in the y-z plane (upward too) gives an x-mirrored volume.
    The shadow map's side is even: with an odd side a column of texel centres lies on the mirror
    plane, and a texel there belongs to one of two mirrored triangles (the fill rule's tie), which
    no rasteriser can make symmetric."""
    kw = dict(kw, rsm_size=2 * half_size)
    rng = np.random.default_rng(seed)
    loose = rng.uniform([0.05, -0.8, 0.1], [0.9, 0.8, 0.9], (6, 1, 3)) + rng.normal(0, 0.2, (6, 3, 3))
    # Loose triangles stay off the mirror plane: a surface sample within grid.BOUNDARY_NUDGE
    # (6e-5 cell) of a boundary is binned up while its mirror image is binned down, and with an
    # odd cell count x = 0 is a corner-cell boundary that a triangle crossing it samples densely.
    loose[..., 0] = np.maximum(loose[..., 0], 0.02)
    # The floor's edges sit off round numbers: a texel centre exactly on an edge goes to one side by
    # the fill rule, which a mirror turns into the other side (the rasterisers' rule, not ours).
    half = np.concatenate([quad((0.0, -0.9871, 0.0), (0.9713, 0, 0), (0, 1.9742, 0)), loose]).astype(np.float32)
    tris = np.concatenate([half, half * np.array([-1.0, 1.0, 1.0], np.float32)])
    albedo_half = rng.uniform(0.0, 1.0, (len(half), 3))
    scene = SceneData(tris, np.concatenate([albedo_half, albedo_half]).astype(np.float32), Sun((0.0, sun[0], sun[1]), (3.0, 2.0, 1.0)))
    settings = Settings(bounds=((-1.2, -1.2, -0.3), (1.2, 1.2, 1.5)), backend="cpu", **kw)
    # Exact ties are not mirror-symmetric under any floor() binning: a VPL exactly on a cell
    # boundary goes up, its mirror image goes up too, i.e. to the other side. The floor's VPLs sit
    # on the texel-centre lattice (a sun in the y-z plane maps x to a texel axis), which meets the
    # cell boundaries exactly when texel and cell sizes are commensurate; such draws are skipped.
    grid = grid_for(scene.bounds(), settings.bounds, settings.resolution)
    view = rsm_stage.make_view(grid, scene, scene.suns[0], settings.rsm_size)
    axis = view.up if abs(view.up[0]) > 0.5 else view.right
    corner = view.corner_uv[0 if axis is view.right else 1]
    x = (corner + (np.arange(settings.rsm_size) + 0.5) * view.texel_size) * axis[0]
    u = (x - grid.origin[0]) / grid.cell_size
    assume(np.abs(u - np.round(u)).min() > 1e-3)
    try:
        vol = bake(scene, settings)
    except planner.NothingToBake:
        # A sun along the floor (hypothesis found (0, 1, 0)) may light nothing a 16^2 shadow map
        # sees: a clear error, checked elsewhere, not a volume to mirror.
        assume(False)
    check_sane(vol, scene)
    a = vol.intensity_sh
    mirrored = a[..., ::-1].copy()
    mirrored[:, 3] *= -1.0
    assert relative_cell_difference(a, mirrored, threshold=1e-3) < 1e-4


def test_auto_bounds_put_floor_vpls_on_a_cell_boundary_and_both_backends_agree(request):
    """Auto bounds put the lowest surface on a cell-centre plane, so every floor VPL (half a cell
    above it) lies exactly on a cell boundary: grid.BOUNDARY_NUDGE sends it to the upper cell on
    both backends, whatever their rounding."""
    # A tower taller than the floor is wide: z is the longest axis, which gets the half-cell margin.
    tris = np.concatenate([quad((-2, -2, 0), (4, 0, 0), (0, 4, 0)), box((-0.53, -0.41, 0.0), (0.61, 0.47, 5.0))])
    scene = SceneData(tris, np.full((len(tris), 3), 0.6, np.float32), Sun((0.3, 0.2, -1.0), (3.0, 2.0, 1.0)))
    vol_cpu, vol_gpu = bake_both(scene, request, resolution=8, iterations=4, rsm_size=64)
    grid = vol_cpu.grid
    lowest = grid.origin[2] + 0.5 * grid.cell_size
    assert lowest == pytest.approx(0.0, abs=1e-12)  # the floor is on the first cell-centre plane
    assert_agree(vol_cpu, vol_gpu)
    from addon.engine.inject import vpl_cells

    _, inside = vpl_cells(np.array([[0.1, 0.2, 0.0]]), np.array([[0.0, 0.0, 1.0]]), grid)
    flat, _ = vpl_cells(np.array([[0.1, 0.2, 0.0]]), np.array([[0.0, 0.0, 1.0]]), grid)
    nx, ny, _ = grid.dims
    assert inside[0] and flat[0] // (nx * ny) == 1  # the cell above the floor's, not the floor's own
