"""Exposure-level estimators of the misalignment θ of one tracker pair ``<ref>-<name>``.

Every estimator has the one interface of :class:`Estimator`: ``update(ctx)`` consumes one matched
exposure of both trackers (an :class:`ExposureContext`) and returns an :class:`ExposureReport`;
it keeps ``theta_rad`` (3,), ``shape_rad2`` (3, 3) and ``feasible_set_vertices_rad`` (N, 3)
(``(0, 3)`` for an estimator without a set). By name (the registry :data:`ESTIMATORS`), its kind,
and what its ``shape_rad2`` is:

* ``hybrid`` (default) — both: GLS centre; the smallest ellipsoid with that centre containing
  every vertex of the exact feasible set (so it contains the truth whenever the bounds hold).
* ``guaranteed`` — set: the minimum-volume ellipsoid (MVEE, within 1 % in volume, certified) of
  the exact feasible set, a polytope (``polytope.py``); its centre is the estimate.
* ``fogel_huang`` — set: the recursive minimal-volume (or -trace) outer ellipsoid of
  ellipsoid ∩ strip, one scalar at a time (Fogel & Huang 1982); also the fallback of the two
  above when a polytope step fails.
* ``paper`` — set: the paper's observer as printed (δ = δ_r + δ_s, the true bound).
* ``paper_tuned`` — set: the paper's observer with δ scaled down (its "few arcsec"; not
  provable).
* ``gls`` — point: generalised LS (pair correlation under ``all``), information form, random-walk
  process model when a drift bound is set; 3-σ covariance ellipsoid.
* ``rls`` — point: scalar Kalman / recursive LS, pairs treated as independent; 3-σ covariance
  ellipsoid.
* ``naive`` — point: mean of the relative attitude from the two attitude quaternions.
* ``wahba`` — point: per-exposure SVD attitude of each tracker, information-weighted mean.

"3-σ covariance ellipsoid": covariance × :data:`COVARIANCE_ELLIPSOID_SCALE` (χ²₃ at 99.73 %);
a confidence region, not a guarantee.

The exact feasible set (:class:`FeasibleSetFilter`, used by ``guaranteed`` and ``hybrid``): the
polytope of every θ consistent with every strip ``|y − h θ| <= δ`` so far (δ = the pair's noise
bound + the linearisation remainder ``½ max_{v ∈ set} |v − θ_lin|²``, exact over the polytope),
intersected with (an outer polyhedron of) the initial ball.

Outliers (misidentified stars) are screened per exposure before the update by
:func:`screen_pairs`: a pair is inconsistent when its strip misses the current set (for the
polytope: ``y − δ > max_v h v`` or ``y + δ < min_v h v``, exact; for an ellipsoid
``|z̃| > δ + σ``); a star most of whose pairs are inconsistent is rejected as a whole; the
remaining inconsistent pairs are rejected one by one. If more than half of an exposure's pairs are
inconsistent, it is not a star but the *set* that is taken to be inconsistent (the truth has
left it, e.g. after a bound was violated): it is inflated (an ellipsoid by :data:`INFLATION_FACTOR`
in radius; a polytope by widening every facet by its radius about its centroid, which about
doubles it) and the test is repeated, up to :data:`MAX_INFLATIONS` times (then the exposure is
not used); every inflation is counted and reported. When the pairs that pass the test together
still empty the polytope, the star whose pairs empty it is rejected: each star's pairs are left
out in turn, and the star whose omission leaves the smallest non-empty set (sum of its extents
along the axes; ties: reference tracker first, lowest index) is rejected; if no single star does
it, the set is inflated as above. The estimator never resets itself silently.

Drift. With ``misalignment_rate_bound_arcsec_s = w > 0`` the truth may move by ``w Δt`` between
exposures: the ellipsoidal observers add the ball of that radius (minimal-trace outer bound,
``ellipsoid.minkowski_sum_ball``), the polytope widens every facet by it (outer bound of the
Minkowski sum, ``polytope.py``), and the point estimators predict their covariance by
:func:`random_walk_covariance`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from . import kernels
from . import observers as obs
from .ellipsoid import (CERTIFICATE_CONSTANTS, minkowski_sum_ball, symmetrize,
                        validate_shape_matrix)
from .measurement import (LINEARIZATION_CONSTANT, NOISE_MODELS, PairMeasurements,
                          as_index_array, as_kernel_array, build_pair_measurements,
                          pair_indices, pair_noise_factor, tangent_covariances, tangent_factors)
from . import mvee as _mvee
from .mvee import MveeResult, max_mahalanobis2, mvee, mvee_centered
from .polytope import KERNEL_MAX_ROWS, MAX_FACETS, EmptySetError, FeasiblePolytope
from .rotations import (matrix_to_quat, quat_conjugate, quat_multiply, quat_to_matrix,
                        quat_to_rotvec, rotvec_to_quat, skew)
from .types import FloatArray, TrackerExposure

CRITERIA: tuple[str, ...] = ("volume", "trace")
"""``ellipsoid_criterion``: the Fogel–Huang observer's minimal-volume or minimal-trace bound."""
COVARIANCE_ELLIPSOID_SCALE: float = 14.156
"""χ²₃ quantile at 0.9973 (the 3-σ level in 3 dof)."""
INFLATION_FACTOR: float = 2.0
"""Radius factor of one inflation of an inconsistent ellipsoid (P × 4)."""
MAX_INFLATIONS: int = 8
PAPER_TUNED_DELTA_FACTOR: float = 0.25
"""``paper_tuned``: δ = this × (δ_r + δ_s) — below the true bound, as the paper's figure needs."""
STAR_REJECT_FRACTION: float = 0.5
"""A star with more than this fraction (and at least 2) of its pairs inconsistent is rejected."""


@dataclass(frozen=True)
class NoiseModel:
    """What an estimator assumes of one tracker's star errors.

    Attributes:
        bound_rad: guaranteed bound on the angular error of one star (rad).
        sigma_rad: 1-σ of the Gaussian part, per tangent axis / per angle (rad).
        model: ``isotropic`` or ``polar_angles`` (see ``measurement.tangent_covariances``).
    """

    bound_rad: float
    sigma_rad: float
    model: str = "isotropic"


@dataclass(frozen=True)
class ExposureContext:
    """One matched exposure of the pair.

    Attributes:
        ref: exposure of ``<ref>`` (P1).
        other: exposure of ``<name>`` (P2), same stamp within the sync tolerance.
        q_nom_xyzw: ``(4,)`` nominal orientation of P2 in P1.
        noise_ref: noise model of ``<ref>``.
        noise_other: noise model of ``<name>``.
        pairing: ``paper`` or ``all``.
        dt_s: time since the previous exposure used (for the process model), s.
    """

    ref: TrackerExposure
    other: TrackerExposure
    q_nom_xyzw: FloatArray
    noise_ref: NoiseModel
    noise_other: NoiseModel
    pairing: str = "all"
    dt_s: float = 0.0


@dataclass
class ExposureReport:
    """What one exposure did to an estimator (the same type for every estimator).

    Attributes:
        pairs_total: pairs the exposure offered.
        pairs_used: pairs that updated the estimate.
        pairs_rejected: ``pairs_total − pairs_used``.
        stars_rejected: stars rejected as a whole (outliers).
        inconsistent_pairs: pairs whose strip missed the set at the first test.
        inflations: inflations of an inconsistent set in this exposure.
        ellipsoid_consistent: False when the set was found inconsistent (and inflated).
        fallback: True when a polytope step failed and the Fogel–Huang update was used instead.
    """

    pairs_total: int = 0
    pairs_used: int = 0
    pairs_rejected: int = 0
    stars_rejected: int = 0
    inconsistent_pairs: int = 0
    inflations: int = 0
    ellipsoid_consistent: bool = True
    fallback: bool = False


@dataclass
class ScreenResult:
    """Outcome of :func:`screen_pairs`."""

    keep: np.ndarray
    rejected_ref_stars: list[int] = field(default_factory=list)
    rejected_other_stars: list[int] = field(default_factory=list)
    inconsistent_after: int = 0


def screen_pairs(meas: PairMeasurements, bad: np.ndarray) -> ScreenResult:
    """Star-level then pair-level rejection of inconsistent pairs (see module doc).

    Args:
        meas: the exposure's pairs.
        bad: ``(n,)`` bool, the pairs whose strip misses the set (or fail the gate).
    """
    bad = np.asarray(bad, dtype=bool)
    res = ScreenResult(keep=~bad)
    if not bad.any():
        return res
    alive = np.ones(meas.count, dtype=bool)
    while True:
        worst, worst_side, worst_count = -1, "", 0
        for side, idx in (("ref", meas.ref_index), ("other", meas.other_index)):
            live_bad = bad & alive
            if not np.any(live_bad):
                continue
            n_bad = np.bincount(idx[live_bad], minlength=int(idx.max()) + 1)
            n_all = np.bincount(idx[alive], minlength=int(idx.max()) + 1)
            frac = np.divide(n_bad, np.maximum(n_all, 1))
            cand = np.flatnonzero((n_bad >= 2) & (frac > STAR_REJECT_FRACTION))
            if cand.size:
                c = int(cand[np.argmax(n_bad[cand])])
                if n_bad[c] > worst_count:
                    worst, worst_side, worst_count = c, side, int(n_bad[c])
        if worst < 0:
            break
        idx = meas.ref_index if worst_side == "ref" else meas.other_index
        alive &= idx != worst
        (res.rejected_ref_stars if worst_side == "ref" else res.rejected_other_stars).append(worst)
    res.inconsistent_after = int(np.count_nonzero(bad & alive))
    res.keep = alive & ~bad
    return res


_ZERO_WEIGHT: FloatArray = np.zeros(1)
"""The weight of a new vertex in :meth:`_PolytopeEstimator._warm_weights`."""
NO_VERTICES: FloatArray = np.zeros((0, 3))
"""``(0, 3)``: the ``feasible_set_vertices_rad`` of an estimator without a polytope."""


