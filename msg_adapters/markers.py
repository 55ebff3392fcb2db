"""``visualization_msgs/msg/MarkerArray`` of one pair's estimate, for RViz / Foxglove.

Contract (``docs/interfaces.md``, version 2): namespace ``<name>``, ``frame_id = "<ref>"``, drawn
at 1 m per arcsec of θ: id 0 the ellipsoid (``SPHERE``, centre θ̂, orientation and scale from P),
id 1 the feasible set (``TRIANGLE_LIST``, its hull), id 2 the estimate (``SPHERE``, small).

This module only builds the message from geometry already in marker units (metres = arcsec):
the ellipsoid's centre, orientation quaternion (x, y, z, w) and full axis lengths, and the
hull's triangles. The geometry itself is computed by the shell's core
(``startracker_align.core.markers``).

Two builders of the same message: :func:`numpy_to_marker_array` (the rclpy message, for tests and
tools) and :func:`marker_array_cdr` (its serialized CDR bytes, written from the numpy arrays
directly, for ``Publisher.publish(bytes)``: the live node's path). Why the second: the hull is
some 600 points, and a ``geometry_msgs/Point`` object per point (about 0.8 µs to build, then read
back attribute by attribute by rclpy's C conversion at publish) made the markers the largest
cost of a live update, about 1.3 ms of some 4 ms; the CDR writer (:mod:`msg_adapters.cdr`)
puts the triangles in with one ``tobytes`` (about 40 µs for the whole array). Both run the same
checks (:func:`check_marker_inputs`), and the bytes are those
``rclpy.serialization.serialize_message`` gives for the first's message, up to the alignment
padding (zeros here; whatever the buffer held there): test_markers.py checks on random inputs
that they decode to an equal message, have the same length and equal bytes outside the padding.
"""

from __future__ import annotations

from typing import Any

from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, Pose, Quaternion, Vector3
import numpy as np
from numpy.typing import ArrayLike
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters._common import (CONTRACT_UNIT_TOLERANCE, FloatArray, as_str, check_unit_quat,
                                  make_header)
from msg_adapters.cdr import F32_4, F64_10, I32_U32, U32, CdrWriter
from msg_adapters.errors import AdapterError, AdapterReason

ELLIPSOID_ID, HULL_ID, ESTIMATE_ID = 0, 1, 2
#: Colours (r, g, b, a): ellipsoid translucent blue, hull translucent orange, estimate red.
_COLOURS = {ELLIPSOID_ID: (0.2, 0.4, 1.0, 0.25), HULL_ID: (1.0, 0.6, 0.1, 0.5),
            ESTIMATE_ID: (1.0, 0.1, 0.1, 1.0)}


def _finite(a: ArrayLike, shape: tuple[int | None, ...], path: str) -> FloatArray:
    """``a`` as float64 of ``shape`` (``None``: any length), all finite."""
    v = np.asarray(a, dtype=np.float64)
    if v.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, v.shape)):
        raise AdapterError(path, f'expected shape {shape}, got {v.shape}')
    if not np.all(np.isfinite(v)):
        raise AdapterError(path, 'non-finite value', AdapterReason.NON_FINITE_VALUE)
    return v


def _marker(header: Any, ns: str, marker_id: int, kind: int) -> Marker:
    r, g, b, a = _COLOURS[marker_id]
    return Marker(header=header, ns=ns, id=marker_id, type=kind, action=Marker.ADD,
                  color=ColorRGBA(r=r, g=g, b=b, a=a), lifetime=Duration(sec=0, nanosec=0),
                  frame_locked=False)


