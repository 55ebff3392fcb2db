"""The hybrid's compiled certificate of its published state (``_exposure_c``: ``hybrid_step``'s
``certified``, ``state_certified``) against the Python checks it lets the engine skip:
``ellipsoid.validate_shape_matrix``'s plain-float acceptance (``_cholesky_certain`` and the
tests before it, numpy's Cholesky never asked) and a finite θ̂; and the engine's use of it
(only for the very arrays certified; a broken state is still caught and rolled back)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from startracker_align.core import ellipsoid, engine as engine_mod, estimators, kernels
from startracker_align.core.ellipsoid import SYMMETRY_RTOL, validate_shape_matrix
from startracker_align.core.estimators import HybridEstimator

from test_engine import _cfg, _feed

EC = kernels.get("exposure_c")
K = estimators._EXPOSURE_CONSTANTS
needs_kernel = pytest.mark.skipif(EC is None, reason="exposure_c not built")
LOW, HIGH = ellipsoid._SCALE_RANGE
MARGIN = ellipsoid._PIVOT_MARGIN


class _AskedLapack(Exception):
    """Raised by the stand-in for ``np.linalg.cholesky``: the plain-float test left it open."""


def _no_lapack(a):
    raise _AskedLapack


def python_certain(center, shape) -> bool:
    """The Python verdict the certificate must equal: θ̂ finite (the engine's test) and
    ``validate_shape_matrix`` accepting ``shape`` without numpy's Cholesky."""
    if not all(map(math.isfinite, np.asarray(center).ravel().tolist())):
        return False
    saved, np.linalg.cholesky = np.linalg.cholesky, _no_lapack
    try:
        validate_shape_matrix(shape)
    except (ValueError, _AskedLapack):
        return False
    finally:
        np.linalg.cholesky = saved
    return True


def _same_verdict(shape, center=np.zeros(3)):
    shape = np.ascontiguousarray(shape, dtype=np.float64)
    center = np.ascontiguousarray(center, dtype=np.float64)
    got = EC.state_certified(center, shape, K)
    assert got is python_certain(center, shape), (shape.tolist(), center.tolist())
    return got


def _spd(rng, log_cond, log_scale):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    lam = 10.0 ** (log_scale - rng.uniform(0.0, log_cond, 3))
    return (q * lam) @ q.T


def test_the_compiled_certificate_is_active():
    assert EC is not None and hasattr(EC, "state_certified")


@needs_kernel
def test_random_spd_matrices_get_the_python_verdict():
    """Random SPD matrices over condition numbers 1..1e12 (the pivot test's boundary near
    1e3-1e7) and scales 1e-160..1e160 (both ends of the scale range), as computed (slightly
    asymmetric by rounding) and symmetrised: the same verdict each time, both outcomes met."""
    rng = np.random.default_rng(11)
    seen = set()
    for _ in range(4000):
        p = _spd(rng, rng.uniform(0.0, 12.0), rng.uniform(-160.0, 160.0))
        seen.add(_same_verdict(p))
        seen.add(_same_verdict(0.5 * (p + p.T)))
    assert seen == {True, False}


@needs_kernel
@settings(max_examples=400, derandomize=True, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(-2.0, 2.0), st.sampled_from([0.0, -0.0, 1.0, 1e-150])),
                min_size=9, max_size=9))
def test_arbitrary_matrices_get_the_python_verdict(v):
    """Any nine floats (NaN, inf, subnormal, signed zeros, indefinite): the same verdict."""
    _same_verdict(np.array(v).reshape(3, 3))


@needs_kernel
def test_asymmetry_at_the_tolerance_one_ulp_either_side():
    """``|P_ij − P_ji|`` stepped ulp by ulp across ``SYMMETRY_RTOL · max|P|`` (the pair's
    other entry 0, so the difference is exact), for each off-diagonal pair, either sign, either
    side: the verdict flips where Python's does (both outcomes met)."""
    base = np.diag([2.0, 1.5, 1.0])
    t = SYMMETRY_RTOL * 2.0
    for i, j in ((0, 1), (0, 2), (1, 2)):
        seen = set()
        for step in range(-4, 5):
            dt = t
            for _ in range(abs(step)):
                dt = np.nextafter(dt, np.inf if step > 0 else -np.inf)
            for sign in (1.0, -1.0):
                for a, b in ((i, j), (j, i)):
                    p = base.copy()
                    p[a, b] = sign * dt
                    seen.add(_same_verdict(p))
        assert seen == {True, False}, (i, j)


