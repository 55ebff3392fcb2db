"""The engine's per-exposure Python around the estimator made leaner (issue 11) takes the
decisions and gives the bits of the code it replaces.

The reference is that code itself (``_ReferenceEngine`` / ``_ReferencePair`` below: the
synchroniser's ``add_attitude``, ``add_stars``, ``_slot``, ``_try_complete``, ``_find``,
``_update_pair``, ``_drop_older``, ``_evict``, ``reset`` and the pair's ``update``, ``output`` and
relative attitude as they were before, with ``TrackerExposure(...)``, ``ExposureContext(...)``,
``PairUpdate(...)`` and the numpy SPD test). Both engines take the same random message streams —
reordered, duplicated, missing, jittered, stale, from the future or too old, with bad stamps,
unknown trackers and empty frames — and must return the same updates (every field, bit for
bit), the same fused attitudes, drop counters, screening counts, pending exposures and states
after every message.
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import (_IDENTITY_XYZW, AlignmentEngine, PairAligner,
                                           PairUpdate, _Pending, _star_problem)
from startracker_align.core.estimators import ExposureContext, NoiseModel
from startracker_align.core.reasons import DropReason, InfoCount
from startracker_align.core.rotations import (quat_canonical, quat_conjugate, quat_multiply,
                                              rotvec_compose_canonical,
                                              rotvec_compose_canonical_floats,
                                              validate_unit_quat)
from startracker_align.core.simulator import load_scenario
from startracker_align.core.types import StarFrame, TrackerExposure, record_maker

from test_engine_fastpaths import _is_spd_reference  # the numpy form of before


# -- the code before (the references) ----------------------------------------------------------
class _ReferencePair(PairAligner):
    """:class:`PairAligner`'s update and output as they were."""

    def update(self, ref, other):
        if self.q_nom is None:
            self.q_nom = quat_canonical(quat_multiply(quat_conjugate(ref.attitude_xyzw),
                                                      other.attitude_xyzw))
        dt_s = 0.0 if self.last_stamp_ns is None else (other.stamp_ns - self.last_stamp_ns) * 1e-9
        ctx = ExposureContext(ref, other, self.q_nom, self.noise_ref, self.noise_other,
                              self.cfg.pairing, dt_s)
        est = self.estimator
        before = est.snapshot()
        report = est.update(ctx)
        if not (all(map(math.isfinite, np.asarray(est.theta_rad).ravel().tolist()))
                and _is_spd_reference(est.shape_rad2)):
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

    def _relative_attitude(self):
        theta = np.asarray(self.estimator.theta_rad, dtype=np.float64)
        q_nom = self.q_nom if self.q_nom is not None else _IDENTITY_XYZW
        key = (theta.shape, theta.tobytes(), q_nom.tobytes())
        cached = self._relative_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        theta = theta.copy()
        q_err, q_rel = rotvec_compose_canonical(theta, q_nom)
        value = (theta, q_err, q_rel)
        self._relative_cache = (key, value)
        return value

    def output(self, stamp_ns):
        theta, q_err, q_rel = self.relative_attitude()
        est, r = self.estimator, self.last_report
        return PairUpdate(self.name, self.reference, int(stamp_ns), q_rel, q_err, theta,
                          est.shape_rad2.copy(), self.frames, r.pairs_used,
                          r.pairs_rejected, r.stars_rejected, r.ellipsoid_consistent,
                          r.inflations, bool(est.guaranteed),
                          est.feasible_set_vertices_rad.copy())