class Estimator:
    """Base class: state ``theta_rad`` (3,), ``shape_rad2`` (3, 3); see the module table.

    Class attributes: ``name`` (the registry key), ``kind`` (``set``, ``point`` or ``both``),
    ``guaranteed`` (whether ``shape_rad2`` is meant to contain the truth), ``uses_pairs``
    (whether the estimate comes from the star pairs; ``naive`` and ``wahba`` do not).
    """

    name: ClassVar[str] = "base"
    kind: ClassVar[str] = "point"
    guaranteed: ClassVar[bool] = False
    uses_pairs: ClassVar[bool] = True
    #: ``(theta_rad, shape_rad2)``: the very arrays of an update's published state when the
    #: update proved them to pass the engine's checks (finite θ̂, ``validate_shape_matrix``'s
    #: plain-float acceptance of P: the hybrid's compiled call, ``_exposure_c``); ``None``
    #: otherwise. The engine reads it once (and clears it), and skips its checks only when
    #: both are the arrays published (identity): any other path or estimator is checked.
    certified_state: tuple[FloatArray, FloatArray] | None = None

    @property
    def estimate_covariance_rad2(self) -> FloatArray:
        """``(3, 3)`` covariance of ``theta_rad`` (rad²) for users of the estimate (the fused
        attitude): ``shape_rad2`` read as the 3-σ region, ``P / COVARIANCE_ELLIPSOID_SCALE``
        (a point estimator's own covariance, since its P is that scaled). The hybrid overrides
        it with the covariance of its GLS centre: its P is a guarantee, not a spread."""
        cov: FloatArray = self.shape_rad2 / COVARIANCE_ELLIPSOID_SCALE
        return cov

    def __init__(self, initial_radius_rad: float, process_rate_rad_s: float = 0.0,
                 criterion: str = "volume") -> None:
        if not initial_radius_rad > 0.0:
            raise ValueError(f"initial radius must be > 0 rad, got {initial_radius_rad!r}")
        if not process_rate_rad_s >= 0.0:
            raise ValueError(f"process rate must be >= 0 rad/s, got {process_rate_rad_s!r}")
        if criterion not in CRITERIA:
            raise ValueError(f"Expected criterion one of {CRITERIA}, got {criterion!r}.")
        self.initial_radius_rad = float(initial_radius_rad)
        self.process_rate_rad_s = float(process_rate_rad_s)
        self.criterion = criterion
        self.reset()

    def reset(self) -> None:
        """Back to ``θ̂ = 0``, ``P = r² I``."""
        self.theta_rad: FloatArray = np.zeros(3)
        self.shape_rad2: FloatArray = self.initial_radius_rad**2 * np.eye(3)

    @property
    def feasible_set_vertices_rad(self) -> FloatArray:
        """``(N, 3)`` vertices of the exact feasible set (rad); ``(0, 3)`` without one."""
        return NO_VERTICES

    def linearization_point(self) -> FloatArray:
        """Where the exposure's pairs are linearised (the estimator's own centre)."""
        return self.theta_rad

    def update(self, ctx: ExposureContext) -> ExposureReport:
        """Process one exposure."""
        raise NotImplementedError

    # -- persistence -------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """JSON-able state."""
        return {"estimator": self.name, "theta_rad": self.theta_rad.tolist(),
                "shape_rad2": self.shape_rad2.tolist()}

    def _check_estimator_name(self, d: dict[str, Any]) -> None:
        if d.get("estimator") != self.name:
            raise ValueError(f"state is for estimator {d.get('estimator')!r}, not {self.name!r}")

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; raises ``ValueError`` when it does not fit."""
        self._check_estimator_name(d)
        theta = np.asarray(d["theta_rad"], dtype=np.float64)
        shape = np.asarray(d["shape_rad2"], dtype=np.float64)
        if theta.shape != (3,) or not np.all(np.isfinite(theta)):
            raise ValueError("state theta_rad must be 3 finite numbers")
        self.theta_rad = theta
        self.shape_rad2 = validate_shape_matrix(shape, "shape_rad2")

    # -- rollback (the engine's, per exposure) -----------------------------------------------
    def snapshot(self) -> Any:
        """An opaque copy of the state for :meth:`restore` (the engine takes one before every
        update, to roll back a failed one). Default: :meth:`state_dict`. An estimator whose
        state arrays are only ever replaced, never written in place, overrides it with the
        references themselves (no conversion per exposure)."""
        return self.state_dict()

    def restore(self, snap: Any) -> None:
        """Back to the state of :meth:`snapshot` ``snap``."""
        self.load_state_dict(snap)


def _measurements(ctx: ExposureContext, theta_lin: FloatArray) -> PairMeasurements:
    return build_pair_measurements(
        ctx.ref.stars, ctx.other.stars, ctx.q_nom_xyzw, theta_lin,
        ctx.noise_ref.bound_rad, ctx.noise_other.bound_rad, ctx.pairing)


StepResult = tuple[list[float], list[list[float]], str]


class SetMembershipEstimator(Estimator):
    """Common exposure loop of the ellipsoidal observers (``fogel_huang``, ``paper``)."""

    kind = "set"
    guaranteed = True

    def _delta(self, meas: PairMeasurements, ctx: ExposureContext) -> FloatArray:
        return meas.noise_bound

    def _step(self, theta: list[float], p: list[list[float]], h: list[float], y: float,
              delta: float, mu: float) -> StepResult:  # pragma: no cover - overridden
        raise NotImplementedError

    #: whether the linearisation remainder is added to δ (needed for the guarantee)
    add_remainder = True

    def update(self, ctx: ExposureContext) -> ExposureReport:
        if self.process_rate_rad_s > 0.0 and ctx.dt_s > 0.0:
            self.shape_rad2 = minkowski_sum_ball(self.shape_rad2,
                                                 self.process_rate_rad_s * ctx.dt_s)
        theta_lin = self.theta_rad.copy()
        meas = _measurements(ctx, theta_lin)
        report = ExposureReport(pairs_total=meas.count)
        if meas.count == 0:
            return report
        delta0 = self._delta(meas, ctx)
        y = meas.linear_measurement
        screen = None
        for _ in range(MAX_INFLATIONS + 1):
            remainder = (LINEARIZATION_CONSTANT * float(np.linalg.eigvalsh(self.shape_rad2)[-1])
                         if self.add_remainder else 0.0)
            sigma = np.sqrt(np.maximum(
                np.einsum("ij,jk,ik->i", meas.h, self.shape_rad2, meas.h), 0))
            e = y - meas.h @ self.theta_rad
            bad = np.abs(e) > (delta0 + remainder + sigma) * (1.0 + obs.CONSISTENCY_RTOL)
            report.inconsistent_pairs = int(np.count_nonzero(bad))
            if report.inconsistent_pairs * 2 <= meas.count:
                screen = screen_pairs(meas, bad)
                break
            self.shape_rad2 = self.shape_rad2 * INFLATION_FACTOR**2
            report.inflations += 1
            report.ellipsoid_consistent = False
        if screen is None:  # still inconsistent after MAX_INFLATIONS: use nothing of this exposure
            screen = ScreenResult(keep=np.zeros(meas.count, dtype=bool))
        report.stars_rejected = len(screen.rejected_ref_stars) + len(screen.rejected_other_stars)
        theta, p = self.theta_rad.tolist(), symmetrize(self.shape_rad2).tolist()
        t0, t1, t2 = theta_lin.tolist()
        hs, ys, ds, mus = meas.h.tolist(), y.tolist(), delta0.tolist(), meas.h_error_bound.tolist()
        c_lin = LINEARIZATION_CONSTANT if self.add_remainder else 0.0
        used = 0
        for idx in np.flatnonzero(screen.keep).tolist():
            # the set still contains the truth, so |θ − θ_lin| <= sqrt(λmax P) + |θ̂ − θ_lin|;
            # λmax <= the largest absolute row sum (Gershgorin), cheap and tight for P0 = r² I
            (a0, a1, a2), (_, b1, b2), (_, _, c2) = p
            rad = (max(abs(a0) + abs(a1) + abs(a2), abs(a1) + abs(b1) + abs(b2),
                       abs(a2) + abs(b2) + abs(c2)) ** 0.5
                   + ((theta[0] - t0) ** 2 + (theta[1] - t1) ** 2 + (theta[2] - t2) ** 2) ** 0.5)
            theta, p, status = self._step(theta, p, hs[idx], ys[idx], ds[idx] + c_lin * rad * rad,
                                          mus[idx])
            if status == obs.INCONSISTENT:
                screen.keep[idx] = False
            else:
                used += 1
        self.theta_rad, self.shape_rad2 = np.array(theta), np.array(p)
        report.pairs_used = used
        report.pairs_rejected = meas.count - used
        return report


class FogelHuangObserver(SetMembershipEstimator):
    """Minimal-volume (or minimal-trace) outer ellipsoid of E ∩ strip, per scalar."""

    name = "fogel_huang"

    def _step(self, theta: list[float], p: list[list[float]], h: list[float], y: float,
              delta: float, mu: float) -> StepResult:
        if self.criterion == "volume":
            return obs.guaranteed_step(theta, p, h, y, delta)
        t, q, status = obs.guaranteed_update(np.array(theta), np.array(p), np.array(h), y, delta,
                                             self.criterion)
        return t.tolist(), q.tolist(), status


class PaperObserver(SetMembershipEstimator):
    """The paper's regularised observer with δ = δ_r + δ_s (the corrected worst case of |δz|)."""

    name = "paper"
    delta_factor = 1.0

    def _delta(self, meas: PairMeasurements, ctx: ExposureContext) -> FloatArray:
        d = ctx.noise_ref.bound_rad + ctx.noise_other.bound_rad
        return np.full(meas.count, self.delta_factor * d)

    def _step(self, theta: list[float], p: list[list[float]], h: list[float], y: float,
              delta: float, mu: float) -> StepResult:
        t, q, status = obs.paper_update(np.array(theta), np.array(p), np.array(h), y, delta, mu)
        return t.tolist(), q.tolist(), status


