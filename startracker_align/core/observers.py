"""Ellipsoidal observers of the misalignment θ (scalar measurements, one at a time).

All observers keep a centre ``θ̂`` (rad, ``<ref>`` frame) and a shape matrix ``P`` (rad²) of the
set ``E = {θ | (θ − θ̂)ᵀ P⁻¹ (θ − θ̂) <= 1}``. One scalar measurement is the strip
``S = {θ | |y − h θ| <= δ}`` with ``y = z̃ + h θ_lin`` (see ``measurement.py``). Notation as in the
paper: ``σ² = h P hᵀ`` (the half-width² of E's projection on h), innovation ``z̃ = y − h θ̂``,
gain ``K = P hᵀ / σ²``.

Every member of the family (Schweppe; Fogel & Huang 1982), for ``β ∈ [0, 1)``,

    θ̂⁺ = θ̂ + β K z̃
    P⁺  = b(β) (P − β K h P),   b(β) = 1 + β δ² / (σ² (1 − β)) − β z̃² / σ²

contains ``E ∩ S`` exactly (it is the set ``(θ−θ̂)ᵀP⁻¹(θ−θ̂) + λ (y − hθ)²/δ² <= 1 + λ`` with
``λ = β δ² / (σ² (1 − β))``). The observers differ in the choice of β and of the scale:

* :func:`paper_update` — the paper's regularised observer as printed, read as follows:
  β = 0 for ``|z̃| <= δ`` (dead zone); otherwise ``β = min(1 − δ/|z̃|, 1/(1 + μ/σ))`` (the
  printed second and third lines are two upper limits on the same branch: the exact step that
  brings the centre to the strip's edge, and the regularisation against the error in h; we take
  the smaller). Scale: the printed ``ρ = 1 + β z̃²/σ²`` (the plus sign kept: it is never smaller
  than the exact ``b(β)`` when ``|z̃| > δ/2``, which the dead zone guarantees, so the printed
  update is a conservative outer bound). Index typos fixed: ``R_{k+1,l+1} = ρ_{l+1} (R_{k,l} −
  β_{l+1} K_{l+1} ĥ_{l+1} R_{k,l})``.
* :func:`guaranteed_update` — β chosen so ``P⁺`` is the minimal-volume member (Fogel & Huang's
  quadratic) or the minimal-trace one, after clipping the strip to E's projection (the
  intersection is unchanged, the strip only gets narrower). Provably an outer bound.

Both refuse a strip that misses E (``|z̃| > δ + σ``: the data contradict the set) and return
``"inconsistent"``; the exposure-level logic (``estimators.py``) decides what to do.
"""

from __future__ import annotations

import numpy as np

from .ellipsoid import symmetrize
from .types import FloatArray

UPDATED = "updated"
NO_INFORMATION = "no_information"
INCONSISTENT = "inconsistent"

STATE_DIM = 3
CONSISTENCY_RTOL = 1e-9
"""Relative slack on ``|z̃| <= δ + σ`` before a strip is called inconsistent (rounding)."""


def _projection(p: FloatArray, h: FloatArray) -> tuple[FloatArray, float]:
    ph = p @ h
    return ph, float(h @ ph)


