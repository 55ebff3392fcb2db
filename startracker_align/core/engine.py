"""The alignment engine: exposure synchronisation + one estimator per pair ``<ref>-<name>``.

This is the single code path of the live ``alignment_node`` and of the offline
``startracker-align process``: both turn each incoming message into one call of
:meth:`AlignmentEngine.add_attitude` or :meth:`AlignmentEngine.add_stars`, in arrival order,
and publish what it returns. All timing is in header stamps (and the caller's receive time for
the future/age checks), never in wall-clock time read here, so the same message sequence gives
bit-identical estimates live and offline.

Synchronisation. An exposure of a tracker is complete when both its attitude and its stars with
the identical stamp have arrived. A complete exposure of ``<ref>`` and one of ``<name>`` whose
stamps differ by at most ``sync_tolerance_s`` form a matched exposure of the pair, which
updates that pair's estimator once. Exposures (complete or not) older than the newest stamp seen
minus ``sync_timeout_s`` are dropped and counted (``unmatched_exposure``,
``incomplete_exposure``). Stamps not newer than the pair's last update are dropped
(``stamp_repeated`` / ``stamp_out_of_order``).

Every dropped message or exposure is counted in :attr:`AlignmentEngine.counters`
(``counters[tracker][reason]``) and leaves the estimate unchanged.
"""

from __future__ import annotations

import functools
import json
import math
from collections import Counter, defaultdict, deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import write_text_atomic
from .attitude import ExposureFusion, FusedAttitude
from .config import AlignmentConfig
from .ellipsoid import is_spd, semi_axes_rad, semi_axes_rad_many
from .estimators import (ExposureContext, ExposureReport, NoiseModel, make_estimator)
from .reasons import DropReason, InfoCount
from .rotations import (ARCSEC_PER_RAD, arcsec_to_rad, quat_canonical, quat_conjugate,
                        quat_multiply, rotvec_compose_canonical,
                        rotvec_compose_canonical_floats, validate_unit_quat)
from .types import (UNIT_VECTOR_TOLERANCE, FloatArray, StarFrame, TrackerExposure,
                    record_maker)

#: q_nom before it is known (never written).
_IDENTITY_XYZW: FloatArray = np.array([0.0, 0.0, 0.0, 1.0])
_IDENTITY_XYZW.setflags(write=False)
_F64 = np.dtype(np.float64)
#: ``ExposureContext(*values)`` with every field given, built per update without the frozen
#: ``__init__``'s per-field ``object.__setattr__`` (:func:`~.types.record_maker`: the same
#: record; measured 0.75 against 0.94 µs. Not for the 4-field ``TrackerExposure``: no faster)
_context = record_maker(ExposureContext)

STATE_FORMAT = "startracker_align.state"
STATE_VERSION = 1
#: Fused attitudes kept until taken (:meth:`AlignmentEngine.take_fused_attitudes`); older ones
#: are dropped. One exposure completes at most one, so any caller that takes them after each
#: message loses none.
FUSED_BUFFER = 64


class StateError(ValueError):
    """A state file or state dict that cannot be trusted (corrupt, mismatched, other version)."""


@dataclass(frozen=True)
class PairUpdate:
    """The outputs of one update of pair ``<reference>-<tracker>`` (published together).

    Attributes:
        tracker, reference: names.
        stamp_ns: stamp of the aligned tracker's exposure used last.
        relative_attitude_xyzw: ``(4,)`` q_rel estimate, orientation of tracker in reference.
        misalignment_xyzw: ``(4,)`` q_err = Exp(θ̂).
        misalignment_rotvec_rad: ``(3,)`` θ̂ (rad, reference frame).
        ellipsoid_rad2: ``(3, 3)`` P (rad²).
        semi_axes_arcsec: ``(3,)`` ascending semi-axes of P (arcsec); a property, computed
            from ``ellipsoid_rad2`` at its first read (most updates are never asked for it:
            an eigen-decomposition per update saved), or set in bulk by
            :func:`fill_semi_axes`. Do not write ``ellipsoid_rad2`` in place before.
        frames: exposures used so far; pairs_used/rejected, stars_rejected: of this exposure.
        consistent: False when this exposure found the ellipsoid inconsistent (and inflated it).
        inflations: inflations done in this exposure.
        guaranteed: whether ``ellipsoid_rad2`` is a guaranteed set (else a 3-σ region).
        feasible_set_vertices_rad: ``(N, 3)`` vertices of the exact feasible set of θ (rad,
            reference frame; every one inside ``ellipsoid_rad2``); ``(0, 3)`` for an estimator
            without one.
    """

    tracker: str
    reference: str
    stamp_ns: int
    relative_attitude_xyzw: FloatArray
    misalignment_xyzw: FloatArray
    misalignment_rotvec_rad: FloatArray
    ellipsoid_rad2: FloatArray
    frames: int
    pairs_used: int
    pairs_rejected: int
    stars_rejected: int
    consistent: bool
    inflations: int
    guaranteed: bool
    feasible_set_vertices_rad: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    @functools.cached_property
    def semi_axes_arcsec(self) -> FloatArray:
        """``(3,)`` ascending semi-axes of ``ellipsoid_rad2`` (arcsec)."""
        axes: FloatArray = semi_axes_rad(self.ellipsoid_rad2) * ARCSEC_PER_RAD
        return axes


