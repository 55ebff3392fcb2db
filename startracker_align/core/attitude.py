"""Fused attitude: the orientation of ``<ref>`` in ``icrf`` from the stars of every tracker.

What the alignment is for (issue 12): one tracker's attitude is weak about the axes its narrow
field cannot span; the stars of several trackers together are not, provided their mutual
alignment is known. This module computes, per matched exposure, the attitude ``A`` of the
reference tracker (``v_icrf = A v_ref``, the contract's "orientation of ``<ref>`` in ``icrf``")
from the identified stars of all trackers, and its 3×3 error covariance with the alignment
uncertainty included. Frames and signs follow ``docs/conventions.md``.

Notation. Tracker ``t`` has stars ``i`` with measured unit vectors ``b̃_i`` (frame ``t``) and
catalogue vectors ``r_i`` (``icrf``); ``R_t = R(q̂_rel,t)`` the current estimate of its
orientation in ``<ref>`` (``R_ref = I``), so ``b_i = R_t b̃_i`` is the star in ``<ref>`` axes.

Point estimate.

* Weights: ``w_i = 2 / tr Σ_i``, the inverse of the mean tangent variance of star ``i`` (``Σ_i``
  from :func:`~startracker_align.core.measurement.tangent_covariances` with the tracker's σ and
  noise model): ``1/σ²`` for ``isotropic``, ``2 / (σ² (1 + sin²β))`` for ``polar_angles``.
  Scalar weights keep the problem a Wahba problem; the anisotropy of ``Σ_i`` is not lost, it
  enters the covariance exactly (sandwich form below).
* Wahba (SVD): ``A₀ = argmin Σ w_i |r_i − A b_i|²``, ``B = Σ w_i r_i b_iᵀ = U S Vᵀ``,
  ``A₀ = U diag(1, 1, det U det V) Vᵀ``. With the alignment taken as exact (every alignment
  covariance zero) — in particular with a single tracker — this *is* the result, bit for bit.
* Alignment-aware refinement (``weight_alignment=True``, the default, whenever some alignment
  covariance is non-zero). The misalignment error ``δθ_t`` (rotation vector of
  ``R̂_t R_tᵀ``, ``<ref>`` frame, covariance ``C_t``) rotates all stars of tracker ``t``
  coherently: ``b_i ≈ b⁰_i − [b_i]× δθ_t + R_t δb̃_i``. With ``A = A₀ Exp(φ)`` and the residual
  ``d_i = b_i − A₀ᵀ r_i`` the linear model is ``d_i = [b_i]× (φ − δθ_t) + n_i``. Minimising
  ``Σ_i w_i |d_i − [b_i]× (φ − δθ_t)|² + Σ_t δθ_tᵀ C_t⁻¹ δθ_t`` over ``δθ_t`` (a nuisance) and
  ``φ`` gives, per tracker,

      M_t = Σ_{i∈t} w_i (I − b_i b_iᵀ)             (its star information, = Σ w [b]×ᵀ[b]×)
      g_t = Σ_{i∈t} w_i [b_i]×ᵀ d_i
      K_t = (I + M_t C_t)⁻¹                         (its discount for the alignment error)
      Λ_t = K_t M_t = M_t (I + C_t M_t)⁻¹           (= (M_t⁻¹ + C_t)⁻¹ when M_t is regular)
      φ̂ = Λ⁻¹ Σ_t K_t g_t,   Λ = Σ_t Λ_t

  (the forms with ``K_t`` need neither ``C_t⁻¹`` nor ``M_t⁻¹``: exact for ``C_t = 0`` and for a
  tracker with one star). ``A ← A Exp(φ̂)`` is iterated (Gauss–Newton, from a Wahba start whose
  weights are ``w_i / (1 + w_i tr C_t)``) until ``|φ̂| < 1e-13 rad``. A tracker whose alignment
  is still poorly known thus contributes only where its stars add information the others lack
  (e.g. about the reference boresight), and early in a run the fused attitude is the reference's
  own. ``weight_alignment=False`` keeps the plain Wahba point (alignment in the covariance only).

Covariance (``covariance_rad2``): of the error ``e`` with ``Â = A_true Exp(e)`` — a rotation
vector in the ``<ref>`` frame, rad², the contract's ``/alignment/attitude_covariance``. The
estimator is linear in the errors, ``e = Λ⁻¹ Σ_t K_t (Σ_{i∈t} w_i [b_i]×ᵀ R_t δb̃_i − M_t δθ_t)``,
so to first order

    C_e = Λ⁻¹ [Σ_t K_t (S_t + M_t C_t M_t) K_tᵀ] Λ⁻¹
    S_t = Σ_{i∈t} w_i² [b_i]×ᵀ R_t Σ_i R_tᵀ [b_i]×

(for the plain Wahba point ``K_t = I``, ``Λ = Σ_t M_t``). ``S_t`` is the star noise with its
true (e.g. polar-angle) shape; ``M_t C_t M_t`` the alignment error, which is *correlated* over
all stars of tracker ``t`` (it is not added per star). Included: the Gaussian star noise of
this exposure and the alignment covariances. Neglected, and why: (1) correlation between the
alignment errors of different trackers (they share the reference's stars of past exposures) and
between ``δθ_t`` and this exposure's star noise (this exposure is one of the ``k`` the estimate
used: O(1/k)); (2) constant biases (star-angle biases, an alignment bias) — a covariance cannot
hold them; (3) second-order terms (|e|², ~1e-10 rad at arcsec errors). ``covariance_stars_rad2``
and ``covariance_alignment_rad2`` are the two parts.

Outliers. Stars flagged ``False`` in a tracker's ``keep`` mask are left out. :func:`fuse_exposure`
(the engine's entry point) also screens stars itself: the worst star whose residual angle
exceeds ``bound_t + OUTLIER_GATE_SIGMA · sqrt(λmax(C_t) + λmax(C_e))`` is dropped and the
solution repeated, until none does (a misidentified star is degrees off).

Implementations: :func:`fuse_attitude` / :func:`fuse_exposure_reference` are the readable
form; :func:`fuse_exposure` runs either the numpy fast path (:class:`_PreparedTrackers`) or the
compiled kernel ``core/csrc/_attitude_c.c`` (``core.kernels``), which starts Gauss–Newton from
Davenport's q-method instead of the SVD (same optimum; why, in the C file's header). The
engine calls :meth:`ExposureFusion.fuse_arrays`: the same kernel computation, bit for bit, in
one call on the exposures and estimates as it holds them (``fuse_matched``).

From an estimator to ``C_t`` (:func:`estimate_covariance_rad2`): the hybrid estimator publishes
the GLS centre, so its GLS covariance is used; every other estimator's ``shape_rad2`` is read as
a 3-σ region, ``C = P / χ²₃(0.9973)`` (exact for ``gls``, ``rls``, ``naive``, ``wahba``, whose
``P`` is that scaled covariance; for the set estimators it treats the guaranteed ellipsoid as a
3-σ region: conservative when the set is tight, it is an outer bound). ``C_t`` of the left error
of ``q_rel`` is ``J_l(θ̂) C J_l(θ̂)ᵀ`` (``Exp(θ̂ + δ) ≈ Exp(J_l δ) Exp(θ̂)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import itertools
from typing import Any, Mapping, Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from . import kernels
from .measurement import NOISE_MODELS, tangent_covariances
from .rotations import (left_jacobian, matrix_to_quat, quat_conjugate,
                        quat_multiply, quat_to_matrix, quat_to_rotvec, rotvec_to_matrix, skew,
                        validate_unit_quat)
from .types import UNIT_VECTOR_TOLERANCE, FloatArray, TrackerExposure, record_maker

MIN_SPREAD: float = 1e-12
"""Smallest eigenvalue of ``Σ_i (I − b_i b_iᵀ)`` (the used stars, unweighted) below which the
stars count as parallel (two stars ~1.4e-6 rad apart): the attitude is then not determined."""
OUTLIER_GATE_SIGMA: float = 6.0
"""Standard deviations beyond the star bound at which :func:`fuse_exposure` rejects a star."""
MAX_ITERATIONS: int = 20
"""Gauss–Newton iterations of the alignment-aware refinement (2 to 4 are typical)."""
CONVERGED_RAD: float = 1e-13
"""Refinement step below which the iteration stops (rad)."""


@dataclass(frozen=True)
class TrackerStars:
    """The stars one tracker contributes to a fused exposure.

    Attributes:
        name: tracker (frame) name.
        measured_unit: ``(m, 3)`` measured unit vectors, tracker frame.
        catalog_unit: ``(m, 3)`` catalogue unit vectors of the same stars, ``icrf``.
        sigma_rad: 1-σ of one star's direction error per tangent axis / per angle (rad, > 0).
        noise_model: ``isotropic`` or ``polar_angles``.
        q_rel_xyzw: ``(4,)`` current estimate of the tracker's orientation in ``<ref>``
            (identity for the reference itself).
        alignment_covariance_rad2: ``(3, 3)`` covariance of the rotation-vector error of
            ``q_rel_xyzw`` (left, ``<ref>`` frame; zero = exactly known, as for the reference).
        keep: ``(m,)`` bool, the stars to use (``None``: all).
    """

    name: str
    measured_unit: FloatArray
    catalog_unit: FloatArray
    sigma_rad: float
    noise_model: str = "isotropic"
    q_rel_xyzw: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    alignment_covariance_rad2: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))
    keep: NDArray[np.bool_] | None = None


@dataclass(frozen=True)
class AttitudeSolution:
    """A fused attitude and its error covariance.

    Attributes:
        q_ref_in_icrf_xyzw: ``(4,)`` orientation of ``<ref>`` in ``icrf`` (canonical, w >= 0).
        covariance_rad2: ``(3, 3)`` covariance of the rotation-vector error ``e`` with
            ``Â = A_true Exp(e)``, ``<ref>`` frame (rad²); the sum of the two parts below.
        covariance_stars_rad2: ``(3, 3)`` the part due to this exposure's star noise.
        covariance_alignment_rad2: ``(3, 3)`` the part due to the alignment uncertainty.
        stars_used: stars used, per tracker name (in input order).
        iterations: Gauss–Newton iterations of the refinement (0: the Wahba point as it is).
    """

    q_ref_in_icrf_xyzw: FloatArray
    covariance_rad2: FloatArray
    covariance_stars_rad2: FloatArray
    covariance_alignment_rad2: FloatArray
    stars_used: dict[str, int]
    iterations: int


@dataclass(frozen=True)
class FusedAttitude:
    """The fused attitude of one exposure, as published (``/alignment/attitude`` and
    ``/alignment/attitude_covariance``; a row of ``process --attitude``).

    Attributes:
        stamp_ns: stamp of the reference tracker's exposure.
        reference: ``<ref>``, the frame whose orientation in ``icrf`` this is.
        q_ref_in_icrf_xyzw: ``(4,)`` orientation of ``<ref>`` in ``icrf``.
        covariance_rad2: ``(3, 3)`` error covariance (rad², rotation vector, ``<ref>`` frame).
        stars_used: stars used per tracker.
        stars_rejected: stars rejected by the outlier screen, per tracker.
    """

    stamp_ns: int
    reference: str
    q_ref_in_icrf_xyzw: FloatArray
    covariance_rad2: FloatArray
    stars_used: dict[str, int]
    stars_rejected: dict[str, int]


#: ``FusedAttitude(...)`` of every field, in order, without the frozen dataclass's ``__init__``
#: (:func:`~startracker_align.core.types.record_maker`; ~0.4 µs less, once per exposure in
#: :meth:`ExposureFusion.fuse_arrays`): equal to it, the same objects in it.
_make_fused_attitude = record_maker(FusedAttitude)


class NoiseLike(Protocol):
    """What the fusion needs of a tracker's noise model (``estimators.NoiseModel`` fits)."""

    @property
    def bound_rad(self) -> float: ...  # noqa: E704

    @property
    def sigma_rad(self) -> float: ...  # noqa: E704

    @property
    def model(self) -> str: ...  # noqa: E704


