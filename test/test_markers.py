"""Contract v2 outputs: the feasible-set cloud and the RViz markers (adapters and geometry)."""

from __future__ import annotations

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

pytest.importorskip('rclpy')

from msg_adapters import AdapterError  # noqa: E402
from msg_adapters.feasible_set import feasible_set_to_numpy, numpy_to_feasible_set  # noqa: E402
from msg_adapters.markers import (_marker_array_writer, marker_array_cdr,  # noqa: E402
                                  marker_array_to_numpy, numpy_to_marker_array)
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from startracker_align.core.markers import (ellipsoid_marker_geometry,  # noqa: E402
                                            hull_triangles_arcsec)
from startracker_align.core.rotations import ARCSEC_PER_RAD, quat_to_matrix  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402


def test_feasible_set_cloud_has_the_contract_layout_and_round_trips_bit_exact() -> None:
    v = np.random.default_rng(1).normal(size=(7, 3)) * 1e-4
    msg = numpy_to_feasible_set(123, 'st1', v)
    assert msg.header.frame_id == 'st1' and msg.height == 1 and msg.width == 7
    assert msg.point_step == 24 and msg.row_step == 7 * 24 and not msg.is_bigendian
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, 8, 1), ('y', 8, 8, 1), ('z', 16, 8, 1)]
    stamp_ns, back = feasible_set_to_numpy(msg, expected_frame_id='st1')
    assert stamp_ns == 123 and back.tobytes() == v.tobytes()


def test_feasible_set_refuses_bad_input() -> None:
    with pytest.raises(AdapterError, match=r'vertices_rad: expected shape \(N, 3\)'):
        numpy_to_feasible_set(1, 'st1', np.zeros((4, 2)))
    with pytest.raises(AdapterError, match='non-finite'):
        numpy_to_feasible_set(1, 'st1', [[0.0, np.nan, 0.0]])
    msg = numpy_to_feasible_set(1, 'st1', np.zeros((2, 3)))
    msg.point_step = 32
    with pytest.raises(AdapterError, match='point_step 24'):
        feasible_set_to_numpy(msg)


def _spd(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(3, 3)) * 1e-5
    return a @ a.T + 1e-12 * np.eye(3)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_ellipsoid_marker_pose_and_scale_reproduce_p(seed: int) -> None:
    """R diag((L/2)²) Rᵀ = P (arcsec²): the marker draws exactly the published ellipsoid."""
    rng = np.random.default_rng(seed)
    p = _spd(rng)
    theta = rng.normal(size=3) * 1e-4
    centre, q, lengths = ellipsoid_marker_geometry(theta, p)
    r = quat_to_matrix(q)
    back = r @ np.diag((lengths / 2.0) ** 2) @ r.T
    np.testing.assert_allclose(back, p * ARCSEC_PER_RAD**2, rtol=1e-9,
                               atol=1e-9 * np.abs(p).max() * ARCSEC_PER_RAD**2)
    np.testing.assert_allclose(centre, theta * ARCSEC_PER_RAD, rtol=1e-15)
    assert abs(np.linalg.det(r) - 1.0) < 1e-12


def test_hull_triangles_cover_a_cube_and_are_empty_when_flat() -> None:
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    tri = hull_triangles_arcsec(cube / ARCSEC_PER_RAD)
    assert tri.shape == (12, 3, 3)  # 6 faces, 2 triangles each
    np.testing.assert_allclose(np.unique(tri.reshape(-1, 3), axis=0), cube, atol=1e-12)
    assert hull_triangles_arcsec(np.zeros((3, 3))).shape == (0, 3, 3)
    flat = cube.copy()
    flat[:, 2] = 0.0
    assert hull_triangles_arcsec(flat).shape == (0, 3, 3)


