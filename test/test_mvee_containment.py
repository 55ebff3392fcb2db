"""Containment of the published MVEE in exact arithmetic, at any conditioning (core/mvee.py).

The guarantee users rely on: every input point ``v_i`` inside the published ellipsoid,
``(v_i − c)ᵀ P⁻¹ (v_i − c) <= 1`` for the returned floats ``c``, ``P``, evaluated here in exact
rational arithmetic (:func:`exact_max_mahalanobis2`: ``fractions.Fraction`` of every float,
``P⁻¹`` by cofactors), so the check itself does not round. ``P = S · m_max · f`` with the
factor ``f = 1 + max(1e-12, β)`` of ``mvee._containment_factor`` (its docstring derives ``β``,
a bound on every rounding from the inputs to the published numbers, growing with
``κ_B = ‖ |L⁻¹||L| ‖_F²`` of the Cholesky factor of ``S``).

Point sets: on and inside an ellipsoid with semi-axes ``3e-5 · (1, r₂, 1/√cond)`` rad
(``r₂`` log-uniform in between), rotated at random or left axis-aligned (where ``κ_B = 3``
whatever the condition: Cholesky is invariant under diagonal scaling), about an offset of the
paper scenario's size (``~3e-4`` rad), so ``cond(S)`` spreads from 1 to 1e10. Both problems
(:func:`mvee`, :func:`mvee_centered`), both backends (the compiled kernel, the numpy reference).
"""

import contextlib
from fractions import Fraction
import math

import numpy as np
import pytest
from hypothesis import assume, HealthCheck, given, settings, strategies as st

from startracker_align.core import kernels, mvee as mv
from startracker_align.core.mvee import max_mahalanobis2, mvee, mvee_centered

SEMI_AXIS_RAD = 3e-5
OFFSET_RAD = np.array([3e-4, -1e-4, 5e-5])
KINDS = ("free", "centered")
BACKENDS = ("compiled", "reference")
FLOOR = mv.CONTAINMENT_MARGIN - 1.0


def exact_max_mahalanobis2(points, center, shape):
    """``max_i (v_i − c)ᵀ P⁻¹ (v_i − c)`` as a ``Fraction``: every float taken exactly,
    ``P⁻¹ = adj(P) / det P`` by cofactors (``P`` symmetric, so ``adj(P)`` is too)."""
    p = [[Fraction(float(shape[i, j])) for j in range(3)] for i in range(3)]
    c = [Fraction(float(x)) for x in center]
    cof = [[p[(i + 1) % 3][(j + 1) % 3] * p[(i + 2) % 3][(j + 2) % 3]
            - p[(i + 1) % 3][(j + 2) % 3] * p[(i + 2) % 3][(j + 1) % 3]
            for j in range(3)] for i in range(3)]
    det = sum(p[0][j] * cof[0][j] for j in range(3))
    assert det > 0
    best = Fraction(0)
    for v in points:
        d = [Fraction(float(v[k])) - c[k] for k in range(3)]
        q = sum(d[i] * cof[i][j] * d[j] for i in range(3) for j in range(3))
        best = max(best, q / det)
    return best


def ellipsoid_cloud(seed, n, cond, rotate=True):
    """``(N, 3)`` points, half on the surface of the ellipsoid (module doc), half inside, and a
    centre for :func:`mvee_centered` near the ellipsoid's own (inside the set)."""
    rng = np.random.default_rng(seed)
    r3 = 1.0 / math.sqrt(cond)
    r2 = r3 ** rng.uniform(0.0, 1.0)
    axes = SEMI_AXIS_RAD * np.array([1.0, r2, r3])
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0] if rotate else np.eye(3)
    z = rng.normal(size=(n, 3))
    z /= np.linalg.norm(z, axis=1)[:, None]
    z[n // 2:] *= rng.random((n - n // 2, 1)) ** (1.0 / 3.0)
    offset = OFFSET_RAD * rng.uniform(-1.0, 1.0, size=3)
    pts = (z * axes) @ rot.T + offset
    center = offset + rot @ (rng.uniform(-0.05, 0.05, size=3) * axes)
    return pts, center


def fit(kind, backend, pts, center):
    with kernels.reference_only() if backend == "reference" else contextlib.nullcontext():
        return mvee(pts) if kind == "free" else mvee_centered(pts, center)


def cond(p):
    lam = np.linalg.eigvalsh(p)
    return float(lam[-1] / lam[0])


def test_the_compiled_kernel_is_active():
    """Else the "compiled" cases below would run the reference twice."""
    assert kernels.get("mvee_c") is not None


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(8, 40), st.floats(0.0, 10.0),
       st.sampled_from(KINDS), st.sampled_from(BACKENDS), st.booleans())