@dataclass(frozen=True)
class AlignmentEstimate:
    """The current estimate of one aligned tracker, as the fusion takes it.

    Attributes:
        relative_attitude_xyzw: ``(4,)`` q̂_rel, orientation of the tracker in ``<ref>``.
        misalignment_rotvec_rad: ``(3,)`` θ̂ with ``q̂_rel = Exp(θ̂) ∘ q_nom`` (rad, ``<ref>``).
        covariance_rad2: ``(3, 3)`` covariance of θ̂ − θ (rad²), e.g. from
            :func:`estimate_covariance_rad2`.
    """

    relative_attitude_xyzw: FloatArray
    misalignment_rotvec_rad: FloatArray
    covariance_rad2: FloatArray


# ----------------------------------------------------------------------------------------------
# validation


def _check_tracker(t: TrackerStars) -> tuple[FloatArray, FloatArray, NDArray[np.bool_],
                                             FloatArray, FloatArray]:
    """Validated ``(measured, catalog, keep, R_t, C_t)`` of one tracker; ``ValueError`` else."""
    where = f"tracker {t.name!r}"
    b = np.asarray(t.measured_unit, dtype=np.float64)
    r = np.asarray(t.catalog_unit, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 3 or r.shape != b.shape:
        raise ValueError(f"{where}: expected measured_unit and catalog_unit of one shape (m, 3), "
                         f"got {b.shape} and {r.shape}")
    v = np.concatenate([b, r])
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: a star vector has a non-finite component")
    if v.size and float(np.max(np.abs(np.einsum("ij,ij->i", v, v) - 1.0))) > \
            2 * UNIT_VECTOR_TOLERANCE:
        raise ValueError(f"{where}: star vectors must be unit to within "
                         f"{UNIT_VECTOR_TOLERANCE:g}")
    m = b.shape[0]
    if t.keep is None:
        keep = np.ones(m, dtype=bool)
    else:
        keep = np.asarray(t.keep)
        if keep.dtype != np.bool_ or keep.shape != (m,):
            raise ValueError(f"{where}: expected keep to be a bool array of shape ({m},), got "
                             f"{keep.dtype} {keep.shape}")
    sigma = float(t.sigma_rad)
    if not (np.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"{where}: expected sigma_rad > 0, got {t.sigma_rad!r}")
    if t.noise_model not in NOISE_MODELS:
        raise ValueError(f"{where}: expected noise_model in {NOISE_MODELS}, got "
                         f"{t.noise_model!r}")
    try:
        q = validate_unit_quat(t.q_rel_xyzw, "q_rel_xyzw")
    except ValueError as exc:
        raise ValueError(f"{where}: q_rel_xyzw must be a finite unit quaternion: {exc}") from None
    c = np.asarray(t.alignment_covariance_rad2, dtype=np.float64)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        raise ValueError(f"{where}: alignment_covariance_rad2 must be a finite (3, 3) matrix, "
                         f"got shape {c.shape}")
    if not np.allclose(c, c.T, rtol=1e-9, atol=1e-30):
        raise ValueError(f"{where}: alignment_covariance_rad2 is not symmetric")
    if float(np.linalg.eigvalsh(c)[0]) < -1e-9 * max(float(np.trace(c)), 1e-300):
        raise ValueError(f"{where}: alignment_covariance_rad2 is not positive semi-definite")
    return b, r, keep, quat_to_matrix(q), 0.5 * (c + c.T)


# ----------------------------------------------------------------------------------------------
# the solution


def wahba_svd(body_unit: FloatArray, icrf_unit: FloatArray, weights: FloatArray) -> FloatArray:
    """``A = argmin Σ w_i |r_i − A b_i|²`` over rotations (SVD; Markley 1988), ``(3, 3)``.

    Args:
        body_unit: ``(n, 3)`` ``b_i`` (the frame whose orientation is sought).
        icrf_unit: ``(n, 3)`` ``r_i``.
        weights: ``(n,)`` ``w_i >= 0``.
    """
    b_mat = (icrf_unit * weights[:, None]).T @ body_unit   # attitude profile B = Σ w r bᵀ
    u, _, vt = np.linalg.svd(b_mat)
    d = float(np.sign(np.linalg.det(u) * np.linalg.det(vt)))  # proper rotation: det A = +1
    a_mat: FloatArray = u @ np.diag([1.0, 1.0, d]) @ vt
    return a_mat


def fuse_attitude(trackers: Sequence[TrackerStars],
                  weight_alignment: bool = True) -> AttitudeSolution:
    """The attitude of ``<ref>`` in ``icrf`` from the stars of all trackers (module doc).

    Args:
        trackers: one entry per tracker (the reference with ``q_rel`` identity and zero
            alignment covariance); a tracker with no (kept) star is allowed.
        weight_alignment: refine the Wahba point with the alignment covariances as Gaussian
            nuisances (default); ``False`` keeps the Wahba point.
    Returns:
        The solution; ``stars_used`` keyed by tracker name.
    Raises:
        ValueError: no tracker, duplicate names, bad shapes, non-finite or non-unit vectors,
            a bad ``q_rel`` / covariance / σ / model / mask, or fewer than two non-parallel
            stars in total.
    """
    if len(trackers) == 0:
        raise ValueError("expected at least one tracker")
    names = [t.name for t in trackers]
    if len(set(names)) != len(names):
        raise ValueError(f"tracker names must be unique, got {names}")
    body: list[FloatArray] = []      # b_i = R_t b̃_i, <ref> frame, per tracker
    icrf: list[FloatArray] = []
    wts: list[FloatArray] = []
    cov_ref: list[FloatArray] = []   # R_t Σ_i R_tᵀ, (m_t, 3, 3)
    c_align: list[FloatArray] = []
    used: dict[str, int] = {}
    for t in trackers:
        b, r, keep, rot, c = _check_tracker(t)
        b, r = b[keep], r[keep]
        sig = tangent_covariances(b, t.sigma_rad, t.noise_model)     # tracker frame, (m, 3, 3)
        wts.append(2.0 / np.trace(sig, axis1=1, axis2=2))             # w_i = 2 / tr Σ_i
        body.append(b @ rot.T)
        icrf.append(r)
        cov_ref.append(rot @ sig @ rot.T)
        c_align.append(c)
        used[t.name] = int(b.shape[0])
    b_all = np.concatenate(body)
    if b_all.shape[0] < 2 or float(np.linalg.eigvalsh(
            b_all.shape[0] * np.eye(3) - b_all.T @ b_all)[0]) < MIN_SPREAD:
        raise ValueError(f"the attitude needs at least 2 non-parallel stars in total, got "
                         f"{b_all.shape[0]} ({used})")
    aligned = weight_alignment and any(bool(np.any(c != 0.0)) for c in c_align)
    if aligned:
        # start: star variances inflated by the alignment variance (only a starting point)
        w0 = np.concatenate([w / (1.0 + w * float(np.trace(c))) for w, c in zip(wts, c_align)])
    else:
        w0 = np.concatenate(wts)
    a = wahba_svd(b_all, np.concatenate(icrf), w0)
    eye = np.eye(3)
    iterations = 0
    while True:
        m_t: list[FloatArray] = []
        k_t: list[FloatArray] = []
        g_t: list[FloatArray] = []
        for b, r, w, c in zip(body, icrf, wts, c_align):
            m = np.einsum("i,ij,ik->jk", w, b, b)
            m = float(np.sum(w)) * eye - m                             # M_t = Σ w (I − b bᵀ)
            k = np.linalg.inv(eye + m @ c) if aligned else eye         # K_t = (I + M_t C_t)⁻¹
            d = b - r @ a                                              # d_i = b_i − Aᵀ r_i
            g = -np.einsum("i,ij->j", w, np.cross(b, d))               # g_t = Σ w [b]×ᵀ d
            m_t.append(m)
            k_t.append(k)
            g_t.append(g)
        lam = sum((k @ m for k, m in zip(k_t, m_t)), np.zeros((3, 3)))  # Λ = Σ K_t M_t
        lam = 0.5 * (lam + lam.T)
        if not aligned:
            break
        phi = np.linalg.solve(lam, sum((k @ g for k, g in zip(k_t, g_t)), np.zeros(3)))
        a = a @ rotvec_to_matrix(phi)                                  # A ← A Exp(φ̂)
        iterations += 1
        if float(np.linalg.norm(phi)) < CONVERGED_RAD or iterations >= MAX_ITERATIONS:
            break
    lam_inv = np.linalg.inv(lam)
    s_sum = np.zeros((3, 3))
    a_sum = np.zeros((3, 3))
    for b, w, sg, m, k, c in zip(body, wts, cov_ref, m_t, k_t, c_align):
        bx = skew(b)                                                   # (m, 3, 3)
        s = np.einsum("i,ikj,ikl,ilm->jm", w**2, bx, sg, bx) if len(b) else np.zeros((3, 3))
        s_sum += k @ s @ k.T                                           # K_t S_t K_tᵀ
        a_sum += k @ m @ c @ m @ k.T                                   # K_t M_t C_t M_t K_tᵀ
    c_stars = _sym(lam_inv @ s_sum @ lam_inv)
    c_align_part = _sym(lam_inv @ a_sum @ lam_inv)
    return AttitudeSolution(matrix_to_quat(a), _sym(c_stars + c_align_part), c_stars,
                            c_align_part, used, iterations)


def _sym(x: FloatArray) -> FloatArray:
    """``0.5 (X + Xᵀ)`` of a float ``(3, 3)``: the sum (a new array) halved in place, the same
    products as ``0.5 * (x + x.T)`` with one temporary array fewer (once per exposure)."""
    s = x + x.T
    s *= 0.5
    return s


# ----------------------------------------------------------------------------------------------
# the engine's entry point


def estimate_covariance_rad2(estimator: Any) -> FloatArray:
    """``(3, 3)`` covariance of an estimator's θ̂ (rad²), by the rule of the module doc.

    ``estimator`` is one of ``core.estimators``; its ``estimate_covariance_rad2`` (part of the one
    estimator interface): ``shape_rad2 / estimators.COVARIANCE_ELLIPSOID_SCALE``, or for the
    hybrid the covariance of its GLS centre.
    """
    return _sym(np.asarray(estimator.estimate_covariance_rad2, dtype=np.float64))


def _exposure_inputs(reference: str, exposures: Mapping[str, TrackerExposure],
                     noise: Mapping[str, NoiseLike], estimates: Mapping[str, AlignmentEstimate]
                     ) -> tuple[list[TrackerStars], list[float]]:
    """The :class:`TrackerStars` of every tracker of one matched exposure and its star bound
    (rad), in the order of ``exposures``; ``ValueError`` for a missing model or estimate."""
    if reference not in exposures:
        raise ValueError(f"no exposure of the reference tracker {reference!r}")
    inputs: list[TrackerStars] = []
    bounds: list[float] = []
    for name, exp in exposures.items():
        if name not in noise:
            raise ValueError(f"no noise model for tracker {name!r}")
        if name == reference:
            q_rel, c = np.array([0.0, 0.0, 0.0, 1.0]), np.zeros((3, 3))
        else:
            if name not in estimates:
                raise ValueError(f"no alignment estimate for tracker {name!r}")
            est = estimates[name]
            jl = left_jacobian(np.asarray(est.misalignment_rotvec_rad, dtype=np.float64))
            q_rel = np.asarray(est.relative_attitude_xyzw, dtype=np.float64)
            c = jl @ np.asarray(est.covariance_rad2, dtype=np.float64) @ jl.T
        nm = noise[name]
        inputs.append(TrackerStars(name, exp.stars.measured_unit, exp.stars.catalog_unit,
                                   nm.sigma_rad, nm.model, q_rel, _sym(c)))
        bounds.append(float(nm.bound_rad))
    return inputs, bounds


def fuse_exposure(reference: str, exposures: Mapping[str, TrackerExposure],
                  noise: Mapping[str, NoiseLike], estimates: Mapping[str, AlignmentEstimate],
                  stamp_ns: int | None = None, weight_alignment: bool = True,
                  reject_outliers: bool = True, *, validate: bool = True) -> FusedAttitude:
    """Fused attitude of one matched exposure (what ``AlignmentEngine`` publishes).

    The same solution and outlier screen as :func:`fuse_exposure_reference` (the readable
    specification: :func:`fuse_attitude`, validation included, repeated per rejected star), in
    one of two fast implementations, chosen by :mod:`~startracker_align.core.kernels`:

    * ``compiled`` (default when built): the kernel ``attitude_c``
      (``core/csrc/_attitude_c.c``), preparation, solution and the whole screen in one C call;
    * ``reference``: the numpy path (:func:`_solve_exposure`: inputs prepared once by
      :class:`_PreparedTrackers`, the screen vectorised over all stars) — the kernel's
      reference, equal to :func:`fuse_exposure_reference` bit for bit in the covariance.

    All three keep and reject the same stars; their numbers agree within rounding scaled by
    the conditioning of the exposure (``test/test_kernel_attitude.py`` says how much). The
    engine, hence the node and ``process``, run this function: the same path, the same bits.

    Args:
        reference: ``<ref>``; must be a key of ``exposures``.
        exposures: the matched exposure of each tracker (reference included), by name.
        noise: each tracker's noise model (``bound_rad``, ``sigma_rad``, ``model``), by name.
        estimates: the current estimate of each aligned tracker in ``exposures``, by name.
        stamp_ns: stamp of the record (default: the reference exposure's).
        weight_alignment: see :func:`fuse_attitude`.
        reject_outliers: screen stars by residual (module doc, "Outliers").
        validate: check every input as :func:`fuse_attitude` does (once, not per rejected
            star). ``False`` is for a caller whose inputs are valid by construction — the
            engine: its star frames passed ``engine._star_problem`` (finite, unit within
            ``UNIT_VECTOR_TOLERANCE``), its noise models were checked by the configuration,
            ``q_rel`` is built from ``Exp(θ̂)`` and ``q_nom`` (unit) and the covariance is
            the estimator's, symmetrised (and SPD: the engine rolls back a non-SPD state).
            Invalid input then gives wrong numbers, not an error.
    Raises:
        ValueError: as :func:`fuse_attitude`; a tracker without noise model or estimate.
    """
    kc = kernels.get("attitude_c")
    if validate or kc is None:
        inputs, bounds = _exposure_inputs(reference, exposures, noise, estimates)
    if validate:                             # (names are unique: they are dict keys)
        for t in inputs:
            _check_tracker(t)
    if kc is not None:
        # the kernel takes the estimates as they are (J_l in C): no TrackerStars per exposure
        sol = _fuse_exposure_compiled(kc, reference, exposures, noise, estimates,
                                      weight_alignment, reject_outliers)
    else:
        sol, _ = _solve_exposure(inputs, bounds, weight_alignment, reject_outliers)
    rejected = {name: exp.stars.count - sol.stars_used[name] for name, exp in exposures.items()}
    stamp = exposures[reference].stamp_ns if stamp_ns is None else int(stamp_ns)
    return FusedAttitude(int(stamp), reference, sol.q_ref_in_icrf_xyzw, sol.covariance_rad2,
                         sol.stars_used, rejected)


class ExposureFusion:
    """:func:`fuse_exposure` with ``validate=False`` for one fixed list of trackers and their
    noise models (the engine's: one per set of pairs that takes an exposure), what does not
    change between exposures prepared once.

    ``fuse(exposures, estimates)`` is ``fuse_exposure(reference, dict(zip(names, exposures)),
    noise, dict(zip(names[1:], estimates)), validate=False)``, the same result: compiled, the
    same kernel call on the same inputs (the noise arrays made here, not per exposure, the
    per-tracker estimates copied into arrays kept for them, no mappings built); else that call
    itself. ``fuse_arrays(exposures, estimates)`` (the engine's) is ``fuse`` of the
    :class:`AlignmentEstimate` s of ``(q_rel, θ̂, P)`` triples, ``P`` an estimator's
    ``estimate_covariance_rad2`` as it is, bit for bit, in one kernel call
    (``attitude_c.fuse_matched``) on those arrays and the trackers' star arrays as they are.
    One fusion at a time per instance (the engine's are its own).

    Args:
        reference: ``<ref>``, the first of ``names``.
        names: the trackers, reference first (names unique).
        noise: each tracker's noise model, by name.
    Raises:
        ValueError: ``names`` not starting with the reference, a tracker without noise model.
    """

    def __init__(self, reference: str, names: Sequence[str],
                 noise: Mapping[str, NoiseLike]) -> None:
        if not names or names[0] != reference:
            raise ValueError(f"the trackers must start with the reference {reference!r}")
        missing = [n for n in names if n not in noise]
        if missing:
            raise ValueError(f"no noise model for tracker {missing[0]!r}")
        self.reference = reference
        self.names = list(names)
        self.noise = {n: noise[n] for n in names}
        models = [self.noise[n] for n in names]
        self._noise_arrays = _noise_arrays([m.sigma_rad for m in models],
                                           [m.model for m in models],
                                           [m.bound_rad for m in models])
        #: ``fuse_matched``' parameters ``(4 + 3 T,)``: the constants, then σ, bound and model
        #: code per tracker (the values of ``_noise_arrays``, one buffer instead of four)
        sigma, model, bound = self._noise_arrays
        self._frame_params = np.concatenate([_KERNEL_CONSTANTS, sigma, bound, model],
                                            dtype=np.float64)
        n_tr = len(self.names)
        self._q_rel, self._theta = np.zeros((n_tr, 4)), np.zeros((n_tr, 3))    # (T, 4), (T, 3)
        self._cov = np.zeros((n_tr, 3, 3))                                      # (T, 3, 3)
        self._q_rel[0] = _IDENTITY_XYZW
        #: per star counts (one per tracker): the kernel's work arrays and the two ``(n, 3)``
        #: arrays the star vectors are stacked into, made at the first exposure with these
        #: counts (at most :data:`_FUSION_WORK_SIZES` kept)
        self._work: dict[tuple[int, ...], tuple[_FusionWork, FloatArray, FloatArray]] = {}

    def fuse(self, exposures: Sequence[TrackerExposure],
             estimates: Sequence[AlignmentEstimate]) -> FusedAttitude:
        """The fused attitude of one matched exposure: ``exposures`` in the order of
        ``names``, ``estimates`` of ``names[1:]`` (see the class doc)."""
        kc = kernels.get("attitude_c")
        if kc is None or len(exposures) != len(self.names) or \
                len(estimates) != len(self.names) - 1:        # (the latter: its errors)
            return fuse_exposure(self.reference, dict(zip(self.names, exposures)), self.noise,
                                 dict(zip(self.names[1:], estimates)), validate=False)
        # _fuse_exposure_compiled's inputs, in the same order, stacked as _run_kernel stacks
        # them; the estimates into the rows 1.. of the arrays kept for them (row 0, the
        # reference: q = 1, θ = 0, P = 0; only the kernel reads them), then fuse_exposure's
        # record of the solution
        q_rel, theta, cov = self._q_rel, self._theta, self._cov
        for k, est in enumerate(estimates, 1):
            q_rel[k] = est.relative_attitude_xyzw
            theta[k] = est.misalignment_rotvec_rad
            cov[k] = est.covariance_rad2
        stars = [e.stars for e in exposures]
        counts = [len(s.measured_unit) for s in stars]
        key = tuple(counts)
        prepared = self._work.get(key)
        if prepared is None:
            if len(self._work) >= _FUSION_WORK_SIZES:
                self._work.clear()
            n = sum(counts)
            prepared = self._work[key] = (_FusionWork(counts), np.empty((n, 3)),
                                          np.empty((n, 3)))
        work, measured, catalog = prepared
        # the stacking of fuse_exposure's call, into the arrays kept for it: each tracker's
        # stars copied into its rows (the star arrays are float64 (m_t, 3): StarFrame's; the
        # same values as np.concatenate(..., dtype=np.float64), without its two lists)
        for s, rows in zip(stars, work.rows):
            measured[rows] = s.measured_unit
            catalog[rows] = s.catalog_unit
        out = _fuse_call(kc, self.names, counts, measured, catalog, q_rel, theta, cov,
                         self._noise_arrays, True, True, work)
        q, c, used = out[1], out[2], out[5]
        rejected = {name: m - used[name] for name, m in zip(self.names, counts)}
        return FusedAttitude(int(exposures[0].stamp_ns), self.reference, q, c, used, rejected)

    def fuse_arrays(self, exposures: Sequence[TrackerExposure],
                    estimates: Sequence[tuple[FloatArray, FloatArray, FloatArray]]
                    ) -> FusedAttitude:
        """``fuse(exposures, [AlignmentEstimate(q, θ, _sym(P)) for q, θ, P in estimates])``,
        the same result bit for bit, with less work per exposure: ``exposures`` in the order of
        ``names``, per aligned tracker (``names[1:]``) a tuple ``(q̂_rel (4,), θ̂ (3,), P
        (3, 3))``, ``P`` the estimator's ``estimate_covariance_rad2`` before
        :func:`estimate_covariance_rad2`'s symmetrisation (done in the kernel, the same
        operations).

        Compiled, one call of ``attitude_c.fuse_matched`` takes the exposures' star arrays
        and the estimates as they are (no stacking, no :class:`AlignmentEstimate`), and gives
        the ``stars_used`` / ``stars_rejected`` dicts. An array that is not C-contiguous float64 of
        its shape (not the engine's: the star frames' are, the estimators' are) makes it
        decline, and ``fuse`` runs on the converted arrays; so do lengths other than ``names``'
        (``fuse`` raises its errors) and the reference mode of ``core.kernels``.

        Raises:
            ValueError: fewer than two non-parallel stars (``fuse``'s message).
            numpy.linalg.LinAlgError: a singular matrix (as ``fuse``).
        """
        kc = kernels.get("attitude_c")
        if kc is not None:                      # (it checks the lengths: else declines)
            q, c = np.empty(4), np.empty((3, 3))
            status, used, rejected = kc.fuse_matched(exposures, estimates,
                                                     self._frame_params, self.names, q, c)
            if status == _KERNEL_OK:
                return _make_fused_attitude(int(exposures[0].stamp_ns), self.reference, q, c,
                                            used, rejected)
            if status == _KERNEL_TOO_FEW_STARS:
                raise ValueError(f"the attitude needs at least 2 non-parallel stars in total, "
                                 f"got {sum(used.values())} ({used})")
            if status != _KERNEL_NOT_TAKEN:     # what np.linalg.inv raises in the reference
                raise np.linalg.LinAlgError("Singular matrix")
        return self.fuse(exposures, [AlignmentEstimate(q_rel, theta,
                                                       _sym(np.asarray(p, dtype=np.float64)))
                                     for q_rel, theta, p in estimates])


def _solve_exposure(inputs: Sequence[TrackerStars], bounds: Sequence[float],
                    weight_alignment: bool, reject_outliers: bool
                    ) -> tuple[AttitudeSolution, NDArray[np.bool_]]:
    """The solution of :func:`fuse_exposure` after its outlier screen, and the kept stars
    ``(n,)`` (stacked in input order); ``inputs`` taken as valid, their ``keep`` not read.

    Two implementations of one computation: the compiled kernel ``attitude_c``
    (``core/csrc/_attitude_c.c``) when :mod:`~startracker_align.core.kernels` enables it,
    else the numpy code below (:class:`_PreparedTrackers` and the vectorised screen), which is
    the kernel's reference. Both are tested against each other and against
    :func:`fuse_exposure_reference` (``test/test_kernel_attitude.py``).
    """
    kc = kernels.get("attitude_c")
    if kc is not None:
        return _solve_exposure_compiled(kc, inputs, bounds, weight_alignment, reject_outliers)
    prep = _PreparedTrackers.build(inputs)
    keep = np.ones(len(prep.tracker), dtype=bool)
    sol = prep.solve(keep, weight_alignment)
    if reject_outliers:
        # per star: its tracker's bound and λmax(C_t) (constant over the screen)
        bound_rad = np.asarray(bounds, dtype=np.float64)[prep.tracker]   # (n,)
        lam_align = np.linalg.eigvalsh(prep.c_align)[:, -1][prep.tracker]
    while reject_outliers:
        a = quat_to_matrix(sol.q_ref_in_icrf_xyzw)
        lam_fused = float(np.linalg.eigvalsh(sol.covariance_rad2)[-1])
        cosang = np.clip(np.einsum("ij,ij->i", prep.body_all, prep.icrf_all @ a), -1.0,
                         1.0)
        gate = bound_rad + OUTLIER_GATE_SIGMA * np.sqrt(lam_align + lam_fused)
        excess = np.where(keep, np.arccos(cosang) - gate, -np.inf)
        i = int(np.argmax(excess))          # the first of equals: the reference's tie order
        if not excess[i] > 0.0:
            break
        keep[i] = False
        sol = prep.solve(keep, weight_alignment)
    return sol, keep


_KERNEL_CONSTANTS: FloatArray = np.array([MIN_SPREAD, OUTLIER_GATE_SIGMA, CONVERGED_RAD,
                                          float(MAX_ITERATIONS)])
"""The module's constants in the order the kernel takes them."""
_KERNEL_OK, _KERNEL_TOO_FEW_STARS = 0, 1
_KERNEL_NOT_TAKEN = 3
"""``fuse_matched``' status for inputs it does not take as they are (nothing computed):
other lengths than the names', an array not C-contiguous float64 of its shape."""
_NOISE_MODEL_CODE: dict[str, int] = {"isotropic": 0, "polar_angles": 1}
"""The kernel's code of each noise model (``model`` argument)."""


def _solve_exposure_compiled(kc: Any, inputs: Sequence[TrackerStars], bounds: Sequence[float],
                             weight_alignment: bool, reject_outliers: bool
                             ) -> tuple[AttitudeSolution, NDArray[np.bool_]]:
    """:func:`_solve_exposure` by the kernel (``C_t`` already mapped: ``θ = 0``, ``J_l = I``)."""
    zeros = np.zeros((len(inputs), 3))
    return _run_kernel(kc, [t.name for t in inputs], [t.measured_unit for t in inputs],
                       [t.catalog_unit for t in inputs], [t.q_rel_xyzw for t in inputs], zeros,
                       [t.alignment_covariance_rad2 for t in inputs],
                       _noise_arrays([t.sigma_rad for t in inputs],
                                     [t.noise_model for t in inputs], bounds),
                       weight_alignment, reject_outliers)


def _fuse_exposure_compiled(kc: Any, reference: str, exposures: Mapping[str, TrackerExposure],
                            noise: Mapping[str, NoiseLike],
                            estimates: Mapping[str, AlignmentEstimate], weight_alignment: bool,
                            reject_outliers: bool) -> AttitudeSolution:
    """:func:`fuse_exposure`'s solution by the kernel, from the engine's objects directly:
    what :func:`_exposure_inputs` gathers (same order, same errors), with ``C_t =
    J_l(θ̂) P J_l(θ̂)ᵀ`` formed in C."""
    if reference not in exposures:
        raise ValueError(f"no exposure of the reference tracker {reference!r}")
    measured, catalog, q_rel, theta, cov = [], [], [], [], []
    sigma, model, bound = [], [], []
    for name, exp in exposures.items():
        if name not in noise:
            raise ValueError(f"no noise model for tracker {name!r}")
        if name == reference:
            q_rel.append(_IDENTITY_XYZW)
            theta.append(_ZERO_3)
            cov.append(_ZERO_33)
        else:
            if name not in estimates:
                raise ValueError(f"no alignment estimate for tracker {name!r}")
            est = estimates[name]
            q_rel.append(est.relative_attitude_xyzw)
            theta.append(est.misalignment_rotvec_rad)
            cov.append(est.covariance_rad2)
        nm = noise[name]
        measured.append(exp.stars.measured_unit)
        catalog.append(exp.stars.catalog_unit)
        sigma.append(nm.sigma_rad)
        model.append(nm.model)
        bound.append(nm.bound_rad)
    return _run_kernel(kc, list(exposures), measured, catalog, q_rel, theta, cov,
                       _noise_arrays(sigma, model, bound), weight_alignment, reject_outliers)[0]


_IDENTITY_XYZW: FloatArray = np.array([0.0, 0.0, 0.0, 1.0])
_ZERO_3: FloatArray = np.zeros(3)
_ZERO_33: FloatArray = np.zeros((3, 3))


NoiseArrays = tuple[FloatArray, NDArray[np.int64], FloatArray]
"""The kernel's per-tracker noise inputs, each ``(T,)``: σ (rad), model code, bound (rad)."""


def _noise_arrays(sigma: Sequence[float], model: Sequence[str],
                  bound: Sequence[float]) -> NoiseArrays:
    """:data:`NoiseArrays` of the trackers' σ, noise models and bounds (in tracker order)."""
    return (np.array(sigma, dtype=np.float64), np.array([_NOISE_MODEL_CODE[m] for m in model]),
            np.array(bound, dtype=np.float64))


def _run_kernel(kc: Any, names: list[str], measured: Sequence[FloatArray],
                catalog: Sequence[FloatArray], q_rel: Sequence[FloatArray],
                theta: Sequence[FloatArray] | FloatArray, cov: Sequence[FloatArray],
                noise: NoiseArrays, weight_alignment: bool, reject_outliers: bool
                ) -> tuple[AttitudeSolution, NDArray[np.bool_]]:
    """One call of ``attitude_c.fuse``: the per-tracker inputs stacked into contiguous float64 /
    int64 arrays, the outputs preallocated; ``(solution, kept stars (n,))``. Per tracker:
    ``(m_t, 3)`` measured and catalogue vectors, ``q_rel`` ``(4,)``, ``θ̂`` ``(3,)`` and ``P``
    ``(3, 3)`` (the kernel forms ``C_t = sym(J_l(θ̂) P J_l(θ̂)ᵀ)``), ``noise``
    (:func:`_noise_arrays`; only read)."""
    counts = [len(m) for m in measured]
    n, n_tr = sum(counts), len(names)
    out = _fuse_call(kc, names, counts, np.concatenate(measured, dtype=np.float64).reshape(n, 3),
                     np.concatenate(catalog, dtype=np.float64).reshape(n, 3),
                     np.array(q_rel, dtype=np.float64).reshape(n_tr, 4),
                     np.array(theta, dtype=np.float64).reshape(n_tr, 3),
                     np.array(cov, dtype=np.float64).reshape(n_tr, 3, 3), noise,
                     weight_alignment, reject_outliers)
    keep, q, c, c_stars, c_align, stars_used, iterations = out
    return (AttitudeSolution(q, c, c_stars, c_align, stars_used, iterations), keep.astype(bool))


#: :class:`ExposureFusion`: most star-count combinations whose work arrays are kept.
_FUSION_WORK_SIZES: int = 64


class _FusionWork:
    """The per-call arrays of ``attitude_c.fuse`` for fixed star counts (one per tracker):
    ``start`` ``(T + 1,)`` (the stacked rows of each tracker; only read by the kernel), and the
    ``keep`` ``(n,)``, ``used`` ``(T,)``, ``C_stars`` and ``C_align`` ``(3, 3)`` outputs, and
    ``rows``, the slice of each tracker's rows (``start[t]:start[t + 1]``). The
    outputs are reusable only by a caller that hands none of them out (as
    :meth:`ExposureFusion.fuse`: it reads ``used`` into a dict, the others not at all);
    :func:`_fuse_call` makes new ones for every other caller."""

    __slots__ = ("start", "keep", "used", "c_stars", "c_align", "rows")

    def __init__(self, counts: Sequence[int]) -> None:
        self.start = np.array([0, *itertools.accumulate(counts)], dtype=np.int64)
        self.keep = np.empty(int(self.start[-1]), dtype=np.int64)
        self.used = np.empty(len(counts), dtype=np.int64)
        self.c_stars, self.c_align = np.empty((3, 3)), np.empty((3, 3))
        bounds = self.start.tolist()
        #: ExposureFusion.fuse copies each tracker's stars into its rows (one slice assignment
        #: per array: cheaper than a concatenation of lists built per exposure)
        self.rows: list[slice] = [slice(lo, hi) for lo, hi in zip(bounds, bounds[1:])]


def _fuse_call(kc: Any, names: list[str], counts: list[int], measured: FloatArray,
               catalog: FloatArray, q_rel: FloatArray, theta: FloatArray, cov: FloatArray,
               noise: NoiseArrays, weight_alignment: bool, reject_outliers: bool,
               work: _FusionWork | None = None
               ) -> tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray, FloatArray,
                          dict[str, int], int]:
    """The kernel call of :func:`_run_kernel` on its stacked inputs (C-contiguous float64:
    ``(n, 3)`` stars of the ``T`` trackers in order, ``counts`` per tracker, ``(T, 4)``,
    ``(T, 3)``, ``(T, 3, 3)``): ``(keep (n,) 0/1, q, C, C_stars, C_align, stars_used,
    iterations)``; ``ValueError`` / ``LinAlgError`` as the reference raises them. ``work``:
    the :class:`_FusionWork` of ``counts`` to reuse (its arrays are then the ones returned,
    overwritten by the next call), else new ones. ``q`` and ``C`` are always new arrays."""
    sigma, model, bound = noise
    if work is None:
        work = _FusionWork(counts)
    start, keep, used = work.start, work.keep, work.used     # (T + 1,), (n,), (T,)
    keep.fill(1)                                        # every star kept to begin with
    q, c, c_stars, c_align = np.empty(4), np.empty((3, 3)), work.c_stars, work.c_align
    status, iterations, _ = kc.fuse(
        measured, catalog, start, q_rel, theta, cov, sigma, model, bound, weight_alignment,
        reject_outliers, _KERNEL_CONSTANTS, keep, used, q, c, c_stars, c_align)
    stars_used = dict(zip(names, used.tolist()))
    if status == _KERNEL_TOO_FEW_STARS:
        raise ValueError(f"the attitude needs at least 2 non-parallel stars in total, got "
                         f"{int(used.sum())} ({stars_used})")
    if status != _KERNEL_OK:        # what np.linalg.inv raises in the reference
        raise np.linalg.LinAlgError("Singular matrix")
    return keep, q, c, c_stars, c_align, stars_used, int(iterations)