class _ReferenceEngine(AlignmentEngine):
    """:class:`AlignmentEngine`'s synchroniser as it was (no ``_pending_low_ns``, no fast
    paths); ``_fuse_if_complete`` and ``_fusion`` are the engine's own."""

    def __init__(self, cfg):
        super().__init__(cfg)
        for p in self.pairs.values():
            p.__class__ = _ReferencePair

    def add_attitude(self, tracker, stamp_ns, q_xyzw, receive_ns=None, *, prevalidated=False):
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
        return self._try_complete(tracker, stamp_ns)

    def add_stars(self, tracker, stamp_ns, stars, receive_ns=None, *, prevalidated=False):
        if tracker in self._pending:
            problem = _star_problem(stars, self.cfg.max_stars_per_frame, prevalidated)
            if problem:
                self.reject(tracker, problem)
                return []
        slot = self._slot(tracker, stamp_ns, receive_ns, "stars")
        if slot is None:
            return []
        slot.stars = stars
        return self._try_complete(tracker, stamp_ns)

    def _slot(self, tracker, stamp_ns, receive_ns, kind):
        if tracker not in self._pending:
            self.reject(tracker, DropReason.UNKNOWN_TRACKER)
            return None
        if not isinstance(stamp_ns, (int, np.integer)) or stamp_ns < 0:
            self.reject(tracker, DropReason.BAD_STAMP)
            return None
        stamp_ns = int(stamp_ns)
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
        pend = self._pending[tracker]
        slot = pend.get(stamp_ns)
        if slot is None:
            slot = pend[stamp_ns] = _Pending()
        elif getattr(slot, kind) is not None:
            self.reject(tracker, DropReason.DUPLICATE_MESSAGE)
            return None
        if self._newest_ns is None or stamp_ns > self._newest_ns:
            self._newest_ns = stamp_ns
            self._evict()
        return slot

    def _try_complete(self, tracker, stamp_ns):
        slot = self._pending[tracker][stamp_ns]
        if slot.attitude is None or slot.stars is None:
            return []
        out = []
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

    def _find(self, tracker, stamp_ns):
        pend = self._pending[tracker]
        slot = pend.get(stamp_ns)
        if slot is not None:
            return stamp_ns if slot.attitude is not None and slot.stars is not None else None
        cands = [s for s in pend if abs(s - stamp_ns) <= self._tol_ns]
        for s in sorted(cands, key=lambda s: abs(s - stamp_ns)):
            slot = pend[s]
            if slot.attitude is not None and slot.stars is not None:
                return s
        return None

    def _update_pair(self, name, ref_stamp, other_stamp):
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
        e1 = TrackerExposure(ref, ref_stamp, rs.attitude, rs.stars)
        e2 = TrackerExposure(name, other_stamp, os_.attitude, os_.stars)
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

    def _drop_older(self, ref, name, ref_stamp, other_stamp):
        pend = self._pending[name]
        for s in [s for s in pend if s <= other_stamp]:
            slot = pend.pop(s)
            if s != other_stamp:
                self.reject(name, DropReason.UNMATCHED_EXPOSURE if slot.stars is not None and
                            slot.attitude is not None else DropReason.INCOMPLETE_EXPOSURE)
        floor = self._last_stamp_for(ref)
        if floor is not None:
            rp = self._pending[ref]
            for s in [s for s in rp if s <= floor]:
                slot = rp.pop(s)
                if not slot.used_by:
                    self.reject(ref, DropReason.UNMATCHED_EXPOSURE if slot.stars is not None and
                                slot.attitude is not None else DropReason.INCOMPLETE_EXPOSURE)

    def _evict(self):
        limit = self._newest_ns - self._timeout_ns
        for tracker, pend in self._pending.items():
            for s in [s for s in pend if s < limit]:
                slot = pend.pop(s)
                if slot.used_by:
                    continue
                self.reject(tracker, DropReason.UNMATCHED_EXPOSURE if slot.stars is not None and
                            slot.attitude is not None else DropReason.INCOMPLETE_EXPOSURE)

    def reset(self):
        for p in self.pairs.values():
            p.reset()
        for pend in self._pending.values():
            pend.clear()
        self._newest_ns = None
        self._fused.clear()


# -- comparisons -------------------------------------------------------------------------------
def _same(a, b):
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.tobytes() == b.tobytes())
    return type(a) is type(b) and a == b


def _same_record(a, b):
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            _same_record(x, y)
        elif isinstance(x, dict):
            assert x.keys() == y.keys(), f.name
            for k in x:
                _same_record(x[k], y[k]) if dataclasses.is_dataclass(x[k]) else \
                    _assert_same(x[k], y[k], f.name)
        else:
            _assert_same(x, y, f.name)


