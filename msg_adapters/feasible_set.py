"""``sensor_msgs/msg/PointCloud2`` of the feasible set's vertices <-> ``(N, 3)`` float64 array.

Contract (``docs/interfaces.md``, version 2): ``/alignment/<name>/feasible_set`` lists the
vertices of the exact feasible set of θ as points with fields ``x, y, z`` (FLOAT64, offsets 0, 8,
16, ``point_step = 24``), in rad, in the ``<ref>`` frame; ``height = 1``, ``width = N``,
little-endian, ``is_dense = true``. The writer has a serialized twin, :func:`feasible_set_cdr`
(the CDR bytes for ``Publisher.publish``), running the same checks
(:func:`check_feasible_set_inputs`).
"""

from __future__ import annotations

import array
import functools
from typing import Any

from builtin_interfaces.msg import Time
import numpy as np
from numpy.typing import ArrayLike
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters._common import (UINT32_MAX, FloatArray, as_int, check_header, get_field,
                                  read_header)
from msg_adapters.cdr import CDR_LE, I32_U32, U32, U32_U32, CdrWriter
from msg_adapters.errors import AdapterError, AdapterReason

VERTEX_FIELDS = ('x', 'y', 'z')
VERTEX_POINT_STEP = 24
_VERTEX_DTYPE = np.dtype({'names': list(VERTEX_FIELDS), 'formats': ['<f8'] * 3,
                          'offsets': [0, 8, 16], 'itemsize': VERTEX_POINT_STEP})


def _vertices(vertices_rad: ArrayLike, path: str) -> FloatArray:
    try:
        v = np.asarray(vertices_rad, dtype=np.float64)
    except (TypeError, ValueError):
        raise AdapterError(path, f'expected an (N, 3) float array, got '
                           f'{type(vertices_rad).__name__}') from None
    if v.ndim != 2 or v.shape[1] != 3:
        raise AdapterError(path, f'expected shape (N, 3), got {v.shape}')
    if not np.isfinite(v).all():  # (the method: np.all's dispatch costs a microsecond)
        raise AdapterError(path, 'non-finite vertex coordinate', AdapterReason.NON_FINITE_VALUE)
    return v


def check_feasible_set_inputs(stamp_ns: int, frame_id: str, vertices_rad: ArrayLike
                              ) -> tuple[int, int, FloatArray]:
    """The checks of :func:`numpy_to_feasible_set` and :func:`feasible_set_cdr` (same
    arguments): ``(sec, nanosec, vertices (N, 3) float64)``, checked.

    Raises:
        AdapterError: as :func:`numpy_to_feasible_set`.
    """
    sec, nanosec = check_header(stamp_ns, frame_id)
    return sec, nanosec, _vertices(vertices_rad, 'vertices_rad')


def numpy_to_feasible_set(stamp_ns: int, frame_id: str, vertices_rad: ArrayLike) -> PointCloud2:
    """Encode the vertices ``(N, 3)`` (rad, ``frame_id`` = the reference tracker) as the
    contract's ``feasible_set`` cloud (:func:`feasible_set_cdr` gives its serialized bytes).

    Raises:
        AdapterError: bad stamp or frame, wrong shape, non-finite coordinate.
    """
    sec, nanosec, v = check_feasible_set_inputs(stamp_ns, frame_id, vertices_rad)
    points = np.zeros(v.shape[0], dtype=_VERTEX_DTYPE)
    for i, name in enumerate(VERTEX_FIELDS):
        points[name] = v[:, i]
    fields = [PointField(name=name, offset=8 * i, datatype=PointField.FLOAT64, count=1)
              for i, name in enumerate(VERTEX_FIELDS)]
    return PointCloud2(header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id),
                       height=1, width=int(v.shape[0]), fields=fields,
                       is_bigendian=False, point_step=VERTEX_POINT_STEP,
                       row_step=VERTEX_POINT_STEP * int(v.shape[0]),
                       data=array.array('B', points.tobytes()), is_dense=True)


def _fields_writer() -> CdrWriter:
    """The CDR of the contract's ``fields`` (x, y, z FLOAT64 at 0, 8, 16, count 1), written
    once at import (its alignments are at most 4)."""
    w = CdrWriter()
    w.pack(U32, 4, len(VERTEX_FIELDS))
    for i, name in enumerate(VERTEX_FIELDS):
        w.string(name)
        w.pack(U32, 4, 8 * i)  # offset
        w.buf += bytes([PointField.FLOAT64])  # datatype (uint8)
        w.pack(U32, 4, 1)  # count
    return w


_FIELDS = _fields_writer()


