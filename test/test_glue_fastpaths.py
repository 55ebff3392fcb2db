"""The per-exposure fast paths of issue 11's glue (``HybridEstimator._update_compiled``, the
engine's prepared fused attitude :class:`ExposureFusion`) give the bits of the general code they
short-cut, on exposures that take them and on ones that do not (misidentified stars, drift,
``paper`` pairing); the plain-float star screen gives the numpy test's verdict."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from startracker_align.benchmarks.attitude import engine_config
from startracker_align.core import estimators, kernels
from startracker_align.core.attitude import (AlignmentEstimate, ExposureFusion, _sym,
                                             fuse_exposure)
from startracker_align.core.engine import (_PLAIN_SCREEN_LIMIT, _PLAIN_SCREEN_MAX_STARS,
                                           AlignmentEngine, _plainly_unit, _star_problem)
from startracker_align.core.reasons import DropReason
from startracker_align.core.rotations import UNIT_QUAT_TOLERANCE, validate_unit_quat
from startracker_align.core.types import UNIT_VECTOR_TOLERANCE, StarFrame
from startracker_align.core.simulator import load_scenario

#: (scenario overrides, configuration overrides): the usual case; outliers (strips that miss
#: the set: the general screening); drift (the set and the GLS predicted every exposure);
#: ``paper`` pairing.
CASES = [
    ({}, {}),
    ({"seed": 3, "trackers": {"st2": {"misid_rate_per_exposure": 0.3}}}, {}),
    ({"seed": 5}, {"misalignment_rate_bound_arcsec_s": 0.01}),
    ({"seed": 7}, {"pairing": "paper"}),
]
EXPOSURES = 120


def _general_fuse(self, exposures, estimates):
    """:meth:`ExposureFusion.fuse` as its doc defines it: the general call."""
    return fuse_exposure(self.reference, dict(zip(self.names, exposures)), self.noise,
                         dict(zip(self.names[1:], estimates)), validate=False)


def _general_fuse_arrays(self, exposures, triples):
    """:meth:`ExposureFusion.fuse_arrays` (the engine's) as its doc defines it: the general
    call of the :class:`AlignmentEstimate` s with :func:`estimate_covariance_rad2`'s ``_sym``."""
    return _general_fuse(self, exposures, [AlignmentEstimate(q, t, _sym(np.asarray(p, np.float64)))
                                           for q, t, p in triples])


def _run(overrides, cfg_overrides, general, monkeypatch=None):
    """Every pair update and fused attitude of the engine on one scenario, and the final
    estimator states; ``general``: with the fast paths switched off (the general code)."""
    scn = load_scenario("paper", overrides)
    cfg = dataclasses.replace(engine_config(scn), **cfg_overrides)
    sims = {n: scn.simulator(n) for n in scn.tracker_names}
    eng = AlignmentEngine(cfg)
    if general:
        for p in eng.pairs.values():
            p.estimator._update_compiled = lambda ctx: None
        monkeypatch.setattr(ExposureFusion, "fuse", _general_fuse)
        monkeypatch.setattr(ExposureFusion, "fuse_arrays", _general_fuse_arrays)
    out = []
    for k in range(EXPOSURES):
        for n in scn.tracker_names:
            e = sims[n].exposure(k)
            out += eng.add_attitude(e.tracker, e.stamp_ns, e.attitude_xyzw)
            out += eng.add_stars(e.tracker, e.stamp_ns, e.stars)
        out += eng.take_fused_attitudes()
    return out, eng


def _fields(obj):
    return [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]


def _same(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


@pytest.mark.parametrize("overrides, cfg_overrides", CASES)
def test_fast_paths_give_the_general_bits(overrides, cfg_overrides, monkeypatch):
    assert kernels.all_compiled()
    fast, eng_f = _run(overrides, cfg_overrides, general=False)
    slow, eng_s = _run(overrides, cfg_overrides, general=True, monkeypatch=monkeypatch)
    assert len(fast) == len(slow) > EXPOSURES
    for a, b in zip(fast, slow):
        assert type(a) is type(b)
        for (name, x), (_, y) in zip(_fields(a), _fields(b)):
            assert _same(x, y), name
    for n in eng_f.pairs:
        assert eng_f.pairs[n].estimator.state_dict() == eng_s.pairs[n].estimator.state_dict()
    assert eng_f.counters == eng_s.counters
    assert eng_f.info_counts == eng_s.info_counts


def test_outlier_case_leaves_the_fast_path():
    """The misidentification case exercises the general screening (else it tests nothing)."""
    _, eng = _run(*CASES[1], general=False)
    assert sum(eng.info_counts["st2"].values()) + sum(eng.counters["st2"].values()) > 0


def test_usual_case_takes_the_fast_path(monkeypatch):
    """The paper scenario takes ``_update_compiled`` for every exposure after the first."""
    calls = {"fast": 0, "general": 0}
    fast = estimators.HybridEstimator._update_compiled

    def counted(self, ctx):
        r = fast(self, ctx)
        calls["general" if r is None else "fast"] += 1
        return r

    monkeypatch.setattr(estimators.HybridEstimator, "_update_compiled", counted)
    _run(*CASES[0], general=False)
    assert calls["fast"] == EXPOSURES and calls["general"] == 0


def test_gls_snapshot_holds_the_state_arrays_in_the_order_restore_reads_them():
    est = estimators.GlsEstimator(1e-3)
    est.theta_rad, est.info_vector = np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0])
    snap = est.snapshot()
    assert all(a is getattr(est, k) for a, k in zip(snap, est._SNAPSHOT, strict=True))
    other = estimators.GlsEstimator(1e-3)
    other.restore(snap)
    assert all(getattr(other, k) is getattr(est, k) for k in est._SNAPSHOT)