@needs_kernel
def test_scale_at_the_range_edges():
    """``max |P_ij|`` at 1e-150 and 1e150 and their neighbours (the range is open: the edges
    themselves go to LAPACK), largest entry on the diagonal and off it."""
    seen = set()
    for edge in (LOW, HIGH):
        for x in (np.nextafter(edge, 0.0), edge, np.nextafter(edge, np.inf)):
            seen.add(_same_verdict(np.diag([x, 0.5 * x, 0.25 * x])))
            seen.add(_same_verdict(np.array([[0.9 * x, 0.0, 0.0], [0.0, x, 0.1 * x],
                                             [0.0, 0.1 * x, 0.8 * x]])))
    assert seen == {True, False}


@needs_kernel
def test_pivots_at_the_margin_one_ulp_either_side():
    """Near-singular: the first and second pivots ``d_j`` stepped across ``δ a_jj`` (the
    off-diagonal ``r`` with ``1 − r² ≈ δ``, ulp by ulp), and singular and indefinite ones."""
    seen = set()
    r0 = math.sqrt(1.0 - MARGIN)
    r = r0
    for _ in range(8):
        r = np.nextafter(r, 0.0)
    for _ in range(16):
        r = np.nextafter(r, 1.0)
        seen.add(_same_verdict(np.array([[1.0, r, 0.0], [r, 1.0, 0.0], [0.0, 0.0, 1.0]])))
        seen.add(_same_verdict(np.array([[1.0, 0.0, r], [0.0, 1.0, 0.0], [r, 0.0, 1.0]])))
        seen.add(_same_verdict(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, r], [0.0, r, 1.0]])))
    for p in (np.ones((3, 3)), np.zeros((3, 3)), -np.eye(3), np.diag([1.0, -1e-20, 1.0]),
              np.diag([1.0, 1.0, 0.0]), np.diag([0.0, 1.0, 1.0])):
        seen.add(_same_verdict(p))
    assert seen == {True, False}


@needs_kernel
def test_a_non_finite_centre_is_never_certified():
    for bad in (math.nan, math.inf, -math.inf):
        for i in range(3):
            c = np.zeros(3)
            c[i] = bad
            assert _same_verdict(np.eye(3), c) is False


@needs_kernel
def test_hybrid_steps_certificate_is_the_python_verdict_in_the_loop(monkeypatch):
    """Every ``hybrid_step`` of an engine run: ``certified`` only when fitted, and then equal
    to the Python verdict on the published ``out_center``, ``out_shape`` (both met)."""
    seen = []
    step = EC.hybrid_step

    def recorded(*args):
        result = step(*args)
        status, _, _, fitted, certified = result
        if status != EC.DECLINED and fitted:
            seen.append((certified, python_certain(args[-2], args[-1])))
        else:
            assert certified == 0
        return result

    monkeypatch.setattr(EC, "hybrid_step", recorded)
    cfg, scn = _cfg(estimator="hybrid")
    _feed(engine_mod.AlignmentEngine(cfg), scn, range(40))
    assert seen and all(bool(c) is p for c, p in seen)
    assert any(c for c, _ in seen)


@needs_kernel
def test_the_engine_skips_its_checks_only_for_the_certified_arrays(monkeypatch):
    """With the certificate, ``is_spd`` runs only for the exposures not certified (fewer
    than the updates), the certificate is cleared once read, and the state is the same."""
    calls = []
    real = engine_mod.is_spd

    def counted(p):
        calls.append(1)
        return real(p)

    monkeypatch.setattr(engine_mod, "is_spd", counted)
    cfg, scn = _cfg(estimator="hybrid")
    eng = engine_mod.AlignmentEngine(cfg)
    _feed(eng, scn, range(30))
    pair = eng.pairs["st2"]
    assert pair.frames > 0 and len(calls) < pair.frames
    assert pair.estimator.certified_state is None
    monkeypatch.setattr(engine_mod, "is_spd", real)
    with kernels.reference_only("exposure_c"):
        ref = engine_mod.AlignmentEngine(cfg)
        _feed(ref, scn, range(30))
    assert eng.state_dict() == ref.state_dict()


