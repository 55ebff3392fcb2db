"""The compiled MVEE kernel (core/csrc/_mvee_c.c) against its numpy reference (core/mvee.py).

Both run in one process: ``kernels.reference_only()`` forces the reference. Equivalence:

* discrete outcomes exactly: the iteration count (which includes whether a warm start was
  distrusted and the fit restarted cold), the support of the weights where it is generic;
* values within ``max(1e-12, COND_FACTOR · κ · eps)`` (:func:`_tolerance`), with
  ``κ = max(cond(P), cond(X(u₀)))`` (``u₀`` the start weights): the shape ``P`` relative to
  ``‖P‖``, the centre relative to the largest semi-axis ``√λ_max(P)``, the weights absolutely
  (they sum to 1), the volume-ratio bound relatively. Why scaled: the two backends invert
  ``X(u)`` differently (Cholesky in C, LU in LAPACK; neither order can be copied from the
  other), so their inverses differ by ``~ κ · eps``; the rank-one updates carry that
  difference into every step length until the next resynchronisation, and the final
  Mahalanobis scaling adds ``cond(P) · eps``. A warm start is accepted up to
  ``cond(X(u₀)) = 1e8``, so ``κ`` is the start's condition as well as the result's.
  Measured on 3000 random cases (all warm-start kinds, flatness 1…1e-4): at most ``44 κ eps``
  (the volume ratio; the shape 24, the weights 11, the centre 0.2); COND_FACTOR = 200 keeps a
  margin of 4.5. Paper-like sets have ``κ ~ 10²``, so about 4e-12; recorded hybrid calls of
  the paper scenario agree to 7e-13 (P) and 4e-13 (weights).

Containment: every point's Mahalanobis² in the compiled ``P`` is ``<= 1 + containment_margin``
as ``max_mahalanobis2`` computes it, at any conditioning: the fit's factor bounds every rounding
(``mvee._containment_factor``), and the check's own rounding is below that margin; the exact
check (rational arithmetic) is ``test_mvee_containment.py``'s, and the flat clouds here run it
too. The factor itself: ``containment_margin`` of the two backends within the shape's
tolerance (it is a function of ``S``; measured ``<= 3.7 cond(P) eps`` relative on 800 flat and
round clouds), exactly equal where it is the floor ``1e-12``; for the same ``S`` bit for bit
(``test_mvee_containment.py``).
"""

import contextlib
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from startracker_align.core import kernels, mvee as mv
from startracker_align.core.estimators import make_estimator
from startracker_align.core.mvee import max_mahalanobis2, mvee, mvee_centered

from test_feasible_set import _run
from test_mvee_containment import exact_max_mahalanobis2

EPS = float(np.finfo(np.float64).eps)
RTOL = 1e-12
COND_FACTOR = 200.0
ITERATION_COND_MAX = 1e8
R0 = math.radians(0.5)
# the paper scenario's scale: misalignments ~1e-4 rad, feasible sets ~1e-5 rad across
AXES_RAD = np.array([3e-5, 1e-5, 2e-6])
OFFSET_RAD = np.array([3e-4, -1e-4, 5e-5])


def _cloud(seed, n, flat=1.0):
    """``(N, 3)`` points about OFFSET_RAD, rotated at random, the last axis scaled by ``flat``,
    and a centre near their mean (for mvee_centered)."""
    rng = np.random.default_rng(seed)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    axes = AXES_RAD * np.array([1.0, 1.0, flat])
    pts = (rng.normal(size=(n, 3)) * axes) @ rot.T + OFFSET_RAD
    center = pts.mean(axis=0) + rot @ (rng.normal(size=3) * 0.05 * axes)
    return pts, center


