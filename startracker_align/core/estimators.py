"""Exposure-level estimators of the misalignment θ of one tracker pair ``<ref>-<name>``.

Each estimator consumes one matched exposure of both trackers at a time (an
:class:`ExposureContext`) and keeps ``theta_rad`` (3,) and ``shape_rad2`` (3, 3). By name, its
kind, and what its ``shape_rad2`` is:

* ``guaranteed`` — set-membership: the guaranteed ellipsoid (minimal volume), contains the truth.
* ``paper`` — set-membership: the paper's observer as printed (δ = δ_r + δ_s, the true bound).
* ``paper_tuned`` — set-membership: the paper's observer with δ scaled down (its "few arcsec";
  not provable).
* ``hybrid`` — both: GLS centre, guaranteed P scaled by (1 + d)²: contains the guaranteed set.
* ``gls`` — point: batch generalised LS (pair correlation under ``all``); 3-σ covariance
  ellipsoid.
* ``rls`` — point: scalar Kalman / recursive LS, pairs treated as independent; 3-σ covariance
  ellipsoid.
* ``naive`` — point: mean of the relative attitude from the two attitude quaternions.
* ``wahba`` — point: per-exposure SVD attitude of each tracker, information-weighted mean.

"3-σ covariance ellipsoid": covariance × :data:`COVARIANCE_ELLIPSOID_SCALE` (χ²₃ at 99.73 %);
a confidence region, not a guarantee.

Outliers (misidentified stars) are screened per exposure before the update by
:func:`screen_pairs`: a pair is inconsistent when its strip misses the current ellipsoid
(``|z̃| > δ + σ``); a star most of whose pairs are inconsistent is rejected as a whole; the
remaining inconsistent pairs are rejected one by one. If more than half of an exposure's pairs are
inconsistent, it is not a star but the *ellipsoid* that is taken to be inconsistent (the truth has
left it, e.g. after a bound was violated): it is inflated by :data:`INFLATION_FACTOR` in radius and
the test is repeated, up to :data:`MAX_INFLATIONS` times (then the exposure is not used); every
inflation is counted and reported. The estimator never resets itself silently.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import observers as obs
from .ellipsoid import mahalanobis, minkowski_sum_ball, symmetrize
from .measurement import (LINEARIZATION_CONSTANT, PairMeasurements, build_pair_measurements,
                          pair_noise_factor, tangent_covariances, tangent_factors)
from .rotations import (quat_conjugate, quat_multiply, quat_to_matrix, quat_to_rotvec,
                        rotvec_to_quat, skew)
from .types import FloatArray, TrackerExposure

ESTIMATORS = ("hybrid", "guaranteed", "paper", "paper_tuned", "gls", "rls", "naive", "wahba")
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
    """What one exposure did to an estimator."""

    pairs_total: int = 0
    pairs_used: int = 0
    pairs_rejected: int = 0
    stars_rejected: int = 0
    inconsistent_pairs: int = 0
    inflations: int = 0
    ellipsoid_consistent: bool = True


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
    keep = ~np.asarray(bad, dtype=bool)
    res = ScreenResult(keep=keep)
    if not np.any(bad):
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


class Estimator:
    """Base class: state ``theta_rad`` (3,), ``shape_rad2`` (3, 3); see the module table."""

    name = "base"
    guaranteed = False

    def __init__(self, initial_radius_rad: float, process_rate_rad_s: float = 0.0) -> None:
        if not initial_radius_rad > 0.0:
            raise ValueError(f"initial radius must be > 0 rad, got {initial_radius_rad!r}")
        self.initial_radius_rad = float(initial_radius_rad)
        self.process_rate_rad_s = float(process_rate_rad_s)
        self.reset()

    def reset(self) -> None:
        """Back to ``θ̂ = 0``, ``P = r² I``."""
        self.theta_rad = np.zeros(3)
        self.shape_rad2 = self.initial_radius_rad**2 * np.eye(3)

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
        from .ellipsoid import validate_shape_matrix
        self.theta_rad = theta
        self.shape_rad2 = validate_shape_matrix(shape, "shape_rad2")


def _measurements(ctx: ExposureContext, theta_lin: FloatArray) -> PairMeasurements:
    return build_pair_measurements(
        ctx.ref.stars, ctx.other.stars, ctx.q_nom_xyzw, theta_lin,
        ctx.noise_ref.bound_rad, ctx.noise_other.bound_rad, ctx.pairing)


class SetMembershipEstimator(Estimator):
    """Common exposure loop of the ``guaranteed`` and ``paper`` observers."""

    guaranteed = True

    def __init__(self, initial_radius_rad: float, process_rate_rad_s: float = 0.0,
                 criterion: str = "volume") -> None:
        self.criterion = criterion
        super().__init__(initial_radius_rad, process_rate_rad_s)

    def _delta(self, meas: PairMeasurements, ctx: ExposureContext) -> FloatArray:
        return meas.noise_bound

    def _step(self, theta, p, h, y, delta, mu):  # pragma: no cover - overridden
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
        self._last_keep = screen.keep
        self._last_meas = meas
        return report


class GuaranteedObserver(SetMembershipEstimator):
    """Minimal-volume (or minimal-trace) outer ellipsoid of E ∩ strip, per scalar."""

    name = "guaranteed"

    def _step(self, theta, p, h, y, delta, mu):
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

    def _step(self, theta, p, h, y, delta, mu):
        t, q, status = obs.paper_update(np.array(theta), np.array(p), np.array(h), y, delta, mu)
        return t.tolist(), q.tolist(), status


class PaperTunedObserver(PaperObserver):
    """The paper's observer with δ = PAPER_TUNED_DELTA_FACTOR (δ_r + δ_s): fast, not provable."""

    name = "paper_tuned"
    guaranteed = False
    delta_factor = PAPER_TUNED_DELTA_FACTOR
    add_remainder = False  # as printed: δ is the only tuning constant