class PaperTunedObserver(PaperObserver):
    """The paper's observer with δ = PAPER_TUNED_DELTA_FACTOR (δ_r + δ_s): fast, not provable."""

    name = "paper_tuned"
    guaranteed = False
    delta_factor = PAPER_TUNED_DELTA_FACTOR
    add_remainder = False  # as printed: δ is the only tuning constant


def _noise_model_code(model: str) -> int:
    """The compiled kernel's code of a noise model: its index in ``NOISE_MODELS`` (0 isotropic,
    1 polar_angles, as ``_pairs_c.c`` reads it; ``ValueError`` for an unknown one, as
    :func:`~.measurement.tangent_factors`)."""
    if model not in NOISE_MODELS:
        raise ValueError(f"Expected noise model 'isotropic' or 'polar_angles', got {model!r}.")
    return NOISE_MODELS.index(model)


PAIR_COVARIANCE_MIN_PIVOT: float = 1e-10
""":func:`_pair_information` solves with ``C = F Fᵀ`` itself when every pivot² of its Cholesky
factor exceeds this × its largest diagonal element (well conditioned, so ``C⁺ = C⁻¹``)."""


def _whitened(f: FloatArray, rhs: FloatArray) -> FloatArray | None:
    """``L⁻¹ rhs`` ``(n, k)`` with ``C = F Fᵀ = L Lᵀ`` (``f`` ``(n, N)``, ``n <= N``), or
    ``None`` when ``C`` is not well conditioned (:data:`PAIR_COVARIANCE_MIN_PIVOT`)."""
    c = f @ f.T
    try:
        low = np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        return None
    pivot_min, diag_max = float(np.min(np.diag(low))), float(np.max(np.diag(c)))
    if not pivot_min * pivot_min > PAIR_COVARIANCE_MIN_PIVOT * diag_max:
        return None
    # numpy's LU solve of the triangular L (backward stable, cond(L) = sqrt(cond(C))), not
    # scipy's solve_triangular: measured at ~7 ms a call on the shared development machine
    z: FloatArray = np.linalg.solve(low, rhs)
    return z


def _pair_information(ctx: ExposureContext, meas: PairMeasurements
                      ) -> tuple[FloatArray, FloatArray]:
    """``(Hᵀ C⁺ H, Hᵀ C⁺ y)`` with ``C = F Fᵀ`` the pair-noise covariance.

    When there are no more pairs than star-error components (``n <= 2(m1+m2)``: always under
    ``paper`` pairing, whose ``C`` is diagonal) and ``C`` is well conditioned, ``C⁺ = C⁻¹``
    and the information is ``Z_hᵀ Z_h`` with ``Z = L⁻¹ [H, y]``, ``C = L Lᵀ`` (:func:`_whitened`):
    exact to ``~ cond(C) u``. Measured against a long-double evaluation (400 random exposures,
    234 of them with ``n <= 2(m1+m2)``, and 100 of the paper scenario under ``paper``): at most
    1.2e-12 relative (at ``cond(C) = 2e6``; median 2e-16; 4e-16 on the paper scenario), where
    the ``G`` route below errs by up to 3.6e-6 (median 4e-8; 2.3e-7 on the paper scenario).

    Otherwise (``all`` pairing with more pairs than components: ``C`` is singular),
    for vectors in the range of ``F`` ``(n, 2(m1+m2))`` (``H`` is: a rigid rotation of the P1
    stars mimics θ) ``C⁺ = F (G⁺)² Fᵀ``, ``G = Fᵀ F``, computed as ``F (G + εI)⁻² Fᵀ`` (the
    same within ``ε/σ²`` relative on that range): two solves of a 2(m1+m2)-square system (one
    LU) instead of an SVD of ``F``.

    ``G`` is singular for every geometry: a common rotation of all stars (``δr = ω × r̃``,
    ``δs = ω × ŝ``) leaves every ``r̃·ŝ`` unchanged, so ``F`` has a null space of dimension 3
    at least (rank 27 of 30 on the paper scenario under ``all``, 5 of 30 under ``paper``).
    ``Fᵀ [H, y]`` has no component there in exact arithmetic, but its rounding has one, which
    the solve divides by ``ε``: the result carries a relative rounding floor of order
    ``(u κ)²`` (``κ ≈ 1e12``, the condition number of ``G + εI``); observed about 1e-9 per
    exposure under ``all`` (test/test_kernel_pairs.py).

    Compiled (``core/csrc/_pairs_c.c`` ``information()``): the same two routes and the same
    choice between them; ``C`` (its entries from the 4 nonzeros of each row of ``F``: pairs
    correlate through a shared star) or ``G`` and ``Fᵀ [H, y]`` accumulated from them, Cholesky
    solves (``G + εI`` is SPD); when that factorisation breaks down the numpy code below runs.
    """
    _c = kernels.get("pairs_c")
    if _c is not None:
        info, vec = np.empty((3, 3)), np.empty(3)
        c64, i64 = as_kernel_array, as_index_array
        status = _c.information(
            c64(ctx.ref.stars.measured_unit), c64(ctx.other.stars.measured_unit),
            c64(ctx.q_nom_xyzw), c64(meas.theta_lin_rad),
            float(ctx.noise_ref.sigma_rad), _noise_model_code(ctx.noise_ref.model),
            float(ctx.noise_other.sigma_rad), _noise_model_code(ctx.noise_other.model),
            i64(meas.ref_index), i64(meas.other_index), c64(meas.r_meas), c64(meas.s_hat),
            c64(meas.h), c64(meas.linear_measurement), info, vec)
        if status == 0:
            return info, vec
    return _pair_information_reference(ctx, meas)


def _pair_information_reference(ctx: ExposureContext, meas: PairMeasurements
                                ) -> tuple[FloatArray, FloatArray]:
    """:func:`_pair_information` in numpy (the reference of ``_pairs_c.information``, and
    what runs when it declines)."""
    rot = quat_to_matrix(quat_multiply(rotvec_to_quat(meas.theta_lin_rad), ctx.q_nom_xyzw))
    l_r = tangent_factors(ctx.ref.stars.measured_unit, ctx.noise_ref.sigma_rad,
                          ctx.noise_ref.model)
    l_s = rot @ tangent_factors(ctx.other.stars.measured_unit, ctx.noise_other.sigma_rad,
                                ctx.noise_other.model)
    f = pair_noise_factor(meas, l_r, l_s, ctx.ref.stars.count, ctx.other.stars.count)
    hy = np.column_stack([meas.h, meas.linear_measurement])
    if 0 < f.shape[0] <= f.shape[1]:
        z = _whitened(f, hy)
        if z is not None:
            zh, zy = z[:, :3], z[:, 3]
            return zh.T @ zh, zh.T @ zy
    g = f.T @ f
    g[np.diag_indices(len(g))] += 1e-12 * float(np.trace(g)) / len(g)   # = g + ε I, no eye
    a = f.T @ hy                                                   # [Fᵀ H, Fᵀ y]
    try:
        x = np.linalg.solve(g, a)
    except np.linalg.LinAlgError:
        x = np.linalg.pinv(g, hermitian=True) @ a
    hx, yx = x[:, :3], x[:, 3]
    return hx.T @ hx, hx.T @ yx


def _gate(meas: PairMeasurements, theta: FloatArray, p_cov: FloatArray, ctx: ExposureContext,
          n_sigma: float = 6.0) -> NDArray[np.bool_]:
    """Pairs whose innovation exceeds ``n_sigma`` of its predicted std, or the worst-case bound
    plus that of the estimate (the point estimators' outlier test)."""
    e = meas.linear_measurement - meas.h @ theta
    spread = np.sqrt(np.einsum("ij,jk,ik->i", meas.h, p_cov, meas.h))
    return np.asarray(np.abs(e) > meas.noise_bound + n_sigma * spread)


