"""Quaternion and rotation conventions: the one module that owns them.

Conventions (stated once, used everywhere; see ``docs/conventions.md``):

* Quaternions are stored in ROS order ``(x, y, z, w)``: vector part first, scalar last,
  the same as ``geometry_msgs/msg/Quaternion`` and ``scipy.spatial.transform.Rotation``
  (``scalar_first=False``).
* Products are Hamilton products: ``i*j = k``; ``quat_multiply(p, q)`` is ``p ∘ q``.
* ``R(q)`` is the *active* rotation matrix of ``q``: ``R(q) v = q ∘ v ∘ q̄``.
  "Orientation of frame B in frame A" is the ``q`` with ``v_A = R(q) v_B``
  (components in B mapped to components in A; ROS / tf2 meaning).
  Composition: if ``q_AB`` is B in A and ``q_BC`` is C in B, then ``q_AC = q_AB ∘ q_BC``.
* A rotation vector ``θ`` (rad) is the axis times the angle, ``R = exp([θ]×)``.
* The double cover ``q ~ -q`` is resolved by :func:`quat_canonical` (``w >= 0``) wherever a
  quaternion leaves the library.

Only numpy is used; scipy's ``Rotation`` serves as an independent reference in the tests.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from .types import FloatArray

ARCSEC_PER_RAD: float = 180.0 * 3600.0 / np.pi
"""Arcseconds in one radian (≈ 206264.806)."""
ARCMIN_PER_RAD: float = 180.0 * 60.0 / np.pi
"""Arcminutes in one radian."""

#: Quaternions whose norm differs from 1 by more than this are refused by the validators.
UNIT_QUAT_TOLERANCE: float = 1e-6


def _as_array(x: ArrayLike, last: int, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"Expected `{name}` to have shape (..., {last}), got {a.shape}.")
    return a


def arcsec_to_rad(x_arcsec: ArrayLike) -> FloatArray:
    """Arcseconds to radians."""
    return np.asarray(x_arcsec, dtype=np.float64) / ARCSEC_PER_RAD


def rad_to_arcsec(x_rad: ArrayLike) -> FloatArray:
    """Radians to arcseconds."""
    return np.asarray(x_rad, dtype=np.float64) * ARCSEC_PER_RAD


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix ``[v]×`` with ``[v]× y = v × y``.

    Shape ``(..., 3)`` -> ``(..., 3, 3)``. This is the true operator the paper calls
    ``F(x)``; its printed first row ``(0, x3, x2)`` has a sign typo, the right one is
    ``(0, -x3, x2)``.
    """
    a = _as_array(v, 3, "v")
    if a.shape == (3,):
        x, y, z = a.tolist()
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    out = np.zeros(a.shape + (3,), dtype=a.dtype)   # filled entry by entry: nested np.stack
    out[..., 0, 1], out[..., 0, 2] = -z, y          # costs 4x as much for (m, 3)
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def quat_identity() -> FloatArray:
    """The identity quaternion ``(0, 0, 0, 1)``."""
    return np.array([0.0, 0.0, 0.0, 1.0])


def quat_norm(q: ArrayLike) -> FloatArray:
    """Euclidean norm of ``q``, shape ``(..., 4)`` -> ``(...)``."""
    norm: FloatArray = np.linalg.norm(_as_array(q, 4, "q"), axis=-1)
    return norm


def quat_normalize(q: ArrayLike) -> FloatArray:
    """``q / |q|``; raises ``ValueError`` for a zero or non-finite quaternion."""
    a = _as_array(q, 4, "q")
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if not np.all(np.isfinite(a)) or np.any(n < 1e-12):
        raise ValueError("Expected a finite quaternion of non-zero norm.")
    unit: FloatArray = a / n
    return unit


