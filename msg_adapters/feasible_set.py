"""``sensor_msgs/msg/PointCloud2`` of the feasible set's vertices <-> ``(N, 3)`` float64 array.

Contract (``docs/interfaces.md``, version 2): ``/alignment/<name>/feasible_set`` lists the
vertices of the exact feasible set of θ as points with fields ``x, y, z`` (FLOAT64, offsets 0, 8,
16, ``point_step = 24``), in rad, in the ``<ref>`` frame; ``height = 1``, ``width = N``,
little-endian, ``is_dense = true``.
"""

from __future__ import annotations

import array
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters._common import (UINT32_MAX, FloatArray, as_int, get_field, make_header,
                                  read_header)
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
    if not np.all(np.isfinite(v)):
        raise AdapterError(path, 'non-finite vertex coordinate', AdapterReason.NON_FINITE_VALUE)
    return v


def numpy_to_feasible_set(stamp_ns: int, frame_id: str, vertices_rad: ArrayLike) -> PointCloud2:
    """Encode the vertices ``(N, 3)`` (rad, ``frame_id`` = the reference tracker) as the
    contract's ``feasible_set`` cloud.

    Raises:
        AdapterError: bad stamp or frame, wrong shape, non-finite coordinate.
    """
    header = make_header(stamp_ns, frame_id)
    v = _vertices(vertices_rad, 'vertices_rad')
    points = np.zeros(v.shape[0], dtype=_VERTEX_DTYPE)
    for i, name in enumerate(VERTEX_FIELDS):
        points[name] = v[:, i]
    fields = [PointField(name=name, offset=8 * i, datatype=PointField.FLOAT64, count=1)
              for i, name in enumerate(VERTEX_FIELDS)]
    return PointCloud2(header=header, height=1, width=int(v.shape[0]), fields=fields,
                       is_bigendian=False, point_step=VERTEX_POINT_STEP,
                       row_step=VERTEX_POINT_STEP * int(v.shape[0]),
                       data=array.array('B', points.tobytes()), is_dense=True)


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