def random_walk_covariance(cov_rad2: FloatArray, step_rad: float) -> FloatArray:
    """Predicted covariance ``(√C + s I)²`` ``(3, 3)`` over a step in which θ moves ``<= s``.

    The random walk of the point estimators under a drift bound ``w`` (``s = w Δt``): its
    process noise ``Q = 2 s √C + s² I`` grows the 1-σ ellipsoid's semi-axes by exactly ``s``
    (the worst-case motion) per step, so the estimate's memory is set by the data: in steady
    state ``σ³ ≈ 2 s σ_m²`` per axis (``σ_m`` the one-exposure std), an averaging window of
    ``σ_m²/σ²`` exposures, and the lag ``w × window`` stays of the order of ``σ``. Sizing ``Q``
    as ``s² I`` instead (a random step of the worst-case size) makes the window ``σ_m / s``
    exposures, hundreds of seconds at arcsec-per-orbit rates: the estimate lags the truth by more
    than its own spread.
    """
    if not step_rad > 0.0:
        return cov_rad2
    lam, vec = np.linalg.eigh(symmetrize(cov_rad2))
    root = (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T            # √C
    grown = root + step_rad * np.eye(3)
    return symmetrize(grown @ grown)


class GlsEstimator(Estimator):
    """Generalised least squares in information form (relinearised each exposure).

    ``Λ = P0⁻¹ + Σ_k H̃_kᵀ H̃_k``, ``η = Σ_k H̃_kᵀ ỹ_k``, ``θ̂ = Λ⁻¹ η``, with ``H̃, ỹ`` whitened
    by the exposure's pair-noise covariance (correlated under ``all``; pseudo-inverse, since its
    rank is at most ``2 (m1 + m2)``). With a drift bound, :meth:`predict` first replaces
    ``Λ⁻¹`` by :func:`random_walk_covariance` (then ``η = Λ θ̂``): a random-walk Kalman filter.

    ``update(ctx)`` = :meth:`predict` + its own screening (:func:`_gate`) + :meth:`assimilate`;
    the hybrid calls :meth:`predict` and :meth:`assimilate` with the pairs its set kept.
    """

    name = "gls"

    def reset(self) -> None:
        super().reset()
        self.information = np.eye(3) / self.initial_radius_rad**2
        self.info_vector = np.zeros(3)
        self._covariance_of: tuple[FloatArray, FloatArray] | None = None   # (Λ, Λ⁻¹)

    @property
    def covariance_rad2(self) -> FloatArray:
        """``Λ⁻¹`` (rad²), a new array. Inverted once per ``information`` array (an update
        replaces that array, never writes it in place; the hybrid's ellipsoid and the fused
        attitude both ask for it after every exposure)."""
        info = self.information
        cached = self._covariance_of
        if cached is None or cached[0] is not info:
            cached = (info, np.asarray(np.linalg.inv(info), dtype=np.float64))
            self._covariance_of = cached
        return cached[1].copy()

    def predict(self, dt_s: float) -> None:
        """Process model over ``dt_s``: the random walk of :func:`random_walk_covariance`."""
        if self.process_rate_rad_s > 0.0 and dt_s > 0.0:
            cov = random_walk_covariance(self.covariance_rad2, self.process_rate_rad_s * dt_s)
            self.information = symmetrize(np.asarray(np.linalg.inv(cov), dtype=np.float64))
            self.info_vector = self.information @ self.theta_rad
            self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * cov

    def assimilate(self, ctx: ExposureContext, meas: PairMeasurements,
                   keep: NDArray[np.bool_]) -> int:
        """Add the information of the pairs ``meas`` where ``keep``; returns their count.

        Compiled (``_pairs_c.gls_assimilate``): the update, the solve and the inverse below in
        one call, the same numbers (it reproduces numpy's 3 × 3 LAPACK rounding; a singular
        information goes to the numpy code, which raises)."""
        sub = meas.subset(keep)
        if sub.count:
            self._add_information(*_pair_information(ctx, sub))
        else:
            self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * self.covariance_rad2
        return sub.count

    def _add_information(self, info: FloatArray, vec: FloatArray) -> None:
        """:meth:`assimilate` of one exposure's information ``(Hᵀ C⁺ H, Hᵀ C⁺ y)`` (3, 3), (3,)."""
        _c = kernels.get("pairs_c")
        if _c is not None:
            lam, eta, theta = np.empty((3, 3)), np.empty(3), np.empty(3)
            cov, shape = np.empty((3, 3)), np.empty((3, 3))
            if _c.gls_assimilate(as_kernel_array(self.information),
                                 as_kernel_array(self.info_vector),
                                 as_kernel_array(info), as_kernel_array(vec),
                                 COVARIANCE_ELLIPSOID_SCALE, lam, eta, theta, cov,
                                 shape) == 0:
                self.information, self.info_vector, self.theta_rad = lam, eta, theta
                self._covariance_of = (lam, cov)
                self.shape_rad2 = shape
                return
        self.information = symmetrize(self.information + info)
        self.info_vector = self.info_vector + vec
        self.theta_rad = np.asarray(np.linalg.solve(self.information, self.info_vector),
                                    dtype=np.float64)
        self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * self.covariance_rad2

    def update(self, ctx: ExposureContext) -> ExposureReport:
        self.predict(ctx.dt_s)
        meas = _measurements(ctx, self.linearization_point())
        report = ExposureReport(pairs_total=meas.count)
        if meas.count == 0:
            return report
        screen = screen_pairs(meas, _gate(meas, self.theta_rad, self.covariance_rad2, ctx))
        report.stars_rejected = len(screen.rejected_ref_stars) + len(screen.rejected_other_stars)
        report.pairs_used = self.assimilate(ctx, meas, screen.keep)
        report.pairs_rejected = meas.count - report.pairs_used
        return report

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d["information"] = self.information.tolist()
        d["info_vector"] = self.info_vector.tolist()
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        info = np.asarray(d["information"], dtype=np.float64)
        self.information = validate_shape_matrix(info, "information")
        self.info_vector = np.asarray(d["info_vector"], dtype=np.float64).reshape(3)

    _SNAPSHOT = ("theta_rad", "shape_rad2", "information", "info_vector")

    def snapshot(self) -> Any:
        """The state arrays themselves (each update replaces them, none is written in place),
        in the order of ``_SNAPSHOT``."""
        return (self.theta_rad, self.shape_rad2, self.information, self.info_vector)

    def restore(self, snap: Any) -> None:
        for k, v in zip(self._SNAPSHOT, snap):
            setattr(self, k, v)


class RlsEstimator(Estimator):
    """Recursive least squares / scalar Kalman filter, pairs taken as independent.

    Per pair: ``S = h P hᵀ + R_l``, ``K = P hᵀ / S``, ``θ̂ += K (y − h θ̂)``,
    ``P = (I − K h) P (I − K h)ᵀ + K R_l Kᵀ`` (Joseph form: stays SPD for any gain),
    ``R_l = C_ll`` the pair's own noise variance (correlations ignored — that is the point of the
    baseline).
    """

    name = "rls"

    def reset(self) -> None:
        super().reset()
        self.covariance_rad2 = self.initial_radius_rad**2 * np.eye(3)

    def update(self, ctx: ExposureContext) -> ExposureReport:
        if self.process_rate_rad_s > 0.0 and ctx.dt_s > 0.0:
            self.covariance_rad2 = random_walk_covariance(self.covariance_rad2,
                                                          self.process_rate_rad_s * ctx.dt_s)
        meas = _measurements(ctx, self.theta_rad)
        report = ExposureReport(pairs_total=meas.count)
        if meas.count == 0:
            return report
        screen = screen_pairs(meas, _gate(meas, self.theta_rad, self.covariance_rad2, ctx))
        report.stars_rejected = len(screen.rejected_ref_stars) + len(screen.rejected_other_stars)
        sub = meas.subset(screen.keep)
        rot = quat_to_matrix(quat_multiply(rotvec_to_quat(sub.theta_lin_rad), ctx.q_nom_xyzw))
        cov_r = tangent_covariances(ctx.ref.stars.measured_unit, ctx.noise_ref.sigma_rad,
                                    ctx.noise_ref.model)
        cov_s = rot @ tangent_covariances(ctx.other.stars.measured_unit, ctx.noise_other.sigma_rad,
                                          ctx.noise_other.model) @ rot.T
        r_var = (np.einsum("ni,nij,nj->n", sub.s_hat, cov_r[sub.ref_index], sub.s_hat)
                 + np.einsum("ni,nij,nj->n", sub.r_meas, cov_s[sub.other_index], sub.r_meas))
        y = sub.linear_measurement
        theta, p = self.theta_rad, self.covariance_rad2
        eye = np.eye(3)
        for idx in range(sub.count):
            h = sub.h[idx]
            ph = p @ h
            s = float(h @ ph) + float(r_var[idx])
            k = ph / s
            theta = theta + k * float(y[idx] - h @ theta)
            a = eye - np.outer(k, h)
            p = symmetrize(a @ p @ a.T + float(r_var[idx]) * np.outer(k, k))
        self.theta_rad, self.covariance_rad2 = theta, p
        self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * p
        report.pairs_used = sub.count
        report.pairs_rejected = meas.count - sub.count
        return report

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d["covariance_rad2"] = self.covariance_rad2.tolist()
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        self.covariance_rad2 = validate_shape_matrix(np.asarray(d["covariance_rad2"]),
                                                     "covariance_rad2")


@dataclass
class SetAssimilation:
    """What :meth:`FeasibleSetFilter.assimilate` did with one exposure's pairs.

    Attributes:
        report: the counts (see :class:`ExposureReport`).
        keep: ``(n,)`` bool, the pairs whose strips were intersected (the point estimate of the
            hybrid takes the same pairs).
        changed: whether the polytope changed (so its ellipsoid must be recomputed).
        halfspace_rows: ``(2k, 3)`` the rows ``a`` of the half-spaces ``a θ <= b`` intersected
            (the kept pairs' strips; empty when none).
        halfspace_offsets: ``(2k,)`` their ``b`` (rad).
    """

    report: ExposureReport
    keep: NDArray[np.bool_]
    changed: bool
    halfspace_rows: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    halfspace_offsets: FloatArray = field(default_factory=lambda: np.zeros(0))


def _strip_halfspaces(meas: PairMeasurements, delta: FloatArray, keep: NDArray[np.bool_]
                      ) -> tuple[FloatArray, FloatArray]:
    """Rows ``(2k, 3)`` and offsets ``(2k,)`` of ``|y − h θ| <= δ`` for the kept pairs:
    ``h θ <= y + δ`` and ``−h θ <= −(y − δ)``."""
    h, y, d = meas.h[keep], meas.linear_measurement[keep], delta[keep]
    return np.vstack([h, -h]), np.concatenate([y + d, d - y])


def _extent(poly: FeasiblePolytope) -> float:
    """Sum of the set's extents along the axes (rad): the size used to compare candidates."""
    return float(np.sum(np.ptp(poly.vertices, axis=0)))


class FeasibleSetFilter:
    """The exact recursive feasible set of θ (a :class:`~.polytope.FeasiblePolytope`) of one
    pair, with the outlier rule of the module doc. A component of ``guaranteed`` and ``hybrid``
    (not an estimator by itself: it has no centre of its own)."""

    def __init__(self, initial_radius_rad: float, process_rate_rad_s: float = 0.0) -> None:
        self.initial_radius_rad = float(initial_radius_rad)
        self.process_rate_rad_s = float(process_rate_rad_s)
        self.reset()

    def reset(self) -> None:
        """Back to the outer polyhedron of the initial ball ``|θ| <= r``."""
        self.polytope = FeasiblePolytope.ball(np.zeros(3), self.initial_radius_rad)

    def predict(self, dt_s: float) -> bool:
        """Drift: widen every facet by ``w Δt``; returns whether the set changed."""
        if self.process_rate_rad_s > 0.0 and dt_s > 0.0:
            self.polytope = self.polytope.widened(self.process_rate_rad_s * dt_s)
            return True
        return False

    def _inflate(self) -> None:
        poly = self.polytope
        self.polytope = poly.widened(poly.radius_about(poly.centroid()))

    def _consistency(self, meas: PairMeasurements) -> tuple[
            FloatArray, NDArray[np.bool_], tuple[FloatArray, FloatArray] | None]:
        """``(δ, bad, strips)``: the strips' half-widths with the remainder over the current set,
        which strips miss it, and (compiled only, else ``None``) the half-spaces of all the
        strips as :func:`_strip_halfspaces` gives them (``_pairs_c.strips``: the same
        elementwise operations in one call, bit-identical)."""
        rad = self.polytope.radius_about(meas.theta_lin_rad)
        lin_term = LINEARIZATION_CONSTANT * rad * rad
        lo, hi = self.polytope.support_range(meas.h)
        y = meas.linear_measurement
        _c = kernels.get("pairs_c")
        if _c is not None:
            n = meas.count
            delta, bad = np.empty(n), np.empty(n, dtype=bool)
            rows, offsets = np.empty((2 * n, 3)), np.empty(2 * n)
            _c.strips(as_kernel_array(meas.h), as_kernel_array(y),
                      as_kernel_array(meas.noise_bound), as_kernel_array(lo),
                      as_kernel_array(hi), lin_term,
                      obs.CONSISTENCY_RTOL, delta, bad, rows, offsets)
            return delta, bad, (rows, offsets)
        delta = meas.noise_bound + lin_term
        slack = obs.CONSISTENCY_RTOL * (delta + 0.5 * (hi - lo))
        return delta, np.asarray((y - delta - hi > slack) | (lo - y - delta > slack)), None

    def assimilate(self, meas: PairMeasurements) -> SetAssimilation:
        """Screen the exposure's pairs against the set, then intersect their strips."""
        report = ExposureReport(pairs_total=meas.count)
        if meas.count == 0:
            return SetAssimilation(report, np.zeros(0, dtype=bool), False)
        start = self.polytope
        first = self._consistency(meas)
        delta, bad, all_strips = first
        n_bad = int(np.count_nonzero(bad))
        if n_bad == 0 and all_strips is not None:
            # The usual exposure, the first attempt of the loop below without its machinery:
            # no strip misses the set, so screen_pairs keeps every pair and rejects no star (its
            # early return) and the half-spaces are all_strips; when their intersection is not
            # empty that is the loop's result (else the loop takes over, from the same `first`).
            try:
                poly = start.intersect(*all_strips)
            except EmptySetError:
                poly = None
            if poly is not None:
                self.polytope = poly
                return SetAssimilation(ExposureReport(pairs_total=meas.count,
                                                      pairs_used=meas.count),
                                       ~bad, poly is not start, *all_strips)
        keep = np.zeros(meas.count, dtype=bool)
        strips: tuple[FloatArray, FloatArray] | None = None
        for attempt in range(MAX_INFLATIONS + 1):
            # (the first attempt's consistency is `first`: the set has not changed since)
            delta, bad, all_strips = first if attempt == 0 else self._consistency(meas)
            n_bad = int(np.count_nonzero(bad))
            if attempt == 0:
                report.inconsistent_pairs = n_bad
            if n_bad * 2 <= meas.count:
                screen = screen_pairs(meas, bad)
                result = self._intersect_rejecting_stars(meas, delta, screen,
                                                         all_strips if n_bad == 0 else None)
                if result is not None:
                    self.polytope, keep, stars, strips = result
                    report.stars_rejected = stars
                    break
            if attempt == MAX_INFLATIONS:
                keep = np.zeros(meas.count, dtype=bool)   # still inconsistent: use nothing
                break
            self._inflate()
            report.inflations += 1
            report.ellipsoid_consistent = False
        report.pairs_used = int(np.count_nonzero(keep))
        report.pairs_rejected = meas.count - report.pairs_used
        rows, offsets = _strip_halfspaces(meas, delta, keep) if strips is None else strips
        return SetAssimilation(report, keep, self.polytope is not start, rows, offsets)

    def _intersect_rejecting_stars(self, meas: PairMeasurements, delta: FloatArray,
                                   screen: ScreenResult,
                                   all_strips: tuple[FloatArray, FloatArray] | None = None
                                   ) -> tuple[FeasiblePolytope, NDArray[np.bool_], int,
                                              tuple[FloatArray, FloatArray] | None] | None:
        """The set ∩ the kept strips; when that is empty, without the one star whose pairs
        empty it (module doc). ``None``: no single star explains it (the caller inflates).
        The last item: the half-spaces intersected (``None`` when a star was rejected).
        ``all_strips``: the half-spaces of every pair when the caller has them and every pair
        is kept (``_strip_halfspaces(meas, delta, all true)``)."""
        keep = screen.keep.copy()
        stars = len(screen.rejected_ref_stars) + len(screen.rejected_other_stars)
        strips = all_strips if all_strips is not None else _strip_halfspaces(meas, delta, keep)
        try:
            return self.polytope.intersect(*strips), keep, stars, strips
        except EmptySetError:
            pass
        best: tuple[float, FeasiblePolytope, NDArray[np.bool_]] | None = None
        for index in (meas.ref_index, meas.other_index):
            for star in np.unique(index[keep]).tolist():
                trial = keep & (index != star)
                try:
                    poly = self.polytope.intersect(*_strip_halfspaces(meas, delta, trial))
                except EmptySetError:
                    continue
                size = _extent(poly)
                if best is None or size < best[0]:
                    best = (size, poly, trial)
        if best is None:
            return None
        return best[1], best[2], stars + 1, None

    def state_dict(self) -> dict[str, Any]:
        """JSON-able: the polytope."""
        return self.polytope.state_dict()

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (``ValueError`` when it does not fit)."""
        self.polytope = FeasiblePolytope.from_state_dict(d)


class _PolytopeEstimator(Estimator):
    """Common part of ``guaranteed`` and ``hybrid``: the feasible set, the warm start of the
    ellipsoid fit, and the Fogel–Huang fallback."""

    kind = "set"
    guaranteed = True

    def reset(self) -> None:
        super().reset()
        self.feasible = FeasibleSetFilter(self.initial_radius_rad, self.process_rate_rad_s)
        self.fit_vertices: FloatArray = NO_VERTICES
        self.fit_weights: FloatArray = np.zeros(0)

    @property
    def feasible_set_vertices_rad(self) -> FloatArray:
        return self.feasible.polytope.vertices

    def _warm_weights(self) -> FloatArray:
        """Warm start of the ellipsoid fit: the previous fit's dual weights on the vertices that
        survived (exact rows; new vertices start at 0); when too little of that weight survives,
        weights ``∝ m_i⁸`` from the vertices' Mahalanobis² ``m_i`` in the published ellipsoid
        (the points on its boundary carry the optimum).

        The survivors are known without comparing rows when the set is the fitted one itself,
        or was clipped out of it (its ``source`` gives each vertex's row there); byte
        matching (:func:`_match_weights`, the same weights on a set of distinct rows) otherwise."""
        poly = self.feasible.polytope
        v = poly.vertices
        prev_v, prev_w = self.fit_vertices, self.fit_weights
        if len(prev_w) != len(prev_v) or len(prev_v) == 0:
            w = np.zeros(len(v))
        elif v is prev_v:
            w = prev_w
        elif poly.source is not None and poly.source[0] is prev_v:
            # prev_w[row] for a carried-over vertex, 0 for a new one (row −1: the appended 0)
            w = np.concatenate((prev_w, _ZERO_WEIGHT))[poly.source[1]]
        else:
            w = _match_weights(v, prev_v, prev_w)
        # w.sum() without the method's Python wrapper (numpy's _methods._sum): the same
        # reduction, np.add.reduce over the whole 1-D array, so the same bits
        if np.add.reduce(w, axis=None) >= WARM_START_MIN_WEIGHT:
            return w
        d = v - self.theta_rad
        m = np.einsum("ij,ij->i", d, np.linalg.solve(self.shape_rad2, d.T).T)
        return np.asarray(m**8, dtype=np.float64)

    def _predict_set(self, dt_s: float) -> bool:
        """Widen the set for drift; the fit's vertices follow when the widening kept the
        vertex order (its fast path moves each vertex along, same rows)."""
        old = self.feasible.polytope
        changed = self.feasible.predict(dt_s)
        new = self.feasible.polytope
        if changed and new.normals is old.normals and self.fit_vertices is old.vertices:
            self.fit_vertices = new.vertices
        return changed

    def _keep_weights(self, fit: MveeResult) -> None:
        """Check the fit holds every vertex (else ``LinAlgError``: the caller falls back) and
        keep its weights for the next warm start.

        Compiled (``_mvee_c.max_mahalanobis2``: ``|L⁻¹ (v − c)|²`` by the Cholesky factor of
        ``P``, one call); when it declines (``P`` not numerically SPD, a non-finite value) its
        reference ``mvee.max_mahalanobis2`` (the same operations) decides, raising then. The fit
        holds every vertex in exact arithmetic; this check's own rounding is below the fit's
        margin ``fit.containment_margin`` (``mvee._containment_factor``: the check's bound
        ``1.01 u (4 κ_B + 8 √κ_B + 3)`` is below the fit's), so it accepts up to
        ``1 + margin``: it cannot reject a fit that holds, at any conditioning."""
        v = self.feasible.polytope.vertices
        _c = kernels.get("mvee_c")
        m_max = None
        if _c is not None and len(v):
            m_max = _c.max_mahalanobis2(as_kernel_array(v), as_kernel_array(fit.center),
                                        as_kernel_array(fit.shape))
        if m_max is None:
            m_max = max_mahalanobis2(v, fit.center, fit.shape)   # LinAlgError when not SPD
        if not m_max <= 1.0 + fit.containment_margin:
            raise np.linalg.LinAlgError("the ellipsoid fit misses a vertex of the set")
        self.fit_vertices = v
        self.fit_weights = fit.weights

    def _fallback(self, ctx: ExposureContext) -> ExposureReport:
        """Fogel–Huang update of the published ellipsoid for this exposure; the polytope
        starts again as the tangent polyhedron of the result (it contains the ellipsoid)."""
        fh = FogelHuangObserver(self.initial_radius_rad, self.process_rate_rad_s,
                                self.criterion)
        fh.theta_rad, fh.shape_rad2 = self.theta_rad.copy(), self.shape_rad2.copy()
        report = fh.update(ctx)
        report.fallback = True
        self.theta_rad, self.shape_rad2 = fh.theta_rad, fh.shape_rad2
        self.feasible.polytope = FeasiblePolytope.around_ellipsoid(fh.theta_rad, fh.shape_rad2)
        self.fit_vertices, self.fit_weights = NO_VERTICES, np.zeros(0)
        return report

    def _state_common(self) -> dict[str, Any]:
        return {"polytope": self.feasible.state_dict(),
                "fit_weights": self._warm_weights().tolist()}

    def snapshot(self) -> Any:
        """The state itself: ``θ̂``, ``P``, the polytope (frozen) and the fit's warm start are
        replaced by every update, never written in place (the hybrid adds its GLS's)."""
        return (self.theta_rad, self.shape_rad2, self.feasible.polytope, self.fit_vertices,
                self.fit_weights)

    def restore(self, snap: Any) -> None:
        (self.theta_rad, self.shape_rad2, self.feasible.polytope, self.fit_vertices,
         self.fit_weights) = snap

    def _load_common(self, d: dict[str, Any]) -> None:
        self.feasible.load_state_dict(d["polytope"])
        w = np.asarray(d["fit_weights"], dtype=np.float64).reshape(-1)
        v = self.feasible.polytope.vertices
        if w.shape != (len(v),) or not np.all(np.isfinite(w)):
            raise ValueError("state fit_weights must be one finite number per vertex")
        self.fit_vertices, self.fit_weights = v, w


def _row_keys(v: FloatArray) -> NDArray[np.void]:
    """``(N,)`` the exact bytes of each row of a C-contiguous ``(N, 3)`` array."""
    a = np.ascontiguousarray(v, dtype=np.float64)
    return a.view(np.dtype((np.void, 24))).reshape(-1)


def _match_weights(v: FloatArray, prev_v: FloatArray, prev_w: FloatArray) -> FloatArray:
    """``(N,)`` the weight of each row of ``v`` that is exactly a row of ``prev_v``, else 0."""
    out = np.zeros(len(v))
    if len(prev_v) == 0 or len(prev_w) != len(prev_v):
        return out
    keys, prev = _row_keys(v), _row_keys(prev_v)
    order = np.argsort(prev, kind="stable")
    pos = np.clip(np.searchsorted(prev[order], keys), 0, len(prev) - 1)
    hit = prev[order][pos] == keys
    out[hit] = prev_w[order][pos[hit]]
    return out


class GuaranteedEstimator(_PolytopeEstimator):
    """The minimum-volume ellipsoid of the exact feasible set; its centre is the estimate.

    Per exposure: widen the set for drift, linearise at the current centre, screen and
    intersect the strips (:class:`FeasibleSetFilter`), then the MVEE of the vertices
    (``mvee.mvee``, warm-started from the previous dual weights; every vertex inside exactly,
    volume within 1 % of the optimum, certified). The centre of an MVEE is a convex combination
    of the vertices, so the next linearisation point is inside the set.
    """

    name = "guaranteed"

    def update(self, ctx: ExposureContext) -> ExposureReport:
        before = (self.feasible.polytope, self.fit_vertices, self.fit_weights)
        try:
            changed = self._predict_set(ctx.dt_s)
            meas = _measurements(ctx, self.linearization_point())
            step = self.feasible.assimilate(meas)
            if changed or step.changed:
                fit = mvee(self.feasible.polytope.vertices, weights=self._warm_weights())
                self._keep_weights(fit)
                self.theta_rad, self.shape_rad2 = fit.center, fit.shape
            return step.report
        except (EmptySetError, np.linalg.LinAlgError):
            self.feasible.polytope, self.fit_vertices, self.fit_weights = before
            return self._fallback(ctx)

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d.update(self._state_common())
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        self._load_common(d)


_BUFFER_SIZES: int = 16
"""Exposure geometries (star counts, pairing) whose work arrays a hybrid keeps
(:meth:`HybridEstimator._buffers`)."""
WARM_START_MIN_WEIGHT: float = 0.5
""":meth:`_PolytopeEstimator._warm_weights` keeps the previous fit's surviving weights when
they sum to at least this (else the ``m_i⁸`` start)."""
_EXPOSURE_CONSTANTS: FloatArray = np.array(
    [LINEARIZATION_CONSTANT, obs.CONSISTENCY_RTOL, KERNEL_MAX_ROWS, MAX_FACETS,
     COVARIANCE_ELLIPSOID_SCALE, WARM_START_MIN_WEIGHT,
     _mvee.DIM * (1.0 + _mvee.VOLUME_RTOL) ** (2.0 / _mvee.DIM),   # as mvee._fit_compiled's
     _mvee.MAX_ITERATIONS, _mvee.RESYNC_PERIOD, _mvee.WARM_START_MIN_CONDITION,
     _mvee.CERTIFIED_MIN_CONDITION, _mvee.CERTIFIED_RTOL, _mvee.CONTAINMENT_MARGIN,
     _mvee.CONTAINMENT_MARGIN_MAX, *CERTIFICATE_CONSTANTS], dtype=np.float64)
"""The constants ``_exposure_c.hybrid_step`` takes, in its order (one source each: the
modules that define them)."""
_EXPOSURE_CONSTANTS.flags.writeable = False


#: :func:`_noise_model_code` of each known model, for the one-call path's lookup
_NOISE_CODES: dict[str, int] = {model: code for code, model in enumerate(NOISE_MODELS)}


class _PairBuffers:
    """The pairs of one exposure geometry (:func:`~.measurement.pair_indices`, ``(n,)`` each, as
    given and as the kernels' int64) and the work arrays of
    :meth:`HybridEstimator._update_compiled` for them, reused from exposure to exposure: only
    the kernels write them, and nothing they are handed to keeps them past the exposure (the
    set, the GLS state and the fit are new arrays made by a kernel or by numpy from them; the
    intersection copies the half-spaces it keeps, its numpy path normalises them into new
    arrays). Named as in :class:`PairMeasurements` and ``FeasibleSetFilter._consistency``."""

    __slots__ = ("ref_index", "other_index", "ref_index64", "other_index64", "n", "innovation",
                 "noise_bound", "cos_catalog", "y", "h", "r_meas", "s_hat", "lo", "hi", "delta",
                 "bad", "rows", "offsets", "info", "vec")

    def __init__(self, ref_index: NDArray[np.intp], other_index: NDArray[np.intp]) -> None:
        self.ref_index, self.other_index = ref_index, other_index
        self.ref_index64, self.other_index64 = as_index_array(ref_index), \
            as_index_array(other_index)
        n = self.n = int(ref_index.shape[0])
        self.innovation, self.noise_bound, self.cos_catalog = np.empty(n), np.empty(n), \
            np.empty(n)
        self.y = np.empty(n)                                    # (n,) y = z̃ + h θ_lin
        self.h, self.r_meas, self.s_hat = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        self.lo, self.hi = np.empty(n), np.empty(n)             # support range of each h
        self.delta, self.bad = np.empty(n), np.empty(n, dtype=bool)
        self.rows, self.offsets = np.empty((2 * n, 3)), np.empty(2 * n)   # the strips
        self.info, self.vec = np.empty((3, 3)), np.empty(3)     # Hᵀ C⁺ H, Hᵀ C⁺ y


class HybridEstimator(_PolytopeEstimator):
    """GLS centre, shaped by the exact feasible set: published as one guaranteed ellipsoid.

    Per exposure: the GLS (:class:`GlsEstimator`, random-walk process model under a drift
    bound) and the feasible set share the pairs, linearised at the GLS estimate: the set
    screens them, the GLS takes the ones the set kept. Centre: the GLS estimate ``θ_g``.
    Shape: the smallest ellipsoid centred at ``θ_g`` that contains every vertex of the set
    (``mvee.mvee_centered``: the MVEE of the symmetric set ``{±(v − θ_g)}``), so it contains
    the set, hence the truth whenever the bounds hold — wherever the GLS estimate is.
    """

    name = "hybrid"
    kind = "both"

    @property
    def estimate_covariance_rad2(self) -> FloatArray:
        """The GLS centre's covariance (rad²): the spread of the published ``theta_rad``."""
        return self.point.covariance_rad2

    def reset(self) -> None:
        super().reset()
        self.point = GlsEstimator(self.initial_radius_rad, self.process_rate_rad_s)
        self._scratch: dict[tuple[int, int, str], _PairBuffers] = {}
        # _update_one_call's set outputs (out_normals, out_offsets, out_vertices, out_source)
        # of a call that did not cut the set: nothing keeps them, the next call of the same
        # sizes writes them again (a cut set keeps views of them: never reused then)
        self._spare_set: tuple[FloatArray, FloatArray, FloatArray, NDArray[np.intp]] | None \
            = None
        # _update_one_call's last set and GLS information, information vector (its own arrays)
        self._own_arrays: tuple[FeasiblePolytope, FloatArray, FloatArray] | None = None

    def update(self, ctx: ExposureContext) -> ExposureReport:
        before = (self.feasible.polytope, self.fit_vertices, self.fit_weights,
                  self.point.snapshot())
        try:
            self._predict_set(ctx.dt_s)
            self.point.predict(ctx.dt_s)
            report = self._update_compiled(ctx)
            if report is None:        # not the usual exposure, or no kernels: the general steps
                meas = _measurements(ctx, self.point.theta_rad)
                step = self.feasible.assimilate(meas)
                self.point.assimilate(ctx, meas, step.keep)
                self._combine()
                report = step.report
            return report
        except (EmptySetError, np.linalg.LinAlgError):
            self.feasible.polytope, self.fit_vertices, self.fit_weights = before[:3]
            self.point.restore(before[3])
            report = self._fallback(ctx)
            self.point.update(ctx)
            fh_theta, fh_shape = self.theta_rad, self.shape_rad2
            try:
                self._combine()
            except np.linalg.LinAlgError:      # publish the Fogel–Huang ellipsoid itself
                self.theta_rad, self.shape_rad2 = fh_theta, fh_shape
            return report

    def _update_compiled(self, ctx: ExposureContext) -> ExposureReport | None:
        """The steps of :meth:`update` after the prediction for the usual exposure, by the
        compiled kernels back to back; ``None``, with nothing changed, for any other (the
        general steps then run): ``pairs_c`` or ``polytope_c`` not built, a set outside their
        range, no pair, a strip that misses the set, an empty intersection.

        The same kernel calls on the same inputs as the general steps, so the same numbers:
        ``build_pair_measurements``' ``build``, ``FeasibleSetFilter._consistency``'s
        ``radius_about``, ``support_range`` and ``strips``, ``FeasiblePolytope.intersect``,
        ``_pair_information``'s ``information``, then :meth:`GlsEstimator._add_information`
        and :meth:`_combine` themselves. Left out, each because what is known here settles it:
        the :class:`PairMeasurements` (its arrays are only read here, by the kernels), the
        conversions of the work arrays (:class:`_PairBuffers`: C-contiguous float64), and the
        screening: every strip is consistent, so ``screen_pairs`` keeps every pair and rejects
        no star (its early return), the half-spaces are all the strips (``strips``' output),
        and ``meas.subset(keep)`` is every pair. State changes in the general steps' order (the
        set, the GLS, the fit), so an exception leaves what they would leave.

        With ``exposure_c`` built and active, the chain from ``build`` on is one compiled call
        (:meth:`_update_one_call`, the same kernel functions); the calls below are its
        reference (``kernels.reference_only("exposure_c")``).
        """
        pc, yc = kernels.get("pairs_c"), kernels.get("polytope_c")
        if pc is None or yc is None:
            return None
        start = self.feasible.polytope
        verts = as_kernel_array(start.vertices)
        if not 2 <= verts.shape[0] <= KERNEL_MAX_ROWS:     # support_range takes numpy then
            return None
        ref, other, point = ctx.ref.stars, ctx.other.stars, self.point
        c64 = np.ascontiguousarray         # (as_kernel_array: float64, no copy when it is one)
        # build_pair_measurements (compiled)
        theta = c64(point.theta_rad, dtype=np.float64).reshape(3)
        b = self._buffers(ref.count, other.count, ctx.pairing)
        i, j, n = b.ref_index, b.other_index, b.n
        if n == 0:
            return None
        d = float(ctx.noise_ref.bound_rad) + float(ctx.noise_other.bound_rad)
        ref_m = c64(ref.measured_unit, dtype=np.float64)
        other_m = c64(other.measured_unit, dtype=np.float64)
        q_nom = c64(ctx.q_nom_xyzw, dtype=np.float64)
        i64, j64 = b.ref_index64, b.other_index64
        ec = kernels.get("exposure_c")
        if ec is not None:
            return self._update_one_call(ec, ctx, b, theta, d, ref_m, other_m, q_nom, verts)
        pc.build(ref_m, c64(ref.catalog_unit, dtype=np.float64), other_m,
                 c64(other.catalog_unit, dtype=np.float64), q_nom, theta, d, i64, j64,
                 b.innovation, b.h, b.noise_bound, b.cos_catalog, b.r_meas, b.s_hat, b.y)
        # FeasibleSetFilter._consistency (compiled): δ with the remainder over the set, `bad`
        rad = float(yc.radius_about(verts, theta))
        lin_term = LINEARIZATION_CONSTANT * rad * rad
        yc.support_range(b.h, verts, b.lo, b.hi)
        pc.strips(b.h, b.y, b.noise_bound, b.lo, b.hi, lin_term, obs.CONSISTENCY_RTOL, b.delta,
                  b.bad, b.rows, b.offsets)
        if np.count_nonzero(b.bad):
            return None
        try:
            poly = start.intersect(b.rows, b.offsets)
        except EmptySetError:
            return None
        self.feasible.polytope = poly
        # the GLS takes every pair: _pair_information (compiled; numpy when it declines)
        info, vec = b.info, b.vec
        if pc.information(ref_m, other_m, q_nom, theta,
                          float(ctx.noise_ref.sigma_rad), _noise_model_code(ctx.noise_ref.model),
                          float(ctx.noise_other.sigma_rad),
                          _noise_model_code(ctx.noise_other.model),
                          i64, j64, b.r_meas, b.s_hat, b.h, b.y, info, vec) != 0:
            meas = PairMeasurements(theta, b.innovation, b.h, b.noise_bound, np.full(n, d),
                                    b.cos_catalog, i, j, b.r_meas, b.s_hat)
            vars(meas)["linear_measurement"] = b.y
            info, vec = _pair_information_reference(ctx, meas)
        point._add_information(info, vec)
        self._combine()
        return ExposureReport(pairs_total=n, pairs_used=n)

    def _update_one_call(self, ec: Any, ctx: ExposureContext, b: "_PairBuffers",
                         theta: FloatArray, d: float, ref_m: FloatArray, other_m: FloatArray,
                         q_nom: FloatArray, verts: FloatArray) -> ExposureReport | None:
        """:meth:`_update_compiled`'s steps in one compiled call (``_exposure_c.hybrid_step``:
        the same kernel functions on the same inputs in the same order, so the same numbers):
        the set, the GLS update, and the fit with its containment check.

        ``None``, with nothing changed, when the call declines: any exposure
        :meth:`_update_compiled` leaves to the general steps, and the rare paths it takes
        itself (``intersect``'s and ``information``'s numpy paths, a singular GLS
        information); the general steps then take the exposure, with the same numbers. The
        fit is left to :meth:`_combine` (``fitted`` false, the set and the GLS kept) when the
        warm start is not :meth:`_warm_weights`' usual case (the set about to be cut is the
        fitted one, with its weights: the cut set's weights follow by its source rows), or
        ``mvee_c`` is not active, or the warm start keeps too little weight, or the fit
        kernel hands the fit to its reference, or the fit misses a vertex: :meth:`_combine`
        meets each as the general steps do.

        ``theta``, ``ref_m``, ``other_m``, ``q_nom``, ``verts``: the C-contiguous float64
        inputs :meth:`_update_compiled` made; ``d`` the pairs' noise bound (rad)."""
        start, point = self.feasible.polytope, self.point
        ref, other = ctx.ref.stars, ctx.other.stars
        c64 = np.ascontiguousarray
        # the set and the GLS state this path made (C-contiguous float64 arrays, only ever
        # replaced, so still so when they are the very objects): no conversion for them
        own = self._own_arrays
        if own is not None and own[0] is start:
            a0, b0 = start.normals, start.offsets
        else:
            a0, b0 = c64(start.normals, dtype=np.float64), c64(start.offsets, dtype=np.float64)
        lam0, eta0 = point.information, point.info_vector
        if own is None or own[1] is not lam0 or own[2] is not eta0:
            lam0, eta0 = c64(lam0, dtype=np.float64), c64(eta0, dtype=np.float64)
        codes = _NOISE_CODES
        model_ref, model_other = codes.get(ctx.noise_ref.model), codes.get(ctx.noise_other.model)
        if model_ref is None or model_other is None:       # _noise_model_code's ValueError
            model_ref = _noise_model_code(ctx.noise_ref.model)
            model_other = _noise_model_code(ctx.noise_other.model)
        cap_f = a0.shape[0] + 2 * b.n
        cap_v = 2 * cap_f + verts.shape[0] + 16      # as _intersect_compiled sizes them
        spare = self._spare_set
        if spare is not None and spare[1].shape[0] == cap_f and spare[3].shape[0] == cap_v:
            out_a, out_b, out_v, out_src = spare        # exactly these sizes (the kernel's path)
        else:
            out_a, out_b, out_v = np.empty((cap_f, 3)), np.empty(cap_f), np.empty((cap_v, 3))
            out_src = np.empty(cap_v, dtype=np.intp)
        # every output the state keeps is a new array (an update replaces, never writes)
        lam, eta, gls_theta = np.empty((3, 3)), np.empty(3), np.empty(3)
        cov, gls_shape = np.empty((3, 3)), np.empty((3, 3))
        weights, center, shape = np.empty(cap_v), np.empty(3), np.empty((3, 3))
        prev_w = self.fit_weights
        warm = c64(prev_w, dtype=np.float64) if (
            start.vertices is self.fit_vertices and len(prev_w) == verts.shape[0]
            and kernels.get("mvee_c") is not None) else None
        status, m, nv, fitted, certified = ec.hybrid_step(
            ref_m, c64(ref.catalog_unit, dtype=np.float64), other_m,
            c64(other.catalog_unit, dtype=np.float64), q_nom, theta, b.ref_index64,
            b.other_index64, a0, b0, verts, d, float(ctx.noise_ref.sigma_rad), model_ref,
            float(ctx.noise_other.sigma_rad), model_other, _EXPOSURE_CONSTANTS, out_a, out_b,
            out_v, out_src, b.info, b.vec, lam0, eta0, lam, eta, gls_theta, cov, gls_shape,
            warm, weights, center, shape)
        # the set outputs are kept (as views) only by a cut set
        self._spare_set = None if status == ec.CHANGED else (out_a, out_b, out_v, out_src)
        if status == ec.DECLINED:
            return None
        # the state in the general steps' order: the set, the GLS, the fit
        if status == ec.CHANGED:
            # _finish of a clip that passed Euler's check and the cap: the clipped set itself
            self.feasible.polytope = FeasiblePolytope(out_a[:m], out_b[:m], out_v[:nv],
                                                      (start.vertices, out_src[:nv]))
        self._own_arrays = (self.feasible.polytope, lam, eta)
        point.information, point.info_vector, point.theta_rad = lam, eta, gls_theta
        point._covariance_of = (lam, cov)
        point.shape_rad2 = gls_shape
        if fitted:
            self.fit_vertices, self.fit_weights = self.feasible.polytope.vertices, weights[:nv]
            self.theta_rad, self.shape_rad2 = center, shape
            # the call's certificate of exactly these two new arrays (see certified_state)
            self.certified_state = (center, shape) if certified else None
        else:
            self.certified_state = None
            self._combine()
        return ExposureReport(pairs_total=b.n, pairs_used=b.n)

    def _buffers(self, m_ref: int, m_other: int, pairing: str) -> "_PairBuffers":
        """:meth:`_update_compiled`'s pair indices and work arrays for ``m_ref`` and ``m_other``
        stars, made at the first exposure with these counts (a pair sees few; at most
        :data:`_BUFFER_SIZES` kept)."""
        key = (m_ref, m_other, pairing)
        buffers = self._scratch.get(key)
        if buffers is None:
            if len(self._scratch) >= _BUFFER_SIZES:
                self._scratch.clear()
            buffers = self._scratch[key] = _PairBuffers(*pair_indices(m_ref, m_other, pairing))
        return buffers

    def _combine(self) -> None:
        fit = mvee_centered(self.feasible.polytope.vertices, self.point.theta_rad,
                            weights=self._warm_weights())
        self._keep_weights(fit)
        self.theta_rad, self.shape_rad2 = fit.center, fit.shape

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d.update(self._state_common())
        d["point"] = self.point.state_dict()
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        self._load_common(d)
        self.point.load_state_dict(d["point"])

    def snapshot(self) -> Any:
        return (super().snapshot(), self.point.snapshot())

    def restore(self, snap: Any) -> None:
        super().restore(snap[0])
        self.point.restore(snap[1])


def _rotvec_error(q_rel_xyzw: FloatArray, q_nom_xyzw: FloatArray) -> FloatArray:
    """θ with ``R(q_rel) = Exp(θ) R(q_nom)``."""
    return quat_to_rotvec(quat_multiply(q_rel_xyzw, quat_conjugate(q_nom_xyzw)))


class NaiveEstimator(Estimator):
    """Relative attitude from the two attitude quaternions, ``q̄_ref ∘ q_name``, averaged.

    ``θ_k = Log(R(q̄_ref ∘ q_name) R(q_nom)ᵀ)``, ``θ̂ = mean_k θ_k``; covariance from the spread.
    """

    name = "naive"
    uses_pairs = False

    def reset(self) -> None:
        super().reset()
        self.count = 0
        self.sum = np.zeros(3)
        self.sum_sq = np.zeros((3, 3))

    def update(self, ctx: ExposureContext) -> ExposureReport:
        q_rel = quat_multiply(quat_conjugate(ctx.ref.attitude_xyzw), ctx.other.attitude_xyzw)
        th = _rotvec_error(q_rel, ctx.q_nom_xyzw)
        self.count += 1
        self.sum += th
        self.sum_sq += np.outer(th, th)
        self.theta_rad = self.sum / self.count
        if self.count >= 4:
            cov = ((self.sum_sq / self.count - np.outer(self.theta_rad, self.theta_rad))
                   / self.count)
            cov = symmetrize(cov) + 1e-30 * np.eye(3)
        else:
            cov = self.initial_radius_rad**2 * np.eye(3)
        self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * cov
        return ExposureReport(pairs_total=0, pairs_used=0)

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d.update(count=self.count, sum=self.sum.tolist(), sum_sq=self.sum_sq.tolist())
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        self.count = int(d["count"])
        self.sum = np.asarray(d["sum"], dtype=np.float64).reshape(3)
        self.sum_sq = np.asarray(d["sum_sq"], dtype=np.float64).reshape(3, 3)


def attitude_information(unit_tracker: FloatArray, cov_tracker: FloatArray) -> FloatArray:
    """Fisher information ``(3, 3)`` (rad⁻²) of a tracker's attitude from its star vectors.

    For a small rotation φ of the tracker frame the measured vectors move by ``b × φ = [b]× φ``;
    with tangent covariance ``Σ_b``: ``J = Σ_b [b]×ᵀ Σ_b⁺ [b]×``.
    """
    b = np.asarray(unit_tracker, dtype=np.float64).reshape(-1, 3)
    if b.shape[0] == 0:
        return np.zeros((3, 3))
    a = skew(b)                                               # (m, 3, 3)
    pinv = np.linalg.pinv(cov_tracker, rcond=1e-9, hermitian=True)
    info: FloatArray = np.einsum("mji,mjk,mkl->il", a, pinv, a)
    return info


def wahba_attitude(measured: FloatArray, catalog: FloatArray,
                   weights: FloatArray | None = None) -> FloatArray:
    """SVD solution of Wahba's problem: ``R`` (tracker in icrf) minimising Σ w |c − R m|²."""
    w = np.ones(len(measured)) if weights is None else np.asarray(weights, dtype=np.float64)
    b = (catalog * w[:, None]).T @ measured
    u, _, vt = np.linalg.svd(b)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    a_mat: FloatArray = u @ np.diag([1.0, 1.0, d]) @ vt
    return a_mat


class WahbaEstimator(Estimator):
    """Full star vectors: each tracker's attitude by SVD, relative attitude, weighted mean.

    Per exposure ``R_rel = R_refᵀ R_name`` from the two SVD attitudes, ``θ_k = Log(R_rel R_nomᵀ)``
    with covariance ``J_ref⁻¹ + R J_name⁻¹ Rᵀ`` (both in P1); ``θ̂`` the information-weighted mean.
    Needs at least two stars in each tracker.
    """

    name = "wahba"
    uses_pairs = False

    def reset(self) -> None:
        super().reset()
        self.information = np.zeros((3, 3))
        self.info_vector = np.zeros(3)

    def update(self, ctx: ExposureContext) -> ExposureReport:
        rs, os_ = ctx.ref.stars, ctx.other.stars
        report = ExposureReport()
        if rs.count < 2 or os_.count < 2:
            return report
        r1 = wahba_attitude(rs.measured_unit, rs.catalog_unit)
        r2 = wahba_attitude(os_.measured_unit, os_.catalog_unit)
        th = _rotvec_error(matrix_to_quat(r1.T @ r2), ctx.q_nom_xyzw)
        j1 = attitude_information(rs.measured_unit, tangent_covariances(
            rs.measured_unit, ctx.noise_ref.sigma_rad, ctx.noise_ref.model))
        j2 = attitude_information(os_.measured_unit, tangent_covariances(
            os_.measured_unit, ctx.noise_other.sigma_rad, ctx.noise_other.model))
        rot = quat_to_matrix(ctx.q_nom_xyzw)
        cov = np.linalg.inv(j1) + rot @ np.linalg.inv(j2) @ rot.T
        info = np.linalg.inv(symmetrize(cov))
        self.information = symmetrize(self.information + info)
        self.info_vector = self.info_vector + info @ th
        self.theta_rad = np.asarray(np.linalg.solve(self.information, self.info_vector),
                                    dtype=np.float64)
        self.shape_rad2 = np.asarray(COVARIANCE_ELLIPSOID_SCALE * np.linalg.inv(self.information),
                                     dtype=np.float64)
        report.pairs_used = 0
        return report

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d.update(information=self.information.tolist(), info_vector=self.info_vector.tolist())
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        self.information = np.asarray(d["information"], dtype=np.float64).reshape(3, 3)
        self.info_vector = np.asarray(d["info_vector"], dtype=np.float64).reshape(3)


def crlb_information(ref_unit: FloatArray, cov_ref: FloatArray, other_unit_p1: FloatArray,
                     cov_other_p1: FloatArray) -> FloatArray:
    """Fisher information ``(3, 3)`` about θ from one exposure, attitude a nuisance.

    Parameters ``(φ, θ)``: φ rotates both trackers (the unknown attitude), θ only P2. In P1,
    ``∂r_i/∂φ = [r_i]×``, ``∂s_j/∂φ = ∂s_j/∂θ = [s_j]×``. The information on θ is the Schur
    complement ``J_θθ − J_θφ J_φφ⁻¹ J_φθ`` = ``(J_ref⁻¹ + J_name⁻¹)⁻¹``. Summed over independent
    exposures it bounds the covariance of any unbiased estimator of θ (Cramér–Rao).

    Args:
        ref_unit: ``(m1, 3)`` P1 star vectors; cov_ref: ``(m1, 3, 3)``.
        other_unit_p1: ``(m2, 3)`` P2 star vectors expressed in P1; cov_other_p1: ``(m2, 3, 3)``.
    """
    j_r = attitude_information(ref_unit, cov_ref)
    j_s = attitude_information(other_unit_p1, cov_other_p1)
    j_pp = j_r + j_s
    j_pt = j_s
    j_tt = j_s
    return symmetrize(j_tt - j_pt @ np.linalg.pinv(j_pp) @ j_pt.T)


ESTIMATORS: dict[str, type[Estimator]] = {
    cls.name: cls for cls in (HybridEstimator, GuaranteedEstimator, FogelHuangObserver,
                              PaperObserver, PaperTunedObserver, GlsEstimator, RlsEstimator,
                              NaiveEstimator, WahbaEstimator)
}
"""The one registry of estimator names (config validation, engine and benchmark use it)."""


def make_estimator(name: str, initial_radius_rad: float, process_rate_rad_s: float = 0.0,
                   criterion: str = "volume") -> Estimator:
    """Estimator by name (a key of :data:`ESTIMATORS`)."""
    if name not in ESTIMATORS:
        raise ValueError(f"Expected estimator to be one of {tuple(ESTIMATORS)}, got {name!r}.")
    return ESTIMATORS[name](initial_radius_rad, process_rate_rad_s, criterion)