def quat_canonical(q: ArrayLike) -> FloatArray:
    """The member of ``{q, -q}`` with ``w >= 0`` (for ``w == 0``, first non-zero of
    x, y, z > 0)."""
    a = np.array(_as_array(q, 4, "q"), dtype=np.float64)
    if a.shape == (4,):  # one quaternion: plain floats (the fancy-indexed loop below dominates)
        return -a if _flips_sign(*a.tolist()) else a
    flat = a.reshape(-1, 4)
    for row in flat:
        key = row[[3, 0, 1, 2]]
        nz = np.flatnonzero(key)
        if nz.size and key[nz[0]] < 0:
            row *= -1.0
    return flat.reshape(a.shape)


def _flips_sign(x: float, y: float, z: float, w: float) -> bool:
    """Whether :func:`quat_canonical` negates ``(x, y, z, w)``: the first non-zero of
    w, x, y, z is negative."""
    for c in (w, x, y, z):
        if c != 0.0:
            return c < 0.0
    return False


def _multiply_floats(p: Sequence[float], q: Sequence[float]
                     ) -> tuple[float, float, float, float]:
    """Hamilton product ``p ∘ q`` of two plain-float quaternions (x, y, z, w)."""
    x1, y1, z1, w1 = p
    x2, y2, z2, w2 = q
    return (w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 + y1 * w2 + z1 * x2 - x1 * z2,
            w1 * z2 + z1 * w2 + x1 * y2 - y1 * x2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2)


def _rotvec_floats(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """:func:`rotvec_to_quat` of one plain-float rotation vector."""
    a = math.sqrt(x * x + y * y + z * z)
    k = 0.5 - a * a / 48.0 if a < 1e-6 else math.sin(0.5 * a) / a
    return (k * x, k * y, k * z, math.cos(0.5 * a))


def rotvec_compose_canonical(theta_rad: ArrayLike, q_xyzw: ArrayLike
                             ) -> tuple[FloatArray, FloatArray]:
    """``(q_e, q_e ∘ q)`` with ``q_e = quat_canonical(rotvec_to_quat(θ))`` and the product made
    canonical too, for one ``θ`` ``(3,)`` (rad) and one ``q`` ``(4,)``: the values of those
    functions, bit for bit, in plain floats (the engine's relative attitude, per update).
    """
    t = _as_array(theta_rad, 3, "theta_rad")
    b = _as_array(q_xyzw, 4, "q_xyzw")
    if t.shape != (3,) or b.shape != (4,):
        raise ValueError(f"Expected theta_rad (3,) and q_xyzw (4,), got {t.shape}, {b.shape}.")
    e, r = rotvec_compose_canonical_floats(t.tolist(), b.tolist())
    return np.array(e), np.array(r)


def rotvec_compose_canonical_floats(theta_rad: Sequence[float], q_xyzw: Sequence[float]
                                    ) -> tuple[tuple[float, float, float, float],
                                               tuple[float, float, float, float]]:
    """:func:`rotvec_compose_canonical` of the plain floats of one ``θ`` (3 values, rad) and one
    ``q`` (4 values, x y z w), as tuples: the same operations (it is that function's body),
    for a caller that holds the floats already (the engine, once per update)."""
    e = _rotvec_floats(*theta_rad)
    if _flips_sign(*e):
        e = (-e[0], -e[1], -e[2], -e[3])
    r = _multiply_floats(e, q_xyzw)
    if _flips_sign(*r):
        r = (-r[0], -r[1], -r[2], -r[3])
    return e, r


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate ``q̄ = (-x, -y, -z, w)``: the inverse of a unit quaternion."""
    a = _as_array(q, 4, "q")
    return np.concatenate([-a[..., :3], a[..., 3:]], axis=-1)


def quat_multiply(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Hamilton product ``p ∘ q`` (x, y, z, w order), shapes broadcast over ``(..., 4)``."""
    a = _as_array(p, 4, "p")
    b = _as_array(q, 4, "q")
    if a.shape == (4,) and b.shape == (4,):  # one product: plain floats
        return np.array(_multiply_floats(a.tolist(), b.tolist()))
    x1, y1, z1, w1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    x2, y2, z2, w2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    # written out (p_w q_v + q_w p_v + p_v × q_v, p_w q_w − p_v·q_v): np.cross dominates otherwise
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 + y1 * w2 + z1 * x2 - x1 * z2,
                     w1 * z2 + z1 * w2 + x1 * y2 - y1 * x2,
                     w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], axis=-1)