def fuse_exposure_reference(reference: str, exposures: Mapping[str, TrackerExposure],
                            noise: Mapping[str, NoiseLike],
                            estimates: Mapping[str, AlignmentEstimate],
                            stamp_ns: int | None = None, weight_alignment: bool = True,
                            reject_outliers: bool = True) -> FusedAttitude:
    """The readable form of :func:`fuse_exposure` (same arguments, same result within
    rounding): the outlier screen of the module doc around :func:`fuse_attitude`, tracker by
    tracker. The specification both fast paths of :func:`fuse_exposure` (numpy and compiled)
    are tested against; not used by the engine, and not switched by ``core.kernels``."""
    inputs, bounds = _exposure_inputs(reference, exposures, noise, estimates)
    initial = [t.count for t in (e.stars for e in exposures.values())]
    sol = fuse_attitude(inputs, weight_alignment)
    while reject_outliers:
        worst, worst_star, worst_excess = -1, -1, 0.0
        a = quat_to_matrix(sol.q_ref_in_icrf_xyzw)
        lam_fused = float(np.linalg.eigvalsh(sol.covariance_rad2)[-1])
        for j, (t, bound) in enumerate(zip(inputs, bounds)):
            keep = np.ones(len(t.measured_unit), bool) if t.keep is None else t.keep
            if np.count_nonzero(keep) == 0:
                continue
            b = t.measured_unit @ quat_to_matrix(t.q_rel_xyzw).T
            cosang = np.clip(np.einsum("ij,ij->i", b, t.catalog_unit @ a), -1.0, 1.0)
            resid = np.arccos(cosang)
            gate = bound + OUTLIER_GATE_SIGMA * np.sqrt(
                float(np.linalg.eigvalsh(t.alignment_covariance_rad2)[-1]) + lam_fused)
            excess = np.where(keep, resid - gate, -np.inf)
            i = int(np.argmax(excess))
            if excess[i] > worst_excess:
                worst, worst_excess, worst_star = j, float(excess[i]), i
        if worst < 0:
            break
        t = inputs[worst]
        keep = np.ones(len(t.measured_unit), bool) if t.keep is None else t.keep.copy()
        keep[worst_star] = False
        inputs[worst] = TrackerStars(t.name, t.measured_unit, t.catalog_unit, t.sigma_rad,
                                     t.noise_model, t.q_rel_xyzw, t.alignment_covariance_rad2,
                                     keep)
        sol = fuse_attitude(inputs, weight_alignment)
    rejected = {t.name: n - sol.stars_used[t.name] for t, n in zip(inputs, initial)}
    stamp = exposures[reference].stamp_ns if stamp_ns is None else int(stamp_ns)
    return FusedAttitude(int(stamp), reference, sol.q_ref_in_icrf_xyzw, sol.covariance_rad2,
                         sol.stars_used, rejected)


