"""Scalar ellipsoidal updates: outer-bound property, minimal volume, the printed ρ, refusals."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from startracker_align.core import observers as obs
from startracker_align.core.ellipsoid import Ellipsoid, is_spd, minkowski_sum_ball


def _random_case(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3))
    p = a @ a.T + 0.05 * np.eye(3)
    c = rng.normal(size=3)
    h = rng.normal(size=3)
    sigma = np.sqrt(h @ p @ h)
    delta = sigma * rng.uniform(0.02, 1.5)
    e = rng.uniform(-1.0, 1.0) * (delta + sigma)
    y = h @ c + e
    return rng, c, p, h, y, delta


def _points_in_intersection(rng, c, p, h, y, delta, n=4000):
    chol = np.linalg.cholesky(p)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.uniform(0, 1, size=(n, 1)) ** (1 / 3)
    pts = c + u @ chol.T
    return pts[np.abs(y - pts @ h) <= delta]


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["volume", "trace"]))
def test_guaranteed_update_contains_intersection(seed, criterion):
    rng, c, p, h, y, delta = _random_case(seed)
    c2, p2, status = obs.guaranteed_update(c, p, h, y, delta, criterion)
    assert status in (obs.UPDATED, obs.NO_INFORMATION)
    assert is_spd(p2)
    ell = Ellipsoid(c2, p2)
    for x in _points_in_intersection(rng, c, p, h, y, delta):
        assert ell.mahalanobis(x) <= 1.0 + 1e-9


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_paper_update_contains_intersection_and_printed_rho_is_conservative(seed):
    rng, c, p, h, y, delta = _random_case(seed)
    mu = rng.uniform(0, 0.5) * np.sqrt(h @ p @ h)
    c2, p2, status = obs.paper_update(c, p, h, y, delta, mu)
    assert is_spd(p2)
    ell = Ellipsoid(c2, p2)
    for x in _points_in_intersection(rng, c, p, h, y, delta):
        assert ell.mahalanobis(x) <= 1.0 + 1e-9
    sigma2 = h @ p @ h
    z = y - h @ c
    if status == obs.UPDATED:
        beta = min(1 - delta / abs(z), 1 / (1 + mu / np.sqrt(sigma2)))
        assert 1 + beta * z * z / sigma2 >= obs.exact_family_scale(beta, sigma2, z, delta) - 1e-12


@settings(max_examples=200, deadline=None)
@given(st.floats(0.5, 1.0), st.floats(0.01, 0.99))
def test_printed_rho_exceeds_exact_scale_whenever_innovation_exceeds_half_delta(frac, beta_frac):
    # |z̃| > δ/2 and β <= 1 − δ/|z̃|  =>  1 + β z̃²/σ² >= b(β)
    sigma2, delta = 1.0, 0.3
    z = delta / 2 / frac + 1e-9
    beta = beta_frac * max(0.0, 1 - delta / z)
    assert 1 + beta * z * z / sigma2 >= obs.exact_family_scale(beta, sigma2, z, delta) - 1e-12


def test_min_volume_lambda_is_the_minimum():
    rng, c, p, h, y, delta = _random_case(12345)
    y = h @ c + 0.3 * np.sqrt(h @ p @ h)
    delta = 0.2 * np.sqrt(h @ p @ h)
    c2, p2, status = obs.guaranteed_update(c, p, h, y, delta, "volume")
    assert status == obs.UPDATED
    sigma2, e = h @ p @ h, y - h @ c

    def det_for(lam):
        denom = delta**2 + lam * sigma2
        b = 1 + lam - lam * e * e / denom
        return np.linalg.det(b * (p - lam * np.outer(p @ h, p @ h) / denom))
    best = np.linalg.det(p2)
    for lam in np.linspace(1e-4, 50, 2000):
        assert det_for(lam) >= best * (1 - 1e-9)


def test_strip_missing_ellipsoid_is_inconsistent_and_leaves_state():
    c, p, h = np.zeros(3), np.eye(3), np.array([1.0, 0.0, 0.0])
    for fn in (lambda: obs.guaranteed_update(c, p, h, 3.0, 0.5),
               lambda: obs.paper_update(c, p, h, 3.0, 0.5, 0.0)):
        c2, p2, status = fn()
        assert status == obs.INCONSISTENT
        assert c2 is c and p2 is p


def test_strip_covering_ellipsoid_gives_no_information():
    c, p, h = np.zeros(3), np.eye(3), np.array([0.0, 1.0, 0.0])
    assert obs.guaranteed_update(c, p, h, 0.0, 2.0)[2] == obs.NO_INFORMATION


def test_paper_dead_zone():
    c, p, h = np.zeros(3), np.eye(3), np.array([0.0, 0.0, 1.0])
    assert obs.paper_update(c, p, h, 0.1, 0.2, 0.0)[2] == obs.NO_INFORMATION
    c2, p2, status = obs.paper_update(c, p, h, 0.5, 0.2, 0.0)
    assert status == obs.UPDATED
    # β = 1 − δ/|z̃| = 0.6 moves the centre 0.6 of the way to the measurement
    assert c2[2] == pytest.approx(0.3)


def test_minkowski_sum_contains_shifted_points():
    rng = np.random.default_rng(1)
    p = np.diag([4.0, 1.0, 0.25])
    p2 = minkowski_sum_ball(p, 0.5)
    ell = Ellipsoid(np.zeros(3), p2)
    for _ in range(2000):
        u = rng.normal(size=3)
        x = np.linalg.cholesky(p) @ (u / np.linalg.norm(u))
        w = rng.normal(size=3)
        assert ell.contains(x + 0.5 * w / np.linalg.norm(w))


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-6.0, 1.0))
def test_minkowski_sum_has_the_minimal_trace_of_the_family(l0, l1, l2, log_r):
    # P = diag(10^l) rotated; the family (1 + k) P + (1 + 1/k) r² I has its least trace
    # (sqrt(tr P) + sqrt(3) r)² at k = sqrt(3 r² / tr P): the returned member must be that one
    rng = np.random.default_rng(7)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    p = q @ np.diag(10.0 ** np.array([l0, l1, l2])) @ q.T
    r = 10.0 ** log_r
    p2 = minkowski_sum_ball(p, r)
    tr_opt = (np.sqrt(np.trace(p)) + np.sqrt(3.0) * r) ** 2
    np.testing.assert_allclose(np.trace(p2), tr_opt, rtol=1e-12)
    ks = np.geomspace(1e-8, 1e8, 2001)
    family = (1.0 + ks) * np.trace(p) + (1.0 + 1.0 / ks) * 3.0 * r * r
    assert np.trace(p2) <= family.min() * (1.0 + 1e-12)
    assert is_spd(p2)


def test_minkowski_sum_degenerate_radii():
    p = np.diag([4.0, 1.0, 0.25])
    assert minkowski_sum_ball(p, 0.0) is p
    # a radius far below the set's size: no overflow, P grows by about r sqrt(tr P / 3) I
    p2 = minkowski_sum_ball(p, 1e-300)
    assert np.all(np.isfinite(p2)) and is_spd(p2)
    np.testing.assert_allclose(p2, p, rtol=1e-12)
    # a radius far above: P' ≈ r² I (the ball dominates), still finite
    p3 = minkowski_sum_ball(np.eye(3) * 1e-30, 1.0)
    np.testing.assert_allclose(np.trace(p3), (np.sqrt(3e-30) + np.sqrt(3.0)) ** 2, rtol=1e-12)


def test_ellipsoid_rejects_bad_shape_matrices():
    with pytest.raises(ValueError, match="positive definite"):
        Ellipsoid(np.zeros(3), np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        Ellipsoid(np.zeros(3), np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]]))
    with pytest.raises(ValueError, match="non-finite"):
        Ellipsoid(np.zeros(3), np.diag([1.0, np.nan, 1.0]))