def _assert_same(x, y, name):
    assert _same(x, y), (name, x, y)


def _same_engines(fast, ref):
    assert {t: dict(c) for t, c in fast.counters.items() if c} == \
        {t: dict(c) for t, c in ref.counters.items() if c}
    assert {t: dict(c) for t, c in fast.info_counts.items() if c} == \
        {t: dict(c) for t, c in ref.info_counts.items() if c}
    assert fast.last_receive_ns == ref.last_receive_ns
    assert fast._newest_ns == ref._newest_ns
    for t in ref._pending:
        a, b = fast._pending[t], ref._pending[t]
        assert list(a) == list(b), t
        for s in a:
            assert (a[s].attitude is b[s].attitude and a[s].stars is b[s].stars
                    and a[s].used_by == b[s].used_by
                    and (a[s].matched is None) == (b[s].matched is None)), (t, s)
    # the bound _evict screens with: None only when nothing is pending, else below every stamp
    stamps = [s for pend in fast._pending.values() for s in pend]
    low = fast._pending_low_ns
    assert (low is None and not stamps) or (low is not None and all(low <= s for s in stamps))
    for n, p in ref.pairs.items():
        q = fast.pairs[n]
        assert (q.frames, q.last_stamp_ns, q.total_pairs_used, q.total_pairs_rejected,
                q.total_stars_rejected, q.total_inflations) == \
            (p.frames, p.last_stamp_ns, p.total_pairs_used, p.total_pairs_rejected,
             p.total_stars_rejected, p.total_inflations)
    assert fast.state_dict() == ref.state_dict()


# -- message streams ---------------------------------------------------------------------------
_EXPOSURES = 36


def _scenario(three):
    scn = load_scenario("paper_3trackers" if three else "paper")
    names = ("st1", "st2", "st3") if three else ("st1", "st2")
    params = {"reference_tracker": "st1", "trackers": list(names[1:])}
    for t in names:
        params[f"{t}.noise_model"] = "polar_angles"
        params[f"{t}.noise_sigma_arcsec"] = 0.5
    for t in names[1:]:
        params[f"{t}.nominal_relative_attitude"] = list(
            scn.nominal_relative_attitude_xyzw("st1", t))
    sims = {t: scn.simulator(t) for t in names}
    exposures = [[sims[t].exposure(k) for t in names] for k in range(_EXPOSURES)]
    return params, exposures


_SCENARIOS = {}


def _exposures(three):
    if three not in _SCENARIOS:
        _SCENARIOS[three] = _scenario(three)
    return _SCENARIOS[three]


_NO_STARS = StarFrame(np.zeros((0, 3)), np.zeros((0, 3)))


def _stream(rng, exposures, knobs):
    """``(kind, tracker, stamp, payload, receive_ns)`` messages: the exposures' in order, then
    perturbed as ``knobs`` says (probabilities per message or exposure)."""
    msgs = []
    for row in exposures:
        for e in row:
            stamp = e.stamp_ns
            if e.tracker != "st1" and rng.random() < knobs["jitter"]:
                # within the tolerance (1 ms) or not
                stamp += int(rng.choice([-1, 1]) * rng.choice([1, 500_000, 1_000_000,
                                                               1_000_001, 30_000_000]))
            stars = _NO_STARS if rng.random() < knobs["empty"] else e.stars
            for kind, payload in (("a", e.attitude_xyzw), ("s", stars)):
                receive = stamp + int(rng.integers(0, 5_000_000))
                if rng.random() < knobs["late"]:
                    receive += int(rng.choice([500_000_000, 3_000_000_000]))
                if rng.random() < knobs["early"]:
                    receive -= int(rng.choice([900_000_000, 1_000_000_001, 5_000_000_000]))
                msgs.append((kind, e.tracker, stamp, payload, receive))
    out = []
    for m in msgs:
        u = rng.random()
        if u < knobs["drop"]:
            continue
        out.append(m)
        if u > 1.0 - knobs["dup"]:
            out.append(m)
    # local reordering: each message moved back by up to `window` places
    w = knobs["window"]
    if w:
        keys = np.arange(len(out)) + rng.uniform(0, w, len(out))
        out = [out[i] for i in np.argsort(keys, kind="stable")]
    odd = []
    for kind, tracker, stamp, payload, receive in out:
        v = rng.random()
        if v < knobs["odd"] / 4:
            tracker = "stX"                         # unknown tracker
        elif v < knobs["odd"] / 2:
            stamp = -stamp                          # bad stamp
        elif v < 3 * knobs["odd"] / 4:
            # a numpy stamp (accepted), a float one (refused), a bool (an int: accepted)
            stamp = [np.int64(stamp), float(stamp), np.uint64(stamp), True][int(v * 1e6) % 4]
        elif v < knobs["odd"]:
            receive = None                          # no receive time
        odd.append((kind, tracker, stamp, payload, receive))
    return odd