def guaranteed_update(
    theta: FloatArray, p: FloatArray, h: FloatArray, y: float, delta: float,
    criterion: str = "volume",
) -> tuple[FloatArray, FloatArray, str]:
    """Outer ellipsoid of ``E(θ̂, P) ∩ {θ : |y − hθ| <= δ}``, minimal volume or trace.

    Args:
        theta: ``(3,)`` centre θ̂ (rad).
        p: ``(3, 3)`` shape matrix P (rad²), SPD.
        h: ``(3,)`` measurement row.
        y: linear measurement (``y ≈ h θ``).
        delta: half-width ``δ > 0`` of the strip (noise bound + linearisation remainder).
        criterion: ``"volume"`` (Fogel & Huang) or ``"trace"``.
    Returns:
        ``(θ̂⁺, P⁺, status)`` with status ``updated``, ``no_information`` or ``inconsistent``
        (then θ̂, P are returned unchanged).
    """
    if criterion == "volume":
        t, q, status = guaranteed_step(theta.tolist(), p.tolist(), h.tolist(), float(y),
                                       float(delta))
        if status != UPDATED:
            return theta, p, status
        return np.array(t), np.array(q), status
    if criterion != "trace":
        raise ValueError(f"Expected criterion 'volume' or 'trace', got {criterion!r}.")
    ph, sigma2 = _projection(p, h)
    if not sigma2 > 0.0:
        return theta, p, NO_INFORMATION
    sigma = float(np.sqrt(sigma2))
    e = float(y - h @ theta)
    if abs(e) > (delta + sigma) * (1.0 + CONSISTENCY_RTOL):
        return theta, p, INCONSISTENT
    lo, hi = max(e - delta, -sigma), min(e + delta, sigma)   # clip the strip to E's slab
    e_c, d_c = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if d_c >= sigma * (1.0 - 1e-12):
        return theta, p, NO_INFORMATION
    d_c = max(d_c, 1e-12 * sigma)
    lam = _min_trace_lambda(p, ph, sigma2, e_c, d_c)
    if lam <= 0.0:
        return theta, p, NO_INFORMATION
    denom = d_c**2 + lam * sigma2
    b = 1.0 + lam - lam * e_c**2 / denom
    return (theta + lam * (ph / denom) * e_c,
            symmetrize(b * (p - lam * np.outer(ph, ph) / denom)), UPDATED)


def guaranteed_step(theta: list[float], p: list[list[float]], h: list[float], y: float,
                    delta: float) -> tuple[list[float], list[list[float]], str]:
    """Minimal-volume step of :func:`guaranteed_update` on plain floats (the hot loop).

    Same equations, one a line, on Python floats: for 3×3 matrices this is several times faster
    than numpy's per-call overhead. ``p`` must be symmetric; the result is exactly symmetric.
    """
    h0, h1, h2 = h
    (p00, p01, p02), (_, p11, p12), (_, _, p22) = p
    ph0 = p00 * h0 + p01 * h1 + p02 * h2                       # P hᵀ
    ph1 = p01 * h0 + p11 * h1 + p12 * h2
    ph2 = p02 * h0 + p12 * h1 + p22 * h2
    sigma2 = h0 * ph0 + h1 * ph1 + h2 * ph2                    # σ² = h P hᵀ
    if not sigma2 > 0.0:
        return theta, p, NO_INFORMATION
    sigma = sigma2 ** 0.5
    e = y - (h0 * theta[0] + h1 * theta[1] + h2 * theta[2])   # innovation z̃
    if abs(e) > (delta + sigma) * (1.0 + CONSISTENCY_RTOL):
        return theta, p, INCONSISTENT
    lo = e - delta if e - delta > -sigma else -sigma           # clip the strip to E's slab
    hi = e + delta if e + delta < sigma else sigma
    e_c = 0.5 * (lo + hi)
    d_c = 0.5 * (hi - lo)
    if d_c >= sigma * (1.0 - 1e-12):
        return theta, p, NO_INFORMATION
    d_c = max(d_c, 1e-12 * sigma)
    d2 = d_c * d_c
    lam = _min_volume_lambda(sigma2 / d2, e_c * e_c / d2, STATE_DIM)
    if lam <= 0.0:
        return theta, p, NO_INFORMATION
    denom = d2 + lam * sigma2
    b = 1.0 + lam - lam * e_c * e_c / denom                    # scale of the family member
    g = lam * e_c / denom                                      # θ̂⁺ = θ̂ + λ P hᵀ z̃ / (δ² + λσ²)
    # P⁺ = b (P − λ P hᵀ h P / (δ² + λσ²))
    c = lam / denom
    q01 = b * (p01 - c * ph0 * ph1)
    q02 = b * (p02 - c * ph0 * ph2)
    q12 = b * (p12 - c * ph1 * ph2)
    return ([theta[0] + g * ph0, theta[1] + g * ph1, theta[2] + g * ph2],
            [[b * (p00 - c * ph0 * ph0), q01, q02],
             [q01, b * (p11 - c * ph1 * ph1), q12],
             [q02, q12, b * (p22 - c * ph2 * ph2)]], UPDATED)