def _warm(kind, cold_weights, seed):
    """A warm start of kind ``kind`` built from a cold fit's weights ``(N,)``."""
    rng = np.random.default_rng(seed)
    n = len(cold_weights)
    if kind == "none":
        return None
    if kind == "exact":
        return cold_weights.copy()
    if kind == "perturbed":
        return cold_weights * (1.0 + 0.3 * rng.random(n)) + 1e-3 * rng.random(n)
    if kind == "sparse":                       # a few points only: X(u) singular or poor
        w = np.zeros(n)
        w[rng.choice(n, size=min(n, 3), replace=False)] = 1.0
        return w
    if kind == "unnormalised":
        return 7.0 * rng.random(n)
    if kind == "invalid":
        w = rng.random(n)
        w[rng.integers(n)] = -1.0 if rng.random() < 0.5 else np.nan
        return w
    assert kind == "wrong_length"
    return np.full(n + 1, 1.0 / (n + 1))


def _fit(kind, pts, center, weights):
    if kind == "free":
        return mvee(pts, weights=weights)
    return mvee_centered(pts, center, weights=weights)


def _both(kind, pts, center, weights):
    with kernels.reference_only():
        ref = _fit(kind, pts, center, weights)
    return ref, _fit(kind, pts, center, weights)


def _cond(p):
    lam = np.linalg.eigvalsh(p)
    return float(lam[-1] / lam[0])


def _start_cond(kind, pts, center, weights):
    """``cond(X(u₀))`` of the reference's start (its scaling and :func:`mvee._initial_weights`)."""
    if kind == "free":
        origin = pts.mean(axis=0)
        x = (pts - origin) / np.max(np.abs(pts - origin))
        q = np.column_stack([x, np.ones(len(x))])
    else:
        q = (pts - center) / np.max(np.abs(pts - center))
    u0, _ = mv._initial_weights(q, weights)
    return _cond((q * u0[:, None]).T @ q)


def _tolerance(p, start_cond=1.0):
    """The equivalence tolerance for the reference shape ``p`` and start (module doc)."""
    return max(RTOL, COND_FACTOR * max(_cond(p), start_cond) * EPS)


def _assert_contained(pts, fit, exact=False):
    """Every point inside ``fit`` as the estimators' check computes it (within the fit's
    margin, module doc); with ``exact``, in rational arithmetic too."""
    assert max_mahalanobis2(pts, fit.center, fit.shape) <= 1.0 + fit.containment_margin
    if exact:
        assert exact_max_mahalanobis2(pts, fit.center, fit.shape) <= 1


def _assert_same_margin(ref, cmp, rtol):
    """The containment factors: equal at the floor, else within ``rtol`` relative."""
    floor = mv.CONTAINMENT_MARGIN - 1.0
    if ref.containment_margin == floor and cmp.containment_margin == floor:
        return
    assert cmp.containment_margin == pytest.approx(ref.containment_margin, rel=rtol)


def _assert_equivalent(ref, cmp, rtol):
    assert cmp.iterations == ref.iterations
    scale = float(np.linalg.norm(ref.shape))
    np.testing.assert_allclose(cmp.shape, ref.shape, rtol=0.0, atol=rtol * scale)
    semi_axis_max = math.sqrt(float(np.linalg.eigvalsh(ref.shape)[-1]))
    np.testing.assert_allclose(cmp.center, ref.center, rtol=0.0, atol=rtol * semi_axis_max)
    np.testing.assert_allclose(cmp.weights, ref.weights, rtol=0.0, atol=rtol)
    np.testing.assert_allclose(cmp.volume_ratio_bound, ref.volume_ratio_bound, rtol=rtol)


def test_compiled_mvee_kernel_is_active_in_this_install():
    assert kernels.get("mvee_c") is not None
    assert kernels.status()["mvee_c"] == "compiled"


def test_reference_only_runs_the_numpy_reference():
    pts, _ = _cloud(0, 12)
    with kernels.reference_only():
        assert kernels.get("mvee_c") is None
        np.testing.assert_array_equal(mvee(pts).shape, mv._mvee_reference(pts).shape)


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(4, 60), st.sampled_from(["free", "centered"]),
       st.sampled_from(["none", "exact", "perturbed", "sparse", "unnormalised", "invalid",
                        "wrong_length"]))
