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

Containment, rigorously, for the published floats: the returned ``(c, P)`` satisfy
``(v_i − c)ᵀ P⁻¹ (v_i − c) <= 1`` in exact arithmetic for every input row ``v_i`` (the floats
as given), for any conditioning of ``S``: ``P = S · m_max · f`` with the factor
``f = 1 + max(1e-12, β)`` of :func:`_containment_factor`, an a-posteriori bound on every
rounding between the inputs and the published numbers (derivation there). ``β`` grows with
``κ_B = ‖ |L⁻¹| |L| ‖_F²`` (``S = L Lᵀ``, Cholesky), a condition number of ``S`` that is
invariant under diagonal scaling and at most ``tr(S) tr(S⁻¹) <= 2 cond(S) + 7``; with a free
centre also with the rounding of the published centre against the thinnest semi-axis
(``u ‖c‖ / √λ_min(P)``). The factor stays exactly ``1 + 1e-12`` (:data:`CONTAINMENT_MARGIN`:
the results do not move) while ``β <= 1e-12``: up to ``κ_B ≈ 1400``, i.e. ``cond(S) ≈ 700`` in
the worst orientation and much further for sets near the coordinate axes (the paper scenario's
hybrid fits: ``κ_B`` 4–21 at ``cond(S)`` 150–860, all at the floor). Above it ``P`` grows by the
bound itself (measured on random orientations: the floor still at ``cond(S) = 1e3``, median
``4e-12`` at ``1e4``, ``4e-6`` at ``1e10``); where
``β`` exceeds :data:`CONTAINMENT_MARGIN_MAX` (``κ_B ≳ 1.5e12``: a near-singular fit) no
ellipsoid is published: ``LinAlgError``, which the estimators meet with their Fogel–Huang
fallback (as they meet a singular ``S``). Both backends compute ``m_i`` and ``f`` with the same
operations in the same order (:func:`_cholesky3`, :func:`_mahalanobis2`,
:func:`_containment_factor`), so for the same ``S`` and rows they agree bit for bit.

Deterministic: fixed iteration order, ``argmax`` ties to the lowest index.

Compiled kernel: :func:`mvee` and :func:`mvee_centered` run one fit in C
(``core/csrc/_mvee_c.c``, the same steps in the same order) when ``kernels.get("mvee_c")``
returns it; the numpy functions here (``_mvee_reference``, ``_mvee_centered_reference``) are the
reference it is tested against (``test/test_kernel_mvee.py``) and what runs without the build.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from types import ModuleType

import numpy as np

from . import kernels
from .ellipsoid import symmetrize
from .types import FloatArray

VOLUME_RTOL: float = 0.01
"""Default bound on ``vol(P) / vol(P_opt) − 1`` (certified)."""
MAX_ITERATIONS: int = 20000
CONTAINMENT_MARGIN: float = 1.0 + 1e-12
"""Smallest factor on the computed scale ``m_max`` (the factor of every well-conditioned fit:
:func:`_containment_factor`)."""
CONTAINMENT_MARGIN_MAX: float = 1e-3
"""Largest ``f − 1`` published (``P`` 0.1 % larger, semi-axes 0.05 %); above it the fit is near
singular and :func:`mvee` / :func:`mvee_centered` raise ``LinAlgError``."""
UNIT_ROUNDOFF: float = 2.0**-53
"""``u``: IEEE double, round to nearest."""
MARGIN_SAFETY: float = 1.01
"""Factor on the first-order bound of :func:`_containment_factor` (its higher-order terms)."""
SINGULAR_RTOL: float = 64.0 * 2.220446049250313e-16
"""A Cholesky pivot not above this × the largest diagonal element: numerically singular
(:func:`_cholesky3`, the kernel's ``MV_SINGULAR_RTOL``)."""
DIM: int = 3