def _unit_verdict_numpy(stars):
    """The engine's numpy unit test of a frame (before its plain-float screen): the reason or
    None."""
    v = np.concatenate((stars.measured_unit, stars.catalog_unit))
    if not np.abs(np.einsum("ij,ij->i", v, v) - 1.0).max() <= 2 * UNIT_VECTOR_TOLERANCE:
        return DropReason.NON_FINITE_VALUE if not np.isfinite(v).all() \
            else DropReason.NON_UNIT_VECTOR
    return None


_TOL2 = 2 * UNIT_VECTOR_TOLERANCE
#: ‖v‖² − 1 of a row: at the screen's limit, at the tolerance, a few ulps either side of both
_DEVIATIONS = [0.0, 1e-9, _PLAIN_SCREEN_LIMIT, _TOL2, 1e-3, np.nan, np.inf]


@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.integers(1, _PLAIN_SCREEN_MAX_STARS + 2), st.integers(0, 2**32 - 1),
       st.lists(st.tuples(st.sampled_from(_DEVIATIONS), st.integers(-4, 4),
                          st.sampled_from([1.0, -1.0])), min_size=1, max_size=4))
def test_the_plain_star_screen_gives_the_numpy_verdict(m, seed, changes):
    """:func:`_star_problem` with its plain-float screen gives the numpy test's verdict, also for
    rows a few ulps from the screen's limit and from the tolerance, and non-finite ones; and
    the screen accepts only frames the numpy test accepts."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2 * m, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for k, (dev, ulps, sign) in enumerate(changes):
        row = int(rng.integers(2 * m))
        target = sign * dev
        target = target + ulps * np.spacing(target) if np.isfinite(target) else target
        v[row] *= np.sqrt(1.0 + target) if np.isfinite(target) else target
    stars = StarFrame(v[:m].copy(), v[m:].copy(), np.arange(1, m + 1, dtype=np.uint32))
    assert _star_problem(stars, 100) == _unit_verdict_numpy(stars)
    if _plainly_unit(stars.measured_unit, stars.catalog_unit):
        assert _unit_verdict_numpy(stars) is None


def _unit_quat_verdict_numpy(q, tol):
    """:func:`validate_unit_quat`'s test as it was before its plain-float screen: finite, then
    ``|‖q‖ − 1| <= tol`` with ``‖q‖`` numpy's norm."""
    a = np.asarray(q, dtype=np.float64)
    return bool(np.all(np.isfinite(a)) and abs(float(np.linalg.norm(a)) - 1.0) <= tol)


#: ‖q‖ − 1: zero, inside, at the tolerance and at half of it (the screen's ‖q‖² − 1 = tol
#: boundary: ‖q‖ − 1 ≈ tol / 2), beyond, non-finite
_QUAT_DEVIATIONS = [0.0, 1e-9, 0.5 * UNIT_QUAT_TOLERANCE, UNIT_QUAT_TOLERANCE, 1e-3, np.nan,
                    np.inf]


@settings(max_examples=400, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(_QUAT_DEVIATIONS), st.integers(-4, 4),
       st.sampled_from([1.0, -1.0]), st.sampled_from([UNIT_QUAT_TOLERANCE, 1e-12, 1e-15, 0.6]))
def test_the_plain_quaternion_screen_gives_the_numpy_verdict(seed, dev, ulps, sign, tol):
    """:func:`validate_unit_quat` with its plain-float screen accepts exactly the quaternions
    the numpy test accepts (a few ulps either side of the tolerance and of the screen's own
    limit, non-finite ones, tolerances outside the screen's range), and returns the array."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    target = sign * dev
    target = target + ulps * np.spacing(target) if np.isfinite(target) else target
    q *= (1.0 + target) if np.isfinite(target) else target
    expected = _unit_quat_verdict_numpy(q, tol)
    try:
        out = validate_unit_quat(q, "q", tol)
    except ValueError:
        assert not expected
    else:
        assert expected
        assert out.tobytes() == q.tobytes()


@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.integers(0, 600), st.integers(0, 2**32 - 1),
       st.sampled_from([1e-300, 1e-3, 1.0, 1e300]))
def test_the_warm_start_weight_sum_is_the_sum_method(n, seed, scale):
    """``HybridEstimator._warm_weights``' ``np.add.reduce(w, axis=None)`` is ``w.sum()`` bit
    for bit (the method's own reduction, without its wrapper), on weights of any length,
    with zeros, from tiny to huge."""
    rng = np.random.default_rng(seed)
    w = rng.random(n) * scale
    w[rng.random(n) < 0.3] = 0.0
    assert np.add.reduce(w, axis=None).tobytes() == w.sum().tobytes()
