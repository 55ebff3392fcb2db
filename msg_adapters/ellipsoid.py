"""``std_msgs/msg/Float64MultiArray`` <-> a symmetric positive definite (3, 3) matrix, rad².

Two topics of the contract carry one, in the same layout: the matrix row-major in ``data``,
``layout.dim = [rows size 3 stride 9, cols size 3 stride 3]``, ``data_offset = 0``:

* ``/alignment/<name>/ellipsoid``: the shape matrix ``P`` of the guaranteed set
  ``{θ : (θ − θ̂)ᵀ P⁻¹ (θ − θ̂) ≤ 1}`` (:func:`ellipsoid_to_numpy` / :func:`numpy_to_ellipsoid`);
* ``/alignment/attitude_covariance``: the error covariance ``C`` of the fused attitude
  (rotation-vector error in the ``<ref>`` frame; :func:`attitude_covariance_to_numpy` /
  :func:`numpy_to_attitude_covariance`).

Both pairs are :func:`spd_matrix_to_numpy` / :func:`numpy_to_spd_matrix`, with the argument's
name in the writer's errors. Each writer has a serialized twin (:func:`spd_matrix_cdr`,
:func:`ellipsoid_cdr`, :func:`attitude_covariance_cdr`: the CDR bytes for
``Publisher.publish``), running the same checks (:func:`check_spd_matrix`).
"""

from __future__ import annotations

import array
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from msg_adapters._common import FloatArray, as_int, as_str, get_field
from msg_adapters.cdr import U32, U32_U32, CdrWriter
from msg_adapters.errors import AdapterError

#: Largest accepted ``max|P - Pᵀ| / max|P|``.
SYMMETRY_RTOL: float = 1e-9

_DIMS = (('rows', 3, 9), ('cols', 3, 3))


#: :func:`plainly_spd`'s range of the entries' magnitudes (zeros aside): products of up to
#: three stay normal floats (no underflow, no overflow).
_PLAIN_SPD_RANGE = (1e-100, 1e100)
#: :func:`plainly_spd`'s acceptance limits on the leading minors: ``m2 >= 1e-14 M²`` and
#: ``det >= 1e-7 M³`` (``M`` the largest entry), far above their rounding (< 4.5e-16 M² and
#: < 3.4e-15 M³, see there).
_PLAIN_SPD_M2 = 1e-14
_PLAIN_SPD_DET = 1e-7
#: What an accepted matrix is proved to have: ``λ_min(S) >= PLAIN_SPD_LAMBDA_FRACTION tr(S)``
#: (:func:`plainly_spd`).
PLAIN_SPD_LAMBDA_FRACTION = 3.7e-9


