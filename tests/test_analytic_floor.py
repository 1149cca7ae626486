"""The analytic floor (docs/physics.md): a sunlit square floor of side a and albedo rho under a zenith sun
of strength S gives a downward-facing receiver at height z above its centre the irradiance
    E = rho S 4 F(A, A),  A = a / (2 z),
F the parallel rectangle-to-point form factor of one corner rectangle. The engine must stay within
a factor of 2 of it at 1 to 4 cells above the floor (32^3 cells of 0.25 m over an 8 m floor, 32
iterations). The measured ratios are printed; docs/physics.md quotes them."""

import math

import numpy as np
import pytest

from addon.engine import Settings, bake
from lpv_testing import floor_scene

SIDE, ALBEDO, SUN = 8.0, 0.5, 2.0
CELL = 0.25
HEIGHTS_IN_CELLS = np.arange(1, 9)


def corner_form_factor(a: float, b: float) -> float:
    return (
        a / math.sqrt(1 + a * a) * math.atan(b / math.sqrt(1 + a * a))
        + b / math.sqrt(1 + b * b) * math.atan(a / math.sqrt(1 + b * b))
    ) / (2.0 * math.pi)


def exact_irradiance(height: float) -> float:
    a = SIDE / (2.0 * height)
    return ALBEDO * SUN * 4.0 * corner_form_factor(a, a)


def test_form_factor_limits():
    # Far above: the floor is a small patch, E -> rho S area / (pi z^2); near: E -> rho S.
    assert exact_irradiance(1e-4) == pytest.approx(ALBEDO * SUN, rel=1e-4)
    assert exact_irradiance(1e3) == pytest.approx(ALBEDO * SUN * SIDE**2 / (math.pi * 1e6), rel=1e-4)


def floor_ratios(backend: str, occlusion: bool, reemission: str = "directional", iterations: int = 32) -> np.ndarray:
    settings = Settings(
        resolution=32,
        bounds=((-SIDE / 2, -SIDE / 2, 0.0), (SIDE / 2, SIDE / 2, SIDE)),
        iterations=iterations,
        rsm_size=512,
        occlusion=occlusion,
        backend=backend,
        reemission=reemission,
    )
    vol = bake(floor_scene(SIDE, ALBEDO, SUN), settings)
    assert vol.grid.cell_size == CELL and vol.grid.dims == (32, 32, 32)
    heights = HEIGHTS_IN_CELLS * CELL
    points = np.stack([np.zeros_like(heights), np.zeros_like(heights), heights], axis=1)
    normals = np.tile([0.0, 0.0, -1.0], (len(heights), 1))
    measured = vol.irradiance(points, normals)
    assert np.allclose(measured[:, 0], measured[:, 1]) and np.allclose(measured[:, 0], measured[:, 2])
    return measured[:, 0] / np.array([exact_irradiance(z) for z in heights])


def print_ratios(label: str, ratios: np.ndarray) -> None:
    print(f"\n{label}: LPV / exact at 1..8 cells: " + " ".join(f"{r:.3f}" for r in ratios))


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_floor_within_factor_two_at_one_to_four_cells(backend, request):
    if backend == "gpu":
        request.getfixturevalue("gpu")
    ratios = floor_ratios(backend, occlusion=False)
    print_ratios(f"{backend}, directional re-emission, no occlusion", ratios)
    assert np.all(ratios[:4] > 0.5) and np.all(ratios[:4] < 2.0)


def test_floor_report_other_variants(capsys):
    # Reported, not asserted: the other re-emissions and the floor's own geometry volume.
    with capsys.disabled():
        for occlusion, reemission in ((True, "directional"), (False, "beam"), (True, "beam"), (False, "cosine"), (True, "cosine")):
            print_ratios(f"cpu, {reemission} re-emission, occlusion {'on' if occlusion else 'off'}", floor_ratios("cpu", occlusion, reemission))


def test_floor_converges_with_iterations():
    # The near-floor value must settle, not keep growing (the classic scheme's failure).
    at_32 = floor_ratios("cpu", occlusion=False, iterations=32)
    at_64 = floor_ratios("cpu", occlusion=False, iterations=64)
    print_ratios("cpu, 64 iterations", at_64)
    assert np.all(np.abs(at_64[:4] / at_32[:4] - 1.0) < 0.05)