def test_compiled_equals_reference_on_random_clouds_cold_and_warm(seed, n, kind, warm):
    pts, center = _cloud(seed, n)
    with kernels.reference_only():
        cold = _fit(kind, pts, center, None)
    weights = _warm(warm, cold.weights, seed + 1)
    ref, cmp = _both(kind, pts, center, weights)
    tol = _tolerance(ref.shape, _start_cond(kind, pts, center, weights))
    _assert_equivalent(ref, cmp, tol)
    _assert_same_margin(ref, cmp, tol)
    np.testing.assert_array_equal(cmp.weights == 0.0, ref.weights == 0.0)
    if kind == "centered":
        np.testing.assert_array_equal(cmp.center, center)
    _assert_contained(pts, cmp)
    assert cmp.volume_ratio_bound <= 1.0 + mv.VOLUME_RTOL


@settings(max_examples=80, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(4, 40), st.sampled_from(["free", "centered"]),
       st.floats(-5.0, 0.0), st.sampled_from(["none", "exact", "perturbed"]))
def test_compiled_equals_reference_on_flat_clouds_within_conditioning(seed, n, kind,
                                                                      log_flat, warm):
    """Flatness 1 ... 1e-5 (cond(P) up to ~1e10): tolerance scaled by cond(P) (module doc),
    the containment factors too; every point inside both fits exactly. Beyond
    ``cond(P) = ITERATION_COND_MAX`` the rounding of ``X⁻¹`` (~1e-8 relative) can move an
    argmax or the stopping test by one step: there both fits must be certified and contain the
    points, and need not take the same path. A numerically singular ``X(u)`` is handed to the
    reference, so an exception is the reference's."""
    pts, center = _cloud(seed, n, 10.0**log_flat)
    outcomes = []
    try:
        with kernels.reference_only():
            weights = _warm(warm, _fit(kind, pts, center, None).weights, seed + 1)
    except np.linalg.LinAlgError:
        weights = None
    for use_reference in (True, False):
        with kernels.reference_only() if use_reference else contextlib.nullcontext():
            try:
                outcomes.append(_fit(kind, pts, center, weights))
            except np.linalg.LinAlgError as exc:
                outcomes.append(type(exc))
    ref, cmp = outcomes
    if isinstance(ref, type) or isinstance(cmp, type):
        assert cmp is ref
        return
    start_cond = _start_cond(kind, pts, center, weights)
    if max(_cond(ref.shape), start_cond) <= ITERATION_COND_MAX:
        _assert_equivalent(ref, cmp, _tolerance(ref.shape, start_cond))
        _assert_same_margin(ref, cmp, _tolerance(ref.shape, start_cond))
    else:                   # the certificate's own m_max carries a rounding of ~κ eps
        slack = 1.0 + COND_FACTOR * start_cond * EPS + COND_FACTOR * _cond(ref.shape) * EPS
        slack *= (1.0 + cmp.containment_margin) ** 1.5      # the factor beyond the floor
        assert cmp.volume_ratio_bound <= (1.0 + mv.VOLUME_RTOL) * slack
    _assert_contained(pts, cmp, exact=True)
    _assert_contained(pts, ref, exact=True)


@pytest.mark.parametrize("kind", ["free", "centered"])
def test_coplanar_points_give_the_reference_outcome(kind):
    """Exactly flat sets: X(u) singular; the kernel hands the call to the reference, so the
    outcome (an exception, or the same numbers) is the reference's."""
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.normal(size=(10, 2)) * 1e-5, np.zeros(10)]) + OFFSET_RAD
    center = pts.mean(axis=0)
    outcomes = []
    for use_reference in (True, False):
        try:
            if use_reference:
                with kernels.reference_only():
                    outcomes.append(_fit(kind, pts, center, None))
            else:
                outcomes.append(_fit(kind, pts, center, None))
        except (np.linalg.LinAlgError, ValueError) as exc:
            outcomes.append(type(exc))
    if isinstance(outcomes[0], type):
        assert outcomes[1] is outcomes[0]
    else:
        np.testing.assert_array_equal(outcomes[1].shape, outcomes[0].shape)