def plainly_spd(f: list[float]) -> bool:
    """True only when the symmetric matrix ``S`` of the lower triangle of the row-major ``(3,
    3)`` matrix ``f`` (nine Python floats; ``S`` is what LAPACK's Cholesky and ``eigh`` read:
    numpy's default ``'L'``) is certainly positive definite, with ``λ_min(S) >=
    PLAIN_SPD_LAMBDA_FRACTION tr(S)`` (>= 3.7e-9 ``λ_max``); False = not known (the caller runs
    the rule: numpy's Cholesky). Plain floats, about 1 µs (numpy's Cholesky: about 5).

    Proof. Let ``a, d, g`` be the diagonal, ``b = s21, c = s31, e = s32`` and ``M`` the largest
    ``|s_ij|``. Accepted entries are 0 or of magnitude in [1e-100, 1e100], so every product
    of up to three is 0 exactly or a normal float in [1e-300, 1e300] (and ``1e-7 M³ >=
    1e-307``): each operation is exact or rounded with relative error <= u = 2⁻⁵³ (sums and
    differences never underflow). ``m2 = ad − b²`` is computed with error <= γ₂ (|ad| + b²)
    < 4.5e-16 M²; ``det S = a(dg − e²) − b(bg − ce) + c(be − cd)`` as written, with six
    triple products each carrying at most five roundings: error <= 6 γ₅ M³ < 3.4e-15 M³; the
    limits' own rounding is < 5u relative. So acceptance (``a > 0``, computed ``m2 >= 1e-14 M²``
    and ``det >= 1e-7 M³``) gives the exact ``m2 > 0.9e-14 M² > 0`` and ``det S > 0.9999e-7 M³
    > 0``: ``S`` is positive definite (Sylvester's criterion). Then ``M`` is on the diagonal
    (``|s_ij| <= sqrt(s_ii s_jj)``), ``tr S <= 3M`` and ``λ_min = det S / (λ_mid λ_max) >=
    det S / (tr S)² >= 0.9999e-7 (tr S)³ / (27 (tr S)²) > 3.7e-9 tr S``.

    Consequence used by :func:`_validate_matrix`: numpy's Cholesky of ``S`` (LAPACK ``potrf``,
    lower) succeeds. Demmel's theorem (Higham, *Accuracy and Stability of Numerical
    Algorithms*, 2nd ed., Thm 10.7): Cholesky of a symmetric ``A`` of order n runs to
    completion in floating point when ``λ_min(H) > n γ_{n+1} / (1 − n γ_{n+1})``, ``H =
    D^{-1/2} A D^{-1/2}``, ``D = diag(A)`` (any order of the inner products; a variant that
    multiplies by the pivot's reciprocal adds one rounding, γ_{n+2}): about 1.7e-15 for n = 3.
    Here ``λ_min(H) >= λ_min(S) / max s_ii >= λ_min(S) / tr S > 3.7e-9``, six orders of magnitude
    above it, with every entry and pivot (>= λ_min(S) > 1e-109) far from underflow and
    overflow. A NaN or an infinity fails a comparison here: not accepted.
    """
    a, b, c = f[0], f[3], f[6]
    d, e, g = f[4], f[7], f[8]
    lo, hi = _PLAIN_SPD_RANGE
    for x in (a, b, c, d, e, g):
        if x != 0.0 and not lo <= abs(x) <= hi:
            return False
    if not (a > 0.0 and d > 0.0 and g > 0.0):
        return False
    m = max(a, abs(b), abs(c), d, abs(e), g)
    m2 = a * d - b * b
    det = a * (d * g - e * e) - b * (b * g - c * e) + c * (b * e - c * d)
    return m2 >= _PLAIN_SPD_M2 * (m * m) and det >= _PLAIN_SPD_DET * (m * m * m)


def _validate_matrix(p: np.ndarray, path: str, symmetry_rtol: float) -> None:
    """Raise unless ``p`` ``(3, 3)`` float64 is finite, symmetric to ``symmetry_rtol`` and
    positive definite (Cholesky)."""
    # Finiteness, max|P| and max|P - Pᵀ| on the nine Python floats: the same IEEE operations
    # as numpy's (abs, subtraction, max are exact or correctly rounded either way, and
    # |a - b| = |b - a|), so the same values to the bit, at a fifth of numpy's per-call cost.
    # The diagonal of P - Pᵀ is zero: max|P - Pᵀ| is over the three off-diagonal pairs.
    f = p.ravel().tolist()
    if not all(map(math.isfinite, f)):
        raise AdapterError(path, f'non-finite entry in {p.tolist()}')
    scale = max(map(abs, f))
    asym = max(abs(f[1] - f[3]), abs(f[2] - f[6]), abs(f[5] - f[7]))
    if asym > symmetry_rtol * scale:
        raise AdapterError(
            path, f'not symmetric: max|P - P^T| = {asym:.3g} > {symmetry_rtol:g} * max|P| '
            f'= {symmetry_rtol * scale:.3g}'
        )
    if plainly_spd(f):  # Cholesky certainly succeeds (proof there): no need to run it
        return
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(0.5 * (p + p.T))
        raise AdapterError(
            path, f'not positive definite (Cholesky failed), eigenvalues {eig.tolist()}'
        ) from None