def feasible_set_cdr(stamp_ns: int, frame_id: str, vertices_rad: ArrayLike) -> bytes:
    """:func:`numpy_to_feasible_set`'s cloud as serialized CDR bytes, for ``Publisher.publish``:
    ``serialize_message`` of that message's bytes, with zeros in the alignment padding
    (:mod:`msg_adapters.cdr`); same arguments, same checks.

    Raises:
        AdapterError: as :func:`numpy_to_feasible_set`.
    """
    sec, nanosec, v = check_feasible_set_inputs(stamp_ns, frame_id, vertices_rad)
    n = int(v.shape[0])
    # the writer's bytes (_feasible_set_writer) with its constant runs cached (about 3 µs
    # against 7.5): every field's offset there depends on frame_id alone up to the data
    to_height, to_point_step = _frame_runs(frame_id)
    return b''.join((CDR_LE, I32_U32.pack(sec, nanosec), to_height, U32_U32.pack(1, n),
                     to_point_step, U32_U32.pack(VERTEX_POINT_STEP, VERTEX_POINT_STEP * n),
                     U32.pack(VERTEX_POINT_STEP * n), v.astype('<f8', copy=False).tobytes(),
                     b'\x01'))


@functools.lru_cache(maxsize=64)
def _frame_runs(frame_id: str) -> tuple[bytes, bytes]:
    """What :func:`_feasible_set_writer` writes for ``frame_id`` between the stamp and
    ``height`` (the string, zeros to 4-alignment) and between ``width`` and ``point_step``
    (``fields``, ``is_bigendian``, zeros to 4-alignment)."""
    w = CdrWriter()
    w.header(0, 0, frame_id)
    stamp_end = len(CDR_LE) + I32_U32.size
    w.align(4)
    to_height = bytes(w.buf[stamp_end:])
    w.pack(U32_U32, 4, 1, 0)  # height, width
    width_end = len(w.buf)
    w.extend(_FIELDS, 4)
    w.boolean(False)
    w.align(4)
    return to_height, bytes(w.buf[width_end:])


def _feasible_set_writer(stamp_ns: int, frame_id: str, vertices_rad: ArrayLike) -> CdrWriter:
    """:func:`feasible_set_cdr`'s writer (its padding runs: tests)."""
    sec, nanosec, v = check_feasible_set_inputs(stamp_ns, frame_id, vertices_rad)
    n = int(v.shape[0])
    w = CdrWriter()
    w.header(sec, nanosec, frame_id)
    w.pack(U32_U32, 4, 1, n)  # height, width
    w.extend(_FIELDS, 4)  # fields
    w.boolean(False)  # is_bigendian
    w.pack(U32_U32, 4, VERTEX_POINT_STEP, VERTEX_POINT_STEP * n)  # point_step, row_step
    # data: the points x, y, z float64 at 0, 8, 16 of 24 bytes = the rows of v in C order
    w.u8_sequence(v.astype('<f8', copy=False).tobytes())
    w.boolean(True)  # is_dense
    return w


def feasible_set_to_numpy(msg: Any, expected_frame_id: str | None = None
                          ) -> tuple[int, FloatArray]:
    """Decode a ``feasible_set`` cloud: ``(stamp_ns, vertices_rad (N, 3))``.

    Accepts exactly the contract's layout (fields x, y, z FLOAT64 at 0, 8, 16, point step 24,
    one row, little-endian); anything else is an :class:`AdapterError`.
    """
    stamp_ns, _ = read_header(msg, expected_frame_id)
    if get_field(msg, 'is_bigendian', 'is_bigendian'):
        raise AdapterError('is_bigendian', 'expected little-endian (is_bigendian = false)')
    height = as_int(get_field(msg, 'height', 'height'), 'height', 0, UINT32_MAX)
    width = as_int(get_field(msg, 'width', 'width'), 'width', 0, UINT32_MAX)
    step = as_int(get_field(msg, 'point_step', 'point_step'), 'point_step', 0, UINT32_MAX)
    layout = [(get_field(f, 'name', 'fields.name'), get_field(f, 'offset', 'fields.offset'),
               get_field(f, 'datatype', 'fields.datatype'))
              for f in get_field(msg, 'fields', 'fields')]
    expected = [(name, 8 * i, PointField.FLOAT64) for i, name in enumerate(VERTEX_FIELDS)]
    if layout != expected or step != VERTEX_POINT_STEP or (width and height != 1):
        raise AdapterError('fields', f'expected x, y, z FLOAT64 at 0, 8, 16, point_step 24 '
                           f'and one row, got {layout}, point_step {step}, height {height}')
    raw = bytes(get_field(msg, 'data', 'data'))
    if len(raw) != width * VERTEX_POINT_STEP:
        raise AdapterError('data', f'expected {width * VERTEX_POINT_STEP} bytes, got {len(raw)}')
    points = np.frombuffer(raw, dtype=_VERTEX_DTYPE, count=width)
    v = np.stack([points[name] for name in VERTEX_FIELDS], axis=1).astype(np.float64)
    return stamp_ns, _vertices(v, 'data')
