"""Real spherical harmonics and the physical constants of the engine, each with its derivation.

Coefficient order for band 0 and 1 (the light volume): [Y00, Y1-1, Y10, Y11] = [c, y, z, x] with
    Y00 = 1 / (2 sqrt(pi))          = 0.282095
    Y1m = sqrt(3 / (4 pi)) (y, z, x) = 0.488603 (y, z, x)
Band 0 and 2 (the geometry volume's blocking potential, see occlusion.py) use
    Y2-2 = 1.092548 xy, Y2-1 = 1.092548 yz, Y20 = 0.315392 (3z^2 - 1), Y21 = 1.092548 xz,
    Y22 = 0.546274 (x^2 - y^2).
tests/test_sh_constants.py checks every number here against numerical quadrature.
"""

from __future__ import annotations

import math

import numpy as np

# --- basis normalisation ---------------------------------------------------------------------
Y00 = 0.5 / math.sqrt(math.pi)  # 0.282095
Y1 = math.sqrt(3.0 / (4.0 * math.pi))  # 0.488603
Y2_XY = 0.5 * math.sqrt(15.0 / math.pi)  # 1.092548, for xy, yz, xz
Y2_ZZ = 0.25 * math.sqrt(5.0 / math.pi)  # 0.315392, times (3 z^2 - 1)
Y2_XX_YY = 0.25 * math.sqrt(15.0 / math.pi)  # 0.546274, times (x^2 - y^2)

# --- clamped cosine lobe max(0, n.w) -----------------------------------------------------------
# Its projection is c00 = Y00 * integral(max(0, cos)) = Y00 * pi = sqrt(pi)/2 and
# c1m = Y1 * n_m * integral(max(0, cos) cos) = Y1 * (2 pi / 3) n_m = sqrt(pi/3) n_m.
COSINE_LOBE_BAND0 = math.sqrt(math.pi) / 2.0  # 0.886227
COSINE_LOBE_BAND1 = math.sqrt(math.pi / 3.0)  # 1.023327

# The SH integral over the sphere: integral(Y00) = 4 pi Y00 = 2 sqrt(pi); band 1 integrates to 0.
# The flux of an intensity distribution I(w) (W/sr) is therefore c00 * 2 sqrt(pi).
FLUX_PER_BAND0 = 2.0 * math.sqrt(math.pi)  # 3.544908

# --- two-sided projected area |n.w| (blocking potential) ----------------------------------------
# |x| = 1/2 P0(x) + 5/8 P2(x) - 3/16 P4(x) + ...  (Legendre series). Band 1 of an even function is 0,
# so band 0+1 of two-sided blocking would be isotropic; band 2 keeps its directionality.
# Zonal projection: c_lm = 4 pi / (2l + 1) * g_l * Y_lm(n), g_0 = 1/2, g_2 = 5/8, which gives
ABS_COSINE_BAND0 = 2.0 * math.pi * Y00  # c00 = sqrt(pi) = 1.772454
ABS_COSINE_BAND2 = math.pi / 2.0  # c2m = 1.570796 * Y2m(n)

# --- intensity to radiance ----------------------------------------------------------------------
# A cell is a cube of side h, not a point. Light crossing it in direction w crosses
# P(w) = |wx| + |wy| + |wz| cell boundaries per distance h, and the 6-neighbour propagation moves
# light exactly one boundary per step, so the intensity accumulated over all steps, A(w), relates to
# the radiance as A(w) = L(w) h^2 P(w)  (the cube's projected area, docs/physics.md). The band 0+1
# projection of L = A / (h^2 P) is a 4x4 matrix M_ij = integral(Y_i Y_j / P); by the cube's symmetry
# it is diagonal, and since Y1m^2 sums to 3 Y00^2 over m, band 1 has the same entry as band 0:
#     M = <1/P> * identity,  <1/P> = (1 / 4 pi) * integral(dw / (|wx| + |wy| + |wz|)).
# <1/P> by Gauss-Legendre quadrature (800 x 800 over one octant, converged to 1e-15; recomputed in
# tests/test_sh_constants.py). Note 1/<P> = 1/1.5 = 0.667 (Cauchy) differs from <1/P>.
MEAN_INVERSE_PROJECTED_AREA = 0.6742134654685410

# --- irradiance from radiance SH ------------------------------------------------------------------
# E(n) = integral(L(w) max(0, -n.w)): light arriving at a receiver with normal n travels along -n.
# With L in band 0+1: E = pi Y00 L00 - (2 pi / 3) Y1 (L1 . n) = 0.886227 L00 - 1.023327 (L1 . n).
# (The same two numbers as the cosine lobe: both are integrals of Y_lm against a clamped cosine.)