@dataclass(frozen=True)
class MveeResult:
    """An enclosing ellipsoid ``{θ | (θ − c)ᵀ P⁻¹ (θ − c) <= 1}`` and its certificate.

    Attributes:
        center: ``(3,)`` centre c (rad).
        shape: ``(3, 3)`` shape matrix P (rad²); every input point is inside.
        weights: ``(N,)`` dual weights ``u`` (a warm start for the next call).
        volume_ratio_bound: certified upper bound on ``vol(P) / vol(optimum)`` (it includes
            the containment factor beyond :data:`CONTAINMENT_MARGIN`).
        iterations: iterations used.
        containment_margin: ``f − 1``, the factor on ``m_max`` (:func:`_containment_factor`)
            minus 1: ``CONTAINMENT_MARGIN − 1`` unless the fit is ill conditioned.
    """

    center: FloatArray
    shape: FloatArray
    weights: FloatArray
    volume_ratio_bound: float
    iterations: int
    containment_margin: float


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
    l_s = _cholesky3(s)
    m_max = float(np.max(_mahalanobis2(d, l_s)))
    center_out = origin + c * scale
    c0, c1, c2 = (float(t) for t in c)
    o0, o1, o2 = (float(t) for t in center_out)
    centre_bound = 3.0 * math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) + \
        math.sqrt(o0 * o0 + o1 * o1 + o2 * o2) / scale            # h (_containment_factor)
    factor = _containment_factor(l_s, m_max, 3.0, centre_bound)
    shape = symmetrize(s * (m_max * factor)) * scale**2
    ratio = (m_max * (factor / CONTAINMENT_MARGIN) / DIM) ** (DIM / 2.0)
    return MveeResult(center_out, shape, u, ratio, it, factor - 1.0)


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
    l_m = _cholesky3(mm)
    m_max = float(np.max(_mahalanobis2(x, l_m)))
    factor = _containment_factor(l_m, m_max, 2.0, 0.0)   # k, h: see _containment_factor
    shape = symmetrize(mm * (m_max * factor)) * scale**2
    ratio = (m_max * (factor / CONTAINMENT_MARGIN) / DIM) ** (DIM / 2.0)
    return MveeResult(c.copy(), shape, u, ratio, it, factor - 1.0)