@pytest.mark.parametrize("kind", ["free", "centered"])
def test_non_finite_points_give_the_reference_outcome(kind):
    pts, center = _cloud(2, 10)
    pts[3, 1] = np.nan
    with kernels.reference_only():
        try:
            _fit(kind, pts, center, None)
            ref_exc = None
        except (np.linalg.LinAlgError, ValueError) as exc:
            ref_exc = type(exc)
    if ref_exc is None:
        fit = _fit(kind, pts, center, None)
        with kernels.reference_only():
            np.testing.assert_array_equal(fit.shape, _fit(kind, pts, center, None).shape)
    else:
        with pytest.raises(ref_exc):
            _fit(kind, pts, center, None)


@pytest.mark.parametrize("kind", ["free", "centered"])
def test_symmetric_sets_with_tied_kappa_agree(kind):
    """Cube and octahedron: every κ ties; argmax to the lowest index in both."""
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    octa = np.vstack([np.eye(3), -np.eye(3)])
    for pts in (cube * 1e-5 + OFFSET_RAD, octa * 1e-5 + OFFSET_RAD):
        ref, cmp = _both(kind, pts, OFFSET_RAD, None)
        _assert_equivalent(ref, cmp, RTOL)
        _assert_contained(pts, cmp)


def test_too_few_points_raise_like_the_reference():
    pts, center = _cloud(1, 3)
    with pytest.raises(ValueError, match="at least 4 points"):
        mvee(pts)
    with pytest.raises(ValueError, match="spanning"):
        mvee_centered(pts[:2], center)


def test_the_kernel_checks_its_buffers():
    _c = kernels.get("mvee_c")
    assert _c is not None
    pts, center = _cloud(3, 8)
    args = (8.1, 100, 32, 1e-8, 1e-12, 1e-9, 1.0 + 1e-12, 1e-3)
    u, c, p = np.empty(8), np.empty(3), np.empty((3, 3))
    assert _c.fit(pts, None, None, *args, u, c, p)[0] == 0
    with pytest.raises(ValueError, match="out_weights"):
        _c.fit(pts, None, None, *args, np.empty(7), c, p)
    with pytest.raises(ValueError, match="out_shape"):
        _c.fit(pts, None, None, *args, u, c, np.empty((3, 2)))
    with pytest.raises(ValueError, match="weights"):
        _c.fit(pts, None, np.ones(9), *args, u, c, p)
    with pytest.raises(ValueError, match="points"):
        _c.fit(pts[:, :2].copy(), None, None, *args, u, c, p)
    with pytest.raises(ValueError, match="center"):
        _c.fit(pts, np.zeros(4), None, *args, u, c, p)
    with pytest.raises(TypeError, match="C-contiguous"):
        _c.fit(np.asfortranarray(pts), None, None, *args, u, c, p)
    with pytest.raises(ValueError, match="dtype"):
        _c.fit(pts.astype(np.float32), None, None, *args, u, c, p)


def _estimator_runs(name, n_exposures):
    """Per exposure (θ̂, P, vertices) of estimator ``name`` on the paper scenario, reference
    backend of the MVEE and compiled (the other kernels compiled in both runs)."""
    ctxs, _ = _run("paper", 7, n_exposures, "all")
    runs = []
    for use_reference in (True, False):
        with kernels.reference_only("mvee_c") if use_reference else contextlib.nullcontext():
            est = make_estimator(name, R0)
            out = []
            for c in ctxs:
                est.update(c)
                out.append((est.theta_rad.copy(), est.shape_rad2.copy(),
                            est.feasible_set_vertices_rad.copy()))
                assert max_mahalanobis2(out[-1][2], out[-1][0], out[-1][1]) <= 1.0
            runs.append(out)
    return runs


def test_hybrid_on_simulated_exposures_agrees_between_backends():
    """The default estimator's real call sequence (the paper scenario's feasible sets, warm
    starts from the previous exposure): θ̂ and the vertices do not depend on the fit (θ̂ is the
    GLS estimate, the set is linearised there), so they are equal bit for bit; P per exposure
    within :func:`_tolerance` (cond(P) ~ 10²–10³ here)."""
    ref, cmp = _estimator_runs("hybrid", 40)
    for (theta_ref, shape_ref, v_ref), (theta, shape, v) in zip(ref, cmp):
        np.testing.assert_array_equal(theta, theta_ref)
        np.testing.assert_array_equal(v, v_ref)
        np.testing.assert_allclose(shape, shape_ref, rtol=0.0,
                                   atol=_tolerance(shape_ref) * float(np.linalg.norm(shape_ref)))


