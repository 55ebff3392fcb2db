"""Exposure-level estimators on simulated scenarios: containment, SPD, accuracy, outliers."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core import kernels
from startracker_align.core.ellipsoid import is_spd, mahalanobis
from startracker_align.core.estimators import (ESTIMATORS, ExposureContext, crlb_information,
                                               make_estimator, wahba_attitude)
from startracker_align.core.measurement import tangent_covariances
from startracker_align.core.rotations import ARCSEC_PER_RAD, quat_to_matrix, rotvec_to_matrix
from startracker_align.core.simulator import load_scenario

R0 = math.radians(0.5)


def _contexts(name, seed, n, pairing="all", overrides=None):
    scn = load_scenario(name, overrides={"seed": seed, **(overrides or {})})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    ctxs = [ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, noise[0], noise[1], pairing)
            for k in range(n)]
    return ctxs, scn.true_misalignment_rotvec_rad("st1", "st2")


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10**6), st.sampled_from(["paper", "all"]),
       st.sampled_from(["guaranteed", "hybrid", "paper"]))
def test_truth_inside_ellipsoid_after_every_update_under_bounded_noise(seed, pairing, name):
    ctxs, theta = _contexts("bounded", seed, 25, pairing)
    est = make_estimator(name, R0)
    for c in ctxs:
        est.update(c)
        assert is_spd(est.shape_rad2)
        assert mahalanobis(est.shape_rad2, est.theta_rad, theta) <= 1.0 + 1e-9


def test_guaranteed_converges_on_paper_scenario_and_keeps_truth():
    ctxs, theta = _contexts("paper", 0, 60)
    est = make_estimator("guaranteed", R0)
    for c in ctxs:
        est.update(c)
        assert mahalanobis(est.shape_rad2, est.theta_rad, theta) <= 1.0 + 1e-9
    err = np.linalg.norm(est.theta_rad - theta) * ARCSEC_PER_RAD
    assert err < 3.0  # floor ≈ 1.1″ (biases); the initial error is 112″
    assert np.sqrt(np.linalg.eigvalsh(est.shape_rad2)[-1]) * ARCSEC_PER_RAD < 120.0


@pytest.mark.parametrize("name", ["gls", "rls", "wahba", "hybrid"])
def test_point_estimators_reach_the_bias_floor(name):
    ctxs, theta = _contexts("paper", 1, 30)
    est = make_estimator(name, R0)
    for c in ctxs:
        est.update(c)
    assert np.linalg.norm(est.theta_rad - theta) * ARCSEC_PER_RAD < 2.0


def test_naive_is_limited_by_attitude_bias():
    ctxs, theta = _contexts("paper", 1, 40)
    est = make_estimator("naive", R0)
    for c in ctxs:
        est.update(c)
    err = np.linalg.norm(est.theta_rad - theta) * ARCSEC_PER_RAD
    assert 2.0 < err < 40.0  # the e0 biases of the two trackers do not cancel


def test_gls_near_crlb_without_bias():
    ctxs, theta = _contexts("paper_nobias", 2, 80)
    est = make_estimator("gls", R0)
    info = np.zeros((3, 3))
    scn = load_scenario("paper_nobias", overrides={"seed": 2})
    rot = quat_to_matrix(scn.true_relative_attitude_xyzw("st1", "st2"))
    for c in ctxs:
        est.update(c)
        r, s = c.ref.stars.measured_unit, c.other.stars.measured_unit
        info += crlb_information(r, tangent_covariances(r, c.noise_ref.sigma_rad, "polar_angles"),
                                 s @ rot.T, rot @ tangent_covariances(
                                     s, c.noise_other.sigma_rad, "polar_angles") @ rot.T)
    crlb = math.sqrt(np.trace(np.linalg.inv(info))) * ARCSEC_PER_RAD
    err = np.linalg.norm(est.theta_rad - theta) * ARCSEC_PER_RAD
    assert err < 4.0 * crlb  # one seed: a chi(3) draw; the benchmark reports the average ratio


def test_misidentified_stars_are_rejected_and_truth_kept():
    ctxs, theta = _contexts("paper", 3, 60, overrides={"misid_rate_per_exposure": 0.2})
    est = make_estimator("hybrid", R0)
    rejected = 0
    for c in ctxs:
        rep = est.update(c)
        rejected += rep.stars_rejected
        assert mahalanobis(est.shape_rad2, est.theta_rad, theta) <= 1.0 + 1e-9
    assert rejected >= 5
    assert np.linalg.norm(est.theta_rad - theta) * ARCSEC_PER_RAD < 2.0


def test_inconsistent_ellipsoid_is_inflated_not_reset():
    # the ellipsoidal observer (``guaranteed`` before the exact feasible set; see
    # test_feasible_set.py for the polytope's inflation)
    ctxs, theta = _contexts("paper", 4, 20)
    est = make_estimator("fogel_huang", R0)
    for c in ctxs[:10]:
        est.update(c)
    est.theta_rad = est.theta_rad + np.array([300.0, 0.0, 0.0]) / ARCSEC_PER_RAD  # push out
    rep = est.update(ctxs[10])
    assert rep.inflations >= 1 and not rep.ellipsoid_consistent
    for c in ctxs[11:]:
        est.update(c)
    assert mahalanobis(est.shape_rad2, est.theta_rad, theta) <= 1.0


@pytest.mark.parametrize("name", ESTIMATORS)
def test_state_dict_round_trip(name):
    ctxs, _ = _contexts("paper", 5, 5)
    est = make_estimator(name, R0)
    for c in ctxs:
        est.update(c)
    other = make_estimator(name, R0)
    other.load_state_dict(est.state_dict())
    np.testing.assert_array_equal(other.theta_rad, est.theta_rad)
    np.testing.assert_array_equal(other.shape_rad2, est.shape_rad2)
    with pytest.raises(ValueError, match="estimator"):
        make_estimator("gls" if name != "gls" else "rls", R0).load_state_dict(est.state_dict())


@pytest.mark.parametrize("name", ESTIMATORS)
def test_restore_of_a_snapshot_is_the_state_of_then_and_continues_as_its_state_dict_would(name):
    # the engine's per-exposure rollback: a snapshot taken after 5 exposures, 3 more, restore
    ctxs, _ = _contexts("paper", 7, 10)
    ctxs = [dataclasses.replace(c, dt_s=0.1) for c in ctxs]   # with drift: predict runs too
    est, twin = make_estimator(name, R0, 1e-7), make_estimator(name, R0, 1e-7)
    for c in ctxs[:5]:
        est.update(c)
    snap, then = est.snapshot(), est.state_dict()
    for c in ctxs[5:8]:
        est.update(c)
    assert est.state_dict() != then            # the three exposures changed it
    est.restore(snap)
    assert est.state_dict() == then
    twin.load_state_dict(then)
    for c in ctxs[8:]:
        est.update(c)
        twin.update(c)
    assert est.state_dict() == twin.state_dict()


def test_wahba_attitude_recovers_rotation():
    rng = np.random.default_rng(0)
    r_true = rotvec_to_matrix(rng.normal(size=3))
    m = rng.normal(size=(6, 3))
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    np.testing.assert_allclose(wahba_attitude(m, m @ r_true.T), r_true, atol=1e-12)


def test_make_estimator_rejects_unknown():
    with pytest.raises(ValueError, match="estimator"):
        make_estimator("kalman", R0)


@pytest.mark.parametrize("name, pairing", [("hybrid", "all"), ("guaranteed", "paper")])
def test_warm_start_by_vertex_provenance_equals_byte_matching(name, pairing):
    """The ellipsoid fit's warm start follows the previous weights by the vertex provenance of
    the clipped set (``FeasiblePolytope.source``); at every fit it equals the warm start that
    byte matching of the rows (``estimators._match_weights``) gives, and provenance was used."""
    from startracker_align.core import estimators as est_mod
    ctxs, _ = _contexts("paper", 5, 120, pairing)
    est = make_estimator(name, R0)
    warm = est._warm_weights
    calls = []

    def spy():
        w = warm()
        poly = est.feasible.polytope
        matched = est_mod._match_weights(poly.vertices, est.fit_vertices, est.fit_weights)
        if np.sum(matched) >= 0.5:
            assert np.array_equal(w, matched)
        calls.append(poly.source is not None and poly.source[0] is est.fit_vertices)
        return w

    est._warm_weights = spy
    # the multi-call path, where the warm start is _warm_weights' (the hybrid's one compiled
    # call maps the weights by the same provenance in C: test_exposure_c.py)
    with kernels.reference_only("exposure_c"):
        for ctx in ctxs:
            est.update(ctx)
    assert len(calls) > 60 and sum(calls) > 30