_PROB = st.sampled_from([0.0, 0.02, 0.1, 0.3])


@settings(max_examples=120, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), three=st.booleans(),
       timeout_s=st.sampled_from([0.25, 0.5, 2.0]), max_age_s=st.sampled_from([0.0, 1.0]),
       jitter=_PROB, empty=_PROB, late=_PROB, early=_PROB, drop=_PROB, dup=_PROB,
       window=st.sampled_from([0, 2, 6, 20]), odd=_PROB, resets=st.booleans())
def test_the_engine_takes_the_reference_code_decisions_on_random_streams(
        seed, three, timeout_s, max_age_s, jitter, empty, late, early, drop, dup, window, odd,
        resets):
    params, exposures = _exposures(three)
    cfg = AlignmentConfig.from_params({**params, "sync_timeout_s": timeout_s,
                                       "stamp_max_age_s": max_age_s})
    rng = np.random.default_rng(seed)
    knobs = dict(jitter=jitter, empty=empty, late=late, early=early, drop=drop, dup=dup,
                 window=window, odd=odd)
    fast, ref = AlignmentEngine(cfg), _ReferenceEngine(cfg)
    for i, (kind, tracker, stamp, payload, receive) in enumerate(_stream(rng, exposures, knobs)):
        if kind == "a":
            got = fast.add_attitude(tracker, stamp, payload, receive, prevalidated=i % 2 == 0)
            want = ref.add_attitude(tracker, stamp, payload, receive, prevalidated=i % 2 == 0)
        else:
            got = fast.add_stars(tracker, stamp, payload, receive, prevalidated=i % 2 == 0)
            want = ref.add_stars(tracker, stamp, payload, receive, prevalidated=i % 2 == 0)
        assert len(got) == len(want)
        for a, b in zip(got, want):
            _same_record(a, b)
        fused, fused_ref = fast.take_fused_attitudes(), ref.take_fused_attitudes()
        assert len(fused) == len(fused_ref)
        for a, b in zip(fused, fused_ref):
            _same_record(a, b)
        _same_engines(fast, ref)
        if resets and i % 97 == 96:
            fast.reset()
            ref.reset()
            _same_engines(fast, ref)


def test_the_streams_reach_the_decisions_compared():
    """The random streams above take the synchroniser's paths: every drop reason of the
    synchroniser occurs on a few of them (the comparison is not of empty runs)."""
    params, exposures = _exposures(False)
    seen = set()
    for seed in range(6):
        cfg = AlignmentConfig.from_params({**params, "sync_timeout_s": 0.25,
                                           "stamp_max_age_s": 1.0})
        eng = AlignmentEngine(cfg)
        knobs = dict(jitter=0.3, empty=0.1, late=0.1, early=0.1, drop=0.1, dup=0.1, window=20,
                     odd=0.1)
        for kind, tracker, stamp, payload, receive in _stream(np.random.default_rng(seed),
                                                              exposures, knobs):
            add = eng.add_attitude if kind == "a" else eng.add_stars
            add(tracker, stamp, payload, receive)
        for c in eng.counters.values():
            seen.update(c)
        assert eng.pairs["st2"].frames > 0
    assert {DropReason.UNKNOWN_TRACKER, DropReason.BAD_STAMP, DropReason.STAMP_IN_FUTURE,
            DropReason.STAMP_TOO_OLD, DropReason.STAMP_REPEATED, DropReason.STAMP_OUT_OF_ORDER,
            DropReason.STAMP_STALE, DropReason.DUPLICATE_MESSAGE, DropReason.TOO_FEW_STARS,
            DropReason.UNMATCHED_EXPOSURE, DropReason.INCOMPLETE_EXPOSURE} <= seen


