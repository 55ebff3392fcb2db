"""The hybrid estimator's one compiled call per exposure (``_exposure_c.hybrid_step``, taken by
``HybridEstimator._update_compiled``) leaves the estimator in the state the multi-call path
leaves it in (``kernels.reference_only("exposure_c")``), bit for bit, exposure after exposure:
θ̂ and P, the polytope (normals, offsets, vertices and their provenance), the GLS information,
vector and estimate, and the fit's warm start; on the usual exposures, on outliers (strips that
miss the set), under drift and on near-degenerate star sets. The call declines whatever is not
the usual exposure, and a declined call changes nothing."""

import copy
import dataclasses
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from startracker_align.core import estimators, kernels, mvee
from startracker_align.core.ellipsoid import CERTIFICATE_CONSTANTS
from startracker_align.core.estimators import HybridEstimator, make_estimator
from startracker_align.core.measurement import LINEARIZATION_CONSTANT
from startracker_align.core.observers import CONSISTENCY_RTOL
from startracker_align.core.polytope import KERNEL_MAX_ROWS, MAX_FACETS
from startracker_align.core.rotations import ARCSEC_PER_RAD, rotvec_to_matrix
from startracker_align.core.types import StarFrame, TrackerExposure

from hybrid_states import assert_same_state as _assert_same_state, contexts as _contexts, \
    state as _state

R0 = math.radians(30.0 / 60.0)
AS = 1.0 / ARCSEC_PER_RAD
EC = kernels.get("exposure_c")
needs_kernel = pytest.mark.skipif(EC is None, reason="_exposure_c not built")


@pytest.fixture
def statuses(monkeypatch):
    """``(status, fitted)`` of every ``hybrid_step`` call, in order."""
    seen = []
    step = EC.hybrid_step

    def counted(*args):
        result = step(*args)
        seen.append((result[0], result[3]))
        return result

    monkeypatch.setattr(EC, "hybrid_step", counted)
    return seen


def _lockstep(ctxs, rate_rad_s=0.0, fast=None, ref=None, also_reference=()):
    """Both paths on the same exposures; the states compared after every one.
    ``also_reference``: kernels both run without."""
    fast = fast or make_estimator("hybrid", R0, rate_rad_s)
    ref = ref or make_estimator("hybrid", R0, rate_rad_s)
    for k, ctx in enumerate(ctxs):
        if also_reference:
            with kernels.reference_only(*also_reference):
                report_f = fast.update(ctx)
        else:
            report_f = fast.update(ctx)
        with kernels.reference_only("exposure_c", *also_reference):
            report_r = ref.update(ctx)
        assert dataclasses.asdict(report_f) == dataclasses.asdict(report_r), k
        _assert_same_state(fast, ref, k)
    return fast, ref


def test_the_compiled_module_is_active():
    if os.environ.get(kernels.ENV_VAR, "").strip().lower() == "reference":
        pytest.skip(f"{kernels.ENV_VAR}=reference selects the numpy references")
    assert kernels.get("exposure_c") is not None
    assert kernels.status()["exposure_c"] == "compiled"
    with kernels.reference_only("exposure_c"):
        assert kernels.get("exposure_c") is None


#: (scenario overrides, drift bound arcsec/s, pairing): the usual case; outliers; drift (the
#: set widened and the GLS predicted every exposure); ``paper`` pairing.
CASES = {
    "usual": ({}, 0.0, "all"),
    "outliers": ({"trackers": {"st2": {"misid_rate_per_exposure": 0.3}}}, 0.0, "all"),
    "drift": ({}, 0.05, "all"),
    "paper_pairing": ({}, 0.0, "paper"),
}


