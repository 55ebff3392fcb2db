"""Pair measurements of the misalignment: the paper's eqs. (4)-(10), with its typos fixed.

Notation (paper -> code). ``r`` is a star of the reference tracker P1, ``s`` a star of the
aligned tracker P2; a tilde marks a measured vector, no mark a catalogue vector (``icrf``).

* ``θ`` (rad, ``<ref>`` frame) is the contract's misalignment: ``R(q_rel) = Exp(θ) R(q_nom)``;
  the paper's small-rotation vector is ``ε = −θ`` (see ``docs/conventions.md``).
* ``ŝ = Exp(θ̂) R(q_nom) s̃``: the measured P2 vector expressed in P1 with the current estimate
  (paper eq. 5).
* Measurement (paper eq. 9): ``z = r·s − r̃·ŝ`` — catalogue angular distance (frame independent,
  eq. 7) minus the measured one.
* Sensitivity: exactly ``f(θ) = r̃ᵀ Exp(θ) R(q_nom) s̃`` is the measured dot product as a function
  of the misalignment; ``z(θ) = r·s − f(θ)`` vanishes at the truth (without noise), and
  ``f(θ̂ + Δ) = f(θ̂) + h Δ + O(|Δ|²)`` with

      h = (ŝ × r̃)ᵀ J_l(θ̂)                                          (1 × 3)

  (``J_l`` the left Jacobian of SO(3), the identity at ``θ̂ = 0``). So the linear model the
  observers use is ``z̃ = h (θ − θ̂) + noise``. In the paper's ε this is eq. (10),
  ``h_ε = r̃ᵀ F(ŝ)``, with ``F`` the *true* cross-product matrix: the printed first row
  ``(0, x3, x2)`` is a typo for ``(0, −x3, x2)``; and ``h_ε = −h`` because ``ε = −θ``.
* Bound on the noise of one pair (replaces the paper's ``δz² ≤ δ_r² + δ_s²``, which is not a
  bound). If every measured star direction is within ``δ_r`` (P1) / ``δ_s`` (P2) rad of the true
  one, the measured angle ``ψ̃`` between ``r̃`` and ``ŝ`` (at the true θ) is within
  ``D = δ_r + δ_s`` of the catalogue angle ``ψ`` (triangle inequality on the sphere, attained), so

      |δz| <= δ_l = max(cos(max(ψ − D, 0)) − cos ψ,  cos ψ − cos(min(ψ + D, π)))
             ≈ D sin ψ + D²/2 · |cos ψ|

  exactly, per pair, from the catalogue geometry. The worst case of the paper's δz is
  ``(δ_r + δ_s)`` (times ``sin ψ <= 1``), not ``sqrt(δ_r² + δ_s²)``.
* Linearisation remainder: ``|f(θ) − f(θ̂) − h (θ − θ̂)| <= c_lin |θ − θ̂|²`` with
  ``c_lin = LINEARIZATION_CONSTANT = 1/2``, for any θ̂. Proof: with ``g(t) = r̃ᵀ Exp(θ̂ + tΔ) s₀``
  the remainder is ``∫₀¹ (1 − t) g''(t) dt``, and for skew ``A, B`` the second derivative of
  ``e^{A + tB}`` is ``2 ∫_{simplex} e^{s₁X} B e^{s₂X} B e^{s₃X}`` (a simplex of volume 1/2, unitary
  factors), so ``|g''| <= |B|₂² = |Δ|²`` and the remainder is at most ``|Δ|²/2``. The guaranteed
  observers add ``c_lin (sqrt(λ_max(P)) + |θ̂ − θ_lin|)²`` to ``δ_l``.
* ``μ`` (the paper's bound on ``|δh|``): ``h`` moves by at most ``|δŝ| + |δr̃| <= D``.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import kernels
from .rotations import left_jacobian, quat_to_matrix, rotvec_to_matrix
from .types import FloatArray, StarFrame

PAIRING_MODES = ("paper", "all")
"""``paper``: the l-th star of P1 with the l-th of P2, ``n = min(m1, m2)``;
``all``: every cross pair, ``n = m1 m2`` (each star's error then enters several pairs)."""

LINEARIZATION_CONSTANT: float = 0.5
"""``c_lin``: bound on the second-order remainder of ``f`` per rad² of ``|θ − θ̂|²``."""


@dataclass(frozen=True)
class PairMeasurements:
    """Linearised scalar measurements of one exposure pair, at ``theta_lin_rad``.

    Attributes:
        theta_lin_rad: ``(3,)`` linearisation point θ̂ (rad, ``<ref>`` frame).
        innovation: ``(n,)`` ``z̃_l = r·s − r̃·ŝ`` at ``theta_lin_rad`` (dimensionless).
        h: ``(n, 3)`` rows ``h_l`` with ``z̃_l ≈ h_l (θ − θ̂)``.
        noise_bound: ``(n,)`` ``δ_l``, worst case of the star-noise part of ``z̃_l``.
        h_error_bound: ``(n,)`` ``μ_l``, bound on ``|δh_l|``.
        cos_catalog: ``(n,)`` catalogue ``r·s`` (``cos ψ``).
        ref_index: ``(n,)`` index of the P1 star of each pair.
        other_index: ``(n,)`` index of the P2 star of each pair.
        r_meas: ``(n, 3)`` ``r̃`` of each pair (P1 frame).
        s_hat: ``(n, 3)`` ``ŝ`` of each pair (P1 frame).
    """

    theta_lin_rad: FloatArray
    innovation: FloatArray
    h: FloatArray
    noise_bound: FloatArray
    h_error_bound: FloatArray
    cos_catalog: FloatArray
    ref_index: NDArray[np.intp]
    other_index: NDArray[np.intp]
    r_meas: FloatArray
    s_hat: FloatArray

    @property
    def count(self) -> int:
        """Number of pairs ``n``."""
        return int(self.innovation.shape[0])

    @functools.cached_property
    def linear_measurement(self) -> FloatArray:
        """``(n,)`` ``y_l = z̃_l + h_l θ_lin``: the linear model ``y ≈ h θ``.

        Computed once per instance (an exposure asks for it four times), read-only; the
        compiled ``build`` fills this cache itself (the same numbers, see ``_pairs_c.c``)."""
        y: FloatArray = self.innovation + self.h @ self.theta_lin_rad
        y.flags.writeable = False
        return y

    def subset(self, keep: NDArray[np.bool_]) -> "PairMeasurements":
        """The pairs where ``keep`` is true (``self`` when that is all of them: the arrays
        are only read, and a copy would hold the same values)."""
        k = np.asarray(keep, dtype=bool)
        # (every element true, counted: np.count_nonzero is cheaper than k.all() on a few pairs)
        if k.shape == (self.count,) and np.count_nonzero(k) == k.shape[0]:
            return self
        return PairMeasurements(
            self.theta_lin_rad, self.innovation[k], self.h[k], self.noise_bound[k],
            self.h_error_bound[k], self.cos_catalog[k], self.ref_index[k],
            self.other_index[k], self.r_meas[k], self.s_hat[k],
        )


def as_kernel_array(a: FloatArray) -> FloatArray:
    """``a`` as the C-contiguous float64 array a compiled kernel reads (no copy when it is)."""
    return np.ascontiguousarray(a, dtype=np.float64)


def as_index_array(a: NDArray[np.intp]) -> NDArray[np.int64]:
    """Star indices as the C-contiguous int64 array a compiled kernel reads (no copy when
    they are: ``np.intp`` is int64 on the 64-bit platforms)."""
    return np.ascontiguousarray(a, dtype=np.int64)


def pair_indices(m_ref: int, m_other: int,
                 pairing: str) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Indices ``(i, j)`` of the cross pairs for a pairing mode (see :data:`PAIRING_MODES`).

    The arrays are cached per ``(m_ref, m_other, pairing)`` and read-only.
    """
    if pairing not in PAIRING_MODES:
        raise ValueError(f"Expected pairing to be one of {PAIRING_MODES}, got {pairing!r}.")
    return _pair_indices(int(m_ref), int(m_other), pairing)


@functools.lru_cache(maxsize=256)
def _pair_indices(m_ref: int, m_other: int,
                  pairing: str) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    if pairing == "paper":
        n = min(m_ref, m_other)
        i = np.arange(n, dtype=np.intp)
        j = i.copy()
    else:
        grid_i, grid_j = np.meshgrid(np.arange(m_ref, dtype=np.intp),
                                     np.arange(m_other, dtype=np.intp), indexing="ij")
        i, j = grid_i.reshape(-1), grid_j.reshape(-1)
    i.flags.writeable = False
    j.flags.writeable = False
    return i, j


def angular_distance_bound(cos_psi: FloatArray, d_rad: FloatArray | float) -> FloatArray:
    """Worst case of ``|cos ψ̃ − cos ψ|`` over ``|ψ̃ − ψ| <= D`` (``ψ, ψ̃ ∈ [0, π]``).

    Args:
        cos_psi: ``(n,)`` cosines of the catalogue angles.
        d_rad: ``D = δ_r + δ_s`` (rad), scalar or ``(n,)``.
    Returns:
        ``(n,)`` the exact bound ``δ_l`` (cosine is monotone on ``[0, π]``).
    """
    psi = np.arccos(np.clip(cos_psi, -1.0, 1.0))
    c = np.cos(psi)
    lower = np.cos(np.maximum(psi - d_rad, 0.0)) - c
    upper = c - np.cos(np.minimum(psi + d_rad, np.pi))
    bound: FloatArray = np.maximum(lower, upper)
    return bound


def build_pair_measurements(
    ref: StarFrame,
    other: StarFrame,
    q_nom_xyzw: FloatArray,
    theta_lin_rad: FloatArray,
    bound_ref_rad: float,
    bound_other_rad: float,
    pairing: str = "all",
) -> PairMeasurements:
    """Pair measurements of one exposure of ``<ref>`` (P1) and ``<name>`` (P2).

    Args:
        ref: stars of the reference tracker (measured in P1, catalogue in icrf), ``m1`` stars.
        other: stars of the aligned tracker (measured in P2), ``m2`` stars.
        q_nom_xyzw: ``(4,)`` nominal orientation of P2 in P1.
        theta_lin_rad: ``(3,)`` linearisation point θ̂ (rad, P1 frame).
        bound_ref_rad: ``δ_r``, bound on the angular error of one P1 star (rad).
        bound_other_rad: ``δ_s``, bound on the angular error of one P2 star (rad).
        pairing: ``"paper"`` or ``"all"``.
    Returns:
        The ``n`` linearised pair measurements.
    """
    theta = np.asarray(theta_lin_rad, dtype=np.float64).reshape(3)
    i, j = pair_indices(ref.count, other.count, pairing)
    d = float(bound_ref_rad) + float(bound_other_rad)
    _c = kernels.get("pairs_c")
    if _c is not None:   # core/csrc/_pairs_c.c build(): the code below, one loop over the pairs
        n = i.shape[0]
        innovation, noise_bound, cos_cat = np.empty(n), np.empty(n), np.empty(n)
        h, r_meas, s_hat = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        linear = np.empty(n)
        c64, i64 = as_kernel_array, as_index_array
        _c.build(c64(ref.measured_unit), c64(ref.catalog_unit), c64(other.measured_unit),
                 c64(other.catalog_unit), c64(q_nom_xyzw), c64(theta), d, i64(i), i64(j),
                 innovation, h, noise_bound, cos_cat, r_meas, s_hat, linear)
        meas = PairMeasurements(theta, innovation, h, noise_bound, np.full(n, d), cos_cat,
                                i, j, r_meas, s_hat)
        # the kernel formed y = z̃ + h θ_lin as the property would (same rounding): its cache
        linear.flags.writeable = False
        vars(meas)["linear_measurement"] = linear
        return meas
    rot = rotvec_to_matrix(theta) @ quat_to_matrix(q_nom_xyzw)
    s_hat_all = other.measured_unit @ rot.T  # (m2, 3) P2 -> P1 with the estimate
    r_meas = ref.measured_unit[i]
    s_hat = s_hat_all[j]
    # all m1 x m2 dot products by one small matmul each, then the pairs picked out
    cos_cat = (ref.catalog_unit @ other.catalog_unit.T)[i, j]
    cos_meas = (ref.measured_unit @ s_hat_all.T)[i, j]
    innovation = cos_cat - cos_meas
    sx, sy, sz = s_hat.T
    rx, ry, rz = r_meas.T
    cross = np.column_stack([sy * rz - sz * ry, sz * rx - sx * rz, sx * ry - sy * rx])  # ŝ × r̃
    h = cross @ left_jacobian(theta)
    noise_bound = angular_distance_bound(cos_cat, d)
    mu = np.full(innovation.shape, d)
    return PairMeasurements(theta, innovation, h, noise_bound, mu, cos_cat, i, j, r_meas, s_hat)


def measured_dot(ref: StarFrame, other: StarFrame, q_nom_xyzw: FloatArray,
                 theta_rad: FloatArray, pairing: str = "all") -> FloatArray:
    """Exact nonlinear ``f(θ) = r̃ᵀ Exp(θ) R(q_nom) s̃`` for every pair, ``(n,)``.

    The reference the tests use to check ``h`` by finite differences.
    """
    i, j = pair_indices(ref.count, other.count, pairing)
    rot = rotvec_to_matrix(np.asarray(theta_rad, dtype=np.float64)) @ quat_to_matrix(q_nom_xyzw)
    dots: FloatArray = np.einsum("ij,ij->i", ref.measured_unit[i],
                                 (other.measured_unit @ rot.T)[j])
    return dots


NOISE_MODELS: tuple[str, ...] = ("isotropic", "polar_angles")
"""The star-error models an estimator can assume (:func:`tangent_factors`): the one list, used
by the parameter table and the fused attitude."""


def tangent_factors(unit: FloatArray, sigma_rad: float, model: str) -> FloatArray:
    """Square-root factors ``L`` ``(m, 3, 2)`` of the star direction errors: ``Σ = L Lᵀ`` (rad²).

    The two columns span the tangent plane of each star, scaled by the error's σ along them.

    Models:
        ``isotropic``: σ on both tangent axes, ``Σ = σ² (I − u uᵀ)``.
        ``polar_angles``: the paper's model, errors σ on the off-boresight angle β and on the
        azimuth α: ``Σ = σ² (e_β e_βᵀ + sin²β e_α e_αᵀ)``.
    """
    u = np.asarray(unit, dtype=np.float64).reshape(-1, 3)
    sig = float(sigma_rad)
    x, y, z = u.T
    rho = np.hypot(x, y)                      # sin β (β the off-boresight angle)
    on_axis = rho < 1e-15
    safe = np.where(on_axis, 1.0, rho)
    ca = np.where(on_axis, 1.0, x / safe)     # cos α, sin α of the azimuth (α = 0 on the axis)
    sa = np.where(on_axis, 0.0, y / safe)
    if model not in NOISE_MODELS:
        raise ValueError(f"Expected noise model 'isotropic' or 'polar_angles', got {model!r}.")
    # filled column by column (np.column_stack / np.stack cost more than the arithmetic)
    out = np.empty((u.shape[0], 3, 2))
    out[:, 0, 0], out[:, 1, 0], out[:, 2, 0] = ca * z, sa * z, -rho   # e_β = ∂u/∂β
    out[:, 0, 1], out[:, 1, 1], out[:, 2, 1] = -sa, ca, 0.0           # e_α = ∂u/∂α / sin β
    if model == "polar_angles":
        out[:, :, 1] *= rho[:, None]                                  # sin β e_α
    out *= sig
    return out


def tangent_covariances(unit: FloatArray, sigma_rad: float, model: str) -> FloatArray:
    """Covariance ``(m, 3, 3)`` of each star's direction error (rad², tracker frame), ``L Lᵀ``
    of :func:`tangent_factors`."""
    f = tangent_factors(unit, sigma_rad, model)
    return f @ np.swapaxes(f, -1, -2)


def pair_noise_factor(meas: PairMeasurements, factor_ref: FloatArray,
                      factor_other_p1: FloatArray, m_ref: int, m_other: int) -> FloatArray:
    """Factor ``F`` ``(n, 2 (m1 + m2))`` with pair-noise covariance ``C = F Fᵀ``.

    To first order ``δz_l = −(δr_i · ŝ_j + r̃_i · δs_j)``; the star errors are independent,
    ``δr_i = L_i ξ_i``, ``δs_j = M_j ζ_j`` with unit normal ``ξ, ζ`` (2 each) and the factors
    ``factor_ref (m1, 3, 2)`` (P1) and ``factor_other_p1 (m2, 3, 2)`` (P2 errors in P1 axes).
    Under ``all`` pairing the pairs sharing a star are correlated.
    """
    n = meas.count
    f = np.zeros((n, 2 * (m_ref + m_other)))
    rows = np.arange(n)
    a = np.einsum("nk,nkl->nl", meas.s_hat, factor_ref[meas.ref_index])       # ŝᵀ L_i
    b = np.einsum("nk,nkl->nl", meas.r_meas, factor_other_p1[meas.other_index])  # r̃ᵀ M_j
    for c in range(2):
        f[rows, 2 * meas.ref_index + c] = -a[:, c]
        f[rows, 2 * (m_ref + meas.other_index) + c] = -b[:, c]
    return f