def spd_matrix_to_numpy(msg: Any, symmetry_rtol: float = SYMMETRY_RTOL) -> FloatArray:
    """Read a symmetric positive definite ``(3, 3)`` matrix from a ``Float64MultiArray``.

    Args:
        msg: a ``std_msgs/msg/Float64MultiArray`` (or an object with the same attributes).
        symmetry_rtol: largest accepted ``max|P - Pᵀ| / max|P|``.

    Returns:
        The matrix as a float64 array ``(3, 3)``, the message's values exactly (not
        symmetrised).

    Raises:
        AdapterError: layout other than the contract's, ``len(data) != 9``, non-finite,
            asymmetric or non-positive-definite matrix.
    """
    layout = get_field(msg, 'layout', 'layout')
    dims = list(get_field(layout, 'dim', 'layout.dim'))
    if len(dims) != len(_DIMS):
        raise AdapterError('layout.dim', f'expected 2 dimensions (rows, cols), got {len(dims)}')
    for i, (dim, (label, size, stride)) in enumerate(zip(dims, _DIMS)):
        path = f'layout.dim[{i}]'
        got = (
            as_str(get_field(dim, 'label', f'{path}.label'), f'{path}.label'),
            as_int(get_field(dim, 'size', f'{path}.size'), f'{path}.size', 0, 2**32 - 1),
            as_int(get_field(dim, 'stride', f'{path}.stride'), f'{path}.stride', 0, 2**32 - 1),
        )
        if got != (label, size, stride):
            raise AdapterError(
                path, f'expected label {label!r} size {size} stride {stride}, got label '
                f'{got[0]!r} size {got[1]} stride {got[2]}'
            )
    offset = as_int(get_field(layout, 'data_offset', 'layout.data_offset'),
                    'layout.data_offset', 0, 2**32 - 1)
    if offset != 0:
        raise AdapterError('layout.data_offset', f'expected 0, got {offset}')
    data = get_field(msg, 'data', 'data')
    try:
        values = np.array(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise AdapterError('data', f'expected 9 floats, got {type(data).__name__}') from None
    if values.shape != (9,):
        raise AdapterError('data', f'expected 9 values (3 x 3 row-major), got shape '
                           f'{values.shape}')
    p = values.reshape(3, 3)
    _validate_matrix(p, 'data', symmetry_rtol)
    return p


def check_spd_matrix(m_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL,
                     name: str = 'm_rad2') -> FloatArray:
    """The checks of :func:`numpy_to_spd_matrix` and :func:`spd_matrix_cdr` (same arguments):
    the matrix as float64 ``(3, 3)`` (not copied if it already is one), checked.

    Raises:
        AdapterError: as :func:`numpy_to_spd_matrix`.
    """
    try:
        m = np.asarray(m_rad2, dtype=np.float64)
    except (TypeError, ValueError):
        raise AdapterError(name, f'expected a (3, 3) float matrix, got '
                           f'{type(m_rad2).__name__}') from None
    if m.shape != (3, 3):
        raise AdapterError(name, f'expected shape (3, 3), got {m.shape}')
    _validate_matrix(m, name, symmetry_rtol)
    return m


def numpy_to_spd_matrix(m_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL,
                        name: str = 'm_rad2') -> Float64MultiArray:
    """Build the contract's ``Float64MultiArray`` for a symmetric positive definite matrix
    (:func:`spd_matrix_cdr` gives its serialized bytes).

    Args:
        m_rad2: ``(3, 3)`` symmetric positive definite matrix, rad²; written row-major exactly
            as given.
        symmetry_rtol: largest accepted ``max|M - Mᵀ| / max|M|``.
        name: the argument's name in the errors.

    Raises:
        AdapterError: wrong shape, non-finite, asymmetric or non-positive-definite matrix.
    """
    m = check_spd_matrix(m_rad2, symmetry_rtol, name)
    layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=label, size=size, stride=stride)
             for label, size, stride in _DIMS],
        data_offset=0,
    )
    return Float64MultiArray(layout=layout, data=array.array('d', m.ravel(order='C').tolist()))


