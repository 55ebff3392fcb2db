"""Minimum-volume enclosing ellipsoids of point sets (3-D), with a certified volume gap.

Two problems, one algorithm (Khachiyan's, with Todd & Yildirim's away steps, 2007):

* :func:`mvee` — the minimum-volume ellipsoid containing points ``v_i`` ``(N, 3)``, centre free.
  Lifted to ``q_i = (v_i, 1)`` in R⁴ it is the centred MVEE there; the dual is
  ``max_u log det X(u)``, ``X(u) = Σ u_i q_i q_iᵀ``, ``u >= 0``, ``Σ u = 1``, and for any feasible
  ``u``, with ``c = Σ u_i v_i`` and ``S = Σ u_i (v_i − c)(v_i − c)ᵀ`` (``det X = det S``),
  ``det(3 S(u)) <= det P*`` (weak duality; equality at the optimum, where ``P* = 3 S(u*)``).
* :func:`mvee_centered` — the smallest ellipsoid with a GIVEN centre ``c`` containing the points:
  the MVEE of the symmetric set ``{±(v_i − c)}``, which is centred at 0 by symmetry; the weights
  of ``x`` and ``−x`` are equal, so the problem is ``max_u log det M(u)``,
  ``M = Σ u_i x_i x_iᵀ`` in R³ (no lifting), with ``det(3 M(u)) <= det P*``.

The iteration moves weight to the point of largest ``κ_i = q_iᵀ X⁻¹ q_i`` (or away from the
weighted point of smallest κ) with the exact line search of ``log det``. It stops when the
certificate holds: the returned shape is ``P = S · max_i (v_i − c)ᵀ S⁻¹ (v_i − c)`` (every point
inside, exactly: scaled by the largest Mahalanobis distance, not approximately), and
``vol(P) / vol(P*) <= (max_i (v_i − c)ᵀ S⁻¹ (v_i − c) / 3)^{3/2} <= 1 + volume_rtol``.

Deterministic: fixed iteration order, ``argmax`` ties to the lowest index.

Compiled kernel: :func:`mvee` and :func:`mvee_centered` run one fit in C
(``core/csrc/_mvee_c.c``, the same steps in the same order) when ``kernels.get("mvee_c")``
returns it; the numpy functions here (``_mvee_reference``, ``_mvee_centered_reference``) are the
reference it is tested against (``test/test_kernel_mvee.py``) and what runs without the build.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from . import kernels
from .ellipsoid import symmetrize
from .types import FloatArray

VOLUME_RTOL: float = 0.01
"""Default bound on ``vol(P) / vol(P_opt) − 1`` (certified)."""
MAX_ITERATIONS: int = 20000
CONTAINMENT_MARGIN: float = 1.0 + 1e-12
"""Factor on the exact scale, so that the rounding of P⁻¹ cannot put a point at 1 + 1e-16."""
DIM: int = 3


@dataclass(frozen=True)
class MveeResult:
    """An enclosing ellipsoid ``{θ | (θ − c)ᵀ P⁻¹ (θ − c) <= 1}`` and its certificate.

    Attributes:
        center: ``(3,)`` centre c (rad).
        shape: ``(3, 3)`` shape matrix P (rad²); every input point is inside.
        weights: ``(N,)`` dual weights ``u`` (a warm start for the next call).
        volume_ratio_bound: certified upper bound on ``vol(P) / vol(optimum)``.
        iterations: iterations used.
    """

    center: FloatArray
    shape: FloatArray
    weights: FloatArray
    volume_ratio_bound: float
    iterations: int


def _initial_weights(q: FloatArray, weights: FloatArray | None) -> tuple[FloatArray, bool]:
    """The warm start as given (normalised) if it is a valid one with ``X(u)`` well
    conditioned; else uniform weights (Khachiyan's start). The flag: ``u`` is the given warm
    start and ``λ_min(X(u)) > WARM_START_MIN_CONDITION λ_max`` (so if Khachiyan stops at once
    on it, :func:`_certified` holds: the same ``X``, a stricter condition, the same κ)."""
    n = len(q)
    uniform = np.full(n, 1.0 / n)
    if weights is None:
        return uniform, False
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != n or not np.all(np.isfinite(w)) or np.any(w < 0.0) or not np.sum(w) > 0.0:
        return uniform, False
    u = w / float(np.sum(w))
    # zero weights are fine (a toward step adds weight to any point), a singular X(u) is not
    # (weighted points in a plane): then half the weight goes to the uniform start
    lam = np.linalg.eigvalsh((q * u[:, None]).T @ q)
    if not lam[0] > WARM_START_MIN_CONDITION * lam[-1]:
        return np.asarray(0.5 * u + 0.5 * uniform, dtype=np.float64), False
    return np.asarray(u, dtype=np.float64), True


WARM_START_MIN_CONDITION: float = 1e-8
"""Smallest ``λ_min / λ_max`` of ``X(u)`` accepted from a warm start."""
RESYNC_PERIOD: int = 32
"""Iterations between two full recomputations of ``X⁻¹`` and κ (rank-one updates between)."""
CERTIFIED_MIN_CONDITION: float = 1e-12
"""Smallest ``λ_min / λ_max`` of ``X(u)`` for which :func:`_certified` trusts ``X⁻¹``."""
CERTIFIED_RTOL: float = 1e-9
"""Slack of :func:`_certified` on the κ target (fresh values vs the updated ones)."""


def _khachiyan(q: FloatArray, u: FloatArray, kappa_target: float, volume_rtol: float
               ) -> tuple[FloatArray, int]:
    """Weights ``u`` with ``max κ <= kappa_target`` (the certificate) for points ``q`` ``(N, n)``.

    One step moves weight ``α`` toward the point of largest κ, or away from the weighted point
    of smallest κ, ``X⁺ = (1 − α) X + α q_j q_jᵀ`` (``α < 0`` away), with the exact line search
    ``α* = (κ_j − n) / (n (κ_j − 1))`` of ``log det X``. Between full recomputations (every
    :data:`RESYNC_PERIOD` steps and before stopping) ``X⁻¹`` and κ follow by Sherman–Morrison:
    ``X⁺⁻¹ = (X⁻¹ − α g gᵀ / (1 − α + α κ_j)) / (1 − α)``, ``g = X⁻¹ q_j``,
    ``κ⁺_i = (κ_i − α (q_i·g)² / (1 − α + α κ_j)) / (1 − α)``.
    """
    n = q.shape[1]
    x_inv = np.linalg.inv((q * u[:, None]).T @ q)
    kappa = np.einsum("ij,ij->i", q @ x_inv, q)
    since_sync = 0
    for it in range(1, MAX_ITERATIONS + 1):
        j_up = int(np.argmax(kappa))
        k_up = float(kappa[j_up])
        if k_up <= kappa_target:
            if since_sync == 0:
                return u, it
            x_inv = np.linalg.inv((q * u[:, None]).T @ q)            # confirm on fresh values
            kappa = np.einsum("ij,ij->i", q @ x_inv, q)
            since_sync = 0
            continue
        sup = np.flatnonzero(u)
        j_dn = int(sup[np.argmin(kappa[sup])])
        k_dn = float(kappa[j_dn])
        if k_up / n - 1.0 >= 1.0 - k_dn / n:
            j, alpha = j_up, (k_up - n) / (n * (k_up - 1.0))           # toward j_up
            u = (1.0 - alpha) * u
            u[j] += alpha
        else:
            j = j_dn                                                  # away from j_dn
            a_max = u[j] / (1.0 - u[j])
            a = a_max if k_dn <= 1.0 else min((n - k_dn) / (n * (k_dn - 1.0)), a_max)
            alpha = -a
            u = (1.0 - alpha) * u
            u[j] += alpha
            if a == a_max:
                u[j] = 0.0
        since_sync += 1
        if since_sync >= RESYNC_PERIOD:
            x_inv = np.linalg.inv((q * u[:, None]).T @ q)
            kappa = np.einsum("ij,ij->i", q @ x_inv, q)
            since_sync = 0
            continue
        g = x_inv @ q[j]
        k_j = float(kappa[j])
        denom = 1.0 - alpha + alpha * k_j
        w = q @ g
        kappa = (kappa - (alpha / denom) * w * w) / (1.0 - alpha)
        x_inv = (x_inv - (alpha / denom) * np.outer(g, g)) / (1.0 - alpha)
    return u, MAX_ITERATIONS


def _certified(q: FloatArray, u: FloatArray, kappa_target: float) -> bool:
    """Whether ``X(u)`` is well conditioned and ``max κ <= kappa_target`` on fresh values."""
    x = (q * u[:, None]).T @ q
    lam = np.linalg.eigvalsh(x)
    if not lam[0] > CERTIFIED_MIN_CONDITION * lam[-1]:
        return False
    kappa = np.einsum("ij,ij->i", q @ np.linalg.inv(x), q)
    return bool(np.max(kappa) <= kappa_target * (1.0 + CERTIFIED_RTOL))


def mvee(points: FloatArray, volume_rtol: float = VOLUME_RTOL,
         weights: FloatArray | None = None) -> MveeResult:
    """Minimum-volume enclosing ellipsoid of ``points`` ``(N, 3)`` (N >= 4, full rank), rad.

    Args:
        points: ``(N, 3)`` the points (e.g. a polytope's vertices).
        volume_rtol: certified ``vol / vol_opt − 1`` bound.
        weights: ``(N,)`` warm start (e.g. the previous result's weights mapped to these points).
    """
    _c = kernels.get("mvee_c")
    if _c is not None:
        v = np.asarray(points, dtype=np.float64).reshape(-1, DIM)
        if len(v) < DIM + 1:
            raise ValueError(f"Expected at least {DIM + 1} points, got {len(v)}.")
        fit = _fit_compiled(_c, v, None, volume_rtol, weights)
        if fit is not None:
            return fit
    return _mvee_reference(points, volume_rtol, weights)


def _mvee_reference(points: FloatArray, volume_rtol: float = VOLUME_RTOL,
                    weights: FloatArray | None = None) -> MveeResult:
    """:func:`mvee` in numpy (the reference of the compiled kernel)."""
    v = np.asarray(points, dtype=np.float64).reshape(-1, DIM)
    if len(v) < DIM + 1:
        raise ValueError(f"Expected at least {DIM + 1} points, got {len(v)}.")
    # centre and scale the points first: κ is affine-invariant, the 4 × 4 solves are not
    origin = v.mean(axis=0)
    scale = float(np.max(np.abs(v - origin))) or 1.0
    x = (v - origin) / scale
    q = np.column_stack([x, np.ones(len(x))])
    # κ_i = 1 + m_i with m_i the Mahalanobis² in S; the certificate is max m <= 3 (1 + ρ)^{2/3}
    m_target = DIM * (1.0 + volume_rtol) ** (2.0 / DIM)
    u0, conditioned = _initial_weights(q, weights)
    u, it = _khachiyan(q, u0, 1.0 + m_target, volume_rtol)
    # it == 1: no step, max κ <= target on fresh values of u0; with ``conditioned`` that is
    # _certified's test already passed (the warm start's usual case: ~80 % of exposures)
    if weights is not None and not (it == 1 and conditioned) and \
            not _certified(q, u, 1.0 + m_target):
        return _mvee_reference(points, volume_rtol, None)           # distrust the warm start
    c = u @ x
    d = x - c
    s = symmetrize((d * u[:, None]).T @ d)                         # S = Σ u (x − c)(x − c)ᵀ
    m = np.einsum("ij,ij->i", d, np.linalg.solve(s, d.T).T)
    m_max = float(np.max(m))
    shape = symmetrize(s * (m_max * CONTAINMENT_MARGIN)) * scale**2
    return MveeResult(origin + c * scale, shape, u, (m_max / DIM) ** (DIM / 2.0), it)


def mvee_centered(points: FloatArray, center: FloatArray, volume_rtol: float = VOLUME_RTOL,
                  weights: FloatArray | None = None) -> MveeResult:
    """Smallest-volume ellipsoid centred at ``center`` ``(3,)`` containing ``points`` ``(N, 3)``.

    The MVEE of ``{±(v_i − c)}`` (see the module doc). The points must span R³ about ``c``.
    """
    _c = kernels.get("mvee_c")
    if _c is not None:
        v = np.asarray(points, dtype=np.float64).reshape(-1, DIM)
        if len(v) >= DIM:                   # else the reference raises its ValueError
            c = np.asarray(center, dtype=np.float64).reshape(DIM)
            fit = _fit_compiled(_c, v, c, volume_rtol, weights)
            if fit is not None:
                return fit
    return _mvee_centered_reference(points, center, volume_rtol, weights)


def _mvee_centered_reference(points: FloatArray, center: FloatArray,
                             volume_rtol: float = VOLUME_RTOL,
                             weights: FloatArray | None = None) -> MveeResult:
    """:func:`mvee_centered` in numpy (the reference of the compiled kernel)."""
    c = np.asarray(center, dtype=np.float64).reshape(DIM)
    x = np.asarray(points, dtype=np.float64).reshape(-1, DIM) - c
    scale = float(np.max(np.abs(x)))
    if not scale > 0.0 or len(x) < DIM:
        raise ValueError("Expected points spanning R³ about the centre.")
    x = x / scale
    m_target = DIM * (1.0 + volume_rtol) ** (2.0 / DIM)
    u0, conditioned = _initial_weights(x, weights)
    u, it = _khachiyan(x, u0, m_target, volume_rtol)
    if weights is not None and not (it == 1 and conditioned) and \
            not _certified(x, u, m_target):          # (it == 1 and conditioned: see mvee)
        return _mvee_centered_reference(points, center, volume_rtol, None)  # distrust it
    mm = symmetrize((x * u[:, None]).T @ x)                         # M = Σ u x xᵀ
    m = np.einsum("ij,ij->i", x, np.linalg.solve(mm, x.T).T)
    m_max = float(np.max(m))
    shape = symmetrize(mm * (m_max * CONTAINMENT_MARGIN)) * scale**2
    return MveeResult(c.copy(), shape, u, (m_max / DIM) ** (DIM / 2.0), it)


def _fit_compiled(_c: ModuleType, v: FloatArray, center: FloatArray | None,
                  volume_rtol: float, weights: FloatArray | None) -> MveeResult | None:
    """One fit by the compiled kernel (``_mvee_c.fit``): :func:`mvee` when ``center`` is None,
    else :func:`mvee_centered`; ``None`` when the kernel hands the call back to the reference
    (a non-finite input, a matrix that is not numerically positive definite).

    ``v`` ``(N, 3)``, ``center`` ``(3,)``; ``weights`` as :func:`_initial_weights` takes them (a
    wrong length is a cold start there, so it is one here).
    """
    n = len(v)
    w = None
    if weights is not None:
        w_in = np.asarray(weights, dtype=np.float64).reshape(-1)
        w = np.ascontiguousarray(w_in) if len(w_in) == n else None
    lifted = center is None
    # the κ target: m_i <= m_target for the centred problem, κ_i = 1 + m_i lifted (see mvee)
    m_target = DIM * (1.0 + volume_rtol) ** (2.0 / DIM)
    kappa_target = 1.0 + m_target if lifted else m_target
    u = np.empty(n)
    c_out = np.empty(DIM)
    shape = np.empty((DIM, DIM))
    status, iterations, ratio = _c.fit(
        np.ascontiguousarray(v), None if center is None else np.ascontiguousarray(center), w,
        kappa_target, MAX_ITERATIONS, RESYNC_PERIOD, WARM_START_MIN_CONDITION,
        CERTIFIED_MIN_CONDITION, CERTIFIED_RTOL, CONTAINMENT_MARGIN, u, c_out, shape)
    if status != 0:
        return None
    return MveeResult(c_out, shape, u, float(ratio), int(iterations))


def max_mahalanobis2(points: FloatArray, center: FloatArray, shape: FloatArray) -> float:
    """``max_i (v_i − c)ᵀ P⁻¹ (v_i − c)``: ``<= 1`` when every point is inside."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    return float(np.max(np.einsum("ij,ij->i", d, np.linalg.solve(shape, d.T).T)))