#: ``PairUpdate(*values)`` with every field given (:func:`record_maker`: the same record; the
#: engine builds one per update: measured 0.9 against 1.7 µs)
_pair_update = record_maker(PairUpdate)


def fill_semi_axes(updates: Sequence[PairUpdate]) -> None:
    """Compute :attr:`PairUpdate.semi_axes_arcsec` of every update not yet asked for it, with
    one stacked eigenvalue call (the values of the property, bit for bit:
    :func:`~startracker_align.core.ellipsoid.semi_axes_rad_many`)."""
    todo = [u for u in updates if "semi_axes_arcsec" not in u.__dict__]
    if not todo:
        return
    axes = semi_axes_rad_many([u.ellipsoid_rad2 for u in todo]) * ARCSEC_PER_RAD
    for u, a in zip(todo, axes):
        # the cached_property's own slot (a frozen dataclass: not through __setattr__)
        u.__dict__["semi_axes_arcsec"] = a


class PairAligner:
    """State of one pair: q_nom, the estimator, counters."""

    def __init__(self, cfg: AlignmentConfig, name: str) -> None:
        self.cfg = cfg
        self.name = name
        self.reference = cfg.reference_tracker
        tref, tname = cfg.tracker(self.reference), cfg.tracker(name)
        self.noise_ref = NoiseModel(float(arcsec_to_rad(tref.measurement_bound_arcsec)),
                                    float(arcsec_to_rad(tref.noise_sigma_arcsec)),
                                    tref.noise_model)
        self.noise_other = NoiseModel(float(arcsec_to_rad(tname.measurement_bound_arcsec)),
                                      float(arcsec_to_rad(tname.noise_sigma_arcsec)),
                                      tname.noise_model)
        self.q_nom_param = (None if tname.nominal_relative_attitude is None
                            else np.asarray(tname.nominal_relative_attitude, dtype=np.float64))
        self.estimator = make_estimator(
            cfg.estimator, float(np.radians(cfg.initial_bound_arcmin / 60.0)),
            float(arcsec_to_rad(cfg.misalignment_rate_bound_arcsec_s)), cfg.ellipsoid_criterion)
        self.reset()

    def reset(self) -> None:
        """Back to q_nom (the parameter; or learned again from the next exposure) and P0."""
        self.q_nom = None if self.q_nom_param is None else self.q_nom_param.copy()
        self.estimator.reset()
        self.frames = 0
        self.last_stamp_ns: int | None = None
        self.last_report = ExposureReport()
        self.total_pairs_used = 0
        self.total_pairs_rejected = 0
        self.total_stars_rejected = 0
        self.total_inflations = 0
        self._relative_cache: tuple[Any, tuple[FloatArray, FloatArray, FloatArray]] | None = None

    def update(self, ref: TrackerExposure, other: TrackerExposure) -> PairUpdate | None:
        """Process one matched exposure; ``None`` when it carried no usable pair."""
        if self.q_nom is None:
            # the paper's Q̂_IP: q_nom from the attitude quaternions of the first exposure
            self.q_nom = quat_canonical(quat_multiply(quat_conjugate(ref.attitude_xyzw),
                                                      other.attitude_xyzw))
        dt_s = 0.0 if self.last_stamp_ns is None else (other.stamp_ns - self.last_stamp_ns) * 1e-9
        ctx = _context(ref, other, self.q_nom, self.noise_ref, self.noise_other,
                       self.cfg.pairing, dt_s)
        est = self.estimator
        before = est.snapshot()
        report = est.update(ctx)
        # an update may certify the very arrays it published (Estimator.certified_state: the
        # compiled call ran these same tests); read once, then cleared, and used only for them
        cert = est.certified_state
        if cert is not None:
            est.certified_state = None
        if not ((cert is not None and cert[0] is est.theta_rad and cert[1] is est.shape_rad2)
                or (all(map(math.isfinite, np.asarray(est.theta_rad).ravel().tolist()))
                    and is_spd(est.shape_rad2))):
            # never publish NaN or a broken P: roll back this exposure (counted by the caller)
            est.restore(before)
            raise FloatingPointError("estimator produced a non-finite or non-SPD state")
        self.last_report = report
        self.last_stamp_ns = other.stamp_ns
        if report.pairs_used == 0 and est.uses_pairs:
            return None
        self.frames += 1
        self.total_pairs_used += report.pairs_used
        self.total_pairs_rejected += report.pairs_rejected
        self.total_stars_rejected += report.stars_rejected
        self.total_inflations += report.inflations
        return self.output(other.stamp_ns)

    def relative_attitude(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(θ̂, q_err, q_rel)`` of the current estimate (copies; see :class:`PairUpdate`)."""
        theta, q_err, q_rel = self._relative_attitude()
        return theta.copy(), q_err.copy(), q_rel.copy()

    def _relative_attitude(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """:meth:`relative_attitude` without the copies: arrays shared with the next call for
        the same ``θ̂`` and ``q_nom``; never write them, never hand them out.

        Computed once per estimate: the update publishes it and the fused attitude of the same
        exposure reads it again. Keyed on the exact bytes of ``θ̂`` and ``q_nom`` (not on array
        identity: an estimator may write its state in place).
        """
        theta = np.asarray(self.estimator.theta_rad, dtype=np.float64)
        q_nom = self.q_nom if self.q_nom is not None else _IDENTITY_XYZW
        key = (theta.shape, theta.tobytes(), q_nom.tobytes())
        cached = self._relative_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        # quat_canonical(rotvec_to_quat(θ)) and quat_canonical(quat_multiply(q_err, q_nom)):
        # on the plain floats when the shapes are those rotvec_compose_canonical takes (its own
        # body; anything else goes to it, which says what is wrong)
        if theta.shape == (3,) and q_nom.shape == (4,) and q_nom.dtype == _F64:
            e, r = rotvec_compose_canonical_floats(theta.tolist(), q_nom.tolist())
            q_err, q_rel = np.array(e), np.array(r)
        else:
            q_err, q_rel = rotvec_compose_canonical(theta, q_nom)
        value = (theta.copy(), q_err, q_rel)
        self._relative_cache = (key, value)
        return value

    def output(self, stamp_ns: int) -> PairUpdate:
        """The current estimate as a :class:`PairUpdate`."""
        theta, q_err, q_rel = self.relative_attitude()
        est, r = self.estimator, self.last_report
        return _pair_update(self.name, self.reference, int(stamp_ns), q_rel, q_err, theta,
                            est.shape_rad2.copy(), self.frames, r.pairs_used,
                            r.pairs_rejected, r.stars_rejected, r.ellipsoid_consistent,
                            r.inflations, bool(est.guaranteed),
                            est.feasible_set_vertices_rad.copy())

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state of this pair."""
        return {"q_nom_xyzw": None if self.q_nom is None else [float(x) for x in self.q_nom],
                "frames": self.frames, "last_stamp_ns": self.last_stamp_ns,
                "estimator": self.estimator.state_dict()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore; raises :class:`StateError` on anything that does not fit."""
        try:
            q = d["q_nom_xyzw"]
            try:
                q_nom = None if q is None else validate_unit_quat(q, "q_nom_xyzw")
            except ValueError as exc:
                raise StateError(f"q_nom_xyzw is not a unit quaternion: {exc}") from None
            if self.q_nom_param is not None and q_nom is not None and \
                    abs(abs(float(q_nom @ self.q_nom_param)) - 1.0) > 1e-12:
                raise StateError("state was made with another nominal_relative_attitude")
            frames = int(d["frames"])
            last = d["last_stamp_ns"]
            last = None if last is None else int(last)
            if frames < 0:
                raise StateError("negative frame count")
            self.estimator.load_state_dict(d["estimator"])
        except StateError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"pair {self.reference}-{self.name}: {exc}") from None
        self.q_nom, self.frames, self.last_stamp_ns = q_nom, frames, last


class _Pending:
    __slots__ = ("attitude", "stars", "used_by", "matched")

    def __init__(self) -> None:
        self.attitude: FloatArray | None = None
        self.stars: StarFrame | None = None
        self.used_by: set[str] = set()
        #: reference slots: the exposures matched to it, by tracker (None once fused)
        self.matched: dict[str, TrackerExposure] | None = {}


class AlignmentEngine:
    """Synchroniser + aligners for one reference and N aligned trackers."""

    def __init__(self, cfg: AlignmentConfig) -> None:
        self.cfg = cfg
        self.pairs: dict[str, PairAligner] = {n: PairAligner(cfg, n) for n in cfg.trackers}
        #: drops by tracker and reason (every drop is counted exactly once)
        self.counters: defaultdict[str, Counter[DropReason]] = defaultdict(Counter)
        #: what the screening of used exposures counted, by tracker (not drops)
        self.info_counts: defaultdict[str, Counter[InfoCount]] = defaultdict(Counter)
        self._pending: dict[str, dict[int, _Pending]] = {t: {} for t in cfg.all_trackers}
        self._newest_ns: int | None = None
        #: None: nothing pending; else a stamp <= every pending one (``_evict``'s screen: a
        #: slot's stamp lowers it, the pops leave it a lower bound, ``_evict`` makes it exact)
        self._pending_low_ns: int | None = None
        self._tol_ns = int(round(cfg.sync_tolerance_s * 1e9))
        self._timeout_ns = int(round(cfg.sync_timeout_s * 1e9))
        # the receive-time limits of _slot, as it compares them (float ns; the cfg is frozen)
        self._future_tol_ns = cfg.stamp_future_tolerance_s * 1e9
        self._max_age_ns = cfg.stamp_max_age_s * 1e9 if cfg.stamp_max_age_s > 0 else None
        self.last_receive_ns: dict[str, int] = {}
        #: fused attitudes not yet taken, the newest FUSED_BUFFER (a caller that never takes
        #: them must not grow the engine's memory)
        self._fused: deque[FusedAttitude] = deque(maxlen=FUSED_BUFFER)
        #: :meth:`_fusion`'s prepared fusions, by tracker list
        self._fusion_plans: dict[tuple[str, ...], ExposureFusion] = {}

    # -- counting ---------------------------------------------------------------------
    def reject(self, tracker: str, reason: DropReason) -> None:
        """Count a dropped message/exposure of ``tracker`` for ``reason`` (shell-side checks
        too)."""
        self.counters[tracker][reason] += 1

    def counter_totals(self) -> dict[str, int]:
        """Drop counts by reason, summed over trackers."""
        tot: dict[str, int] = defaultdict(int)
        for per in self.counters.values():
            for k, v in per.items():
                tot[k] += v
        return dict(tot)

    # -- input ------------------------------------------------------------------------
    def add_attitude(self, tracker: str, stamp_ns: int, q_xyzw: FloatArray,
                     receive_ns: int | None = None, *,
                     prevalidated: bool = False) -> list[PairUpdate]:
        """An attitude message (orientation of ``tracker`` in icrf) of exposure ``stamp_ns``.

        ``prevalidated=True`` only from a caller that has proven ``q_xyzw`` a float64 ``(4,)``
        array passing :func:`validate_unit_quat` (same rule, same tolerance): the check is then
        not made a second time (:class:`startracker_align.feed.EngineFeed`, whose adapters
        make it). Every other check is made either way.
        """
        if prevalidated:
            q = q_xyzw
        else:
            try:
                q = validate_unit_quat(q_xyzw, "q_xyzw")
            except ValueError:
                if tracker in self._pending:
                    self.reject(tracker, DropReason.BAD_ATTITUDE)
                else:
                    self.reject(tracker, DropReason.UNKNOWN_TRACKER)
                return []
        slot = self._slot(tracker, stamp_ns, receive_ns, "attitude")
        if slot is None:
            return []
        slot.attitude = q
        if slot.stars is None:          # (most attitudes come first: nothing to complete)
            return []
        return self._try_complete(tracker, stamp_ns, slot)

    def add_stars(self, tracker: str, stamp_ns: int, stars: StarFrame,
                  receive_ns: int | None = None, *,
                  prevalidated: bool = False) -> list[PairUpdate]:
        """The identified stars of exposure ``stamp_ns`` of ``tracker``.

        ``prevalidated=True`` only from a caller that has proven the star vectors finite and
        unit within :data:`~startracker_align.core.types.UNIT_VECTOR_TOLERANCE` as
        :func:`_star_problem` tests it, and the non-zero ids distinct: those value checks are
        then not made a second time (:meth:`startracker_align.feed.EngineFeed.many`, whose
        batch adapter makes them with a margin). The star count and every other check are
        made either way.
        """
        if tracker in self._pending:
            problem = _star_problem(stars, self.cfg.max_stars_per_frame, prevalidated)
            if problem:
                self.reject(tracker, problem)
                return []
        slot = self._slot(tracker, stamp_ns, receive_ns, "stars")
        if slot is None:
            return []
        slot.stars = stars
        return self._try_complete(tracker, stamp_ns, slot)

    def _slot(self, tracker: str, stamp_ns: int, receive_ns: int | None,
              kind: str) -> _Pending | None:
        pend = self._pending.get(tracker)
        if pend is None:
            self.reject(tracker, DropReason.UNKNOWN_TRACKER)
            return None
        if type(stamp_ns) is not int:       # (a plain int: nothing to test or convert)
            if not isinstance(stamp_ns, (int, np.integer)) or stamp_ns < 0:
                self.reject(tracker, DropReason.BAD_STAMP)
                return None
            stamp_ns = int(stamp_ns)
        elif stamp_ns < 0:
            self.reject(tracker, DropReason.BAD_STAMP)
            return None
        if receive_ns is not None:
            self.last_receive_ns[tracker] = int(receive_ns)
            if stamp_ns - receive_ns > self._future_tol_ns:
                self.reject(tracker, DropReason.STAMP_IN_FUTURE)
                return None
            if self._max_age_ns is not None and receive_ns - stamp_ns > self._max_age_ns:
                self.reject(tracker, DropReason.STAMP_TOO_OLD)
                return None
        last = self._last_stamp_for(tracker)
        if last is not None and stamp_ns <= last:
            self.reject(tracker, DropReason.STAMP_REPEATED if stamp_ns == last
                        else DropReason.STAMP_OUT_OF_ORDER)
            return None
        if self._newest_ns is not None and stamp_ns < self._newest_ns - self._timeout_ns:
            self.reject(tracker, DropReason.STAMP_STALE)
            return None
        slot = pend.get(stamp_ns)
        if slot is None:
            slot = pend[stamp_ns] = _Pending()
            low = self._pending_low_ns
            if low is None or stamp_ns < low:
                self._pending_low_ns = stamp_ns
        elif getattr(slot, kind) is not None:
            self.reject(tracker, DropReason.DUPLICATE_MESSAGE)
            return None
        if self._newest_ns is None or stamp_ns > self._newest_ns:
            self._newest_ns = stamp_ns
            self._evict()
        return slot

    def _last_stamp_for(self, tracker: str) -> int | None:
        """Stamp below which nothing of ``tracker`` can still be used."""
        if tracker == self.cfg.reference_tracker:
            # the oldest pair's last stamp; None while some pair has none (one pass, no lists)
            floor: int | None = None
            for p in self.pairs.values():
                last = p.last_stamp_ns
                if last is None:
                    return None
                if floor is None or last < floor:
                    floor = last
            return floor
        return self.pairs[tracker].last_stamp_ns

    def _try_complete(self, tracker: str, stamp_ns: int, slot: _Pending) -> list[PairUpdate]:
        """The updates the exposure ``stamp_ns`` of ``tracker`` completes; ``slot``: its pending
        slot (``_slot`` has just returned it)."""
        if slot.attitude is None or slot.stars is None:
            return []
        out: list[PairUpdate] = []
        ref = self.cfg.reference_tracker
        if tracker == ref:
            ref_slot, ref_stamp = slot, stamp_ns
            for name in self.cfg.trackers:
                s2 = self._find(name, stamp_ns)
                if s2 is not None:
                    out += self._update_pair(name, stamp_ns, s2)
        else:
            s1 = self._find(ref, stamp_ns)
            if s1 is None:
                return out
            ref_slot, ref_stamp = self._pending[ref][s1], s1
            out += self._update_pair(tracker, s1, stamp_ns)
        self._fuse_if_complete(ref_slot, ref_stamp)
        return out

    def _fuse_if_complete(self, slot: _Pending, ref_stamp: int) -> None:
        """Once every pair has taken this reference exposure: its fused attitude (issue 12)."""
        if (not self.cfg.fused_attitude or slot.matched is None
                or not slot.used_by.issuperset(self.cfg.trackers)):
            return
        matched, slot.matched = slot.matched, None
        ref = self.cfg.reference_tracker
        names = [n for n in self.cfg.trackers if n in matched and self.pairs[n].q_nom is not None]
        estimates: list[tuple[FloatArray, FloatArray, FloatArray]] = []
        exposures = [matched[ref]]          # (with the estimates, in one pass over names)
        for n in names:
            p = self.pairs[n]
            # what output() published (the same arrays: fusing only reads them); the
            # covariance as the estimator gives it: fuse_arrays symmetrises it as
            # estimate_covariance_rad2 does (in the kernel), without an AlignmentEstimate
            theta, _, q_rel = p._relative_attitude()
            estimates.append((q_rel, theta, p.estimator.estimate_covariance_rad2))
            exposures.append(matched[n])
        try:
            # validate=False (ExposureFusion's): the stars passed _star_problem, q_rel is unit
            # by construction and the covariance is that of an estimator state that passed the
            # SPD check
            self._fused.append(self._fusion(names).fuse_arrays(exposures, estimates))
        except (ValueError, np.linalg.LinAlgError):
            self.reject(ref, DropReason.ATTITUDE_NOT_FUSED)

    def _fusion(self, names: list[str]) -> ExposureFusion:
        """The prepared :func:`fuse_exposure` of the reference and the aligned trackers
        ``names`` (the noise models of the pairs: fixed by the configuration), made at the
        first exposure that needs it (usually one for the engine's life)."""
        key = tuple(names)
        fusion = self._fusion_plans.get(key)
        if fusion is None:
            ref = self.cfg.reference_tracker
            noise = {ref: self.pairs[self.cfg.trackers[0]].noise_ref,
                     **{n: self.pairs[n].noise_other for n in names}}
            fusion = self._fusion_plans[key] = ExposureFusion(ref, [ref, *names], noise)
        return fusion

    def take_fused_attitudes(self) -> list[FusedAttitude]:
        """The fused attitudes completed since the last call (oldest first), then forgotten.

        One per reference exposure that every pair has taken (``fused_attitude`` on); the
        shell publishes them with the pair updates of the same call.
        """
        if not self._fused:         # most messages complete none
            return []
        out = list(self._fused)
        self._fused.clear()
        return out

    def _find(self, tracker: str, stamp_ns: int) -> int | None:
        pend = self._pending[tracker]
        slot = pend.get(stamp_ns)
        if slot is not None:        # the identical stamp: the only candidate (no sort of one)
            return stamp_ns if slot.attitude is not None and slot.stars is not None else None
        if not pend:                # nothing pending: no candidate (no list, no sort)
            return None
        cands = [s for s in pend if abs(s - stamp_ns) <= self._tol_ns]
        for s in sorted(cands, key=lambda s: abs(s - stamp_ns)):
            slot = pend[s]
            if slot.attitude is not None and slot.stars is not None:
                return s
        return None

    def _update_pair(self, name: str, ref_stamp: int, other_stamp: int) -> list[PairUpdate]:
        ref = self.cfg.reference_tracker
        aligner = self.pairs[name]
        rs, os_ = self._pending[ref][ref_stamp], self._pending[name][other_stamp]
        if name in rs.used_by or "done" in os_.used_by:
            return []
        if aligner.last_stamp_ns is not None and other_stamp <= aligner.last_stamp_ns:
            self.reject(name, DropReason.STAMP_OUT_OF_ORDER)
            return []
        rs.used_by.add(name)
        os_.used_by.add("done")
        e1 = TrackerExposure(ref, ref_stamp, rs.attitude, rs.stars)  # type: ignore[arg-type]
        e2 = TrackerExposure(name, other_stamp, os_.attitude, os_.stars)  # type: ignore[arg-type]
        if rs.matched is not None:
            rs.matched[ref] = e1
            rs.matched[name] = e2
        if e1.stars.count == 0 or e2.stars.count == 0:
            self.reject(name, DropReason.TOO_FEW_STARS)
            aligner.last_stamp_ns = other_stamp
            return []
        try:
            upd = aligner.update(e1, e2)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            self.reject(name, DropReason.NUMERICAL_FAILURE)
            return []
        report, info = aligner.last_report, self.info_counts[name]
        if report.pairs_rejected:
            info[InfoCount.PAIRS_REJECTED] += report.pairs_rejected
        if report.stars_rejected:
            self.counters[name][DropReason.STARS_REJECTED] += report.stars_rejected
        if report.inflations:
            info[InfoCount.ELLIPSOID_INFLATIONS] += report.inflations
        if upd is None:
            self.reject(name, DropReason.NO_USABLE_PAIRS)
            return []
        self._drop_older(ref, name, ref_stamp, other_stamp)
        return [upd]

    def _drop_older(self, ref: str, name: str, ref_stamp: int, other_stamp: int) -> None:
        """Drop the aligned tracker's exposures up to the one used, and reference exposures that
        every pair has passed."""
        pend = self._pending[name]
        if len(pend) == 1:
            # the usual case: the one pending exposure is the one used (``_update_pair`` read
            # its slot, nothing has popped it since), which the loop below would pop uncounted
            pend.clear()
        else:
            for s in [s for s in pend if s <= other_stamp]:
                slot = pend.pop(s)
                if s != other_stamp:
                    self.reject(name, DropReason.UNMATCHED_EXPOSURE if slot.stars is not None
                                and slot.attitude is not None
                                else DropReason.INCOMPLETE_EXPOSURE)
        floor = self._last_stamp_for(ref)
        if floor is not None:
            rp = self._pending[ref]
            for s in [s for s in rp if s <= floor]:
                slot = rp.pop(s)
                if not slot.used_by:
                    self.reject(ref, DropReason.UNMATCHED_EXPOSURE if slot.stars is not None and
                                slot.attitude is not None else DropReason.INCOMPLETE_EXPOSURE)

    def _evict(self) -> None:
        assert self._newest_ns is not None
        limit = self._newest_ns - self._timeout_ns
        low = self._pending_low_ns
        if low is None or low >= limit:
            # every pending stamp is >= low >= limit (or none is pending): the loop below would
            # pop nothing
            return
        for tracker, pend in self._pending.items():
            for s in [s for s in pend if s < limit]:
                slot = pend.pop(s)
                if slot.used_by:
                    # a reference exposure that some pair used is not lost: a silent aligned
                    # tracker is reported by its own silence, not by the healthy pairs' drops
                    continue
                self.reject(tracker, DropReason.UNMATCHED_EXPOSURE if slot.stars is not None and
                            slot.attitude is not None else DropReason.INCOMPLETE_EXPOSURE)
        # the bound exact again (None when nothing is left)
        self._pending_low_ns = min((s for pend in self._pending.values() for s in pend),
                                   default=None)

    # -- control ------------------------------------------------------------------------
    def reset(self) -> None:
        """Every pair back to q_nom and P0; pending exposures dropped."""
        for p in self.pairs.values():
            p.reset()
        for pend in self._pending.values():
            pend.clear()
        self._pending_low_ns = None
        self._newest_ns = None
        self._fused.clear()

    def outputs(self) -> list[PairUpdate]:
        """Current estimate of every pair that has one (e.g. after loading a state)."""
        return [p.output(p.last_stamp_ns or 0) for p in self.pairs.values() if p.frames > 0]

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state: version, pair names, configuration fingerprint, per-pair state."""
        return {"format": STATE_FORMAT, "version": STATE_VERSION,
                "reference": self.cfg.reference_tracker,
                "fingerprint": self._fingerprint(),
                "pairs": {n: p.state_dict() for n, p in self.pairs.items()}}

    def _fingerprint(self) -> dict[str, Any]:
        c = self.cfg
        return {"estimator": c.estimator, "pairing": c.pairing,
                "trackers": list(c.trackers),
                "bounds_arcsec": {t: c.tracker(t).measurement_bound_arcsec
                                  for t in c.all_trackers}}

    def load_state_dict(self, d: Any) -> None:
        """Restore all pairs or none; raises :class:`StateError` saying why."""
        if not isinstance(d, dict) or d.get("format") != STATE_FORMAT:
            raise StateError("not a startracker_align state")
        if d.get("version") != STATE_VERSION:
            raise StateError(f"state version {d.get('version')!r}, expected {STATE_VERSION}")
        if d.get("reference") != self.cfg.reference_tracker:
            raise StateError(f"state is for reference {d.get('reference')!r}, "
                             f"not {self.cfg.reference_tracker!r}")
        if d.get("fingerprint") != self._fingerprint():
            raise StateError("state was made with other trackers/estimator/pairing/bounds")
        pairs = d.get("pairs")
        if not isinstance(pairs, dict) or set(pairs) != set(self.pairs):
            raise StateError("state has other tracker pairs")
        backup = {n: p.state_dict() for n, p in self.pairs.items()}
        try:
            for n, p in self.pairs.items():
                p.load_state_dict(pairs[n])
        except StateError:
            for n, p in self.pairs.items():
                if backup[n]["frames"]:
                    p.load_state_dict(backup[n])
                else:
                    p.reset()
            raise


#: Frames of at most this many stars are first screened by :func:`_plainly_unit` (plain
#: floats beat numpy's per-call overhead up to about this count; measured: 1.5 µs against
#: 4.3 µs at 5 stars, 4.1 against 4.6 at 16).
_PLAIN_SCREEN_MAX_STARS = 16
#: :func:`_plainly_unit`'s acceptance limit on ``|‖v‖² − 1|``: the engine's tolerance less a
#: margin far above the two evaluations' possible difference (< 1e-15, see there).
_PLAIN_SCREEN_LIMIT = 2 * UNIT_VECTOR_TOLERANCE - 1e-12


def _plainly_unit(measured: FloatArray, catalog: FloatArray) -> bool:
    """True only when :func:`_star_problem`'s numpy test certainly finds every row of the
    ``(m, 3)`` ``measured`` and ``catalog`` unit (``|‖v‖² − 1| <= 2 UNIT_VECTOR_TOLERANCE``,
    all finite); False = not known, the numpy test decides.

    Proof that True implies the numpy verdict: ``p = fl(x² + y² + z²)`` (this order) and
    numpy's ``e`` (einsum's order, possibly fused) are each within ``γ₃ s`` of the exact
    ``s = x² + y² + z²`` (three non-negative products in any order; ``γ₃ = 3u / (1 − 3u) <
    3.4e-16``), so ``|p − e| < 6.8e-16 s``. Accepted rows have ``|p − 1| <=`` the limit, so
    ``s < 1.01`` and ``|e − 1| < 2 UNIT_VECTOR_TOLERANCE − 1e-12 + 7e-16``: within the
    tolerance (both ``p − 1`` and ``e − 1`` are exact, Sterbenz, ``p, e ∈ [0.5, 2]``). A NaN or
    an infinity fails the comparison here, so it goes to the numpy test (which says which).
    """
    limit = _PLAIN_SCREEN_LIMIT
    for rows in (measured.tolist(), catalog.tolist()):
        for x, y, z in rows:
            if not abs(x * x + y * y + z * z - 1.0) <= limit:
                return False
    return True


def _star_problem(stars: StarFrame, max_stars: int,
                  values_checked: bool = False) -> DropReason | None:
    """Drop reason when a star frame is unusable, else ``None``.

    Cheap re-checks of what the adapters already validate, so that any caller of the engine
    (not only the ROS shell) is held to the contract: one stacked array, one pass each.
    ``values_checked``: the caller proved the value checks (finite, unit, distinct ids; see
    :meth:`AlignmentEngine.add_stars`); only the count is checked.
    """
    count = stars.count
    if count > max_stars:
        return DropReason.TOO_MANY_STARS
    if count == 0 or values_checked:
        return None
    if not (count <= _PLAIN_SCREEN_MAX_STARS
            and _plainly_unit(stars.measured_unit, stars.catalog_unit)):
        v = np.concatenate((stars.measured_unit, stars.catalog_unit))
        # |‖v‖² − 1| ≈ 2 |‖v‖ − 1| to first order: the squared norm needs no square root
        # (formed in place in the array of the norms: the same values as np.abs(‖v‖² − 1.0))
        sq = np.einsum("ij,ij->i", v, v)
        sq -= 1.0
        deviation = float(np.abs(sq, out=sq).max())
        # A deviation within the tolerance (not NaN) proves every component finite (a NaN or
        # an infinity makes its ‖v‖² NaN or infinite): the finite test is only needed
        # otherwise, and comes first there (a huge finite vector is not unit, an infinite one
        # is not finite).
        if not deviation <= 2 * UNIT_VECTOR_TOLERANCE:
            if not np.isfinite(v).all():
                return DropReason.NON_FINITE_VALUE
            return DropReason.NON_UNIT_VECTOR
    # plain ints: a set of the non-zero ids of a few stars is cheaper than numpy masking
    ids = [i for i in stars.star_id.tolist() if i != 0]
    if len(set(ids)) != len(ids):
        return DropReason.DUPLICATE_STAR_ID
    return None


def save_state_file(path: str | Path, state: dict[str, Any]) -> None:
    """Write ``state`` as JSON atomically (:func:`startracker_align.core.atomic.atomic_path`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(state, allow_nan=False))


def load_state_file(path: str | Path) -> Any:
    """Read a state file (the JSON document, checked by :meth:`AlignmentEngine.load_state_dict`);
    raises :class:`StateError` for a missing, truncated or corrupt one."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise StateError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StateError(f"{path}: unreadable ({exc.__class__.__name__})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise StateError(f"{path}: corrupt JSON ({exc.msg} at char {exc.pos})") from None