def check_marker_inputs(
    stamp_ns: int,
    frame_id: str,
    ns: str,
    center_m: ArrayLike,
    orientation_xyzw: ArrayLike,
    axis_lengths_m: ArrayLike,
    hull_triangles_m: ArrayLike,
    estimate_diameter_m: float,
) -> tuple[Any, FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """The checks of :func:`numpy_to_marker_array` (same arguments): ``(header, centre (3,),
    q (4,), axis lengths (3,), triangles (T, 3, 3), estimate diameter)``, checked.

    Raises:
        AdapterError: as :func:`numpy_to_marker_array`.
    """
    header = make_header(stamp_ns, frame_id)
    as_str(ns, 'ns')
    c = _finite(center_m, (3,), 'center_m')
    q = check_unit_quat(orientation_xyzw, 'orientation_xyzw', CONTRACT_UNIT_TOLERANCE)
    axes = _finite(axis_lengths_m, (3,), 'axis_lengths_m')
    tri = _finite(hull_triangles_m, (None, 3, 3), 'hull_triangles_m')
    if not np.all(axes > 0) or not estimate_diameter_m > 0:
        raise AdapterError('axis_lengths_m', f'expected sizes > 0, got {axes.tolist()} and '
                           f'{estimate_diameter_m!r}')
    return header, c, q, axes, tri, float(estimate_diameter_m)


def numpy_to_marker_array(
    stamp_ns: int,
    frame_id: str,
    ns: str,
    center_m: ArrayLike,
    orientation_xyzw: ArrayLike,
    axis_lengths_m: ArrayLike,
    hull_triangles_m: ArrayLike,
    estimate_diameter_m: float,
) -> MarkerArray:
    """The contract's three markers (:func:`marker_array_cdr` gives its serialized bytes).

    Args:
        stamp_ns: stamp of the update drawn.
        frame_id: the reference tracker.
        ns: the aligned tracker's name.
        center_m: ``(3,)`` θ̂ in marker units (1 m per arcsec).
        orientation_xyzw: ``(4,)`` unit quaternion of the ellipsoid's principal axes.
        axis_lengths_m: ``(3,)`` full axis lengths (twice the semi-axes), > 0.
        hull_triangles_m: ``(T, 3, 3)`` triangles of the feasible set's hull (T may be 0).
        estimate_diameter_m: diameter of the estimate's sphere, > 0.

    Raises:
        AdapterError: bad stamp or frame, wrong shapes, non-finite values, non-unit quaternion,
            non-positive sizes.
    """
    header, c, q, axes, tri, d = check_marker_inputs(
        stamp_ns, frame_id, ns, center_m, orientation_xyzw, axis_lengths_m, hull_triangles_m,
        estimate_diameter_m)
    centre = Point(x=float(c[0]), y=float(c[1]), z=float(c[2]))
    ellipsoid = _marker(header, ns, ELLIPSOID_ID, Marker.SPHERE)
    ellipsoid.pose = Pose(position=centre, orientation=Quaternion(
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
    ellipsoid.scale = Vector3(x=float(axes[0]), y=float(axes[1]), z=float(axes[2]))
    hull = _marker(header, ns, HULL_ID, Marker.TRIANGLE_LIST)
    hull.pose = Pose(orientation=Quaternion(w=1.0))
    hull.scale = Vector3(x=1.0, y=1.0, z=1.0)
    # tolist(): Python floats of the whole array in one call (the same values as float() of
    # each element); indexing numpy scalars point by point cost half of this loop
    hull.points = [Point(x=x, y=y, z=z) for x, y, z in tri.reshape(-1, 3).tolist()]
    estimate = _marker(header, ns, ESTIMATE_ID, Marker.SPHERE)
    estimate.pose = Pose(position=centre, orientation=Quaternion(w=1.0))
    estimate.scale = Vector3(x=d, y=d, z=d)
    return MarkerArray(markers=[ellipsoid, hull, estimate])


def _write_marker(w: CdrWriter, sec: int, nanosec: int, frame_id: str, ns: str,
                  marker_id: int, kind: int, pose_scale: tuple[float, ...],
                  points: FloatArray) -> None:
    """One ``visualization_msgs/Marker`` as :func:`_marker` builds it: ``pose_scale`` the 10
    float64 of position, orientation (x, y, z, w) and scale; ``points`` ``(T, 3, 3)``."""
    w.pack(I32_U32, 4, sec, nanosec)  # header.stamp
    w.string(frame_id)
    w.string(ns)
    w.pack(I32_U32, 4, marker_id, kind)  # id, type (both int32; kind >= 0)
    w.pack(U32, 4, Marker.ADD)  # action
    w.pack(F64_10, 8, *pose_scale)
    w.pack(F32_4, 4, *_COLOURS[marker_id])
    w.pack(I32_U32, 4, 0, 0)  # lifetime
    w.boolean(False)  # frame_locked
    w.pack(U32, 4, points.shape[0] * 3)  # points
    w.f64_block(points)
    w.pack(U32, 4, 0)  # colors
    w.string('')  # texture_resource
    w.pack(I32_U32, 4, 0, 0)  # texture.header.stamp
    w.string('')  # texture.header.frame_id
    w.string('')  # texture.format
    w.pack(U32, 4, 0)  # texture.data
    w.pack(U32, 4, 0)  # uv_coordinates
    w.string('')  # text
    w.string('')  # mesh_resource
    w.string('')  # mesh_file.filename
    w.pack(U32, 4, 0)  # mesh_file.data
    w.boolean(False)  # mesh_use_embedded_materials


_NO_POINTS = np.zeros((0, 3, 3))


def marker_array_cdr(
    stamp_ns: int,
    frame_id: str,
    ns: str,
    center_m: ArrayLike,
    orientation_xyzw: ArrayLike,
    axis_lengths_m: ArrayLike,
    hull_triangles_m: ArrayLike,
    estimate_diameter_m: float,
) -> bytes:
    """:func:`numpy_to_marker_array`'s message as serialized CDR bytes (the same bytes as
    ``serialize_message`` of that message, up to the padding), for ``Publisher.publish``; same
    arguments, same checks.

    Raises:
        AdapterError: as :func:`numpy_to_marker_array`.
    """
    return bytes(_marker_array_writer(stamp_ns, frame_id, ns, center_m, orientation_xyzw,
                                      axis_lengths_m, hull_triangles_m, estimate_diameter_m).buf)


def _marker_array_writer(stamp_ns: int, frame_id: str, ns: str, center_m: ArrayLike,
                         orientation_xyzw: ArrayLike, axis_lengths_m: ArrayLike,
                         hull_triangles_m: ArrayLike, estimate_diameter_m: float
                         ) -> CdrWriter:
    """:func:`marker_array_cdr`'s writer (its padding runs: tests)."""
    header, c, q, axes, tri, d = check_marker_inputs(
        stamp_ns, frame_id, ns, center_m, orientation_xyzw, axis_lengths_m, hull_triangles_m,
        estimate_diameter_m)
    sec, nanosec = header.stamp.sec, header.stamp.nanosec
    cx, cy, cz = c.tolist()
    w = CdrWriter()
    w.pack(U32, 4, 3)  # markers
    _write_marker(w, sec, nanosec, frame_id, ns, ELLIPSOID_ID, Marker.SPHERE,
                  (cx, cy, cz, *q.tolist(), *axes.tolist()), _NO_POINTS)
    _write_marker(w, sec, nanosec, frame_id, ns, HULL_ID, Marker.TRIANGLE_LIST,
                  (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0), tri)
    _write_marker(w, sec, nanosec, frame_id, ns, ESTIMATE_ID, Marker.SPHERE,
                  (cx, cy, cz, 0.0, 0.0, 0.0, 1.0, d, d, d), _NO_POINTS)
    return w


def marker_array_to_numpy(msg: Any) -> dict[str, Any]:
    """Read back :func:`numpy_to_marker_array`'s message (tests, tools): ``center_m``,
    ``orientation_xyzw``, ``axis_lengths_m``, ``hull_triangles_m`` ``(T, 3, 3)``,
    ``estimate_diameter_m``, ``ns``, ``frame_id``."""
    markers = {m.id: m for m in msg.markers}
    if sorted(markers) != [ELLIPSOID_ID, HULL_ID, ESTIMATE_ID]:
        raise AdapterError('markers', f'expected ids 0, 1, 2, got {sorted(markers)}')
    e, h, s = markers[ELLIPSOID_ID], markers[HULL_ID], markers[ESTIMATE_ID]
    if (e.type, h.type, s.type) != (Marker.SPHERE, Marker.TRIANGLE_LIST, Marker.SPHERE):
        raise AdapterError('markers.type', 'expected SPHERE, TRIANGLE_LIST, SPHERE')
    o = e.pose.orientation
    pts = np.array([[p.x, p.y, p.z] for p in h.points], dtype=np.float64).reshape(-1, 3, 3)
    return {
        'ns': e.ns, 'frame_id': e.header.frame_id,
        'center_m': np.array([e.pose.position.x, e.pose.position.y, e.pose.position.z]),
        'orientation_xyzw': np.array([o.x, o.y, o.z, o.w]),
        'axis_lengths_m': np.array([e.scale.x, e.scale.y, e.scale.z]),
        'hull_triangles_m': pts,
        'estimate_diameter_m': float(s.scale.x),
    }