def _pair_information(ctx: ExposureContext, meas: PairMeasurements
                      ) -> tuple[FloatArray, FloatArray]:
    """``(Hᵀ C⁺ H, Hᵀ C⁺ y)`` with ``C = F Fᵀ`` the pair-noise covariance.

    ``F`` ``(n, 2(m1+m2))`` has full column rank for generic geometry, so for vectors in its range
    (``H`` is: a rigid rotation of the P1 stars mimics θ) ``C⁺ = F G⁻² Fᵀ``, ``G = Fᵀ F``: two
    solves of a 2(m1+m2)-square system (one LU) instead of an SVD of ``F``.
    """
    rot = quat_to_matrix(quat_multiply(rotvec_to_quat(meas.theta_lin_rad), ctx.q_nom_xyzw))
    l_r = tangent_factors(ctx.ref.stars.measured_unit, ctx.noise_ref.sigma_rad,
                          ctx.noise_ref.model)
    l_s = rot @ tangent_factors(ctx.other.stars.measured_unit, ctx.noise_other.sigma_rad,
                                ctx.noise_other.model)
    f = pair_noise_factor(meas, l_r, l_s, ctx.ref.stars.count, ctx.other.stars.count)
    g = f.T @ f
    g += (1e-12 * float(np.trace(g)) / len(g)) * np.eye(len(g))
    a = f.T @ np.column_stack([meas.h, meas.linear_measurement])   # [Fᵀ H, Fᵀ y]
    try:
        x = np.linalg.solve(g, a)
    except np.linalg.LinAlgError:
        x = np.linalg.pinv(g, hermitian=True) @ a
    hx, yx = x[:, :3], x[:, 3]
    return hx.T @ hx, hx.T @ yx


def _gate(meas: PairMeasurements, theta: FloatArray, p_cov: FloatArray, ctx: ExposureContext,
          n_sigma: float = 6.0) -> np.ndarray:
    """Pairs whose innovation exceeds ``n_sigma`` of its predicted std, or the worst-case bound
    plus that of the estimate (the point estimators' outlier test)."""
    e = meas.linear_measurement - meas.h @ theta
    spread = np.sqrt(np.einsum("ij,jk,ik->i", meas.h, p_cov, meas.h))
    return np.abs(e) > meas.noise_bound + n_sigma * spread


