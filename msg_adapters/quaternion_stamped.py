"""``geometry_msgs/msg/QuaternionStamped`` <-> ``(stamp_ns, q_xyzw)``.

Quaternions are in ROS order ``(x, y, z, w)`` (Hamilton; the project's conventions are in
``docs/conventions.md``).
Used for ``/<name>/attitude`` (frame ``icrf``) and the alignment node's
``relative_attitude`` / ``misalignment`` outputs (frame ``<ref>``). The writer has a serialized
twin, :func:`quaternion_stamped_cdr` (the CDR bytes for ``Publisher.publish``), running the same
checks (:func:`check_quaternion_stamped_inputs`).
"""

from __future__ import annotations

import functools
import math
from typing import Any

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Quaternion, QuaternionStamped
import numpy as np
from numpy.typing import ArrayLike
from std_msgs.msg import Header

from msg_adapters._common import (
    CONTRACT_UNIT_TOLERANCE,
    FloatArray,
    as_finite_float,
    check_header,
    check_unit_quat,
    get_field,
    read_header,
)
from msg_adapters.cdr import CDR_LE, I32_U32, CdrWriter

_COMPONENTS = ('x', 'y', 'z', 'w')
_COMPONENT_PATHS = tuple(f'quaternion.{c}' for c in _COMPONENTS)


def quaternion_stamped_to_numpy(
    msg: Any,
    expected_frame_id: str | None = None,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> tuple[int, FloatArray]:
    """Read a ``QuaternionStamped``.

    Args:
        msg: a ``geometry_msgs/msg/QuaternionStamped`` (rclpy or any object with the same
            attributes, e.g. a deserialized bag message).
        expected_frame_id: if given, ``header.frame_id`` must equal it.
        unit_tolerance: largest accepted ``| ||q|| - 1 |``.

    Returns:
        ``(stamp_ns, q_xyzw)``: the stamp ``sec * 10**9 + nanosec`` as ``int`` and the
        quaternion as a float64 array ``(4,)``, exactly as in the message (not renormalised).

    Raises:
        AdapterError: missing field, wrong type, negative or out-of-range stamp, wrong frame,
            non-finite component, norm beyond ``unit_tolerance``.
    """
    stamp_ns, _ = read_header(msg, expected_frame_id)
    quat = get_field(msg, 'quaternion', 'quaternion')
    components = [as_finite_float(get_field(quat, c, path), path)
                  for c, path in zip(_COMPONENTS, _COMPONENT_PATHS)]
    q = np.array(components, dtype=np.float64)
    # Fast path of the unit check: the components are finite, and bounded so the dot product
    # cannot overflow (no warning); the norm is computed as check_unit_quat computes it
    # (np.linalg.norm of a 1-D array: sqrt of the same dot product, correctly rounded both
    # ways), so the same quaternions pass. Anything else goes through check_unit_quat.
    if type(unit_tolerance) is float and max(map(abs, components)) <= 2.0:
        if not abs(math.sqrt(q.dot(q)) - 1.0) > unit_tolerance:
            return stamp_ns, q
    return stamp_ns, check_unit_quat(q, 'quaternion', unit_tolerance)


def check_quaternion_stamped_inputs(
    stamp_ns: int,
    q_xyzw: ArrayLike,
    frame_id: str,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> tuple[int, int, FloatArray]:
    """The checks of :func:`numpy_to_quaternion_stamped` and :func:`quaternion_stamped_cdr`
    (same arguments): ``(sec, nanosec, q (4,))``, checked.

    Raises:
        AdapterError: as :func:`numpy_to_quaternion_stamped`.
    """
    sec, nanosec = check_header(stamp_ns, frame_id)
    return sec, nanosec, check_unit_quat(q_xyzw, 'q_xyzw', unit_tolerance)


def numpy_to_quaternion_stamped(
    stamp_ns: int,
    q_xyzw: ArrayLike,
    frame_id: str,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> QuaternionStamped:
    """Build a ``QuaternionStamped`` (:func:`quaternion_stamped_cdr` gives its serialized
    bytes).

    Args:
        stamp_ns: stamp in integer nanoseconds, ``0 <= stamp_ns`` (``sec`` must fit int32).
        q_xyzw: ``(4,)`` unit quaternion ``(x, y, z, w)``; written as given (no sign change).
        frame_id: ``header.frame_id`` (non-empty), e.g. ``"icrf"`` or the reference tracker.
        unit_tolerance: largest accepted ``| ||q|| - 1 |``.

    Raises:
        AdapterError: bad stamp, empty frame, wrong shape, non-finite or non-unit quaternion.
    """
    sec, nanosec, q = check_quaternion_stamped_inputs(stamp_ns, q_xyzw, frame_id, unit_tolerance)
    x, y, z, w = q.tolist()  # Python floats, the same values as float() of each
    return QuaternionStamped(header=Header(stamp=Time(sec=sec, nanosec=nanosec),
                                           frame_id=frame_id),
                             quaternion=Quaternion(x=x, y=y, z=z, w=w))


def quaternion_stamped_cdr(
    stamp_ns: int,
    q_xyzw: ArrayLike,
    frame_id: str,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> bytes:
    """:func:`numpy_to_quaternion_stamped`'s message as serialized CDR bytes, for
    ``Publisher.publish``: ``serialize_message`` of that message's bytes, with zeros in the
    alignment padding (:mod:`msg_adapters.cdr`); same arguments, same checks.

    Raises:
        AdapterError: as :func:`numpy_to_quaternion_stamped`.
    """
    sec, nanosec, q = check_quaternion_stamped_inputs(stamp_ns, q_xyzw, frame_id, unit_tolerance)
    # the writer's bytes (_quaternion_stamped_writer), its one constant run cached: the stamp
    # at body offset 0 (4-aligned), the frame and the padding to the quaternion, which depend
    # on frame_id alone, then the quaternion, 8-aligned (about 1.9 µs against 3.7)
    return b''.join((CDR_LE, I32_U32.pack(sec, nanosec), _frame_run(frame_id),
                     q.astype('<f8', copy=False).tobytes()))


@functools.lru_cache(maxsize=64)
def _frame_run(frame_id: str) -> bytes:
    """What :func:`_quaternion_stamped_writer` writes between the stamp and the quaternion
    for ``frame_id`` (the string, then zeros to the quaternion's 8-alignment)."""
    w = CdrWriter()
    w.header(0, 0, frame_id)
    stamp_end = len(CDR_LE) + I32_U32.size
    w.align(8)
    return bytes(w.buf[stamp_end:])


def _quaternion_stamped_writer(stamp_ns: int, q_xyzw: ArrayLike, frame_id: str,
                               unit_tolerance: float) -> CdrWriter:
    """:func:`quaternion_stamped_cdr`'s writer (its padding runs: tests)."""
    sec, nanosec, q = check_quaternion_stamped_inputs(stamp_ns, q_xyzw, frame_id, unit_tolerance)
    w = CdrWriter()
    w.header(sec, nanosec, frame_id)
    w.f64_block(q)  # quaternion: x, y, z, w
    return w
