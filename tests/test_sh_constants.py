"""Every constant in engine/sh.py and every face table in engine/propagate.py, recomputed here
independently by quadrature, so that none of them is taken on trust."""

import math

import numpy as np
import pytest

from addon.engine import sh
from addon.engine.propagate import DIRECTIONS, FACES


def sphere_quadrature(n: int = 400):
    """Directions and weights of a Gauss-Legendre (cos theta) x uniform (phi) rule on the sphere."""
    x, w = np.polynomial.legendre.leggauss(n)
    phi = (np.arange(2 * n) + 0.5) * math.pi / n
    cos_t, ph = np.meshgrid(x, phi, indexing="ij")
    sin_t = np.sqrt(1.0 - cos_t**2)
    dirs = np.stack([sin_t * np.cos(ph), sin_t * np.sin(ph), cos_t], axis=-1).reshape(-1, 3)
    weights = (np.repeat(w, 2 * n) * (math.pi / n)).reshape(-1)
    return dirs, weights


DIRS, WEIGHTS = sphere_quadrature()


def project(f_values, basis):
    return (basis * (f_values * WEIGHTS)[:, None]).sum(axis=0)


def test_basis_is_orthonormal():
    basis = np.concatenate([sh.eval_band01(DIRS), sh.eval_band02(DIRS)[:, 1:]], axis=1)
    gram = basis.T @ (basis * WEIGHTS[:, None])
    np.testing.assert_allclose(gram, np.eye(9), atol=1e-10)


def test_clamped_cosine_lobe_projection():
    n = np.array([0.3, -0.5, 0.812404])
    n /= np.linalg.norm(n)
    coeffs = project(np.maximum(0.0, DIRS @ n), sh.eval_band01(DIRS))
    np.testing.assert_allclose(coeffs, sh.cosine_lobe_sh(n), atol=1e-5)
    assert sh.COSINE_LOBE_BAND0 == pytest.approx(0.886227, abs=1e-6)
    assert sh.COSINE_LOBE_BAND1 == pytest.approx(1.023327, abs=1e-6)


def test_two_sided_projected_area_projection():
    n = np.array([0.6, 0.0, -0.8])
    coeffs = project(np.abs(DIRS @ n), sh.eval_band02(DIRS))
    np.testing.assert_allclose(coeffs, sh.abs_cosine_sh(n), atol=1e-4)
    # Band 1 of |n.w| vanishes: that is why the geometry volume uses band 2.
    np.testing.assert_allclose(project(np.abs(DIRS @ n), sh.eval_band01(DIRS))[1:], 0.0, atol=1e-8)


def test_flux_of_band0():
    assert (sh.Y00 * WEIGHTS).sum() == pytest.approx(sh.FLUX_PER_BAND0, rel=1e-12)


def test_mean_inverse_projected_area():
    # <1/P> over the sphere, P = |wx| + |wy| + |wz|, by an independent rule (theta-phi grid).
    value = (WEIGHTS / np.abs(DIRS).sum(axis=1)).sum() / (4.0 * math.pi)
    assert value == pytest.approx(sh.MEAN_INVERSE_PROJECTED_AREA, rel=1e-5)
    # Its meaning: the band 0+1 projection of A / P equals <1/P> A, for any band 0+1 function A.
    a = np.array([0.7, 0.1, -0.3, 0.25])
    basis = sh.eval_band01(DIRS)
    coeffs = project((basis @ a) / np.abs(DIRS).sum(axis=1), basis)
    np.testing.assert_allclose(coeffs, sh.MEAN_INVERSE_PROJECTED_AREA * a, atol=2e-5)


def test_irradiance_of_radiance_sh():
    # E(n) = integral of L(w) max(0, -n.w) for an arbitrary band 0+1 radiance.
    a = np.array([1.0, 0.2, -0.4, 0.3])
    n = np.array([0.0, 0.6, 0.8])
    exact = ((sh.eval_band01(DIRS) @ a) * np.maximum(0.0, -(DIRS @ n)) * WEIGHTS).sum()
    band1 = a[3] * n[0] + a[1] * n[1] + a[2] * n[2]
    assert sh.COSINE_LOBE_BAND0 * a[0] - sh.COSINE_LOBE_BAND1 * band1 == pytest.approx(exact, rel=1e-6)


# --- propagation faces ----------------------------------------------------------------------------


