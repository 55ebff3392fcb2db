"""Ellipsoidal sets ``E(c, P) = {θ | (θ − c)ᵀ P⁻¹ (θ − c) <= 1}`` (P symmetric positive
definite)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import math

import numpy as np

from .types import FloatArray

SYMMETRY_RTOL: float = 1e-9
"""Relative asymmetry ``|P − Pᵀ| / |P|`` accepted by :func:`validate_shape_matrix`."""
#: :func:`_cholesky_certain`: the pivot margin δ (relative to the diagonal entry), and the
#: range of ``max |P_ij|`` it takes (no overflow or subnormal in its products).
_PIVOT_MARGIN: float = 1e-3
_SCALE_RANGE: tuple[float, float] = (1e-150, 1e150)
#: :func:`validate_shape_matrix`'s plain-float acceptance test has a compiled twin
#: (``_exposure_c``'s ``exp_state_certified``: the same float operations in the same order, so
#: the same verdict; it only ever lets the engine skip a check that would pass). Its constants,
#: in its order: SYMMETRY_RTOL, the pivot margin, the scale range.
CERTIFICATE_CONSTANTS: tuple[float, float, float, float] = (
    SYMMETRY_RTOL, _PIVOT_MARGIN, _SCALE_RANGE[0], _SCALE_RANGE[1])
#: Entries below this can be doubled without overflow (``P + Pᵀ`` stays finite).
_NO_OVERFLOW: float = 1e300


def symmetrize(p: FloatArray) -> FloatArray:
    """``(P + Pᵀ) / 2``."""
    return 0.5 * (p + p.T)


def is_spd(p: FloatArray) -> bool:
    """True when ``P`` is finite, symmetric (to :data:`SYMMETRY_RTOL`) and Cholesky succeeds."""
    try:
        validate_shape_matrix(p)
    except ValueError:
        return False
    return True


def validate_shape_matrix(p: FloatArray, name: str = "P") -> FloatArray:
    """Return ``P`` as ``(3, 3)`` float or raise ``ValueError`` saying what is wrong."""
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (3, 3):
        raise ValueError(f"Expected `{name}` to have shape (3, 3), got {a.shape}.")
    # the entry checks on the nine plain floats (the engine runs this once per exposure: numpy's
    # per-call overhead on a 3 x 3 array is most of the cost); the same tests, the same values
    v = a.ravel().tolist()
    if not all(map(math.isfinite, v)):
        raise ValueError(f"`{name}` has non-finite entries.")
    scale = max(map(abs, v))
    # max |P − Pᵀ|: zero on the diagonal, the same for (i, j) and (j, i)
    asymmetry = max(abs(v[1] - v[3]), abs(v[2] - v[6]), abs(v[5] - v[7]))
    if scale == 0.0 or asymmetry > SYMMETRY_RTOL * scale:
        raise ValueError(f"`{name}` is not symmetric (or is zero).")
    if _SCALE_RANGE[0] < scale < _SCALE_RANGE[1] and _cholesky_certain(v):
        return a
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        raise ValueError(f"`{name}` is not positive definite (Cholesky failed).") from None
    return a


def _cholesky_certain(v: list[float]) -> bool:
    """True only when ``np.linalg.cholesky`` certainly succeeds on the row-major ``(3, 3)`` ``v``
    (finite, entries of magnitude within :data:`_SCALE_RANGE`); False = not known, ask it.

    The same factorisation of the lower triangle (LAPACK's), in plain floats: when every
    pivot ``d_j`` exceeds :data:`_PIVOT_MARGIN` ``· a_jj``, the diagonally scaled matrix
    ``H = D^-1/2 A D^-1/2`` has pivots 1, ``> δ``, ``> δ`` (to ~1e-12 whatever the rounding
    here), so ``det H > δ²`` and, with ``λ_max(H) <= tr H = 3``, ``λ_min(H) > δ²/9 ≈ 1e-7``:
    far above the ``~3 γ_4 ≈ 3e-15`` below which a floating-point Cholesky may break down
    (Demmel 1989; Higham, *Accuracy and Stability*, Thm 10.7), so LAPACK's own rounding
    cannot make it fail. Anything closer to singular is left to LAPACK itself: the verdict is
    always LAPACK's, at a quarter of the cost for the usual well-conditioned P.
    """
    a00, a10, a11, a20, a21, a22 = v[0], v[3], v[4], v[6], v[7], v[8]
    if not a00 > 0.0:
        return False
    l00 = math.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    d1 = a11 - l10 * l10
    if not d1 > _PIVOT_MARGIN * a11:
        return False
    l21 = (a21 - l20 * l10) / math.sqrt(d1)
    d2 = a22 - l20 * l20 - l21 * l21
    return d2 > _PIVOT_MARGIN * a22


@dataclass(frozen=True)
class Ellipsoid:
    """The set ``{θ | (θ − center)ᵀ shape⁻¹ (θ − center) <= 1}``.

    Attributes:
        center: ``(3,)`` centre (rad).
        shape: ``(3, 3)`` symmetric positive definite shape matrix ``P`` (rad²); its
            eigenvalues are the squared semi-axes.
    """

    center: FloatArray
    shape: FloatArray

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"Expected a finite `center` of shape (3,), got {c.shape}.")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "shape", validate_shape_matrix(self.shape, "shape"))

    def mahalanobis(self, x: FloatArray) -> float:
        """``sqrt((x − c)ᵀ P⁻¹ (x − c))``: ``<= 1`` inside the set."""
        d = np.asarray(x, dtype=np.float64) - self.center
        return float(np.sqrt(d @ np.linalg.solve(self.shape, d)))

    def contains(self, x: FloatArray, tol: float = 1e-9) -> bool:
        """Whether ``x`` lies in the set (with a relative tolerance ``tol``)."""
        return self.mahalanobis(x) <= 1.0 + tol

    def semi_axes(self) -> FloatArray:
        """``(3,)`` semi-axis lengths (rad), ascending."""
        axes: FloatArray = np.sqrt(np.clip(np.linalg.eigvalsh(self.shape), 0.0, None))
        return axes


def semi_axes_rad(p: FloatArray) -> FloatArray:
    """``(3,)`` ascending semi-axes (rad) of shape matrix ``P``."""
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (3, 3):
        lam = np.linalg.eigvalsh(symmetrize(a))
        axes: FloatArray = np.sqrt(np.clip(lam, 0.0, None))
        return axes
    # the same values as the general form above with fewer numpy calls
    return np.array([_semi_axis(x) for x in np.linalg.eigvalsh(_symmetric(a)).tolist()])


def semi_axes_rad_many(ps: Sequence[FloatArray]) -> FloatArray:
    """``(N, 3)`` :func:`semi_axes_rad` of each ``(3, 3)`` P of ``ps``, bit for bit, in one
    stacked eigenvalue call (LAPACK runs on each matrix alone, as for one)."""
    if not ps:
        return np.zeros((0, 3))
    lam = np.linalg.eigvalsh(np.stack([_symmetric(np.asarray(p, dtype=np.float64))
                                       for p in ps]))
    axes: FloatArray = np.sqrt(np.clip(lam, 0.0, None))
    return axes


def _symmetric(a: FloatArray) -> FloatArray:
    """``symmetrize(a)`` of a ``(3, 3)`` array, bit for bit: ``a`` itself when it is exactly
    symmetric with no zero off-diagonal pair (a zero pair could be +0/−0) and nothing near
    overflow (then (P + Pᵀ)/2 = P); eigvalsh reads the lower triangle only."""
    v = a.ravel().tolist()
    if (v[1] == v[3] and v[2] == v[6] and v[5] == v[7]
            and v[1] != 0.0 and v[2] != 0.0 and v[5] != 0.0
            and max(map(abs, v)) < _NO_OVERFLOW):
        return a
    return symmetrize(a)


def _semi_axis(lam: float) -> float:
    """``sqrt(clip(λ, 0, None))`` of one float: NaN stays NaN, −0 and negatives become +0."""
    return math.sqrt(lam) if lam > 0.0 else (lam if lam != lam else 0.0)


def mahalanobis(p: FloatArray, center: FloatArray, x: FloatArray) -> float:
    """``sqrt((x − c)ᵀ P⁻¹ (x − c))``."""
    d = np.asarray(x, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    q = float(d @ np.linalg.solve(p, d))
    return math.sqrt(max(q, 0.0))


def minkowski_sum_ball(p: FloatArray, radius_rad: float) -> FloatArray:
    """Shape of the minimal-trace ellipsoid of the family containing ``E(c, P) ⊕ ball(r)``.

    For ``Q = r² I`` every member ``P'(k) = (1 + k) P + (1 + 1/k) Q``, ``k > 0``, contains the
    Minkowski sum ``E(c, P) ⊕ E(0, Q)`` (Kurzhanski & Vályi); its trace
    ``(1 + k) tr P + (1 + 1/k) tr Q`` is smallest at ``k = sqrt(tr Q / tr P)``, where it equals
    ``(sqrt(tr P) + sqrt(tr Q))²``. This is the outer bound of the optional process model
    ``θ_{k+1} = θ_k + w, |w| <= r``.

    The ``1/k`` factor is written ``(1 + 1/k) r² = r² + r sqrt(tr P / 3)`` so that no division
    by ``k`` can overflow when ``r`` is tiny against ``P``; ``r <= 0`` returns ``P`` unchanged.

    Args:
        p: ``(3, 3)`` SPD shape matrix (rad²).
        radius_rad: radius ``r`` of the ball (rad).
    Returns:
        ``(3, 3)`` shape matrix ``P'`` (rad²).
    """
    if not radius_rad > 0.0:
        return p
    tr_p = float(np.trace(p))
    if not tr_p > 0.0:
        raise ValueError(f"Expected an SPD `p` (trace > 0), got trace {tr_p!r}.")
    r2 = radius_rad * radius_rad
    k = radius_rad * float(np.sqrt(3.0 / tr_p))              # k = sqrt(tr Q / tr P)
    q_weight = r2 + radius_rad * float(np.sqrt(tr_p / 3.0))   # (1 + 1/k) r²
    return symmetrize((1.0 + k) * p + q_weight * np.eye(3))