FEEDBACK_RTOL = 1e-10
"""Guaranteed estimator over 40 exposures: its centre is the next linearisation point, so a
fit's last-bit differences (<= 1e-12) enter the next polytope, whose vertices (intersections of
nearly parallel strips) move by more; measured <= 4e-11 relative (P) over 40 exposures."""


def test_guaranteed_on_simulated_exposures_agrees_between_backends():
    """The same vertex counts per exposure; θ̂ and P within FEEDBACK_RTOL (its doc)."""
    ref, cmp = _estimator_runs("guaranteed", 40)
    for (theta_ref, shape_ref, v_ref), (theta, shape, v) in zip(ref, cmp):
        assert len(v) == len(v_ref)
        semi_axis_max = math.sqrt(float(np.linalg.eigvalsh(shape_ref)[-1]))
        np.testing.assert_allclose(theta, theta_ref, rtol=0.0,
                                   atol=FEEDBACK_RTOL * semi_axis_max)
        np.testing.assert_allclose(shape, shape_ref, rtol=0.0,
                                   atol=FEEDBACK_RTOL * float(np.linalg.norm(shape_ref)))


# -- the containment check of the estimators' fit (_mvee_c.max_mahalanobis2) ---------------------
@pytest.mark.skipif(kernels.get("mvee_c") is None, reason="mvee_c not built")
@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.integers(1, 120), st.floats(-4.0, 0.0))
def test_compiled_containment_check_equals_the_reference(seed, n, log_flat):
    """``max_i (v_i − c)ᵀ P⁻¹ (v_i − c)`` by the kernel and by its reference
    ``mvee.max_mahalanobis2`` (the check of ``_PolytopeEstimator._keep_weights`` when the kernel
    declines): the same Cholesky and forward substitutions, so bit for bit; and both within
    ``COND_FACTOR · cond(P) · eps`` of an LU solve (numpy's)."""
    c_mod = kernels.get("mvee_c")
    pts, center = _cloud(seed, n, 10.0 ** log_flat)
    rng = np.random.default_rng(seed)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    shape = (q * (AXES_RAD * rng.uniform(0.5, 3.0, size=3)) ** 2) @ q.T
    shape = 0.5 * (shape + shape.T)
    got = c_mod.max_mahalanobis2(pts, center, shape)
    d = pts - center
    ref = float(np.max(np.einsum("ij,ij->i", d, np.linalg.solve(shape, d.T).T)))
    assert got is not None
    assert got == max_mahalanobis2(pts, center, shape)
    assert got == pytest.approx(ref, rel=max(RTOL, COND_FACTOR * np.linalg.cond(shape) * EPS))


@pytest.mark.skipif(kernels.get("mvee_c") is None, reason="mvee_c not built")
def test_compiled_containment_check_declines_what_is_not_spd():
    """A shape that is not numerically positive definite, or a non-finite point: ``None``
    (the caller's numpy reference decides); wrong shapes: ``ValueError``."""
    c_mod = kernels.get("mvee_c")
    pts = np.ones((4, 3))
    assert c_mod.max_mahalanobis2(pts, np.zeros(3), np.diag([1.0, 1.0, 0.0])) is None
    assert c_mod.max_mahalanobis2(pts, np.zeros(3), np.diag([1.0, 1.0, -1.0])) is None
    bad = pts.copy()
    bad[2, 1] = np.nan
    assert c_mod.max_mahalanobis2(bad, np.zeros(3), np.eye(3)) is None
    assert c_mod.max_mahalanobis2(pts, np.zeros(3), np.eye(3)) == pytest.approx(3.0, rel=1e-15)
    with pytest.raises(ValueError):
        c_mod.max_mahalanobis2(pts, np.zeros(2), np.eye(3))
    with pytest.raises(ValueError):
        c_mod.max_mahalanobis2(pts[:0], np.zeros(3), np.eye(3))
    with pytest.raises(ValueError):
        c_mod.max_mahalanobis2(np.ones((4, 2)), np.zeros(3), np.eye(3))