def _layout_writer() -> CdrWriter:
    """The CDR of the contract's ``layout`` and the count of ``data`` (9), the same for every
    matrix: written once at import."""
    w = CdrWriter()
    w.pack(U32, 4, len(_DIMS))  # layout.dim
    for label, size, stride in _DIMS:
        w.string(label)
        w.pack(U32_U32, 4, size, stride)
    w.pack(U32, 4, 0)  # layout.data_offset
    w.pack(U32, 4, 9)  # data: count, then the elements 8-aligned
    w.align(8)
    return w


_LAYOUT = _layout_writer()
_LAYOUT_CDR = bytes(_LAYOUT.buf)


def spd_matrix_cdr(m_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL,
                   name: str = 'm_rad2') -> bytes:
    """:func:`numpy_to_spd_matrix`'s message as serialized CDR bytes, for ``Publisher.publish``:
    ``serialize_message`` of that message's bytes, with zeros in the alignment padding
    (:mod:`msg_adapters.cdr`); same arguments, same checks.

    Raises:
        AdapterError: as :func:`numpy_to_spd_matrix`.
    """
    m = check_spd_matrix(m_rad2, symmetry_rtol, name)
    # the layout is constant; the data follow it 8-aligned, row-major (tobytes: C order)
    return _LAYOUT_CDR + m.astype('<f8', copy=False).tobytes()


def ellipsoid_to_numpy(msg: Any, symmetry_rtol: float = SYMMETRY_RTOL) -> FloatArray:
    """Read the ellipsoid matrix ``P`` ``(3, 3)`` (rad²) from ``/alignment/<name>/ellipsoid``.

    As :func:`spd_matrix_to_numpy`.
    """
    return spd_matrix_to_numpy(msg, symmetry_rtol)


def numpy_to_ellipsoid(p_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL
                       ) -> Float64MultiArray:
    """Build ``/alignment/<name>/ellipsoid`` for the shape matrix ``P`` ``(3, 3)``, rad².

    As :func:`numpy_to_spd_matrix` (errors name ``p_rad2``).
    """
    return numpy_to_spd_matrix(p_rad2, symmetry_rtol, 'p_rad2')


def attitude_covariance_to_numpy(msg: Any, symmetry_rtol: float = SYMMETRY_RTOL) -> FloatArray:
    """Read the fused attitude's covariance ``C`` ``(3, 3)`` (rad²) from
    ``/alignment/attitude_covariance``.

    As :func:`spd_matrix_to_numpy`.
    """
    return spd_matrix_to_numpy(msg, symmetry_rtol)


def numpy_to_attitude_covariance(c_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL
                                 ) -> Float64MultiArray:
    """Build ``/alignment/attitude_covariance`` for the covariance ``C`` ``(3, 3)``, rad²
    (rotation-vector error of the fused attitude, ``<ref>`` frame).

    As :func:`numpy_to_spd_matrix` (errors name ``c_rad2``).
    """
    return numpy_to_spd_matrix(c_rad2, symmetry_rtol, 'c_rad2')


def ellipsoid_cdr(p_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL) -> bytes:
    """:func:`numpy_to_ellipsoid`'s message as serialized CDR bytes (as :func:`spd_matrix_cdr`,
    errors name ``p_rad2``)."""
    return spd_matrix_cdr(p_rad2, symmetry_rtol, 'p_rad2')


def attitude_covariance_cdr(c_rad2: ArrayLike, symmetry_rtol: float = SYMMETRY_RTOL) -> bytes:
    """:func:`numpy_to_attitude_covariance`'s message as serialized CDR bytes (as
    :func:`spd_matrix_cdr`, errors name ``c_rad2``)."""
    return spd_matrix_cdr(c_rad2, symmetry_rtol, 'c_rad2')