def test_every_point_is_inside_exactly_at_any_conditioning(seed, n, log_cond, kind, backend,
                                                           rotate):
    """cond(S) 1 … 1e10: every input point inside the published floats, exactly; the margin
    below CONTAINMENT_MARGIN_MAX (no fallback up to 1e10); the estimators' floating-point check
    (``max_mahalanobis2``, Cholesky of ``P``) accepts the fit (``<= 1 + margin``); the volume
    certificate counts the factor beyond the floor."""
    pts, center = ellipsoid_cloud(seed, n, 10.0**log_cond, rotate)
    got = fit(kind, backend, pts, center)
    assert exact_max_mahalanobis2(pts, got.center, got.shape) <= 1
    assert FLOOR <= got.containment_margin <= mv.CONTAINMENT_MARGIN_MAX
    assert max_mahalanobis2(pts, got.center, got.shape) <= 1.0 + got.containment_margin
    extra = (1.0 + got.containment_margin) / mv.CONTAINMENT_MARGIN
    assert got.volume_ratio_bound <= ((1.0 + mv.VOLUME_RTOL) * extra) ** 1.5 * (1.0 + 1e-15)


OLD_MARGIN_CASES = ((1, 1e5), (20, 1e5), (0, 1e6), (3, 1e7), (1, 1e8))
"""(seed, cond) of ``ellipsoid_cloud(seed, 30, cond)``, rotated (see the test)."""


def test_the_constant_margin_of_before_misses_points_of_ill_conditioned_sets(monkeypatch):
    """Why the factor depends on the conditioning: the same fits with the constant factor
    ``1 + 1e-12`` of before (the reference's steps, which are the kernel's: Cholesky of ``S``,
    forward substitution, sum of squares; ``_containment_factor`` replaced by the constant)
    leave points outside in exact arithmetic on every one of these sets (cond 1e5 … 1e8;
    measured excess ``max (v − c)ᵀ P⁻¹ (v − c) − 1`` 1e-12 … 1e-9), while the rigorous factor
    holds them all. Measured on seeds 0–59 of ``ellipsoid_cloud`` (either problem): none of 60
    misses at cond 1e4, 10 at 1e5, 32 at 1e6, 37 at 1e7, 40 at 1e8."""
    for seed, c in OLD_MARGIN_CASES:
        pts, center = ellipsoid_cloud(seed, 30, c)
        for kind in KINDS:
            assert exact_max_mahalanobis2(pts, *_center_shape(kind, pts, center)) <= 1
    excess = []
    with monkeypatch.context() as mp:
        mp.setattr(mv, "_containment_factor", lambda *args: mv.CONTAINMENT_MARGIN)
        for seed, c in OLD_MARGIN_CASES:
            pts, center = ellipsoid_cloud(seed, 30, c)
            worst = max(exact_max_mahalanobis2(pts, *_center_shape(kind, pts, center))
                        for kind in KINDS)
            excess.append(float(worst - 1))
    assert min(excess) > 0.0, excess


def _center_shape(kind, pts, center):
    got = fit(kind, "reference", pts, center)
    return got.center, got.shape


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(8, 60), st.floats(0.0, math.log10(300.0)),
       st.sampled_from(KINDS), st.sampled_from(BACKENDS))
def test_well_conditioned_fits_keep_the_constant_margin(seed, n, log_cond, kind, backend):
    """cond(S) <= 300, any orientation, at the paper's scale (centre ~3e-4 rad, sets ~3e-5 rad
    across): the factor is exactly ``1 + 1e-12`` (``β <= 1e-12``: ``κ_B <= tr(S) tr(S⁻¹) <=
    2 cond + 5``, so ``6 κ_B`` is below 3700 of the 8900 units of ``u`` the floor allows), so
    these results do not move (the floats of the constant factor: the next test)."""
    pts, center = ellipsoid_cloud(seed, n, 10.0**log_cond)
    got = fit(kind, backend, pts, center)
    assume(cond(got.shape) <= 300.0)            # few points: the MVEE may be flatter
    assert got.containment_margin == FLOOR


def test_well_conditioned_fits_give_the_floats_of_the_constant_margin(monkeypatch):
    """The same floats as the constant factor of before, where the factor is the floor."""
    cases = [ellipsoid_cloud(seed, 24, 10.0 ** (seed % 3)) for seed in range(12)]
    fits = [fit(kind, "reference", pts, center) for pts, center in cases for kind in KINDS]
    with monkeypatch.context() as mp:
        mp.setattr(mv, "_containment_factor", lambda *args: mv.CONTAINMENT_MARGIN)
        old = [fit(kind, "reference", pts, center) for pts, center in cases for kind in KINDS]
    for new, before in zip(fits, old):
        assert new.containment_margin == FLOOR
        np.testing.assert_array_equal(new.shape, before.shape)
        np.testing.assert_array_equal(new.center, before.center)
        assert new.volume_ratio_bound == before.volume_ratio_bound