def _fit_compiled(_c: ModuleType, v: FloatArray, center: FloatArray | None,
                  volume_rtol: float, weights: FloatArray | None) -> MveeResult | None:
    """One fit by the compiled kernel (``_mvee_c.fit``): :func:`mvee` when ``center`` is None,
    else :func:`mvee_centered`; ``None`` when the kernel hands the call back to the reference
    (a non-finite input, a matrix that is not numerically positive definite, a containment
    margin above :data:`CONTAINMENT_MARGIN_MAX`: the reference raises or decides).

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
    status, iterations, ratio, margin = _c.fit(
        np.ascontiguousarray(v), None if center is None else np.ascontiguousarray(center), w,
        kappa_target, MAX_ITERATIONS, RESYNC_PERIOD, WARM_START_MIN_CONDITION,
        CERTIFIED_MIN_CONDITION, CERTIFIED_RTOL, CONTAINMENT_MARGIN, CONTAINMENT_MARGIN_MAX, u,
        c_out, shape)
    if status != 0:
        return None
    return MveeResult(c_out, shape, u, float(ratio), int(iterations), float(margin))


def max_mahalanobis2(points: FloatArray, center: FloatArray, shape: FloatArray) -> float:
    """``max_i (v_i − c)ᵀ P⁻¹ (v_i − c)`` over ``points`` ``(N >= 1, 3)``: ``|L⁻¹ (v_i − c)|²``
    with ``P = L Lᵀ`` (:func:`_cholesky3`, :func:`_mahalanobis2`: the operations of the
    kernel's ``max_mahalanobis2``, so the same bits). ``<= 1 + fit.containment_margin`` for
    every fit's own points: the check errs by less than that margin (:func:`_containment_factor`).

    Raises:
        numpy.linalg.LinAlgError: ``P`` not numerically positive definite, or a value not
            finite.
    """
    d = np.asarray(points, dtype=np.float64).reshape(-1, DIM) - \
        np.asarray(center, dtype=np.float64).reshape(DIM)
    return float(np.max(_mahalanobis2(d, _cholesky3(np.asarray(shape, dtype=np.float64)))))


def _cholesky3(a: FloatArray) -> list[list[float]]:
    """``L`` ``(3, 3)`` lower, ``a = L Lᵀ`` (Cholesky–Banachiewicz, the kernel's ``mv_cholesky``
    operation for operation, in Python floats: the same bits).

    Raises:
        numpy.linalg.LinAlgError: a pivot not above :data:`SINGULAR_RTOL` × the largest
            diagonal element (``cond(a) > 7e13``), or not finite.
    """
    aa = [[float(a[i, j]) for j in range(DIM)] for i in range(DIM)]
    diag_max = 0.0
    for j in range(DIM):
        diag_max = aa[j][j] if aa[j][j] > diag_max else diag_max
    low = [[0.0] * DIM for _ in range(DIM)]
    for j in range(DIM):
        d = aa[j][j]
        for k in range(j):
            d -= low[j][k] * low[j][k]
        if not d > SINGULAR_RTOL * diag_max or not math.isfinite(d):
            raise np.linalg.LinAlgError("the ellipsoid's matrix is not numerically positive "
                                        "definite")
        l_jj = math.sqrt(d)
        low[j][j] = l_jj
        for i in range(j + 1, DIM):
            s = aa[i][j]
            for k in range(j):
                s -= low[i][k] * low[j][k]
            low[i][j] = s / l_jj
    return low


def _mahalanobis2(d: FloatArray, low: list[list[float]]) -> FloatArray:
    """``(N,)`` ``m_i = |L⁻¹ d_i|²`` for the rows of ``d`` ``(N, 3)``: forward substitution,
    then the sum of squares (never negative; the kernel's loop, the same bits).

    Raises:
        numpy.linalg.LinAlgError: an ``m_i`` not finite.
    """
    y0 = d[:, 0] / low[0][0]
    m = y0 * y0
    y1 = (d[:, 1] - low[1][0] * y0) / low[1][1]
    m = m + y1 * y1
    y2 = ((d[:, 2] - low[2][0] * y0) - low[2][1] * y1) / low[2][2]
    m = m + y2 * y2
    if not np.all(np.isfinite(m)):
        raise np.linalg.LinAlgError("a Mahalanobis distance is not finite")
    return np.asarray(m, dtype=np.float64)


def _containment_factor(low: list[list[float]], m_max: float, rows_rounding: float,
                        centre_bound: float) -> float:
    """The factor ``f`` on ``m_max`` with which ``P = σ² S m_max f`` holds every input point in
    exact arithmetic (``σ`` the scale, ``S = L Lᵀ`` the computed moment matrix, ``L`` = ``low``
    its computed Cholesky factor, ``m_max = max_i m̂_i`` of :func:`_mahalanobis2`).

    The form's inputs: ``w_i = (v_i − c)/σ`` exactly (``c`` the published centre) vs the
    computed rows ``d̂_i``, from ``x̂ = fl(fl(v − o)/σ)`` (``|x̂| <= 1``), ``d̂ = fl(x̂ − ĉ)``,
    ``c = fl(o + fl(ĉ σ))``; per component
    ``|w_i − d̂_i| <= γ₂ |x̂| + u |d̂|/(1 − u) + u (|c|/σ/(1 − u) + |ĉ|)``,
    ``|x̂| <= |d̂|/(1 − u) + |ĉ|``: ``k = rows_rounding`` units of ``u`` relative to ``|d̂|``
    (``k = 3``; ``k = 2`` for a given centre, where ``d̂ = x̂``) and an absolute part
    ``u h``, ``h = centre_bound = 3 ‖ĉ‖₂ + ‖c‖₂/σ`` (``0`` for a given centre).

    Derivation (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed.;
    ``γ_j = j u / (1 − j u)``; every bound holds for any order of the sums, with or without
    fused multiply-adds):

    * Cholesky (Thm 10.3): ``L Lᵀ = S + ΔA``, ``|ΔA| <= γ₄ |L||Lᵀ|``.
    * published shape (two roundings a component; ``σ̃² = fl(σ²)`` one more, a scalar):
      ``P = σ̃² g (S + E)``, ``|E| <= γ₂ |S| <= γ₂ (1 + γ₄) |L||Lᵀ|``, ``g = fl(m_max f)``.
    * so ``S + E = L (I − G) Lᵀ``, ``G = L⁻¹ (ΔA − E) L⁻ᵀ``,
      ``‖G‖₂ <= (γ₄ + γ₂ (1 + γ₄)) ‖B Bᵀ‖₂ <= 6u κ_B`` (to first order),
      ``B = |L⁻¹||L|``, ``κ_B = ‖B‖_F² >= ‖B‖₂²``,
      hence ``wᵀ (S + E)⁻¹ w <= |L⁻¹ w|² / (1 − 6u κ_B)``.
    * forward substitution (Thm 8.5): ``(L + ΔL) ŷ_i = d̂_i``, ``|ΔL| <= γ₃ |L|``,
      so ``L⁻¹ d̂_i = (I + L⁻¹ ΔL) ŷ_i``, ``|L⁻¹ d̂_i| <= (1 + γ₃ √κ_B) |ŷ_i|``.
    * sum of three squares: ``|ŷ_i|² <= m̂_i / (1 − γ₃) <= m_max / (1 − γ₃)``.
    * the inputs: ``|e| <= ε |d̂|`` gives ``|L⁻¹ e| <= ε ‖B‖₂ |L⁻¹ d̂|`` (``|d̂| <= |L||L⁻¹ d̂|``),
      so ``|L⁻¹ w_i| <= (1 + k u √κ_B) |L⁻¹ d̂_i| + ‖L⁻¹‖₂ u h``, ``‖L⁻¹‖₂² <= τ = ‖L⁻¹‖_F²``.
    * together, with ``a = (3 + k) u √κ_B + u h √(τ / m_max)`` and ``b = 6u κ_B``:
      ``(v_i − c)ᵀ P⁻¹ (v_i − c) <= (1 + a)² / ((1 − b)(1 − γ₃)(1 − u)²) / f``,
      ``<= 1`` when ``f − 1 >= (2a + b + 5u)(1 + 3e-3)`` for ``a, b <= 1e-3``.
    * ``β = 1.01 u (6 κ_B + 2 (3 + k) √κ_B + 2 h √(τ / m_max) + 5)``; the 1.01 also covers
      the rounding of ``κ_B``, ``τ`` (from the computed ``L⁻¹``: relative ``~ 3u √κ_B``) and
      of ``1 + β`` (relative ``u / β <= 1.2e-4``).

    Returns ``f = 1 + max(1e-12, β)``: exactly :data:`CONTAINMENT_MARGIN` while
    ``β <= CONTAINMENT_MARGIN − 1`` (well-conditioned fits keep their bits). The same
    operations in the same order as the kernel's ``mv_containment_factor``.

    Raises:
        numpy.linalg.LinAlgError: ``β > CONTAINMENT_MARGIN_MAX`` (or NaN): a near-singular
            fit whose bound would blow the ellipsoid up; the estimators fall back.
    """
    li = [[0.0] * DIM for _ in range(DIM)]             # L⁻¹, column by column (the kernel's)
    for c in range(DIM):
        li[c][c] = 1.0 / low[c][c]
        for i in range(c + 1, DIM):
            s = 0.0
            for k in range(c, i):
                s += low[i][k] * li[k][c]
            li[i][c] = -s / low[i][i]
    kappa_b = 0.0                                      # ‖ |L⁻¹||L| ‖_F²
    tau = 0.0                                          # ‖L⁻¹‖_F²
    for i in range(DIM):
        for j in range(i + 1):
            b = 0.0
            for k in range(j, i + 1):
                b += abs(li[i][k]) * abs(low[k][j])
            kappa_b += b * b
            tau += li[i][j] * li[i][j]
    a = (6.0 * kappa_b + 2.0 * (3.0 + rows_rounding) * math.sqrt(kappa_b)
         + 2.0 * centre_bound * math.sqrt(tau / m_max) + 5.0)
    beta = MARGIN_SAFETY * UNIT_ROUNDOFF * a
    if not beta <= CONTAINMENT_MARGIN_MAX:
        raise np.linalg.LinAlgError(f"the fit is too ill conditioned to certify containment "
                                    f"(margin bound {beta:.3g} > {CONTAINMENT_MARGIN_MAX})")
    return CONTAINMENT_MARGIN if beta <= CONTAINMENT_MARGIN - 1.0 else 1.0 + beta
