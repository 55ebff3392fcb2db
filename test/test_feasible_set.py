"""The exact feasible set (core/polytope.py), its ellipsoids (core/mvee.py) and the estimators
built on them (guaranteed, hybrid): containment, exactness, tightness, drift, persistence."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from scipy.optimize import minimize

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.estimators import (ExposureContext, FeasibleSetFilter,
                                               _measurements, make_estimator,
                                               random_walk_covariance)
from startracker_align.core.mvee import max_mahalanobis2, mvee, mvee_centered
from startracker_align.core.polytope import (BALL_CIRCUMRADIUS_FACTOR, EmptySetError,
                                             FeasiblePolytope, exact_halfwidths)
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.core.simulator import load_scenario

R0 = math.radians(0.5)
AS = 1.0 / ARCSEC_PER_RAD


def _run(name, seed, n, pairing="all", overrides=None, dt_s=0.1):
    """Contexts of ``n`` exposures and the truth θ(t_k) of each."""
    scn = load_scenario(name, overrides={"seed": seed, **(overrides or {})})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    ctxs, truth = [], []
    for k in range(n):
        e1, e2 = s1.exposure(k), s2.exposure(k)
        ctxs.append(ExposureContext(e1, e2, q_nom, noise[0], noise[1], pairing,
                                    dt_s if k else 0.0))
        truth.append(scn.true_misalignment_rotvec_rad("st1", "st2", e2.stamp_ns / 1e9))
    return ctxs, truth


def _drift_overrides(amplitude_arcsec, period_s):
    return {"trackers": {"st2": {"misalignment_amplitude_arcsec": list(amplitude_arcsec),
                                 "misalignment_period_s": period_s}}}


def _rate_bound_rad_s(amplitude_arcsec, period_s):
    # |dθ/dt| <= 2π |a| / T for θ(t) = θ0 + a sin(2πt/T); 5 % margin for the rotation-vector
    # composition of the body-frame φ (second order at arcmin angles)
    return 1.05 * 2.0 * math.pi * float(np.linalg.norm(amplitude_arcsec)) / period_s * AS


# -- the estimators on the set: containment ------------------------------------------------------
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10**6), st.sampled_from(["paper", "all"]),
       st.sampled_from(["guaranteed", "hybrid"]))
def test_truth_in_polytope_and_vertices_in_ellipsoid_constant_truth(seed, pairing, name):
    ctxs, truth = _run("bounded", seed, 25, pairing)
    est = make_estimator(name, R0)
    for c, th in zip(ctxs, truth):
        est.update(c)
        v = est.feasible_set_vertices_rad
        assert est.feasible.polytope.contains(th, tol_rad=1e-15)
        assert max_mahalanobis2(v, est.theta_rad, est.shape_rad2) <= 1.0
        assert max_mahalanobis2(th[None, :], est.theta_rad, est.shape_rad2) <= 1.0


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10**6), st.sampled_from(["guaranteed", "hybrid"]),
       st.floats(5.0, 40.0), st.floats(10.0, 60.0))
def test_truth_in_polytope_and_vertices_in_ellipsoid_drifting_truth(seed, name, amp, period):
    amplitude = (amp, 0.75 * amp, 1.25 * amp)
    ctxs, truth = _run("bounded", seed, 40, "all", _drift_overrides(amplitude, period))
    est = make_estimator(name, R0, _rate_bound_rad_s(amplitude, period))
    for c, th in zip(ctxs, truth):
        est.update(c)
        assert est.feasible.polytope.contains(th, tol_rad=1e-15)
        assert max_mahalanobis2(est.feasible_set_vertices_rad, est.theta_rad,
                                est.shape_rad2) <= 1.0
        assert max_mahalanobis2(th[None, :], est.theta_rad, est.shape_rad2) <= 1.0


def test_without_the_drift_bound_the_set_loses_a_moving_truth():
    # the reason for the widening: a set that only shrinks does not follow a moving truth
    amplitude, period = (30.0, 20.0, 40.0), 8.0
    ctxs, truth = _run("bounded", 3, 60, "all", _drift_overrides(amplitude, period))
    est = make_estimator("guaranteed", R0, 0.0)
    lost = 0
    for c, th in zip(ctxs, truth):
        rep = est.update(c)
        lost += rep.inflations > 0 or not est.feasible.polytope.contains(th, tol_rad=1e-15)
    assert lost > 0


# -- exactness of the recursion -------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recursive_polytope_equals_polytope_of_all_strips(seed):
    ctxs, truth = _run("bounded", seed, 8, "paper")
    f = FeasibleSetFilter(R0)
    rows, offsets = [f.polytope.normals], [f.polytope.offsets]
    for c in ctxs:
        step = f.assimilate(_measurements(c, f.polytope.centroid()))
        rows.append(step.halfspace_rows)
        offsets.append(step.halfspace_offsets)
    a, b = np.vstack(rows), np.concatenate(offsets)
    poly = f.polytope
    lam, axes = np.linalg.eigh(mvee(poly.vertices).shape)
    dirs = np.vstack([np.eye(3), axes.T, np.random.default_rng(seed).normal(size=(6, 3))])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    c = poly.centroid()
    exact = exact_halfwidths(a, b, dirs, c, poly.radius_about(c))
    lo, hi = poly.support_range(dirs)
    np.testing.assert_allclose(0.5 * (hi - lo), exact, rtol=1e-9)
    assert poly.facet_count < len(b)   # redundant facets were pruned


def test_facet_cap_is_an_outer_approximation():
    ctxs, _ = _run("bounded", 4, 12, "all")
    f = FeasibleSetFilter(R0)
    steps = [f.assimilate(_measurements(c, f.polytope.centroid())) for c in ctxs]
    exact = f.polytope
    capped = FeasiblePolytope.ball(np.zeros(3), R0)
    for s in steps:
        capped = capped.intersect(s.halfspace_rows, s.halfspace_offsets, max_facets=10)
        assert capped.facet_count <= 10
    dirs = np.random.default_rng(0).normal(size=(50, 3))
    lo_e, hi_e = exact.support_range(dirs)
    lo_c, hi_c = capped.support_range(dirs)
    assert np.all(hi_c >= hi_e - 1e-15) and np.all(lo_c <= lo_e + 1e-15)
    assert exact.facet_count > 10


# -- the polytope itself --------------------------------------------------------------------------
def test_initial_polyhedron_contains_the_ball():
    c = np.array([1e-4, -2e-4, 3e-5])
    poly = FeasiblePolytope.ball(c, R0)
    assert poly.facet_count == 26 and len(poly.vertices) == 48
    np.testing.assert_allclose(np.linalg.norm(poly.vertices - c, axis=1),
                               BALL_CIRCUMRADIUS_FACTOR * R0, rtol=1e-12)
    u = np.random.default_rng(1).normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    assert all(poly.contains(c + R0 * x, tol_rad=1e-15) for x in u)


def test_emptying_halfspace_raises_and_leaves_the_set():
    poly = FeasiblePolytope.ball(np.zeros(3), 1.0)
    with pytest.raises(EmptySetError):
        poly.intersect(np.array([[1.0, 0.0, 0.0]]), np.array([-2.0]))
    assert poly.facet_count == 26
    half = poly.intersect(np.array([[2.0, 0.0, 0.0]]), np.array([0.0]))   # any row norm
    assert np.max(half.vertices[:, 0]) <= 1e-15
    assert half.intersect(np.array([[1.0, 0.0, 0.0]]), np.array([5.0])) is half   # redundant


def test_widening_contains_the_minkowski_sum_with_the_ball():
    ctxs, _ = _run("bounded", 5, 6, "all")
    f = FeasibleSetFilter(R0)
    for c in ctxs:
        f.assimilate(_measurements(c, f.polytope.centroid()))
    poly, d = f.polytope, 2.0 * AS
    wide = poly.widened(d)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = rng.dirichlet(np.ones(len(poly.vertices)), size=300)
    pts = w @ poly.vertices + d * u
    assert all(wide.contains(p, tol_rad=1e-15) for p in pts)
    # the fast path (vertices moved along) agrees with a fresh enumeration of the same facets
    fresh = FeasiblePolytope._from_halfspaces(wide.normals, wide.offsets, wide.centroid())
    dirs = rng.normal(size=(40, 3))
    np.testing.assert_allclose(wide.support_range(dirs)[1], fresh.support_range(dirs)[1],
                               rtol=1e-12, atol=1e-18)


def test_polytope_state_round_trip_is_bit_identical():
    ctxs, _ = _run("bounded", 6, 5, "all")
    f = FeasibleSetFilter(R0)
    for c in ctxs:
        f.assimilate(_measurements(c, f.polytope.centroid()))
    back = FeasiblePolytope.from_state_dict(json.loads(json.dumps(f.polytope.state_dict())))
    np.testing.assert_array_equal(back.vertices, f.polytope.vertices)
    np.testing.assert_array_equal(back.normals, f.polytope.normals)
    bad = f.polytope.state_dict()
    bad["vertices"][0] = [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="violates"):
        FeasiblePolytope.from_state_dict(bad)


# -- MVEE -----------------------------------------------------------------------------------------
def _reference_mvee_logdet(points, center=None):
    """log det of the optimal shape by SLSQP on the dual (an independent solver)."""
    x = points if center is None else points - center
    q = x if center is not None else np.column_stack([x, np.ones(len(x))])
    n = len(q)

    def neg_logdet(u):
        return -np.linalg.slogdet((q * u[:, None]).T @ q)[1]

    res = minimize(neg_logdet, np.full(n, 1.0 / n), method="SLSQP", bounds=[(0.0, 1.0)] * n,
                   constraints=[{"type": "eq", "fun": lambda u: np.sum(u) - 1.0}],
                   options={"ftol": 1e-14, "maxiter": 1000})
    u = res.x
    if center is not None:
        return math.log(np.linalg.det(3.0 * (x * u[:, None]).T @ x))
    c = u @ x
    d = x - c
    return math.log(np.linalg.det(3.0 * (d * u[:, None]).T @ d))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10**6), st.integers(6, 30))
def test_mvee_within_one_percent_of_reference_and_contains_exactly(seed, n):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * np.array([3e-5, 1e-5, 2e-6]) + np.array([3e-4, -1e-4, 5e-5])
    fit = mvee(pts)
    assert max_mahalanobis2(pts, fit.center, fit.shape) <= 1.0
    ratio = math.exp(0.5 * (np.linalg.slogdet(fit.shape)[1] - _reference_mvee_logdet(pts)))
    assert 1.0 - 1e-6 <= ratio <= 1.01
    assert fit.volume_ratio_bound <= 1.01


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10**6), st.integers(6, 30))
def test_centred_mvee_within_one_percent_of_reference_and_contains_exactly(seed, n):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * np.array([3e-5, 1e-5, 2e-6])
    c = pts.mean(axis=0) + rng.normal(size=3) * 1e-6
    fit = mvee_centered(pts, c)
    np.testing.assert_array_equal(fit.center, c)
    assert max_mahalanobis2(pts, c, fit.shape) <= 1.0
    ratio = math.exp(0.5 * (np.linalg.slogdet(fit.shape)[1] - _reference_mvee_logdet(pts, c)))
    assert 1.0 - 1e-6 <= ratio <= 1.01


def test_mvee_of_a_cube_is_the_circumscribed_sphere():
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    fit = mvee(cube, volume_rtol=1e-6)
    np.testing.assert_allclose(fit.shape, 3.0 * np.eye(3), rtol=1e-5)
    np.testing.assert_allclose(fit.center, 0.0, atol=1e-9)


def test_mvee_warm_start_gives_the_same_certificate_in_fewer_iterations():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(80, 3))
    cold = mvee(pts)
    warm = mvee(pts, weights=cold.weights)
    assert warm.iterations < cold.iterations
    assert warm.volume_ratio_bound <= 1.01


# -- tightness on the paper geometry (the targets, one seed) ------------------------------
@pytest.mark.parametrize("scenario", ["paper", "bounded"])
def test_published_ellipsoids_are_close_to_the_exact_set(scenario):
    ctxs, _ = _run(scenario, 0, 60)
    ests = {n: make_estimator(n, R0) for n in ("guaranteed", "hybrid", "fogel_huang")}
    for c in ctxs:
        for e in ests.values():
            e.update(c)
    v = ests["guaranteed"].feasible_set_vertices_rad

    def ratios(e):
        lam, axes = np.linalg.eigh(e.shape_rad2)
        proj = v @ axes
        return np.sqrt(lam) / (0.5 * (proj.max(axis=0) - proj.min(axis=0)))

    g, h, fh = (ratios(ests[n]) for n in ("guaranteed", "hybrid", "fogel_huang"))
    assert np.median(g) <= 1.2 and g.max() <= 1.35
    assert np.median(h) <= 1.3 and h.max() <= 1.5
    assert np.median(fh) > np.median(g)            # the per-scalar ellipsoid is looser


# -- estimator level ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["guaranteed", "hybrid"])
def test_state_round_trip_continues_bit_identically(name):
    amplitude, period = (10.0, 5.0, 8.0), 30.0
    ctxs, _ = _run("bounded", 7, 14, "all", _drift_overrides(amplitude, period))
    w = _rate_bound_rad_s(amplitude, period)
    a, b = make_estimator(name, R0, w), make_estimator(name, R0, w)
    for c in ctxs[:7]:
        a.update(c)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    for c in ctxs[7:]:
        a.update(c)
        b.update(c)
    np.testing.assert_array_equal(a.theta_rad, b.theta_rad)
    np.testing.assert_array_equal(a.shape_rad2, b.shape_rad2)
    np.testing.assert_array_equal(a.feasible_set_vertices_rad, b.feasible_set_vertices_rad)


def test_set_that_lost_the_truth_is_inflated_not_reset():
    ctxs, truth = _run("paper", 4, 20)
    est = make_estimator("guaranteed", R0)
    for c in ctxs[:10]:
        est.update(c)
    shift = np.array([300.0, 0.0, 0.0]) * AS                   # push the set off the truth
    poly = est.feasible.polytope
    est.feasible.polytope = FeasiblePolytope(poly.normals, poly.offsets + poly.normals @ shift,
                                             poly.vertices + shift)
    est.theta_rad = est.theta_rad + shift
    rep = est.update(ctxs[10])
    assert rep.inflations >= 1 and not rep.ellipsoid_consistent
    for c in ctxs[11:]:
        est.update(c)
    assert max_mahalanobis2(truth[-1][None, :], est.theta_rad, est.shape_rad2) <= 1.0


def test_random_walk_grows_every_semi_axis_by_the_step():
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    cov = q @ np.diag([4.0, 1.0, 0.01]) @ q.T
    grown = random_walk_covariance(cov, 0.5)
    np.testing.assert_allclose(np.sqrt(np.linalg.eigvalsh(grown)),
                               np.sqrt([0.01, 1.0, 4.0]) + 0.5, rtol=1e-12)
    assert random_walk_covariance(cov, 0.0) is cov


def test_engine_publishes_the_vertices():
    scn = load_scenario("bounded")
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    shapes = {}
    for est in ("hybrid", "gls"):
        eng = AlignmentEngine(AlignmentConfig.from_params({"estimator": est}))
        out = []
        for k in range(3):
            for sim in (s1, s2):
                e = sim.exposure(k)
                out += eng.add_attitude(sim.name, e.stamp_ns, e.attitude_xyzw)
                out += eng.add_stars(sim.name, e.stamp_ns, e.stars)
        v = out[-1].feasible_set_vertices_rad
        shapes[est] = v.shape
        if est == "hybrid":
            p, c = out[-1].ellipsoid_rad2, out[-1].misalignment_rotvec_rad
            assert max_mahalanobis2(v, c, p) <= 1.0
    assert shapes["gls"] == (0, 3)
    assert shapes["hybrid"][0] >= 4 and shapes["hybrid"][1] == 3
