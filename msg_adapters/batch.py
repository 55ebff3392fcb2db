"""Many tracker messages per numpy call: the batch readers of ``startracker-align process``.

:func:`quaternion_stamped_batch` and :func:`pointcloud2_batch` read a list of messages of one
topic at once (one ``(N, 4)`` array of the quaternions; one structured-array decode, one norm
pass and one duplicate-id pass over every star of every cloud of one layout) and return, for
each message, either the values the per-message adapter
(:func:`~msg_adapters.quaternion_stamped_to_numpy`, :func:`~msg_adapters.pointcloud2_to_stars`)
would return, or ``None``: "not proven valid here, ask the per-message adapter". A message gets
values only when every check the per-message adapter makes is known to pass for it (the same
rules, on the same plain ``int`` / ``float`` / ``str`` values, unit tests with a margin of
:data:`NORM_MARGIN` inside the tolerance so that a different rounding of the norm cannot change
the verdict); everything else -- a malformed message, a value at the edge of a tolerance, an
unusual type, a padded or empty cloud -- is left to the per-message adapter, which then raises
exactly its own :class:`~msg_adapters.AdapterError` (or accepts the message). The outcome of
every message is therefore the per-message adapter's, by construction; the batch only saves
the per-message Python and numpy call overhead of the messages that pass.
"""

from __future__ import annotations

from collections.abc import Sequence
import array
from typing import Any

import numpy as np
from numpy.typing import NDArray

from msg_adapters._common import (
    CONTRACT_UNIT_TOLERANCE,
    INT32_MAX,
    NS_PER_S,
    UINT32_MAX,
    FloatArray,
)
from msg_adapters.errors import AdapterError
from msg_adapters.star_cloud import (
    STAR_UNIT_TOLERANCE,
    StarArrays,
    _Layout,
    _layout,
    _layout_key,
    star_columns,
)

#: Fast-path unit tests accept ``| ||v|| - 1 | <= tolerance - NORM_MARGIN`` only. The
#: per-message adapters compute the norm with ``q.dot(q)`` / ``einsum`` of one message; the batch
#: computes it over many rows, which may round differently in the last bits (~1e-16): a value
#: within this margin of the tolerance is left to the per-message adapter.
NORM_MARGIN = 1e-12

#: Plain buffer types of a cloud's ``data`` that the batch reads (others: per message).
_PLAIN_DATA = (bytes, bytearray, memoryview, array.array)


def _plain_stamp_ns(msg: Any, expected_frame_id: str | None) -> int | None:
    """``header.stamp`` in ns if the header passes :func:`read_header`'s checks on plain values
    (``int`` sec in [0, INT32_MAX], ``int`` nanosec in [0, 1e9), ``str`` frame equal to
    ``expected_frame_id``); ``None`` otherwise."""
    try:
        header = msg.header
        stamp = header.stamp
        sec = stamp.sec
        nanosec = stamp.nanosec
        frame_id = header.frame_id
    except AttributeError:
        return None
    if type(sec) is not int or type(nanosec) is not int or type(frame_id) is not str:
        return None
    if not (0 <= sec <= INT32_MAX and 0 <= nanosec < NS_PER_S):
        return None
    if expected_frame_id is not None and frame_id != expected_frame_id:
        return None
    return sec * NS_PER_S + nanosec


_NO_QUATERNION = (0.0, 0.0, 0.0, 0.0)