@needs_kernel
@pytest.mark.parametrize("case", list(CASES))
def test_200_paper_exposures_leave_the_multi_call_state(case, statuses):
    overrides, rate_arcsec_s, pairing = CASES[case]
    _lockstep(_contexts(200, 3, overrides, pairing), rate_arcsec_s * AS)
    assert len(statuses) > 100                  # the one call ran (hybrid_step is counted)
    assert (EC.CHANGED, 1) in statuses          # ... cut the set and fitted
    if case == "outliers":
        assert (EC.DECLINED, 0) in statuses     # the bad strips went to the general steps
    if case in ("usual", "drift"):
        # the set and the GLS in the call, the fit left to _combine (the first fit: no warm
        # start; an early set cut to little of the fitted weight: the m^8 start)
        assert (EC.CHANGED, 0) in statuses
    if case == "usual":
        assert (EC.UNCHANGED, 1) in statuses


@needs_kernel
@pytest.mark.parametrize("constant, value", [
    ("warm start least weight", 2.0),      # never enough weight left: the m^8 start
    ("containment margin max", 1e-300),    # the fit kernel hands every fit to its reference
])
def test_a_fit_the_call_does_not_take_is_left_to_combine(constant, value, statuses,
                                                         monkeypatch):
    """The call's own fit cases that leave the fit to ``_combine`` (``fitted`` 0; here forced
    by the call's constants, ``_combine`` keeps the real ones): the state is still the
    multi-call path's."""
    index = {"warm start least weight": 5, "containment margin max": 13}[constant]
    changed = estimators._EXPOSURE_CONSTANTS.copy()
    changed[index] = value
    monkeypatch.setattr(estimators, "_EXPOSURE_CONSTANTS", changed)
    _lockstep(_contexts(60, 6))
    assert {fitted for _, fitted in statuses} == {0}
    assert {status for status, _ in statuses} >= {EC.CHANGED, EC.UNCHANGED}


def test_the_constants_are_the_sources_in_the_calls_order():
    k = estimators._EXPOSURE_CONSTANTS
    assert EC is None or EC.CONSTANTS == len(k)
    assert not k.flags.writeable
    assert list(k[:6]) == [LINEARIZATION_CONSTANT, CONSISTENCY_RTOL, KERNEL_MAX_ROWS,
                           MAX_FACETS, estimators.COVARIANCE_ELLIPSOID_SCALE,
                           estimators.WARM_START_MIN_WEIGHT]
    assert k[6] == mvee.DIM * (1.0 + mvee.VOLUME_RTOL) ** (2.0 / mvee.DIM)
    assert list(k[7:14]) == [mvee.MAX_ITERATIONS, mvee.RESYNC_PERIOD,
                             mvee.WARM_START_MIN_CONDITION, mvee.CERTIFIED_MIN_CONDITION,
                             mvee.CERTIFIED_RTOL, mvee.CONTAINMENT_MARGIN,
                             mvee.CONTAINMENT_MARGIN_MAX]
    assert tuple(k[14:]) == CERTIFICATE_CONSTANTS      # the certificate's (ellipsoid.py)


@needs_kernel
def test_without_the_fit_kernel_the_call_leaves_the_fit_to_combine(statuses):
    """With ``mvee_c`` off (its numpy reference fits), the one call does the set and the GLS
    only: the state is the multi-call path's, the fit the reference's in both."""
    _lockstep(_contexts(60, 4), also_reference=("mvee_c",))
    assert {fitted for _, fitted in statuses} == {0}
    assert {status for status, _ in statuses} >= {EC.CHANGED, EC.UNCHANGED}


def _outlier_context(ctx, star, angle_rad):
    """``ctx`` with P2's star ``star`` moved by ``angle_rad`` (a misidentified star)."""
    m = ctx.other.stars.measured_unit.copy()
    m[star] = rotvec_to_matrix(np.array([angle_rad, 0.0, 0.0])) @ m[star]
    stars = StarFrame(m, ctx.other.stars.catalog_unit)
    other = TrackerExposure(ctx.other.tracker, ctx.other.stamp_ns, ctx.other.attitude_xyzw,
                            stars)
    return dataclasses.replace(ctx, other=other)


