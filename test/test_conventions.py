"""Re-runs the worked example of docs/conventions.md: the paper's notation onto the code."""

import numpy as np

from startracker_align.core.rotations import (ARCMIN_PER_RAD, quat_conjugate, quat_multiply,
                                              quat_rotate, rotvec_to_quat)

EPS = np.array([1.0, -0.5, 1.5]) / ARCMIN_PER_RAD
Q_NOM = rotvec_to_quat([np.radians(66.0), 0.0, 0.0])


def _vec(v):
    return np.array([*v, 0.0])


def test_numbers_of_the_worked_example():
    np.testing.assert_allclose(Q_NOM, [0.5446390350150271, 0, 0, 0.838670567945424], atol=1e-15)
    q_rel = quat_multiply(rotvec_to_quat(-EPS), Q_NOM)
    np.testing.assert_allclose(
        q_rel, [0.5445170351646945, -5.783195944e-05, -2.225767999e-04, 0.8387497514339325],
        atol=1e-12)


def test_paper_eq1_Q_equals_Qhat_times_E_with_theta_minus_eps():
    q_rel = quat_multiply(rotvec_to_quat(-EPS), Q_NOM)   # contract: q_rel = q_err ∘ q_nom
    q_p2p1 = quat_conjugate(q_rel)                        # paper's Q_P2P1
    paper = quat_multiply(quat_conjugate(Q_NOM), rotvec_to_quat(EPS))   # Q̂ ∘ E
    np.testing.assert_allclose(q_p2p1, paper, atol=1e-15)


def test_paper_eq2_and_eq4():
    q_rel = quat_multiply(rotvec_to_quat(-EPS), Q_NOM)
    q = quat_conjugate(q_rel)
    s2 = np.array([0.1, -0.05, 1.0])
    s2 /= np.linalg.norm(s2)
    s1 = quat_rotate(q_rel, s2)
    paper = quat_multiply(quat_multiply(quat_conjugate(q), _vec(s2)), q)[:3]   # Q̄ ∘ s ∘ Q
    np.testing.assert_allclose(s1, paper, atol=1e-15)
    np.testing.assert_allclose(s1, [0.0990281, -0.9280386, 0.3590792], atol=5e-8)
    s_hat = quat_rotate(Q_NOM, s2)
    # eq. (4): s − ŝ = ŝ × ε to second order in |ε|
    assert np.linalg.norm((s1 - s_hat) - np.cross(s_hat, EPS)) < np.dot(EPS, EPS)
    # and with the contract's θ = −ε: s − ŝ = θ × ŝ
    assert np.linalg.norm((s1 - s_hat) - np.cross(-EPS, s_hat)) < np.dot(EPS, EPS)


def test_attitude_topic_is_the_papers_Q_IP():
    # r_I = Q_IP ∘ r_p ∘ Q̄_IP  <=>  r_I = R(q_att) r_p: the attitude quaternion as published
    q_att = rotvec_to_quat([0.3, -0.2, 1.1])
    r_p = np.array([0.0, 0.6, 0.8])
    paper = quat_multiply(quat_multiply(q_att, _vec(r_p)), quat_conjugate(q_att))[:3]
    np.testing.assert_allclose(quat_rotate(q_att, r_p), paper, atol=1e-15)