@pytest.mark.parametrize("backend", BACKENDS)
def test_axis_aligned_sets_keep_the_floor_at_high_condition(backend):
    """``κ_B`` is invariant under diagonal scaling: an axis-aligned set of cond(S) 1e8 has
    ``κ_B ~ 3`` and, about a given centre, keeps the constant factor; with a free centre the
    rounding of the published centre (``u ‖c‖``, ``‖c‖ ~ 3e-4`` rad) against the thin
    semi-axis (``3e-9`` rad) is a real ``~1e-11``, and the factor says so. Every point inside,
    exactly, in both."""
    pts, center = ellipsoid_cloud(5, 30, 1e8, rotate=False)
    centered = fit("centered", backend, pts, center)
    free = fit("free", backend, pts, center)
    assert cond(centered.shape) > 1e7
    assert centered.containment_margin == FLOOR
    assert 1e-12 < free.containment_margin < 1e-9
    for got in (centered, free):
        assert exact_max_mahalanobis2(pts, got.center, got.shape) <= 1


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_near_singular_fits_raise_for_the_estimators_fallback(kind, backend):
    """cond(S) ~ 1e13 … 1e14, rotated: ``β > CONTAINMENT_MARGIN_MAX`` (or the Cholesky pivot
    test fails first): no ellipsoid is published, ``LinAlgError`` (the guaranteed and hybrid
    estimators meet it with their Fogel–Huang fallback); the kernel hands such a fit to the
    reference, which raises."""
    for seed, c in ((1, 1e13), (2, 3e13), (3, 1e14)):
        pts, center = ellipsoid_cloud(seed, 30, c)
        with pytest.raises(np.linalg.LinAlgError):
            fit(kind, backend, pts, center)


def _lower(kappa_b_target, rng):
    """A lower-triangular ``L`` with ``‖ |L⁻¹||L| ‖_F² ~ kappa_b_target`` (a unit-diagonal
    ``L`` with one large off-diagonal entry, rescaled by a random diagonal)."""
    t = math.sqrt(kappa_b_target) / 2.0
    low = np.array([[1.0, 0.0, 0.0], [t, 1.0, 0.0], [rng.normal(), rng.normal(), 1.0]])
    return low * rng.uniform(0.1, 10.0, size=3)[:, None]


def test_the_factor_raises_above_the_largest_margin():
    rng = np.random.default_rng(0)
    low = _lower(1e14, rng)
    s = low @ low.T
    with pytest.raises(np.linalg.LinAlgError, match="ill conditioned"):
        mv._containment_factor(mv._cholesky3(s), 3.0, 2.0, 0.0)
    assert mv._containment_factor(mv._cholesky3(np.eye(3)), 3.0, 2.0, 0.0) == \
        mv.CONTAINMENT_MARGIN


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 14.0), st.floats(1.0, 3.1),
       st.sampled_from([2.0, 3.0]), st.floats(0.0, 1e4))
def test_the_two_backends_compute_the_same_factor_bit_for_bit(seed, log_kappa, m_max, k, h):
    """For the same moment matrix ``S``, ``m_max`` and input bounds ``k``, ``h``, the kernel's
    factor
    (``_mvee_c.containment_factor``: its ``mv_cholesky`` and ``mv_containment_factor``, the
    code ``fit`` runs) equals the reference's (``_cholesky3``, ``_containment_factor``) bit for
    bit, and both decline (``None`` / ``LinAlgError``) on the same matrices."""
    c_mod = kernels.get("mvee_c")
    rng = np.random.default_rng(seed)
    low = _lower(10.0**log_kappa, rng)
    s = low @ low.T
    s = 0.5 * (s + s.T)
    got = c_mod.containment_factor(s, m_max, k, h, mv.CONTAINMENT_MARGIN,
                                   mv.CONTAINMENT_MARGIN_MAX)
    try:
        ref = mv._containment_factor(mv._cholesky3(s), m_max, k, h)
    except np.linalg.LinAlgError:
        ref = None
    assert got == ref


@pytest.mark.parametrize("name", ["guaranteed", "hybrid"])
def test_the_estimators_fall_back_when_a_fit_cannot_be_certified(monkeypatch, name):
    """What an uncertifiable fit does downstream: with ``CONTAINMENT_MARGIN_MAX = 0`` every fit
    is one (both backends read the constant at the call), so every exposure's fit raises
    ``LinAlgError``; the estimator publishes the Fogel–Huang update instead
    (``report.fallback``), a finite SPD ellipsoid that holds the truth (bounded noise)."""
    from startracker_align.core.ellipsoid import is_spd, mahalanobis
    from startracker_align.core.estimators import make_estimator
    from test_feasible_set import _run

    ctxs, truth = _run("paper", 3, 8, "all")
    est = make_estimator(name, math.radians(0.5))
    monkeypatch.setattr(mv, "CONTAINMENT_MARGIN_MAX", 0.0)
    fallbacks = 0
    for ctx, theta in zip(ctxs, truth):
        report = est.update(ctx)
        fallbacks += bool(report.fallback)
        assert is_spd(est.shape_rad2)
        assert np.all(np.isfinite(est.theta_rad))
        assert mahalanobis(est.shape_rad2, est.theta_rad, theta) <= 1.0 + 1e-9
    assert fallbacks == len(ctxs)