@needs_kernel
def test_a_declined_exposure_changes_nothing(statuses):
    """An outlier (a strip far outside the set) makes the call decline; the estimator's state
    is then the very objects it was (nothing replaced, nothing written), and the general steps
    give the multi-call path's result."""
    ctxs = _contexts(31, 5)
    fast, ref = _lockstep(ctxs[:30])
    bad = _outlier_context(ctxs[30], 0, 600.0 * AS)
    before = _state(fast)
    before_bytes = {k: np.asarray(v).tobytes() for k, v in before.items()}
    fast.point.predict(bad.dt_s)
    fast._predict_set(bad.dt_s)
    assert fast._update_compiled(bad) is None
    assert statuses[-1] == (EC.DECLINED, 0)
    after = _state(fast)
    for k, v in before.items():
        if k == "gls_covariance":        # a copy per access
            continue
        assert after[k] is v, k
        assert np.asarray(after[k]).tobytes() == before_bytes[k], k
    # the whole update: the general steps take the exposure, as without the one call
    fast2, ref2 = copy.deepcopy(fast), copy.deepcopy(ref)
    del statuses[:]
    _lockstep([bad], fast=fast2, ref=ref2)
    assert statuses == [(EC.DECLINED, 0)]


def _subset_context(ctx, keep_ref, keep_other):
    def sub(e, keep):
        s = e.stars
        return TrackerExposure(e.tracker, e.stamp_ns, e.attitude_xyzw,
                               StarFrame(s.measured_unit[keep], s.catalog_unit[keep]))
    return dataclasses.replace(ctx, ref=sub(ctx.ref, keep_ref), other=sub(ctx.other, keep_other))


@needs_kernel
@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), warmup=st.integers(1, 25),
       moved=st.lists(st.tuples(st.integers(0, 9), st.floats(-80.0, 80.0)), max_size=3),
       n_ref=st.integers(1, 5), n_other=st.integers(1, 10),
       rate_arcsec_s=st.sampled_from([0.0, 0.02]))
def test_perturbed_exposures_leave_the_multi_call_state(seed, warmup, moved, n_ref, n_other,
                                                        rate_arcsec_s):
    """From a state after ``warmup`` exposures: exposures with a few stars moved by up to 80
    arcsec (some strips miss the set, some only graze it) and with only the first ``n_ref``,
    ``n_other`` stars (down to one pair: a thin, near-degenerate cut)."""
    ctxs = _contexts(warmup + 3, seed % 97 + 1)
    fast, ref = _lockstep(ctxs[:warmup], rate_arcsec_s * AS)
    tail = []
    for ctx in ctxs[warmup:]:
        for star, arcsec in moved:
            ctx = _outlier_context(ctx, star % ctx.other.stars.count, arcsec * AS)
        tail.append(_subset_context(ctx, np.arange(min(n_ref, ctx.ref.stars.count)),
                                    np.arange(min(n_other, ctx.other.stars.count))))
    _lockstep(tail, rate_arcsec_s * AS, fast=fast, ref=ref)


@needs_kernel
def test_the_call_checks_its_arguments():
    """Shapes and star indices are checked exactly (ValueError), never read out of bounds."""
    ctx = _contexts(1)[0]
    est = make_estimator("hybrid", R0)
    assert isinstance(est, HybridEstimator)
    seen = []

    def spy(*args):
        seen.append(args)
        return EC.hybrid_step(*args)

    class Module:
        DECLINED, CHANGED, UNCHANGED = EC.DECLINED, EC.CHANGED, EC.UNCHANGED
        hybrid_step = staticmethod(spy)

    b = est._buffers(ctx.ref.stars.count, ctx.other.stars.count, ctx.pairing)
    theta = np.zeros(3)
    est._update_one_call(Module(), ctx, b, theta, 1e-5, ctx.ref.stars.measured_unit,
                         ctx.other.stars.measured_unit, np.asarray(ctx.q_nom_xyzw),
                         est.feasible.polytope.vertices)
    args = list(seen[0])
    bad_index = args[6].copy()
    bad_index[0] = ctx.ref.stars.count
    with pytest.raises(ValueError):
        EC.hybrid_step(*args[:6], bad_index, *args[7:])
    with pytest.raises(ValueError):
        EC.hybrid_step(*args[:5], np.zeros(2), *args[6:])
    with pytest.raises(TypeError):
        EC.hybrid_step(*args[:-1])