class GlsEstimator(Estimator):
    """Batch generalised least squares in information form (relinearised each exposure).

    ``Λ = P0⁻¹ + Σ_k H̃_kᵀ H̃_k``, ``η = Σ_k H̃_kᵀ ỹ_k``, ``θ̂ = Λ⁻¹ η``, with ``H̃, ỹ`` whitened
    by the exposure's pair-noise covariance (correlated under ``all``; pseudo-inverse, since its
    rank is at most ``2 (m1 + m2)``).
    """

    name = "gls"

    def reset(self) -> None:
        super().reset()
        self.information = np.eye(3) / self.initial_radius_rad**2
        self.info_vector = np.zeros(3)

    @property
    def covariance_rad2(self) -> FloatArray:
        """``Λ⁻¹`` (rad²)."""
        return np.linalg.inv(self.information)

    def update(self, ctx: ExposureContext, keep: np.ndarray | None = None,
               meas: PairMeasurements | None = None) -> ExposureReport:
        """One exposure; ``keep``/``meas`` let the hybrid share its screening and pairs."""
        if self.process_rate_rad_s > 0.0 and ctx.dt_s > 0.0:
            cov = self.covariance_rad2 + (self.process_rate_rad_s * ctx.dt_s) ** 2 * np.eye(3)
            self.information = np.linalg.inv(cov)
            self.info_vector = self.information @ self.theta_rad
        if meas is None:
            meas = _measurements(ctx, self.linearization_point())
        report = ExposureReport(pairs_total=meas.count)
        if meas.count == 0:
            return report
        if keep is None:
            screen = screen_pairs(meas, _gate(meas, self.theta_rad, self.covariance_rad2, ctx))
            keep = screen.keep
            report.stars_rejected = (len(screen.rejected_ref_stars)
                                     + len(screen.rejected_other_stars))
        sub = meas.subset(keep)
        if sub.count:
            info, vec = _pair_information(ctx, sub)
            self.information = symmetrize(self.information + info)
            self.info_vector = self.info_vector + vec
            self.theta_rad = np.linalg.solve(self.information, self.info_vector)
        self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * self.covariance_rad2
        report.pairs_used = sub.count
        report.pairs_rejected = meas.count - sub.count
        return report

    def state_dict(self) -> dict[str, Any]:
        d = super().state_dict()
        d["information"] = self.information.tolist()
        d["info_vector"] = self.info_vector.tolist()
        return d

    def load_state_dict(self, d: dict[str, Any]) -> None:
        super().load_state_dict(d)
        info = np.asarray(d["information"], dtype=np.float64)
        from .ellipsoid import validate_shape_matrix
        self.information = validate_shape_matrix(info, "information")
        self.info_vector = np.asarray(d["info_vector"], dtype=np.float64).reshape(3)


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
            self.covariance_rad2 = (self.covariance_rad2
                                    + (self.process_rate_rad_s * ctx.dt_s) ** 2 * np.eye(3))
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
        from .ellipsoid import validate_shape_matrix
        self.covariance_rad2 = validate_shape_matrix(np.asarray(d["covariance_rad2"]),
                                                     "covariance_rad2")