def quat_to_matrix(q: ArrayLike) -> FloatArray:
    """Active rotation matrix ``R(q)`` of a unit quaternion, ``(..., 4)`` -> ``(..., 3, 3)``.

    ``R(q) v`` equals the vector part of ``q ∘ (v, 0) ∘ q̄``.
    """
    a = _as_array(q, 4, "q")
    if a.shape == (4,):  # one quaternion: plain floats (np.stack dominates otherwise)
        x, y, z, w = a.tolist()
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    x, y, z, w = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(m: ArrayLike) -> FloatArray:
    """Unit quaternion (canonical, ``w >= 0``) of a rotation matrix ``(3, 3)`` (Shepperd)."""
    r = np.asarray(m, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"Expected `m` to have shape (3, 3), got {r.shape}.")
    tr = np.trace(r)
    cands = np.array([r[0, 0], r[1, 1], r[2, 2], tr])
    i = int(np.argmax(cands))
    if i == 3:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = np.array([(r[2, 1] - r[1, 2]), (r[0, 2] - r[2, 0]), (r[1, 0] - r[0, 1]),
                      0.0]) / (4 * w)
        q[3] = w
    else:
        j, k = (i + 1) % 3, (i + 2) % 3
        qi = 0.5 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[i] = qi
        q[j] = (r[j, i] + r[i, j]) / (4 * qi)
        q[k] = (r[k, i] + r[i, k]) / (4 * qi)
        q[3] = (r[k, j] - r[j, k]) / (4 * qi)
    return quat_canonical(q / np.linalg.norm(q))


def quat_rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """``R(q) v`` for unit ``q`` ``(4,)`` and vectors ``v`` ``(..., 3)``."""
    return np.asarray(v, dtype=np.float64) @ quat_to_matrix(q).T


def rotvec_to_quat(theta_rad: ArrayLike) -> FloatArray:
    """Quaternion of rotation vector ``θ`` (rad): ``(sin(|θ|/2) θ/|θ|, cos(|θ|/2))``.

    Shape ``(..., 3)`` -> ``(..., 4)``; exact near zero (series for ``sin(x/2)/x``).
    """
    t = _as_array(theta_rad, 3, "theta_rad")
    if t.shape == (3,):
        return np.array(_rotvec_floats(*t.tolist()))
    angle = np.linalg.norm(t, axis=-1, keepdims=True)
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    factor = np.where(small, 0.5 - angle**2 / 48.0, np.sin(0.5 * safe) / safe)
    return np.concatenate([factor * t, np.cos(0.5 * angle)], axis=-1)


