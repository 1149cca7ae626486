"""Error metrics of an indirect-irradiance estimate against the Cycles reference (no bpy).

All metrics run over the surface pixels only and over the three colour channels together:

- relative RMSE: RMS(estimate - reference) / RMS(reference);
- mean bias: sum(estimate) / sum(reference) - 1 (negative: too dark);
- p95 relative error: the 95th percentile over pixels of |estimate - reference| / reference, on
  luminance, over the pixels whose reference luminance is at least RELATIVE_ERROR_FLOOR of the
  mean (a pixel with almost no indirect light would otherwise dominate with a huge ratio of two
  small numbers);
- image relative RMSE: the same RMSE of the shaded diffuse image a user sees,
  albedo x (E_direct + E_indirect) / pi, with Cycles' direct pass in both; next to it the same
  figure with no indirect light at all, the bar any bounce-light method must clear;
- mean estimate and mean reference (W/m^2): where the reference has no indirect light at all (a
  sealed room, exact answer 0) the relative figures are infinite and the mean estimate is the
  light that leaked in;
- reference noise: the relative RMSE that the reference's own Monte Carlo noise alone gives. A
  measured relative RMSE is sqrt(true^2 + noise^2) in expectation, so errors near the noise are
  reported with `within_noise` (noise-corrected error at most the noise), and `rrmse_noise_corrected` removes the noise in quadrature.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709, linear RGB
RELATIVE_ERROR_FLOOR = 0.05  # of the mean reference luminance (docstring)


@dataclass(frozen=True)
class Metrics:
    rrmse: float
    bias: float
    p95_relative_error: float
    image_rrmse: float
    image_rrmse_no_indirect: float
    reference_noise_rrmse: float
    rrmse_noise_corrected: float
    within_noise: bool
    pixels: int
    mean_estimate: float = 0.0
    mean_reference: float = 0.0

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """One progress line's figures: relative RMSE (and with the reference's noise out), bias,
        shaded image error (and with no indirect light)."""
        return (f"rRMSE {100 * self.rrmse:5.1f}% (noise out {100 * self.rrmse_noise_corrected:5.1f}%)  bias {100 * self.bias:+6.1f}%  "
                f"image {100 * self.image_rrmse:4.1f}% (no indirect {100 * self.image_rrmse_no_indirect:4.1f}%)")


def percent(value: float, signed: bool = False) -> str:
    """A fraction as the tables print it: one decimal, a sign when `signed`, "n/a" when infinite
    (a relative figure of a reference with no light)."""
    if not math.isfinite(value):
        return "n/a"
    return f"{100 * value:+.1f}%" if signed else f"{100 * value:.1f}%"


def relative_rmse(estimate: np.ndarray, reference: np.ndarray) -> float:
    scale = math.sqrt(float(np.mean(np.square(reference, dtype=np.float64))))
    if scale == 0.0:
        return math.inf
    return math.sqrt(float(np.mean(np.square(estimate - reference, dtype=np.float64)))) / scale


def compare(
    estimate: np.ndarray,
    reference_indirect: np.ndarray,
    reference_direct: np.ndarray,
    albedo: np.ndarray,
    reference_noise: np.ndarray,
) -> Metrics:
    """All arrays (N, 3) over the surface pixels: the estimate's indirect irradiance, Cycles'
    indirect and direct irradiance (W/m^2), the albedo (Diffuse Color) and the reference's
    per-pixel standard error of its indirect irradiance."""
    estimate = np.asarray(estimate, dtype=np.float64)
    reference_indirect = np.asarray(reference_indirect, dtype=np.float64)
    if estimate.shape != reference_indirect.shape:
        raise ValueError(f"estimate {estimate.shape} and reference {reference_indirect.shape} differ in shape")
    if not np.all(np.isfinite(estimate)):
        raise ValueError("the estimate holds NaN or infinite values")
    rrmse = relative_rmse(estimate, reference_indirect)
    total = float(reference_indirect.sum())
    bias = float(estimate.sum()) / total - 1.0 if total > 0.0 else math.inf

    luminance_estimate = estimate @ LUMINANCE_WEIGHTS
    luminance_reference = reference_indirect @ LUMINANCE_WEIGHTS
    considered = luminance_reference >= RELATIVE_ERROR_FLOOR * max(float(luminance_reference.mean()), 1e-300)
    if considered.any():
        relative = np.abs(luminance_estimate[considered] - luminance_reference[considered]) / luminance_reference[considered]
        p95 = float(np.percentile(relative, 95.0))
    else:
        p95 = math.inf

    shaded_reference = albedo * (reference_direct + reference_indirect) / math.pi
    shaded_estimate = albedo * (reference_direct + estimate) / math.pi
    shaded_no_indirect = albedo * reference_direct / math.pi
    noise = relative_rmse(reference_indirect + np.asarray(reference_noise, dtype=np.float64), reference_indirect)
    corrected = math.sqrt(max(rrmse * rrmse - noise * noise, 0.0))
    return Metrics(
        rrmse=rrmse,
        bias=bias,
        p95_relative_error=p95,
        image_rrmse=relative_rmse(shaded_estimate, shaded_reference),
        image_rrmse_no_indirect=relative_rmse(shaded_no_indirect, shaded_reference),
        reference_noise_rrmse=noise,
        rrmse_noise_corrected=corrected,
        within_noise=corrected <= noise,  # the error the reference can resolve is below its noise
        pixels=int(len(estimate)),
        mean_estimate=float(estimate.mean()) if len(estimate) else 0.0,
        mean_reference=float(reference_indirect.mean()) if len(estimate) else 0.0,
    )


def relative_error_image(estimate: np.ndarray, reference: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """Per-pixel signed relative error of luminance, (H, W); NaN off the surface and where the
    reference luminance is below RELATIVE_ERROR_FLOOR of its mean (as for the p95 figure)."""
    luminance_estimate = estimate @ LUMINANCE_WEIGHTS
    luminance_reference = reference @ LUMINANCE_WEIGHTS
    floor = RELATIVE_ERROR_FLOOR * max(float(luminance_reference[surface].mean()) if surface.any() else 0.0, 1e-300)
    image = np.full(surface.shape, np.nan)
    valid = surface & (luminance_reference >= floor)
    image[valid] = (luminance_estimate[valid] - luminance_reference[valid]) / luminance_reference[valid]
    return image


def pareto_front(times: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Boolean mask of the points no other point beats on both time and error (ties kept)."""
    times, errors = np.asarray(times, dtype=np.float64), np.asarray(errors, dtype=np.float64)
    order = np.lexsort((errors, times))
    front = np.zeros(len(times), dtype=bool)
    best = math.inf
    for index in order:
        if errors[index] < best:
            front[index] = True
            best = errors[index]
    return front