def test_marker_array_has_the_contract_ids_types_and_round_trips() -> None:
    rng = np.random.default_rng(3)
    p = _spd(rng)
    theta = rng.normal(size=3) * 1e-4
    centre, q, lengths = ellipsoid_marker_geometry(theta, p)
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * 1e-5
    tri = hull_triangles_arcsec(cube)
    msg = numpy_to_marker_array(7, 'st1', 'st2', centre, q, lengths, tri, 0.5)
    assert [(m.id, m.type, m.ns, m.header.frame_id) for m in msg.markers] == [
        (0, Marker.SPHERE, 'st2', 'st1'), (1, Marker.TRIANGLE_LIST, 'st2', 'st1'),
        (2, Marker.SPHERE, 'st2', 'st1')]
    back = marker_array_to_numpy(msg)
    np.testing.assert_array_equal(back['center_m'], centre)
    np.testing.assert_array_equal(back['axis_lengths_m'], lengths)
    np.testing.assert_array_equal(back['hull_triangles_m'], tri)
    assert back['estimate_diameter_m'] == 0.5
    with pytest.raises(AdapterError, match='sizes > 0'):
        numpy_to_marker_array(7, 'st1', 'st2', centre, q, -lengths, tri, 0.5)
    with pytest.raises(AdapterError, match='not unit'):
        numpy_to_marker_array(7, 'st1', 'st2', centre, 2 * q, lengths, tri, 0.5)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_vertices=st.sampled_from([0, 3, 4, 9, 60]),
       stamp_ns=st.integers(0, 2**31 * 10**9 - 1),
       names=st.sampled_from([('st1', 'st2'), ('a', 'tracker_long_name'), ('réf', 'x')]))
def test_marker_array_cdr_is_the_serialized_message(seed: int, n_vertices: int, stamp_ns: int,
                                                    names: tuple[str, str]) -> None:
    """``marker_array_cdr`` = ``serialize_message(numpy_to_marker_array(...))``: the same length,
    equal bytes outside the alignment padding (rclpy leaves its padding bytes uninitialised),
    and it decodes to the message a subscriber of the rclpy-built one receives (every field;
    the colours are float32 on the wire, so the decoded rclpy message, not the built one)."""
    rng = np.random.default_rng(seed)
    centre, q, lengths = ellipsoid_marker_geometry(rng.normal(size=3) * 1e-4, _spd(rng))
    tri = hull_triangles_arcsec(rng.normal(size=(n_vertices, 3)) * 1e-5)
    frame_id, ns = names
    args = (stamp_ns, frame_id, ns, centre, q, lengths, tri, 0.5)
    msg = numpy_to_marker_array(*args)
    ours = marker_array_cdr(*args)
    theirs = serialize_message(msg)
    assert len(ours) == len(theirs)
    padding = np.zeros(len(ours), dtype=bool)
    for start, length in _marker_array_writer(*args).padding:
        padding[start:start + length] = True
    a, b = np.frombuffer(ours, np.uint8), np.frombuffer(theirs, np.uint8)
    assert np.array_equal(a[~padding], b[~padding])
    assert not a[padding].any()
    assert deserialize_message(ours, MarkerArray) == deserialize_message(theirs, MarkerArray)
    np.testing.assert_array_equal(
        marker_array_to_numpy(deserialize_message(ours, MarkerArray))['hull_triangles_m'], tri)


def test_marker_array_cdr_refuses_what_the_message_builder_refuses() -> None:
    rng = np.random.default_rng(4)
    centre, q, lengths = ellipsoid_marker_geometry(rng.normal(size=3) * 1e-4, _spd(rng))
    tri = np.zeros((0, 3, 3))
    with pytest.raises(AdapterError, match='sizes > 0'):
        marker_array_cdr(7, 'st1', 'st2', centre, q, -lengths, tri, 0.5)
    with pytest.raises(AdapterError, match='not unit'):
        marker_array_cdr(7, 'st1', 'st2', centre, 2 * q, lengths, tri, 0.5)
    with pytest.raises(AdapterError, match='hull_triangles_m'):
        marker_array_cdr(7, 'st1', 'st2', centre, q, lengths, np.zeros((2, 3)), 0.5)
    with pytest.raises(AdapterError, match='non-empty frame'):
        marker_array_cdr(7, '', 'st2', centre, q, lengths, tri, 0.5)