@needs_kernel
@pytest.mark.parametrize("broken", ["shape", "theta"])
def test_a_broken_state_after_a_certified_call_is_still_caught(monkeypatch, broken):
    """The call certifies its arrays, then the state is replaced by a non-SPD P (or a NaN θ̂):
    not the certified arrays, so the engine checks, rolls back and counts it."""
    cfg, scn = _cfg(estimator="hybrid")
    eng, clean = engine_mod.AlignmentEngine(cfg), engine_mod.AlignmentEngine(cfg)
    _feed(eng, scn, range(4))
    _feed(clean, scn, range(4))
    real = HybridEstimator._update_one_call
    certified = []

    def then_break(self, *args):
        report = real(self, *args)
        certified.append(self.certified_state is not None)
        if broken == "shape":
            self.shape_rad2 = np.diag([1.0, -1.0, 1.0])
        else:
            self.theta_rad = np.full(3, np.nan)
        return report

    monkeypatch.setattr(HybridEstimator, "_update_one_call", then_break)
    assert _feed(eng, scn, [4]) == []
    assert any(certified)
    assert eng.counters["st2"]["numerical_failure"] == 1
    assert eng.state_dict() == clean.state_dict()


def _kept_arrays(est):
    """Every array the hybrid's state holds after an update (the set, its vertex source rows,
    the fit's weights, the published and the GLS state)."""
    poly = est.feasible.polytope
    kept = [poly.normals, poly.offsets, poly.vertices, est.fit_weights, est.theta_rad,
            est.shape_rad2, est.point.information, est.point.info_vector, est.point.theta_rad,
            est.point.shape_rad2]
    if poly.source is not None:
        kept.append(poly.source[1])
    return [a for a in kept if isinstance(a, np.ndarray)]


@needs_kernel
def test_reused_set_outputs_never_write_a_kept_array(monkeypatch):
    """``_update_one_call`` hands the set outputs of a call that did not cut the set to the
    next call: the spare buffers are met (the same ``out_normals`` passed twice), and no array
    any state kept after any exposure changes afterwards (each compared with its copy), no
    output handed to a call shares memory with the state, and a call that cut the set leaves
    no spare."""
    passed, statuses = [], []
    step = EC.hybrid_step

    def recorded(*args):
        kept = _kept_arrays(est)
        for out in args[17:21]:                 # out_normals .. out_source: never kept now
            assert not any(np.shares_memory(out, a) for a in kept)
        passed.append(args[17])
        result = step(*args)
        statuses.append(result[0])
        return result

    monkeypatch.setattr(EC, "hybrid_step", recorded)
    cfg, scn = _cfg(estimator="hybrid")
    eng = engine_mod.AlignmentEngine(cfg)
    est = eng.pairs["st2"].estimator
    history = []
    for k in range(40):
        _feed(eng, scn, [k])
        history.extend((a, a.copy()) for a in _kept_arrays(est))
        # a cut set keeps views of the outputs: no spare then
        assert (est._spare_set is None) == (statuses[-1] == EC.CHANGED)
    assert len({id(a) for a in passed}) < len(passed)          # a spare was reused
    for a, copy in history:
        assert a.tobytes() == copy.tobytes()


@needs_kernel
def test_state_arrays_not_made_by_the_call_are_still_converted():
    """``_update_one_call`` skips the conversion only for the set and GLS arrays it made
    itself (identity): a state whose set and GLS arrays are Fortran-ordered or strided (as a
    user or a loaded state may leave them) gives the reference path's numbers."""
    import dataclasses

    cfg, scn = _cfg(estimator="hybrid")
    eng, ref = engine_mod.AlignmentEngine(cfg), engine_mod.AlignmentEngine(cfg)
    _feed(eng, scn, range(8))
    with kernels.reference_only("exposure_c"):
        _feed(ref, scn, range(8))
    for e in (eng, ref):
        est = e.pairs["st2"].estimator
        poly = est.feasible.polytope
        est.feasible.polytope = dataclasses.replace(
            poly, normals=np.asfortranarray(poly.normals),
            offsets=np.repeat(poly.offsets, 2)[::2])
        est.point.information = np.asfortranarray(est.point.information + 0.0)
        est.point.info_vector = np.repeat(est.point.info_vector, 2)[::2]
        assert not est.point.info_vector.flags.c_contiguous
    _feed(eng, scn, range(8, 14))
    with kernels.reference_only("exposure_c"):
        _feed(ref, scn, range(8, 14))
    assert eng.state_dict() == ref.state_dict()