# ----------------------------------------------------------------------------------------------
# the fast path: the same arithmetic, without repeated validation, preparation and iteration


def _cross(u: FloatArray, v: FloatArray) -> FloatArray:
    """Row-wise ``u × v`` of two ``(n, 3)`` arrays: ``np.cross``'s formula and operation order
    (the same bits) without its per-call overhead of moving axes."""
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    vx, vy, vz = v[:, 0], v[:, 1], v[:, 2]
    return np.column_stack([uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx])


@dataclass(frozen=True)
class _PreparedTrackers:
    """What :func:`fuse_attitude` derives from its inputs, derived once per exposure (the
    outlier screen solves again per rejected star with a mask only).

    Per tracker ``t`` (lists of ``T``): ``measured`` ``(m_t, 3)`` ``b̃_i``, ``rotation``
    ``(3, 3)`` ``R_t``, ``body`` ``(m_t, 3)`` ``b_i = R_t b̃_i`` (all stars), ``cov_tracker``
    ``(m_t, 3, 3)`` ``Σ_i`` (tracker frame), ``weight`` ``(m_t,)`` ``w_i = 2 / tr Σ_i``.
    Stacked over all ``n`` stars (input order): ``tracker`` ``(n,)`` index ``t`` of each star
    (tracker ``t`` holds rows ``start[t]:start[t + 1]``), ``body_all`` and ``icrf_all``
    ``(n, 3)``. ``c_align`` ``(T, 3, 3)`` the ``C_t``.

    Each quantity is computed by the same numpy expression as in :func:`fuse_attitude`, so a
    solution differs from it only where the order of the work differs (the step solved with
    ``Λ⁻¹`` instead of ``solve``): within rounding. Why not the per-tracker sums as one stacked
    product: the covariance is as sensitive as ``(I + M_t C_t)⁻¹`` is — a 1-ulp change of the
    star vectors moves it by up to ~1e-11 relative when ``C_t`` is large against the star
    noise (early in a run) — so a reordered sum would differ from the reference by that much.
    """

    names: tuple[str, ...]
    measured: list[FloatArray]
    catalog: list[FloatArray]
    rotation: list[FloatArray]
    body: list[FloatArray]
    cov_tracker: list[FloatArray]
    weight: list[FloatArray]
    tracker: NDArray[np.intp]
    start: list[int]
    body_all: FloatArray
    icrf_all: FloatArray
    c_align: FloatArray

    @classmethod
    def build(cls, trackers: Sequence[TrackerStars]) -> "_PreparedTrackers":
        """Prepare ``trackers`` (taken as valid; their ``keep`` masks are not read)."""
        measured = [np.asarray(t.measured_unit, dtype=np.float64) for t in trackers]
        catalog = [np.asarray(t.catalog_unit, dtype=np.float64) for t in trackers]
        rotation = [quat_to_matrix(np.asarray(t.q_rel_xyzw, dtype=np.float64))
                    for t in trackers]
        body = [b @ rot.T for b, rot in zip(measured, rotation)]
        cov = [tangent_covariances(b, t.sigma_rad, t.noise_model)
               for b, t in zip(measured, trackers)]
        weight = [2.0 / np.trace(sig, axis1=1, axis2=2) for sig in cov]
        tracker = np.concatenate([np.full(len(b), j, dtype=np.intp)
                                  for j, b in enumerate(measured)])
        c_align = np.array([np.asarray(t.alignment_covariance_rad2, dtype=np.float64)
                            for t in trackers])
        start = np.cumsum([0] + [len(b) for b in measured]).tolist()
        return cls(tuple(t.name for t in trackers), measured, catalog, rotation, body, cov,
                   weight, tracker, start, np.concatenate(body), np.concatenate(catalog),
                   c_align)

    def solve(self, keep: NDArray[np.bool_], weight_alignment: bool = True) -> AttitudeSolution:
        """:func:`fuse_attitude` of the stars where ``keep`` ``(n,)`` (stacked order).

        The same equations; differences of form: ``M_t``, ``K_t`` and ``Λ`` do not depend
        on ``A``, so they are computed once, not per Gauss–Newton iteration; the step is
        ``Λ⁻¹ rhs`` with the ``Λ⁻¹`` the covariance needs anyway, its sums over the stars
        of all trackers at once (``A`` moves by rounding, ~1e-16; the covariance is computed
        as in :func:`fuse_attitude`, so bit for bit).
        """
        body: list[FloatArray] = []
        icrf: list[FloatArray] = []
        wts: list[FloatArray] = []
        cov_ref: list[FloatArray] = []
        used: dict[str, int] = {}
        for j, name in enumerate(self.names):
            k = keep[self.start[j]:self.start[j + 1]]
            rot = self.rotation[j]
            if k.all():
                b, r, sig, w = self.body[j], self.catalog[j], self.cov_tracker[j], self.weight[j]
            else:
                b = self.measured[j][k] @ rot.T
                r, sig, w = self.catalog[j][k], self.cov_tracker[j][k], self.weight[j][k]
            body.append(b)
            icrf.append(r)
            wts.append(w)
            cov_ref.append(rot @ sig @ rot.T)
            used[name] = int(b.shape[0])
        c_align = list(self.c_align)
        b_all = np.concatenate(body)
        if b_all.shape[0] < 2 or float(np.linalg.eigvalsh(
                b_all.shape[0] * np.eye(3) - b_all.T @ b_all)[0]) < MIN_SPREAD:
            raise ValueError(f"the attitude needs at least 2 non-parallel stars in total, got "
                             f"{b_all.shape[0]} ({used})")
        aligned = weight_alignment and bool(np.any(self.c_align != 0.0))
        if aligned:
            w0 = np.concatenate([w / (1.0 + w * float(np.trace(c)))
                                 for w, c in zip(wts, c_align)])
        else:
            w0 = np.concatenate(wts)
        r_all = np.concatenate(icrf)
        a = wahba_svd(b_all, r_all, w0)
        eye = np.eye(3)
        m_t: list[FloatArray] = []
        k_t: list[FloatArray] = []
        for b, w, c in zip(body, wts, c_align):
            m = np.einsum("i,ij,ik->jk", w, b, b)
            m = float(np.sum(w)) * eye - m                             # M_t = Σ w (I − b bᵀ)
            m_t.append(m)
            # K_t = (I + M_t C_t)⁻¹; = I exactly when C_t = 0 (the reference: no inversion)
            k_t.append(np.linalg.inv(eye + m @ c) if aligned and np.any(c != 0.0) else eye)
        lam = sum((k @ m for k, m in zip(k_t, m_t)), np.zeros((3, 3)))  # Λ = Σ K_t M_t
        lam_inv = np.linalg.inv(0.5 * (lam + lam.T))
        iterations = 0
        if aligned:
            # the step moves A only (the covariance does not depend on it), and A is well
            # conditioned: its per-tracker sums are one product over all stars
            w_all, k_all = np.concatenate(wts), np.array(k_t)
            tid = np.concatenate([np.full(len(b), j) for j, b in enumerate(body)])
            onehot = (tid[None, :] == np.arange(len(body))[:, None]).astype(np.float64)
        while aligned:
            d = b_all - r_all @ a                                      # d_i = b_i − Aᵀ r_i
            g_t = -(onehot @ (w_all[:, None] * _cross(b_all, d)))      # g_t = Σ w [b]×ᵀ d
            phi = lam_inv @ np.einsum("tij,tj->i", k_all, g_t)         # Λ⁻¹ Σ_t K_t g_t
            a = a @ rotvec_to_matrix(phi)                              # A ← A Exp(φ̂)
            iterations += 1
            if float(np.linalg.norm(phi)) < CONVERGED_RAD or iterations >= MAX_ITERATIONS:
                break
        s_sum = np.zeros((3, 3))
        a_sum = np.zeros((3, 3))
        for b, w, sg, m, k, c in zip(body, wts, cov_ref, m_t, k_t, c_align):
            bx = skew(b)                                               # (m, 3, 3)
            s = np.einsum("i,ikj,ikl,ilm->jm", w**2, bx, sg, bx) if len(b) else np.zeros((3, 3))
            # (K_t = I: the sandwich is s itself; C_t = 0: the term is exactly 0 — same sums)
            s_sum += s if k is eye else k @ s @ k.T                    # K_t S_t K_tᵀ
            if np.any(c != 0.0):
                a_sum += k @ m @ c @ m @ k.T                           # K_t M_t C_t M_t K_tᵀ
        c_stars = _sym(lam_inv @ s_sum @ lam_inv)
        c_align_part = _sym(lam_inv @ a_sum @ lam_inv)
        return AttitudeSolution(matrix_to_quat(a), _sym(c_stars + c_align_part), c_stars,
                                c_align_part, used, iterations)


def rotvec_error_rad(q_est_xyzw: FloatArray, q_true_xyzw: FloatArray) -> FloatArray:
    """``e`` with ``R(q_est) = R(q_true) Exp(e)`` (rad, frame of the attitude), ``(..., 3)``:
    the error whose covariance :class:`AttitudeSolution` states."""
    return quat_to_rotvec(quat_multiply(quat_conjugate(q_true_xyzw), q_est_xyzw))


__all__ = ["AlignmentEstimate", "AttitudeSolution", "FusedAttitude", "TrackerStars",
           "estimate_covariance_rad2", "fuse_attitude", "fuse_exposure",
           "fuse_exposure_reference", "rotvec_error_rad", "wahba_svd"]