def test_face_solid_angles_match_design():
    np.testing.assert_allclose(FACES.solid_angle[:, 0], 0.4006696846, atol=1e-10)
    np.testing.assert_allclose(FACES.solid_angle[:, 1:], 0.4234313545, atol=1e-10)
    np.testing.assert_allclose(FACES.solid_angle.sum(axis=1), 2.0 * math.pi / 3.0, atol=1e-12)


def face_mask(d: int, f: int, dirs: np.ndarray) -> np.ndarray:
    """Directions (from the source centre, cell units) whose ray enters the destination cell through
    the shared face and leaves it through face f: the nearest of the far plane and the side planes."""
    axis, sign = DIRECTIONS[d]
    along = dirs[:, axis] * sign
    others = [a for a in range(3) if a != axis]
    with np.errstate(divide="ignore"):
        lateral_exit = np.where(np.abs(dirs[:, others]) > 0, 0.5 / np.abs(dirs[:, others]), np.inf)
        enters = (along > 0) & np.all(lateral_exit > 0.5 / np.maximum(along, 1e-300)[:, None], axis=1)
        far_exit = np.where(along > 0, 1.5 / np.maximum(along, 1e-300), np.inf)
    # Exit candidates: far face, then +b, -b, +c, -c (the FACES order).
    b, c = others
    candidates = np.stack(
        [
            far_exit,
            np.where(dirs[:, b] > 0, lateral_exit[:, 0], np.inf),
            np.where(dirs[:, b] < 0, lateral_exit[:, 0], np.inf),
            np.where(dirs[:, c] > 0, lateral_exit[:, 1], np.inf),
            np.where(dirs[:, c] < 0, lateral_exit[:, 1], np.inf),
        ],
        axis=1,
    )
    return enters & (np.argmin(candidates, axis=1) == f)


def test_face_basis_integrals_by_quadrature():
    dirs, weights = sphere_quadrature(1200)
    basis = sh.eval_band01(dirs)
    for d in (0, 3, 5):
        for f in range(5):
            mask = face_mask(d, f, dirs)
            integral = (basis[mask] * weights[mask, None]).sum(axis=0)
            # The rule resolves the faces' edges only to its spacing: 1e-3 of the total.
            np.testing.assert_allclose(integral, FACES.basis_integral[d, f], atol=2e-3)


def test_faces_tile_the_sphere():
    total = FACES.basis_integral.sum(axis=(0, 1))
    np.testing.assert_allclose(total, [sh.FLUX_PER_BAND0, 0.0, 0.0, 0.0], atol=1e-12)


def test_reemitted_light_carries_the_face_flux():
    for mode, table in FACES.reemission.items():
        flux_per_watt = table[..., 0] * sh.FLUX_PER_BAND0
        np.testing.assert_allclose(flux_per_watt, 1.0, atol=1e-12, err_msg=mode)


def test_transmittance_index_uses_even_symmetry():
    for d, (axis, sign) in enumerate(DIRECTIONS):
        positive = DIRECTIONS.index((axis, +1))
        for f in range(5):
            mirrored = FACES.central_direction[positive, FACES.transmittance_index[d, f]]
            w = FACES.central_direction[d, f]
            assert np.allclose(w, mirrored) or np.allclose(w, -mirrored)


def test_face_products_by_quadrature():
    """T_f = integral of Y_j Y_k over the face: the same sphere quadrature as the basis integrals,
    and exact identities: row 0 is Y00 times the closed-form B_f (so the directional lobe carries
    exactly the face's flux), trace of the band-1 block is Y1^2 Omega_f (w.w = 1), and over the 30
    faces the table sums to the identity (orthonormal basis)."""
    dirs, weights = sphere_quadrature(1200)
    basis = sh.eval_band01(dirs)
    for d in (0, 3, 5):
        for f in range(5):
            mask = face_mask(d, f, dirs)
            integral = np.einsum("n,nj,nk->jk", weights[mask], basis[mask], basis[mask])
            np.testing.assert_allclose(integral, FACES.product[d, f], atol=2e-3)
    np.testing.assert_allclose(FACES.product[..., 0, :], sh.Y00 * FACES.basis_integral, atol=1e-14)
    np.testing.assert_allclose(np.trace(FACES.product[..., 1:, 1:], axis1=-2, axis2=-1), sh.Y1**2 * FACES.solid_angle, rtol=1e-13)
    np.testing.assert_allclose(FACES.product.sum(axis=(0, 1)), np.eye(4), atol=1e-13)
    np.testing.assert_allclose(FACES.product, np.swapaxes(FACES.product, -1, -2), atol=0)