def quaternion_stamped_batch(
    msgs: Sequence[Any],
    expected_frame_id: str | None = None,
    unit_tolerance: float = CONTRACT_UNIT_TOLERANCE,
) -> list[tuple[int, FloatArray] | None]:
    """``QuaternionStamped`` messages, all at once.

    Args:
        msgs: the messages (rclpy, or objects with the same attributes).
        expected_frame_id, unit_tolerance: as :func:`~msg_adapters.quaternion_stamped_to_numpy`.

    Returns:
        Per message, ``(stamp_ns, q_xyzw)`` exactly as
        :func:`~msg_adapters.quaternion_stamped_to_numpy` returns it (``q_xyzw`` a ``(4,)``
        float64 row of one ``(N, 4)`` array, the message's components unchanged), or ``None``
        where the per-message adapter must decide.
    """
    stamps: list[int | None] = []
    rows: list[tuple[float, float, float, float]] = []
    for msg in msgs:
        stamp_ns = _plain_stamp_ns(msg, expected_frame_id)
        try:
            q = msg.quaternion
            row = (q.x, q.y, q.z, q.w)
        except AttributeError:
            stamp_ns, row = None, _NO_QUATERNION
        if stamp_ns is not None and not all(type(c) is float for c in row):
            stamp_ns = None  # int / bool / numpy scalars: the adapter's own rules
        stamps.append(stamp_ns)
        rows.append(row if stamp_ns is not None else _NO_QUATERNION)
    q_all = np.array(rows, dtype=np.float64).reshape(len(rows), 4)
    with np.errstate(over='ignore', invalid='ignore'):
        norm = np.sqrt(np.einsum('ij,ij->i', q_all, q_all))
        # NaN / Inf rows fail this test too (comparisons with NaN are false)
        ok = np.abs(norm - 1.0) <= unit_tolerance - NORM_MARGIN
    return [(s, q_all[i]) if s is not None and ok[i] else None
            for i, s in enumerate(stamps)]


def _plain_cloud(msg: Any, expected_frame_id: str | None, max_points: int | None,
                 keys: dict[tuple[int, int], tuple[Any, ...] | None]
                 ) -> tuple[int, int, tuple[Any, ...], Any] | None:
    """``(stamp_ns, n_points, layout key, data)`` of a cloud whose header, sizes and buffer pass
    every structural check of :func:`~msg_adapters.pointcloud2_to_stars` on plain values,
    packed rows, at least one point; ``None`` otherwise. The layout (fields) is checked by the
    caller, once per key.

    ``keys`` memoises the layout key by ``(id(fields), point_step)`` over one batch: the bag
    reader (and rclpy) hand out the same ``fields`` object for every cloud of a layout, and
    every message of the batch, hence every ``fields`` object, lives until the batch ends."""
    stamp_ns = _plain_stamp_ns(msg, expected_frame_id)
    if stamp_ns is None:
        return None
    try:
        is_bigendian = msg.is_bigendian
        height, width = msg.height, msg.width
        point_step, row_step = msg.point_step, msg.row_step
        fields, data = msg.fields, msg.data
    except AttributeError:
        return None
    if is_bigendian is not False or not isinstance(data, _PLAIN_DATA):
        return None
    if isinstance(data, array.array) and data.typecode != 'B':
        return None
    view = memoryview(data)
    if not view.c_contiguous:
        return None
    if not (type(height) is int and type(width) is int and type(point_step) is int
            and type(row_step) is int):
        return None
    if not (0 <= height <= UINT32_MAX and 0 <= width <= UINT32_MAX
            and 0 <= point_step <= UINT32_MAX and 0 <= row_step <= UINT32_MAX):
        return None
    n_points = height * width
    if n_points == 0 or (max_points is not None and n_points > max_points):
        return None
    if row_step != width * point_step or view.nbytes != height * row_step:
        return None
    if not isinstance(fields, (list, tuple)):
        return None
    memo = (id(fields), point_step)
    if memo in keys:
        key = keys[memo]
    else:
        key = keys[memo] = _layout_key(list(fields), point_step)
    if key is None:
        return None
    return stamp_ns, n_points, key, data