def _min_volume_lambda(g: float, e2: float, n: int) -> float:
    """Positive root of Fogel & Huang's quadratic, or 0 when the volume cannot decrease.

    With ``g = σ²/δ²`` and ``ē² = z̃²/δ²``, ``d/dλ log det P⁺(λ) = 0`` reads
    ``(n−1) g² λ² + g (2n − 1 − g + ē²) λ + n (1 − ē²) − g = 0``; the volume decreases from
    ``λ = 0`` iff the constant term is negative (then exactly one positive root).
    """
    a = (n - 1) * g * g
    b = g * (2 * n - 1 - g + e2)
    c = n * (1.0 - e2) - g
    if c >= 0.0:
        return 0.0
    disc = b * b - 4.0 * a * c
    # c < 0 and a > 0: disc > b², the root is positive; use the cancellation-free form.
    sq = disc ** 0.5
    root: float = (-2.0 * c) / (b + sq) if b > 0 else (-b + sq) / (2.0 * a)
    return root


def _min_trace_lambda(p: FloatArray, ph: FloatArray, sigma2: float, e: float, d: float) -> float:
    """λ minimising ``tr P⁺(λ)`` (golden-section search on ``β = λσ²/(δ² + λσ²) ∈ [0, 1)``)."""
    tr_p = float(np.trace(p))
    php = float(ph @ ph)

    def trace_of(beta: float) -> float:
        lam = beta * d * d / (sigma2 * (1.0 - beta))
        denom = d * d + lam * sigma2
        b = 1.0 + lam - lam * e * e / denom
        return b * (tr_p - lam * php / denom)

    lo, hi = 0.0, 1.0 - 1e-9
    gr = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - gr * (hi - lo), lo + gr * (hi - lo)
    f1, f2 = trace_of(x1), trace_of(x2)
    for _ in range(60):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - gr * (hi - lo)
            f1 = trace_of(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + gr * (hi - lo)
            f2 = trace_of(x2)
    beta = 0.5 * (lo + hi)
    if trace_of(beta) >= tr_p:
        return 0.0
    return beta * d * d / (sigma2 * (1.0 - beta))


def paper_update(
    theta: FloatArray, p: FloatArray, h: FloatArray, y: float, delta: float, mu: float,
) -> tuple[FloatArray, FloatArray, str]:
    """One step of the paper's regularised ellipsoidal observer (reading in the module doc).

    Args:
        theta: ``(3,)`` ε̂ of the paper, here θ̂ (rad) — the update is sign-symmetric.
        p: ``(3, 3)`` the paper's R (rad²).
        h: ``(3,)`` ĥ_{l+1}.
        y: linear measurement, so ``z̃ = y − h θ̂``.
        delta: δ, the dead-zone half-width (``δ >= |δz|`` for a guarantee).
        mu: μ, the bound on ``|δh|`` of the regularisation.
    Returns:
        ``(θ̂⁺, P⁺, status)``.
    """
    ph, sigma2 = _projection(p, h)
    if not sigma2 > 0.0:
        return theta, p, NO_INFORMATION
    sigma = float(np.sqrt(sigma2))
    z = float(y - h @ theta)                                   # z̃_{l+1} = ẑ − ĥ ε̂
    if abs(z) > (delta + sigma) * (1.0 + CONSISTENCY_RTOL):
        return theta, p, INCONSISTENT
    if abs(z) <= delta:
        return theta, p, NO_INFORMATION                         # β = 0: dead zone
    beta = min(1.0 - delta / abs(z), 1.0 / (1.0 + mu / sigma))  # β_{l+1}
    k = ph / sigma2                                            # K = R ĥᵀ σ⁻²
    rho = 1.0 + beta * z * z / sigma2                          # ρ_{l+1}, printed sign
    theta_new = theta + beta * k * z                           # ε̂ + β K z̃
    p_new = symmetrize(rho * (p - beta * np.outer(k, ph)))     # ρ (R − β K ĥ R)
    return theta_new, p_new, UPDATED


def exact_family_scale(beta: float, sigma2: float, z: float, delta: float) -> float:
    """``b(β)`` of the exact outer-bound family (for the tests of the printed ρ)."""
    return 1.0 + beta * delta * delta / (sigma2 * (1.0 - beta)) - beta * z * z / sigma2
