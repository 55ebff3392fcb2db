"""Quaternion conventions, pinned against scipy's Rotation and hand-computed values."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from startracker_align.core import rotations as r

quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.asarray(v) / np.linalg.norm(v))


def test_rotation_about_z_by_90deg_maps_x_to_y():
    # hand value: q = (0, 0, sin 45°, cos 45°); R(q) x = y (active, child -> parent)
    q = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    np.testing.assert_allclose(r.quat_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(r.quat_to_matrix(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_hamilton_product_i_times_j_is_k():
    i, j, k = np.eye(4)[0], np.eye(4)[1], np.eye(4)[2]
    np.testing.assert_array_equal(r.quat_multiply(i, j), k)
    np.testing.assert_array_equal(r.quat_multiply(j, i), -k)


@settings(max_examples=200, deadline=None)
@given(quats, quats)
def test_matrix_product_and_rotvec_agree_with_scipy(p, q):
    np.testing.assert_allclose(r.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(r.quat_to_matrix(r.quat_multiply(p, q)),
                               (Rotation.from_quat(p) * Rotation.from_quat(q)).as_matrix(),
                               atol=1e-12)
    rv = r.quat_to_rotvec(q)
    if np.linalg.norm(rv) < np.pi - 1e-6:  # at exactly π, ±axis are the same rotation
        np.testing.assert_allclose(rv, Rotation.from_quat(q).as_rotvec(), atol=1e-10)
    np.testing.assert_allclose(r.rotvec_to_matrix(rv), r.quat_to_matrix(q), atol=1e-10)
    back = r.matrix_to_quat(r.quat_to_matrix(q))
    assert back[3] >= 0.0
    assert abs(abs(float(back @ q)) - 1.0) < 1e-12  # the same rotation, up to the double cover


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-3, 3, allow_nan=False), min_size=3, max_size=3))
def test_rotvec_round_trip(v):
    v = np.asarray(v)
    if np.linalg.norm(v) >= np.pi:
        v = v / np.linalg.norm(v) * 3.0
    np.testing.assert_allclose(r.quat_to_rotvec(r.rotvec_to_quat(v)), v, atol=1e-12)
    np.testing.assert_allclose(r.rotvec_to_quat(v), Rotation.from_rotvec(v).as_quat(), atol=1e-12)


def test_tiny_rotvec_is_exact():
    v = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(r.quat_to_rotvec(r.rotvec_to_quat(v)), v, rtol=1e-12)


def test_composition_frames():
    # q_AB: B in A; q_BC: C in B -> q_AC = q_AB ∘ q_BC maps C components to A components
    rng = np.random.default_rng(3)
    q_ab, q_bc = (r.quat_normalize(rng.normal(size=4)) for _ in range(2))
    v_c = rng.normal(size=3)
    v_a = r.quat_rotate(q_ab, r.quat_rotate(q_bc, v_c))
    np.testing.assert_allclose(r.quat_rotate(r.quat_multiply(q_ab, q_bc), v_c), v_a, atol=1e-14)


def test_skew_is_the_true_cross_product_matrix():
    x, y = np.array([0.3, -1.2, 2.0]), np.array([-0.7, 0.4, 1.1])
    np.testing.assert_allclose(r.skew(x) @ y, np.cross(x, y), atol=1e-15)
    # the paper's printed F(x) has first row (0, x3, x2): wrong sign of x3
    printed = np.array([[0, x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
    assert not np.allclose(printed @ y, np.cross(x, y))


def test_left_jacobian_first_order():
    rng = np.random.default_rng(7)
    th, d = rng.normal(size=3) * 0.5, rng.normal(size=3) * 1e-6
    lhs = r.rotvec_to_matrix(th + d)
    rhs = r.rotvec_to_matrix(r.left_jacobian(th) @ d) @ r.rotvec_to_matrix(th)
    assert np.abs(lhs - rhs).max() < 1e-11


@pytest.mark.parametrize("q", [[0.1, -0.2, 0.3, -0.9], [0.0, -0.6, 0.8, 0.0],
                               [-0.6, 0.0, 0.8, 0.0], [0.0, 0.0, -1.0, -0.0],
                               [0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5]])
def test_canonical_of_one_quaternion_equals_the_batched_rule_including_w_zero_ties(q):
    # the (4,) fast path and the (..., 4) loop: same member, same bits
    one = r.quat_canonical(np.array(q))
    batched = r.quat_canonical(np.array([q, q]))
    np.testing.assert_array_equal(one, batched[0])
    assert np.array_equal(np.signbit(one), np.signbit(batched[0]))


def test_batched_skew_is_the_stack_of_single_ones_exactly():
    v = np.random.default_rng(4).normal(size=(2, 5, 3))
    k = r.skew(v)
    assert k.shape == (2, 5, 3, 3) and k.dtype == np.float64
    for idx in np.ndindex(2, 5):
        np.testing.assert_array_equal(k[idx], r.skew(v[idx]))
        np.testing.assert_allclose(k[idx] @ [1.0, 2.0, 3.0], np.cross(v[idx], [1.0, 2.0, 3.0]),
                                   rtol=0, atol=1e-14)
    assert r.skew(np.zeros((0, 3))).shape == (0, 3, 3)


def test_canonical_picks_nonnegative_w():
    q = np.array([0.1, 0.2, 0.3, -0.927])
    assert r.quat_canonical(q)[3] > 0
    np.testing.assert_array_equal(r.quat_canonical(-q), r.quat_canonical(q))


def test_validate_unit_quat_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        r.validate_unit_quat([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        r.validate_unit_quat([np.nan, 0, 0, 1])
    with pytest.raises(ValueError, match="not unit"):
        r.validate_unit_quat([0, 0, 0, 2.0])
    with pytest.raises(ValueError, match="non-zero norm"):
        r.quat_normalize([0, 0, 0, 0])


def test_arcsec_conversion():
    assert r.ARCSEC_PER_RAD == pytest.approx(206264.80624709636, rel=1e-15)
    assert float(r.arcsec_to_rad(3600.0)) == pytest.approx(np.pi / 180, rel=1e-15)