class HybridEstimator(Estimator):
    """Guaranteed set + GLS point estimate, published as one ellipsoid.

    Centre: the GLS estimate ``θ_g`` (fed the pairs the guaranteed screening kept). Shape:
    ``(1 + d)² P_G`` with ``d`` the Mahalanobis distance of ``θ_g`` from the guaranteed centre in
    ``P_G`` — by the triangle inequality in the ``P_G`` norm it contains the whole guaranteed set,
    hence the truth whenever the guaranteed observer does.
    """

    name = "hybrid"
    guaranteed = True

    def __init__(self, initial_radius_rad: float, process_rate_rad_s: float = 0.0,
                 criterion: str = "volume") -> None:
        self.set_estimator = GuaranteedObserver(initial_radius_rad, process_rate_rad_s, criterion)
        self.point_estimator = GlsEstimator(initial_radius_rad, process_rate_rad_s)
        super().__init__(initial_radius_rad, process_rate_rad_s)

    def reset(self) -> None:
        super().reset()
        self.set_estimator.reset()
        self.point_estimator.reset()

    def update(self, ctx: ExposureContext) -> ExposureReport:
        report = self.set_estimator.update(ctx)
        if report.pairs_total:
            # the GLS takes the pairs the guaranteed screening kept, linearised at the
            # guaranteed centre (|θ_gls − θ_G| is inside the set, so the difference of the two
            # linearisations is below ½|Δ|² ≈ 1e-8 rad even at a 60″ semi-axis)
            self.point_estimator.update(ctx, keep=self.set_estimator._last_keep,
                                        meas=self.set_estimator._last_meas)
        self._combine()
        return report

    def _combine(self) -> None:
        c_g, p_g = self.set_estimator.theta_rad, self.set_estimator.shape_rad2
        theta = self.point_estimator.theta_rad
        d = mahalanobis(p_g, c_g, theta)
        self.theta_rad = theta.copy()
        self.shape_rad2 = symmetrize((1.0 + d) ** 2 * p_g)

    def state_dict(self) -> dict[str, Any]:
        return {"estimator": self.name, "set": self.set_estimator.state_dict(),
                "point": self.point_estimator.state_dict()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self._check_estimator_name(d)
        self.set_estimator.load_state_dict(d["set"])
        self.point_estimator.load_state_dict(d["point"])
        self._combine()


def _rotvec_error(q_rel_xyzw: FloatArray, q_nom_xyzw: FloatArray) -> FloatArray:
    """θ with ``R(q_rel) = Exp(θ) R(q_nom)``."""
    return quat_to_rotvec(quat_multiply(q_rel_xyzw, quat_conjugate(q_nom_xyzw)))


class NaiveEstimator(Estimator):
    """Relative attitude from the two attitude quaternions, ``q̄_ref ∘ q_name``, averaged.

    ``θ_k = Log(R(q̄_ref ∘ q_name) R(q_nom)ᵀ)``, ``θ̂ = mean_k θ_k``; covariance from the spread.
    """

    name = "naive"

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
    return np.einsum("mji,mjk,mkl->il", a, pinv, a)


def wahba_attitude(measured: FloatArray, catalog: FloatArray,
                   weights: FloatArray | None = None) -> FloatArray:
    """SVD solution of Wahba's problem: ``R`` (tracker in icrf) minimising Σ w |c − R m|²."""
    w = np.ones(len(measured)) if weights is None else np.asarray(weights, dtype=np.float64)
    b = (catalog * w[:, None]).T @ measured
    u, _, vt = np.linalg.svd(b)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


class WahbaEstimator(Estimator):
    """Full star vectors: each tracker's attitude by SVD, relative attitude, weighted mean.

    Per exposure ``R_rel = R_refᵀ R_name`` from the two SVD attitudes, ``θ_k = Log(R_rel R_nomᵀ)``
    with covariance ``J_ref⁻¹ + R J_name⁻¹ Rᵀ`` (both in P1); ``θ̂`` the information-weighted mean.
    Needs at least two stars in each tracker.
    """

    name = "wahba"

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
        from .rotations import matrix_to_quat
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
        self.theta_rad = np.linalg.solve(self.information, self.info_vector)
        self.shape_rad2 = COVARIANCE_ELLIPSOID_SCALE * np.linalg.inv(self.information)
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


def make_estimator(name: str, initial_radius_rad: float, process_rate_rad_s: float = 0.0,
                   criterion: str = "volume") -> Estimator:
    """Estimator by name (one of :data:`ESTIMATORS`)."""
    table = {"guaranteed": GuaranteedObserver, "paper": PaperObserver,
             "paper_tuned": PaperTunedObserver, "hybrid": HybridEstimator, "gls": GlsEstimator,
             "rls": RlsEstimator, "naive": NaiveEstimator, "wahba": WahbaEstimator}
    if name not in table:
        raise ValueError(f"Expected estimator to be one of {ESTIMATORS}, got {name!r}.")
    cls = table[name]
    if issubclass(cls, (SetMembershipEstimator, HybridEstimator)):
        return cls(initial_radius_rad, process_rate_rad_s, criterion)
    return cls(initial_radius_rad, process_rate_rad_s)
