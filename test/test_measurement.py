"""Pair measurement model: h against finite differences of the exact model, signs, bounds."""

import numpy as np
import pytest

from startracker_align.core import measurement as m
from startracker_align.core.rotations import (ARCSEC_PER_RAD, quat_multiply, quat_normalize,
                                              quat_rotate, rotvec_to_quat, skew,
                                              unit_vectors_from_polar)
from startracker_align.core.types import StarFrame

AS = 1.0 / ARCSEC_PER_RAD


def _frames(rng, q_att1, q_rel, m1=5, m2=10, noise_rad=0.0):
    fov = np.radians(8.5)
    r_p1 = unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m1), rng.uniform(-fov, fov, m1))
    s_p2 = unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m2), rng.uniform(-fov, fov, m2))
    q_att2 = quat_multiply(q_att1, q_rel)
    r_cat, s_cat = quat_rotate(q_att1, r_p1), quat_rotate(q_att2, s_p2)

    def perturb(u):
        d = rng.normal(size=u.shape) * noise_rad
        v = u + d - np.sum(d * u, axis=1, keepdims=True) * u
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    return StarFrame(perturb(r_p1), r_cat), StarFrame(perturb(s_p2), s_cat)


Q_NOM = rotvec_to_quat([np.radians(66.0), 0.0, 0.0])
THETA_TRUE = np.array([-60.0, 30.0, -90.0]) * AS


@pytest.mark.parametrize("theta_lin", [np.zeros(3), THETA_TRUE, np.array([0.004, -0.002, 0.003])])
def test_h_matches_finite_differences_of_exact_model(theta_lin):
    rng = np.random.default_rng(11)
    q_att = quat_normalize(rng.normal(size=4))
    q_rel = quat_multiply(rotvec_to_quat(THETA_TRUE), Q_NOM)
    ref, other = _frames(rng, q_att, q_rel)
    meas = m.build_pair_measurements(ref, other, Q_NOM, theta_lin, 3 * AS, 3 * AS, "all")
    step = 1e-7
    jac = np.empty((meas.count, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = step
        jac[:, k] = (m.measured_dot(ref, other, Q_NOM, theta_lin + e)
                     - m.measured_dot(ref, other, Q_NOM, theta_lin - e)) / (2 * step)
    rel = np.linalg.norm(meas.h - jac) / np.linalg.norm(jac)
    assert rel < 1e-6


def test_innovation_is_catalog_minus_measured_and_vanishes_at_truth_without_noise():
    rng = np.random.default_rng(5)
    q_att = quat_normalize(rng.normal(size=4))
    q_rel = quat_multiply(rotvec_to_quat(THETA_TRUE), Q_NOM)
    ref, other = _frames(rng, q_att, q_rel)
    at_truth = m.build_pair_measurements(ref, other, Q_NOM, THETA_TRUE, AS, AS, "all")
    assert np.max(np.abs(at_truth.innovation)) < 1e-15
    at_zero = m.build_pair_measurements(ref, other, Q_NOM, np.zeros(3), AS, AS, "all")
    # sign: z̃ ≈ h (θ − θ̂), so with θ̂ = 0 the linear prediction h θ_true is the innovation
    pred = at_zero.h @ THETA_TRUE
    assert np.max(np.abs(at_zero.innovation - pred)) < 0.5 * np.linalg.norm(THETA_TRUE) ** 2
    assert np.corrcoef(pred, at_zero.innovation)[0, 1] > 0.999999


def test_h_equals_minus_paper_row_with_corrected_F():
    # paper eq. (10) with the true cross-product matrix: h_ε = r̃ᵀ F(ŝ); θ = −ε gives h = −h_ε
    rng = np.random.default_rng(2)
    ref, other = _frames(rng, quat_normalize(rng.normal(size=4)), Q_NOM)
    meas = m.build_pair_measurements(ref, other, Q_NOM, np.zeros(3), AS, AS, "paper")
    h_eps = np.einsum("ni,nij->nj", meas.r_meas, skew(meas.s_hat))
    np.testing.assert_allclose(meas.h, -h_eps, atol=1e-15)


def test_pairing_modes():
    i, j = m.pair_indices(5, 10, "paper")
    np.testing.assert_array_equal(i, np.arange(5))
    np.testing.assert_array_equal(j, np.arange(5))
    i, j = m.pair_indices(5, 10, "all")
    assert len(i) == 50 and len(set(zip(i.tolist(), j.tolist()))) == 50
    with pytest.raises(ValueError, match="pairing"):
        m.pair_indices(5, 10, "some")


def test_pair_bound_is_the_exact_worst_case_and_exceeds_the_printed_one():
    # ψ = 60°, δ_r = δ_s = 3": worst |cos ψ̃ − cos ψ| over |ψ̃ − ψ| <= 6"
    psi, d = np.radians(60.0), 6.0 * AS
    bound = m.angular_distance_bound(np.array([np.cos(psi)]), d)[0]
    # widening wins for ψ < 90°
    assert bound == pytest.approx(np.cos(psi) - np.cos(psi + d), rel=1e-12)
    assert bound == pytest.approx(d * np.sin(psi), rel=1e-4)
    # the paper's δz² <= δ_r² + δ_s² is exceeded by the attainable worst case
    assert bound > np.sqrt(2) * 3.0 * AS * np.sin(psi)


def test_pair_bound_holds_for_bounded_star_errors():
    rng = np.random.default_rng(8)
    bound_rad = 3.0 * AS
    q_att = quat_normalize(rng.normal(size=4))
    for _ in range(50):
        ref, other = _frames(rng, q_att, Q_NOM)
        # worst-style errors: full bound, random direction in the tangent plane

        def push(u):
            t = np.cross(u, rng.normal(size=u.shape))
            t /= np.linalg.norm(t, axis=1, keepdims=True)
            v = np.cos(bound_rad * 0.999) * u + np.sin(bound_rad * 0.999) * t
            return v
        ref = StarFrame(push(ref.measured_unit), ref.catalog_unit)
        other = StarFrame(push(other.measured_unit), other.catalog_unit)
        meas = m.build_pair_measurements(ref, other, Q_NOM, np.zeros(3), bound_rad, bound_rad)
        assert np.all(np.abs(meas.innovation) <= meas.noise_bound)


def test_linearization_remainder_within_half_delta_squared():
    rng = np.random.default_rng(4)
    ref, other = _frames(rng, quat_normalize(rng.normal(size=4)), Q_NOM)
    th0 = np.array([0.003, -0.001, 0.002])
    meas = m.build_pair_measurements(ref, other, Q_NOM, th0, AS, AS)
    for _ in range(100):
        delta = rng.normal(size=3) * 0.01
        rem = (m.measured_dot(ref, other, Q_NOM, th0 + delta)
               - m.measured_dot(ref, other, Q_NOM, th0) - meas.h @ delta)
        assert np.max(np.abs(rem)) <= m.LINEARIZATION_CONSTANT * (delta @ delta)


def test_tangent_covariances_models():
    u = unit_vectors_from_polar(np.array([0.3]), np.array([0.1]))
    iso = m.tangent_covariances(u, 2.0, "isotropic")[0]
    np.testing.assert_allclose(iso @ u[0], 0.0, atol=1e-15)
    assert np.trace(iso) == pytest.approx(8.0)
    pol = m.tangent_covariances(u, 2.0, "polar_angles")[0]
    assert np.trace(pol) == pytest.approx(4.0 * (1 + np.sin(0.1) ** 2))
    with pytest.raises(ValueError, match="noise model"):
        m.tangent_covariances(u, 1.0, "gauss")