def test_a_failed_update_is_rolled_back_as_before():
    """A broken estimate (NaN centre, or a P the SPD test refuses) after a real update: the
    same rollback and counter as the reference code, the same state after."""
    params, exposures = _exposures(False)
    cfg = AlignmentConfig.from_params(params)
    for breaking in ("nan", "indefinite"):
        fast, ref = AlignmentEngine(cfg), _ReferenceEngine(cfg)
        for k, row in enumerate(exposures[:8]):
            for eng in (fast, ref):
                est = eng.pairs["st2"].estimator
                if k == 5:
                    real = type(est).update

                    def broken(ctx, est=est, real=real):
                        report = real(est, ctx)
                        if breaking == "nan":
                            est.theta_rad = np.full(3, np.nan)
                        else:
                            est.shape_rad2 = -est.shape_rad2
                        return report

                    est.update = broken
                elif "update" in vars(est):
                    del est.update
                outs = []
                for e in row:
                    outs += eng.add_attitude(e.tracker, e.stamp_ns, e.attitude_xyzw)
                    outs += eng.add_stars(e.tracker, e.stamp_ns, e.stars)
                assert len(outs) == (0 if k == 5 else 1)
        assert fast.counters["st2"][DropReason.NUMERICAL_FAILURE] == 1
        _same_engines(fast, ref)


# -- the pieces --------------------------------------------------------------------------------
def test_record_maker_builds_the_records_the_classes_build():
    a, b = np.arange(4.0), np.arange(3.0)
    frame = StarFrame(np.eye(3), np.eye(3))
    cases = [
        (TrackerExposure, ("st1", 5, a, frame)),
        (PairUpdate, ("st2", "st1", 7, a, a, b, np.eye(3), 3, 4, 5, 6, False, 1, True,
                      np.zeros((2, 3)))),
    ]
    e1, e2 = TrackerExposure("st1", 1, a, frame), TrackerExposure("st2", 2, a, frame)
    cases.append((ExposureContext, (e1, e2, a, NoiseModel(1e-5, 2e-6), NoiseModel(1e-5, 3e-6),
                                    "paper", 0.1)))
    for cls, values in cases:
        made, want = record_maker(cls)(*values), cls(*values)
        assert type(made) is cls
        assert list(vars(made)) == list(vars(want))
        assert all(x is y for x, y in zip(vars(made).values(), vars(want).values()))
        with pytest.raises(dataclasses.FrozenInstanceError):
            made.stamp_ns = 0 if cls is not ExposureContext else None
        with pytest.raises(TypeError):
            record_maker(cls)(*values[:-1])
    upd = record_maker(PairUpdate)(*cases[1][1])
    assert _same(upd.semi_axes_arcsec, PairUpdate(*cases[1][1]).semi_axes_arcsec)
    # classes whose __init__ does more than set the fields are refused
    with pytest.raises(TypeError):
        record_maker(StarFrame)
    with pytest.raises(TypeError):
        record_maker(_Pending)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 1e-9, 1e-3, 3.0]))
def test_the_relative_attitude_floats_are_the_array_function(seed, angle):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    theta = axis / np.linalg.norm(axis) * angle
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    e, r = rotvec_compose_canonical_floats(theta.tolist(), q.tolist())
    q_err, q_rel = rotvec_compose_canonical(theta, q)
    assert np.array(e).tobytes() == q_err.tobytes()
    assert np.array(r).tobytes() == q_rel.tobytes()
