"""The discrete-ordinates propagation (addon/engine/ordinates.py): its directions tile the sphere
symmetrically, a step keeps a uniform field and moves a beam along its own direction, flux is
conserved step by step (up to what leaves or is occluded), an infinite emitting plane gives its
radiance and irradiance back, an opaque wall blocks everything, and the GPU runs the same maths.
The seconds per step: python -m tools.bench.ordinates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from addon.engine import inject, ordinates
from addon.engine.grid import make_grid
from addon.engine.ordinates import (
    SHARED_FACE,
    Directions,
    OrdinatesGpu,
    cube_directions,
    inject_vpls,
    propagate_cpu,
    step_cpu,
    to_radiance_sh,
    total_flux,
)
from addon.engine.propagate import DIRECTIONS, FACES, polygon_solid_angle
from addon.engine.volume import LightVolume

RESOLUTIONS = (2, 4, 6)


def cube_grid(nx, ny, nz, cell_size=1.0):
    return make_grid((0.0, 0.0, 0.0), (nx * cell_size, ny * cell_size, nz * cell_size), (nx, ny, nz))


def random_transmittance(seed: int, grid, lowest: float) -> list[np.ndarray]:
    """The classic list: for the x, y, z faces (5, ...) over the grid with that axis one shorter."""
    rng = np.random.default_rng(seed)
    out = []
    for axis in range(3):
        shape = [5] + list(grid.shape_zyx)
        shape[3 - axis] -= 1
        out.append(rng.uniform(lowest, 1.0, shape).astype(np.float32))
    return out


def random_source(seed: int, grid, directions, vpls: int = 300):
    """A scene-like source: Lambertian VPLs with random positions, normals and colours."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(np.asarray(grid.origin), np.asarray(grid.upper), (vpls, 3))
    normals = rng.normal(size=(vpls, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    flux = rng.uniform(0.0, 1.0, (vpls, 3))
    return inject_vpls(positions, normals, flux, grid, directions)[0]


def mirror_images(directions: Directions, d: int) -> Directions:
    """The 8 mirror images of direction d, one per octant: a valid direction set (directions never
    mix, so each one propagates as it does in the full set) small enough for a 48^3 grid."""
    signs = np.array([[1 if (o >> a) & 1 else -1 for a in range(3)] for o in range(8)])
    vectors = signs * np.abs(directions.vectors[d])
    pick = [int(np.argmin(np.linalg.norm(directions.vectors - v, axis=1))) for v in vectors]
    return Directions(directions.resolution, directions.vectors[pick], directions.solid_angle[pick], directions.l1_norm[pick],
                      directions.axis_weight[pick])


def relative_cell_difference(a: np.ndarray, b: np.ndarray, threshold: float = 1e-3) -> float:
    """Largest |a - b| over (direction, colour, cell) relative to the cell's largest radiance in
    that colour, over the cells holding at least `threshold` of the peak."""
    magnitude = np.abs(a).max(axis=0, keepdims=True)
    significant = np.broadcast_to(magnitude >= threshold * magnitude.max(), a.shape)
    diff = np.abs(a.astype(np.float64) - b) / np.maximum(np.broadcast_to(magnitude, a.shape), 1e-30)
    return float(diff[significant].max()) if significant.any() else 0.0


# --- 1. directions ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", RESOLUTIONS)
def test_directions_tile_the_sphere(n):
    directions = cube_directions(n)
    assert directions.count == 6 * n * n
    np.testing.assert_allclose(np.linalg.norm(directions.vectors, axis=1), 1.0, atol=1e-15)
    assert directions.solid_angle.min() > 0.0
    assert abs(directions.solid_angle.sum() - 4.0 * math.pi) < 1e-12
    # Each texel's closed-form solid angle against the Van Oosterom-Strackee formula of its quad.
    edges = np.linspace(-1.0, 1.0, n + 1)
    texel = 2.0 / n
    for w, omega in zip(directions.vectors, directions.solid_angle):
        axis = int(np.argmax(np.abs(w)))
        centre = w / abs(w[axis])  # on the face at distance 1
        b, c = [a for a in range(3) if a != axis]
        assert np.min(np.abs(edges - (centre[b] - 0.5 * texel))) < 1e-12  # a texel centre
        quad = np.array([centre + 0.5 * texel * (sb * np.eye(3)[b] + sc * np.eye(3)[c]) for sb, sc in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        assert abs(polygon_solid_angle(quad) - omega) < 1e-12
    # Stored octant by octant (the step's views rely on it), D / 8 each.
    octant = (directions.vectors > 0.0) @ np.array([1, 2, 4])
    np.testing.assert_array_equal(octant, np.repeat(np.arange(8), directions.per_octant))
    np.testing.assert_allclose(directions.axis_weight.sum(axis=1), 1.0, rtol=1e-15)


@pytest.mark.parametrize("n", RESOLUTIONS)
@pytest.mark.parametrize("transform", ["swap x y", "swap y z", "flip x", "flip y", "flip z"])
def test_direction_set_is_symmetric(n, transform):
    directions = cube_directions(n)
    matrix = {"swap x y": [[0, 1, 0], [1, 0, 0], [0, 0, 1]], "swap y z": [[1, 0, 0], [0, 0, 1], [0, 1, 0]],
              "flip x": np.diag([-1, 1, 1]), "flip y": np.diag([1, -1, 1]), "flip z": np.diag([1, 1, -1])}[transform]
    mapped = directions.vectors @ np.asarray(matrix, dtype=np.float64).T
    distance = np.linalg.norm(mapped[:, None] - directions.vectors[None], axis=2)
    image = distance.argmin(axis=1)
    assert distance.min(axis=1).max() < 1e-12
    np.testing.assert_array_equal(np.sort(image), np.arange(directions.count))  # a permutation
    np.testing.assert_allclose(directions.solid_angle[image], directions.solid_angle, rtol=1e-12)


def test_odd_resolution_is_refused():
    with pytest.raises(ValueError):
        cube_directions(3)


def test_shared_face_entry_is_the_straight_through_face():
    # SHARED_FACE is the classic tables' far face: evaluated along the axis, the same entry for
    # both signs of the axis.
    for d, (axis, sign) in enumerate(DIRECTIONS):
        assert FACES.transmittance_index[d, SHARED_FACE] == SHARED_FACE
        np.testing.assert_allclose(FACES.central_direction[d, SHARED_FACE], sign * np.eye(3)[axis], atol=1e-15)


# --- 2. free space ------------------------------------------------------------------------------


@pytest.mark.parametrize("n", (2, 4))
def test_uniform_field_is_unchanged_in_the_interior(n):
    directions = cube_directions(n)
    grid = cube_grid(7, 6, 5)
    rng = np.random.default_rng(n)
    per_direction = rng.uniform(0.5, 2.0, (directions.count, 3)).astype(np.float32)
    state = np.broadcast_to(per_direction[:, :, None, None, None], ordinates.state_shape(grid, directions)).copy()
    new, occluded, left = step_cpu(state, None, grid, directions)
    interior = (slice(None), slice(None), slice(1, -1), slice(1, -1), slice(1, -1))  # every upstream neighbour inside
    np.testing.assert_allclose(new[interior], state[interior], rtol=1e-6)
    # Per direction: only the cells on its upwind faces lose (their inflow from outside is 0).
    for d in range(directions.count):
        upwind_boundary = np.zeros(grid.shape_zyx, dtype=bool)
        for axis in range(3):
            edge = [slice(None)] * 3
            edge[2 - axis] = 0 if directions.vectors[d, axis] > 0 else -1
            upwind_boundary[tuple(edge)] = True
        np.testing.assert_allclose(new[d][:, ~upwind_boundary], state[d][:, ~upwind_boundary], rtol=1e-6, err_msg=f"direction {d}")
        assert np.all(new[d][:, upwind_boundary] < state[d][:, upwind_boundary])
    np.testing.assert_array_equal(occluded, 0.0)
    assert left.min() > 0.0
    # Full transmittance is no occlusion.
    ones = [np.ones_like(t) for t in random_transmittance(0, grid, 0.0)]
    with_ones = step_cpu(state, ones, grid, directions)
    np.testing.assert_array_equal(with_ones[0], new)
    np.testing.assert_array_equal(with_ones[1], 0.0)


# --- 3. a beam ------------------------------------------------------------------------------------


def _beam_bins(directions: Directions) -> list[int]:
    """In the +++ octant: the most oblique bin and the one closest to the x axis."""
    first = 7 * directions.per_octant
    octant = directions.vectors[first:]
    return [first + int(np.argmax(octant.min(axis=1))), first + int(np.argmax(octant[:, 0]))]


@pytest.mark.parametrize("n", (2, 4))
def test_a_beam_moves_along_its_direction(n):
    full = cube_directions(n)
    grid = cube_grid(48, 48, 48)
    steps = 32
    start = np.array([6, 6, 6])  # (x, y, z)
    for d_full in _beam_bins(full):
        directions = full if n == 2 else mirror_images(full, d_full)
        d = d_full if n == 2 else int(np.argmin(np.linalg.norm(directions.vectors - full.vectors[d_full], axis=1)))
        w = directions.vectors[d]
        source = np.zeros(ordinates.state_shape(grid, directions), dtype=np.float32)
        source[d, :, start[2], start[1], start[0]] = (1.0, 2.0, 3.0)
        result = propagate_cpu(source, None, grid, steps, directions)
        others = np.ones(directions.count, dtype=bool)
        others[d] = False
        assert not result.final[others].any() and not result.accumulated[others].any()  # nothing in other bins
        light = result.final[d, 0].astype(np.float64)  # (z, y, x)
        assert np.isclose(light.sum(), 1.0, rtol=1e-5)  # nothing has left yet
        z, y, x = np.meshgrid(*[np.arange(k) for k in grid.shape_zyx], indexing="ij")
        offset = np.stack([x, y, z], axis=-1) - start  # (z, y, x, 3)
        centroid = np.einsum("zyx,zyxi->i", light, offset)
        half_width = 0.5 * math.sqrt(directions.solid_angle[d])
        angle = math.acos(np.clip(np.dot(centroid, w) / np.linalg.norm(centroid), -1.0, 1.0))
        assert angle < half_width, (d_full, angle, half_width)
        along = offset @ w
        lateral = np.linalg.norm(offset - along[..., None] * w, axis=-1)
        spread = math.sqrt(np.sum(light * lateral**2)) / np.sum(light * along)
        assert spread < math.sqrt(directions.solid_angle[d]), (d_full, spread)
        # Each colour is carried the same way.
        np.testing.assert_allclose(result.final[d, 2], 3.0 * result.final[d, 0], rtol=1e-6)


# --- 4. flux ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", (2, 4))
@pytest.mark.parametrize("occlusion", [False, True])
def test_flux_is_conserved_every_step(n, occlusion):
    directions = cube_directions(n)
    grid = cube_grid(9, 8, 7, cell_size=0.5)
    source = random_source(3, grid, directions)
    transmittance = random_transmittance(4, grid, lowest=0.3) if occlusion else None
    injected = total_flux(source, grid, directions)
    state, left, occluded = source, np.zeros(3), np.zeros(3)
    states = [source.astype(np.float64)]
    for step in range(30):
        state, occ, lft = step_cpu(state, transmittance, grid, directions)
        left += lft
        occluded += occ
        states.append(state.astype(np.float64))
        np.testing.assert_allclose(total_flux(state, grid, directions) + left + occluded, injected, rtol=1e-5, err_msg=f"step {step + 1}")
    assert left.min() > 0.0
    assert (occluded.min() > 0.0) == occlusion
    result = propagate_cpu(source, transmittance, grid, 30, directions)
    np.testing.assert_allclose(result.flux_left_grid, left, rtol=1e-12)
    np.testing.assert_allclose(result.flux_occluded, occluded, rtol=1e-12)
    np.testing.assert_allclose(result.flux_injected, injected, rtol=1e-12)
    np.testing.assert_allclose(result.accumulated, np.sum(states, axis=0), rtol=1e-5, atol=1e-6 * np.abs(source).max())
    np.testing.assert_allclose(result.step_flux, [total_flux(s, grid, directions).sum() for s in states[1:]], rtol=1e-12)
    assert result.iterations_run == 30


def test_upwind_light_leaves_after_the_grid_diagonal():
    # Each step moves light one face crossing, always towards its octant: after nx + ny + nz - 2
    # steps nothing is left, and one step earlier a source in an upwind corner still shows.
    directions = cube_directions(2)
    grid = cube_grid(5, 4, 3)
    source = np.zeros(ordinates.state_shape(grid, directions), dtype=np.float32)
    source[7 * directions.per_octant, :, 0, 0, 0] = 1.0  # a +++ direction in the (0, 0, 0) corner
    bound = sum(grid.dims) - 2
    before = propagate_cpu(source, None, grid, bound - 1, directions)
    assert before.final[:, :, -1, -1, -1].max() > 0.0
    after = propagate_cpu(source, None, grid, bound, directions)
    assert not after.final.any()
    np.testing.assert_allclose(after.flux_left_grid, total_flux(source, grid, directions), rtol=1e-6)


# --- 5, 6. an infinite emitting plane ---------------------------------------------------------------

PLANE_RADIANCE = 2.0  # L_e, W m^-2 sr^-1
PLANE_WIDTH = {2: 32, 4: 64}  # cells: the grazing bins (w_z / |w_x| = 1 / (n - 1)) reach far along the plane


def _plane_iterations(directions: Directions, z_steps: int, tail: float = 1e-4) -> int:
    """Steps after which a cell z_steps layers above the dark layer below the plane has received
    all but `tail` of its light in every upward bin: a step moves light up with probability
    |w_z| / ||w||_1 (the slowest bins move 1 / ||w||_1 cells per step along w), so the light that
    has not yet come is P(Binomial(k, p) < z_steps), p the smallest such probability."""
    up = directions.vectors[:, 2] > 0.0
    p = float(directions.axis_weight[up, 2].min())
    k = z_steps
    while sum(math.comb(k, j) * p**j * (1.0 - p) ** (k - j) for j in range(z_steps)) > tail:
        k += 1
    return k


def _emitting_plane(n: int, layers: int, checked_layers: int):
    """A plane of radiance PLANE_RADIANCE at z = h across the whole grid (one VPL of flux
    pi L_e h^2 per cell: they land in layer 1, half a cell in front), propagated until layers
    1 .. checked_layers have converged."""
    directions = cube_directions(n)
    width = PLANE_WIDTH[n]
    grid = cube_grid(width, width, layers, cell_size=0.25)
    h = grid.cell_size
    centres = (np.arange(width) + 0.5) * h
    x, y = np.meshgrid(centres, centres, indexing="ij")
    positions = np.stack([x.ravel(), y.ravel(), np.full(x.size, h)], axis=-1)
    normals = np.tile([0.0, 0.0, 1.0], (len(positions), 1))
    flux = np.full((len(positions), 3), PLANE_RADIANCE * math.pi * h * h)
    source, outside = inject_vpls(positions, normals, flux, grid, directions)
    np.testing.assert_array_equal(outside, 0.0)
    np.testing.assert_allclose(total_flux(source, grid, directions), flux.sum(axis=0), rtol=1e-6)  # exactly Phi
    result = propagate_cpu(source, None, grid, _plane_iterations(directions, checked_layers), directions)
    return grid, directions, result


@pytest.fixture(scope="module")
def large_plane():
    return _emitting_plane(4, layers=6, checked_layers=5)


def _flux_normalised_radiance(directions: Directions) -> float:
    """The radiance a flux-exact Lambertian lobe gives an infinite plane: L_e pi / sum_d
    max(0, w_z) dOmega_d (ordinates.py's docstring); with the pi form of the source it would be L_e
    exactly. The discrete sum is the midpoint rule of integral(cos) = pi."""
    return PLANE_RADIANCE * math.pi / float(np.sum(np.maximum(directions.vectors[:, 2], 0.0) * directions.solid_angle))


@pytest.mark.parametrize("n", (2, 4))
def test_infinite_plane_gives_its_radiance_in_every_upward_bin(n, large_plane):
    grid, directions, result = large_plane if n == 4 else _emitting_plane(2, layers=3, checked_layers=2)
    expected = _flux_normalised_radiance(directions)
    assert abs(expected / PLANE_RADIANCE - 1.0) < 0.1  # the quadrature is close to pi
    up = directions.vectors[:, 2] > 0.0
    centre = slice(PLANE_WIDTH[n] // 2 - 2, PLANE_WIDTH[n] // 2 + 2)
    for layer in (1, 2):  # the layer the VPLs land in and the one above
        radiance = result.accumulated[:, :, layer, centre, centre]
        np.testing.assert_allclose(radiance[up], expected, rtol=0.02, err_msg=f"layer {layer}")
        assert not radiance[~up].any()  # nothing travels down
    assert not result.accumulated[:, :, 0].any()  # below the plane


def test_plane_irradiance_through_the_offset_lookup(large_plane):
    grid, directions, result = large_plane
    volume = LightVolume(grid, to_radiance_sh(result.accumulated, directions), lookup="offset")
    h = grid.cell_size
    middle = 0.5 * PLANE_WIDTH[4] * h
    points = np.array([[middle + 0.3 * h, middle - 0.2 * h, h + 4.0 * h]] * 2)  # 4 cells above the plane
    normals = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    irradiance = volume.irradiance(points, normals)
    np.testing.assert_allclose(irradiance[0], math.pi * PLANE_RADIANCE, rtol=0.05)  # facing the plane
    assert irradiance[1].max() < 0.02 * math.pi * PLANE_RADIANCE  # facing away


def test_uniform_radiance_gives_pi_l_for_every_normal():
    # Band 0 of to_radiance_sh is exact (the solid angles sum to 4 pi); bands 1 and 2 cancel by the
    # set's symmetry.
    directions = cube_directions(4)
    grid = cube_grid(3, 3, 3)
    uniform = np.full(ordinates.state_shape(grid, directions), 1.5, dtype=np.float32)
    radiance_sh = to_radiance_sh(uniform, directions)
    np.testing.assert_allclose(radiance_sh[:, 0], 1.5 * 2.0 * math.sqrt(math.pi), rtol=1e-6)
    assert np.abs(radiance_sh[:, 1:]).max() < 1e-5
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(20, 3))
    points = np.full((20, 3), 1.5)
    e = LightVolume(grid, radiance_sh, lookup="offset").irradiance(points, normals)
    np.testing.assert_allclose(e, math.pi * 1.5, rtol=1e-5)


def test_radiance_sh_is_over_the_direction_light_arrives_from():
    # Light travelling up (+z) arrives from below: a receiver facing down is lit.
    directions = cube_directions(4)
    grid = cube_grid(3, 3, 3)
    state = np.zeros(ordinates.state_shape(grid, directions), dtype=np.float32)
    state[directions.vectors[:, 2] > 0.9 * directions.vectors[:, 2].max()] = 1.0
    radiance_sh = to_radiance_sh(state, directions)
    assert np.all(radiance_sh[:, 2] < 0.0)  # Y10 = Y1 z: negative, from -z
    e = LightVolume(grid, radiance_sh, lookup="offset").irradiance(np.full((2, 3), 1.5), [[0, 0, -1], [0, 0, 1]])
    assert e[0].min() > 10.0 * e[1].max()


# --- injection ------------------------------------------------------------------------------------


def test_each_vpl_carries_exactly_its_flux_into_its_cell():
    directions = cube_directions(4)
    grid = cube_grid(6, 5, 4, cell_size=0.5)
    rng = np.random.default_rng(5)
    positions = rng.uniform(-0.5, 3.5, (40, 3))  # some outside the grid
    normals = rng.normal(size=(40, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    flux = rng.uniform(0.1, 1.0, (40, 3))
    source, outside = inject_vpls(positions, normals, flux, grid, directions)
    flat, inside = inject.vpl_cells(positions, normals, grid)
    assert 0 < inside.sum() < len(positions)
    np.testing.assert_allclose(outside, flux[~inside].sum(axis=0), rtol=1e-12)
    np.testing.assert_allclose(total_flux(source, grid, directions), flux[inside].sum(axis=0), rtol=1e-6)
    lit = np.zeros(grid.cell_count, dtype=bool)
    lit[flat] = True
    assert not source.reshape(directions.count, 3, -1)[:, :, ~lit].any()  # only the VPLs' cells
    one, _ = inject_vpls(positions[inside][:1], normals[inside][:1], flux[inside][:1], grid, directions)
    lobe = one.reshape(directions.count, 3, -1)[:, 0, flat[0]]
    behind = directions.vectors @ normals[inside][0] <= 0.0
    assert not lobe[behind].any() and lobe[~behind].min() > 0.0
    # The lobe's shape: max(0, n.w) / ||w||_1 (the upwind source factor), up to one scale.
    shape = (directions.vectors[~behind] @ normals[inside][0]) / directions.l1_norm[~behind]
    np.testing.assert_allclose(lobe[~behind] / shape, (lobe[~behind] / shape)[0], rtol=1e-5)


# --- 7. an opaque wall ------------------------------------------------------------------------------


def test_an_opaque_wall_blocks_all_light_behind_it():
    directions = cube_directions(4)
    grid = cube_grid(10, 6, 5)
    rng = np.random.default_rng(9)
    source = np.zeros(ordinates.state_shape(grid, directions), dtype=np.float32)
    source[..., :4] = rng.uniform(0.0, 1.0, source[..., :4].shape)  # every direction, left of the wall
    transmittance = random_transmittance(2, grid, lowest=0.5)
    wall = 4  # the x faces between x = 4 and x = 5
    transmittance[0][:, :, :, wall] = 0.0
    result = propagate_cpu(source, transmittance, grid, 40, directions)
    assert not result.accumulated[..., wall + 1:].any()
    towards_wall = directions.vectors[:, 0] > 0.0
    assert result.accumulated[towards_wall][..., wall].min() > 0.0  # the light did reach the wall
    assert result.flux_occluded.min() > 0.0
    np.testing.assert_allclose(total_flux(result.final, grid, directions) + result.flux_left_grid + result.flux_occluded,
                               result.flux_injected, rtol=1e-5)


# --- 9. convergence -------------------------------------------------------------------------------


@pytest.mark.parametrize("occlusion", [False, True])
@pytest.mark.parametrize("fraction", [1e-2, 1e-3])
def test_converge_fraction_stops_early_within_the_fraction(occlusion, fraction):
    directions = cube_directions(4)
    grid = cube_grid(10, 9, 8)
    source = random_source(1, grid, directions)
    transmittance = random_transmittance(6, grid, lowest=0.5) if occlusion else None
    iterations = sum(grid.dims)  # upwind light has left after nx + ny + nz - 2 steps: the full result
    full = propagate_cpu(source, transmittance, grid, iterations, directions)
    assert not full.final.any()
    early = propagate_cpu(source, transmittance, grid, iterations, directions, converge_fraction=fraction)
    assert early.iterations_run < iterations
    full_flux = total_flux(full.accumulated, grid, directions).sum()
    early_flux = total_flux(early.accumulated, grid, directions).sum()
    assert 0.0 < full_flux - early_flux <= fraction * full_flux
    np.testing.assert_allclose(early.step_flux, full.step_flux[: early.iterations_run], rtol=1e-12)


# --- 8. the GPU ---------------------------------------------------------------------------------------


def _gpu_run(gpu_backend, grid, source, transmittance, directions, iterations, converge_fraction=0.0):
    run = OrdinatesGpu(gpu_backend.gpu, grid, source, transmittance, directions)
    try:
        run.run(iterations, converge_fraction=converge_fraction)
        return run.read()
    finally:
        run.release()


@pytest.mark.parametrize("n", (2, 4))
@pytest.mark.parametrize("occlusion", [False, True])
def test_gpu_matches_numpy(gpu, n, occlusion):
    directions = cube_directions(n)
    grid = cube_grid(7, 6, 9, cell_size=0.5)  # not a multiple of the 4^3 work group
    source = random_source(11, grid, directions)
    transmittance = random_transmittance(12, grid, lowest=0.3) if occlusion else None
    expected = propagate_cpu(source, transmittance, grid, 6, directions)
    got = _gpu_run(gpu, grid, source, transmittance, directions, 6)
    assert relative_cell_difference(expected.accumulated, got.accumulated) < 1e-4
    assert relative_cell_difference(expected.final, got.final) < 1e-4
    for name in ("flux_injected", "flux_occluded", "flux_left_grid"):
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), rtol=1e-4, atol=1e-9, err_msg=name)
    assert got.iterations_run == 6 and got.step_flux == []  # no flux read back without converge_fraction
    if occlusion:  # the classic stage's buffers (all 5 entries, entry 0 first) give the same
        buffers = gpu.upload_transmittance(transmittance, grid)
        try:
            from_buffers = _gpu_run(gpu, grid, source, buffers, directions, 6)
        finally:
            gpu.release(buffers)
        np.testing.assert_array_equal(from_buffers.accumulated, got.accumulated)


def test_gpu_converges_like_numpy(gpu):
    directions = cube_directions(2)
    grid = cube_grid(10, 9, 8)
    source = random_source(1, grid, directions)
    transmittance = random_transmittance(6, grid, lowest=0.5)
    expected = propagate_cpu(source, transmittance, grid, 40, directions, converge_fraction=1e-2)
    got = _gpu_run(gpu, grid, source, transmittance, directions, 40, converge_fraction=1e-2)
    assert got.iterations_run == expected.iterations_run < 40
    np.testing.assert_allclose(got.step_flux, expected.step_flux, rtol=1e-4)
    assert relative_cell_difference(expected.accumulated, got.accumulated) < 1e-4
    # Steps run without measuring first: the accumulated flux is then read from the volume.
    run = OrdinatesGpu(gpu.gpu, grid, source, transmittance, directions)
    try:
        run.run(3)
        run.run(37, converge_fraction=1e-2)
        assert run.iterations_run == expected.iterations_run
        np.testing.assert_allclose(run.step_flux, expected.step_flux[3:], rtol=1e-4)
    finally:
        run.release()


# --- memory ---------------------------------------------------------------------------------------


def test_memory_estimate_counts_the_arrays():
    directions = cube_directions(2)
    grid = cube_grid(5, 6, 7)
    source = random_source(2, grid, directions)
    estimate = ordinates.memory_bytes(grid, directions.count, "cpu")
    result = propagate_cpu(source, None, grid, 1, directions)
    assert estimate["state"] == estimate["accumulated"] == source.nbytes == result.accumulated.nbytes == result.final.nbytes
    assert estimate["transmittance"] == sum(t.nbytes for t in random_transmittance(0, grid, 0.5))
    assert ordinates.memory_bytes(grid, directions.count, "cpu", occlusion=False)["transmittance"] == 0


def test_memory_estimate_counts_the_gpu_buffers(gpu):
    directions = cube_directions(2)
    grid = cube_grid(5, 6, 7)
    source = random_source(2, grid, directions)
    estimate = ordinates.memory_bytes(grid, directions.count, "gpu")
    run = OrdinatesGpu(gpu.gpu, grid, source, random_transmittance(0, grid, 0.5), directions)
    try:
        assert estimate["state"] == run.state.size and estimate["next_state"] == run.spare.size
        assert estimate["accumulated"] == run.accumulated.size
        assert estimate["transmittance"] == sum(buf.size for buf in run.transmittance)
        assert estimate["report"] == run.report.size + run.table.size
    finally:
        run.release()


# --- benchmark (tools/bench/ordinates.py) ------------------------------------------------------


def test_benchmark_runs():
    from tools.bench.ordinates import classic_seconds_per_step, ordinates_seconds_per_step

    assert ordinates_seconds_per_step(2, 8, steps=1) > 0.0 and classic_seconds_per_step(8, steps=1) > 0.0