def pointcloud2_batch(
    msgs: Sequence[Any],
    expected_frame_id: str | None = None,
    max_points: int | None = None,
    unit_tolerance: float = STAR_UNIT_TOLERANCE,
) -> list[tuple[int, StarArrays] | None]:
    """Stars ``PointCloud2`` messages, all at once.

    Args:
        msgs: the clouds (rclpy, or objects with the same attributes).
        expected_frame_id, max_points, unit_tolerance: as
            :func:`~msg_adapters.pointcloud2_to_stars`.

    Returns:
        Per message, ``(stamp_ns, stars)`` with the values
        :func:`~msg_adapters.star_cloud_stamp_ns` and :func:`~msg_adapters.pointcloud2_to_stars`
        return (``stars`` arrays are C-contiguous row slices of arrays shared by the batch), or
        ``None`` where the per-message adapter must decide.
    """
    out: list[tuple[int, StarArrays] | None] = [None] * len(msgs)
    groups: dict[tuple[Any, ...], list[tuple[int, int, int, Any]]] = {}
    layouts: dict[tuple[Any, ...], _Layout | None] = {}
    keys: dict[tuple[int, int], tuple[Any, ...] | None] = {}
    for i, msg in enumerate(msgs):
        plain = _plain_cloud(msg, expected_frame_id, max_points, keys)
        if plain is None:
            continue
        stamp_ns, n_points, key, data = plain
        if key not in layouts:
            try:  # the adapter's own field validation, once per layout
                layouts[key] = _layout(msg, msg.point_step)
            except AdapterError:
                layouts[key] = None
        if layouts[key] is not None:
            groups.setdefault(key, []).append((i, stamp_ns, n_points, data))
    for key, members in groups.items():
        layout = layouts[key]
        assert layout is not None
        for i, stamp_ns, stars in _decode_group(layout, members, unit_tolerance):
            out[i] = (stamp_ns, stars)
    return out


def _unit_rows(vectors: FloatArray, unit_tolerance: float) -> NDArray[np.bool_]:
    """Per row of ``vectors`` ``(k, 3)``: ``| ||v|| - 1 | <= unit_tolerance - NORM_MARGIN``, the
    unit test of ``_check_stars`` with the margin to spare (a NaN or Inf fails it: the row is
    then also proven finite)."""
    with np.errstate(over='ignore', invalid='ignore'):
        norm = np.sqrt(np.einsum('ij,ij->i', vectors, vectors))
        unit: NDArray[np.bool_] = np.abs(norm - 1.0) <= unit_tolerance - NORM_MARGIN
    return unit


def _stars_proven(measured: FloatArray, catalog: FloatArray, star_id: NDArray[np.uint32],
                  magnitude: NDArray[np.float32], unit_tolerance: float) -> bool:
    """Every value check of ``_check_stars`` passes for one cloud's columns, with the rules
    :func:`_decode_group` proves for a group: both vectors of every star by
    :func:`_unit_rows`, no infinite magnitude, distinct non-zero ids."""
    if not _unit_rows(np.concatenate((measured, catalog)), unit_tolerance).all():
        return False
    if np.isinf(magnitude).any():
        return False
    known = [i for i in star_id.tolist() if i != 0]  # a few stars: a set beats numpy masking
    return len(set(known)) == len(known)


def _decode_group(layout: _Layout, members: list[tuple[int, int, int, Any]],
                  unit_tolerance: float) -> list[tuple[int, int, StarArrays]]:
    """Clouds of one validated layout: one decode of all their points, the value checks of
    ``_check_stars`` over all of them, the clouds that pass split out."""
    counts = np.array([n for _, _, n, _ in members], dtype=np.int64)
    starts = np.concatenate(([0], np.cumsum(counts)))
    total = int(starts[-1])
    points = np.frombuffer(b''.join(data for _, _, _, data in members), dtype=layout.dtype,
                           count=total)
    measured, catalog, star_id, magnitude = star_columns(points, layout, total)
    unit = _unit_rows(np.concatenate((measured, catalog)), unit_tolerance)
    point_ok = unit[:total] & unit[total:] & ~np.isinf(magnitude)
    cloud = np.repeat(np.arange(len(members), dtype=np.int64), counts)
    cloud_ok = np.logical_and.reduceat(point_ok, starts[:-1])  # every cloud has >= 1 point
    # duplicate non-zero ids within one cloud: sort (cloud, id) pairs, compare neighbours
    known = star_id != 0
    keys = cloud[known] * (UINT32_MAX + 1) + star_id[known].astype(np.int64)
    keys.sort()
    dup = keys[1:][keys[1:] == keys[:-1]] // (UINT32_MAX + 1)
    cloud_ok[dup] = False
    result = []
    for k, (i, stamp_ns, _, _) in enumerate(members):
        if cloud_ok[k]:
            a, b = int(starts[k]), int(starts[k + 1])
            result.append((i, stamp_ns, StarArrays(measured[a:b], catalog[a:b], star_id[a:b],
                                                   magnitude[a:b])))
    return result