def quat_to_rotvec(q: ArrayLike) -> FloatArray:
    """Rotation vector (rad) of unit ``q``, angle in ``[0, π]`` (uses the ``w >= 0`` member)."""
    a = _as_array(q, 4, "q")
    a = np.where(a[..., 3:] < 0, -a, a)
    v, w = a[..., :3], a[..., 3:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    safe_s = np.where(small, 1.0, s)
    # near zero, angle/s -> 2/w (w ~ 1 there, since w >= 0 and |q| = 1)
    k = np.where(small, 2.0 / np.maximum(w, 1e-300), angle / safe_s)
    return k * v


def rotvec_to_matrix(theta_rad: ArrayLike) -> FloatArray:
    """``exp([θ]×)``, shape ``(..., 3)`` -> ``(..., 3, 3)``."""
    return quat_to_matrix(rotvec_to_quat(theta_rad))


def left_jacobian(theta_rad: ArrayLike) -> FloatArray:
    """Left Jacobian ``J_l(θ)`` of SO(3), shape ``(3,)`` -> ``(3, 3)``.

    ``exp([θ + dθ]×) ≈ exp([J_l(θ) dθ]×) exp([θ]×)`` to first order in ``dθ``:
    ``J_l = I + (1 - cos a)/a² [θ]× + (a - sin a)/a³ [θ]×²``, ``a = |θ|``.
    (The right Jacobian is ``J_r(θ) = J_l(-θ)``.)
    """
    t = _as_array(theta_rad, 3, "theta_rad")
    a = float(np.linalg.norm(t))
    k = skew(t)
    if a < 1e-5:
        c1 = 0.5 - a * a / 24.0
        c2 = 1.0 / 6.0 - a * a / 120.0
    else:
        c1 = (1.0 - np.cos(a)) / (a * a)
        c2 = (a - np.sin(a)) / (a**3)
    return np.eye(3) + c1 * k + c2 * (k @ k)


def angle_between_quats_rad(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Angle (rad) of the rotation ``p̄ ∘ q``, in ``[0, π]``."""
    d = quat_multiply(quat_conjugate(p), q)
    angle: FloatArray = np.linalg.norm(quat_to_rotvec(d), axis=-1)
    return angle


def unit_vectors_from_polar(azimuth_rad: ArrayLike, off_axis_rad: ArrayLike) -> FloatArray:
    """Unit vectors ``(cos α sin β, sin α sin β, cos β)`` of the paper's tracker model.

    ``α`` is the azimuth about +z, ``β`` the angle from the boresight +z; shapes broadcast,
    result ``(..., 3)``.
    """
    a = np.asarray(azimuth_rad, dtype=np.float64)
    b = np.asarray(off_axis_rad, dtype=np.float64)
    return np.stack([np.cos(a) * np.sin(b), np.sin(a) * np.sin(b), np.cos(b)], axis=-1)


#: The tolerances for which :func:`validate_unit_quat` first screens ``q`` in plain floats
#: (one check per attitude message: the screen is a third of the numpy test's cost).
#: Proof that a quaternion it accepts passes the test below: the screen's
#: ``s = fl(x² + y² + z² + w²)`` (this order) and the test's ``e`` (``r.dot(r)``, BLAS's order,
#: possibly fused) are each within ``γ₄ S`` of the exact ``S`` (four non-negative products,
#: any order; ``γ₄ < 4.5e-16``), so ``|e − s| < 9e-16 S``; accepted, ``|s − 1| <= tol <= 0.5``,
#: so ``S < 1.6`` and ``|e − 1| < tol + 1.5e-15``, ``e > 0.49``. Then ``|√e − 1| = |e − 1| /
#: (1 + √e) < (tol + 1.5e-15) / 1.7``, and the test's ``n = fl(√e)`` adds at most
#: ``2.3e-16``: ``|n − 1| < 0.59 tol + 1.2e-15 <= tol`` for ``tol >= 3e-15`` (``n − 1`` is
#: exact, Sterbenz). An accepted ``s`` is finite, so every component is (a NaN or an
#: infinity makes ``s`` NaN or infinite, and the comparison false: the test decides).
_QUAT_SCREEN_TOL: tuple[float, float] = (1e-14, 0.5)


def validate_unit_quat(q: ArrayLike, name: str = "quaternion",
                       tol: float = UNIT_QUAT_TOLERANCE) -> FloatArray:
    """Return ``q`` as a float array ``(4,)`` or raise ``ValueError`` saying what is wrong."""
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,):
        raise ValueError(f"Expected `{name}` to have shape (4,), got {a.shape}.")
    x, y, z, w = a.tolist()
    if _QUAT_SCREEN_TOL[0] <= tol <= _QUAT_SCREEN_TOL[1] and \
            abs(x * x + y * y + z * z + w * w - 1.0) <= tol:
        return a            # certainly passes the checks below (see _QUAT_SCREEN_TOL)
    if not all(map(math.isfinite, (x, y, z, w))):
        raise ValueError(f"`{name}` has a non-finite component: {a.tolist()}.")
    # np.linalg.norm of a 1-D array, without its per-call overhead (one check per message): the
    # square root of the same dot product of the same contiguous vector, correctly rounded both
    # ways, so the same quaternions pass
    r = a.ravel(order="K")
    n = math.sqrt(float(r.dot(r)))
    if abs(n - 1.0) > tol:
        raise ValueError(f"`{name}` is not unit: norm {n:.9g} (tolerance {tol:g}).")
    return a
