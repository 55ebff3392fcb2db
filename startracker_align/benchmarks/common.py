"""What every benchmark shares: the noise model an estimator is given for a simulated tracker,
and the rendering of a table cell."""

from __future__ import annotations

import math
from typing import Any

from startracker_align.core.estimators import NoiseModel
from startracker_align.core.rotations import arcsec_to_rad
from startracker_align.core.simulator import TrackerSpec


def assumed_noise(spec: TrackerSpec) -> NoiseModel:
    """The noise model an estimator is configured with for a simulated tracker.

    * ``polar_angles``: bound = 4σ + max |bias| (the contract's default 3″ for the paper's
      σ = 0.5″ and 1″ biases); σ and model as simulated.
    * ``isotropic``: bound = 5σ (the angular error is Rayleigh: P(> 5σ) = e^{−12.5} ≈ 4e-6 per
      star; 4σ would be exceeded about once per 150 exposures of 20 stars).
    * ``bounded_uniform``: bound = the simulated bound; σ = bound/2 (per-axis std of a uniform
      disk), isotropic.
    """
    s = spec.noise_sigma_arcsec
    if spec.noise_model == "polar_angles":
        bound = 4.0 * s + max(abs(spec.bias_azimuth_arcsec), abs(spec.bias_off_axis_arcsec))
        return NoiseModel(float(arcsec_to_rad(bound)), float(arcsec_to_rad(s)), "polar_angles")
    if spec.noise_model == "isotropic":
        return NoiseModel(float(arcsec_to_rad(5.0 * s)), float(arcsec_to_rad(s)), "isotropic")
    b = spec.noise_bound_arcsec
    return NoiseModel(float(arcsec_to_rad(b)), float(arcsec_to_rad(b / 2.0)), "isotropic")


def cell(v: Any, spec: str = ".2f") -> str:
    """A Markdown table cell: ``–`` for a missing value (None or NaN), floats by ``spec``."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return format(v, spec) if isinstance(v, float) else str(v)