def cosine_lobe_sh(normals: np.ndarray) -> np.ndarray:
    """SH (band 0+1) of max(0, n.w) for unit normals (..., 3) -> (..., 4)."""
    n = np.asarray(normals, dtype=np.float64)
    out = np.empty(n.shape[:-1] + (4,), dtype=np.float64)
    out[..., 0] = COSINE_LOBE_BAND0
    out[..., 1] = COSINE_LOBE_BAND1 * n[..., 1]
    out[..., 2] = COSINE_LOBE_BAND1 * n[..., 2]
    out[..., 3] = COSINE_LOBE_BAND1 * n[..., 0]
    return out


def eval_band01(directions: np.ndarray) -> np.ndarray:
    """Basis values [Y00, Y1-1, Y10, Y11] at unit directions (..., 3) -> (..., 4)."""
    w = np.asarray(directions, dtype=np.float64)
    out = np.empty(w.shape[:-1] + (4,), dtype=np.float64)
    out[..., 0] = Y00
    out[..., 1] = Y1 * w[..., 1]
    out[..., 2] = Y1 * w[..., 2]
    out[..., 3] = Y1 * w[..., 0]
    return out


def eval_band02(directions: np.ndarray) -> np.ndarray:
    """Basis values [Y00, Y2-2, Y2-1, Y20, Y21, Y22] at unit directions (..., 3) -> (..., 6)."""
    return eval_band2(directions)[..., [0, 4, 5, 6, 7, 8]]


# --- band 0-2 radiance and irradiance (the rays transport's probes) -------------------------------
# SH9_ORDER: [Y00, Y1-1, Y10, Y11, Y2-2, Y2-1, Y20, Y21, Y22] = [1, y, z, x, xy, yz, 3z^2 - 1, xz,
# x^2 - y^2] with the normalisations above. A probe holds the incident radiance L(w) (w: the
# direction it arrives from, towards which the probe looks); the irradiance on a receiver with
# normal n is E(n) = integral L(w) max(0, n.w) dw. By the Funk-Hecke theorem the clamped cosine
# acts on band l as the factor A_l = 2 pi integral_0^1 P_l(t) t dt (Ramamoorthi & Hanrahan 2001):
#     A_0 = pi,   A_1 = 2 pi / 3,   A_2 = pi / 4,
# so E(n) = sum_lm A_l L_lm Y_lm(n). (A_0 Y00 and A_1 Y1 are COSINE_LOBE_BAND0 and _BAND1.)
# tests/test_sh_constants.py recomputes A_l by quadrature and checks E against direct integration.
SH9_ORDER = ("Y00", "Y1-1", "Y10", "Y11", "Y2-2", "Y2-1", "Y20", "Y21", "Y22")
IRRADIANCE_BAND = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0)
IRRADIANCE_SH9 = np.array([IRRADIANCE_BAND[0]] + [IRRADIANCE_BAND[1]] * 3 + [IRRADIANCE_BAND[2]] * 5)


def eval_band2(directions: np.ndarray) -> np.ndarray:
    """Basis values in SH9_ORDER at unit directions (..., 3) -> (..., 9)."""
    w = np.asarray(directions, dtype=np.float64)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    out = np.empty(w.shape[:-1] + (9,), dtype=np.float64)
    out[..., 0] = Y00
    out[..., 1] = Y1 * y
    out[..., 2] = Y1 * z
    out[..., 3] = Y1 * x
    out[..., 4] = Y2_XY * x * y
    out[..., 5] = Y2_XY * y * z
    out[..., 6] = Y2_ZZ * (3.0 * z * z - 1.0)
    out[..., 7] = Y2_XY * x * z
    out[..., 8] = Y2_XX_YY * (x * x - y * y)
    return out


def irradiance_basis(normals: np.ndarray) -> np.ndarray:
    """(..., 9): E(n) = irradiance_basis(n) . L for incident radiance SH L in SH9_ORDER."""
    return eval_band2(normals) * IRRADIANCE_SH9


def abs_cosine_sh(normals: np.ndarray) -> np.ndarray:
    """SH (band 0 and 2) of the two-sided projected area |n.w| -> (..., 6)."""
    out = ABS_COSINE_BAND2 * eval_band02(normals)
    out[..., 0] = ABS_COSINE_BAND0  # band 0 does not depend on n
    return out
